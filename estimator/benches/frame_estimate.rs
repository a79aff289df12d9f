//! Per-frame estimation time at 320x240 (32-px ROIs), 640x480 and 1534x1024 (64-px ROIs)
//! tiling the moving part, on 1 thread and on every core,
//! beside a plain pass that reads the same ROI pixels once. Consecutive frames of a
//! sinusoid, each warm-started from the previous estimate (another phase: the coarse stage
//! runs every frame, unlike a strobed run's steady state in the `stages` bench).
//!
//!     cargo bench -p estimator --bench frame_estimate
//!
//! Report the ratio estimate / plain pass from one run.

use criterion::{Criterion, criterion_group, criterion_main};
use estimator::image::Image;
use estimator::plan::{FrameEstimator, Settings};
use estimator::roi::RoiLayout;
use std::hint::black_box;
use synth::{Recording, Scenario, SynthConfig};

fn setup(
    w: u32,
    h: u32,
    roi: usize,
    settings: Settings,
) -> (FrameEstimator, Vec<Vec<u16>>, RoiLayout) {
    let rec = Recording::new(SynthConfig {
        width: w,
        height: h,
        scenario: Scenario::sinusoid(),
        supersample: 2,
        ..SynthConfig::default()
    })
    .expect("valid synthetic config");
    let (w, h) = (rec.width(), rec.height());
    let frames: Vec<Vec<u16>> = (0..4).map(|i| rec.render_frame(i)).collect();
    let m = rec.mask();
    let mask = Image {
        width: w,
        height: h,
        data: m.iter().map(|&v| v as f32).collect(),
    };
    let layout = RoiLayout::from_mask(&mask, roi, std::path::Path::new("mask")).expect("ROIs fit");
    let reference = Image::from_u16(w, h, w, &frames[0]);
    let fe =
        FrameEstimator::new(&reference, layout.clone(), None, Some(&mask), settings).expect("plan");
    (fe, frames, layout)
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("frame");
    g.sample_size(10);
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    for (w, h, roi) in [(320u32, 240u32, 32usize), (640, 480, 64), (1534, 1024, 64)] {
        let (mut fe, frames, layout) = setup(w, h, roi, Settings::default());
        let (mut thesis, _, _) = setup(
            w,
            h,
            roi,
            Settings {
                mode: estimator::plan::Mode::Thesis,
                ..Settings::default()
            },
        );
        let width = w as usize;
        for threads in [1, cores] {
            // each iteration enters the pool (a few us: part of what a run pays per frame)
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("thread pool");
            let mut k = 1;
            let name = format!("estimate_{w}x{h}_{}rois_{threads}thr", layout.rois.len());
            g.bench_function(name, |b| {
                b.iter(|| {
                    k = k % 3 + 1; // frames 1, 2, 3, 1, ... (warm start from the previous one)
                    pool.install(|| black_box(fe.estimate(&frames[k], width, 10)))
                })
            });
        }
        let mut k2 = 1;
        g.bench_function(format!("thesis_{w}x{h}"), |b| {
            b.iter(|| {
                k2 = k2 % 3 + 1;
                black_box(thesis.estimate(&frames[k2], width, 10))
            })
        });
        g.bench_function(format!("plain_pass_{w}x{h}"), |b| {
            b.iter(|| {
                let px = &frames[1];
                let mut s = 0u64;
                for r in &layout.rois {
                    for y in r.y..r.y + r.h {
                        for &v in &px[y * width + r.x..y * width + r.x + r.w] {
                            s += v as u64;
                        }
                    }
                }
                black_box(s)
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
