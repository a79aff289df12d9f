//! Accuracy of the estimation core against the analytic synthetic recordings (ground truth
//! rendered from the scene at each pose, never interpolated from one image).
//!
//! Run with `cargo test --release -p estimator --test accuracy -- --nocapture` to see the
//! figures quoted in the README.

use estimator::image::Image;
use estimator::plan::{FrameEstimator, Mode, Settings, Status, track_translation};
use estimator::roi::{Roi, RoiLayout};
use estimator::synth::{Pose, Recording, Scenario, SynthConfig};

fn to_image(w: usize, h: usize, px: &[u16]) -> Image {
    Image::from_u16(w, h, w, px)
}

fn mask_image(rec: &Recording) -> Image {
    let m = rec.mask();
    Image {
        width: rec.width(),
        height: rec.height(),
        data: m.iter().map(|&v| v as f32).collect(),
    }
}

fn estimator_for(rec: &Recording, settings: Settings, roi: usize) -> FrameEstimator {
    let (w, h) = (rec.width(), rec.height());
    let reference = to_image(w, h, &rec.render_frame(0));
    let mask = mask_image(rec);
    let layout = RoiLayout::from_mask(&mask, roi, std::path::Path::new("mask")).unwrap();
    let bg = to_image(w, h, &rec.background());
    FrameEstimator::new(&reference, layout, Some(&bg), Some(&mask), settings).unwrap()
}

/// Runs a recording through the estimator; returns (truth, estimate) per frame.
fn run(rec: &Recording, settings: Settings, roi: usize) -> Vec<(f64, estimator::plan::FrameEstimate)> {
    let mut fe = estimator_for(rec, settings, roi);
    let (w, h) = (rec.width(), rec.height());
    (0..rec.frame_count())
        .map(|i| {
            let px = rec.render_frame(i);
            let est = fe.estimate(&px, w, 10);
            let _ = h;
            (rec.truth(i).angle_deg, est)
        })
        .collect()
}

fn max_err_mdeg(res: &[(f64, estimator::plan::FrameEstimate)]) -> f64 {
    res.iter()
        .map(|(t, e)| {
            assert_eq!(e.status, Status::Ok, "{e:?}");
            (e.angle_deg - t).abs() * 1000.0
        })
        .fold(0.0, f64::max)
}

fn cfg(scenario: Scenario, seed: u64, noise: bool) -> SynthConfig {
    SynthConfig {
        scenario,
        seed,
        noise,
        fpn: noise,
        ..SynthConfig::default()
    }
}

#[test]
fn translation_bias_on_noise_free_rois_is_below_2_millipixels() {
    let c = SynthConfig {
        noise: false,
        fpn: false,
        ..SynthConfig::default()
    };
    let rec = Recording::new(c).unwrap();
    let (w, h) = (rec.width(), rec.height());
    let reference = Image {
        width: w,
        height: h,
        data: rec.render_scene_at(&Pose::translation(0.0, 0.0)).iter().map(|&v| v as f32).collect(),
    };
    let mask = mask_image(&rec);
    let layout = RoiLayout::from_mask(&mask, 64, std::path::Path::new("mask")).unwrap();
    let roi: Roi = layout.rois[layout.rois.len() / 2];
    let mut worst = 0.0f64;
    for &(mag, dir) in &[(0.0, 0.0), (0.3, 0.0), (0.5, 45.0), (1.0, 90.0), (1.7, 200.0), (2.5, 300.0), (3.0, 135.0), (3.0, 0.0)] {
        let d: [f64; 2] = [mag * f64::to_radians(dir).cos(), mag * f64::to_radians(dir).sin()];
        let frame = Image {
            width: w,
            height: h,
            data: rec.render_scene_at(&Pose::translation(d[0], d[1])).iter().map(|&v| v as f32).collect(),
        };
        let (t, _) = track_translation(&reference, &frame, roi, [0.0, 0.0], Mode::Iterative, 1e-5, 100).unwrap();
        let e = ((t[0] - d[0]).powi(2) + (t[1] - d[1]).powi(2)).sqrt();
        println!("shift {mag:.2} px at {dir:>5.1} deg: error {:.5} px", e);
        worst = worst.max(e);
    }
    println!("max translation bias {worst:.5} px");
    assert!(worst <= 0.002, "bias {worst} px");
}

#[test]
fn calibration_over_one_degree_is_within_one_millidegree() {
    for noise in [false, true] {
        let rec = Recording::new(cfg(Scenario::calibration(), 7, noise)).unwrap();
        let res = run(&rec, Settings::default(), 64);
        for (t, e) in &res {
            println!(
                "noise {noise}: truth {t:+.4} est {:+.5} err {:+.4} mdeg (se {:.4} mdeg) rois {} rej {} it {} att {}",
                e.angle_deg,
                (e.angle_deg - t) * 1000.0,
                e.angle_se_deg * 1000.0,
                e.rois_used,
                e.rois_rejected,
                e.iterations,
                e.attempts
            );
        }
        let m = max_err_mdeg(&res);
        println!("calibration noise={noise}: max |error| {m:.4} mdeg");
        assert!(m <= 1.0, "max error {m} mdeg");
    }
}

#[test]
fn large_angles_within_five_millidegrees() {
    let rec = Recording::new(cfg(Scenario::large_angles(), 11, true)).unwrap();
    let res = run(&rec, Settings::default(), 64);
    let m = max_err_mdeg(&res);
    println!("large angles: max |error| {m:.4} mdeg");
    assert!(m <= 5.0, "max error {m} mdeg");
}

#[test]
fn thesis_mode_is_measured_too() {
    let rec = Recording::new(cfg(Scenario::calibration(), 7, true)).unwrap();
    let s = Settings {
        mode: Mode::Thesis,
        ..Settings::default()
    };
    let res = run(&rec, s, 64);
    let m = res
        .iter()
        .filter(|(_, e)| e.status == Status::Ok)
        .map(|(t, e)| (e.angle_deg - t).abs() * 1000.0)
        .fold(0.0, f64::max);
    println!("thesis mode calibration: max |error| {m:.3} mdeg");
    // one linear step is the thesis's method: it must at least reach the thesis's 10 mdeg
    assert!(m <= 10.0, "thesis mode max error {m} mdeg");
}
