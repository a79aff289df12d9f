//! The estimate does not depend on the number of worker threads: the same frames measured
//! on pools of 1, 2 and 3 threads give bit-identical results (every field of every frame,
//! and every ROI's translation), in both modes, with a background and flat field; in the
//! iterative mode with the static layer learnt from the first cycle, as the pipeline does
//! (its separation and its scale uncertainty included).

use estimator::image::Image;
use estimator::plan::{FrameEstimate, FrameEstimator, Mode, Settings};
use estimator::roi::RoiLayout;
use synth::{Recording, Scenario, SynthConfig};

/// Every number of one frame's result, as bits (NaN-safe equality).
fn bits(e: &FrameEstimate, rois: &[[f64; 2]]) -> Vec<u64> {
    let mut v: Vec<u64> = [
        e.angle_deg,
        e.angle_se_deg,
        e.tx_px,
        e.ty_px,
        e.t_se_px,
        e.rms_px,
        e.lsq_deg,
        e.wlsq_deg,
        e.period_z,
    ]
    .iter()
    .map(|x| x.to_bits())
    .collect();
    v.extend([
        e.status as u64,
        e.rois_used as u64,
        e.rois_rejected as u64,
        e.iterations as u64,
        e.attempts as u64,
    ]);
    for p in [e.pairs, e.pairs_weighted].into_iter().flatten() {
        v.extend([p.mean.to_bits(), p.se.to_bits(), p.pairs as u64]);
    }
    v.extend(rois.iter().flat_map(|t| [t[0].to_bits(), t[1].to_bits()]));
    v
}

fn measure(mode: Mode, threads: usize, rec: &Recording, frames: &[Vec<u16>]) -> Vec<Vec<u64>> {
    let (w, h) = (rec.width(), rec.height());
    let mask = Image {
        width: w,
        height: h,
        data: rec.mask().iter().map(|&v| v as f32).collect(),
    };
    let layout = RoiLayout::from_mask(&mask, 48, std::path::Path::new("mask")).unwrap();
    let bg = Image::from_u16(w, h, w, &rec.background());
    let reference = Image::from_u16(w, h, w, &frames[0]);
    let settings = Settings {
        mode,
        flat_field: true,
        background_exposures: 16,
        ..Settings::default()
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let mut fe =
            FrameEstimator::new(&reference, layout, Some(&bg), Some(&mask), settings).unwrap();
        let mut out = Vec::new();
        if mode == Mode::Iterative {
            let held: Vec<(&[u16], usize)> = frames[..16].iter().map(|f| (&f[..], w)).collect();
            let r = fe
                .learn_static(&held, 10)
                .expect("the in-focus substrate is separated");
            let u = r.scale.expect("its scale uncertainty is sized");
            assert!(u.scale_se > 0.0 && fe.scale_se() == u.scale_se);
            // the learning frames' stage times are their sums: every ok frame took at
            // least one Gauss-Newton step per ROI
            let lt = fe.learned_times();
            let rois = fe.roi_translations().len();
            assert!(
                lt.roi_steps >= r.frames * rois && lt.fine_us > 0.0 && lt.coarse_us > 0.0,
                "learning frames' times {lt:?} for {} frames of {rois} ROIs",
                r.frames
            );
            out.push(vec![u.scale_se.to_bits(), r.frames as u64]);
        }
        out.extend(frames[1..].iter().map(|f| {
            let e = fe.estimate(f, w, 10);
            bits(&e, fe.roi_translations())
        }));
        out
    })
}

#[test]
fn results_are_bit_identical_on_1_2_and_3_threads() {
    // 500x380: neither the strips of the prefilter nor the ROIs divide evenly
    let rec = Recording::new(SynthConfig {
        width: 500,
        height: 380,
        scenario: Scenario::sinusoid(),
        supersample: 1,
        ..SynthConfig::default()
    })
    .unwrap();
    let frames: Vec<Vec<u16>> = (0..20).map(|i| rec.render_frame(i)).collect();
    for mode in [Mode::Iterative, Mode::Thesis] {
        let one = measure(mode, 1, &rec, &frames);
        assert!(
            one.iter().filter(|f| f.len() > 2).all(|f| f[9] == 0),
            "{mode:?}: every frame ok"
        );
        for threads in [2, 3] {
            let many = measure(mode, threads, &rec, &frames);
            for (k, (a, b)) in one.iter().zip(&many).enumerate() {
                assert_eq!(a, b, "{mode:?}, frame {}: 1 vs {threads} threads", k + 1);
            }
        }
    }
}
