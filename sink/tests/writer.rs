//! The result writer, driven directly (no IPC).

use shared::Config;
use shared::wire::{
    EstimateMsg, HarmonicsMsg, RoiState, RoiStateMsg, Status, harmonics_kind, set_text,
};
use sink::alarms::{Direction, Quantity};
use sink::writer::{EVENTS_HEADER, HARMONICS_HEADER, ROIS_HEADER, ROTATION_HEADER, WINDOW_HEADER};
use sink::{EndState, ResultWriter, RunMeta, Summary, WriterError};
use std::path::Path;

fn cfg(phases: u32) -> Config {
    Config {
        phases,
        ..Default::default()
    }
}

fn meta() -> RunMeta {
    RunMeta {
        pipeline: "test".into(),
        run_id: 7,
    }
}

fn ok_frame(seq: u64, phases: u32) -> EstimateMsg {
    let a = 0.5 * ((seq % phases as u64) as f64 * 0.7).sin() + 1e-7 * seq as f64;
    EstimateMsg {
        run_id: 7,
        sequence: seq,
        phase: (seq % phases as u64) as u32,
        phases,
        cycle: seq / phases as u64,
        rois_used: 20,
        rois_rejected: 1,
        iterations: 3,
        angle_deg: a,
        angle_se_deg: 1e-4,
        tx_px: 0.25,
        ty_px: -0.125,
        rms_px: 0.01,
        angle_lsq_deg: a,
        angle_wlsq_deg: a,
        angle_pairs_deg: a,
        angle_pairs_se_deg: 2e-4,
        angle_pairs_w_deg: a,
        angle_pairs_w_se_deg: 2e-4,
        compute_us: 100.0 + seq as f64,
        ..Default::default()
    }
}

fn bad_frame(seq: u64, phases: u32, status: Status, why: &str) -> EstimateMsg {
    let mut m = EstimateMsg {
        status: status as u32,
        // deliberately non-NaN: a non-ok row must still have empty measurement cells
        angle_deg: 3.0,
        ..ok_frame(seq, phases)
    };
    set_text(&mut m.text, why);
    m
}

fn harmonics(cycle: u64, kind: u32, count: u32) -> HarmonicsMsg {
    let mut h = HarmonicsMsg {
        run_id: 7,
        kind,
        cycle,
        count,
        window_cycles: if kind == harmonics_kind::WINDOW { 3 } else { 1 },
        phases: 4,
        mean_deg: 0.01,
        ..Default::default()
    };
    for k in 0..count as usize {
        h.pp_deg[k] = 1.0 / (k + 1) as f64 + cycle as f64 * 1e-3;
        h.pp_se_deg[k] = 1e-3;
        h.phase_deg[k] = 10.0 * k as f64;
        h.phase_se_deg[k] = 0.5;
    }
    h
}

fn read_csv(path: &Path) -> (Vec<String>, Vec<csv::StringRecord>) {
    let mut r = csv::Reader::from_path(path).unwrap();
    let header = r.headers().unwrap().iter().map(String::from).collect();
    let rows = r.records().map(|r| r.unwrap()).collect();
    (header, rows)
}

fn col(name: &str) -> usize {
    ROTATION_HEADER.iter().position(|c| *c == name).unwrap()
}

fn read_summary(dir: &Path) -> Summary {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

#[test]
fn headers_are_exact() {
    let d = tempfile::tempdir().unwrap();
    let w = ResultWriter::create(d.path(), &cfg(1), meta()).unwrap();
    w.finish(EndState::Complete).unwrap();
    let first_line = |f: &str| {
        std::fs::read_to_string(d.path().join(f))
            .unwrap()
            .lines()
            .next()
            .unwrap()
            .to_string()
    };
    let rot = first_line("rotation.csv");
    assert!(rot.starts_with("frame,phase,cycle,angle_deg,angle_se_deg,tx_px,ty_px,rms_px,status"));
    assert_eq!(
        rot,
        "frame,phase,cycle,angle_deg,angle_se_deg,tx_px,ty_px,rms_px,status,rois_used,\
         rois_rejected,iterations,angle_lsq_deg,angle_wlsq_deg,angle_pairs_deg,\
         angle_pairs_se_deg,angle_pairs_w_deg,angle_pairs_w_se_deg,compute_us,reason,\
         latency_ms"
    );
    assert_eq!(rot, ROTATION_HEADER.join(","));
    let h = first_line("harmonics.csv");
    assert!(h.starts_with("cycle,harmonic,pp_deg,pp_se_deg,phase_deg"));
    assert_eq!(
        h,
        "cycle,harmonic,pp_deg,pp_se_deg,phase_deg,phase_se_deg,mean_deg"
    );
    assert_eq!(h, HARMONICS_HEADER.join(","));
    assert_eq!(first_line("harmonics_window.csv"), WINDOW_HEADER.join(","));
    // created with their headers even when no alarm and no ROI state came
    assert_eq!(
        std::fs::read_to_string(d.path().join("events.csv")).unwrap(),
        "cycle,quantity,harmonic,direction,size,z,baseline\n"
    );
    assert_eq!(first_line("events.csv"), EVENTS_HEADER.join(","));
    assert_eq!(
        std::fs::read_to_string(d.path().join("rois.csv")).unwrap(),
        "roi,x,y,w,h,sigma_f,residual_px,dx_px,dy_px,used\n"
    );
    assert_eq!(first_line("rois.csv"), ROIS_HEADER.join(","));
    assert!(read_summary(d.path()).alarms.is_empty());
}

/// Harmonic 1 of `cycle` at `pp` (SE 1 mdeg, phase 30 deg, SE 0.1 deg) with a fixed
/// pseudo-random scatter of about 0.6 SE.
fn noisy_cycle(cycle: u64, pp: f64) -> HarmonicsMsg {
    let u = |k: u64| ((cycle * 7919 + k * 104_729) % 1009) as f64 / 504.5 - 1.0;
    let mut h = harmonics(cycle, harmonics_kind::CYCLE, 1);
    h.pp_deg[0] = pp + 1e-3 * u(1);
    h.pp_se_deg[0] = 1e-3;
    h.phase_deg[0] = 30.0 + 0.1 * u(2);
    h.phase_se_deg[0] = 0.1;
    h
}

#[test]
fn a_step_gives_one_event_row_and_summary_alarm() {
    let d = tempfile::tempdir().unwrap();
    let c = Config {
        baseline_cycles: 20,
        ..cfg(4)
    };
    let mut w = ResultWriter::create(d.path(), &c, meta()).unwrap();
    let mut raised = Vec::new();
    for cycle in 0..100 {
        let pp = if cycle >= 60 { 0.4 } else { 0.43 };
        raised.extend(w.write_harmonics(&noisy_cycle(cycle, pp)).unwrap());
        // each row is on disk as soon as it is raised
        let (_, rows) = read_csv(&d.path().join("events.csv"));
        assert_eq!(rows.len(), raised.len(), "cycle {cycle}");
    }
    assert_eq!(raised.len(), 1, "{raised:?}");
    let a = &raised[0];
    assert_eq!(
        (a.quantity, a.harmonic, a.direction),
        (Quantity::Pp, 1, Direction::Down)
    );
    assert!((60..=62).contains(&a.cycle), "{a:?}");
    assert!(
        (a.size + 0.03).abs() < 3e-3 && (a.baseline - 0.43).abs() < 2e-3,
        "{a:?}"
    );
    w.finish(EndState::Complete).unwrap();
    let (header, rows) = read_csv(&d.path().join("events.csv"));
    assert_eq!(header, EVENTS_HEADER);
    assert_eq!(rows.len(), 1);
    assert_eq!(rows[0][0].parse::<u64>().unwrap(), a.cycle);
    assert_eq!((&rows[0][1], &rows[0][2], &rows[0][3]), ("pp", "1", "down"));
    assert!((rows[0][4].parse::<f64>().unwrap() - a.size).abs() < 1e-7);
    assert!((rows[0][5].parse::<f64>().unwrap() - a.z).abs() < 0.01);
    assert_eq!(read_summary(d.path()).alarms, raised);
}

fn roi_state(count: u32, sequence: u64) -> RoiStateMsg {
    let mut m = RoiStateMsg {
        run_id: 7,
        count,
        sequence,
        width: 320,
        height: 240,
        ..Default::default()
    };
    for (i, r) in m.rois.iter_mut().take(count as usize).enumerate() {
        *r = RoiState {
            x: 32 * i as u32,
            y: 16,
            w: 32,
            h: 32,
            sigma_f: 1.0 + i as f32,
            residual_px: if i == 1 { f32::NAN } else { 0.001 * i as f32 },
            dx_px: 0.5,
            dy_px: -0.25,
            used: u32::from(i != 1),
            _reserved: 0,
        };
    }
    m
}

#[test]
fn the_latest_roi_state_goes_to_rois_csv() {
    let d = tempfile::tempdir().unwrap();
    let mut w = ResultWriter::create(d.path(), &cfg(4), meta()).unwrap();
    w.set_roi_state(&roi_state(5, 0));
    w.write_summary(&EndState::Running, &[]).unwrap();
    let (_, rows) = read_csv(&d.path().join("rois.csv"));
    assert_eq!(rows.len(), 5, "written with the summary");
    w.set_roi_state(&roi_state(3, 40));
    w.finish(EndState::Complete).unwrap();
    let (header, rows) = read_csv(&d.path().join("rois.csv"));
    assert_eq!(header, ROIS_HEADER);
    assert_eq!(rows.len(), 3, "the latest state replaces the file");
    let cells: Vec<Vec<&str>> = rows.iter().map(|r| r.iter().collect()).collect();
    assert_eq!(
        cells[0],
        [
            "0", "0", "16", "32", "32", "1.000000", "0.00000", "0.50000", "-0.25000", "true"
        ]
    );
    assert_eq!(cells[1][6], "", "NaN residual: empty cell");
    assert_eq!(cells[1][9], "false");
    assert_eq!(cells[2][1], "64");
    assert!(!d.path().join("rois.csv.tmp").exists());
}

#[test]
fn ok_rows_have_enough_digits_and_bad_rows_are_empty_with_status() {
    let d = tempfile::tempdir().unwrap();
    let mut w = ResultWriter::create(d.path(), &cfg(4), meta()).unwrap();
    w.write_estimate(&ok_frame(0, 4)).unwrap();
    w.write_estimate(&bad_frame(
        1,
        4,
        Status::BadFrame,
        "frame 1: truncated PNG, 3 bytes",
    ))
    .unwrap();
    w.write_estimate(&bad_frame(2, 4, Status::Untrusted, "too few ROIs"))
        .unwrap();
    w.finish(EndState::Complete).unwrap();

    let (_, rows) = read_csv(&d.path().join("rotation.csv"));
    assert_eq!(rows.len(), 3);
    let a0: f64 = rows[0][col("angle_deg")].parse().unwrap();
    assert!((a0 - ok_frame(0, 4).angle_deg).abs() < 1e-7);
    assert_eq!(&rows[0][col("status")], "ok");
    assert_eq!(&rows[0][col("tx_px")], "0.25000");
    assert_eq!(&rows[1][col("frame")], "1");
    assert_eq!(&rows[1][col("angle_deg")], "");
    assert_eq!(&rows[1][col("angle_se_deg")], "");
    assert_eq!(&rows[1][col("tx_px")], "");
    assert_eq!(&rows[1][col("angle_pairs_w_se_deg")], "");
    assert_eq!(&rows[1][col("status")], "bad_frame");
    assert_eq!(&rows[1][col("reason")], "frame 1: truncated PNG, 3 bytes");
    assert_eq!(&rows[2][col("status")], "untrusted");
    assert_eq!(
        &rows[2][col("rois_used")],
        "20",
        "diagnostic counters are kept"
    );
}

#[test]
fn nan_is_written_as_empty() {
    let d = tempfile::tempdir().unwrap();
    let mut w = ResultWriter::create(d.path(), &cfg(1), meta()).unwrap();
    let m = EstimateMsg {
        angle_se_deg: f64::NAN,
        angle_pairs_deg: f64::INFINITY,
        ..ok_frame(0, 1)
    };
    w.write_estimate(&m).unwrap();
    w.finish(EndState::Complete).unwrap();
    let (_, rows) = read_csv(&d.path().join("rotation.csv"));
    assert_eq!(&rows[0][col("angle_se_deg")], "");
    assert_eq!(&rows[0][col("angle_pairs_deg")], "");
    assert_ne!(&rows[0][col("angle_deg")], "");
    let text = std::fs::read_to_string(d.path().join("rotation.csv")).unwrap();
    assert!(
        !text.to_lowercase().contains("nan") && !text.contains("inf"),
        "{text}"
    );
}

#[test]
fn sequence_gap_gives_dropped_rows_on_the_phase_grid() {
    let d = tempfile::tempdir().unwrap();
    let mut w = ResultWriter::create(d.path(), &cfg(4), meta()).unwrap();
    w.write_estimate(&ok_frame(0, 4)).unwrap();
    w.write_estimate(&ok_frame(1, 4)).unwrap();
    w.write_estimate(&ok_frame(5, 4)).unwrap(); // 2, 3, 4 lost
    w.write_estimate(&ok_frame(5, 4)).unwrap(); // repeated: not written
    w.end_of_stream(8).unwrap(); // 6, 7 lost at the end
    let rep = w.finish(EndState::Complete).unwrap();
    assert_eq!(rep.counts.frames, 8);
    assert_eq!(rep.counts.dropped, 5);
    assert_eq!(rep.counts.dropped_seen_by_sink, 5);
    assert_eq!(rep.counts.out_of_order, 1);
    assert_eq!(rep.counts.ok, 3);

    let (_, rows) = read_csv(&d.path().join("rotation.csv"));
    let frames: Vec<&str> = rows.iter().map(|r| &r[col("frame")]).collect();
    assert_eq!(frames, ["0", "1", "2", "3", "4", "5", "6", "7"]);
    for i in [2, 3, 4, 6, 7] {
        assert_eq!(&rows[i][col("status")], "dropped");
        assert_eq!(&rows[i][col("angle_deg")], "");
        assert_eq!(rows[i][col("phase")].parse::<usize>().unwrap(), i % 4);
        assert_eq!(rows[i][col("cycle")].parse::<usize>().unwrap(), i / 4);
    }
    let s = read_summary(d.path());
    assert_eq!(s.counts.by_status["dropped"], 5);
    assert_eq!(s.skipped.len(), 5);
}

#[test]
fn harmonics_rows_per_harmonic_and_window_kept_apart() {
    let d = tempfile::tempdir().unwrap();
    let mut w = ResultWriter::create(d.path(), &cfg(4), meta()).unwrap();
    w.write_harmonics(&harmonics(0, harmonics_kind::CYCLE, 3))
        .unwrap();
    w.write_harmonics(&harmonics(1, harmonics_kind::CYCLE, 3))
        .unwrap();
    w.write_harmonics(&harmonics(1, harmonics_kind::WINDOW, 2))
        .unwrap();
    w.write_harmonics(&harmonics(2, harmonics_kind::WINDOW, 2))
        .unwrap();
    w.finish(EndState::Complete).unwrap();

    let (_, rows) = read_csv(&d.path().join("harmonics.csv"));
    assert_eq!(rows.len(), 6);
    let keys: Vec<(String, String)> = rows.iter().map(|r| (r[0].into(), r[1].into())).collect();
    assert_eq!(keys[0], ("0".into(), "1".into()));
    assert_eq!(keys[2], ("0".into(), "3".into()));
    assert_eq!(keys[5], ("1".into(), "3".into()));
    let pp: f64 = rows[4][2].parse().unwrap();
    assert!((pp - (0.5 + 1e-3)).abs() < 1e-9);

    let (h, wrows) = read_csv(&d.path().join("harmonics_window.csv"));
    assert_eq!(h.last().unwrap(), "window_cycles");
    assert_eq!(wrows.len(), 4);
    assert_eq!(&wrows[3][7], "3");

    let s = read_summary(d.path());
    let win = s.window.unwrap();
    assert_eq!(win.cycle, 2);
    assert_eq!(win.harmonics.len(), 2);
    assert_eq!(win.window_cycles, 3);
    assert_eq!(s.counts.cycles, 2);
    assert_eq!(s.counts.window_results, 2);
}

#[test]
fn refuses_to_overwrite_without_force() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("results");
    let mut w = ResultWriter::create(&out, &cfg(1), meta()).unwrap();
    w.write_estimate(&ok_frame(0, 1)).unwrap();
    w.finish(EndState::Complete).unwrap();

    let e = ResultWriter::create(&out, &cfg(1), meta()).err().unwrap();
    assert!(matches!(e, WriterError::ResultsExist { .. }), "{e}");
    let msg = e.to_string();
    assert!(msg.contains(&out.display().to_string()), "{msg}");
    assert!(msg.contains("--force"), "{msg}");
    // The old results are untouched.
    assert_eq!(read_csv(&out.join("rotation.csv")).1.len(), 1);

    let forced = Config {
        force: true,
        ..cfg(1)
    };
    let w = ResultWriter::create(&out, &forced, meta()).unwrap();
    w.finish(EndState::Complete).unwrap();
    assert_eq!(read_csv(&out.join("rotation.csv")).1.len(), 0);

    // Results of a run that wrote no frame's row (a setup that failed: the forced run
    // above ended with none) hold nothing to lose: the corrected run needs no --force
    let again = ResultWriter::create(&out, &cfg(1), meta()).expect("nothing measured there");
    again.finish(EndState::Complete).unwrap();

    // An existing empty folder is fine; a file in the way is a clear error.
    let empty = d.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    ResultWriter::create(&empty, &cfg(1), meta()).unwrap();
    let file = d.path().join("file");
    std::fs::write(&file, "x").unwrap();
    let e = ResultWriter::create(&file, &cfg(1), meta()).err().unwrap();
    assert!(matches!(e, WriterError::NotADirectory(_)), "{e}");
}

#[test]
fn summary_parses_and_lists_skipped_frames() {
    let d = tempfile::tempdir().unwrap();
    let mut w = ResultWriter::create(d.path(), &cfg(2), meta()).unwrap();
    for s in 0..10 {
        if s == 3 {
            w.write_estimate(&bad_frame(s, 2, Status::Invalid, "blank frame"))
                .unwrap();
        } else if s == 6 {
            w.write_estimate(&bad_frame(s, 2, Status::NotConverged, "coarse stage"))
                .unwrap();
        } else {
            w.write_estimate(&ok_frame(s, 2)).unwrap();
        }
    }
    w.note_ignored();
    w.finish(EndState::PeerDied("mv-estimator".into())).unwrap();

    let s = read_summary(d.path());
    assert_eq!(s.end_state, "peer_died: mv-estimator");
    assert_eq!(s.run.run_id, 7);
    assert_eq!(s.settings.phases, 2);
    assert_eq!(s.counts.frames, 10);
    assert_eq!(s.counts.ok, 8);
    assert_eq!(s.counts.ignored_foreign, 1);
    assert_eq!(s.counts.by_status["invalid"], 1);
    assert_eq!(s.counts.by_status["not_converged"], 1);
    assert_eq!(s.skipped.len(), 2);
    assert_eq!(s.skipped[0].frame, 3);
    assert_eq!(s.skipped[0].status, "invalid");
    assert_eq!(s.skipped[0].reason, "blank frame");
    assert_eq!(s.skipped[1].frame, 6);
    let c = &s.timings.compute_us;
    assert_eq!(c.frames, 10);
    assert!((c.mean_us.unwrap() - 104.5).abs() < 1e-9);
    let p50 = c.p50_us.unwrap();
    assert!((103.0..=106.0).contains(&p50), "{p50}");
    assert!(c.p99_us.unwrap() <= 109.0 + 1e-9);
    assert!(!d.path().join("summary.json.tmp").exists());
}

#[test]
fn a_crash_leaves_valid_csvs_and_summary() {
    let d = tempfile::tempdir().unwrap();
    let mut w = ResultWriter::create(d.path(), &cfg(4), meta()).unwrap();
    for s in 0..37 {
        w.write_estimate(&ok_frame(s, 4)).unwrap();
        if s % 4 == 3 {
            w.write_harmonics(&harmonics(s / 4, harmonics_kind::CYCLE, 2))
                .unwrap();
        }
    }
    w.write_estimate(&bad_frame(
        37,
        4,
        Status::BadFrame,
        "x, \"quoted\"\nnewline",
    ))
    .unwrap();
    // Simulate a crash: no finish, no Drop (so no flush on drop either).
    std::mem::forget(w);

    let (h, rows) = read_csv(&d.path().join("rotation.csv"));
    assert_eq!(h.len(), ROTATION_HEADER.len());
    assert_eq!(rows.len(), 38);
    assert!(rows.iter().all(|r| r.len() == ROTATION_HEADER.len()));
    assert_eq!(&rows[37][col("reason")], "x, \"quoted\"\nnewline");
    let (_, hrows) = read_csv(&d.path().join("harmonics.csv"));
    assert_eq!(hrows.len(), 9 * 2);
    // The summary from creation (or a later periodic one) is valid JSON saying "running".
    let s = read_summary(d.path());
    assert_eq!(s.end_state, "running");
}

#[test]
fn plots_are_svg_for_periodic_single_phase_and_empty_runs() {
    for phases in [1, 8] {
        let d = tempfile::tempdir().unwrap();
        let mut w = ResultWriter::create(d.path(), &cfg(phases), meta()).unwrap();
        for s in 0..(phases as u64 * 5) {
            w.write_estimate(&ok_frame(s, phases)).unwrap();
            if phases > 1 && s % phases as u64 == phases as u64 - 1 {
                w.write_harmonics(&harmonics(s / phases as u64, harmonics_kind::CYCLE, 2))
                    .unwrap();
            }
        }
        let rep = w.finish(EndState::Complete).unwrap();
        assert!(rep.plot_errors.is_empty(), "{:?}", rep.plot_errors);
        for f in ["angle_vs_phase.svg", "pp_per_cycle.svg"] {
            let t = std::fs::read_to_string(d.path().join(f)).unwrap();
            assert!(t.contains("<svg"), "{f}");
        }
    }
    let d = tempfile::tempdir().unwrap();
    let w = ResultWriter::create(d.path(), &cfg(4), meta()).unwrap();
    w.finish(EndState::Interrupted).unwrap();
    let t = std::fs::read_to_string(d.path().join("angle_vs_phase.svg")).unwrap();
    assert!(t.contains("<svg") && t.contains("no data"));
    assert_eq!(read_summary(d.path()).end_state, "interrupted");
}

#[cfg(unix)]
#[test]
fn outputs_are_owner_only() {
    use std::os::unix::fs::PermissionsExt;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("new-out");
    let mut w = ResultWriter::create(&dir, &cfg(8), meta()).unwrap();
    for seq in 0..16 {
        w.write_estimate(&ok_frame(seq, 8)).unwrap();
    }
    w.set_roi_state(&roi_state(2, 0));
    w.finish(EndState::Complete).unwrap();
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode(&dir), 0o700, "output folder");
    for f in [
        "rotation.csv",
        "harmonics.csv",
        "summary.json",
        "events.csv",
        "rois.csv",
        "angle_vs_phase.svg",
        "pp_per_cycle.svg",
    ] {
        assert_eq!(mode(&dir.join(f)), 0o600, "{f}");
    }
}

/// `latency_ms` runs from the frame's capture time to its row; a frame without one (0) has
/// an empty cell; the summary gives the quantiles of the rows that have one.
#[test]
fn latency_is_measured_from_the_capture_time_to_the_row() {
    let d = tempfile::tempdir().unwrap();
    let mut w = ResultWriter::create(d.path(), &cfg(1), meta()).unwrap();
    let now_ns = shared::wire::now_ns();
    for (seq, ago_ms) in [(0u64, 40u64), (1, 20), (2, 0)] {
        let mut m = ok_frame(seq, 1);
        m.capture_ns = if ago_ms == 0 {
            0
        } else {
            now_ns - ago_ms * 1_000_000
        };
        w.write_estimate(&m).unwrap();
    }
    w.finish(EndState::Complete).unwrap();
    let (_, rows) = read_csv(&d.path().join("rotation.csv"));
    let lat: Vec<&str> = rows.iter().map(|r| &r[col("latency_ms")]).collect();
    let ms = |s: &str| s.parse::<f64>().unwrap();
    assert!((40.0..1040.0).contains(&ms(lat[0])), "{lat:?}");
    assert!((20.0..1020.0).contains(&ms(lat[1])), "{lat:?}");
    assert!(ms(lat[0]) > ms(lat[1]), "{lat:?}");
    assert_eq!(lat[2], "", "unknown capture time: empty");
    let s = read_summary(d.path());
    let l = &s.timings.latency_ms;
    assert_eq!(l.frames, 2);
    assert!(
        l.p99.unwrap() >= l.p50.unwrap() && l.max.unwrap() >= 40.0,
        "{l:?}"
    );
}
