//! A start without a mask: with neither --mask nor --rois the estimator finds the moving part
//! in the first frames (one cycle, or the first steps of a calibration), writes it to
//! `mask_auto.png` and tiles ROIs there. On the generator's recordings the accuracy must be
//! that of the generator's own mask within 1.5x (plus 0.05 mdeg for the noise of a single
//! comparison); for the sinusoid, whose error is mostly the recording's own, within the
//! run's own standard errors, which are 3x larger (see `sinusoid_without_a_mask`).

use std::path::Path;
use synth::{Format, Scenario, SynthConfig, Waveform};
use tests::*;

/// The run arguments without `--mask`.
fn without_mask(args: Vec<String>) -> Vec<String> {
    let mut out = Vec::new();
    let mut it = args.into_iter();
    while let Some(a) = it.next() {
        if a == "--mask" {
            it.next();
        } else {
            out.push(a);
        }
    }
    out
}

/// The share of an automatic mask that must lie on the moving part (measured 99.7-100 %).
const ON_THE_PART: f64 = 0.93;

/// Worst harmonic-1 p-p error over the cycles, mdeg.
fn worst_pp_mdeg(out: &Path, rec: &synth::Recording) -> f64 {
    let h = read_harmonics(out);
    let th = rec.truth_harmonics();
    let cycles = rec.truth_rows().last().map_or(0, |t| t.cycle + 1);
    (0..u64::from(cycles))
        .map(|c| {
            let m = find_harmonic(&h, c, 1).unwrap_or_else(|| panic!("no harmonic of cycle {c}"));
            let t = find_truth_harmonic(&th, c, 1).unwrap();
            (m.pp_deg.expect("p-p") - t.pp_deg).abs() * 1000.0
        })
        .fold(0.0, f64::max)
}

/// A recording and the two runs of [`both_ways`] on it.
struct Both {
    /// Holds the folders below until the test ends.
    _tmp: tempfile::TempDir,
    rec: synth::Recording,
    rec_dir: std::path::PathBuf,
    /// The run with the generator's mask, and the one without any.
    with: std::path::PathBuf,
    auto: std::path::PathBuf,
}

/// Writes the recording `cfg` (a folder of PNG frames or one TIFF stack) and runs it with
/// the generator's mask and without any (`extra`: more run arguments). At least
/// [`ON_THE_PART`] of the automatic mask must lie on the moving part (the
/// plate and its comb, `synth::Recording::moving_region`: the comb moves with the plate,
/// and the motion finds it, though the generator's own mask leaves it out).
fn both_ways(cfg: SynthConfig, format: Format, phases: u32, extra: &[&str]) -> Both {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let rec = synth(&rec_dir, cfg, format);
    let replay = match format {
        Format::Png => rec_dir.join("frames"),
        _ => rec_dir.join("frames.tiff"),
    };
    let replay = replay.as_path();
    let (with, auto) = (tmp.path().join("with_mask"), tmp.path().join("auto"));
    let mut a = run_args(replay, &rec_dir, phases, &with);
    a.extend(extra.iter().map(|s| s.to_string()));
    assert_success(&run_microvision(&a), "run with the generator's mask");
    let mut b = without_mask(run_args(replay, &rec_dir, phases, &auto));
    b.extend(extra.iter().map(|s| s.to_string()));
    let o = run_microvision(&b);
    assert_success(&o, "run without a mask");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("mask_auto.png"),
        "the estimator must say where the mask went: {stderr}"
    );
    let m = image::open(auto.join("mask_auto.png"))
        .expect("mask_auto.png is written")
        .into_luma8();
    let (mut both, mut found, mut covered, mut plate) = (0usize, 0usize, 0usize, 0usize);
    for ((a, &t), &g) in m.pixels().zip(&rec.moving_region()).zip(&rec.mask()) {
        let (a, t, g) = (a[0] > 0, t > 0, g > 0);
        both += (a && t) as usize;
        found += a as usize;
        covered += (a && g) as usize;
        plate += g as usize;
    }
    println!(
        "mask_auto.png: {found} px, {:.1}% on the moving part, covering {:.1}% of the generator's mask",
        100.0 * both as f64 / found.max(1) as f64,
        100.0 * covered as f64 / plate.max(1) as f64
    );
    assert!(
        both as f64 >= ON_THE_PART * found as f64,
        "the automatic mask leaks off the plate"
    );
    Both {
        _tmp: tmp,
        rec,
        rec_dir,
        with,
        auto,
    }
}

fn within(auto: f64, with: f64, what: &str) {
    println!("{what}: with the generator's mask {with:.4} mdeg, without a mask {auto:.4} mdeg");
    assert!(
        auto <= 1.5 * with + 0.05,
        "{what}: {auto:.4} mdeg without a mask against {with:.4} with the generator's"
    );
}

#[test]
fn calibration_without_a_mask() {
    let b = both_ways(
        SynthConfig {
            scenario: Scenario::calibration(),
            ..SynthConfig::default()
        },
        Format::Png,
        1,
        &[],
    );
    let truth = read_truth(&b.rec_dir);
    let (w, _) = max_angle_error_mdeg(&read_rotation(&b.with), &truth);
    let rows = read_rotation(&b.auto);
    assert!(rows.iter().all(|r| r.status == "ok"), "every frame ok");
    let (a, _) = max_angle_error_mdeg(&rows, &truth);
    within(a, w, "calibration max angle error");
}

/// A larger frame, where the automatic mask takes in the comb below the plate: its ROIs
/// slid along the fingers for all 40 sweeps and 10 of 11 frames ended `not_converged`
/// (seed 33, 1024x768), until such a ROI leaves the fit (`plan::fine::WANDER_AFTER`).
#[test]
fn calibration_without_a_mask_on_a_larger_frame() {
    let b = both_ways(
        SynthConfig {
            scenario: Scenario::calibration(),
            seed: 33,
            width: 1024,
            height: 768,
            ..SynthConfig::default()
        },
        Format::Png,
        1,
        &[],
    );
    let truth = read_truth(&b.rec_dir);
    let (w, _) = max_angle_error_mdeg(&read_rotation(&b.with), &truth);
    let rows = read_rotation(&b.auto);
    let bad: Vec<String> = rows
        .iter()
        .filter(|r| r.status != "ok")
        .map(|r| format!("{} {}", r.frame, r.status))
        .collect();
    assert!(bad.is_empty(), "every frame ok: {bad:?}");
    let (a, _) = max_angle_error_mdeg(&rows, &truth);
    println!("1024x768 calibration: without a mask {a:.4} mdeg, with the generator's {w:.4}");
    // measured 0.12 against 0.14 mdeg (0.21 before the motion test and the local erosion
    // of `automask::refine`, 0.31 before the comb's ROIs left the fit when they slide)
    within(a, w, "1024x768 calibration max angle error");
}

/// Per cycle: (|harmonic-1 p-p error|, its reported SE), mdeg.
fn pp_errors_and_ses(out: &Path, rec: &synth::Recording) -> Vec<(f64, f64)> {
    let h = read_harmonics(out);
    let th = rec.truth_harmonics();
    let cycles = rec.truth_rows().last().map_or(0, |t| t.cycle + 1);
    (0..u64::from(cycles))
        .map(|c| {
            let m = find_harmonic(&h, c, 1).unwrap_or_else(|| panic!("no harmonic of cycle {c}"));
            let t = find_truth_harmonic(&th, c, 1).unwrap();
            (
                (m.pp_deg.expect("p-p") - t.pp_deg).abs() * 1000.0,
                m.pp_se_deg.expect("p-p SE") * 1000.0,
            )
        })
        .collect()
}

/// A sinusoid's cycles err mostly alike, by what the recording itself holds (its static
/// layer and fixed pattern as the ROIs see them, about 0.45 mdeg from one recording to the
/// next): the two runs' ROIs differ, so their worst errors differ by about that much
/// whichever is better. What must hold: every cycle of the run without a mask lies within 2
/// of its own SE, and its SE is not larger than with the generator's mask by more than the
/// ROIs' layout explains. Measured 0.89x (0.64 against 0.72 mdeg): the automatic mask
/// holds more ROIs (the comb's included) than the generator's 16. Before the motion test
/// (`automask::extend_by_motion`) it missed the half of the plate near the pivot, whose
/// change fell below the first mask's threshold: 8 ROIs and 3.0x the SE. The guard is 1.25x.
#[test]
fn sinusoid_without_a_mask() {
    let b = both_ways(
        SynthConfig {
            scenario: Scenario::sinusoid(),
            ..SynthConfig::default()
        },
        Format::Tiff,
        16,
        &[],
    );
    let (w, a) = (
        pp_errors_and_ses(&b.with, &b.rec),
        pp_errors_and_ses(&b.auto, &b.rec),
    );
    let mean_se = |v: &[(f64, f64)]| v.iter().map(|e| e.1).sum::<f64>() / v.len() as f64;
    println!(
        "sinusoid p-p error / SE, with the generator's mask: {w:.4?}; without a mask: {a:.4?}"
    );
    for (c, (e, se)) in a.iter().enumerate() {
        assert!(
            *e <= 2.0 * se,
            "without a mask, cycle {c}: p-p error {e:.4} mdeg beyond 2 SE ({se:.4})"
        );
    }
    assert!(
        mean_se(&a) <= 1.25 * mean_se(&w),
        "without a mask the p-p SE is {:.4} mdeg against {:.4} with the generator's",
        mean_se(&a),
        mean_se(&w)
    );
}

/// At 0.3 um per pixel (the plate's holes 9 px) the first mask's threshold found only the
/// plate's fastest corner, too small for 64-px ROIs: the run failed ("no 64x64 ROI fits
/// inside the mask mask_auto.png") before the motion could be measured. Now smaller ROIs
/// measure the poses that steer the mask (`process::refine_mask`), and the run must be as
/// good as with the generator's mask. Measured: every frame ok, worst p-p error 0.26 mdeg.
#[test]
fn sinusoid_at_high_magnification_without_a_mask() {
    let b = both_ways(
        SynthConfig {
            scenario: Scenario::sinusoid(),
            seed: 201,
            scene: synth::SceneParams {
                um_per_px: 0.3,
                ..Default::default()
            },
            ..SynthConfig::default()
        },
        Format::Tiff,
        16,
        &[],
    );
    let rows = read_rotation(&b.auto);
    assert!(rows.iter().all(|r| r.status == "ok"), "every frame ok");
    within(
        worst_pp_mdeg(&b.auto, &b.rec),
        worst_pp_mdeg(&b.with, &b.rec),
        "0.3 um per pixel worst p-p error",
    );
}

/// The long run (drift and a crack), shortened to 40 cycles to keep the suite quick. Its
/// plate's half near the pivot moves well under a pixel at this amplitude: the automatic
/// mask must still find it (from its look in frame 0, see `automask::extend_slow`).
#[test]
fn long_run_without_a_mask() {
    let scenario = long_run_with(16, 40, 20, 0.15);
    let b = both_ways(
        SynthConfig {
            width: 480,
            height: 360,
            supersample: 2,
            scenario,
            ..SynthConfig::default()
        },
        Format::Tiff,
        16,
        &["--roi-size", "48"],
    );
    within(
        worst_pp_mdeg(&b.auto, &b.rec),
        worst_pp_mdeg(&b.with, &b.rec),
        "long run worst p-p error",
    );
}

/// One `ok` frame of a run against its truth: frame, angle error (mdeg), translation
/// error (px) and the angle's own SE (mdeg).
struct OkFrame {
    frame: u64,
    angle_err: f64,
    t_err: f64,
    se: f64,
}

/// The wide periodic plate `cfg` rendered and run without a mask (`phases` per cycle):
/// every frame that is not `ok` must say why; returns the `ok` ones against the truth.
fn wide_plate_without_a_mask(cfg: SynthConfig, phases: u32) -> Vec<OkFrame> {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    synth(&rec_dir, cfg, Format::Png);
    let out = tmp.path().join("auto");
    let a = without_mask(run_args(&rec_dir.join("frames"), &rec_dir, phases, &out));
    let o = run_microvision(&a);
    assert_completed(&o);
    let truth = read_truth(&rec_dir);
    let mut ok = Vec::new();
    for (r, t) in read_rotation(&out).iter().zip(&truth) {
        let reason = r.reason.clone().unwrap_or_default();
        println!("frame {}: {} {reason}", r.frame, r.status);
        if r.status != "ok" {
            assert!(!reason.is_empty(), "frame {} says why not", r.frame);
            continue;
        }
        let f = OkFrame {
            frame: r.frame,
            angle_err: (r.angle_deg.unwrap() - t.angle_deg).abs() * 1e3,
            t_err: (r.tx_px.unwrap() - t.tx_px).hypot(r.ty_px.unwrap() - t.ty_px),
            se: r.angle_se_deg.unwrap() * 1e3,
        };
        println!(
            "  angle error {:.4} mdeg (SE {:.3}), translation error {:.4} px",
            f.angle_err, f.se, f.t_err
        );
        ok.push(f);
    }
    ok
}

/// The wide periodic plate without a mask: the automatic mask takes in the band the
/// plate's top edge swept over and the comb, whose ROIs repeat along the rows, and from
/// frame 5 on both starts (the warm start and the search) converged 160 px off (seed 26),
/// where the ROIs agree with each other but the frame does not match the reference: those
/// frames came out `ok`. What is `ok` must be right; the others must say why not.
#[test]
fn wide_periodic_plate_without_a_mask_is_never_ok_and_wrong() {
    let ok = wide_plate_without_a_mask(
        SynthConfig {
            seed: 26,
            ..SynthConfig::wide_periodic()
        },
        1,
    );
    for f in &ok {
        assert!(
            f.angle_err <= 2.0 && f.t_err <= 0.02,
            "frame {} ok but wrong: {} mdeg, {} px",
            f.frame,
            f.angle_err,
            f.t_err
        );
    }
    // measured: 7 of 11 ok (<= 0.42 mdeg, 0.003 px), 4 untrusted with fewer than 3 ROIs
    // left (the others slide along the comb or see the swept band)
    assert!(ok.len() >= 5, "only {} frames ok", ok.len());
}

/// The same plate at 800x600 without a mask: the automatic mask takes in the comb, so the
/// content repeats along the rows only every 53 px, the common period of the etch holes (6
/// um) and the fingers (8 um), beyond the period search's old 24-px radius; and where the
/// check did find the true pose fitting better but the fine stage could not measure there,
/// the start fell back to its unchecked estimate. Frames came back `ok` 53, 106 and 160 px
/// off (seeds 43 and 44). Now every `ok` frame is within a pixel and its angle within 3 of
/// its own standard errors (these runs keep as few as 4 ROIs: SEs of 3-6 mdeg).
#[test]
fn wide_periodic_plate_without_a_mask_at_800x600_never_slips_a_common_period() {
    for seed in [43, 44] {
        let ok = wide_plate_without_a_mask(
            SynthConfig {
                seed,
                width: 800,
                height: 600,
                ..SynthConfig::wide_periodic()
            },
            1,
        );
        for f in &ok {
            assert!(
                f.t_err <= 1.0 && f.angle_err <= 3.0 * f.se + 1.0,
                "seed {seed} frame {} ok but wrong: {} mdeg (SE {}), {} px",
                f.frame,
                f.angle_err,
                f.se,
                f.t_err
            );
        }
        // the reference frame at least
        assert!(!ok.is_empty(), "seed {seed}: no frame ok");
    }
}

/// The wide plate resonating at 5 deg p-p without a mask (16 phases, 3 cycles, seed 103, as
/// `scripts/sweep.sh`'s `wide-resonating-103`). At the swing's ends the coarse stage lands
/// between periods, and the ROIs on the hole rows and those on the comb converge onto
/// different periods (13.3 and 17.8 px): 12 of 48 frames came out `untrusted` ("ROIs
/// disagree"). The largest rigid group of ROIs, its own period check, and the fine stage
/// again from its corrected pose (`plan::consensus`) measure them all, and right.
#[test]
fn wide_plate_resonating_without_a_mask_is_measured_where_its_rois_lock_onto_different_periods() {
    let wide = SynthConfig::wide_periodic();
    let ok = wide_plate_without_a_mask(
        SynthConfig {
            seed: 103,
            scenario: Scenario::Sinusoid {
                phases: 16,
                cycles: 3,
                wave: Waveform {
                    pp_deg: 5.0,
                    ..Waveform::default()
                },
            },
            scene: wide.scene.clone().with_in_focus_substrate(),
            ..wide
        },
        16,
    );
    // measured: 48 of 48 ok, at most 1.22 mdeg (its SE 0.5-0.7) and 0.0025 px off
    assert_eq!(ok.len(), 48, "every frame ok");
    for f in &ok {
        assert!(
            f.angle_err <= 2.0 && f.t_err <= 0.01,
            "frame {} ok but off by {} mdeg, {} px",
            f.frame,
            f.angle_err,
            f.t_err
        );
    }
}
