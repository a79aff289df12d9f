//! End-to-end test harness: builds the workspace binaries once per test binary, writes
//! synthetic recordings through the synth crate, runs the real `microvision` launcher
//! (which spawns mv-sink, mv-estimator and mv-producer) with a timeout, and reads its CSVs.

use anyhow::{Context, Result, bail};
use serde::Deserialize;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};
use synth::{Format, HarmonicTruth, Recording, Scenario, SynthConfig};

/// Default time limit of one `microvision` run.
pub const RUN_TIMEOUT: Duration = Duration::from_secs(240);

/// `target/release` (or whichever profile directory holds this test executable).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("cannot locate the test executable");
    let mut dir = exe
        .parent()
        .expect("test executable has no parent")
        .to_path_buf();
    if dir.ends_with("deps") {
        dir.pop();
    }
    dir
}

/// Builds every binary of the workspace once per test binary (so that
/// `cargo test --release --workspace` on a fresh clone is enough), unless
/// `MICROVISION_SKIP_BUILD` is set. Panics if the build fails.
pub fn ensure_built() {
    static BUILT: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    let r = BUILT.get_or_init(|| {
        if std::env::var_os("MICROVISION_SKIP_BUILD").is_some() {
            return Ok(());
        }
        let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
        let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("../Cargo.toml");
        let mut cmd = Command::new(&cargo);
        cmd.args([
            "build",
            "--release",
            "--bins",
            "--workspace",
            "--manifest-path",
        ])
        .arg(&manifest);
        let st = cmd
            .status()
            .map_err(|e| format!("cannot run {cargo:?} build: {e}"))?;
        if !st.success() {
            return Err(format!(
                "`cargo build --release --bins --workspace` failed ({st})"
            ));
        }
        Ok(())
    });
    if let Err(e) = r {
        panic!("{e}");
    }
    for name in ["microvision", "mv-sink", "mv-estimator", "mv-producer"] {
        let p = bin_dir().join(name);
        assert!(
            p.exists(),
            "{} missing (build the workspace in release)",
            p.display()
        );
    }
}

/// The `microvision` executable (built if needed).
pub fn microvision_bin() -> PathBuf {
    ensure_built();
    bin_dir().join("microvision")
}

/// Renders `cfg` into `dir` (frames in `format`, background.png, mask.png, truth CSVs).
pub fn synth(dir: &Path, cfg: SynthConfig, format: Format) -> Recording {
    let rec = Recording::new(cfg).expect("invalid synthetic recording config");
    rec.write(dir, format)
        .unwrap_or_else(|e| panic!("cannot write the recording into {}: {e}", dir.display()));
    rec
}

/// A small, fast recording (320x240, 2x2 supersampling) of `scenario`.
pub fn small(scenario: Scenario) -> SynthConfig {
    SynthConfig {
        width: 320,
        height: 240,
        supersample: 2,
        scenario,
        ..SynthConfig::default()
    }
}

/// The default 16-phase sinusoid with `n` cycles.
pub fn sinusoid_cycles(n: u32) -> Scenario {
    let mut s = Scenario::sinusoid();
    if let Scenario::Sinusoid { cycles, .. } = &mut s {
        *cycles = n;
    }
    s
}

/// The generator's long run with `phases` x `cycles` and a `crack_drop` (fraction) from
/// `crack_cycle` on; drift and waveform as in `Scenario::long_run()`.
pub fn long_run_with(phases: u32, cycles: u32, crack_cycle: u32, crack_drop: f64) -> Scenario {
    let mut s = Scenario::long_run();
    if let Scenario::LongRun {
        phases: p,
        cycles: c,
        crack_cycle: k,
        crack_drop: d,
        ..
    } = &mut s
    {
        (*p, *c, *k, *d) = (phases, cycles, crack_cycle, crack_drop);
    }
    s
}

/// The usual `run` arguments for a recording written by [`synth`].
pub fn run_args(replay: &Path, rec_dir: &Path, phases: u32, out: &Path) -> Vec<String> {
    vec![
        "run".into(),
        "--replay".into(),
        replay.display().to_string(),
        "--phases".into(),
        phases.to_string(),
        "--mask".into(),
        rec_dir.join("mask.png").display().to_string(),
        "--background".into(),
        rec_dir.join("background.png").display().to_string(),
        "--out".into(),
        out.display().to_string(),
    ]
}

/// A started `microvision` whose stdout and stderr go to anonymous temporary files (not
/// pipes: the launcher's children inherit them, and a pipe held open by a leaked child would
/// block the reader forever).
pub struct Running {
    pub child: Child,
    stdout: std::fs::File,
    stderr: std::fs::File,
}

impl Running {
    pub fn id(&self) -> u32 {
        self.child.id()
    }
}

/// Starts `microvision ARGS`.
pub fn spawn_microvision<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> Running {
    let stdout = tempfile::tempfile().expect("cannot create a temporary file");
    let stderr = tempfile::tempfile().expect("cannot create a temporary file");
    let child = Command::new(microvision_bin())
        .args(args)
        .stdin(Stdio::null())
        .stdout(stdout.try_clone().expect("dup"))
        .stderr(stderr.try_clone().expect("dup"))
        .spawn()
        .expect("cannot start microvision");
    Running {
        child,
        stdout,
        stderr,
    }
}

fn read_back(mut f: &std::fs::File) -> Vec<u8> {
    use std::io::Seek;
    let mut buf = Vec::new();
    let _ = f.seek(std::io::SeekFrom::Start(0));
    let _ = f.read_to_end(&mut buf);
    buf
}

/// Kills `pid`'s mv-* children (SIGKILL), then returns their names and pids.
pub fn kill_children(pid: u32) -> Vec<(u32, String)> {
    let kids = children_of(pid);
    for (p, _) in &kids {
        let _ = Command::new("kill").arg("-9").arg(p.to_string()).status();
    }
    kids
}

/// Waits for a child started by [`spawn_microvision`] for at most `timeout`; on timeout it
/// and its children are killed and `Err` describes what it printed so far.
pub fn wait_with_timeout(mut r: Running, timeout: Duration) -> Result<Output> {
    let start = Instant::now();
    let status: Option<ExitStatus> = loop {
        if let Some(st) = r.child.try_wait()? {
            break Some(st);
        }
        if start.elapsed() > timeout {
            let kids = kill_children(r.child.id());
            eprintln!("timeout: killed the launcher's children {kids:?}");
            let _ = r.child.kill();
            let _ = r.child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let stdout = read_back(&r.stdout);
    let stderr = read_back(&r.stderr);
    match status {
        Some(status) => Ok(Output {
            status,
            stdout,
            stderr,
        }),
        None => bail!(
            "microvision did not finish within {timeout:?}; killed.\nstdout:\n{}\nstderr:\n{}",
            String::from_utf8_lossy(&stdout),
            String::from_utf8_lossy(&stderr)
        ),
    }
}

/// Runs `microvision ARGS` to completion (killed and panics after [`RUN_TIMEOUT`]).
pub fn run_microvision<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> Output {
    run_microvision_timeout(args, RUN_TIMEOUT)
}

/// Like [`run_microvision`] with an explicit time limit.
pub fn run_microvision_timeout<S: AsRef<std::ffi::OsStr>>(args: &[S], timeout: Duration) -> Output {
    wait_with_timeout(spawn_microvision(args), timeout).unwrap_or_else(|e| panic!("{e:#}"))
}

/// stdout and stderr of a run, for assertion messages.
pub fn describe(o: &Output) -> String {
    format!(
        "exit {}\n--- stdout ---\n{}\n--- stderr ---\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// Panics unless the run exited 0.
pub fn assert_success(o: &Output, what: &str) {
    assert!(
        o.status.success(),
        "{what}: microvision run failed: {}",
        describe(o)
    );
}

/// Panics unless the run completed: exit 0, or 1 where some frames were not `ok` (the
/// README's exit codes), not a failed run.
pub fn assert_completed(o: &Output) {
    assert!(
        o.status.code() == Some(0) || o.status.code() == Some(1),
        "{}",
        describe(o)
    );
}

/// One row of `rotation.csv` (measurement cells of non-ok rows are empty = `None`).
#[derive(Debug, Clone, Deserialize)]
pub struct RotationRow {
    pub frame: u64,
    pub phase: u32,
    pub cycle: u64,
    pub angle_deg: Option<f64>,
    pub angle_se_deg: Option<f64>,
    pub tx_px: Option<f64>,
    pub ty_px: Option<f64>,
    pub rms_px: Option<f64>,
    pub status: String,
    pub rois_used: Option<u32>,
    pub rois_rejected: Option<u32>,
    pub iterations: Option<u32>,
    pub angle_lsq_deg: Option<f64>,
    pub angle_wlsq_deg: Option<f64>,
    pub angle_pairs_deg: Option<f64>,
    pub angle_pairs_se_deg: Option<f64>,
    pub angle_pairs_w_deg: Option<f64>,
    pub angle_pairs_w_se_deg: Option<f64>,
    pub compute_us: Option<f64>,
    pub reason: Option<String>,
    pub latency_ms: Option<f64>,
}

/// One row of `harmonics.csv`.
#[derive(Debug, Clone, Deserialize)]
pub struct HarmonicsRow {
    pub cycle: u64,
    pub harmonic: u32,
    pub pp_deg: Option<f64>,
    pub pp_se_deg: Option<f64>,
    pub phase_deg: Option<f64>,
    pub phase_se_deg: Option<f64>,
    pub mean_deg: Option<f64>,
}

/// One row of `truth.csv`.
#[derive(Debug, Clone, Deserialize)]
pub struct TruthRow {
    pub frame: u64,
    pub phase: u32,
    pub cycle: u64,
    pub angle_deg: f64,
    pub tx_px: f64,
    pub ty_px: f64,
}

/// Reads a whole CSV file into rows, every row must parse (a torn row is an error).
pub fn read_csv<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<Vec<T>> {
    let mut rd = csv::ReaderBuilder::new()
        .flexible(false)
        .from_path(path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    let mut rows = Vec::new();
    for (i, r) in rd.deserialize().enumerate() {
        rows.push(
            r.with_context(|| format!("{}: data row {} does not parse", path.display(), i + 1))?,
        );
    }
    Ok(rows)
}

/// The header line of a CSV file.
pub fn csv_header(path: &Path) -> Result<Vec<String>> {
    let mut rd =
        csv::Reader::from_path(path).with_context(|| format!("cannot open {}", path.display()))?;
    Ok(rd.headers()?.iter().map(str::to_owned).collect())
}

pub fn read_rotation(out: &Path) -> Vec<RotationRow> {
    read_csv(&out.join("rotation.csv")).unwrap_or_else(|e| panic!("{e:#}"))
}

pub fn read_harmonics(out: &Path) -> Vec<HarmonicsRow> {
    read_csv(&out.join("harmonics.csv")).unwrap_or_else(|e| panic!("{e:#}"))
}

pub fn read_truth(rec_dir: &Path) -> Vec<TruthRow> {
    read_csv(&rec_dir.join("truth.csv")).unwrap_or_else(|e| panic!("{e:#}"))
}

/// `summary.json` as a JSON value (panics if missing or invalid).
pub fn read_summary(out: &Path) -> serde_json::Value {
    let p = out.join("summary.json");
    let s =
        std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("cannot read {}: {e}", p.display()));
    serde_json::from_str(&s)
        .unwrap_or_else(|e| panic!("{} is not valid JSON: {e}\n{s}", p.display()))
}

/// Largest |measured - truth| angle over all frames, millidegrees, with the frame; panics if
/// a frame is missing, not `ok`, or has no angle.
pub fn max_angle_error_mdeg(rows: &[RotationRow], truth: &[TruthRow]) -> (f64, u64) {
    assert_eq!(
        rows.len(),
        truth.len(),
        "rotation.csv has {} rows, truth.csv {}",
        rows.len(),
        truth.len()
    );
    let mut worst = (0.0f64, 0u64);
    for (r, t) in rows.iter().zip(truth) {
        assert_eq!(r.frame, t.frame, "rotation.csv frame order");
        assert_eq!(r.status, "ok", "frame {} not ok: {:?}", r.frame, r);
        let a = r
            .angle_deg
            .unwrap_or_else(|| panic!("frame {} has no angle", r.frame));
        let e = (a - t.angle_deg).abs() * 1000.0;
        if e > worst.0 {
            worst = (e, r.frame);
        }
    }
    worst
}

/// The measured harmonic `k` of `cycle`.
pub fn find_harmonic(rows: &[HarmonicsRow], cycle: u64, k: u32) -> Option<&HarmonicsRow> {
    rows.iter().find(|r| r.cycle == cycle && r.harmonic == k)
}

/// The truth of harmonic `k` of `cycle`.
pub fn find_truth_harmonic(truth: &[HarmonicTruth], cycle: u64, k: u32) -> Option<&HarmonicTruth> {
    truth
        .iter()
        .find(|t| u64::from(t.cycle) == cycle && t.harmonic == k)
}

/// Every mv-* child of `pid`: `(pid, comm)` pairs, from /proc/*/stat.
pub fn children_of(pid: u32) -> Vec<(u32, String)> {
    let mut v = Vec::new();
    let Ok(rd) = std::fs::read_dir("/proc") else {
        return v;
    };
    for e in rd.flatten() {
        let Some(p) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{p}/stat")) else {
            continue;
        };
        // pid (comm) state ppid ...; comm may contain spaces, so split at the last ')'
        let (Some(l), Some(r)) = (stat.find('('), stat.rfind(')')) else {
            continue;
        };
        let comm = stat[l + 1..r].to_string();
        let mut rest = stat[r + 1..].split_whitespace();
        let state = rest.next().unwrap_or("");
        let ppid: u32 = rest.next().and_then(|s| s.parse().ok()).unwrap_or(0);
        if ppid == pid && state != "Z" {
            v.push((p, comm));
        }
    }
    v
}

/// Whether process `pid` exists and is not a zombie.
pub fn alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => {
            let state = stat
                .rfind(')')
                .and_then(|r| stat[r + 1..].split_whitespace().next().map(str::to_owned));
            state.as_deref() != Some("Z") && state.as_deref() != Some("X")
        }
        Err(_) => false,
    }
}

/// Data rows in `rotation.csv` (0 while it is missing), counting complete lines only.
pub fn rotation_rows_so_far(out: &Path) -> usize {
    std::fs::read(out.join("rotation.csv"))
        .map(|b| b.iter().filter(|&&c| c == b'\n').count().saturating_sub(1))
        .unwrap_or(0)
}

/// A fresh temporary folder for one test.
pub fn tempdir() -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix("microvision-e2e-")
        .tempdir()
        .expect("cannot create a temporary folder")
}

/// A recording rendered as a TIFF stack and measured by `microvision run` (its mask and
/// single mirror exposure, [`run_args`]); the folders live as long as `tmp`.
pub struct TiffRun {
    pub tmp: tempfile::TempDir,
    pub rec_dir: PathBuf,
    pub out: PathBuf,
    pub rec: Recording,
    /// The run's output, which completed ([`assert_completed`]).
    pub output: Output,
}

/// Renders `cfg` as a TIFF stack into a fresh folder and runs it at `phases` phases, as a
/// user would; the run must complete ([`assert_completed`]).
pub fn synth_and_run_tiff(cfg: SynthConfig, phases: u32) -> TiffRun {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    let rec = synth(&rec_dir, cfg, Format::Tiff);
    let output = run_microvision(&run_args(
        &rec_dir.join("frames.tiff"),
        &rec_dir,
        phases,
        &out,
    ));
    assert_completed(&output);
    TiffRun {
        tmp,
        rec_dir,
        out,
        rec,
        output,
    }
}

/// Wall time of a closure, printed as `name: N.NN s`.
pub fn timed<T>(name: &str, f: impl FnOnce() -> T) -> T {
    let t = Instant::now();
    let v = f();
    println!("{name}: {:.2} s", t.elapsed().as_secs_f64());
    v
}

// ---- live view (mv-view): HTTP and headless Chromium ----------------------------------

/// A free TCP port on 127.0.0.1 (bound and released: another process could take it in
/// between, which a test then reports as the launcher's failure to listen).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("cannot find a free port on 127.0.0.1")
}

/// One HTTP/1.1 request to `addr` (`host:port`) over a plain socket: the status code and
/// the body. `Connection: close`, so the body is everything after the headers.
pub fn http_request(addr: &str, method: &str, path: &str) -> Result<(u16, Vec<u8>)> {
    use std::io::Write;
    let mut c = std::net::TcpStream::connect(addr).with_context(|| format!("connect {addr}"))?;
    c.set_read_timeout(Some(Duration::from_secs(10)))?;
    let body = if method == "GET" { "" } else { "{}" };
    write!(
        c,
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )?;
    let mut buf = Vec::new();
    c.read_to_end(&mut buf)
        .with_context(|| format!("{method} {path}"))?;
    let split = buf
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .with_context(|| format!("{method} {path}: no end of headers"))?;
    let head = String::from_utf8_lossy(&buf[..split]).to_string();
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .with_context(|| format!("{method} {path}: bad status line {head:?}"))?;
    Ok((status, buf[split + 4..].to_vec()))
}

/// `GET path` from `addr`, as JSON; panics on any failure or a status other than 200.
pub fn http_json(addr: &str, path: &str) -> serde_json::Value {
    let (status, body) = http_request(addr, "GET", path).unwrap_or_else(|e| panic!("{e:#}"));
    assert_eq!(
        status,
        200,
        "GET {path}: {}",
        String::from_utf8_lossy(&body)
    );
    serde_json::from_slice(&body).unwrap_or_else(|e| {
        panic!(
            "GET {path}: not JSON ({e}): {}",
            String::from_utf8_lossy(&body)
        )
    })
}

/// Runs headless Chromium on `url` with `extra` arguments (`--dump-dom`, `--screenshot=..`)
/// and returns its stdout. Offline on purpose: every host but loopback goes to a closed
/// proxy port, so a page that needs the network fails here. Killed after 60 s.
pub fn chromium_run(url: &str, extra: &[String]) -> Vec<u8> {
    let profile = tempdir();
    let stdout = tempfile::tempfile().expect("cannot create a temporary file");
    let stderr = tempfile::tempfile().expect("cannot create a temporary file");
    let chromium = find_headless_chromium();
    let mut child = Command::new(&chromium)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--no-first-run",
            "--virtual-time-budget=3000",
            "--proxy-server=http://127.0.0.1:9",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .args(extra)
        .arg(url)
        .stdin(Stdio::null())
        .stdout(stdout.try_clone().expect("dup"))
        .stderr(stderr.try_clone().expect("dup"))
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}", chromium.display()));
    let start = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().expect("wait for chromium") {
            break st;
        }
        if start.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "chromium on {url} did not finish within 60 s; stderr:\n{}",
                String::from_utf8_lossy(&read_back(&stderr))
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(
        status.success(),
        "chromium on {url} failed ({status}); stderr:\n{}",
        String::from_utf8_lossy(&read_back(&stderr))
    );
    read_back(&stdout)
}

/// The DOM of `url` after its scripts ran (3 s of virtual time).
pub fn chromium_dump_dom(url: &str) -> String {
    String::from_utf8_lossy(&chromium_run(url, &["--dump-dom".to_string()])).into_owned()
}

/// A screenshot of `url` at `width` x `height` into `png`.
pub fn chromium_screenshot(url: &str, png: &Path, width: u32, height: u32) {
    if let Some(dir) = png.parent() {
        std::fs::create_dir_all(dir)
            .unwrap_or_else(|e| panic!("cannot create {}: {e}", dir.display()));
    }
    chromium_run(
        url,
        &[
            format!("--screenshot={}", png.display()),
            format!("--window-size={width},{height}"),
        ],
    );
    assert!(png.is_file(), "chromium wrote no {}", png.display());
}

/// The value of attribute `attr` of the element with `id` in an HTML text (double-quoted
/// attributes, as Chromium's `--dump-dom` writes them).
pub fn html_attr(html: &str, id: &str, attr: &str) -> Option<String> {
    let at = html.find(&format!("id=\"{id}\""))?;
    let start = html[..at].rfind('<')?;
    let end = at + html[at..].find('>')?;
    let tag = &html[start..end];
    let key = format!(" {attr}=\"");
    let v = tag.find(&key)? + key.len();
    Some(tag[v..v + tag[v..].find('"')?].replace("&amp;", "&"))
}

/// `target/test-artifacts`: files a test keeps for a person to look at (screenshots).
pub fn test_artifacts_dir() -> PathBuf {
    let dir = bin_dir()
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(bin_dir)
        .join("test-artifacts");
    std::fs::create_dir_all(&dir)
        .unwrap_or_else(|e| panic!("cannot create {}: {e}", dir.display()));
    dir
}

/// The headless Chromium to render pages with: `chromium-headless-shell` (Debian's package
/// of that name) or `chromium`, found on PATH. Panics with what to install if neither is.
pub fn find_headless_chromium() -> PathBuf {
    let names = ["chromium-headless-shell", "chromium", "chromium-browser"];
    let path = std::env::var_os("PATH").unwrap_or_default();
    for name in names {
        for dir in std::env::split_paths(&path) {
            let p = dir.join(name);
            if p.is_file() {
                return p;
            }
        }
    }
    panic!(
        "no headless Chromium found on PATH (looked for {}): install Debian's \
         `chromium-headless-shell` (apt-get install -y chromium-headless-shell)",
        names.join(", ")
    );
}
