//! The live view in a real browser: a paced replay with `--live`, the page loaded by
//! headless Chromium (offline), its latest p-p against `/api/state` and the sink's
//! harmonics.csv, a screenshot kept in target/test-artifacts/live_view.png, GET only, no
//! outside references, the view up after the end until SIGINT, and everything gone then.

use std::process::Command;
use std::time::{Duration, Instant};
use synth::Format;
use tests::*;

const PHASES: u32 = 16;
const CYCLES: u32 = 12;

fn state(addr: &str) -> serde_json::Value {
    http_json(addr, "/api/state")
}

/// Waits until `/api/state` satisfies `done`, or panics after `limit` with the launcher's
/// output (also when the launcher exits first).
fn wait_for(
    run: &mut Running,
    addr: &str,
    limit: Duration,
    what: &str,
    done: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    let t = Instant::now();
    loop {
        if let Ok(Some(st)) = run.child.try_wait() {
            panic!("microvision exited ({st}) while waiting for {what}");
        }
        if let Ok((200, body)) = http_request(addr, "GET", "/api/state")
            && let Ok(v) = serde_json::from_slice::<serde_json::Value>(&body)
            && done(&v)
        {
            return v;
        }
        assert!(t.elapsed() < limit, "no {what} within {limit:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The latest-pp element of a dumped DOM: (cycle, p-p in degrees).
fn dom_latest_pp(dom: &str) -> (u64, f64) {
    let deg = html_attr(dom, "latest-pp", "data-deg")
        .unwrap_or_else(|| panic!("no latest-pp data-deg in the page:\n{dom}"));
    let cycle = html_attr(dom, "latest-pp", "data-cycle")
        .unwrap_or_else(|| panic!("no latest-pp data-cycle in the page:\n{dom}"));
    let deg: f64 = deg
        .parse()
        .unwrap_or_else(|e| panic!("latest-pp data-deg {deg:?} is not a number ({e})"));
    let cycle: u64 = cycle
        .parse()
        .unwrap_or_else(|e| panic!("latest-pp data-cycle {cycle:?} is not a number ({e})"));
    (cycle, deg)
}

/// Every `src="..."` / `href="..."` of an HTML text.
fn references(html: &str) -> Vec<String> {
    let mut v = Vec::new();
    for key in ["src=\"", "href=\"", "action=\""] {
        for part in html.split(key).skip(1) {
            v.push(part.split('"').next().unwrap_or("").to_string());
        }
    }
    v
}

/// Kills the launcher's children and the launcher when the test panics.
struct KillOnPanic(u32);

impl Drop for KillOnPanic {
    fn drop(&mut self) {
        if std::thread::panicking() && alive(self.0) {
            kill_children(self.0);
            let _ = Command::new("kill")
                .args(["-9", &self.0.to_string()])
                .status();
        }
    }
}

#[test]
fn live_view_in_a_browser() {
    ensure_built();
    let _ = find_headless_chromium(); // fail first, and clearly, when there is no browser
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    timed("synth 320x240 sinusoid", || {
        synth(&rec_dir, small(sinusoid_cycles(CYCLES)), Format::Png)
    });
    let addr = format!("127.0.0.1:{}", free_port());
    let url = format!("http://{addr}/");
    let mut args = run_args(&rec_dir.join("frames"), &rec_dir, PHASES, &out);
    // 24 frames/s: a cycle every 0.67 s, the run about 8 s
    args.extend(["--roi-size", "32", "--fps", "24", "--live", &addr].map(String::from));
    let mut run = spawn_microvision(&args);
    let launcher = run.id();
    // a failed assertion must not leave the launcher and its view running
    let _guard = KillOnPanic(launcher);

    // during the run: the page's latest p-p is the one /api/state had at that moment
    let s0 = wait_for(
        &mut run,
        &addr,
        Duration::from_secs(90),
        "a completed cycle",
        |v| v["cycle"].is_u64(),
    );
    assert_eq!(s0["end_state"], "running", "{s0}");
    let dom = timed("chromium --dump-dom (running)", || chromium_dump_dom(&url));
    let s1 = state(&addr);
    let series = http_json(&addr, "/api/series");
    let (dom_cycle, dom_pp) = dom_latest_pp(&dom);
    let (c0, c1) = (s0["cycle"].as_u64().unwrap(), s1["cycle"].as_u64().unwrap());
    println!("running: page shows cycle {dom_cycle} p-p {dom_pp}; state cycles {c0}..{c1}");
    assert!(
        (c0..=c1).contains(&dom_cycle),
        "the page shows cycle {dom_cycle}, /api/state had cycles {c0}..{c1}"
    );
    assert_eq!(
        series["bin_cycles"], 1,
        "a short run is not binned: {series}"
    );
    let i = series["cycle"]
        .as_array()
        .unwrap()
        .iter()
        .position(|c| c.as_f64() == Some(dom_cycle as f64))
        .unwrap_or_else(|| panic!("cycle {dom_cycle} not in /api/series: {series}"));
    assert_eq!(
        series["pp_deg"][i].as_f64(),
        Some(dom_pp),
        "cycle {dom_cycle}: the page's p-p differs from /api/series"
    );
    if dom_cycle == c1 {
        assert_eq!(s1["pp_deg"].as_f64(), Some(dom_pp));
    }

    // after the end of stream the view stays up with the final state
    let fin = wait_for(
        &mut run,
        &addr,
        Duration::from_secs(90),
        "the end of stream",
        |v| v["end_state"] != "running",
    );
    assert_eq!(fin["end_state"], "complete", "{fin}");
    let frames = (PHASES * CYCLES) as u64;
    assert_eq!(fin["frames"], frames, "{fin}");
    assert_eq!(fin["lost"], 0, "{fin}");
    // the view subscribes right after the sink, before the first frame: it saw every result
    assert_eq!(fin["ok"], frames, "{fin}");
    assert_eq!(fin["view_missed"], 0, "{fin}");
    assert_eq!(fin["cycle"], CYCLES as u64 - 1, "{fin}");
    assert!(fin["alarms"].is_array(), "{fin}");
    assert!(fin["frames_per_s"].is_number(), "{fin}");
    std::thread::sleep(Duration::from_millis(500));
    assert!(
        run.child.try_wait().unwrap().is_none(),
        "the launcher exited after the end of stream; the view should stay up"
    );
    let kids = children_of(launcher);
    let names: Vec<&str> = kids.iter().map(|(_, c)| c.as_str()).collect();
    assert_eq!(names, ["mv-view"], "children after the end");
    let view_pid = kids[0].0;

    let dom = timed("chromium --dump-dom (complete)", || chromium_dump_dom(&url));
    let (dom_cycle, dom_pp) = dom_latest_pp(&dom);
    assert_eq!(dom_cycle, CYCLES as u64 - 1);
    assert_eq!(
        Some(dom_pp),
        fin["pp_deg"].as_f64(),
        "the page's latest p-p differs from /api/state"
    );
    // the same number as the sink wrote (one message, two subscribers)
    let h = read_harmonics(&out);
    let last = find_harmonic(&h, CYCLES as u64 - 1, 1).expect("last cycle in harmonics.csv");
    let csv_pp = last.pp_deg.expect("an empty p-p in harmonics.csv");
    // harmonics.csv holds 6 decimals
    assert!(
        (csv_pp - dom_pp).abs() <= 5.1e-7,
        "view {dom_pp} vs harmonics.csv {csv_pp}"
    );

    // the page and what it loads reference nothing outside the server
    for r in references(&dom) {
        assert!(
            !(r.starts_with("http:") || r.starts_with("https:") || r.starts_with("//"))
                || r.starts_with(&url),
            "the page references {r}"
        );
    }
    let (st, page) = http_request(&addr, "GET", "/").unwrap();
    assert_eq!(st, 200);
    let page = String::from_utf8(page).unwrap();
    for r in references(&page) {
        assert!(r.starts_with('/'), "the page references {r}");
        let (st, body) = http_request(&addr, "GET", &r).unwrap();
        assert_eq!(st, 200, "GET {r}");
        let text = String::from_utf8_lossy(&body);
        for quoted in [
            "\"http",
            "'http",
            "`http",
            "url(http",
            "url(\"http",
            "url('http",
        ] {
            assert!(!text.contains(quoted), "{r} references {quoted}...");
        }
    }

    // read-only
    for m in ["POST", "PUT", "DELETE"] {
        let (st, _) = http_request(&addr, m, "/api/state").unwrap();
        assert_eq!(st, 405, "{m} /api/state");
    }

    // a screenshot for a person to look at
    let shot = test_artifacts_dir().join("live_view.png");
    let _ = std::fs::remove_file(&shot);
    timed("chromium --screenshot", || {
        chromium_screenshot(&url, &shot, 1280, 900)
    });
    let img = image::open(&shot)
        .unwrap_or_else(|e| panic!("{}: {e}", shot.display()))
        .to_luma8();
    assert_eq!(img.dimensions(), (1280, 900));
    let distinct: std::collections::BTreeSet<u8> = img.pixels().map(|p| p.0[0]).collect();
    assert!(
        distinct.len() > 32,
        "the screenshot looks blank ({} gray levels)",
        distinct.len()
    );
    println!("screenshot: {}", shot.display());

    // Ctrl-C ends the view; the run's own outcome is the exit code (every frame measured)
    let st = Command::new("kill")
        .args(["-INT", &launcher.to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let o = wait_with_timeout(run, Duration::from_secs(15)).unwrap_or_else(|e| panic!("{e:#}"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{}", describe(&o));
    assert!(err.contains(&format!("live view: {url}")), "{err}");
    assert!(
        !alive(view_pid),
        "mv-view {view_pid} still runs after the launcher exited"
    );
    assert!(
        http_request(&addr, "GET", "/api/state").is_err(),
        "the view still answers after SIGINT"
    );
}

/// A pipeline failure (the estimator killed) still ends the run with exit 2, naming it,
/// and stops the live view with the others.
#[test]
fn pipeline_failure_stops_the_live_view() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    synth(&rec_dir, small(sinusoid_cycles(30)), Format::Png);
    let addr = format!("127.0.0.1:{}", free_port());
    let mut args = run_args(&rec_dir.join("frames"), &rec_dir, PHASES, &out);
    args.extend(["--roi-size", "32", "--fps", "40", "--live", &addr].map(String::from));
    let mut run = spawn_microvision(&args);
    let launcher = run.id();
    let _guard = KillOnPanic(launcher);
    wait_for(
        &mut run,
        &addr,
        Duration::from_secs(90),
        "a completed cycle",
        |v| v["cycle"].is_u64(),
    );
    let kids = children_of(launcher);
    let pid_of = |name: &str| {
        kids.iter()
            .find(|(_, c)| c == name)
            .unwrap_or_else(|| panic!("no {name} among {kids:?}"))
            .0
    };
    let (estimator, view) = (pid_of("mv-estimator"), pid_of("mv-view"));
    let st = Command::new("kill")
        .args(["-9", &estimator.to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let killed = Instant::now();
    let o = wait_with_timeout(run, Duration::from_secs(20)).unwrap_or_else(|e| panic!("{e:#}"));
    println!(
        "exit {:?} {:.2} s after the kill",
        o.status.code(),
        killed.elapsed().as_secs_f64()
    );
    assert_eq!(o.status.code(), Some(2), "{}", describe(&o));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("mv-estimator"),
        "the failure does not name the estimator: {}",
        describe(&o)
    );
    assert!(!alive(view), "mv-view {view} outlived the failed run");
    assert!(
        killed.elapsed() < Duration::from_secs(5),
        "the run took {:?} to end after the kill",
        killed.elapsed()
    );
}

/// A live address that cannot be bound (taken) or parsed fails the run before any frame
/// is read, naming the address.
#[test]
fn unusable_live_address_fails_before_the_run() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    synth(&rec_dir, small(sinusoid_cycles(2)), Format::Png);
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    for (live, want) in [
        (addr.as_str(), format!("cannot listen on {addr}")),
        ("no-port-here", "--live \"no-port-here\"".to_string()),
    ] {
        let out = tmp.path().join(format!("out-{}", live.len()));
        let mut args = run_args(&rec_dir.join("frames"), &rec_dir, PHASES, &out);
        args.extend(["--live".to_string(), live.to_string()]);
        let t = Instant::now();
        let o = run_microvision_timeout(&args, Duration::from_secs(30));
        assert_eq!(o.status.code(), Some(2), "--live {live}: {}", describe(&o));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(&want), "--live {live}: no {want:?} in\n{err}");
        assert!(
            !out.join("rotation.csv").exists(),
            "--live {live}: the pipeline ran anyway"
        );
        println!(
            "--live {live}: exit 2 in {:.2} s",
            t.elapsed().as_secs_f64()
        );
    }
    drop(taken);
}
