//! The sink process loop over real iceoryx2 services, with the estimator played by the test
//! (a thread, or a child process for the SIGKILL case).

use iceoryx2::prelude::BackpressureStrategy;
use shared::Config;
use shared::services::{
    create_node, open_estimates, open_harmonics, open_roi_state, wait_for_subscribers,
};
use shared::wire::{
    EstimateMsg, FORMAT_VERSION, HarmonicsMsg, RoiState, RoiStateMsg, estimate_kind, harmonics_kind,
};
use sink::{EndState, RunOptions, SinkError, Summary, run_with};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::time::{Duration, Instant};

const RUN: u64 = 42;

/// Sends that iceoryx2 answered with Ok(0) and were repeated.
static RETRIES: AtomicU64 = AtomicU64::new(0);

fn pipeline(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "sinktest-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

fn cfg(out: &Path) -> Config {
    Config {
        phases: 4,
        out: out.to_path_buf(),
        ..Default::default()
    }
}

fn opts() -> RunOptions {
    RunOptions {
        startup_timeout: Duration::from_secs(10),
        ..Default::default()
    }
}

fn frame(seq: u64) -> EstimateMsg {
    EstimateMsg {
        run_id: RUN,
        sequence: seq,
        phase: (seq % 4) as u32,
        phases: 4,
        cycle: seq / 4,
        angle_deg: 0.1 * (seq % 4) as f64,
        angle_se_deg: 1e-4,
        tx_px: 0.0,
        ty_px: 0.0,
        rms_px: 0.01,
        compute_us: 50.0,
        ..Default::default()
    }
}

fn summary(dir: &Path) -> Summary {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

/// The estimator side of a pipeline: node, publishers, and a wait for the sink.
struct FakeEstimator {
    est: iceoryx2::port::publisher::Publisher<shared::services::Ipc, EstimateMsg, ()>,
    harm: iceoryx2::port::publisher::Publisher<shared::services::Ipc, HarmonicsMsg, ()>,
    _node: iceoryx2::node::Node<shared::services::Ipc>,
}

impl FakeEstimator {
    fn start(pipeline: &str) -> Self {
        let node = create_node("mv-estimator", pipeline).unwrap();
        let es = open_estimates(&node, pipeline).unwrap();
        let hs = open_harmonics(&node, pipeline).unwrap();
        assert!(
            wait_for_subscribers(&es, 1, Duration::from_secs(10)),
            "no sink"
        );
        assert!(
            wait_for_subscribers(&hs, 1, Duration::from_secs(10)),
            "no sink"
        );
        let est = es
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .unwrap();
        let harm = hs
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .unwrap();
        Self {
            est,
            harm,
            _node: node,
        }
    }
    fn send(&self, m: EstimateMsg) {
        // iceoryx2 0.10 sometimes answers Ok(0) when the subscriber's queue is full, even
        // with RetryUntilDelivered (iceoryx2 0.10 under load): a careful publisher sends a copy again.
        for _ in 0..100_000 {
            if self.est.send_copy(m).unwrap() == 1 {
                return;
            }
            RETRIES.fetch_add(1, Ordering::Relaxed);
            std::thread::yield_now();
        }
        panic!("estimate {} never delivered", m.sequence);
    }
    fn send_h(&self, m: HarmonicsMsg) {
        for _ in 0..100_000 {
            if self.harm.send_copy(m).unwrap() == 1 {
                return;
            }
            RETRIES.fetch_add(1, Ordering::Relaxed);
            std::thread::yield_now();
        }
        panic!("harmonics {} never delivered", m.cycle);
    }
}

fn cycle_harmonics(cycle: u64) -> HarmonicsMsg {
    let mut h = HarmonicsMsg {
        run_id: RUN,
        cycle,
        count: 2,
        phases: 4,
        kind: harmonics_kind::CYCLE,
        ..Default::default()
    };
    h.pp_deg[0] = 0.3;
    h.pp_se_deg[0] = 1e-3;
    h.pp_deg[1] = 0.01;
    h.pp_se_deg[1] = 1e-3;
    h
}

#[test]
fn full_stream_with_gap_foreign_messages_and_end_of_stream() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let p = pipeline("full");
    let stop = AtomicBool::new(false);
    let c = cfg(&out);
    std::thread::scope(|s| {
        let sink = s.spawn(|| run_with(&c, &p, RUN, &stop, &opts()));
        let e = FakeEstimator::start(&p);
        for seq in 0..1000u64 {
            if seq == 10 || seq == 11 {
                continue; // lost in transport
            }
            e.send(frame(seq));
            if seq % 4 == 3 {
                e.send_h(cycle_harmonics(seq / 4));
            }
        }
        e.send(EstimateMsg {
            run_id: RUN + 1,
            ..frame(5)
        });
        e.send(EstimateMsg {
            format_version: FORMAT_VERSION + 1,
            run_id: RUN,
            ..frame(6)
        });
        let mut w = cycle_harmonics(249);
        w.kind = harmonics_kind::WINDOW;
        w.window_cycles = 10;
        e.send_h(w);
        e.send(EstimateMsg {
            kind: estimate_kind::END_OF_STREAM,
            run_id: RUN,
            sequence: 1002,
            ..Default::default()
        });
        let rep = sink.join().unwrap().unwrap();
        eprintln!(
            "sends repeated after Ok(0): {}",
            RETRIES.load(Ordering::Relaxed)
        );
        assert_eq!(rep.end_state, EndState::Complete);
        assert_eq!(rep.counts.frames, 1002);
        assert_eq!(rep.counts.dropped, 4); // 10, 11 and trailing 1000, 1001
        assert_eq!(rep.counts.ignored_foreign, 2);
        assert_eq!(rep.counts.cycles, 249); // cycle 2 ends on the lost frame 11
        assert_eq!(rep.counts.window_results, 1);
    });
    let s = summary(&out);
    assert_eq!(s.end_state, "complete");
    assert_eq!(s.run.pipeline, p);
    assert!(s.window.is_some());
    let rows = csv::Reader::from_path(out.join("rotation.csv"))
        .unwrap()
        .records()
        .count();
    assert_eq!(rows, 1002);
    assert!(out.join("angle_vs_phase.svg").exists());
}

/// The estimator's side of an alarm run: a p-p step of 10 SE at cycle 60 (scatter 0.6 SE),
/// ROI states sent as the estimator does (once early, then again later).
#[test]
fn alarms_run_the_command_and_the_roi_state_reaches_rois_csv() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let log = dir.path().join("alarm.log");
    let p = pipeline("alarm");
    let stop = AtomicBool::new(false);
    let c = Config {
        baseline_cycles: 20,
        on_alarm: Some(format!(
            "echo \"$MV_ALARM_CYCLE $MV_ALARM_QUANTITY $MV_ALARM_HARMONIC $MV_ALARM_DIRECTION\" >> '{}'",
            log.display()
        )),
        ..cfg(&out)
    };
    let roi_state = |sequence: u64, count: u32| {
        let mut m = RoiStateMsg {
            run_id: RUN,
            sequence,
            count,
            ..Default::default()
        };
        for (i, r) in m.rois.iter_mut().take(count as usize).enumerate() {
            *r = RoiState {
                x: 10 * i as u32,
                y: 20,
                w: 16,
                h: 16,
                sigma_f: 2.0,
                residual_px: 0.01,
                dx_px: sequence as f32 * 0.01,
                dy_px: 0.0,
                used: 1,
                _reserved: 0,
            };
        }
        m
    };
    std::thread::scope(|s| {
        let sink = s.spawn(|| run_with(&c, &p, RUN, &stop, &opts()));
        let e = FakeEstimator::start(&p);
        let node = create_node("mv-estimator-rois", &p).unwrap();
        let rois = open_roi_state(&node, &p)
            .unwrap()
            .publisher_builder()
            .create()
            .unwrap();
        for seq in 0..400u64 {
            e.send(frame(seq));
            if seq == 0 || seq == 200 {
                rois.send_copy(roi_state(seq, 6)).unwrap();
            }
            if seq == 300 {
                // another run's state is ignored
                let mut m = roi_state(seq, 2);
                m.run_id = RUN + 1;
                rois.send_copy(m).unwrap();
            }
            if seq % 4 == 3 {
                let cycle = seq / 4;
                let u = ((cycle * 7919) % 1009) as f64 / 504.5 - 1.0;
                let mut h = cycle_harmonics(cycle);
                h.pp_deg[0] = if cycle >= 60 { 0.29 } else { 0.3 } + 1e-3 * u;
                e.send_h(h);
            }
            if seq % 50 == 0 {
                // let the sink's loop turn, as a real estimator's pace does
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        e.send(EstimateMsg {
            kind: estimate_kind::END_OF_STREAM,
            run_id: RUN,
            sequence: 400,
            ..Default::default()
        });
        let rep = sink.join().unwrap().unwrap();
        assert_eq!(rep.end_state, EndState::Complete);
    });
    let s = summary(&out);
    assert_eq!(s.alarms.len(), 1, "{:?}", s.alarms);
    let a = &s.alarms[0];
    assert!((60..=62).contains(&a.cycle), "{a:?}");
    // the command ran once, with the event (the sink waits for it at the end)
    let text = std::fs::read_to_string(&log).unwrap();
    assert_eq!(text, format!("{} pp 1 down\n", a.cycle));
    let mut r = csv::Reader::from_path(out.join("rois.csv")).unwrap();
    let rows: Vec<csv::StringRecord> = r.records().map(|r| r.unwrap()).collect();
    assert_eq!(rows.len(), 6, "the latest ROI state of this run");
    assert_eq!(&rows[5][1], "50");
    assert_eq!(&rows[5][7], "2.00000", "dx of the state of frame 200");
}

#[test]
fn estimator_exiting_without_end_of_stream_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    let p = pipeline("exit");
    let stop = AtomicBool::new(false);
    let c = cfg(dir.path());
    std::thread::scope(|s| {
        let sink = s.spawn(|| run_with(&c, &p, RUN, &stop, &opts()));
        let e = FakeEstimator::start(&p);
        for seq in 0..5 {
            e.send(frame(seq));
        }
        std::thread::sleep(Duration::from_millis(100));
        let t = Instant::now();
        drop(e);
        let err = sink.join().unwrap().unwrap_err();
        assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
        assert!(matches!(err, SinkError::PeerDied { .. }), "{err}");
        assert!(err.to_string().contains("mv-estimator"), "{err}");
    });
    let s = summary(dir.path());
    assert_eq!(s.end_state, "peer_died: mv-estimator");
    assert_eq!(s.counts.frames, 5);
}

#[test]
fn estimator_that_never_appears_times_out() {
    let dir = tempfile::tempdir().unwrap();
    let p = pipeline("never");
    let stop = AtomicBool::new(false);
    let o = RunOptions {
        startup_timeout: Duration::from_millis(300),
        ..Default::default()
    };
    let err = run_with(&cfg(dir.path()), &p, RUN, &stop, &o).unwrap_err();
    assert!(matches!(err, SinkError::PeerNeverAppeared { .. }), "{err}");
    assert!(err.to_string().contains("mv-estimator"), "{err}");
    assert!(
        summary(dir.path())
            .end_state
            .starts_with("peer_died: mv-estimator")
    );
}

#[test]
fn shutdown_flag_interrupts_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let p = pipeline("stop");
    let stop = AtomicBool::new(false);
    let c = cfg(dir.path());
    std::thread::scope(|s| {
        let sink = s.spawn(|| run_with(&c, &p, RUN, &stop, &opts()));
        let e = FakeEstimator::start(&p);
        e.send(frame(0));
        std::thread::sleep(Duration::from_millis(50));
        stop.store(true, Ordering::Relaxed);
        let rep = sink.join().unwrap().unwrap();
        assert_eq!(rep.end_state, EndState::Interrupted);
        assert_eq!(rep.counts.frames, 1);
    });
    assert_eq!(summary(dir.path()).end_state, "interrupted");
}

#[test]
fn existing_results_are_refused_before_any_ipc() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("rotation.csv"), "old").unwrap();
    let stop = AtomicBool::new(false);
    let err = run_with(&cfg(dir.path()), &pipeline("refuse"), RUN, &stop, &opts()).unwrap_err();
    assert!(matches!(err, SinkError::Writer(_)), "{err}");
    assert!(err.to_string().contains(&dir.path().display().to_string()));
    assert_eq!(
        std::fs::read_to_string(dir.path().join("rotation.csv")).unwrap(),
        "old"
    );
}

/// Child-process helper for the SIGKILL test: creates the estimator node and sleeps.
#[test]
#[ignore = "helper, run by killed_estimator_is_noticed"]
fn helper_estimator_process() {
    let Ok(p) = std::env::var("MV_SINK_TEST_PIPELINE") else {
        return;
    };
    let e = FakeEstimator::start(&p);
    e.send(frame(0));
    e.send(frame(1));
    std::thread::sleep(Duration::from_secs(60));
}

#[test]
fn killed_estimator_is_noticed_within_two_seconds() {
    let dir = tempfile::tempdir().unwrap();
    let p = pipeline("kill");
    let stop = AtomicBool::new(false);
    let c = cfg(dir.path());
    let mut child = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "helper_estimator_process",
            "--ignored",
            "--nocapture",
        ])
        .env("MV_SINK_TEST_PIPELINE", &p)
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::scope(|s| {
        let sink = s.spawn(|| run_with(&c, &p, RUN, &stop, &opts()));
        // wait for the two frames to be written
        let t0 = Instant::now();
        while std::fs::read_to_string(dir.path().join("rotation.csv"))
            .map(|t| t.lines().count())
            .unwrap_or(0)
            < 3
        {
            assert!(t0.elapsed() < Duration::from_secs(20), "helper never sent");
            std::thread::sleep(Duration::from_millis(10));
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        let t = Instant::now();
        let err = sink.join().unwrap().unwrap_err();
        assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
        assert!(matches!(err, SinkError::PeerDied { .. }), "{err}");
    });
    let s = summary(dir.path());
    assert_eq!(s.end_state, "peer_died: mv-estimator");
    assert_eq!(s.counts.frames, 2);
}
