//! The view's process loop over real iceoryx2 services, with this test playing estimator
//! and sink: the view waits for the sink before it subscribes, shows what is published, ends
//! the stream as the estimator says, keeps serving, and stops on the shutdown flag.

use iceoryx2::prelude::BackpressureStrategy;
use iceoryx2::service::port_factory::PortFactory as _;
use shared::services;
use shared::wire::{EstimateMsg, HarmonicsMsg, estimate_kind, harmonics_kind};
use std::io::{Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

const RUN: u64 = 77;

fn get(port: u16, path: &str) -> serde_json::Value {
    let mut c = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(
        c,
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut s = String::new();
    c.read_to_string(&mut s).unwrap();
    assert!(s.starts_with("HTTP/1.1 200"), "{s}");
    let body = s.split("\r\n\r\n").nth(1).unwrap();
    serde_json::from_str(body).unwrap()
}

fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
    let t = Instant::now();
    while !done() {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "no {what} within 10 s"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn view_follows_a_run_and_serves_after_its_end() {
    static SHUTDOWN: AtomicBool = AtomicBool::new(false);
    let pipeline = format!("viewtest-{}", std::process::id());
    let cfg = shared::Config {
        phases: 4,
        window_cycles: 2,
        ..Default::default()
    };
    let addr = view::ListenAddr::parse("127.0.0.1:0").unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let p = pipeline.clone();
    let view = std::thread::spawn(move || {
        view::run(&cfg, &p, RUN, &addr, &SHUTDOWN, |a| {
            tx.send(a.port()).unwrap()
        })
    });
    let port = rx
        .recv_timeout(Duration::from_secs(10))
        .expect("the view never listened");
    assert_eq!(get(port, "/api/state")["end_state"], "waiting");

    // the estimator's side
    let node = services::create_node("mv-estimator", &pipeline).unwrap();
    let est = services::open_estimates(&node, &pipeline).unwrap();
    let harm = services::open_harmonics(&node, &pipeline).unwrap();
    // the view must not be the first subscriber (the estimator would start without the sink)
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(est.dynamic_config().number_of_subscribers(), 0);
    // the sink's side
    let sink = services::create_node("mv-sink", &pipeline).unwrap();
    let _sink_est = services::open_estimates(&sink, &pipeline)
        .unwrap()
        .subscriber_builder()
        .create()
        .unwrap();
    let _sink_harm = services::open_harmonics(&sink, &pipeline)
        .unwrap()
        .subscriber_builder()
        .create()
        .unwrap();
    wait_until("view subscription", || {
        est.dynamic_config().number_of_subscribers() == 2
            && harm.dynamic_config().number_of_subscribers() == 2
    });

    let ep = est
        .publisher_builder()
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .unwrap();
    let hp = harm
        .publisher_builder()
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .unwrap();
    std::thread::sleep(Duration::from_millis(50)); // let the subscribers attach (iceoryx2 #923)
    for seq in 0..8u64 {
        ep.send_copy(EstimateMsg {
            run_id: RUN,
            sequence: seq,
            cycle: seq / 4,
            phase: (seq % 4) as u32,
            phases: 4,
            angle_deg: 0.01 * seq as f64,
            angle_se_deg: 0.001,
            ..Default::default()
        })
        .unwrap();
        if seq % 4 == 3 {
            let mut h = HarmonicsMsg {
                run_id: RUN,
                kind: harmonics_kind::CYCLE,
                cycle: seq / 4,
                count: 1,
                phases: 4,
                ..Default::default()
            };
            h.pp_deg[0] = 0.4 + 0.01 * (seq / 4) as f64;
            h.pp_se_deg[0] = 0.0005;
            h.phase_deg[0] = 12.5;
            hp.send_copy(h).unwrap();
        }
    }
    ep.send_copy(EstimateMsg {
        run_id: RUN,
        kind: estimate_kind::END_OF_STREAM,
        sequence: 8,
        ..Default::default()
    })
    .unwrap();

    let mut s = serde_json::Value::Null;
    wait_until("the end of stream in /api/state", || {
        s = get(port, "/api/state");
        s["end_state"] == "complete" && s["cycle"] == 1
    });
    assert_eq!(s["frames"], 8, "{s}");
    assert_eq!(s["ok"], 8, "{s}");
    assert_eq!(s["view_missed"], 0, "{s}");
    assert_eq!(s["pp_deg"], 0.4 + 0.01, "{s}"); // exactly the value sent
    assert_eq!(s["phase_deg"], 12.5, "{s}");
    let w = get(port, "/api/waveform");
    assert_eq!(w["cycle"], 1, "{w}");
    assert_eq!(w["angle_deg"][3], 0.07, "{w}");
    assert_eq!(w["window_cycles"], 2, "{w}");

    // the estimator goes away after its end of stream: the state stays "complete"
    drop((ep, hp, est, harm, node));
    std::thread::sleep(Duration::from_millis(400));
    assert_eq!(get(port, "/api/state")["end_state"], "complete");
    assert!(!view.is_finished(), "the view ended on its own");

    SHUTDOWN.store(true, Ordering::Relaxed);
    let report = view.join().unwrap().unwrap();
    assert_eq!((report.end_state.as_str(), report.frames), ("complete", 8));
}
