//! SIGKILL one process (producer, estimator or sink) mid-run: the launcher fails fast naming
//! it, its other children go, and the results written so far are complete and consistent.

use estimator::synth::{Format, Scenario, SynthConfig};
use std::process::Command;
use std::time::{Duration, Instant};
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
    let mut scenario = Scenario::sinusoid();
    if let Scenario::Sinusoid { cycles, .. } = &mut scenario {
        *cycles = 40; // 640 frames: 12.8 s at 50 frames/s
    }
    let cfg = SynthConfig {
        width: 320,
        height: 240,
        supersample: 2,
        scenario,
        ..SynthConfig::default()
    };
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
    assert!(
        exit_after <= 7.0,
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
