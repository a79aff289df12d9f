//! Bad input through the real processes: a bad frame keeps its row with an empty angle, a
//! status and a reason naming the file or frame, the run goes on, the exit code says frames
//! were skipped (1), and summary.json lists every skipped frame; bad setups fail (2) with a
//! message that names the culprit, before or instead of producing results.

use image::{ImageBuffer, Luma};
use std::path::Path;
use synth::{Format, Scenario};
use tests::*;

fn save16(path: &Path, w: u32, h: u32, v: impl Fn(u32, u32) -> u16) {
    let img: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_fn(w, h, |x, y| Luma([v(x, y)]));
    img.save(path).unwrap();
}

fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn bad_frames_keep_their_rows_and_the_run_goes_on() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    let rec = synth(&rec_dir, small(Scenario::calibration()), Format::Png);
    let frames = rec_dir.join("frames");
    let f = |i: usize| frames.join(format!("frame_{i:05}.png"));
    // 3: truncated PNG; 4: a text file named like a frame; 5: another size; 6: 8-bit;
    // 7: all zero; 8: saturated
    let bytes = std::fs::read(f(3)).unwrap();
    std::fs::write(f(3), &bytes[..bytes.len() / 2]).unwrap();
    std::fs::write(f(4), "this is not an image\n").unwrap();
    save16(&f(5), 160, 120, |x, y| ((x * 7 + y * 3) % 1000) as u16);
    let orig6 = image::open(f(6)).unwrap().into_luma16();
    let eight: ImageBuffer<Luma<u8>, Vec<u8>> = ImageBuffer::from_fn(320, 240, |x, y| {
        Luma([(orig6.get_pixel(x, y)[0] / 4) as u8])
    });
    eight.save(f(6)).unwrap();
    save16(&f(7), 320, 240, |_, _| 0);
    save16(&f(8), 320, 240, |_, _| u16::MAX);

    let mut args = run_args(&frames, &rec_dir, 1, &out);
    args.extend(["--roi-size", "32"].map(String::from));
    let o = run_microvision(&args);
    println!("{}", describe(&o));
    assert_eq!(
        o.status.code(),
        Some(1),
        "exit code must say frames were skipped: {}",
        describe(&o)
    );

    let rows = read_rotation(&out);
    assert_eq!(rows.len(), rec.frame_count(), "every frame keeps its row");
    let expect = [
        (3usize, "bad_frame", "frame_00003.png"),
        (4, "bad_frame", "frame_00004.png"),
        (5, "invalid", "size"),
        (6, "invalid", "8-bit"),
        (7, "invalid", "blank"),
        (8, "invalid", "saturated"),
    ];
    for (i, status, why) in expect {
        let r = &rows[i];
        println!("frame {i}: status {} reason {:?}", r.status, r.reason);
        assert_eq!(r.status, status, "frame {i}: {r:?}");
        assert!(r.angle_deg.is_none(), "frame {i} has an angle: {r:?}");
        let reason = r.reason.clone().unwrap_or_default();
        assert!(
            reason.contains(why),
            "frame {i}: reason {reason:?} lacks {why:?}"
        );
        // every skipped frame names its file, invalid ones as "frame N (path): why"
        let file = format!("frame_{i:05}.png");
        assert!(
            reason.contains(&file),
            "frame {i}: reason {reason:?} does not name {file}"
        );
        if status == "invalid" {
            assert!(
                reason.starts_with(&format!("frame {i} (")),
                "frame {i}: reason {reason:?}"
            );
            // and the estimator says so on stderr, as the producer does for bad frames
            let stderr = String::from_utf8_lossy(&o.stderr);
            assert!(
                stderr.contains(&format!("mv-estimator: invalid frame {i} (")),
                "no stderr line for invalid frame {i}: {stderr}"
            );
        }
    }
    let truth = rec.truth_rows();
    for (i, r) in rows.iter().enumerate() {
        if expect.iter().any(|e| e.0 == i) {
            continue;
        }
        assert_eq!(r.status, "ok", "frame {i}: {r:?}");
        let err = (r.angle_deg.unwrap() - truth[i].angle_deg).abs() * 1000.0;
        // 320x240 with 32-px ROIs over the in-focus substrate: the intact recording's
        // worst frame is 1.74 mdeg (2.36 without the static layer); 1.64 measured here
        assert!(err <= 2.5, "frame {i} error {err:.3} mdeg after bad frames");
    }
    let s = read_summary(&out);
    let skipped = s["skipped"]
        .as_array()
        .expect("summary.json lists skipped frames");
    let listed: Vec<u64> = skipped.iter().filter_map(|v| v["frame"].as_u64()).collect();
    println!("summary skipped: {listed:?}");
    for (i, _, _) in expect {
        assert!(
            listed.contains(&(i as u64)),
            "frame {i} missing from summary.json skipped: {skipped:?}"
        );
    }
    for v in skipped {
        assert!(
            v["reason"].as_str().is_some_and(|r| !r.is_empty()),
            "skipped entry without a reason: {v}"
        );
    }
}

#[test]
fn tiff_stack_with_a_cut_last_page() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    let mut sc = Scenario::sinusoid();
    if let Scenario::Sinusoid { phases, cycles, .. } = &mut sc {
        *phases = 8;
        *cycles = 3;
    }
    let rec = synth(&rec_dir, small(sc), Format::Tiff);
    let stack = rec_dir.join("frames.tiff");
    let bytes = std::fs::read(&stack).unwrap();
    // the last page's pixels are stored last: cut into them
    std::fs::write(&stack, &bytes[..bytes.len() - 320 * 240]).unwrap();
    let mut args = run_args(&stack, &rec_dir, 8, &out);
    args.extend(["--roi-size", "32"].map(String::from));
    let o = run_microvision(&args);
    println!("{}", describe(&o));
    assert_eq!(o.status.code(), Some(1), "{}", describe(&o));
    let rows = read_rotation(&out);
    assert_eq!(rows.len(), rec.frame_count(), "the cut page keeps its row");
    let last = rows.last().unwrap();
    assert_eq!(last.status, "bad_frame", "{last:?}");
    assert!(last.angle_deg.is_none());
    assert!(rows[..rows.len() - 1].iter().all(|r| r.status == "ok"));
    // cycles 0 and 1 are complete; cycle 2 lost its last phase
    let h = read_harmonics(&out);
    let cycles: std::collections::BTreeSet<u64> = h.iter().map(|r| r.cycle).collect();
    assert_eq!(cycles.into_iter().collect::<Vec<_>>(), vec![0, 1]);
}

/// Frame 0 is the reference: when it cannot be read (or is blank), the run stops (exit 2)
/// with a message naming it, and its row is `bad_frame` with the decoder's reason
/// (`invalid`, blank). It used to go on from frame 1 whenever the first frames were held
/// (learning the static layer, or finding the mask), with every frame measured against
/// frame 1's pose and `ok`.
#[test]
fn an_unreadable_reference_stops_the_run() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    synth(&rec_dir, small(Scenario::sinusoid()), Format::Png);
    let frames = rec_dir.join("frames");
    let f0 = frames.join("frame_00000.png");
    let bytes = std::fs::read(&f0).unwrap();
    std::fs::write(&f0, &bytes[..bytes.len() / 3]).unwrap();
    let cases = [
        (true, "is unreadable", "bad_frame"),
        (false, "is unreadable", "bad_frame"),
    ];
    for (masked, says, status) in cases
        .into_iter()
        .chain([(true, "cannot be measured", "invalid")])
    {
        if status == "invalid" {
            // an all-zero reference (it blamed its first ROI: "no texture")
            save16(&f0, 320, 240, |_, _| 0);
        }
        let out = tmp.path().join(format!("out_{masked}_{status}"));
        let mut args = run_args(&frames, &rec_dir, 16, &out);
        args.extend(["--roi-size", "32"].map(String::from));
        if !masked {
            let at = args.iter().position(|a| a == "--mask").unwrap();
            args.drain(at..at + 2);
        }
        let e = must_fail(&args, &format!("unreadable frame 0, mask {masked}"));
        assert!(
            e.contains(&format!("frame 0 (the reference) {says}")) && e.contains("frame_00000.png"),
            "{e}"
        );
        // never a measured frame; frame 0's row when the sink took it before the run
        // ended (on a loaded CI machine it once had not: the estimator stops at once, and
        // the sink may still be starting; the message above is the guarantee)
        let rows = read_rotation(&out);
        assert!(rows.len() <= 1, "at most frame 0's row: {rows:?}");
        if let Some(r) = rows.first() {
            assert_eq!(r.status, status, "{r:?}");
            let reason = r.reason.clone().unwrap_or_default();
            assert!(reason.contains("frame_00000.png"), "{reason}");
        }
    }
}

/// A file missing from a PNG sequence's numbering is a frame lost at the source: its row
/// is `dropped` with that reason, and every later frame keeps its phase (they all moved
/// one phase early before, which turned the harmonics' phase by 22.5 deg).
#[test]
fn a_file_missing_from_the_numbering_keeps_the_phases() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    let rec = synth(&rec_dir, small(Scenario::sinusoid()), Format::Png);
    let frames = rec_dir.join("frames");
    std::fs::remove_file(frames.join("frame_00005.png")).unwrap();
    let mut args = run_args(&frames, &rec_dir, 16, &out);
    args.extend(["--roi-size", "32"].map(String::from));
    let o = run_microvision(&args);
    println!("{}", describe(&o));
    assert!(
        stderr(&o).contains("the numbering jumps from frame_00004.png to frame_00006.png"),
        "{}",
        describe(&o)
    );
    let rows = read_rotation(&out);
    assert_eq!(
        rows.len(),
        rec.frame_count(),
        "the missing frame keeps its row"
    );
    let truth = rec.truth_rows();
    for (i, r) in rows.iter().enumerate() {
        if i == 5 {
            assert_eq!(r.status, "dropped", "{r:?}");
            assert!(
                r.reason
                    .as_deref()
                    .unwrap_or("")
                    .contains("lost at the source"),
                "{r:?}"
            );
            continue;
        }
        assert_eq!(r.status, "ok", "frame {i}: {r:?}");
        assert_eq!(r.phase as usize, i % 16, "frame {i}: {r:?}");
        let err = (r.angle_deg.unwrap() - truth[i].angle_deg).abs() * 1000.0;
        assert!(err <= 2.5, "frame {i}: error {err:.3} mdeg");
    }
}

/// Runs a setup that must fail; returns stderr.
fn must_fail(args: &[String], what: &str) -> String {
    let o = run_microvision_timeout(args, std::time::Duration::from_secs(60));
    let e = stderr(&o);
    println!("{what}: exit {:?}: {}", o.status.code(), e.trim());
    assert_eq!(o.status.code(), Some(2), "{what}: {}", describe(&o));
    e
}

#[test]
fn bad_setups_fail_with_a_message_naming_the_culprit() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    synth(&rec_dir, small(Scenario::calibration()), Format::Both);
    let frames = rec_dir.join("frames");
    let base = |out: &str| {
        let mut a = run_args(&frames, &rec_dir, 1, &tmp.path().join(out));
        a.extend(["--roi-size", "32"].map(String::from));
        a
    };
    let set = |mut a: Vec<String>, flag: &str, value: &Path| {
        let i = a.iter().position(|x| x == flag).expect("flag present");
        a[i + 1] = value.display().to_string();
        a
    };

    // a mask with no room for one ROI
    let tiny = tmp.path().join("tiny_mask.png");
    let m: ImageBuffer<Luma<u8>, Vec<u8>> = ImageBuffer::from_fn(320, 240, |x, y| {
        Luma([if x < 20 && y < 20 { 255 } else { 0 }])
    });
    m.save(&tiny).unwrap();
    let e = must_fail(&set(base("o1"), "--mask", &tiny), "mask with no room");
    assert!(
        e.contains("tiny_mask.png") && e.contains("no 32x32 ROI"),
        "{e}"
    );

    // mask and background of another size
    let big = tmp.path().join("big.png");
    save16(&big, 400, 300, |x, _| x as u16);
    let e = must_fail(&set(base("o2"), "--mask", &big), "mask of another size");
    assert!(e.contains("big.png") && e.contains("400x300"), "{e}");
    let e = must_fail(
        &set(base("o3"), "--background", &big),
        "background of another size",
    );
    assert!(e.contains("background") && e.contains("400x300"), "{e}");

    // ROIs partly outside the frame
    let rois = tmp.path().join("rois.csv");
    std::fs::write(&rois, "x,y,w,h\n10,10,32,32\n60,10,32,32\n300,200,64,64\n").unwrap();
    let mut a = base("o4");
    a.extend(["--rois".into(), rois.display().to_string()]);
    let e = must_fail(&a, "ROI outside");
    assert!(e.contains("ROI 2") && e.contains("not inside"), "{e}");

    // phases that cannot give harmonics, and a recording shorter than one cycle
    let mut a = base("o5");
    let i = a.iter().position(|x| x == "--phases").unwrap();
    a[i + 1] = "2".into();
    let e = must_fail(&a, "phases 2");
    assert!(e.contains("at least 3"), "{e}");
    a[i + 1] = "16".into();
    let e = must_fail(&a, "shorter than one cycle");
    assert!(e.contains("fewer than one cycle"), "{e}");
    let a = set(a, "--replay", &rec_dir.join("frames.tiff"));
    let e = must_fail(&a, "TIFF stack shorter than one cycle");
    assert!(
        e.contains("11 pages") && e.contains("fewer than one cycle"),
        "{e}"
    );

    // a blank or saturated background: said, and the run goes on without it (a
    // noise-free synthetic recording's mirror is uniform)
    for (name, v, says) in [
        ("bg0.png", 0u16, "blank"),
        ("bgsat.png", u16::MAX, "saturated"),
    ] {
        let bg = tmp.path().join(name);
        // (the saturated one with one pixel below full scale: not blank)
        save16(
            &bg,
            320,
            240,
            |x, y| if x + y == 0 && v > 0 { 7 } else { v },
        );
        let o = run_microvision_timeout(
            &set(base(&format!("o5c_{name}")), "--background", &bg),
            std::time::Duration::from_secs(120),
        );
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(0), "{name}: {}", describe(&o));
        assert!(
            e.contains(name) && e.contains(says) && e.contains("as without --background"),
            "{e}"
        );
    }

    // a PNG named .tif
    let fake = tmp.path().join("fake.tif");
    std::fs::copy(rec_dir.join("mask.png"), &fake).unwrap();
    let e = must_fail(&set(base("o5b"), "--replay", &fake), "PNG named .tif");
    assert!(
        e.contains("fake.tif") && e.contains("not a readable TIFF"),
        "{e}"
    );

    // empty folder, missing path
    let empty = tmp.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let e = must_fail(&set(base("o6"), "--replay", &empty), "empty folder");
    assert!(e.contains("no PNG or TIFF frames"), "{e}");
    let missing = tmp.path().join("nope");
    let e = must_fail(&set(base("o7"), "--replay", &missing), "missing path");
    assert!(e.contains("nope") && e.contains("does not exist"), "{e}");

    // config files with an unknown and an ill-typed key
    let cfg = tmp.path().join("bad.toml");
    std::fs::write(&cfg, "roi-size = 32\nwindow_cycle = 4\n").unwrap();
    let mut a = base("o8");
    a.extend(["--config".into(), cfg.display().to_string()]);
    let e = must_fail(&a, "unknown key");
    assert!(e.contains("window_cycle") && e.contains("bad.toml"), "{e}");
    std::fs::write(&cfg, "roi-size = \"big\"\n").unwrap();
    let e = must_fail(&a, "ill-typed key");
    assert!(e.contains("bad.toml") && e.contains("roi-size"), "{e}");
}
