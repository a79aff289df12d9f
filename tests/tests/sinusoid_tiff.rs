//! Sinusoid as a multi-page TIFF stack: harmonics of every cycle and of the running window,
//! p-p near the truth and within 2 of its own standard error.

use synth::{Format, Scenario, SynthConfig};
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
