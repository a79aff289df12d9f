//! Frame transport over iceoryx2 with the pipeline's own service settings
//! (`shared::services::open_frames`, backpressure): sustained throughput of 1534x1024 u16
//! frames written from memory into the loaned sample, and receive latency p50/p99 for
//! 3 KB and 3 MB frames (zero-copy: the ratio should stay near 1).
//!
//!     cargo bench -p shared --bench transport
//!
//! Publisher and subscriber are two threads of one process, each with its own node, as
//! the processes of a pipeline are.

use iceoryx2::prelude::*;
use shared::services;
use shared::wire::now_ns;
use shared::wire::{FrameHeader, flags};
use std::time::{Duration, Instant};

/// Sends `n` frames of `w x h`; returns (seconds, frames received, lost, latencies ns).
fn run(w: usize, h: usize, n: u64, paced: Option<Duration>) -> (f64, u64, u64, Vec<u64>) {
    let pipeline = format!("bench{}-{w}x{h}", std::process::id());
    let sub_pipeline = pipeline.clone();
    let receiver = std::thread::spawn(move || {
        let node = services::create_node("bench-sub", &sub_pipeline).unwrap();
        let f = services::open_frames(&node, &sub_pipeline, true).unwrap();
        let sub = f.subscriber_builder().create().unwrap();
        let (mut got, mut lost, mut expected) = (0u64, 0u64, 0u64);
        let mut lat = Vec::with_capacity(n as usize);
        loop {
            match sub.receive().unwrap() {
                Some(s) => {
                    let hd = *s.user_header();
                    if hd.flags & flags::END_OF_STREAM != 0 {
                        break;
                    }
                    lat.push(now_ns().saturating_sub(hd.timestamp_ns));
                    let px: &[u16] = s.payload();
                    std::hint::black_box(px[px.len() / 2]);
                    lost += hd.sequence - expected;
                    expected = hd.sequence + 1;
                    got += 1;
                }
                None => std::hint::spin_loop(),
            }
        }
        (got, lost, lat)
    });
    let node = services::create_node("bench-pub", &pipeline).unwrap();
    let f = services::open_frames(&node, &pipeline, true).unwrap();
    let publisher = f
        .publisher_builder()
        .initial_max_slice_len(w * h)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .unwrap();
    assert!(services::wait_for_subscribers(
        &f,
        1,
        Duration::from_secs(10)
    ));
    let frame: Vec<u16> = (0..w * h).map(|i| (i % 1024) as u16).collect();
    let t0 = Instant::now();
    for seq in 0..n {
        let mut s = publisher.loan_slice_uninit(w * h).unwrap();
        *s.user_header_mut() = FrameHeader {
            sequence: seq,
            width: w as u32,
            height: h as u32,
            stride: w as u32,
            bit_depth: 10,
            timestamp_ns: now_ns(),
            ..Default::default()
        };
        let mut s = s.write_from_slice(&frame);
        // latency = send to receive: stamp after the pixels are written
        s.user_header_mut().timestamp_ns = now_ns();
        let _ = s.send(); // a frame not delivered shows as a sequence gap
        if let Some(p) = paced {
            std::thread::sleep(p);
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    loop {
        let mut s = publisher.loan_slice_uninit(0).unwrap();
        *s.user_header_mut() = FrameHeader {
            flags: flags::END_OF_STREAM,
            sequence: n,
            ..Default::default()
        };
        if s.write_from_slice(&[]).send().unwrap_or(0) > 0 {
            break;
        }
    }
    let (got, lost, lat) = receiver.join().unwrap();
    (secs, got, lost, lat)
}

fn pct(v: &mut [u64], p: f64) -> f64 {
    v.sort_unstable();
    v[((v.len() - 1) as f64 * p) as usize] as f64 / 1000.0
}

fn main() {
    let (secs, got, lost, _) = run(1534, 1024, 3000, None);
    println!(
        "throughput 1534x1024 u16: {:.0} frames/s ({got} received, {lost} lost in sequence)",
        3000.0 / secs
    );
    let mut lats = Vec::new();
    for (w, h, name) in [(48usize, 32usize, "3 KB"), (1534, 1024, "3 MB")] {
        let (_, _, _, mut lat) = run(w, h, 2000, Some(Duration::from_micros(500)));
        let (p50, p99) = (pct(&mut lat, 0.5), pct(&mut lat, 0.99));
        println!("latency {name}: p50 {p50:.1} us, p99 {p99:.1} us (send to receive)");
        lats.push(p50);
    }
    println!("latency ratio 3 MB / 3 KB (p50): {:.2}", lats[1] / lats[0]);
}
