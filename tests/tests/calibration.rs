//! Calibration series as a PNG folder: every frame measured within 1 millidegree.

use synth::{Format, Scenario, SynthConfig};
use tests::*;

#[test]
fn calibration_png_within_one_millidegree() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    let cfg = SynthConfig {
        scenario: Scenario::calibration(),
        noise: true,
        fpn: true,
        ..SynthConfig::default()
    };
    assert_eq!((cfg.width, cfg.height), (640, 480));
    timed("synth calibration 640x480", || {
        synth(&rec_dir, cfg, Format::Png)
    });
    let o = timed("run calibration", || {
        run_microvision_timeout(
            &run_args(&rec_dir.join("frames"), &rec_dir, 1, &out),
            std::time::Duration::from_secs(60),
        )
    });
    assert_success(&o, "calibration");
    // the generator's plate and substrate are well apart (see the next test)
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !err.contains("poorly conditioned") && !err.contains("stays still"),
        "{}",
        describe(&o)
    );

    let rows = read_rotation(&out);
    let truth = read_truth(&rec_dir);
    for (r, t) in rows.iter().zip(&truth) {
        println!(
            "frame {:2}: status {:3} angle {:>10.6} deg, truth {:>6.3} deg, error {:+.4} mdeg",
            r.frame,
            r.status,
            r.angle_deg.unwrap_or(f64::NAN),
            t.angle_deg,
            (r.angle_deg.unwrap_or(f64::NAN) - t.angle_deg) * 1000.0
        );
    }
    let bad: Vec<_> = rows.iter().filter(|r| r.status != "ok").collect();
    assert!(bad.is_empty(), "frames not ok: {bad:#?}");
    let (worst, frame) = max_angle_error_mdeg(&rows, &truth);
    println!("calibration: max |angle error| = {worst:.4} mdeg (frame {frame})");
    assert!(
        worst <= 1.0,
        "calibration: max |angle - truth| = {worst:.4} mdeg at frame {frame} (limit 1 mdeg)"
    );

    let hpath = out.join("harmonics.csv");
    let header = csv_header(&hpath).unwrap();
    assert_eq!(
        header,
        [
            "cycle",
            "harmonic",
            "pp_deg",
            "pp_se_deg",
            "phase_deg",
            "phase_se_deg",
            "mean_deg"
        ],
        "harmonics.csv header"
    );
    let h = read_harmonics(&out);
    assert!(
        h.is_empty(),
        "--phases 1 must give no harmonics rows, got {h:#?}"
    );
}

/// A substrate brighter than the plate and close to its level (550 against 450 DN), its
/// texture in focus: the static layer is not separated well enough (frames up to 11.9 mdeg
/// off on this seed; README, Known limits). The run says so in its log, twice: the levels
/// are close for the texture, and much of the ROIs' texture stays still. The pull of what
/// stays still (`layers::still_pull`, 5.6 % here) is in every SE: each frame's error lies
/// within 2 of its SE (10 of 10; 6 of 10 before the pull was included).
#[test]
fn a_static_layer_near_the_plates_level_is_warned_about() {
    let mut cfg = SynthConfig {
        scenario: Scenario::calibration(),
        seed: 1084,
        ..SynthConfig::default()
    };
    cfg.scene.substrate_dn = 550.0;
    cfg.scene.plate_dn = 450.0;
    let run = synth_and_run_tiff(cfg, 1);
    let o = &run.output;
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("poorly conditioned") && err.contains("differ by"),
        "{}",
        describe(o)
    );
    // and that much of what the ROIs see stays still (5.6 % against 0.1-0.6 %)
    assert!(
        err.contains("stays still") && err.contains("which every standard error now includes"),
        "{}",
        describe(o)
    );
    let (rows, truth) = (read_rotation(&run.out), read_truth(&run.rec_dir));
    assert_eq!(rows.len(), truth.len());
    for (r, t) in rows.iter().zip(&truth).skip(1) {
        assert_eq!(r.status, "ok", "frame {}: {r:?}", r.frame);
        let (a, se) = (r.angle_deg.unwrap(), r.angle_se_deg.unwrap());
        assert!(
            (a - t.angle_deg).abs() <= 2.0 * se,
            "frame {}: error {:.2} mdeg, SE {:.2} mdeg",
            r.frame,
            (a - t.angle_deg) * 1e3,
            se * 1e3
        );
    }
}

/// A substrate as bright as the plate (500 against 500 DN), its texture in focus: no hole
/// edge to separate a static layer by, and the substrate's texture outweighs the plate's
/// grain. Every angle came out `ok` and 30-60 % low (up to 12 SE). Much of what the ROIs
/// see stays still (62 %: a pull by more than a tenth, `layers::STILL_UNTRUSTED`), so no
/// frame is `ok`: each is `untrusted`, with the reason.
#[test]
fn a_substrate_as_bright_as_the_plate_leaves_no_frame_ok() {
    let mut cfg = SynthConfig {
        scenario: sinusoid_cycles(2),
        seed: 2620,
        ..SynthConfig::default()
    };
    cfg.scene.substrate_dn = 500.0;
    cfg.scene.plate_dn = 500.0;
    let run = synth_and_run_tiff(cfg, 16);
    let rows = read_rotation(&run.out);
    assert_eq!(rows.len(), 32);
    for r in &rows {
        assert_eq!(r.status, "untrusted", "frame {}: {r:?}", r.frame);
        let why = r.reason.as_deref().unwrap_or("");
        assert!(why.contains("stays still"), "frame {}: {why}", r.frame);
    }
}
