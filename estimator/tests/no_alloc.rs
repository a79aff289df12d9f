#![allow(unsafe_code)] // a counting GlobalAlloc needs unsafe impl; test only
//! The per-frame path allocates nothing at steady state: a counting global allocator
//! around `FrameEstimator::estimate` (both modes, warm start, on the estimator's worker
//! threads: the counter sees every thread).

use estimator::image::Image;
use estimator::plan::{FrameEstimator, Mode, Settings, Status};
use estimator::roi::RoiLayout;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};
use synth::{Recording, Scenario, SynthConfig};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

// JUSTIFICATION: a test-only allocator that delegates to the system allocator, only counting calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn estimate_does_not_allocate_at_steady_state() {
    // Each mode on a pool of its own, as in a run (one plan per process): rayon's work
    // queues adapt their buffers once after a burst of tasks (the plan's period search),
    // which would otherwise show up in the next mode's frames.
    for mode in [Mode::Iterative, Mode::Thesis] {
        let pool = rayon::ThreadPoolBuilder::new().build().unwrap();
        pool.install(|| check(mode));
    }
}

fn check(mode: Mode) {
    let rec = Recording::new(SynthConfig {
        width: 320,
        height: 240,
        scenario: Scenario::sinusoid(),
        ..SynthConfig::default()
    })
    .unwrap();
    let (w, h) = (rec.width(), rec.height());
    let frames: Vec<Vec<u16>> = (0..6).map(|i| rec.render_frame(i)).collect();
    let m = rec.mask();
    let mask = Image {
        width: w,
        height: h,
        data: m.iter().map(|&v| v as f32).collect(),
    };
    let layout = RoiLayout::from_mask(&mask, 32, std::path::Path::new("mask")).unwrap();
    let bg = Image::from_u16(w, h, w, &rec.background());
    let reference = Image::from_u16(w, h, w, &frames[0]);
    let mut fe = FrameEstimator::new(
        &reference,
        layout,
        Some(&bg),
        Some(&mask),
        Settings {
            mode,
            ..Settings::default()
        },
    )
    .unwrap();
    // warm up (first calls may size scratch buffers)
    for f in &frames[..3] {
        assert_eq!(fe.estimate(f, w, 10).status, Status::Ok);
    }
    let before = ALLOCS.load(Ordering::Relaxed);
    for (k, f) in frames.iter().enumerate().skip(3) {
        if k % 2 == 0 {
            // the direct start of a strobed run (from a pose 0.05 px off: confirmed)
            let e = fe.estimate(f, w, 10);
            fe.set_phase_warm_start(e.angle_deg, [e.tx_px + 0.05, e.ty_px]);
        }
        assert_eq!(fe.estimate(f, w, 10).status, Status::Ok);
    }
    let n = ALLOCS.load(Ordering::Relaxed) - before;
    assert_eq!(n, 0, "{mode:?}: {n} allocations in 3 steady-state frames");
}
