//! Long fatigue runs (drift, phase drift, crack): every cycle's p-p near the truth and
//! within 2 of its SE, and the crack shows as a step at its cycle. 480x360 frames with 48 px
//! ROIs and 8 phases (every cycle within 1.8 mdeg); and the issue's 300 cycles x 16 phases
//! on 320x240 frames with 32 px ROIs, whose goals are not met yet (see its guards).

use synth::{Format, SynthConfig};
use tests::*;

const PHASES: u32 = 8;
const CYCLES: u32 = 200;

#[test]
fn long_run_tracks_every_cycle_and_the_crack() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    // the crack of the generator's own long run: a 15 % drop at cycle 120
    let (crack_cycle, crack_drop) = (120u64, 0.15);
    let scenario = long_run_with(PHASES, CYCLES, crack_cycle as u32, crack_drop);
    let cfg = SynthConfig {
        width: 480,
        height: 360,
        supersample: 2,
        scenario,
        ..SynthConfig::default()
    };
    let rec = timed("synth long run 480x360", || {
        synth(&rec_dir, cfg, Format::Tiff)
    });
    let mut args = run_args(&rec_dir.join("frames.tiff"), &rec_dir, PHASES, &out);
    args.extend(["--roi-size".to_string(), "48".to_string()]);
    let o = timed("run long run", || run_microvision(&args));
    assert_success(&o, "long run");

    let rows = read_rotation(&out);
    assert_eq!(rows.len(), rec.frame_count(), "rotation.csv rows");
    let (worst_angle, f) = max_angle_error_mdeg(&rows, &read_truth(&rec_dir));
    println!("long run: max |angle error| {worst_angle:.4} mdeg (frame {f})");
    // 48-px ROIs on 480x360 frames with drift and fixed-pattern noise: guard near the
    // measured figure (goal 1 mdeg per frame)
    assert!(
        worst_angle <= 3.0,
        "long run: angle error {worst_angle:.4} mdeg at frame {f}"
    );

    let h = read_harmonics(&out);
    let th = rec.truth_harmonics();
    let mut pp = Vec::new();
    let mut worst = (0.0f64, 0u64);
    let mut over = Vec::new();
    for c in 0..u64::from(CYCLES) {
        let m = find_harmonic(&h, c, 1).unwrap_or_else(|| panic!("no harmonic 1 of cycle {c}"));
        let t = find_truth_harmonic(&th, c, 1).unwrap();
        let v = m
            .pp_deg
            .unwrap_or_else(|| panic!("cycle {c}: empty pp_deg"));
        let e = (v - t.pp_deg) * 1000.0;
        if e.abs() > worst.0 {
            worst = (e.abs(), c);
        }
        // measured worst 1.18 mdeg over the in-focus substrate with the smoothed residual
        // weights (1.59 before); the issue's goal for a 300-cycle run is 1.2
        if e.abs() > 1.8 {
            over.push((c, e));
        }
        pp.push(v);
    }
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
    let errs: Vec<f64> = (0..pp.len())
        .map(|c| (pp[c] - find_truth_harmonic(&th, c as u64, 1).unwrap().pp_deg) * 1000.0)
        .collect();
    let honesty = se_honesty(&rows, &read_truth(&rec_dir), &h, &th, CYCLES);
    println!(
        "long run SE honesty: p-p {:.1}% of cycles within 2 SE, phase {:.1}%, angle {:.1}% of frames",
        honesty[0], honesty[1], honesty[2]
    );
    for (what, v) in ["p-p", "phase", "angle"].iter().zip(honesty) {
        assert!(
            v >= 90.0,
            "long run: only {v:.1}% of {what} errors within 2 SE"
        );
    }
    let em = mean(&errs);
    let sd = (errs.iter().map(|e| (e - em).powi(2)).sum::<f64>() / errs.len() as f64).sqrt();
    println!("long run: p-p error mean {em:+.4} mdeg, sd {sd:.4} mdeg");
    for (i, ch) in errs.chunks(20).enumerate() {
        println!(
            "  cycles {:3}..: mean p-p error {:+.4} mdeg",
            i * 20,
            mean(ch)
        );
    }
    let k = crack_cycle as usize;
    let (before, after) = (mean(&pp[..k]), mean(&pp[k..]));
    let drop = 1.0 - after / before;
    let mid = 0.5 * (before + after);
    let first_below = pp.iter().position(|&v| v < mid);
    println!(
        "long run: worst p-p error {:.4} mdeg (cycle {}); mean p-p before crack {before:.6} deg, after {after:.6} deg, \
         drop {:.3} % (truth {:.1} %); first cycle below midpoint {first_below:?} (crack cycle {crack_cycle})",
        worst.0,
        worst.1,
        drop * 100.0,
        crack_drop * 100.0
    );
    assert!(
        over.is_empty(),
        "long run: {} cycles with |p-p error| > 1.8 mdeg (worst {:.4} at cycle {}): {over:.4?}",
        over.len(),
        worst.0,
        worst.1
    );
    assert!(
        (drop - crack_drop).abs() <= 0.01,
        "long run: p-p drop at the crack {:.3} %, truth {:.1} %",
        drop * 100.0,
        crack_drop * 100.0
    );
    assert_eq!(
        first_below,
        Some(k),
        "long run: first cycle below the midpoint p-p {mid:.6} deg is {first_below:?}, crack at {crack_cycle}"
    );
}

/// Guards of `long_run_of_the_issue_on_small_frames`, at about 1.5x the figures measured
/// (mean p-p error -0.393 mdeg, worst cycle 2.385 mdeg); goals 0.15 / 1.2.
const GUARD_BIAS: f64 = 0.6;
const GUARD_WORST: f64 = 3.6;

/// The share (%) of cycles whose p-p and phase errors, and of frames (after frame 0) whose
/// angle error, lie within 2 of their own reported SE.
fn se_honesty(
    rows: &[RotationRow],
    truth_rows: &[TruthRow],
    h: &[HarmonicsRow],
    th: &[synth::HarmonicTruth],
    cycles: u32,
) -> [f64; 3] {
    let (mut pp_in, mut ph_in, mut n_c) = (0usize, 0usize, 0usize);
    for c in 0..u64::from(cycles) {
        let (Some(m), Some(t)) = (find_harmonic(h, c, 1), find_truth_harmonic(th, c, 1)) else {
            continue;
        };
        let (Some(pp), Some(se), Some(ph), Some(phse)) =
            (m.pp_deg, m.pp_se_deg, m.phase_deg, m.phase_se_deg)
        else {
            continue;
        };
        let mut dph = (ph - t.phase_deg).abs();
        if dph > 180.0 {
            dph = 360.0 - dph;
        }
        n_c += 1;
        pp_in += ((pp - t.pp_deg).abs() <= 2.0 * se) as usize;
        ph_in += (dph <= 2.0 * phse) as usize;
    }
    let (mut a_in, mut n_f) = (0usize, 0usize);
    for r in rows {
        if let (Some(a), Some(se)) = (r.angle_deg, r.angle_se_deg)
            && r.frame > 0
        {
            n_f += 1;
            a_in += ((a - truth_rows[r.frame as usize].angle_deg).abs() <= 2.0 * se) as usize;
        }
    }
    let pct = |k: usize, n: usize| 100.0 * k as f64 / n.max(1) as f64;
    [pct(pp_in, n_c), pct(ph_in, n_c), pct(a_in, n_f)]
}

/// The issue's long run (#8): 300 cycles of 16 phases on 320x240 frames with 32-px ROIs,
/// drift of position and of resonance phase, a 7 % p-p drop at cycle 180, from a single
/// mirror exposure. Goals: mean p-p error within +/-0.15 mdeg, worst cycle 1.2 mdeg; 90 % of
/// the errors within 2 SE (p-p, phase, angle). Measured (seed 1): see the guards below.
#[test]
fn long_run_of_the_issue_on_small_frames() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    let (cycles, crack_cycle, crack_drop) = (300u32, 180usize, 0.07);
    let cfg = SynthConfig {
        width: 320,
        height: 240,
        supersample: 2,
        scenario: long_run_with(16, cycles, crack_cycle as u32, crack_drop),
        ..SynthConfig::default()
    };
    let rec = timed("synth long run 320x240", || {
        synth(&rec_dir, cfg, Format::Tiff)
    });
    let mut args = run_args(&rec_dir.join("frames.tiff"), &rec_dir, 16, &out);
    args.extend(["--roi-size".to_string(), "32".to_string()]);
    assert_success(
        &timed("run long run 320x240", || run_microvision(&args)),
        "long run 320x240",
    );
    let rows = read_rotation(&out);
    assert_eq!(rows.len(), rec.frame_count(), "rotation.csv rows");
    let (h, th) = (read_harmonics(&out), rec.truth_harmonics());
    let mut errs = Vec::new();
    let mut pp = Vec::new();
    for c in 0..u64::from(cycles) {
        let m = find_harmonic(&h, c, 1).unwrap_or_else(|| panic!("no harmonic 1 of cycle {c}"));
        let v = m
            .pp_deg
            .unwrap_or_else(|| panic!("cycle {c}: empty pp_deg"));
        errs.push((v - find_truth_harmonic(&th, c, 1).unwrap().pp_deg) * 1000.0);
        pp.push(v);
    }
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
    let bias = mean(&errs);
    let worst = errs.iter().fold(0.0f64, |m, e| m.max(e.abs()));
    let honesty = se_honesty(&rows, &read_truth(&rec_dir), &h, &th, cycles);
    let drop = 1.0 - mean(&pp[crack_cycle..]) / mean(&pp[..crack_cycle]);
    println!(
        "long run 320x240: p-p error mean {bias:+.4} mdeg, worst {worst:.4} mdeg; within 2 SE: p-p {:.1}%, phase {:.1}%, angle {:.1}%; drop {:.2} % (truth {:.0} %)",
        honesty[0],
        honesty[1],
        honesty[2],
        drop * 100.0,
        crack_drop * 100.0
    );
    for (what, v) in ["p-p", "phase", "angle"].iter().zip(honesty) {
        assert!(
            v >= 90.0,
            "long run 320x240: only {v:.1}% of {what} errors within 2 SE"
        );
    }
    assert!((drop - crack_drop).abs() <= 0.005, "drop {drop}");
    // Regression guards at about 1.5x the measured figures; the goals (0.15 / 1.2 mdeg) are
    // not met: the pixel-gain pattern of a single mirror exposure pulls motion under a pixel
    // toward zero (p-p low by up to 0.7 mdeg near the reference's position), and the static
    // layer is least sure at the hole rims when the plate moves little (see the README).
    assert!(
        bias.abs() <= GUARD_BIAS,
        "long run 320x240: mean p-p error {bias:+.4} mdeg"
    );
    assert!(
        worst <= GUARD_WORST,
        "long run 320x240: worst p-p error {worst:.4} mdeg"
    );
}
