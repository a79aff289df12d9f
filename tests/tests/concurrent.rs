//! Two pipelines at the same time on different recordings: no crosstalk.

use std::time::Instant;
use synth::{Format, Scenario, SynthConfig};
use tests::*;

#[test]
fn two_concurrent_pipelines_keep_their_own_data() {
    ensure_built();
    let tmp = tempdir();
    let cal_dir = tmp.path().join("cal");
    let sin_dir = tmp.path().join("sin");
    let (cal_out, sin_out) = (tmp.path().join("cal_out"), tmp.path().join("sin_out"));
    synth(
        &cal_dir,
        SynthConfig {
            scenario: Scenario::calibration(),
            seed: 7,
            ..SynthConfig::default()
        },
        Format::Png,
    );
    let sin = synth(
        &sin_dir,
        SynthConfig {
            scenario: Scenario::sinusoid(),
            seed: 11,
            ..SynthConfig::default()
        },
        Format::Png,
    );

    let t = Instant::now();
    // the shorter one paced so that both certainly overlap in time
    let mut cal_args = run_args(&cal_dir.join("frames"), &cal_dir, 1, &cal_out);
    cal_args.extend(["--fps".to_string(), "10".to_string()]);
    let a = spawn_microvision(&cal_args);
    let b = spawn_microvision(&run_args(&sin_dir.join("frames"), &sin_dir, 16, &sin_out));
    let (ca, cb) = (a.id(), b.id());
    let oa = wait_with_timeout(a, RUN_TIMEOUT).unwrap();
    let ob = wait_with_timeout(b, RUN_TIMEOUT).unwrap();
    println!(
        "two pipelines (launchers {ca}, {cb}): {:.2} s",
        t.elapsed().as_secs_f64()
    );
    assert_success(&oa, "calibration pipeline");
    assert_success(&ob, "sinusoid pipeline");

    let cal_rows = read_rotation(&cal_out);
    let sin_rows = read_rotation(&sin_out);
    assert_eq!(cal_rows.len(), 11, "calibration rotation.csv rows");
    assert_eq!(sin_rows.len(), 64, "sinusoid rotation.csv rows");
    let (ec, fc) = max_angle_error_mdeg(&cal_rows, &read_truth(&cal_dir));
    let (es, fs) = max_angle_error_mdeg(&sin_rows, &read_truth(&sin_dir));
    println!(
        "calibration: max angle error {ec:.4} mdeg (frame {fc}); sinusoid: {es:.4} mdeg (frame {fs})"
    );
    assert!(
        ec <= 1.0,
        "calibration (concurrent): max angle error {ec:.4} mdeg at frame {fc}"
    );
    assert!(
        es <= 1.0,
        "sinusoid (concurrent): max angle error {es:.4} mdeg at frame {fs}"
    );
    assert!(
        read_harmonics(&cal_out).is_empty(),
        "calibration got harmonics rows"
    );
    let h = read_harmonics(&sin_out);
    let th = sin.truth_harmonics();
    for c in 0..4 {
        let m = find_harmonic(&h, c, 1)
            .unwrap_or_else(|| panic!("sinusoid: no harmonic 1 of cycle {c}"));
        let t = find_truth_harmonic(&th, c, 1).unwrap();
        let e = (m.pp_deg.unwrap() - t.pp_deg) * 1000.0;
        println!("sinusoid cycle {c}: pp error {e:+.4} mdeg");
        assert!(
            e.abs() <= 2.0,
            "sinusoid (concurrent) cycle {c}: p-p error {e:.4} mdeg"
        );
    }
    let (sa, sb) = (read_summary(&cal_out), read_summary(&sin_out));
    let (pa, pb) = (&sa["run"]["pipeline"], &sb["run"]["pipeline"]);
    println!("pipelines: {pa} and {pb}");
    assert_ne!(pa, pb, "both runs used the same pipeline name");
    assert_eq!(
        sa["counts"]["frames"], 11,
        "calibration summary counts: {}",
        sa["counts"]
    );
    assert_eq!(
        sb["counts"]["frames"], 64,
        "sinusoid summary counts: {}",
        sb["counts"]
    );
    // the static layer is learnt from the sinusoid's first cycle: the scale uncertainty its
    // SEs include (0.09-0.11 % on the generator's 640x480 sinusoids); none without a cycle
    let scale = sb["static_layer_scale_se"]
        .as_f64()
        .expect("a scale SE in the summary");
    assert!(
        scale > 1e-4 && scale < 5e-3,
        "static_layer_scale_se {scale}"
    );
    assert!(
        sa["static_layer_scale_se"].is_null(),
        "{}",
        sa["static_layer_scale_se"]
    );
}
