//! SIGKILL one process (producer, estimator or sink) mid-run: the launcher fails fast naming
//! it, its other children go, and the results written so far are complete and consistent.

use std::process::Command;
use std::time::{Duration, Instant};
use synth::{Format, Scenario};
use tests::*;

const PHASES: u64 = 16;

#[test]
fn killed_producer_fails_the_run_and_keeps_results() {
    kill_mid_run("mv-producer");
}

#[test]
fn killed_estimator_fails_the_run_and_keeps_results() {
    kill_mid_run("mv-estimator");
}

#[test]
fn killed_sink_fails_the_run_and_keeps_results() {
    kill_mid_run("mv-sink");
}

fn kill_mid_run(victim: &str) {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    let cfg = small(sinusoid_cycles(40));
    timed("synth 320x240 sinusoid x40", || {
        synth(&rec_dir, cfg, Format::Png)
    });
    let mut args = run_args(&rec_dir.join("frames"), &rec_dir, PHASES as u32, &out);
    args.extend(["--roi-size", "32", "--fps", "50"].map(String::from));
    let run = spawn_microvision(&args);
    let launcher = run.id();

    let t0 = Instant::now();
    while rotation_rows_so_far(&out) <= 2 * PHASES as usize + 4 {
        if t0.elapsed() > Duration::from_secs(60) {
            let o = wait_with_timeout(run, Duration::from_secs(1));
            panic!("rotation.csv never got 2 cycles of rows: {o:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let kids = children_of(launcher);
    println!("launcher {launcher} children: {kids:?}");
    let producer = kids
        .iter()
        .find(|(_, c)| c == victim)
        .unwrap_or_else(|| panic!("no {victim} child of {launcher}: {kids:?}"))
        .0;
    let others: Vec<(u32, String)> = kids
        .iter()
        .filter(|(p, _)| *p != producer)
        .cloned()
        .collect();
    let rows_at_kill = rotation_rows_so_far(&out);
    let st = Command::new("kill")
        .args(["-9", &producer.to_string()])
        .status()
        .unwrap();
    assert!(st.success(), "kill -9 {producer} failed");
    let killed = Instant::now();
    println!("killed {victim} {producer} with {rows_at_kill} rows in rotation.csv");

    let o = wait_with_timeout(run, Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e:#}"));
    let exit_after = killed.elapsed().as_secs_f64();
    println!(
        "launcher exited {:?} {exit_after:.2} s after the kill\n{}",
        o.status.code(),
        describe(&o)
    );
    assert!(
        !o.status.success(),
        "launcher exited 0 after {victim} was killed"
    );
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains(&format!("{victim} failed")),
        "the launcher's message does not name {victim}: {stderr}"
    );
    // the README's promise: every peer's death ends the run within 2 s (plus the poll)
    assert!(
        exit_after <= 2.5,
        "launcher took {exit_after:.2} s to exit after {victim} died"
    );
    std::thread::sleep(Duration::from_millis(200));
    let alive_now: Vec<_> = others.iter().filter(|(p, _)| alive(*p)).cloned().collect();
    for (p, _) in &alive_now {
        let _ = Command::new("kill").args(["-9", &p.to_string()]).status();
    }
    assert!(
        alive_now.is_empty(),
        "still running after the launcher exited: {alive_now:?}"
    );

    let rows = read_rotation(&out);
    let h = read_harmonics(&out);
    println!(
        "after the kill: {} rotation rows (had {rows_at_kill} at the kill), {} harmonics rows",
        rows.len(),
        h.len()
    );
    assert!(rows.len() >= rows_at_kill, "rotation.csv lost rows");
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(
            r.frame, i as u64,
            "rotation.csv row {i} is frame {}",
            r.frame
        );
        if r.status == "ok" {
            assert!(
                r.angle_deg.is_some()
                    && r.tx_px.is_some()
                    && r.ty_px.is_some()
                    && r.rms_px.is_some(),
                "incomplete ok row {r:?}"
            );
        }
    }
    let last_cycle = rows.last().map(|r| r.cycle).unwrap_or(0);
    // A killed sink may die between a cycle's last row and that cycle's harmonics: that
    // cycle was not completed (in the output) before the crash.
    let checked_last = if victim == "mv-sink" {
        last_cycle.saturating_sub(1)
    } else {
        last_cycle
    };
    let mut complete = Vec::new();
    for c in 0..=checked_last {
        let n = rows
            .iter()
            .filter(|r| r.cycle == c && r.status == "ok")
            .count();
        if n as u64 == PHASES {
            complete.push(c);
            for k in 1..=3 {
                assert!(
                    find_harmonic(&h, c, k).is_some(),
                    "cycle {c} has all {PHASES} rows ok but no harmonic {k} in harmonics.csv (harmonics cycles: {:?})",
                    h.iter()
                        .map(|r| r.cycle)
                        .collect::<std::collections::BTreeSet<_>>()
                );
            }
        }
    }
    println!("complete cycles with harmonics: {complete:?}");
    assert!(
        complete.len() >= 2,
        "fewer than 2 complete cycles: {complete:?}"
    );
    let s = read_summary(&out);
    println!(
        "summary end_state {} counts {}",
        s["end_state"], s["counts"]
    );
    let end = s["end_state"].as_str().unwrap_or_default();
    match victim {
        "mv-producer" => assert!(
            end.starts_with("failed:") && end.contains("mv-producer"),
            "summary.json must say the run failed and name the dead producer, got {end:?}"
        ),
        "mv-estimator" => assert!(
            end == "peer_died: mv-estimator",
            "summary.json must name the dead estimator, got {end:?}"
        ),
        // the sink itself died: its last periodic summary stays, and must be valid JSON
        _ => assert!(!end.is_empty(), "summary.json has no end_state"),
    }
}

/// A stalled sink (SIGSTOP for 3 s, like a full disk or a hung writer) must not make the
/// estimator drop results: backpressure holds the pipeline, and after SIGCONT every frame
/// arrives, none `dropped`, and the run completes with exit 0.
#[test]
fn stalled_sink_loses_nothing() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    let cfg = small(sinusoid_cycles(20));
    let rec = synth(&rec_dir, cfg, Format::Png);
    let mut args = run_args(&rec_dir.join("frames"), &rec_dir, PHASES as u32, &out);
    args.extend(["--roi-size", "32", "--fps", "100"].map(String::from));
    let run = spawn_microvision(&args);
    let launcher = run.id();
    let t0 = Instant::now();
    while rotation_rows_so_far(&out) < PHASES as usize {
        assert!(t0.elapsed() < Duration::from_secs(60), "no rows after 60 s");
        std::thread::sleep(Duration::from_millis(20));
    }
    let sink = children_of(launcher)
        .into_iter()
        .find(|(_, c)| c == "mv-sink")
        .expect("mv-sink child")
        .0;
    Command::new("kill")
        .args(["-STOP", &sink.to_string()])
        .status()
        .unwrap();
    let rows_stopped = rotation_rows_so_far(&out);
    std::thread::sleep(Duration::from_secs(3));
    Command::new("kill")
        .args(["-CONT", &sink.to_string()])
        .status()
        .unwrap();
    println!("sink stopped for 3 s at {rows_stopped} rows");
    let o = wait_with_timeout(run, Duration::from_secs(120)).unwrap_or_else(|e| panic!("{e:#}"));
    assert!(o.status.success(), "{}", describe(&o));
    let rows = read_rotation(&out);
    assert_eq!(rows.len(), rec.frame_count());
    let not_ok: Vec<_> = rows.iter().filter(|r| r.status != "ok").collect();
    assert!(
        not_ok.is_empty(),
        "rows lost or not ok after a stalled sink: {not_ok:?}"
    );
    assert_eq!(
        read_harmonics(&out).len(),
        20 * 3,
        "every cycle's harmonics"
    );
}

/// After a crashed run (every process SIGKILLed, stale shared memory left behind), a new run
/// starts cleanly and completes.
#[test]
fn a_new_run_after_a_crash_starts_cleanly() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let cfg = small(Scenario::calibration());
    synth(&rec_dir, cfg, Format::Png);
    let mut args = run_args(
        &rec_dir.join("frames"),
        &rec_dir,
        1,
        &tmp.path().join("crashed"),
    );
    // rows must appear while the run is going: no frames held at the start to learn the
    // static layer from (this recording has fewer frames than are held)
    args.extend(["--roi-size", "32", "--fps", "5", "--no-static-layer"].map(String::from));
    let run = spawn_microvision(&args);
    let launcher = run.id();
    let t0 = Instant::now();
    while children_of(launcher).len() < 3 || rotation_rows_so_far(&tmp.path().join("crashed")) < 2 {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "crashed run never started"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let kids = kill_children(launcher);
    Command::new("kill")
        .args(["-9", &launcher.to_string()])
        .status()
        .unwrap();
    let _ = wait_with_timeout(run, Duration::from_secs(10));
    println!("crashed run: killed {kids:?} and the launcher");
    let mut args = run_args(
        &rec_dir.join("frames"),
        &rec_dir,
        1,
        &tmp.path().join("fresh"),
    );
    args.extend(["--roi-size", "32"].map(String::from));
    let o = run_microvision_timeout(&args, Duration::from_secs(60));
    assert!(o.status.success(), "run after a crash: {}", describe(&o));
    assert_eq!(read_rotation(&tmp.path().join("fresh")).len(), 11);
}

/// Ctrl-C (SIGINT to the launcher, forwarded to its children) stops all three cleanly: exit
/// 130, every frame the estimator measured has its row, and summary.json says interrupted.
#[test]
fn interrupt_stops_cleanly_with_every_result_written() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    let cfg = small(sinusoid_cycles(10));
    synth(&rec_dir, cfg, Format::Png);
    let mut args = run_args(&rec_dir.join("frames"), &rec_dir, PHASES as u32, &out);
    args.extend(["--roi-size", "32", "--fps", "100", "--loop"].map(String::from));
    let run = spawn_microvision(&args);
    let launcher = run.id();
    let t0 = Instant::now();
    while rotation_rows_so_far(&out) < 3 * PHASES as usize {
        assert!(t0.elapsed() < Duration::from_secs(60), "no rows after 60 s");
        std::thread::sleep(Duration::from_millis(20));
    }
    Command::new("kill")
        .args(["-INT", &launcher.to_string()])
        .status()
        .unwrap();
    let o = wait_with_timeout(run, Duration::from_secs(20)).unwrap_or_else(|e| panic!("{e:#}"));
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    println!("{}", describe(&o));
    assert_eq!(o.status.code(), Some(130), "{}", describe(&o));
    let measured: usize = err
        .lines()
        .find_map(|l| {
            l.strip_prefix("mv-estimator: ")?
                .split(' ')
                .next()?
                .parse()
                .ok()
        })
        .unwrap_or_else(|| panic!("no estimator count in: {err}"));
    let rows = read_rotation(&out);
    assert_eq!(
        rows.len(),
        measured,
        "rows vs frames the estimator measured"
    );
    assert!(rows.iter().all(|r| r.status == "ok"));
    let s = read_summary(&out);
    assert_eq!(
        s["end_state"].as_str(),
        Some("interrupted"),
        "summary {s}\n{}",
        describe(&o)
    );
}

/// A peer that hangs without dying (SIGSTOP) is noticed by the launcher's heartbeat watchdog:
/// the run ends with exit 2 within the stall timeout plus the 2 s stop, naming the stuck
/// process, and rotation.csv stays a valid prefix of the run.
#[test]
fn stopped_estimator_is_named_as_stuck() {
    stop_mid_run("mv-estimator");
}

#[test]
fn stopped_sink_is_named_as_stuck() {
    stop_mid_run("mv-sink");
}

#[test]
fn stopped_producer_is_named_as_stuck() {
    stop_mid_run("mv-producer");
}

fn stop_mid_run(victim: &str) {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    synth(&rec_dir, small(sinusoid_cycles(40)), Format::Png);
    let mut args = run_args(&rec_dir.join("frames"), &rec_dir, PHASES as u32, &out);
    args.extend(["--roi-size", "32", "--fps", "50", "--stall-timeout", "2"].map(String::from));
    let run = spawn_microvision(&args);
    let launcher = run.id();
    let t0 = Instant::now();
    while rotation_rows_so_far(&out) <= PHASES as usize {
        assert!(t0.elapsed() < Duration::from_secs(60), "no rows after 60 s");
        std::thread::sleep(Duration::from_millis(20));
    }
    let kids = children_of(launcher);
    let pid = kids
        .iter()
        .find(|(_, c)| c == victim)
        .unwrap_or_else(|| panic!("no {victim} child: {kids:?}"))
        .0;
    let st = Command::new("kill")
        .args(["-STOP", &pid.to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let stopped = Instant::now();
    let o = wait_with_timeout(run, Duration::from_secs(30));
    // never leave a stopped process behind, whatever happened
    let _ = Command::new("kill").args(["-9", &pid.to_string()]).status();
    let o = o.unwrap_or_else(|e| panic!("{e:#}"));
    let after = stopped.elapsed().as_secs_f64();
    let stderr = String::from_utf8_lossy(&o.stderr);
    println!(
        "launcher exited {:?} {after:.2} s after SIGSTOP of {victim}\n{stderr}",
        o.status.code()
    );
    assert_eq!(o.status.code(), Some(2), "{}", describe(&o));
    assert!(
        stderr.contains(&format!("{victim} is stuck")),
        "the launcher must name the stuck {victim}: {stderr}"
    );
    for other in ["mv-producer", "mv-estimator", "mv-sink"] {
        if other != victim {
            assert!(
                !stderr.contains(&format!("{other} is stuck")),
                "{other} blamed for {victim}'s stall: {stderr}"
            );
        }
    }
    assert!(
        after <= 2.0 + 2.0 + 1.0,
        "{after:.2} s from SIGSTOP to exit (timeout 2 s + stop 2 s)"
    );
    std::thread::sleep(Duration::from_millis(200));
    let left: Vec<_> = kids.iter().filter(|(p, _)| alive(*p)).cloned().collect();
    for (p, _) in &left {
        let _ = Command::new("kill").args(["-9", &p.to_string()]).status();
    }
    assert!(left.is_empty(), "still running: {left:?}");
    let rows = read_rotation(&out);
    assert!(
        rows.len() > PHASES as usize,
        "rows written before the stall are kept"
    );
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(
            r.frame, i as u64,
            "rotation.csv row {i} is frame {}",
            r.frame
        );
    }
}
