//! Change alarms through the real processes, on the generator's long run with drift (position
//! drift and a linear drift of the resonance phase of 4 degrees over the run): 300 cycles x 16
//! phases at 320x240 with a crack at cycle 180.
//! - a 7 % p-p drop: the first p-p alarm at cycle 180-183 and no alarm before;
//! - a 1 % drop: a p-p alarm within 5 cycles of it;
//! - no drop: no alarm over the 300 cycles.
//!
//! Each case renders its own recording (supersample 1: every pixel still evaluated
//! analytically from the scene at its pose, at a ninth of the cost of the default 3x3) and
//! runs `microvision run` on it with the default baseline of 50 cycles. The 7 % case also runs
//! an `--on-alarm` command and checks it ran once per alarm with the event in its environment.
//! The alarm cycles and z values are printed (`--nocapture`); with `MV_KEEP=DIR` each case's
//! results (CSVs, summary, plots) are copied to `DIR/dropN` for a look.

use std::path::Path;
use synth::{Format, SynthConfig};
use tests::*;

const CYCLES: u32 = 300;
const PHASES: u32 = 16;
const CRACK: u32 = 180;

/// One row of `events.csv`.
#[derive(Debug, Clone, serde::Deserialize)]
struct Event {
    cycle: u64,
    quantity: String,
    harmonic: u32,
    direction: String,
    size: f64,
    z: f64,
    baseline: f64,
}

/// Renders the long run with a `drop` (fraction) at cycle [`CRACK`] into `dir`.
fn render(dir: &Path, drop: f64) -> synth::Recording {
    let scenario = long_run_with(PHASES, CYCLES, CRACK, drop);
    let cfg = SynthConfig {
        width: 320,
        height: 240,
        supersample: 1,
        scenario,
        ..SynthConfig::default()
    };
    timed(
        &format!("synth long run, {:.0} % drop", drop * 100.0),
        || synth(dir, cfg, Format::Tiff),
    )
}

/// Renders and runs one case; returns the events and the output folder's parent.
fn run_case(drop: f64, extra: &[String]) -> (Vec<Event>, tempfile::TempDir) {
    ensure_built();
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let out = tmp.path().join("out");
    let rec = render(&rec_dir, drop);
    let mut args = run_args(&rec_dir.join("frames.tiff"), &rec_dir, PHASES, &out);
    args.extend(["--roi-size".into(), "48".into()]);
    args.extend(extra.iter().cloned());
    let o = timed(&format!("run, {:.0} % drop", drop * 100.0), || {
        run_microvision(&args)
    });
    assert_success(&o, "alarm run");
    assert_eq!(
        read_rotation(&out).len(),
        rec.frame_count(),
        "rotation.csv rows"
    );
    let h = read_harmonics(&out);
    let h1: Vec<&HarmonicsRow> = h.iter().filter(|r| r.harmonic == 1).collect();
    assert_eq!(h1.len(), CYCLES as usize, "cycles in harmonics.csv");
    let se = |f: fn(&HarmonicsRow) -> Option<f64>| {
        h1.iter().filter_map(|r| f(r)).sum::<f64>() / h1.len() as f64
    };
    println!(
        "{:.0} % drop: mean SE of harmonic 1: p-p {:.3} mdeg, phase {:.4} deg",
        drop * 100.0,
        se(|r| r.pp_se_deg) * 1e3,
        se(|r| r.phase_se_deg)
    );

    let events_csv = out.join("events.csv");
    assert_eq!(
        csv_header(&events_csv).unwrap(),
        [
            "cycle",
            "quantity",
            "harmonic",
            "direction",
            "size",
            "z",
            "baseline"
        ]
    );
    let events: Vec<Event> = read_csv(&events_csv).unwrap_or_else(|e| panic!("{e:#}"));
    for e in &events {
        println!(
            "{:.0} % drop: alarm at cycle {}: {} of harmonic {} {} by {:+.6} deg, z {:+.1}, baseline {:.6} deg",
            drop * 100.0,
            e.cycle,
            e.quantity,
            e.harmonic,
            e.direction,
            e.size,
            e.z,
            e.baseline
        );
    }
    // summary.json carries the same alarms
    let s = read_summary(&out);
    let alarms = s["alarms"].as_array().expect("summary.json has alarms");
    assert_eq!(alarms.len(), events.len(), "summary alarms vs events.csv");
    for (a, e) in alarms.iter().zip(&events) {
        assert_eq!(a["cycle"].as_u64(), Some(e.cycle));
        assert_eq!(a["quantity"].as_str(), Some(e.quantity.as_str()));
        assert_eq!(a["direction"].as_str(), Some(e.direction.as_str()));
    }
    // rois.csv: always there with its header (rows once the estimator publishes its state)
    let rois = out.join("rois.csv");
    assert_eq!(
        csv_header(&rois).unwrap(),
        [
            "roi",
            "x",
            "y",
            "w",
            "h",
            "sigma_f",
            "residual_px",
            "dx_px",
            "dy_px",
            "used"
        ]
    );
    let roi_rows = std::fs::read_to_string(&rois).unwrap().lines().count() - 1;
    println!("{:.0} % drop: rois.csv has {roi_rows} ROIs", drop * 100.0);
    if let Some(keep) = std::env::var_os("MV_KEEP") {
        let k = Path::new(&keep).join(format!("drop{}", (drop * 100.0) as u32));
        std::fs::create_dir_all(&k).unwrap();
        for f in [
            "harmonics.csv",
            "events.csv",
            "rois.csv",
            "summary.json",
            "angle_vs_phase.svg",
            "pp_per_cycle.svg",
        ] {
            std::fs::copy(out.join(f), k.join(f)).unwrap();
        }
    }
    (events, tmp)
}

fn first_pp(events: &[Event]) -> Option<&Event> {
    events
        .iter()
        .find(|e| e.quantity == "pp" && e.harmonic == 1)
}

#[test]
fn a_7_percent_drop_alarms_at_the_crack_and_runs_the_command() {
    let log_dir = tempdir();
    let log = log_dir.path().join("alarms.log");
    let cmd = format!(
        "echo \"$MV_ALARM_CYCLE $MV_ALARM_QUANTITY $MV_ALARM_HARMONIC $MV_ALARM_DIRECTION $MV_ALARM_Z $MV_ALARM_OUT\" >> '{}'",
        log.display()
    );
    let (events, tmp) = run_case(0.07, &["--on-alarm".into(), cmd]);
    let before: Vec<&Event> = events
        .iter()
        .filter(|e| e.cycle < u64::from(CRACK))
        .collect();
    assert!(before.is_empty(), "alarms before the crack: {before:?}");
    let a = first_pp(&events).unwrap_or_else(|| panic!("no p-p alarm: {events:?}"));
    assert!(
        (180..=183).contains(&a.cycle),
        "first p-p alarm at cycle {}, crack at {CRACK}",
        a.cycle
    );
    assert_eq!(a.direction, "down");
    let truth = -0.07 * 0.4291;
    assert!(
        (a.size - truth).abs() < 0.1 * truth.abs(),
        "step {} deg, truth {truth} deg",
        a.size
    );
    assert!((a.baseline - 0.4291).abs() < 2e-3, "{a:?}");
    assert!(a.z < -10.0, "{a:?}");
    let pp1 = events
        .iter()
        .filter(|e| e.quantity == "pp" && e.harmonic == 1)
        .count();
    assert_eq!(pp1, 1, "one alarm per change: {events:?}");

    // the command ran once per alarm, with the event
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    let mut lines: Vec<&str> = text.lines().collect();
    lines.sort_by_key(|l| l.split(' ').next().and_then(|c| c.parse::<u64>().ok()));
    assert_eq!(lines.len(), events.len(), "--on-alarm runs: {text}");
    let out = std::fs::canonicalize(tmp.path().join("out")).unwrap();
    for (l, e) in lines.iter().zip(&events) {
        assert_eq!(
            *l,
            format!(
                "{} {} {} {} {:.2} {}",
                e.cycle,
                e.quantity,
                e.harmonic,
                e.direction,
                e.z,
                out.display()
            )
        );
    }
}

#[test]
fn a_1_percent_drop_alarms_within_5_cycles() {
    let (events, _tmp) = run_case(0.01, &[]);
    let before: Vec<&Event> = events
        .iter()
        .filter(|e| e.cycle < u64::from(CRACK))
        .collect();
    assert!(before.is_empty(), "alarms before the crack: {before:?}");
    let a = first_pp(&events).unwrap_or_else(|| panic!("no p-p alarm: {events:?}"));
    assert!(
        (180..=185).contains(&a.cycle),
        "first p-p alarm at cycle {}, crack at {CRACK}",
        a.cycle
    );
    assert_eq!(a.direction, "down");
}

#[test]
fn no_drop_no_alarm_over_300_cycles() {
    let (events, _tmp) = run_case(0.0, &[]);
    assert!(events.is_empty(), "alarms without a change: {events:?}");
}
