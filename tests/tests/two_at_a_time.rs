//! Two frames measured at once (a strobed run on two or more threads; the plan and its twin
//! take the even and the odd frames on any number of threads) give the results of one
//! thread, where no two frames are measured at once: every row, in frame order, the same
//! to the last digit written.

use synth::Format;
use tests::*;

/// "N measured two at a time" from the estimator's last line.
fn paired(stderr: &str) -> u64 {
    stderr
        .lines()
        .find_map(|l| {
            let rest = l.strip_prefix("mv-estimator: ")?;
            let (head, _) = rest.split_once(" measured two at a time")?;
            head.rsplit(' ').next()?.parse().ok()
        })
        .unwrap_or_else(|| panic!("no pair count in: {stderr}"))
}

#[test]
fn frames_measured_two_at_a_time_agree_with_one_thread() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let cfg = small(sinusoid_cycles(8));
    let rec = timed("synth sinusoid", || synth(&rec_dir, cfg, Format::Tiff));
    let truth = read_truth(&rec_dir);
    let mut runs = Vec::new();
    for threads in [1, 2] {
        let out = tmp.path().join(format!("out{threads}"));
        let mut args = run_args(&rec_dir.join("frames.tiff"), &rec_dir, 16, &out);
        args.extend(["--roi-size", "32", "--threads"].map(String::from));
        args.push(threads.to_string());
        let o = timed(&format!("run on {threads} threads"), || {
            run_microvision(&args)
        });
        assert_success(&o, &format!("{threads} threads"));
        let n = paired(&String::from_utf8_lossy(&o.stderr));
        let rows = read_rotation(&out);
        let (worst, f) = max_angle_error_mdeg(&rows, &truth);
        println!(
            "{threads} threads: {n} of {} frames measured two at a time, max angle error \
             {worst:.4} mdeg (frame {f})",
            rows.len()
        );
        runs.push((n, rows));
    }
    let (one, two) = (&runs[0], &runs[1]);
    assert_eq!(one.0, 0, "one thread measures one frame at a time");
    // an unpaced replay queues frames faster than they are measured
    assert!(
        two.0 >= rec.frame_count() as u64 / 4,
        "only {} frames of {} measured two at a time",
        two.0,
        rec.frame_count()
    );
    assert_eq!(one.1.len(), rec.frame_count());
    assert_eq!(two.1.len(), rec.frame_count());
    // every result column, as written (compute_us and latency_ms are timings)
    let result = |r: &RotationRow| {
        format!(
            "{} {} {} {:?} {:?} {:?} {:?} {:?} {} {:?} {:?} {:?} {:?} {:?} {:?} {:?} {:?} {:?} {:?}",
            r.frame,
            r.phase,
            r.cycle,
            r.angle_deg,
            r.angle_se_deg,
            r.tx_px,
            r.ty_px,
            r.rms_px,
            r.status,
            r.rois_used,
            r.rois_rejected,
            r.iterations,
            r.angle_lsq_deg,
            r.angle_wlsq_deg,
            r.angle_pairs_deg,
            r.angle_pairs_se_deg,
            r.angle_pairs_w_deg,
            r.angle_pairs_w_se_deg,
            r.reason
        )
    };
    for (i, (a, b)) in one.1.iter().zip(&two.1).enumerate() {
        assert_eq!(a.frame, i as u64, "rows in frame order");
        assert_eq!(result(a), result(b), "frame {i}: 1 thread vs 2");
    }
}
