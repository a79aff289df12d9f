//! The read-only HTTP side: a few threads of a `tiny_http` server answer from the latest
//! [`Snapshot`], which the IPC loop swaps in behind a mutex held only for an `Arc` clone.
//! A slow or stalled browser therefore holds up at most one HTTP thread, never the loop.
//!
//! Policy:
//! - only `GET`; every other method gets 405 with `Allow: GET` (nobody can change a run);
//! - the page and its scripts are compiled in (`include_str!`), with a Content-Security-
//!   Policy of `'self'` only: the page loads nothing from elsewhere and works offline;
//! - bound to a loopback address, a request whose `Host` is not a loopback name is refused
//!   (403): a web page elsewhere cannot read the run through DNS rebinding.

use crate::addr::ListenAddr;
use crate::model::Snapshot;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::Duration;

const INDEX_HTML: &str = include_str!("../assets/index.html");
const VIEW_JS: &str = include_str!("../assets/view.js");
const VIEW_CSS: &str = include_str!("../assets/view.css");
const UPLOT_JS: &str = include_str!("../assets/uplot/uPlot.iife.min.js");
const UPLOT_CSS: &str = include_str!("../assets/uplot/uPlot.min.css");
const UPLOT_LICENSE: &str = include_str!("../assets/uplot/LICENSE");

/// The compiled-in files: path, content type, text.
pub const ASSETS: [(&str, &str, &str); 6] = [
    ("/", "text/html; charset=utf-8", INDEX_HTML),
    ("/assets/view.js", "text/javascript; charset=utf-8", VIEW_JS),
    ("/assets/view.css", "text/css; charset=utf-8", VIEW_CSS),
    (
        "/assets/uplot/uPlot.iife.min.js",
        "text/javascript; charset=utf-8",
        UPLOT_JS,
    ),
    (
        "/assets/uplot/uPlot.min.css",
        "text/css; charset=utf-8",
        UPLOT_CSS,
    ),
    (
        "/assets/uplot/LICENSE",
        "text/plain; charset=utf-8",
        UPLOT_LICENSE,
    ),
];

/// The page may load and fetch from this server only.
const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; \
                   img-src 'self'; connect-src 'self'; base-uri 'none'; form-action 'none'; \
                   frame-ancestors 'none'";

/// How long an idle HTTP thread waits for a request before it looks at the stop flag.
const RECV_TIMEOUT: Duration = Duration::from_millis(100);

#[derive(Debug, thiserror::Error)]
pub enum HttpError {
    /// No address of the list could be bound (in use, not this machine's, no permission).
    #[error("cannot listen on {addr}: {reason}")]
    Listen { addr: String, reason: String },
    #[error("cannot start an HTTP thread: {0}")]
    Thread(std::io::Error),
}

/// The snapshot the HTTP threads answer from, and the PNG of its frame once encoded.
pub struct Shared {
    snapshot: Mutex<Arc<Snapshot>>,
    png: Mutex<Option<(u64, Arc<Vec<u8>>)>>,
}

impl Shared {
    pub fn new(s: Snapshot) -> Self {
        Self {
            snapshot: Mutex::new(Arc::new(s)),
            png: Mutex::new(None),
        }
    }

    /// Replaces the snapshot (the loop, a few times per second).
    pub fn publish(&self, s: Snapshot) {
        let s = Arc::new(s);
        // a panicking HTTP thread cannot leave the Arc half-written: take the data anyway
        *self.snapshot.lock().unwrap_or_else(PoisonError::into_inner) = s;
    }

    /// The current snapshot.
    pub fn get(&self) -> Arc<Snapshot> {
        self.snapshot
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    /// The PNG of the snapshot's frame, encoded once per frame.
    fn png(&self, s: &Snapshot) -> Option<Result<Arc<Vec<u8>>, String>> {
        let f = s.frame.as_ref()?;
        if let Some((seq, png)) = &*self.png.lock().unwrap_or_else(PoisonError::into_inner)
            && *seq == f.sequence
        {
            return Some(Ok(png.clone()));
        }
        let png = match f.png() {
            Ok(p) => Arc::new(p),
            Err(e) => return Some(Err(format!("cannot encode frame {}: {e}", f.sequence))),
        };
        *self.png.lock().unwrap_or_else(PoisonError::into_inner) = Some((f.sequence, png.clone()));
        Some(Ok(png))
    }
}

/// One answer: status, content type, body and the headers beyond the common ones.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub status: u16,
    pub content_type: &'static str,
    pub body: Vec<u8>,
    pub headers: Vec<(&'static str, &'static str)>,
}

impl Reply {
    fn new(status: u16, content_type: &'static str, body: impl Into<Vec<u8>>) -> Self {
        Self {
            status,
            content_type,
            body: body.into(),
            headers: Vec::new(),
        }
    }

    fn text(status: u16, msg: &str) -> Self {
        Self::new(status, "text/plain; charset=utf-8", format!("{msg}\n"))
    }

    fn json<T: serde::Serialize>(v: &T) -> Self {
        match serde_json::to_vec(v) {
            Ok(b) => Self::new(200, "application/json", b),
            Err(e) => Self::text(500, &format!("cannot serialise: {e}")),
        }
    }
}

/// Whether `host` (a `Host` header: name or address, optional port) names this machine's
/// loopback interface.
pub fn is_loopback_host(host: &str) -> bool {
    let name = if let Some(rest) = host.strip_prefix('[') {
        // [v6]:port
        rest.split(']').next().unwrap_or("")
    } else {
        host.rsplit_once(':').map_or(host, |(h, _)| h)
    };
    name.eq_ignore_ascii_case("localhost")
        || name
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// Answers one request from `shared`. `loopback_only`: the server listens on loopback, so a
/// foreign `Host` is refused.
pub fn route(
    method: &str,
    url: &str,
    host: Option<&str>,
    loopback_only: bool,
    shared: &Shared,
) -> Reply {
    if method != "GET" {
        let mut r = Reply::text(405, "mv-view is read-only: only GET");
        r.headers.push(("Allow", "GET"));
        return r;
    }
    if loopback_only && host.is_some_and(|h| !is_loopback_host(h)) {
        return Reply::text(403, "mv-view listens on loopback; open it as 127.0.0.1");
    }
    let path = url.split(['?', '#']).next().unwrap_or("");
    let path = if path == "/index.html" { "/" } else { path };
    if let Some((_, ct, text)) = ASSETS.iter().find(|(p, _, _)| *p == path) {
        let mut r = Reply::new(200, ct, text.as_bytes());
        if path == "/" {
            r.headers.push(("Content-Security-Policy", CSP));
        }
        return r;
    }
    let s = shared.get();
    match path {
        "/api/state" => Reply::json(&s.state),
        "/api/series" => Reply::json(&*s.series),
        "/api/waveform" => Reply::json(&*s.waveform),
        "/api/rois" => Reply::json(&s.rois.as_deref()),
        "/frame.png" => match shared.png(&s) {
            Some(Ok(png)) => Reply::new(200, "image/png", png.as_slice()),
            Some(Err(e)) => Reply::text(500, &e),
            None => Reply::text(404, "no frame yet"),
        },
        _ => Reply::text(404, &format!("no such page: {path}")),
    }
}

/// The running server: its threads stop when [`HttpServer::stop`] is called or it drops.
pub struct HttpServer {
    server: Arc<tiny_http::Server>,
    threads: Vec<JoinHandle<()>>,
    stop: Arc<AtomicBool>,
    /// The bound address (the real port when 0 was asked for).
    pub local: SocketAddr,
    pub loopback_only: bool,
}

impl HttpServer {
    /// Binds the first address of `addr` that can be bound and starts `threads` threads
    /// answering from `shared`.
    pub fn start(
        addr: &ListenAddr,
        shared: Arc<Shared>,
        threads: usize,
    ) -> Result<Self, HttpError> {
        let mut reason = String::from("no address");
        let mut bound = None;
        for a in &addr.addrs {
            match tiny_http::Server::http(a) {
                Ok(s) => {
                    bound = Some((s, *a));
                    break;
                }
                Err(e) => reason = e.to_string(),
            }
        }
        let Some((server, asked)) = bound else {
            return Err(HttpError::Listen {
                addr: addr.text.clone(),
                reason,
            });
        };
        let local = server.server_addr().to_ip().unwrap_or(asked);
        let mut me = Self {
            server: Arc::new(server),
            threads: Vec::new(),
            stop: Arc::new(AtomicBool::new(false)),
            local,
            loopback_only: addr.is_loopback(),
        };
        for i in 0..threads.max(1) {
            let (server, shared, stop) = (me.server.clone(), shared.clone(), me.stop.clone());
            let loopback = me.loopback_only;
            let t = std::thread::Builder::new()
                .name(format!("mv-view-http-{i}"))
                .spawn(move || serve(&server, &shared, &stop, loopback))
                .map_err(HttpError::Thread)?;
            me.threads.push(t);
        }
        Ok(me)
    }

    /// Stops the threads (each notices within [`RECV_TIMEOUT`] or when its reply is out).
    pub fn stop(mut self) {
        self.halt();
    }

    fn halt(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        self.server.unblock();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for HttpServer {
    fn drop(&mut self) {
        self.halt();
    }
}

fn serve(server: &tiny_http::Server, shared: &Shared, stop: &AtomicBool, loopback: bool) {
    while !stop.load(Ordering::SeqCst) {
        match server.recv_timeout(RECV_TIMEOUT) {
            Ok(Some(req)) => answer(req, shared, loopback),
            Ok(None) => {}
            Err(e) => {
                tracing::warn!("mv-view: HTTP: {e}");
                std::thread::sleep(RECV_TIMEOUT);
            }
        }
    }
}

fn answer(req: tiny_http::Request, shared: &Shared, loopback: bool) {
    let host = req
        .headers()
        .iter()
        .find(|h| h.field.equiv("Host"))
        .map(|h| h.value.as_str().to_string());
    let method = req.method().as_str().to_string();
    let reply = route(&method, req.url(), host.as_deref(), loopback, shared);
    let mut resp = tiny_http::Response::from_data(reply.body).with_status_code(reply.status);
    let common = [
        ("Content-Type", reply.content_type),
        ("Cache-Control", "no-store"),
        ("X-Content-Type-Options", "nosniff"),
        ("Referrer-Policy", "no-referrer"),
    ];
    for (k, v) in common.into_iter().chain(reply.headers) {
        if let Ok(h) = tiny_http::Header::from_bytes(k.as_bytes(), v.as_bytes()) {
            resp.add_header(h);
        }
    }
    // a browser that went away mid-reply is its own loss
    let _ = req.respond(resp);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Model;
    use shared::wire::{EstimateMsg, FrameHeader, HarmonicsMsg};
    use std::io::{Read, Write};
    use std::time::Instant;

    fn shared_with_a_cycle() -> Arc<Shared> {
        let mut m = Model::new(9, 4, 10, 50);
        let t = Instant::now();
        for seq in 0..4 {
            m.on_estimate(
                &EstimateMsg {
                    run_id: 9,
                    sequence: seq,
                    phase: seq as u32,
                    phases: 4,
                    angle_deg: 0.1 * seq as f64,
                    angle_se_deg: 0.001,
                    ..Default::default()
                },
                t,
                0,
            );
        }
        let mut h = HarmonicsMsg {
            run_id: 9,
            count: 1,
            phases: 4,
            ..Default::default()
        };
        h.pp_deg[0] = 0.4291;
        m.on_harmonics(&h);
        Arc::new(Shared::new(m.snapshot(t)))
    }

    fn get(path: &str, s: &Shared) -> Reply {
        route("GET", path, Some("127.0.0.1:8750"), true, s)
    }

    #[test]
    fn only_get_is_answered() {
        let s = shared_with_a_cycle();
        for m in ["POST", "PUT", "DELETE", "PATCH", "HEAD", "OPTIONS"] {
            let r = route(m, "/api/state", None, true, &s);
            assert_eq!(r.status, 405, "{m}");
            assert!(
                r.headers.contains(&("Allow", "GET")),
                "{m}: {:?}",
                r.headers
            );
        }
    }

    #[test]
    fn pages_and_api_answer() {
        let s = shared_with_a_cycle();
        let r = get("/", &s);
        assert_eq!(
            (r.status, r.content_type),
            (200, "text/html; charset=utf-8")
        );
        assert!(
            r.headers
                .iter()
                .any(|(k, _)| *k == "Content-Security-Policy")
        );
        let html = String::from_utf8(r.body).unwrap();
        assert!(
            html.contains(r#"id="latest-pp""#),
            "no test hook in the page"
        );
        let r = get("/api/state?x=1", &s);
        assert_eq!((r.status, r.content_type), (200, "application/json"));
        let v: serde_json::Value = serde_json::from_slice(&r.body).unwrap();
        assert_eq!(v["pp_deg"], 0.4291);
        assert_eq!(v["cycle"], 0);
        for p in ["/api/series", "/api/waveform", "/api/rois"] {
            let r = get(p, &s);
            assert_eq!(r.status, 200, "{p}");
            serde_json::from_slice::<serde_json::Value>(&r.body).unwrap();
        }
        assert_eq!(get("/nothing", &s).status, 404);
        assert_eq!(get("/frame.png", &s).status, 404, "no frame yet");
    }

    #[test]
    fn the_frame_is_a_png() {
        let mut m = Model::new(9, 4, 10, 50);
        let h = FrameHeader {
            run_id: 9,
            sequence: 3,
            width: 16,
            height: 8,
            stride: 16,
            bit_depth: 10,
            ..Default::default()
        };
        let px: Vec<u16> = (0..128).map(|i| i * 8).collect();
        m.set_frame(crate::frame::downsample(&h, &px).unwrap());
        let s = Shared::new(m.snapshot(Instant::now()));
        let r = get("/frame.png?seq=3", &s);
        assert_eq!((r.status, r.content_type), (200, "image/png"));
        let img = image::load_from_memory(&r.body).unwrap();
        assert_eq!((img.width(), img.height()), (16, 8));
        // encoded once: the second answer is the cached bytes
        assert_eq!(get("/frame.png", &s).body, r.body);
    }

    #[test]
    fn foreign_host_is_refused_on_loopback() {
        let s = shared_with_a_cycle();
        let r = route("GET", "/api/state", Some("evil.example:8750"), true, &s);
        assert_eq!(r.status, 403);
        // bound to a public address on purpose: any host name is fine
        let r = route("GET", "/api/state", Some("lab-pc:8750"), false, &s);
        assert_eq!(r.status, 200);
        for ok in [
            "127.0.0.1:8750",
            "localhost",
            "LOCALHOST:1",
            "[::1]:8750",
            "127.3.4.5",
        ] {
            assert!(is_loopback_host(ok), "{ok}");
        }
        for bad in [
            "10.0.0.1:80",
            "example.org",
            "localhost.example.org",
            "[::2]:1",
        ] {
            assert!(!is_loopback_host(bad), "{bad}");
        }
    }

    /// Every reference the compiled-in files make (attributes, CSS `url()`, string literals
    /// in scripts) stays on this server.
    #[test]
    fn assets_reference_nothing_outside_the_server() {
        for (path, _, text) in ASSETS {
            for pat in [
                "\"http:", "\"https:", "'http:", "'https:", "`http", "url(http", "//cdn",
            ] {
                assert!(!text.contains(pat), "{path} references {pat}...");
            }
        }
        let html = INDEX_HTML;
        for needle in ["src=\"", "href=\""] {
            for part in html.split(needle).skip(1) {
                let target = part.split('"').next().unwrap();
                assert!(
                    ASSETS.iter().any(|(p, _, _)| *p == target),
                    "the page references {target}, which is not served"
                );
            }
        }
    }

    /// Through a real socket: the server answers GET and refuses POST, and stops.
    #[test]
    fn server_answers_over_tcp() {
        let s = shared_with_a_cycle();
        let addr = ListenAddr::parse("127.0.0.1:0").unwrap();
        let server = HttpServer::start(&addr, s, 2).unwrap();
        let ask = |req: &str| {
            let mut c = std::net::TcpStream::connect(server.local).unwrap();
            c.write_all(req.as_bytes()).unwrap();
            let mut out = String::new();
            c.read_to_string(&mut out).unwrap();
            out
        };
        let host = format!("Host: {}\r\nConnection: close\r\n", server.local);
        let ok = ask(&format!("GET /api/state HTTP/1.1\r\n{host}\r\n"));
        assert!(ok.starts_with("HTTP/1.1 200"), "{ok}");
        assert!(ok.contains("\"pp_deg\":0.4291"), "{ok}");
        let post = ask(&format!(
            "POST /api/state HTTP/1.1\r\n{host}Content-Length: 2\r\n\r\n{{}}"
        ));
        assert!(post.starts_with("HTTP/1.1 405"), "{post}");
        let local = server.local;
        server.stop();
        // tiny_http closes its listener from its accept thread, shortly after the drop
        let t = Instant::now();
        while std::net::TcpStream::connect(local).is_ok() {
            assert!(
                t.elapsed() < std::time::Duration::from_secs(2),
                "still listening 2 s after stop"
            );
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
    }
}
