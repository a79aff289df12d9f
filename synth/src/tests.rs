//! Tests of the synthetic recordings (`cargo test --release -p synth`).

use std::time::Instant;

use super::scene::ExactCdf;
use super::*;

fn small(scenario: Scenario) -> SynthConfig {
    SynthConfig {
        width: 256,
        height: 192,
        scenario,
        ..SynthConfig::default()
    }
}

/// Noise-free, FPN-free, untextured substrate.
fn clean(scenario: Scenario) -> SynthConfig {
    SynthConfig {
        noise: false,
        fpn: false,
        substrate_texture: false,
        ..small(scenario)
    }
}

fn optical(rec: &Recording, pose: &Pose) -> Vec<f32> {
    let mut out = vec![0.0; rec.width() * rec.height()];
    rec.render_optical_into(pose, &mut out);
    out
}

#[test]
fn synth_same_seed_same_frames() {
    let a = Recording::new(small(Scenario::sinusoid())).unwrap();
    let b = Recording::new(small(Scenario::sinusoid())).unwrap();
    assert_eq!(a.render_frame(5), b.render_frame(5));
    assert_eq!(a.background(), b.background());
    let c = Recording::new(SynthConfig {
        seed: 2,
        ..small(Scenario::sinusoid())
    })
    .unwrap();
    assert_ne!(a.render_frame(5), c.render_frame(5));
    // Temporal noise differs between frames of the same pose.
    let still = Recording::new(small(Scenario::Calibration {
        angles_deg: vec![0.0],
        drift_px: [0.0, 0.0],
    }))
    .unwrap();
    assert_ne!(still.render_frame(0), still.render_frame(1));
}

#[test]
fn synth_frame0_is_identity_render() {
    for scenario in [
        Scenario::calibration(),
        Scenario::sinusoid(),
        Scenario::long_run(),
    ] {
        let rec = Recording::new(SynthConfig {
            noise: false,
            ..small(scenario)
        })
        .unwrap();
        assert_eq!(rec.render_frame(0), rec.render_scene_at(&Pose::IDENTITY));
    }
}

#[test]
fn synth_truth_of_frame0_is_zero() {
    for scenario in [
        Scenario::calibration(),
        Scenario::large_angles(),
        Scenario::sinusoid(),
        Scenario::long_run(),
    ] {
        let rec = Recording::new(small(scenario)).unwrap();
        let t = rec.truth(0);
        assert_eq!((t.frame, t.phase, t.cycle), (0, 0, 0));
        assert_eq!(t.angle_deg, 0.0);
        assert!(t.tx_px.abs() < 1e-12 && t.ty_px.abs() < 1e-12, "{t:?}");
    }
}

#[test]
fn synth_integer_translation_is_a_shift() {
    // Checks the analytic pipeline: a 3 px shift right (and 2 down) must equal the
    // identity render moved by 3 columns (2 rows) wherever both are defined.
    let rec = Recording::new(clean(Scenario::calibration())).unwrap();
    let (w, h) = (rec.width(), rec.height());
    let a = optical(&rec, &Pose::IDENTITY);
    let b = optical(&rec, &Pose::translation(3.0, 2.0));
    let mut worst = 0.0f32;
    for r in 0..h - 2 {
        for c in 0..w - 3 {
            worst = worst.max((b[(r + 2) * w + c + 3] - a[r * w + c]).abs());
        }
    }
    assert!(worst < 1e-3, "max difference {worst} DN");
    // ... and the shift is not a no-op.
    let moved = a
        .iter()
        .zip(&b)
        .filter(|(x, y)| (*x - *y).abs() > 10.0)
        .count();
    assert!(moved > 1000, "{moved}");
}

#[test]
fn synth_table_matches_erf_reference() {
    let rec = Recording::new(SynthConfig {
        supersample: 2,
        ..clean(Scenario::calibration())
    })
    .unwrap();
    let pose = Pose {
        angle_deg: 0.73,
        tx_px: 0.31,
        ty_px: -1.17,
    };
    let fast = optical(&rec, &pose);
    let w = rec.width();
    let mut worst = 0.0f64;
    rec.scene.render_rows_with(&ExactCdf, &pose, |r, row| {
        for (c, &v) in row.iter().enumerate() {
            worst = worst.max((f64::from(fast[r * w + c]) - v).abs());
        }
    });
    assert!(worst < 1e-3, "table vs erf: {worst} DN");
}

#[test]
fn synth_sign_convention() {
    // Contract: a point right of the pivot moves up (y decreases) for a > 0.
    let centre = [127.5, 95.5];
    let pivot = [-40.0, 70.0];
    let pose = Pose::about_pivot(1.0, pivot, [0.0, 0.0], centre);
    let p = [200.0, 70.0];
    let q = pose.apply(centre, p);
    assert!(q[1] < p[1], "{q:?}");
    let expect = 70.0 - 1f64.to_radians().sin() * 240.0;
    assert!((q[1] - expect).abs() < 1e-9);
    let back = pose.invert_point(centre, q);
    assert!((back[0] - p[0]).abs() < 1e-9 && (back[1] - p[1]).abs() < 1e-9);
    // The pivot stays put.
    let pv = pose.apply(centre, pivot);
    assert!((pv[0] - pivot[0]).abs() < 1e-9 && (pv[1] - pivot[1]).abs() < 1e-9);

    // The renderer follows it: the plate's top edge near its right end moves up by the
    // predicted amount.
    let mut cfg = clean(Scenario::calibration());
    cfg.scene.grain_rms = 0.0;
    cfg.scene.specks = 0;
    let rec = Recording::new(cfg).unwrap();
    let (w, h) = (rec.width(), rec.height());
    let y0 = rec.plate_rect()[1];
    let col = (0.8 * w as f64).round() as usize;
    let pose = Pose::about_pivot(1.0, rec.pivot(), [0.0, 0.0], rec.centre());
    let (sub, plate) = (rec.config().scene.substrate_dn, rec.config().scene.plate_dn);
    let crossing = |img: &[f32]| {
        let half = 0.5 * (sub + plate);
        (1..h)
            .find_map(|r| {
                let (a, b) = (
                    f64::from(img[(r - 1) * w + col]),
                    f64::from(img[r * w + col]),
                );
                (a < half && b >= half).then(|| (r - 1) as f64 + (half - a) / (b - a))
            })
            .unwrap()
    };
    let e0 = crossing(&optical(&rec, &Pose::IDENTITY));
    let e1 = crossing(&optical(&rec, &pose));
    assert!((e0 - y0).abs() < 0.05, "identity edge {e0} vs {y0}");
    // Where does the edge line v = y0 cross column `col` under the pose?
    let [cx, cy] = rec.centre();
    let (s, c) = 1f64.to_radians().sin_cos();
    let x = col as f64 - cx - pose.tx_px;
    let predicted = cy + pose.ty_px + (y0 - cy - s * x) / c;
    assert!(e1 < e0 - 3.0, "edge must move up: {e0} -> {e1}");
    assert!(
        (e1 - predicted).abs() < 0.05,
        "edge {e1} vs predicted {predicted}"
    );
}

#[test]
fn synth_values_are_10_bit() {
    let mut cfg = small(Scenario::sinusoid());
    cfg.scene.plate_dn = 1010.0; // clips with noise and gain
    cfg.camera.mirror_dn = 1020.0;
    let rec = Recording::new(cfg).unwrap();
    let f = rec.render_frame(3);
    assert!(f.iter().all(|&v| v <= MAX_DN));
    assert!(f.contains(&MAX_DN));
    assert!(rec.background().iter().all(|&v| v <= MAX_DN));
    let normal = Recording::new(small(Scenario::sinusoid())).unwrap();
    let f = normal.render_frame(1);
    let (lo, hi) = (f.iter().min().unwrap(), f.iter().max().unwrap());
    assert!(*lo > 150 && *hi < 900, "{lo}..{hi}");
}

#[test]
fn synth_truth_harmonics_match_dft_of_truth() {
    for scenario in [Scenario::sinusoid(), Scenario::long_run()] {
        let rec = Recording::new(small(scenario)).unwrap();
        let n = rec.config().scenario.phases() as usize;
        let rows = rec.truth_rows();
        let harm = rec.truth_harmonics();
        let cycles = rec.frame_count() / n;
        assert_eq!(harm.len(), 3 * cycles);
        for h in &harm {
            let x: Vec<f64> = rows[h.cycle as usize * n..][..n]
                .iter()
                .map(|t| t.angle_deg)
                .collect();
            let k = f64::from(h.harmonic);
            let (mut re, mut im) = (0.0, 0.0);
            for (i, v) in x.iter().enumerate() {
                let th = std::f64::consts::TAU * k * i as f64 / n as f64;
                re += v * th.cos();
                im -= v * th.sin();
            }
            let pp = 4.0 / n as f64 * re.hypot(im);
            assert!((pp - h.pp_deg).abs() < 1e-12, "{h:?} vs {pp}");
            if h.pp_deg > 1e-9 {
                let ph = im.atan2(re).to_degrees();
                let d = (ph - h.phase_deg + 540.0).rem_euclid(360.0) - 180.0;
                assert!(d.abs() < 1e-6, "{h:?} vs {ph}");
            }
        }
        if let Scenario::LongRun {
            crack_cycle,
            crack_drop,
            wave,
            ..
        } = &rec.config().scenario
        {
            let before = harm[3 * (*crack_cycle as usize - 1)].pp_deg;
            let after = harm[3 * *crack_cycle as usize].pp_deg;
            assert!((before - wave.pp_deg).abs() < 1e-12);
            assert!((after - wave.pp_deg * (1.0 - crack_drop)).abs() < 1e-12);
        }
    }
}

#[test]
fn synth_truth_is_rotation_about_pivot_plus_drift() {
    let rec = Recording::new(small(Scenario::long_run())).unwrap();
    let i = rec.frame_count() - 1;
    let pose = rec.pose(i);
    let Scenario::LongRun { drift_px, .. } = rec.config().scenario else {
        unreachable!()
    };
    let p = pose.apply(rec.centre(), rec.pivot());
    assert!((p[0] - rec.pivot()[0] - drift_px[0]).abs() < 1e-9);
    assert!((p[1] - rec.pivot()[1] - drift_px[1]).abs() < 1e-9);
    let cal = Recording::new(small(Scenario::calibration())).unwrap();
    let angles: Vec<f64> = cal.truth_rows().iter().map(|t| t.angle_deg).collect();
    assert_eq!(angles[1..], CALIBRATION_ANGLES_DEG);
}

#[test]
fn synth_mask_covers_plate_not_substrate() {
    let rec = Recording::new(small(Scenario::calibration())).unwrap();
    let (w, h) = (rec.width(), rec.height());
    let m = rec.mask();
    let [x0, y0, x1, y1] = rec.plate_rect();
    let at = |x: f64, y: f64| m[y as usize * w + x as usize];
    assert_eq!(at(0.5 * (x0.max(0.0) + x1), 0.5 * (y0 + y1)), 255);
    assert_eq!(at(0.5 * (x0.max(0.0) + x1), y0 - 3.0), 0);
    assert_eq!(at(0.5 * (x0.max(0.0) + x1), y0 + 1.0), 0, "eroded");
    assert_eq!(at(x1 + 3.0, 0.5 * (y0 + y1)), 0);
    assert_eq!(m[0], 0);
    assert!(m.iter().all(|&v| v == 0 || v == 255));
    let on = m.iter().filter(|&&v| v == 255).count() as f64;
    let area = (x1 - x0.max(0.0) - 4.0) * (y1 - y0 - 4.0);
    assert!((on / area - 1.0).abs() < 0.05, "{on} vs {area}");
    let _ = h;
}

#[test]
fn synth_write_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = small(Scenario::Sinusoid {
        phases: 4,
        cycles: 2,
        wave: Waveform::default(),
    });
    cfg.width = 64;
    cfg.height = 48;
    let rec = Recording::new(cfg).unwrap();
    rec.write(dir.path(), Format::Both).unwrap();
    for f in [
        "background.png",
        "mask.png",
        "truth.csv",
        "truth_harmonics.csv",
        "scene.json",
    ] {
        assert!(dir.path().join(f).is_file(), "{f}");
    }
    // PNG frames hold the exact values.
    let png = ::image::open(dir.path().join("frames/frame_00003.png"))
        .unwrap()
        .into_luma16();
    assert_eq!(png.dimensions(), (64, 48));
    assert_eq!(png.into_raw(), rec.render_frame(3));
    // The TIFF stack has one page per frame, read back with the `tiff` crate.
    let file = std::fs::File::open(dir.path().join("frames.tiff")).unwrap();
    let mut dec = tiff::decoder::Decoder::new(std::io::BufReader::new(file)).unwrap();
    let mut pages = Vec::new();
    loop {
        assert_eq!(dec.dimensions().unwrap(), (64, 48));
        match dec.read_image().unwrap() {
            tiff::decoder::DecodingResult::U16(v) => pages.push(v),
            _ => panic!("page is not 16-bit"),
        }
        if !dec.more_images() {
            break;
        }
        dec.next_image().unwrap();
    }
    assert_eq!(pages.len(), rec.frame_count());
    assert_eq!(pages[5], rec.render_frame(5));
    let truth = std::fs::read_to_string(dir.path().join("truth.csv")).unwrap();
    assert_eq!(
        truth.lines().next(),
        Some("frame,phase,cycle,angle_deg,tx_px,ty_px")
    );
    assert_eq!(truth.lines().count(), 1 + rec.frame_count());
    let harm = std::fs::read_to_string(dir.path().join("truth_harmonics.csv")).unwrap();
    assert_eq!(harm.lines().next(), Some("cycle,harmonic,pp_deg,phase_deg"));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("scene.json")).unwrap())
            .unwrap();
    assert_eq!(json["config"]["seed"], 1);
    assert_eq!(json["frame_count"], 8);
}

#[test]
fn synth_rejects_bad_config() {
    let bad = SynthConfig {
        supersample: 0,
        ..SynthConfig::default()
    };
    assert!(matches!(
        Recording::new(bad),
        Err(SynthError::InvalidConfig(_))
    ));
}

/// Timing, not a check: `cargo test --release -p synth synth_render_speed -- --ignored --nocapture`.
#[test]
#[ignore]
fn synth_render_speed() {
    for (w, h) in [(640, 480), (1534, 1024)] {
        let rec = Recording::new(SynthConfig {
            width: w,
            height: h,
            ..SynthConfig::default()
        })
        .unwrap();
        let mut buf = vec![0; w as usize * h as usize];
        rec.render_frame_into(1, &mut buf);
        let reps = 10;
        let t = Instant::now();
        for i in 0..reps {
            rec.render_frame_into(1 + i, &mut buf);
        }
        let ms = t.elapsed().as_secs_f64() * 1e3 / reps as f64;
        println!("{w}x{h} 3x3 supersampling, noise+FPN: {ms:.1} ms/frame");
    }
}

#[test]
fn the_strobe_scales_each_frame_s_light_as_configured() {
    let steady = Recording::new(SynthConfig::default()).unwrap();
    assert!((0..steady.frame_count()).all(|i| steady.light(i) == 1.0));
    let mut cfg = SynthConfig::default();
    cfg.camera.strobe_drift = -0.1;
    let drifting = Recording::new(cfg.clone()).unwrap();
    let n = drifting.frame_count();
    assert!((drifting.light(n - 1) - 0.9).abs() < 1e-12);
    assert!((drifting.light(n / 2) - (1.0 - 0.1 * (n / 2) as f64 / (n - 1) as f64)).abs() < 1e-12);
    cfg.camera.strobe_drift = 0.0;
    cfg.camera.strobe_jitter = 0.02;
    let jittery = Recording::new(cfg).unwrap();
    let l: Vec<f64> = (0..n).map(|i| jittery.light(i)).collect();
    let rms = (l.iter().map(|v| (v - 1.0).powi(2)).sum::<f64>() / n as f64).sqrt();
    // 64 draws know an rms to about +/-9 %
    assert!(rms > 0.015 && rms < 0.025, "rms {rms}");
    // the same frame gets the same pulse whenever it is rendered
    assert_eq!(jittery.light(5), jittery.light(5));
    // and the frame's values follow it (no noise, no FPN: the optical image times light)
    let c = SynthConfig {
        noise: false,
        fpn: false,
        ..jittery.config().clone()
    };
    let quiet = Recording::new(c).unwrap();
    let (a, b) = (quiet.render_frame(3), quiet.render_scene_at(&quiet.pose(3)));
    let ratio = a.iter().map(|&v| v as f64).sum::<f64>() / b.iter().map(|&v| v as f64).sum::<f64>();
    assert!(
        (ratio - quiet.light(3)).abs() < 1e-3,
        "{ratio} against {}",
        quiet.light(3)
    );
}
