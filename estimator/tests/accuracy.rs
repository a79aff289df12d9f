//! Accuracy of the estimation core against the analytic synthetic recordings (ground truth
//! rendered from the scene at each pose, never interpolated from one image).
//!
//! Run with `cargo test --release -p estimator --test accuracy -- --nocapture` to see the
//! figures quoted in the README.

use estimator::image::Image;
use estimator::plan::{FrameEstimator, Mode, Settings, Status, track_translation};
use estimator::roi::{Roi, RoiLayout};
use synth::{Pose, Recording, Scenario, SynthConfig};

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
    // `background_exposures` > 1: the mean of that many mirror exposures (a TIFF stack)
    let n = settings.background_exposures.max(1);
    let mut bg = Image::zeros(w, h);
    for k in 0..n {
        for (a, v) in bg.data.iter_mut().zip(rec.background_exposure(k as u32)) {
            *a += v as f32 / n as f32;
        }
    }
    FrameEstimator::new(&reference, layout, Some(&bg), Some(&mask), settings).unwrap()
}

/// Runs a recording through the estimator; returns (truth, estimate) per frame.
fn run(
    rec: &Recording,
    settings: Settings,
    roi: usize,
) -> Vec<(f64, estimator::plan::FrameEstimate)> {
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
        data: rec
            .render_scene_at(&Pose::translation(0.0, 0.0))
            .iter()
            .map(|&v| v as f32)
            .collect(),
    };
    let mask = mask_image(&rec);
    let layout = RoiLayout::from_mask(&mask, 64, std::path::Path::new("mask")).unwrap();
    let roi: Roi = layout.rois[layout.rois.len() / 2];
    let mut worst = 0.0f64;
    for &(mag, dir) in &[
        (0.0, 0.0),
        (0.3, 0.0),
        (0.5, 45.0),
        (1.0, 90.0),
        (1.7, 200.0),
        (2.5, 300.0),
        (3.0, 135.0),
        (3.0, 0.0),
    ] {
        let d: [f64; 2] = [
            mag * f64::to_radians(dir).cos(),
            mag * f64::to_radians(dir).sin(),
        ];
        let frame = Image {
            width: w,
            height: h,
            data: rec
                .render_scene_at(&Pose::translation(d[0], d[1]))
                .iter()
                .map(|&v| v as f32)
                .collect(),
        };
        let (t, _) = track_translation(
            &reference,
            &frame,
            roi,
            [0.0, 0.0],
            Mode::Iterative,
            1e-5,
            100,
        )
        .unwrap();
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

#[test]
fn sinusoid_pp_and_phase_match_the_truth() {
    use estimator::harmonics::{Harmonic, HarmonicsPlan};
    let rec = Recording::new(cfg(Scenario::sinusoid(), 5, true)).unwrap();
    let n = rec.truth(0).phase as usize; // 0
    let _ = n;
    let phases = rec.config().scenario.phases() as usize;
    let res = run(&rec, Settings::default(), 64);
    let truth = rec.truth_harmonics();
    let mut plan = HarmonicsPlan::new(phases);
    let mut out = vec![Harmonic::default(); 3];
    let (mut worst_pp, mut worst_ph) = (0.0f64, 0.0f64);
    for (cycle, chunk) in res.chunks(phases).enumerate() {
        let x: Vec<f64> = chunk.iter().map(|(_, e)| e.angle_deg).collect();
        let se: Vec<f64> = chunk.iter().map(|(_, e)| e.angle_se_deg).collect();
        plan.analyze(&x, &se, &mut out);
        for h in &out[..2] {
            let t = truth
                .iter()
                .find(|t| t.cycle as usize == cycle && t.harmonic as usize == h.k)
                .unwrap();
            let pp_err = (h.pp - t.pp_deg).abs() * 1000.0;
            let mut ph_err = (h.phase.to_degrees() - t.phase_deg).abs();
            if ph_err > 180.0 {
                ph_err = 360.0 - ph_err;
            }
            println!(
                "cycle {cycle} k={}: pp {:.6} (truth {:.6}, se {:.4} mdeg) err {pp_err:.4} mdeg, phase err {ph_err:.4} deg",
                h.k,
                h.pp,
                t.pp_deg,
                h.pp_se * 1000.0
            );
            if h.k == 1 {
                worst_pp = worst_pp.max(pp_err);
                worst_ph = worst_ph.max(ph_err);
            }
        }
    }
    println!("sinusoid: worst p-p error {worst_pp:.4} mdeg, worst phase error {worst_ph:.4} deg");
    assert!(worst_pp <= 0.5, "p-p error {worst_pp} mdeg");
    assert!(worst_ph <= 0.05, "phase error {worst_ph} deg");
}

/// Worst harmonic-1 p-p error (mdeg) over the cycles of a sinusoid recording.
fn sinusoid_worst_pp(rec: &Recording, settings: Settings) -> f64 {
    use estimator::harmonics::{Harmonic, HarmonicsPlan};
    let phases = rec.config().scenario.phases() as usize;
    let res = run(rec, settings, 64);
    let truth = rec.truth_harmonics();
    let mut plan = HarmonicsPlan::new(phases);
    let mut out = vec![Harmonic::default(); 1];
    let mut worst = 0.0f64;
    for (cycle, chunk) in res.chunks(phases).enumerate() {
        let x: Vec<f64> = chunk.iter().map(|(_, e)| e.angle_deg).collect();
        let se: Vec<f64> = chunk.iter().map(|(_, e)| e.angle_se_deg).collect();
        plan.analyze(&x, &se, &mut out);
        let t = truth
            .iter()
            .find(|t| t.cycle as usize == cycle && t.harmonic == 1)
            .unwrap();
        worst = worst.max((out[0].pp - t.pp_deg).abs() * 1000.0);
    }
    worst
}

#[test]
fn flat_field_needs_an_averaged_background() {
    // The measurement behind the automatic flat-field default: off for one mirror exposure,
    // on for a stack of 16.
    let rec = Recording::new(cfg(Scenario::sinusoid(), 5, true)).unwrap();
    let off = sinusoid_worst_pp(&rec, Settings::default());
    let single = sinusoid_worst_pp(
        &rec,
        Settings {
            flat_field: true,
            ..Settings::default()
        },
    );
    let stack = sinusoid_worst_pp(
        &rec,
        Settings {
            flat_field: true,
            background_exposures: 16,
            ..Settings::default()
        },
    );
    println!(
        "sinusoid worst p-p error: flat field off {off:.3} mdeg, on with one exposure {single:.3}, on with 16 {stack:.3}"
    );
    assert!(stack <= 0.5 && off <= 0.5, "off {off} stack {stack}");
    assert!(
        stack < single,
        "an averaged background must beat a single exposure"
    );
}

#[test]
fn standard_errors_are_honest_over_twenty_seeds() {
    let (mut inside, mut total) = (0usize, 0usize);
    let mut ratio_sum = 0.0;
    for seed in 100..120u64 {
        let mut c = cfg(Scenario::calibration(), seed, true);
        c.width = 480;
        c.height = 360;
        let rec = Recording::new(c).unwrap();
        let res = run(&rec, Settings::default(), 48);
        for (t, e) in res.iter().skip(1) {
            assert_eq!(e.status, Status::Ok);
            let err = (e.angle_deg - t).abs();
            total += 1;
            inside += (err <= 2.0 * e.angle_se_deg) as usize;
            ratio_sum += err / e.angle_se_deg;
        }
    }
    let frac = inside as f64 / total as f64;
    println!(
        "honesty: {inside}/{total} = {:.1}% within 2 SE; mean |err|/SE = {:.3}",
        100.0 * frac,
        ratio_sum / total as f64
    );
    assert!(frac >= 0.90, "only {:.1}% within 2 SE", 100.0 * frac);
}

#[test]
fn noisy_translation_spread_is_near_the_cramer_rao_bound() {
    // Gaussian white noise of sigma in both images; CRB = 2 sigma^2 A^-1 with A from the
    // noise-free reference's gradients (the derivative filter's A).
    use estimator::gradient::{DERIVATIVE, PREFILTER, filter_separable};
    let c = SynthConfig {
        noise: false,
        fpn: false,
        ..SynthConfig::default()
    };
    let rec = Recording::new(c).unwrap();
    let (w, h) = (rec.width(), rec.height());
    let clean0: Vec<f32> = rec
        .render_scene_at(&Pose::translation(0.0, 0.0))
        .iter()
        .map(|&v| v as f32)
        .collect();
    let clean1: Vec<f32> = rec
        .render_scene_at(&Pose::translation(0.6, -0.4))
        .iter()
        .map(|&v| v as f32)
        .collect();
    let mask = mask_image(&rec);
    let layout = RoiLayout::from_mask(&mask, 64, std::path::Path::new("mask")).unwrap();
    let roi = layout.rois[layout.rois.len() / 2];
    let gx = filter_separable(&clean0, w, h, &DERIVATIVE, &PREFILTER);
    let gy = filter_separable(&clean0, w, h, &PREFILTER, &DERIVATIVE);
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for y in roi.y..roi.y + roi.h {
        for x in roi.x..roi.x + roi.w {
            let (a, b) = (gx[y * w + x] as f64, gy[y * w + x] as f64);
            sxx += a * a;
            sxy += a * b;
            syy += b * b;
        }
    }
    let sigma = 4.0f64; // DN
    let det = sxx * syy - sxy * sxy;
    let crb_x = (2.0 * sigma * sigma * syy / det).sqrt();
    let crb_y = (2.0 * sigma * sigma * sxx / det).sqrt();
    let mut state = 42u64;
    let mut gauss = move || {
        let mut u = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        (-2.0 * u().ln()).sqrt() * (2.0 * std::f64::consts::PI * u()).cos()
    };
    let (mut ex, mut ey) = (Vec::new(), Vec::new());
    for _ in 0..60 {
        let r = Image {
            width: w,
            height: h,
            data: clean0
                .iter()
                .map(|&v| v + (sigma * gauss()) as f32)
                .collect(),
        };
        let f = Image {
            width: w,
            height: h,
            data: clean1
                .iter()
                .map(|&v| v + (sigma * gauss()) as f32)
                .collect(),
        };
        let (t, _) =
            track_translation(&r, &f, roi, [0.0, 0.0], Mode::Iterative, 1e-5, 100).unwrap();
        ex.push(t[0] - 0.6);
        ey.push(t[1] + 0.4);
    }
    let sd = |v: &[f64]| (v.iter().map(|a| a * a).sum::<f64>() / v.len() as f64).sqrt();
    let (sx, sy) = (sd(&ex), sd(&ey));
    println!(
        "noisy translation: spread x {sx:.5} px (CRB {crb_x:.5}), y {sy:.5} px (CRB {crb_y:.5}), ratios {:.2} {:.2}",
        sx / crb_x,
        sy / crb_y
    );
    assert!(sx <= 1.5 * crb_x && sy <= 1.5 * crb_y);
    // and it is not implausibly below the bound (a check that could fail)
    assert!(sx >= 0.6 * crb_x && sy >= 0.6 * crb_y);
}

#[test]
fn flat_field_default_is_chosen_by_measurement() {
    // With a single mirror exposure flat field is off by default (see
    // `flat_field_needs_an_averaged_background`); on calibration it would help, which this
    // keeps visible, and both settings stay within the calibration goal.
    let rec = Recording::new(cfg(Scenario::calibration(), 3, true)).unwrap();
    let on = max_err_mdeg(&run(
        &rec,
        Settings {
            flat_field: true,
            ..Settings::default()
        },
        64,
    ));
    let off = max_err_mdeg(&run(&rec, Settings::default(), 64));
    println!(
        "calibration, one background exposure: flat field on: max |error| {on:.4} mdeg; off: {off:.4} mdeg"
    );
    assert!(on <= 1.0 && off <= 1.0, "on {on} off {off}");
}
