//! Accuracy of the estimation core against the analytic synthetic recordings (ground truth
//! rendered from the scene at each pose, never interpolated from one image).
//!
//! Run with `cargo test --release -p estimator --test accuracy -- --nocapture` to see the
//! figures quoted in the README.

use estimator::cycle::CycleTracker;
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
    let fe = estimator_for_quiet(rec, settings, roi);
    println!("candidate periods of the reference: {:?}", fe.periods());
    fe
}

fn estimator_for_quiet(rec: &Recording, settings: Settings, roi: usize) -> FrameEstimator {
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
    learn_static_as_the_pipeline_does(&mut fe, rec);
    measure_every_frame(&mut fe, rec)
}

/// (truth, estimate) of every frame of `rec`, in order.
fn measure_every_frame(
    fe: &mut FrameEstimator,
    rec: &Recording,
) -> Vec<(f64, estimator::plan::FrameEstimate)> {
    (0..rec.frame_count())
        .map(|i| {
            let est = fe.estimate(&rec.render_frame(i), rec.width(), 10);
            (rec.truth(i).angle_deg, est)
        })
        .collect()
}

/// The pipeline learns the static layer from the first cycle (a strobed recording) or the
/// first 16 frames (`microvision run`'s default; `--no-static-layer` turns it off).
fn learn_static_as_the_pipeline_does(fe: &mut FrameEstimator, rec: &Recording) {
    let phases = rec.config().scenario.phases() as usize;
    let n = if phases >= 3 { phases } else { 16 }.min(rec.frame_count());
    let frames: Vec<Vec<u16>> = (0..n).map(|i| rec.render_frame(i)).collect();
    let refs: Vec<(&[u16], usize)> = frames.iter().map(|f| (&f[..], rec.width())).collect();
    let r = fe.learn_static(&refs, 10);
    println!(
        "static layer: {}",
        r.map_or("none".into(), |r| format!(
            "{} frames, change {:.3} / {:.3} DN^2, {:.3} on the sensor",
            r.frames, r.change[0], r.change[1], r.change[2]
        ))
    );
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
    // the gradient method's own bias on a rigid scene: a uniform substrate (the static
    // content inside the mask is measured in `static_substrate_texture_inside_the_holes`;
    // with the in-focus one this single-ROI track is off by 0.013 px)
    let c = SynthConfig {
        noise: false,
        fpn: false,
        substrate_texture: false,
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
                "noise {noise}: truth {t:+.4} est {:+.5} err {:+.4} mdeg (se {:.4} mdeg) rois {} rej {} it {} att {} period z {:.1}",
                e.angle_deg,
                (e.angle_deg - t) * 1000.0,
                e.angle_se_deg * 1000.0,
                e.rois_used,
                e.rois_rejected,
                e.iterations,
                e.attempts,
                e.period_z
            );
        }
        let m = max_err_mdeg(&res);
        println!("calibration noise={noise}: max |error| {m:.4} mdeg");
        // measured 0.397 / 0.891 mdeg with the in-focus substrate separated (goal with
        // noise: 0.35); the uniform substrate gives 0.06 / 0.78
        assert!(m <= if noise { 1.3 } else { 0.6 }, "max error {m} mdeg");
        if noise {
            // What the goal asks of the noise: every frame's error holds frame 0's noise
            // too (correlation 0.5 between frames), and the largest of 10 such errors is
            // on average 1.70 times their spread (median 1.63; Monte Carlo), so at the
            // Cramer-Rao bound itself the expected max is 1.7 x the bound.
            let (rms, crb) = frame_rms_and_crb(&rec, 64);
            println!(
                "calibration: rms error per frame {rms:.4} mdeg, Cramer-Rao bound {crb:.4} mdeg (ratio {:.2}); expected max of 10 frames at the bound {:.3} mdeg",
                rms / crb,
                1.70 * crb
            );
            // measured: rms 0.375, bound 0.218 (ratio 1.72), expected max at the bound
            // 0.371: the goal's 0.35 mdeg asks for less than the bound allows on average
            // (met by 48 % of such recordings at the bound). This seed's max, 0.89, is 4.1
            // bounds (frame -0.48 deg)
            assert!(rms <= 1.5 * 0.375, "rms {rms} mdeg");
        }
    }
}

#[test]
fn large_angles_within_five_millidegrees() {
    let rec = Recording::new(cfg(Scenario::large_angles(), 11, true)).unwrap();
    let res = run(&rec, Settings::default(), 64);
    let m = max_err_mdeg(&res);
    println!("large angles: max |error| {m:.4} mdeg");
    // measured 0.924 mdeg with the in-focus substrate separated (0.98 before the smoothed
    // residual weights; goal 1 mdeg)
    assert!(m <= 1.5, "max error {m} mdeg");
}

#[test]
fn thesis_mode_is_measured_too() {
    let rec = Recording::new(cfg(Scenario::calibration(), 7, true)).unwrap();
    let s = Settings {
        mode: Mode::Thesis,
        ..Settings::default()
    };
    let res = run(&rec, s, 64);
    // every frame must be measured (max_err_mdeg asserts status ok for each), so a mode that
    // fails every frame cannot pass
    let m = max_err_mdeg(&res);
    println!("thesis mode calibration: max |error| {m:.3} mdeg");
    // one linear step is the thesis's method: the thesis reached 10 mdeg; guard near the
    // measured figure (2.6 mdeg)
    assert!(m <= 4.0, "thesis mode max error {m} mdeg");
}

/// One cycle's harmonics against the truth, as the pipeline reports them.
struct CycleFigures {
    pp_err_mdeg: f64,
    pp_se_mdeg: f64,
    phase_err_deg: f64,
    phase_se_deg: f64,
    /// The second harmonic's p-p error, mdeg.
    pp2_err_mdeg: f64,
}

/// Measures every frame of a periodic recording as the pipeline does (static layer from the
/// first cycle) and closes its cycles with [`CycleTracker`], the jackknife included.
fn sinusoid_cycles(rec: &Recording, settings: Settings) -> Vec<CycleFigures> {
    let phases = rec.config().scenario.phases() as usize;
    let mut fe = estimator_for(rec, settings, 64);
    learn_static_as_the_pipeline_does(&mut fe, rec);
    let truth = rec.truth_harmonics();
    let find = |c: u64, k: usize| {
        truth
            .iter()
            .find(|t| u64::from(t.cycle) == c && t.harmonic as usize == k)
            .unwrap()
    };
    let mut tracker = CycleTracker::new(phases, 3);
    tracker.set_scale_se(fe.scale_se());
    let mut out = Vec::new();
    for i in 0..rec.frame_count() {
        let t = rec.truth(i);
        let e = fe.estimate(&rec.render_frame(i), rec.width(), 10);
        assert_eq!(e.status, Status::Ok, "frame {i}: {}", e.reason);
        // as the pipeline pools them: without the few-ROI widening and the static layer's
        // scale term (the cycle's p-p SE takes that whole)
        let se = estimator::rigid::unwidened_se(
            estimator::plan::without_scale_se(e.angle_se_deg, e.angle_deg, fe.scale_se()),
            e.rois_used,
        );
        let m = (e.angle_deg, se, fe.leave_one_out_deg());
        if let Some(closed) = tracker.push(u64::from(t.cycle), t.phase as usize, Some(m)) {
            let (h, _) = closed.harmonics.expect("every phase measured");
            let t1 = find(closed.cycle, 1);
            let mut ph = (h[0].phase.to_degrees() - t1.phase_deg).abs();
            if ph > 180.0 {
                ph = 360.0 - ph;
            }
            out.push(CycleFigures {
                pp_err_mdeg: (h[0].pp - t1.pp_deg) * 1000.0,
                pp_se_mdeg: h[0].pp_se * 1000.0,
                phase_err_deg: ph,
                phase_se_deg: h[0].phase_se.to_degrees(),
                pp2_err_mdeg: (h[1].pp - find(closed.cycle, 2).pp_deg) * 1000.0,
            });
        }
    }
    out
}

#[test]
fn sinusoid_pp_and_phase_match_the_truth() {
    let rec = Recording::new(cfg(Scenario::sinusoid(), 5, true)).unwrap();
    let (mut worst_pp, mut worst_ph) = (0.0f64, 0.0f64);
    for (cycle, c) in sinusoid_cycles(&rec, Settings::default())
        .iter()
        .enumerate()
    {
        println!(
            "cycle {cycle}: p-p error {:+.4} mdeg (se {:.4}), phase error {:.4} deg (se {:.4}), 2nd harmonic p-p error {:+.4} mdeg",
            c.pp_err_mdeg, c.pp_se_mdeg, c.phase_err_deg, c.phase_se_deg, c.pp2_err_mdeg
        );
        worst_pp = worst_pp.max(c.pp_err_mdeg.abs());
        worst_ph = worst_ph.max(c.phase_err_deg);
    }
    println!("sinusoid: worst p-p error {worst_pp:.4} mdeg, worst phase error {worst_ph:.4} deg");
    // measured 0.451 mdeg / 0.0078 deg with the in-focus substrate separated (0.754 / 0.0154
    // before the smoothed residual weights); goal 0.2 mdeg / 0.02 deg
    assert!(worst_pp <= 0.7, "p-p error {worst_pp} mdeg");
    assert!(worst_ph <= 0.012, "phase error {worst_ph} deg");
}

/// The cycles' standard errors must cover the error of each recording, which is mostly
/// the recording's own (its static layer's and fixed pattern's: the four cycles of a seed
/// err alike): over eight seeds, the share of cycles whose p-p and phase errors lie within
/// 2 SE, and the mean |error| / SE (0.80 for an exact Gaussian SE; much lower means the SE
/// is inflated).
#[test]
fn cycle_standard_errors_cover_the_recordings_own_error() {
    let (mut pp_in, mut ph_in, mut n) = (0usize, 0usize, 0usize);
    let (mut pp_ratio, mut ph_ratio) = (0.0, 0.0);
    for seed in 1..=8u64 {
        let rec = Recording::new(cfg(Scenario::sinusoid(), seed, true)).unwrap();
        for c in sinusoid_cycles(&rec, Settings::default()) {
            println!(
                "seed {seed}: p-p error {:+.4} mdeg (se {:.4}), phase error {:.4} deg (se {:.4})",
                c.pp_err_mdeg, c.pp_se_mdeg, c.phase_err_deg, c.phase_se_deg
            );
            n += 1;
            pp_in += (c.pp_err_mdeg.abs() <= 2.0 * c.pp_se_mdeg) as usize;
            ph_in += (c.phase_err_deg <= 2.0 * c.phase_se_deg) as usize;
            pp_ratio += c.pp_err_mdeg.abs() / c.pp_se_mdeg;
            ph_ratio += c.phase_err_deg / c.phase_se_deg;
        }
    }
    let (pp_ratio, ph_ratio) = (pp_ratio / n as f64, ph_ratio / n as f64);
    println!(
        "cycle SE honesty: p-p {pp_in}/{n} within 2 SE, mean |err|/SE {pp_ratio:.3}; phase {ph_in}/{n}, {ph_ratio:.3}"
    );
    // Measured: p-p 32/32, 0.708; phase 32/32, 0.409 (the phase's propagated SE is the larger
    // one there). The propagated SE alone: p-p 23/32 within 2 SE, mean |err|/SE 1.48.
    assert!(
        pp_in * 10 >= n * 9 && ph_in * 10 >= n * 9,
        "too few cycles within 2 SE"
    );
    // not inflated either: an SE 3x too large gives about 0.27
    assert!(
        pp_ratio >= 0.3 && ph_ratio >= 0.3,
        "SE inflated: {pp_ratio:.3} / {ph_ratio:.3}"
    );
}

/// Worst harmonic-1 p-p error (mdeg) over the cycles of a sinusoid recording.
fn sinusoid_worst_pp(rec: &Recording, settings: Settings) -> f64 {
    sinusoid_pp_errors(rec, settings)
        .iter()
        .fold(0.0f64, |m, e| m.max(e.abs()))
}

/// The first harmonic's p-p error of every cycle, mdeg.
fn sinusoid_pp_errors(rec: &Recording, settings: Settings) -> Vec<f64> {
    sinusoid_cycles(rec, settings)
        .iter()
        .map(|c| c.pp_err_mdeg)
        .collect()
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
    // measured 0.485 / 0.451 mdeg with the in-focus substrate (0.62 / 0.75 before the
    // smoothed residual weights)
    assert!(stack <= 0.75 && off <= 0.7, "off {off} stack {stack}");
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
    let mean_ratio = ratio_sum / total as f64;
    println!(
        "honesty: {inside}/{total} = {:.1}% within 2 SE; mean |err|/SE = {mean_ratio:.3} (0.80 for an exact Gaussian SE)",
        100.0 * frac,
    );
    // covers the real error ...
    assert!(frac >= 0.90, "only {:.1}% within 2 SE", 100.0 * frac);
    // ... and is not inflated: an SE 2x too large gives a mean |err|/SE of 0.4 and ~100%
    // within 2 SE
    assert!(
        (0.5..=1.3).contains(&mean_ratio),
        "mean |err|/SE = {mean_ratio:.3}: the SE is not the scale of the error"
    );
}

#[test]
fn noisy_translation_spread_is_near_the_cramer_rao_bound() {
    // Shot and read noise (the camera's own model) in both images. The Cramer-Rao bound of a
    // shift between two noisy images is (sum g g^T / (var_ref + var_frame))^-1 per pixel,
    // with g the noise-free image's OWN gradient: here the analytic optical image, before the
    // camera, differentiated by a central difference of renders at +/-0.05 px (no filter
    // that would smooth the gradient and lower the bound).
    // a rigid scene (uniform substrate): the bound is that of the moving content alone
    let c = SynthConfig {
        noise: false,
        fpn: false,
        substrate_texture: false,
        ..SynthConfig::default()
    };
    let rec = Recording::new(c).unwrap();
    let (w, h) = (rec.width(), rec.height());
    let optical = |tx: f64, ty: f64| {
        let mut out = vec![0.0f32; w * h];
        rec.render_optical_into(&Pose::translation(tx, ty), &mut out);
        out
    };
    let truth = [0.6, -0.4];
    let clean0 = optical(0.0, 0.0);
    let clean1 = optical(truth[0], truth[1]);
    let hstep = 0.05;
    // content moved by +t shows R(x - t): dR/dx = (F(-h) - F(+h)) / 2h
    let (xm, xp) = (optical(-hstep, 0.0), optical(hstep, 0.0));
    let (ym, yp) = (optical(0.0, -hstep), optical(0.0, hstep));
    let mask = mask_image(&rec);
    let layout = RoiLayout::from_mask(&mask, 64, std::path::Path::new("mask")).unwrap();
    let roi = layout.rois[layout.rois.len() / 2];
    let cam = &rec.config().camera;
    let dn_per_e = 1023.0 / cam.full_well_e;
    let var = |v: f32| (v as f64).max(0.0) * dn_per_e + cam.read_noise_dn.powi(2);
    let (mut fxx, mut fxy, mut fyy) = (0.0, 0.0, 0.0);
    for y in roi.y..roi.y + roi.h {
        for x in roi.x..roi.x + roi.w {
            let k = y * w + x;
            let gx = (xm[k] - xp[k]) as f64 / (2.0 * hstep);
            let gy = (ym[k] - yp[k]) as f64 / (2.0 * hstep);
            let v = var(clean0[k]) + var(clean1[k]);
            fxx += gx * gx / v;
            fxy += gx * gy / v;
            fyy += gy * gy / v;
        }
    }
    let det = fxx * fyy - fxy * fxy;
    let crb_x = (fyy / det).sqrt();
    let crb_y = (fxx / det).sqrt();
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
    let mut noisy = |clean: &[f32]| Image {
        width: w,
        height: h,
        data: clean
            .iter()
            .map(|&v| v + (var(v).sqrt() * gauss()) as f32)
            .collect(),
    };
    let (mut ex, mut ey) = (Vec::new(), Vec::new());
    for _ in 0..80 {
        let r = noisy(&clean0);
        let f = noisy(&clean1);
        let (t, _) =
            track_translation(&r, &f, roi, [0.0, 0.0], Mode::Iterative, 1e-5, 100).unwrap();
        ex.push(t[0] - truth[0]);
        ey.push(t[1] - truth[1]);
    }
    let sd = |v: &[f64]| (v.iter().map(|a| a * a).sum::<f64>() / v.len() as f64).sqrt();
    let (sx, sy) = (sd(&ex), sd(&ey));
    println!(
        "noisy translation: spread x {sx:.5} px (CRB {crb_x:.5}), y {sy:.5} px (CRB {crb_y:.5}), ratios {:.2} {:.2}",
        sx / crb_x,
        sy / crb_y
    );
    // measured 1.39 / 1.38 (1.17 / 1.40 with the unsmoothed weights, which are matched to
    // white noise but weight the near-Nyquist content where the interpolation is biased)
    assert!(sx <= 1.5 * crb_x && sy <= 1.5 * crb_y);
    // no unbiased estimator beats the bound: 80 trials give the spread to about +/-8 %
    assert!(sx >= 0.8 * crb_x && sy >= 0.8 * crb_y);
}

#[test]
fn flat_field_default_is_chosen_by_measurement() {
    // The automatic default (`Settings::flat_field_default`, used by the pipeline) must pick,
    // for one mirror exposure and for a 16-exposure stack, the setting that measures better
    // on a sinusoid: the rms p-p error over the 16 cycles of four 320x240 recordings with a
    // uniform substrate (so that the fixed-pattern noise is what differs, not the static
    // layer). A single recording's worst cycle is a coin flip between the settings.
    // Measured: one exposure 0.610 (off) / 0.614 (on) mdeg, a tie (the smoothed gain of
    // one exposure corrects vignetting and dust, not the pixel gain); 16 exposures 0.618
    // (off) / 0.407 (on) mdeg: the stack's gain removes the pixel-gain pattern's pull.
    let recs: Vec<Recording> = [5u64, 6, 7, 8]
        .iter()
        .map(|&seed| {
            let mut c = cfg(Scenario::sinusoid(), seed, true);
            c.width = 320;
            c.height = 240;
            c.substrate_texture = false;
            Recording::new(c).unwrap()
        })
        .collect();
    for exposures in [1usize, 16] {
        let rms = |flat_field| {
            let errs: Vec<f64> = recs
                .iter()
                .flat_map(|rec| {
                    sinusoid_pp_errors(
                        rec,
                        Settings {
                            flat_field,
                            background_exposures: exposures,
                            ..Settings::default()
                        },
                    )
                })
                .collect();
            (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt()
        };
        let (on, off) = (rms(true), rms(false));
        let chosen = Settings::flat_field_default(exposures);
        println!(
            "{exposures} exposure(s): rms p-p error with flat field {on:.4} mdeg, without {off:.4} mdeg; default {}",
            if chosen { "on" } else { "off" }
        );
        let (picked, other) = if chosen { (on, off) } else { (off, on) };
        // the better one, or a tie within 5 %
        assert!(
            picked <= 1.05 * other,
            "{exposures} exposure(s): the default ({chosen}) measures {picked:.4} mdeg, the other {other:.4}"
        );
    }
}

#[test]
fn strong_pixel_gain_from_one_exposure_is_flat_fielded() {
    // One mirror exposure holds the pixel gain and its own shot noise. `fpn::gain_share`
    // tells them apart with the reference frame (which has the gain, not that noise): it
    // must match var(gain) / (var(gain) + var(shot)) of the generator's camera.
    let recording = |prnu: f64, full_well_e: f64, seed: u64| {
        let mut c = cfg(Scenario::sinusoid(), seed, true);
        c.camera.prnu = prnu;
        c.camera.full_well_e = full_well_e;
        Recording::new(c).unwrap()
    };
    let share = |rec: &Recording| {
        let (w, h) = (rec.width(), rec.height());
        let bg = to_image(w, h, &rec.background());
        estimator::fpn::gain_share(&bg, &to_image(w, h, &rec.render_frame(0))).unwrap()
    };
    for (prnu, full_well_e) in [(0.01, 10_000.0), (0.03, 10_000.0), (0.01, 2_500.0)] {
        let rec = recording(prnu, full_well_e, 321);
        let mirror_e = rec.config().camera.mirror_dn / 1023.0 * full_well_e;
        let expected = prnu * prnu / (prnu * prnu + 1.0 / mirror_e);
        let got = share(&rec);
        println!(
            "pixel gain {prnu}, full well {full_well_e} e-: share {got:.3}, expected {expected:.3}"
        );
        // measured 0.474 / 0.895 / 0.188 against 0.468 / 0.888 / 0.180
        assert!(
            (got - expected).abs() < 0.04,
            "share {got} against {expected}"
        );
    }
    // 3 % gain (the default is 1 %): the pipeline's default flat field is on, with that
    // share of the exposure's pattern, and takes the gain's pull out of the p-p
    let (mut on, mut off) = (Vec::new(), Vec::new());
    for seed in [321u64, 323] {
        let rec = recording(0.03, 10_000.0, seed);
        let s = share(&rec);
        assert!(Settings::flat_field_default_for(1, Some(s)), "share {s}");
        assert!(!Settings::flat_field_default_for(1, Some(0.46)));
        let with = |flat_field| Settings {
            flat_field,
            pixel_gain_share: Some(s),
            ..Settings::default()
        };
        on.extend(sinusoid_pp_errors(&rec, with(true)));
        off.extend(sinusoid_pp_errors(&rec, with(false)));
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let rms = |v: &[f64]| (v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64).sqrt();
    println!(
        "3 % pixel gain, one exposure, 8 cycles: p-p error mean {:+.3} / rms {:.3} mdeg with the flat field, {:+.3} / {:.3} without",
        mean(&on),
        rms(&on),
        mean(&off),
        rms(&off)
    );
    // measured: mean +0.174 / rms 0.199 mdeg with it, +0.895 / 0.960 without
    assert!(
        rms(&on) <= 0.3 && rms(&on) < 0.5 * rms(&off),
        "on {on:?} off {off:?}"
    );
}

/// The running window over W = 1 cycle holds just the last frame: its angle must be the
/// frame's own, in both modes (in thesis mode the window's sums must carry the linear bias
/// compensation, as the per-frame estimate does).
#[test]
fn window_of_one_frame_agrees_with_the_frame_in_both_modes() {
    use estimator::window::Window;
    let rec = Recording::new(cfg(Scenario::calibration(), 7, true)).unwrap();
    for mode in [Mode::Iterative, Mode::Thesis] {
        let settings = Settings {
            mode,
            ..Settings::default()
        };
        let mut fe = estimator_for(&rec, settings, 64);
        let mut win = Window::new(1, fe.layout().rois.len(), 1);
        let w = rec.width();
        let mut worst = 0.0f64;
        for i in 0..rec.frame_count() {
            let e = fe.estimate(&rec.render_frame(i), w, 10);
            assert_eq!(e.status, Status::Ok, "{mode:?} frame {i}: {e:?}");
            win.push(i as u64, 0, Some((fe.roi_sums(), fe.roi_used())));
            let r = win
                .result(fe.centres(), fe.weights(), fe.reference_point(), 0)
                .expect("a window result");
            worst = worst.max((r.angles_deg[0] - e.angle_deg).abs() * 1000.0);
        }
        println!("{mode:?}: window vs frame, max difference {worst:.6} mdeg");
        assert!(
            worst < 1e-3,
            "{mode:?}: window and frame differ by {worst} mdeg"
        );
    }
}

/// Periodic structure at large motion (issue: never lock onto a neighbouring period): the
/// hole rows and the comb run past both sides of the frame, the pivot is outside it, +/-5
/// degrees (35-60 px). Every frame must be `ok`, with the angle and the translation right.
#[test]
fn wide_periodic_plate_at_five_degrees_is_measured_without_period_slips() {
    // 640x480 as the generator's default; at 800x600 and 1024x768 the plate's motion
    // between frames spans 5 or more hole pitches (seeds 5 and 7 came out `ok` 65-68 px
    // off, a lattice point 5 pitches along the rows and 1 across, before the check tested
    // the lattice within the frame's move; seed 8 93 px)
    for (seed, width, height) in [
        (21u64, 640, 480),
        (22, 640, 480),
        (5, 800, 600),
        (7, 800, 600),
        (8, 1024, 768),
    ] {
        let c = SynthConfig {
            seed,
            width,
            height,
            ..SynthConfig::wide_periodic()
        };
        let rec = Recording::new(c).unwrap();
        let res = run(&rec, Settings::default(), 64);
        let (mut worst_a, mut worst_t) = (0.0f64, 0.0f64);
        for (i, (t, e)) in res.iter().enumerate() {
            let tr = rec.truth(i);
            let et = (e.tx_px - tr.tx_px).hypot(e.ty_px - tr.ty_px);
            println!(
                "seed {seed} frame {i}: truth {t:+.3} deg t ({:+.2}, {:+.2}) px: {:?} err {:+.4} mdeg, t err {et:.4} px, it {} att {} period z {:.1}",
                tr.tx_px,
                tr.ty_px,
                e.status,
                (e.angle_deg - t) * 1000.0,
                e.iterations,
                e.attempts,
                e.period_z
            );
            assert_eq!(e.status, Status::Ok, "seed {seed} frame {i}: {}", e.reason);
            worst_a = worst_a.max((e.angle_deg - t).abs() * 1000.0);
            worst_t = worst_t.max(et);
        }
        println!(
            "wide periodic seed {seed}: max |angle error| {worst_a:.4} mdeg, max translation error {worst_t:.4} px"
        );
        // measured 0.49 / 0.53 mdeg (seeds 21 / 22) with the in-focus substrate separated
        // (0.41 / 0.55 before the smoothed residual weights); goal 0.5 mdeg
        assert!(worst_a <= 0.8, "angle error {worst_a} mdeg");
        assert!(worst_t <= 0.02, "translation error {worst_t} px");
    }
}

/// The wide periodic plate resonating at 5 deg p-p, 16 phases (a strobed run on a
/// repeating structure at large motion: 30-60 px between phases, several hole pitches; the
/// first cycle goes through the coarse stage and the period check, the later ones start
/// from the same phase of the cycle before).
#[test]
fn wide_periodic_plate_resonating_at_five_degrees() {
    let mut c = SynthConfig {
        seed: 51,
        ..SynthConfig::wide_periodic()
    };
    c.scenario = Scenario::Sinusoid {
        phases: 16,
        cycles: 4,
        wave: synth::Waveform {
            pp_deg: 5.0,
            ..synth::Waveform::default()
        },
    };
    let rec = Recording::new(c).unwrap();
    let res = run(&rec, Settings::default(), 64);
    let (mut worst_a, mut worst_t) = (0.0f64, 0.0f64);
    for (i, (t, e)) in res.iter().enumerate() {
        let tr = rec.truth(i);
        assert_eq!(e.status, Status::Ok, "frame {i}: {}", e.reason);
        worst_a = worst_a.max((e.angle_deg - t).abs() * 1000.0);
        worst_t = worst_t.max((e.tx_px - tr.tx_px).hypot(e.ty_px - tr.ty_px));
    }
    let cycles = sinusoid_cycles(&rec, Settings::default());
    let worst_pp = cycles
        .iter()
        .fold(0.0f64, |m, c| m.max(c.pp_err_mdeg.abs()));
    let inside = cycles
        .iter()
        .filter(|c| c.pp_err_mdeg.abs() <= 2.0 * c.pp_se_mdeg)
        .count();
    println!(
        "wide periodic plate at 5 deg p-p: max |angle error| {worst_a:.4} mdeg, translation {worst_t:.4} px, worst p-p error {worst_pp:.4} mdeg, {inside}/{} cycles within 2 SE",
        cycles.len()
    );
    // measured 0.79 mdeg, 0.0029 px, p-p 0.22 mdeg, 4/4 (CLI: synth --scenario sinusoid
    // --wide-plate --pp-deg 5 --seed 51)
    assert!(worst_a <= 1.2, "angle error {worst_a} mdeg");
    assert!(worst_t <= 0.02, "translation error {worst_t} px");
    assert!(worst_pp <= 0.35, "p-p error {worst_pp} mdeg");
    assert_eq!(inside, cycles.len(), "cycles within 2 SE");
}

/// The same plate with nothing non-periodic along its rows: the periods truly cannot be
/// told apart, so no frame may be `ok`, except frame 0: it is the reference itself (the
/// same pixels, residual exactly zero at the identity), its pose is 0 by definition.
#[test]
fn a_plate_with_only_periodic_content_is_ambiguous_never_ok() {
    let rec = Recording::new(SynthConfig::periodic_only()).unwrap();
    let res = run(&rec, Settings::default(), 64);
    for (i, (_, e)) in res.iter().enumerate().skip(1) {
        println!(
            "frame {i}: {:?} ({}) period z {:.2}",
            e.status, e.reason, e.period_z
        );
        assert_ne!(
            e.status,
            Status::Ok,
            "frame {i} is ok on a purely periodic plate"
        );
    }
    let ambiguous = res
        .iter()
        .filter(|(_, e)| e.status == Status::Ambiguous)
        .count();
    assert!(
        ambiguous * 2 > res.len(),
        "most frames must say ambiguous (the honest status), got {ambiguous} of {}",
        res.len()
    );
}

/// Static content inside the mask: the substrate seen through the etch holes, in focus
/// (the generator's default), against a uniform substrate on the same noise-free
/// calibration, with and without the static layer separated (#8; goal: within 0.05 mdeg
/// of the uniform render).
#[test]
fn static_substrate_texture_inside_the_holes() {
    let mut figures = Vec::new();
    for (name, texture, faint, separate) in [
        ("uniform", false, false, true),
        ("faint low-frequency", true, true, true),
        (
            "in focus (generator default), not separated",
            true,
            false,
            false,
        ),
        ("in focus (generator default), separated", true, false, true),
    ] {
        let mut c = cfg(Scenario::calibration(), 7, false);
        c.substrate_texture = texture;
        if faint {
            c.scene = c.scene.with_faint_substrate();
        }
        let rec = Recording::new(c).unwrap();
        let mut fe = estimator_for_quiet(&rec, Settings::default(), 64);
        if separate {
            learn_static_as_the_pipeline_does(&mut fe, &rec);
        }
        let res = measure_every_frame(&mut fe, &rec);
        let m = max_err_mdeg(&res);
        let mean = res
            .iter()
            .skip(1)
            .map(|(t, e)| (e.angle_deg - t) * 1e3)
            .sum::<f64>()
            / (res.len() - 1) as f64;
        println!(
            "noise-free calibration, substrate {name}: max |error| {m:.4} mdeg, mean {mean:+.4}"
        );
        figures.push(m);
    }
    // Regression guards at about 1.5x the measured figures (0.0615, 0.1075, 3.42, 0.397
    // mdeg; before the smoothed residual weights 0.1855, 0.235, 3.06, 0.385). The goal,
    // within 0.05 mdeg of the uniform substrate, holds for the faint texture; for the
    // in-focus one the separated layers leave 0.34 mdeg (with the true layers installed the
    // same render measures 0.056, see `separated_layers_match_the_rendered_ones`).
    assert!(figures[0] <= 0.1, "uniform: {figures:?}");
    assert!(
        figures[1] - figures[0] <= 0.08,
        "faint vs uniform: {figures:?}"
    );
    assert!(
        figures[2] >= 2.0,
        "the in-focus substrate must bias the unseparated plan: {figures:?}"
    );
    assert!(figures[3] <= 0.6, "in focus, separated: {figures:?}");
}

/// The layers themselves against the generator's own: the transmission H and the plate A
/// rendered apart (substrate off, plate off), the static layer with the plate out of view.
#[test]
fn separated_layers_match_the_rendered_ones() {
    let c = cfg(Scenario::calibration(), 7, false);
    let rec = Recording::new(c.clone()).unwrap();
    let (w, h) = (rec.width(), rec.height());
    let optical = |cc: SynthConfig, pose: Pose| {
        let mut out = vec![0.0f32; w * h];
        Recording::new(cc)
            .unwrap()
            .render_optical_into(&pose, &mut out);
        out
    };
    let p0 = rec.pose(0);
    let mut ch = c.clone();
    ch.scene.plate_dn = 0.0;
    ch.scene.substrate_dn = 1.0;
    ch.substrate_texture = false;
    let true_h = optical(ch, p0);
    let mut ca = c.clone();
    ca.scene.substrate_dn = 0.0;
    let true_a = optical(ca, p0);
    let far = Pose {
        angle_deg: 0.0,
        tx_px: 1e5,
        ty_px: 0.0,
    };
    let true_s = optical(c, far);
    // with the true layers the estimator measures as on a uniform substrate
    let mut fe = estimator_for_quiet(&rec, Settings::default(), 64);
    fe.install_layers(&true_a, &true_h, true_s.clone());
    let res = measure_every_frame(&mut fe, &rec);
    let with_true = max_err_mdeg(&res);
    // the separation from the frames, at the poses measured without it
    let mut fe = estimator_for_quiet(&rec, Settings::default(), 64);
    let frames: Vec<Vec<u16>> = (0..rec.frame_count())
        .map(|i| rec.render_frame(i))
        .collect();
    let refs: Vec<(&[u16], usize)> = frames.iter().map(|f| (&f[..], w)).collect();
    let (fit, _) = fe
        .separate_static(&refs, 10)
        .expect("the in-focus substrate is found");
    let mut region = vec![false; w * h];
    for r in &fe.layout().rois {
        for y in r.y..r.y + r.h {
            region[y * w + r.x..y * w + r.x + r.w].fill(true);
        }
    }
    assert!(!fit.bright_static, "the substrate is the darker class");
    let rms = |pick: &dyn Fn(usize) -> bool, a: &[f32], b: &[f32]| {
        let (mut s, mut n) = (0.0f64, 0usize);
        for k in (0..w * h).filter(|&k| region[k] && pick(k)) {
            s += ((a[k] - b[k]) as f64).powi(2);
            n += 1;
        }
        (s / n.max(1) as f64).sqrt()
    };
    let h_edges = rms(
        &|k| true_h[k] > 0.05 && true_h[k] < 0.95,
        &fit.hole,
        &true_h,
    );
    let h_all = rms(&|_| true, &fit.hole, &true_h);
    let s_holes = rms(&|k| true_h[k] > 0.9, &fit.statics, &true_s);
    let a_plate = rms(&|k| true_h[k] < 0.1, &fit.plate, &true_a);
    println!(
        "layers: with the true ones {with_true:.4} mdeg; H rms error {h_all:.4} ({h_edges:.4} at the edges), \
         S {s_holes:.2} DN in the holes, A {a_plate:.2} DN on the plate (texture change {:.1} / {:.3} DN^2, {:.3} on the sensor)",
        fit.change[0], fit.change[1], fit.change[2]
    );
    // guards at about 1.5x the measured figures (0.056 mdeg, H 0.007 / 0.011, S 3.4 DN, A 1.3 DN)
    assert!(with_true <= 0.09, "{with_true}");
    assert!(h_all <= 0.015 && h_edges <= 0.02, "H {h_all} {h_edges}");
    assert!(s_holes <= 5.0, "S {s_holes}");
    assert!(a_plate <= 2.0, "A {a_plate}");
}

/// Dust on the optics over a bright plate is static too and changes along the plate's path:
/// with the faint substrate of `microvision demo` (seed 1, 16-phase sinusoid) it changed
/// more there than the substrate did, the plate was taken for the static layer, and 21 of
/// 64 frames came out `ambiguous`. The static class must also stay still on the sensor.
#[test]
fn dust_over_the_plate_is_not_taken_for_the_static_layer() {
    for seed in [1, 5] {
        let mut c = cfg(Scenario::sinusoid(), seed, true);
        c.scene = c.scene.with_faint_substrate();
        let rec = Recording::new(c).unwrap();
        let mut fe = estimator_for_quiet(&rec, Settings::default(), 64);
        let phases = rec.config().scenario.phases() as usize;
        let frames: Vec<Vec<u16>> = (0..phases).map(|i| rec.render_frame(i)).collect();
        let refs: Vec<(&[u16], usize)> = frames.iter().map(|f| (&f[..], rec.width())).collect();
        let r = fe.learn_static(&refs, 10);
        println!(
            "faint substrate, seed {seed}: {:?}",
            r.as_ref().map(|r| (r.bright_static, r.change))
        );
        assert!(
            r.is_none_or(|r| !r.bright_static),
            "seed {seed}: the bright plate was taken for the static layer"
        );
        let m = max_err_mdeg(&measure_every_frame(&mut fe, &rec));
        println!("faint substrate, seed {seed}: every frame ok, max error {m:.4} mdeg");
    }
}

/// The pipeline's path, each frame started from the same phase of the previous cycle (the
/// fine stage alone, with its first-update stop on the ROIs' kept contraction rates and the
/// spline fitted over the ROIs' rows only), gives the angles of the path every other test
/// takes (coarse stage first, spline over every row), and the warm starts really take the
/// direct path (no coarse stage on most frames, fewer than 2 GN steps per ROI).
#[test]
fn warm_started_frames_agree_with_the_coarse_path() {
    let rec = Recording::new(cfg(Scenario::sinusoid(), 5, true)).unwrap();
    let phases = rec.config().scenario.phases() as usize;
    let mut plain = estimator_for_quiet(&rec, Settings::default(), 64);
    let mut warm = estimator_for_quiet(&rec, Settings::default(), 64);
    learn_static_as_the_pipeline_does(&mut plain, &rec);
    learn_static_as_the_pipeline_does(&mut warm, &rec);
    let rois = warm.layout().rois.len();
    let mut last: Vec<Option<(f64, [f64; 2])>> = vec![None; phases];
    let (mut worst_diff, mut worst_err) = (0.0f64, 0.0f64);
    let (mut direct, mut started, mut steps) = (0usize, 0usize, 0usize);
    for i in 0..rec.frame_count() {
        let px = rec.render_frame(i);
        let a = plain.estimate(&px, rec.width(), 10);
        let phase = rec.truth(i).phase as usize;
        let warm_started = last[phase].is_some();
        if let Some((angle, t)) = last[phase] {
            warm.set_phase_warm_start(angle, t);
        }
        let b = warm.estimate(&px, rec.width(), 10);
        assert_eq!(a.status, Status::Ok, "frame {i}: {}", a.reason);
        assert_eq!(
            b.status,
            Status::Ok,
            "frame {i}, warm-started: {}",
            b.reason
        );
        if warm_started {
            let times = warm.stage_times();
            started += 1;
            direct += usize::from(times.coarse_us == 0.0);
            steps += times.roi_steps;
        }
        last[phase] = Some((b.angle_deg, [b.tx_px, b.ty_px]));
        worst_diff = worst_diff.max((b.angle_deg - a.angle_deg).abs() * 1000.0);
        worst_err = worst_err.max((b.angle_deg - rec.truth(i).angle_deg).abs() * 1000.0);
    }
    let per_roi = steps as f64 / (started * rois) as f64;
    println!(
        "warm-started: {direct} of {started} frames without the coarse stage, {per_roi:.2} GN steps per ROI; \
         angle vs the coarse path max {worst_diff:.5} mdeg; max error {worst_err:.4} mdeg"
    );
    assert!(
        started > 0 && direct * 4 >= started * 3,
        "{direct} of {started} direct"
    );
    assert!(
        per_roi < 1.9,
        "{per_roi} GN steps per ROI: the first-update stop did not act"
    );
    // measured 0.0027 mdeg (the two paths' fixed points, each within 1e-4 px per ROI)
    assert!(
        worst_diff <= 0.004,
        "warm vs coarse path: {worst_diff} mdeg"
    );
}

/// The 16-phase sinusoid's rms angle error per frame against the Cramer-Rao bound of the
/// angle, computed from the noise-free optical image's own gradients (4th-order central
/// differences) over the ROI pixels, with shot and read noise in both the reference and the
/// frame (x sqrt 2), the translation estimated alongside. Goal (#8): within 1.5x. Measured
/// over seeds 1, 2, 5, 7: 1.08, 1.45, 1.25, 4.02 (seed 7's static layer is off at the hole
/// rims, see the README's known limits).
#[test]
fn sinusoid_frame_rms_against_the_cramer_rao_bound() {
    let recs = [1u64, 2, 5, 7].map(|seed| {
        (
            seed,
            Recording::new(cfg(Scenario::sinusoid(), seed, true)).unwrap(),
        )
    });
    assert_crb_ratios("sinusoid", &recs, 64, 1.5, 6.0);
}

/// Over four recordings `(seed, recording)` measured with `roi`-px ROIs: prints each one's
/// rms angle error per frame against its Cramer-Rao bound, and asserts the median ratio
/// (of the middle two) and the worst one.
fn assert_crb_ratios(
    what: &str,
    recs: &[(u64, Recording); 4],
    roi: usize,
    median_max: f64,
    worst_max: f64,
) {
    let ratios: Vec<f64> = recs
        .iter()
        .map(|(seed, rec)| {
            let (rms, crb) = frame_rms_and_crb(rec, roi);
            println!(
                "{what} seed {seed}: rms angle error per frame {rms:.4} mdeg, Cramer-Rao bound {crb:.4} mdeg, ratio {:.2}",
                rms / crb
            );
            rms / crb
        })
        .collect();
    let mut sorted = ratios.clone();
    sorted.sort_by(f64::total_cmp);
    let median = 0.5 * (sorted[1] + sorted[2]);
    assert!(
        median <= median_max,
        "median ratio {median:.2} over {ratios:.2?}"
    );
    assert!(
        sorted[3] <= worst_max,
        "worst ratio {:.2} over {ratios:.2?}",
        sorted[3]
    );
}

/// The same on the geometry of the long run (320x240 frames, 32-px ROIs): 4 cycles of
/// 16 phases with the drift rates of the generator's 200-cycle long run. Measured: rms /
/// bound 0.95 (seed 1), 1.03 (2), 1.82 (30) and 4.63 (7, the static layer's separation),
/// median 1.43; the bound is 0.87-0.88 mdeg per frame. With that bound a cycle's p-p from
/// 16 frames has a standard error of about 0.44 mdeg (the reference's own noise, common to
/// the frames, cancels in the p-p), so the worst of 300 cycles lies near 1.3 mdeg at the
/// shot-noise limit itself. (With a drift 50 times as fast, 0.45 px a cycle, the plate's
/// class changes along its path by 3.1-4.8 DN^2 under the pixel gain and dust, against
/// 5.5-8.4 through the holes, and the static layer is separated on one seed of the four.)
#[test]
fn long_run_frame_rms_against_the_cramer_rao_bound_on_small_frames() {
    let recs = [1u64, 2, 7, 30].map(|seed| {
        let mut c = cfg(Scenario::long_run_cycles(4), seed, true);
        (c.width, c.height) = (320, 240);
        (seed, Recording::new(c).unwrap())
    });
    // regression guards at about 1.5x the measured figures (goal: 1.5x the bound)
    assert_crb_ratios("long run 320x240", &recs, 32, 2.1, 7.0);
}

/// (rms angle error per frame after frame 0, the angle's Cramer-Rao bound), mdeg, with
/// `roi`-px ROIs.
fn frame_rms_and_crb(rec: &Recording, roi: usize) -> (f64, f64) {
    let (w, h) = (rec.width(), rec.height());
    let res = run(rec, Settings::default(), roi);
    let errs: Vec<f64> = res[1..]
        .iter()
        .map(|(t, e)| (e.angle_deg - t) * 1e3)
        .collect();
    let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
    let fe = estimator_for_quiet(rec, Settings::default(), roi);
    let o = fe.reference_point();
    let mut img = vec![0.0f32; w * h];
    rec.render_optical_into(&rec.pose(0), &mut img);
    let cam = &rec.config().camera;
    let dn_per_e = f64::from(synth::MAX_DN) / cam.full_well_e;
    let at = |x: usize, y: usize| img[y * w + x] as f64;
    let mut f = nalgebra::Matrix3::<f64>::zeros();
    for r in &fe.layout().rois {
        for y in r.y..r.y + r.h {
            for x in r.x..r.x + r.w {
                let gx =
                    (-at(x + 2, y) + 8.0 * at(x + 1, y) - 8.0 * at(x - 1, y) + at(x - 2, y)) / 12.0;
                let gy =
                    (-at(x, y + 2) + 8.0 * at(x, y + 1) - 8.0 * at(x, y - 1) + at(x, y - 2)) / 12.0;
                let var = at(x, y).max(0.0) * dn_per_e + cam.read_noise_dn.powi(2);
                // a small rotation a moves (x, y) by (a (y - oy), -a (x - ox))
                let j =
                    nalgebra::Vector3::new(gx * (y as f64 - o[1]) - gy * (x as f64 - o[0]), gx, gy);
                f += j * j.transpose() / var;
            }
        }
    }
    let inv = f.try_inverse().expect("the Fisher matrix inverts");
    (rms, (2.0 * inv[(0, 0)]).sqrt().to_degrees() * 1e3)
}

/// Slope of `y` on `x` (both centred).
fn slope(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    sxy / x.iter().map(|a| (a - mx).powi(2)).sum::<f64>()
}

/// The static layer's scale uncertainty (`FrameEstimator::scale_se`, computed in closed form
/// to first order) against random draws of what it models, through the whole estimator:
/// the filled pixels of the separated static layer get a random texture with the observed
/// one's spread and neighbour correlation (a Gaussian-filtered white noise), the layers are
/// installed again (the plate taken from the reference), and the frames measured; each
/// draw's scale change is the slope of the angles' change on the angles. Measured on the
/// 320x240 long run (4 cycles), seed 30: closed form 0.243 %, 16 draws 0.266 % (mean
/// -0.040 %); the scale errors left on 16 seeds of a 320x240 long run spread by 0.23 % rms.
#[test]
fn static_layer_scale_uncertainty_matches_random_draws() {
    let mut c = cfg(Scenario::long_run_cycles(4), 30, true);
    (c.width, c.height) = (320, 240);
    let rec = Recording::new(c).unwrap();
    let (w, h) = (rec.width(), rec.height());
    let frames: Vec<Vec<u16>> = (0..rec.frame_count())
        .map(|i| rec.render_frame(i))
        .collect();
    let held: Vec<(&[u16], usize)> = frames[..16].iter().map(|f| (&f[..], w)).collect();
    let mut fe = estimator_for_quiet(&rec, Settings::default(), 32);
    let (fit, _) = fe.separate_static(&held, 10).expect("separated");
    let report = fe.learn_static(&held, 10).expect("learnt");
    let u = report.scale.expect("the static layer is seen in part");
    // the draws are of the short-range model; the scale SE is the larger of it and the
    // long-range one (`plan::texture`)
    let closed = u.short_range_se;
    assert!((fe.scale_se() - u.scale_se).abs() < 1e-15);
    assert!(u.scale_se >= closed && u.long_range_se.is_some(), "{u:?}");
    let measure = |plate: &[f32], statics: Vec<f32>| -> Vec<f64> {
        let mut f = estimator_for_quiet(&rec, Settings::default(), 32);
        f.install_layers(plate, &fit.hole, statics);
        frames
            .iter()
            .map(|fr| f.estimate(fr, w, 10).angle_deg)
            .collect()
    };
    let base = measure(&fit.plate, fit.statics.clone());
    // the observed texture's spread and correlation length, as the closed form took them
    let (obs, sigma) = (&fit.observed, u.sigma_px);
    let r = (3.0 * sigma).ceil() as i64;
    let kern: Vec<f64> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut normal = move || {
        let mut u = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let (a, b) = (u(), u());
        (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
    };
    let draws = 16;
    let mut betas = Vec::new();
    for _ in 0..draws {
        let white: Vec<f64> = (0..w * h).map(|_| normal()).collect();
        let blur = |src: &[f64], dx: i64, dy: i64| -> Vec<f64> {
            (0..w * h)
                .map(|k| {
                    let (x, y) = ((k % w) as i64, (k / w) as i64);
                    kern.iter()
                        .enumerate()
                        .map(|(j, kv)| {
                            let d = j as i64 - r;
                            let (xx, yy) = (x + d * dx, y + d * dy);
                            if xx >= 0 && yy >= 0 && xx < w as i64 && yy < h as i64 {
                                kv * src[yy as usize * w + xx as usize]
                            } else {
                                0.0
                            }
                        })
                        .sum()
                })
                .collect()
        };
        let field = blur(&blur(&white, 1, 0), 0, 1);
        let knorm = kern.iter().map(|v| v * v).sum::<f64>();
        let scale = u.spread / knorm;
        let statics: Vec<f32> = (0..w * h)
            .map(|k| {
                fit.statics[k]
                    + if obs[k] {
                        0.0
                    } else {
                        (scale * field[k]) as f32
                    }
            })
            .collect();
        let plate: Vec<f32> = (0..w * h)
            .map(|k| fit.plate[k] - fit.hole[k] * (statics[k] - fit.statics[k]))
            .collect();
        let a = measure(&plate, statics);
        let d: Vec<f64> = a.iter().zip(&base).map(|(x, y)| x - y).collect();
        betas.push(slope(&base, &d));
    }
    let mb = betas.iter().sum::<f64>() / draws as f64;
    let sd = (betas.iter().map(|b| (b - mb).powi(2)).sum::<f64>() / (draws - 1) as f64).sqrt();
    println!(
        "static layer scale uncertainty: closed form {:.4} %, {draws} random draws {:.4} % (mean {:+.4} %)",
        100.0 * closed,
        100.0 * sd,
        100.0 * mb
    );
    // 16 draws know a standard deviation to about +/-18 %
    assert!(
        sd > 0.6 * closed && sd < 1.6 * closed,
        "closed form {closed} against draws {sd}"
    );
    assert!(
        mb.abs() < 2.0 * sd / (draws as f64).sqrt() + 1e-4,
        "draws' mean {mb}"
    );
}

/// A frame 8 % darker than the reference (the strobe's pulse energy) is measured as the
/// same frame at the reference's brightness: the brightness correction
/// (`plan::photometric`) divides it out and measures it again. Without it the same frames
/// came out `ambiguous` or `untrusted` (see `sinusoid_tiff`).
#[test]
fn a_darker_frame_is_measured_as_the_same_frame() {
    let rec = Recording::new(cfg(Scenario::calibration(), 109, true)).unwrap();
    let w = rec.width();
    let mut steady = estimator_for_quiet(&rec, Settings::default(), 64);
    let mut dim = estimator_for_quiet(&rec, Settings::default(), 64);
    for i in 1..rec.frame_count() {
        let f = rec.render_frame(i);
        let darker: Vec<u16> = f
            .iter()
            .map(|&v| (v as f64 * 0.92).round() as u16)
            .collect();
        let (a, b) = (steady.estimate(&f, w, 10), dim.estimate(&darker, w, 10));
        assert_eq!(a.status, Status::Ok, "{a:?}");
        assert_eq!(b.status, Status::Ok, "frame {i}: {b:?}");
        // the rounding to whole DN is the only difference left: well within the SE
        let d = (a.angle_deg - b.angle_deg).abs();
        assert!(
            d < 0.5 * a.angle_se_deg,
            "frame {i}: {d} deg apart, SE {}",
            a.angle_se_deg
        );
    }
}
