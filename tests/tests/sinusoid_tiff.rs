//! Sinusoid as a multi-page TIFF stack: harmonics of every cycle and of the running window,
//! p-p near the truth and within 2 of its own standard error.

use synth::{Format, Scenario, SynthConfig, Waveform};
use tests::*;

#[test]
fn sinusoid_tiff_stack_pp_matches_the_truth_within_its_standard_error() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    let cfg = SynthConfig {
        scenario: Scenario::sinusoid(),
        ..SynthConfig::default()
    };
    let rec = timed("synth sinusoid tiff", || synth(&rec_dir, cfg, Format::Tiff));
    let tiff = rec_dir.join("frames.tiff");
    assert!(tiff.is_file(), "{} missing", tiff.display());
    assert!(
        !rec_dir.join("frames").exists(),
        "Format::Tiff wrote PNG frames too"
    );
    let o = timed("run sinusoid", || {
        run_microvision(&run_args(&tiff, &rec_dir, 16, &out))
    });
    assert_success(&o, "sinusoid (TIFF)");

    let rows = read_rotation(&out);
    assert_eq!(rows.len(), rec.frame_count(), "rotation.csv rows");
    let truth = read_truth(&rec_dir);
    let (worst_angle, f) = max_angle_error_mdeg(&rows, &truth);
    println!("sinusoid: max |angle error| = {worst_angle:.4} mdeg (frame {f})");
    // per frame, goal 1 mdeg; regression guard near the measured 0.8 mdeg
    assert!(
        worst_angle <= 1.2,
        "sinusoid: angle error {worst_angle:.4} mdeg at frame {f}"
    );

    let h = read_harmonics(&out);
    let th = rec.truth_harmonics();
    let cycles = rec.frame_count() as u64 / 16;
    let mut worst = 0.0f64;
    let mut errs = Vec::new();
    for c in 0..cycles {
        for k in 1..=3 {
            let m = find_harmonic(&h, c, k).unwrap_or_else(|| {
                panic!("harmonics.csv has no row for cycle {c} harmonic {k}: {h:#?}")
            });
            let t = find_truth_harmonic(&th, c, k).unwrap();
            let pp = m
                .pp_deg
                .unwrap_or_else(|| panic!("cycle {c} harmonic {k}: empty pp_deg"));
            let e = (pp - t.pp_deg) * 1000.0;
            println!(
                "cycle {c} h{k}: pp {pp:.6} deg (se {:?}), truth {:.6} deg, error {e:+.4} mdeg; phase {:?} vs {:.3}",
                m.pp_se_deg, t.pp_deg, m.phase_deg, t.phase_deg
            );
            if k == 1 {
                worst = worst.max(e.abs());
                errs.push(e);
                let se = m.pp_se_deg.expect("p-p SE") * 1000.0;
                assert!(
                    e.abs() <= 2.0 * se,
                    "cycle {c}: p-p error {e:+.4} mdeg beyond 2 SE ({se:.4} mdeg)"
                );
            }
        }
    }
    println!("sinusoid: harmonic-1 p-p errors (mdeg) {errs:.4?}, worst {worst:.4} mdeg");
    // the running window (all cycles so far, up to W = 10) against the truth: the amplitude
    // is constant, so every window row must hold the true p-p and phase
    let win: Vec<HarmonicsRow> = read_csv(&out.join("harmonics_window.csv")).unwrap();
    let t1 = find_truth_harmonic(&th, 0, 1).unwrap();
    let mut worst_win = (0.0f64, 0.0f64);
    let mut n_win = 0;
    for r in win.iter().filter(|r| r.harmonic == 1) {
        let pp = r.pp_deg.expect("window p-p");
        let mut dph = (r.phase_deg.expect("window phase") - t1.phase_deg).abs();
        if dph > 180.0 {
            dph = 360.0 - dph;
        }
        println!(
            "window after cycle {}: pp {pp:.6} deg (se {:?}), truth {:.6}, error {:+.4} mdeg, phase error {dph:.4} deg",
            r.cycle,
            r.pp_se_deg,
            t1.pp_deg,
            (pp - t1.pp_deg) * 1000.0
        );
        let e = (pp - t1.pp_deg).abs() * 1000.0;
        let se = r.pp_se_deg.expect("window p-p SE") * 1000.0;
        assert!(
            e <= 2.0 * se,
            "window after cycle {}: p-p error {e:.4} mdeg beyond 2 SE ({se:.4} mdeg)",
            r.cycle
        );
        worst_win.0 = worst_win.0.max(e);
        worst_win.1 = worst_win.1.max(dph);
        n_win += 1;
    }
    assert_eq!(n_win, cycles as usize, "one window row per completed cycle");
    // the window and the cycles err alike (the recording's own error, see below)
    assert!(
        worst_win.0 <= 1.0 && worst_win.1 <= 0.05,
        "window vs truth: p-p error {:.4} mdeg, phase error {:.4} deg",
        worst_win.0,
        worst_win.1
    );
    // Measured 0.684 mdeg (0.324 before the smoothed residual weights). The cycles of one
    // recording err alike, by what the recording holds (its static layer and fixed pattern
    // as the ROIs see them): over eight seeds of this scenario the rms p-p error is 0.49 mdeg
    // (mean +0.09), the worst seed's +1.2 (estimator's accuracy tests). Goal 0.2 mdeg.
    assert!(
        worst <= 1.0,
        "sinusoid: harmonic-1 p-p error up to {worst:.4} mdeg (limit 1.0 mdeg); per cycle {errs:.4?} mdeg"
    );
}

/// A plate with a third of the generator's grain (`grain_rms` 0.005) and its pivot 2.5 frame
/// widths out, so that it moves 13.5 px at the swing's end, about one hole pitch (13.3 px):
/// what tells the periods apart is the weak grain, and what stays still (the substrate
/// through the holes, the pixel gain) pulls every pose towards the reference's, which
/// there is one pitch away. Before, 4 frames of 16 in the learning cycle came back one
/// pitch nearer zero motion, and their same-phase frames of every later cycle inherited it:
/// 16 frames `ok` but 13.3 px off. With the learnt frames checked again with the static
/// layer, and a frame found `ambiguous` no start for its phase, none was wrong and 16 were
/// `ambiguous`; with the check's residual low-passed along the rows (`periods::LOWPASS`),
/// which takes most of the pixel gain's pull out, all 64 are `ok` and right. What is `ok`
/// must be right.
#[test]
fn a_weak_grain_plate_moving_a_hole_pitch_is_never_ok_a_pitch_off() {
    let mut cfg = SynthConfig {
        scenario: Scenario::sinusoid(),
        seed: 1030,
        ..SynthConfig::default()
    };
    cfg.scene.grain_rms = 0.005;
    cfg.scene.pivot_frac = [-2.5, 0.4];
    // measured: 64 of 64 ok (48 before the low-pass, the others ambiguous)
    assert_none_wrong(cfg, "weak grain, one pitch of motion", 56);
}

/// `cfg` rendered and measured at its scenario's phases ([`synth_and_run_tiff`]; 16 for
/// another scenario), with [`ok_and_wrong`]'s counts: no frame may be `ok` and wrong, and
/// at least `min_ok` must be `ok` (`what` names the case in the output).
fn assert_none_wrong(cfg: SynthConfig, what: &str, min_ok: usize) {
    let phases = match cfg.scenario {
        Scenario::Sinusoid { phases, .. } => phases,
        _ => 16,
    };
    let run = synth_and_run_tiff(cfg, phases);
    let rows = read_rotation(&run.out);
    assert_eq!(rows.len(), run.rec.frame_count());
    let (ok, wrong) = ok_and_wrong(&rows, &read_truth(&run.rec_dir));
    println!("{what}: {ok} of {} frames ok, {wrong} wrong", rows.len());
    assert_eq!(wrong, 0, "{what}: {wrong} frames ok but off");
    assert!(ok >= min_ok, "{what}: only {ok} frames ok");
}

/// The `ok` frames, and those of them off by more than 5 mdeg or 0.5 px; every other frame
/// must say why it is not `ok`.
fn ok_and_wrong(rows: &[RotationRow], truth: &[TruthRow]) -> (usize, usize) {
    let (mut ok, mut wrong) = (0, 0);
    for (r, t) in rows.iter().zip(truth) {
        if r.status != "ok" {
            assert!(
                r.reason.as_deref().is_some_and(|s| !s.is_empty()),
                "frame {} says why not",
                r.frame
            );
            continue;
        }
        ok += 1;
        let e = (r.angle_deg.unwrap() - t.angle_deg).abs() * 1e3;
        let et = (r.tx_px.unwrap() - t.tx_px).hypot(r.ty_px.unwrap() - t.ty_px);
        if e > 5.0 || et > 0.5 {
            wrong += 1;
            println!("frame {}: ok but {e:.3} mdeg / {et:.3} px off", r.frame);
        }
    }
    (ok, wrong)
}

/// The same weak grain under a substrate brighter than the plate (650 against 350 DN), so
/// that still more of what the ROIs see stays still: the image's own evidence then favours,
/// at every swing's end, the pose one pitch nearer zero motion, in the learning cycle and in
/// every cycle after it alike, so the same-phase check sees no jump (24 frames `ok` but 13.3
/// px off on this seed). The smooth path of the frames before (`cycle::Trajectory`) made
/// those frames `ambiguous` (24; 40 `ok`, none wrong); since the learning frames a period
/// off the pivot they turn about are taken back before the static layer is fitted
/// (`estimator::pivot`), they are measured right: 64 `ok`.
#[test]
fn a_pitch_slip_at_every_swings_end_is_never_ok() {
    // measured: 64 ok (40 with the path alone, 36 before it placed the frames the period
    // check leaves ambiguous, `cycle::Trajectory::place`)
    assert_none_wrong(
        weak_grain_bright_substrate(3040),
        "650 / 350 DN, weak grain",
        58,
    );
}

/// A sinusoid of a plate with a third of the generator's grain under a substrate brighter
/// than it (650 against 350 DN), the pivot 2.5 frame widths out (a swing of about one hole
/// pitch).
fn weak_grain_bright_substrate(seed: u64) -> SynthConfig {
    let mut cfg = SynthConfig {
        scenario: Scenario::sinusoid(),
        seed,
        ..SynthConfig::default()
    };
    cfg.scene.grain_rms = 0.005;
    cfg.scene.substrate_dn = 650.0;
    cfg.scene.plate_dn = 350.0;
    cfg.scene.pivot_frac = [-2.5, 0.4];
    cfg
}

/// The same physics on seed 3010: the learning cycle's frames 3-9 were learnt a pitch nearer
/// zero motion, before the path had missed anything to judge them by, and every later cycle
/// started from them: 20 frames `ok` and 13.3 px off. The path's first frames
/// (`cycle::FIRST_MISS_FACTOR`), the frames the period check leaves `ambiguous` placed on it
/// (`cycle::Trajectory::place`), and the learning cycle unwrapped to its smooth path
/// (`cycle::unwrap_cycle`) leave none.
#[test]
fn a_learning_cycle_a_pitch_off_is_taken_back() {
    // measured: 64 ok since the pivot (43 before it; 48 before the path, 20 of them a
    // pitch off)
    assert_none_wrong(
        weak_grain_bright_substrate(3010),
        "650 / 350 DN, weak grain, seed 3010",
        58,
    );
}

/// Weak grain beside strong still content at 8 phases (a substrate at 559 DN under a plate
/// at 374, 4.5 % texture, 0.64 um/px, a 6.5 um pitch, the pivot 1.86 frame widths out;
/// seed 8143 of a random probe): phases 2-5, the swing's far half, were measured a pitch
/// nearer zero motion in the learning cycle and in every cycle after it (16 frames `ok` and
/// 10.1 px off), too coarse a path for the smooth path to judge. The pivot the learning
/// frames turn about (`estimator::pivot`) shows them a period off: they are taken back
/// before the static layer is fitted, and every frame is right.
#[test]
fn slips_at_8_phases_are_taken_back_onto_the_pivot() {
    let mut cfg = SynthConfig {
        scenario: Scenario::Sinusoid {
            phases: 8,
            cycles: 4,
            wave: Waveform {
                pp_deg: 0.515,
                ..Waveform::default()
            },
        },
        seed: 8143,
        ..SynthConfig::default()
    };
    cfg.scene.grain_rms = 0.0052;
    cfg.scene.substrate_texture_rms = 0.0447;
    cfg.scene.substrate_dn = 559.0;
    cfg.scene.plate_dn = 374.0;
    cfg.scene.um_per_px = 0.643;
    cfg.scene.hole_pitch_um = 6.52;
    cfg.scene.hole_side_um = 2.93;
    cfg.scene.pivot_frac = [-1.86, 0.27];
    // measured: 32 of 32 ok, none wrong (16 ok but off before the pivot)
    assert_none_wrong(cfg, "8 phases, weak grain, seed 8143", 28);
}

/// Coarse sampling and sharp optics (1 um/px, NA 0.9, a 6.5 px hole pitch, 2 deg p-p): the
/// coarse stage put every cycle's phase-14 frame 4 pitches along the rows and 3 across off
/// (32 px), and the period check passed it (4 frames `ok` and 32.5 px off, the angle right;
/// found by a probe of physics combinations). The smooth path looks for slips by any
/// combination of the periods (`plan::period_lattice`): those frames are `ambiguous`.
#[test]
fn a_slip_by_several_periods_is_caught_by_the_smooth_path() {
    let mut cfg = SynthConfig {
        scenario: Scenario::Sinusoid {
            phases: 16,
            cycles: 4,
            wave: Waveform {
                pp_deg: 2.0,
                ..Waveform::default()
            },
        },
        seed: 5112,
        ..SynthConfig::default()
    };
    cfg.scene.um_per_px = 1.0;
    cfg.scene.numerical_aperture = 0.9;
    cfg.scene.hole_pitch_um = 6.5;
    // measured: 64 ok since the pivot (`estimator::pivot`; 60 before it, the 4 phase-14
    // frames ambiguous)
    assert_none_wrong(cfg, "1 um/px, NA 0.9, 6.5 px pitch", 60);
}

/// A strobe whose pulse energy jitters by 3 % (rms) from frame to frame and drifts down by 8 %
/// over the recording (an LED warming up): every frame is measured as on a steady strobe.
/// Before the brightness correction (`estimator::plan::photometric`), seed 401: 7 of 64
/// frames `ambiguous` and translations up to 0.024 px off; with 5 % per frame, every frame
/// `untrusted`.
#[test]
fn a_flickering_drifting_strobe_is_measured_as_a_steady_one() {
    let mut cfg = SynthConfig {
        scenario: Scenario::sinusoid(),
        seed: 401,
        ..SynthConfig::default()
    };
    cfg.camera.strobe_jitter = 0.03;
    cfg.camera.strobe_drift = -0.08;
    let run = synth_and_run_tiff(cfg, 16);
    let rows = read_rotation(&run.out);
    let truth = read_truth(&run.rec_dir);
    assert_eq!(rows.len(), run.rec.frame_count());
    // every frame ok, and the worst angle
    let (worst, _) = max_angle_error_mdeg(&rows, &truth);
    let worst_t = rows
        .iter()
        .zip(&truth)
        .map(|(r, t)| (r.tx_px.unwrap() - t.tx_px).hypot(r.ty_px.unwrap() - t.ty_px))
        .fold(0.0f64, f64::max);
    println!("strobe jitter 3 %, drift -8 %: max error {worst:.3} mdeg, {worst_t:.4} px");
    // measured 0.688 mdeg / 0.0020 px (the steady strobe: 0.739 / 0.0018); guards at ~1.5x
    assert!(
        worst <= 1.0 && worst_t <= 0.003,
        "{worst} mdeg, {worst_t} px"
    );
}
