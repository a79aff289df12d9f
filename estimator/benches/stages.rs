//! Per-stage time of the per-frame estimate (prepare + flat field, spline prefilter,
//! pyramid, coarse stage, fine sweeps with the rigid fits, period check), median and p99
//! over consecutive frames of a sinusoid at 320x240 (32-px ROIs), 640x480 and 1534x1024
//! (64-px ROIs), warm-started as in a run, without and with the static layer learnt from
//! the first cycle as the pipeline does (`layer`; `learn ms` is that step's time, and the
//! line below a `layer on` row splits it: its learning frames' stages, summed). A plain
//! table on stdout (a bench binary: the stages are timed inside one call, which criterion
//! cannot split). `sweeps` is the fine sweeps per frame, `steps` the Gauss-Newton steps per
//! ROI and frame (a converged ROI sits out the later sweeps).
//!
//!     cargo bench -p estimator --bench stages
//!
//! `MV_STAGES_SIZES=1534x1024` (comma-separated) measures those frame sizes only.

use estimator::image::Image;
use estimator::plan::{FrameEstimator, Settings, StageTimes, Status};
use estimator::roi::RoiLayout;
use std::time::Instant;
use synth::{Recording, Scenario, SynthConfig};

/// Phases per cycle of the synthetic sinusoid.
const PHASES: usize = 16;

fn quantiles(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.99))
}

/// Two passes over the frames (the first warms caches and the warm start); the second's
/// stage times, whole-frame times (us) and fine sweeps.
fn run(
    fe: &mut FrameEstimator,
    frames: &[Vec<u16>],
    width: usize,
) -> (Vec<StageTimes>, Vec<f64>, usize) {
    let mut stages = Vec::new();
    let mut whole = Vec::new();
    let mut sweeps = 0usize;
    // warm-started as in a run: from the same phase of the last cycle once there is one
    let mut phase_pose: [Option<(f64, [f64; 2])>; PHASES] = [None; PHASES];
    for pass in 0..2 {
        for (k, f) in frames.iter().enumerate().skip(1) {
            if let Some((angle, t)) = phase_pose[k % PHASES] {
                fe.set_phase_warm_start(angle, t);
            }
            let t = Instant::now();
            let e = fe.estimate(f, width, 10);
            phase_pose[k % PHASES] = Some((e.angle_deg, [e.tx_px, e.ty_px]));
            let us = t.elapsed().as_secs_f64() * 1e6;
            assert_eq!(e.status, Status::Ok, "{e:?}");
            if pass == 1 {
                whole.push(us);
                stages.push(fe.stage_times());
                sweeps += e.iterations;
            }
        }
    }
    (stages, whole, sweeps)
}

fn main() {
    // `cargo bench` passes --bench; no argument is read (MV_STAGES_SIZES: see above)
    let frames_per_size = 48;
    println!(
        "{:>3} {:>10} {:>5} {:>5} | {:>15} {:>15} {:>15} {:>15} {:>15} {:>15} | {:>17} | {:>6} {:>5} | {:>7} | {:>8}",
        "thr",
        "frame",
        "rois",
        "layer",
        "prepare",
        "prefilter",
        "pyramid",
        "coarse",
        "fine+fit",
        "periods",
        "whole p50/p99 us",
        "sweeps",
        "steps",
        "plan ms",
        "learn ms"
    );
    let threads = [
        1,
        std::thread::available_parallelism().map_or(1, |n| n.get()),
    ];
    let only = std::env::var("MV_STAGES_SIZES").ok();
    for (w, h, roi) in [(320u32, 240u32, 32usize), (640, 480, 64), (1534, 1024, 64)] {
        if only
            .as_deref()
            .is_some_and(|o| !o.split(',').any(|s| s.trim() == format!("{w}x{h}")))
        {
            continue;
        }
        let rec = Recording::new(SynthConfig {
            width: w,
            height: h,
            scenario: Scenario::sinusoid(),
            supersample: 1,
            ..SynthConfig::default()
        })
        .expect("valid synthetic config");
        let (wu, hu) = (rec.width(), rec.height());
        let frames: Vec<Vec<u16>> = (0..frames_per_size.min(rec.frame_count()))
            .map(|i| rec.render_frame(i))
            .collect();
        let mask = Image {
            width: wu,
            height: hu,
            data: rec.mask().iter().map(|&v| v as f32).collect(),
        };
        let layout =
            RoiLayout::from_mask(&mask, roi, std::path::Path::new("mask")).expect("ROIs fit");
        let n = layout.rois.len();
        let reference = Image::from_u16(wu, hu, wu, &frames[0]);
        for (nt, layer) in threads.iter().flat_map(|&nt| [(nt, false), (nt, true)]) {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(nt)
                .build()
                .expect("thread pool");
            let t_plan = Instant::now();
            let mut fe = pool.install(|| {
                FrameEstimator::new(
                    &reference,
                    layout.clone(),
                    None,
                    Some(&mask),
                    Settings::default(),
                )
                .expect("plan")
            });
            let plan_ms = t_plan.elapsed().as_secs_f64() * 1e3;
            let t_learn = Instant::now();
            if layer {
                let held: Vec<(&[u16], usize)> =
                    frames[..PHASES].iter().map(|f| (&f[..], wu)).collect();
                pool.install(|| fe.learn_static(&held, 10))
                    .expect("the in-focus substrate is separated");
            }
            let learn_ms = t_learn.elapsed().as_secs_f64() * 1e3;
            let (stages, whole, sweeps) = pool.install(|| run(&mut fe, &frames, wu));
            let col = |f: fn(&StageTimes) -> f64| {
                let (p50, p99) = quantiles(stages.iter().map(f).collect());
                format!("{p50:>7.0}/{p99:<7.0}")
            };
            let mean_sweeps = sweeps as f64 / whole.len() as f64;
            // Gauss-Newton steps per ROI and frame (a converged ROI skips the later sweeps)
            let steps = stages.iter().map(|s| s.roi_steps).sum::<usize>() as f64
                / (stages.len() * n) as f64;
            let (p50, p99) = quantiles(whole);
            println!(
                "{nt:>3} {:>10} {n:>5} {:>5} | {:>15} {:>15} {:>15} {:>15} {:>15} {:>15} | {p50:>8.0}/{p99:<8.0} | {mean_sweeps:>6.2} {steps:>5.2} | {plan_ms:>7.1} | {learn_ms:>8.1}",
                format!("{w}x{h}"),
                if layer { "on" } else { "off" },
                col(|s| s.prepare_us),
                col(|s| s.prefilter_us),
                col(|s| s.pyramid_us),
                col(|s| s.coarse_us),
                col(|s| s.fine_us),
                col(|s| s.periods_us),
            );
            if layer {
                // start-up: the learning frames' stages, summed over them (ms)
                let l = fe.learned_times();
                let staged = l.total_us();
                println!(
                    "    learning {PHASES} frames, ms: prepare {:.1} prefilter {:.1} pyramid {:.1} coarse {:.1} fine+fit {:.1} periods {:.1}; separation and the rest {:.1}",
                    l.prepare_us / 1e3,
                    l.prefilter_us / 1e3,
                    l.pyramid_us / 1e3,
                    l.coarse_us / 1e3,
                    l.fine_us / 1e3,
                    l.periods_us / 1e3,
                    learn_ms - staged / 1e3,
                );
            }
        }
    }
}
