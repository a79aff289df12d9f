//! A second run into the same --out refuses and keeps the first results; --force overwrites.

use synth::{Format, Scenario};
use tests::*;

const RESULTS: [&str; 3] = ["rotation.csv", "harmonics.csv", "summary.json"];

#[test]
fn second_run_refuses_without_force() {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    let cfg = small(Scenario::calibration());
    synth(&rec_dir, cfg, Format::Png);
    let mut args = run_args(&rec_dir.join("frames"), &rec_dir, 1, &out);
    args.extend(["--roi-size".to_string(), "32".to_string()]);

    let first = timed("first run", || run_microvision(&args));
    assert_success(&first, "first run");
    let before: Vec<Vec<u8>> = RESULTS
        .iter()
        .map(|f| std::fs::read(out.join(f)).unwrap_or_else(|e| panic!("{f}: {e}")))
        .collect();

    let second = timed("second run (no --force)", || run_microvision(&args));
    let msg = String::from_utf8_lossy(&second.stderr).to_string();
    println!("refusal: exit {:?}, stderr: {msg}", second.status.code());
    assert!(
        !second.status.success(),
        "second run into a used --out succeeded: {}",
        describe(&second)
    );
    assert!(
        msg.contains(&out.display().to_string()),
        "refusal does not name the folder {}: {msg}",
        out.display()
    );
    assert!(
        msg.contains("--force"),
        "refusal does not mention --force: {msg}"
    );
    for (f, b) in RESULTS.iter().zip(&before) {
        let now = std::fs::read(out.join(f))
            .unwrap_or_else(|e| panic!("{f} gone after the refused run: {e}"));
        assert!(&now == b, "{f} changed by the refused run");
    }

    // an earlier run's longer rotation.csv (40 more rows): the --force run's own count
    // must not include them
    {
        let path = out.join("rotation.csv");
        let text = std::fs::read_to_string(&path).unwrap();
        let last = text.lines().last().unwrap().to_string();
        let longer = text + &format!("{last}\n").repeat(40);
        std::fs::write(&path, longer).unwrap();
    }
    args.push("--force".into());
    let third = timed("third run (--force)", || run_microvision(&args));
    assert_success(&third, "run with --force");
    let rows = read_rotation(&out);
    assert_eq!(
        rows.len(),
        11,
        "rotation.csv after --force has {} rows, not 11",
        rows.len()
    );
    // the last line counts this run's rows, not the earlier run's file it overwrote
    let said = String::from_utf8_lossy(&third.stderr).to_string();
    assert!(
        said.contains("microvision: 11 frames, 0 not measured"),
        "the --force run's last line: {said}"
    );
    let (worst, f) = max_angle_error_mdeg(&rows, &read_truth(&rec_dir));
    println!("--force run: max angle error {worst:.4} mdeg (frame {f})");
    // a 320x240 calibration with 32-px ROIs: measured 1.8 mdeg, above the 1 mdeg goal
    // (small ROIs; see the README's known limits); guard at 1.5x the measured figure
    assert!(
        worst <= 2.7,
        "--force run: angle error {worst:.4} mdeg at frame {f}"
    );
    read_summary(&out);
}
