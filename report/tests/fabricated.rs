//! The report on results folders written here with known content: every section, the caps
//! ("and N more"), the downsampling of long runs, the alarms, the ROI pairs from a known
//! rigid motion, and the errors for a missing or broken folder.

use report::{Options, write_report};
use std::fmt::Write as _;
use std::path::Path;

fn write(dir: &Path, name: &str, text: &str) {
    std::fs::write(dir.join(name), text).unwrap();
}

/// summary.json of a run with `phases`, `skipped` listed non-ok frames and `not_listed`
/// more; `replay` and `background` point where the test says.
fn summary(phases: u32, skipped: usize, not_listed: u64, replay: &str) -> String {
    let list: Vec<String> = (0..skipped)
        .map(|k| {
            format!(
                "{{\"frame\": {}, \"status\": \"bad_frame\", \"reason\": \"frame {} (f.png): cannot decode: <truncated> & \\\"odd\\\"\"}}",
                10 + k,
                10 + k
            )
        })
        .collect();
    format!(
        r#"{{
  "tool": "microvision mv-sink", "version": "0.1.0",
  "run": {{"pipeline": "p", "run_id": 1}},
  "end_state": "complete",
  "settings": {{"replay": "{replay}", "camera": null, "phases": {phases}, "background": "/nonexistent/bg.png",
                "mask": null, "rois": null, "roi-size": 32, "window-cycles": 10}},
  "counts": {{"frames": 4800, "ok": 4760, "by_status": {{"ok": 4760, "bad_frame": 40}}, "cycles": 300,
              "skipped_not_listed": {not_listed}}},
  "skipped": [{}],
  "window": null,
  "timings": {{"started_unix_s": 1797392168.0, "wall_s": 12.5, "frames_per_s": 384.0,
               "compute_us": {{"frames": 4800, "mean_us": 2400.0, "p50_us": 2100.0, "p99_us": 8000.0, "max_us": 9000.0}}}},
  "plot_errors": []
}}"#,
        list.join(",\n")
    )
}

/// rotation.csv, harmonics.csv and harmonics_window.csv of `cycles` cycles of 16 phases,
/// harmonic-1 p-p 0.43 deg dropping by 7 % at cycle 180.
fn run_files(dir: &Path, cycles: u64) {
    let mut rot = String::from("frame,phase,cycle,angle_deg,angle_se_deg,status,reason\n");
    let mut h = String::from("cycle,harmonic,pp_deg,pp_se_deg,phase_deg,phase_se_deg,mean_deg\n");
    let mut w = String::from(
        "cycle,harmonic,pp_deg,pp_se_deg,phase_deg,phase_se_deg,mean_deg,window_cycles\n",
    );
    for c in 0..cycles {
        let pp = if c >= 180 { 0.4 } else { 0.43 };
        for p in 0..16u64 {
            let f = c * 16 + p;
            let a = pp / 2.0 * (2.0 * std::f64::consts::PI * p as f64 / 16.0).sin();
            if (10..50).contains(&f) {
                let _ = writeln!(rot, "{f},{p},{c},,,bad_frame,cannot decode");
            } else {
                let _ = writeln!(rot, "{f},{p},{c},{a:.7},0.0003,ok,");
            }
        }
        for k in 1..=3 {
            let (v, ph) = if k == 1 {
                (pp, 179.5 + (c % 3) as f64)
            } else {
                (0.001, 10.0)
            };
            let _ = writeln!(h, "{c},{k},{v:.7},0.0007,{ph:.4},0.1,0.0");
            let _ = writeln!(w, "{c},{k},{v:.7},0.0002,{ph:.4},0.03,0.0,10");
        }
    }
    write(dir, "rotation.csv", &rot);
    write(dir, "harmonics.csv", &h);
    write(dir, "harmonics_window.csv", &w);
}

/// rois.csv: a 6 x 4 grid of 32-px ROIs moved by a rotation of `a_deg` about (150, 100)
/// plus deterministic noise of about `noise` px; ROI 5 is not used.
fn rois_csv(dir: &Path, a_deg: f64, noise: f64) {
    let a = a_deg.to_radians();
    let mut s = String::from("roi,x,y,w,h,sigma_f,residual_px,dx_px,dy_px,used\n");
    let mut seed = 12345u64;
    let mut rnd = || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0 * 3f64.sqrt() // unit variance
    };
    for j in 0..4usize {
        for i in 0..6usize {
            let k = j * 6 + i;
            let (x, y) = (20 + 40 * i, 20 + 40 * j);
            let (cx, cy) = (x as f64 + 15.5 - 150.0, y as f64 + 15.5 - 100.0);
            let (sn, cs) = a.sin_cos();
            let dx = cs * cx + sn * cy - cx + 0.3 + noise * rnd();
            let dy = -sn * cx + cs * cy - cy - 0.1 + noise * rnd();
            let used = u8::from(k != 5);
            let sigma = 0.014 + 0.0005 * (k % 7) as f64;
            let _ = writeln!(s, "{k},{x},{y},32,32,{sigma},0.004,{dx:.6},{dy:.6},{used}");
        }
    }
    write(dir, "rois.csv", &s);
}

/// The value of the attribute `attr` of the element with `id`.
fn data(html: &str, id: &str, attr: &str) -> f64 {
    let k = html
        .find(&format!("id=\"{id}\""))
        .unwrap_or_else(|| panic!("no #{id}"));
    let rest = &html[k..];
    let a = rest.find(&format!("{attr}=\"")).unwrap() + attr.len() + 2;
    let v = &rest[a..a + rest[a..].find('"').unwrap()];
    v.parse()
        .unwrap_or_else(|e| panic!("#{id} {attr}={v:?}: {e}"))
}

/// Keeps a copy of a page under target/test-artifacts for a person to look at.
fn keep(html: &str, name: &str) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/test-artifacts");
    if std::fs::create_dir_all(&dir).is_ok() {
        let _ = std::fs::write(dir.join(name), html);
    }
}

fn assert_self_contained(html: &str) {
    assert!(
        !html.contains("http://") && !html.contains("https://"),
        "an address in the page"
    );
    assert!(!html.contains("<script"), "a script in the page");
    assert!(!html.contains("src="), "a src attribute in the page");
    for (k, _) in html.match_indices("href=\"") {
        assert!(
            html[k + 6..].starts_with("data:"),
            "href to something other than a data URI: {}",
            &html[k..(k + 60).min(html.len())]
        );
    }
}

#[test]
fn every_section_of_a_long_periodic_run() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path();
    write(
        out,
        "summary.json",
        &summary(16, 40, 7, "/nonexistent/recording"),
    );
    run_files(out, 300);
    write(
        out,
        "events.csv",
        "cycle,quantity,harmonic,direction,size,z,baseline\n181,pp,1,down,-0.03,-9.5,0.43\n183,phase,1,up,1.2,6.1,180.5\n",
    );
    rois_csv(out, 0.2, 0.004);
    let w = write_report(out, &Options::default()).unwrap();
    assert_eq!(w.path, out.join("report.html"));
    let html = std::fs::read_to_string(&w.path).unwrap();
    keep(&html, "report-fabricated.html");
    assert_self_contained(&html);
    for id in [
        "settings",
        "harmonics",
        "angle",
        "cycles",
        "rois",
        "pairs",
        "calibration",
    ] {
        assert!(
            html.contains(&format!("<section id=\"{id}\">")),
            "section {id}"
        );
    }
    for h in [
        "Settings and counts",
        "Skipped frames",
        "Harmonics: p-p and phase per cycle and for the running window",
        "Running window (latest)",
        "Harmonic 1: per cycle",
        "Angle vs phase",
        "p-p and phase per cycle",
        "ROI layout over frame 0",
        "ROI pairs against inter-ROI distance",
        "Calibration against the reference",
    ] {
        assert!(html.contains(h), "heading {h:?}");
    }
    // 40 listed, 25 shown, 7 not listed: 22 more; the reasons are escaped
    assert!(html.contains("<p id=\"skipped-more\">and 22 more</p>"));
    assert!(html.contains("cannot decode: &lt;truncated&gt; &amp; &quot;odd&quot;"));
    assert!(!html.contains("<truncated>"));
    // 298 cycles with measured frames (1 and 2 are all bad): every 8th overlaid (38 <= 48),
    // tables every 16th (19 <= 24)
    assert!(html.contains("every 8th of 298 cycles overlaid"), "traces");
    assert!(
        html.contains("every 16th cycle and the last one of 300"),
        "table"
    );
    // the table's last row is the last cycle
    assert!(html.contains("<td>299</td>"));
    // alarms marked in their charts and listed
    let pp = &html[html.find("id=\"fig-pp\"").unwrap()..];
    let pp = &pp[..pp.find("</svg>").unwrap()];
    assert!(pp.contains(">pp down</text>") && pp.contains("change alarm"));
    let ph = &html[html.find("id=\"fig-phase\"").unwrap()..];
    let ph = &ph[..ph.find("</svg>").unwrap()];
    assert!(ph.contains(">phase up</text>") && !ph.contains(">pp down</text>"));
    assert!(html.contains("<td>181</td><td>pp</td>"));
    // the mean p-p over the run is in the title: (180 x 0.43 + 120 x 0.40) / 300 = 0.418
    assert!(html.contains("Harmonic 1 p-p about its mean of 0.41800 deg"));
    // phases near 180 deg are unwrapped: mean 180.5, not something near 0
    assert!(
        html.contains("phase about its mean of 180.500 deg"),
        "phase unwrap"
    );
    // no frame 0: a blank frame, said so
    assert!(html.contains("Frame 0 is not available"));
    assert!(w.notes.iter().any(|n| n.contains("frame 0 not shown")));
    // ROI pairs: 23 used ROIs, 253 pairs, the rigid angle found, ~95 % inside +/- 2 sigma
    assert!(html.contains("253 pairs of 23 ROIs"), "pairs title");
    let angle = data(&html, "pairs-within", "data-angle-deg");
    assert!((angle - 0.2).abs() < 0.01, "rigid angle {angle}");
    let sigma_t = data(&html, "pairs-within", "data-sigma-t-px");
    assert!(
        (sigma_t / 0.004 - 1.0).abs() < 0.3,
        "sigma_t {sigma_t} px for 0.004 px noise"
    );
    let frac = data(&html, "pairs-within", "data-fraction");
    assert!(
        (0.85..=1.0).contains(&frac),
        "fraction inside the envelope {frac}"
    );
    // sigma_f labels from rois.csv
    assert!(html.contains(">1.40%</text>"));
    // no reference: the section says how to get one
    assert!(html.contains("No reference given"));
}

#[test]
fn a_very_long_run_stays_small() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path();
    write(out, "summary.json", &summary(16, 0, 0, "/nonexistent"));
    run_files(out, 20_000);
    let w = write_report(out, &Options::default()).unwrap();
    let html = std::fs::read_to_string(&w.path).unwrap();
    keep(&html, "report-fabricated-long.html");
    // 20000 cycles into <= 800 bins: 32 cycles a bin
    assert!(html.contains("bins of 32 cycles"), "binning");
    assert!(html.len() < 1_500_000, "report of {} bytes", html.len());
    // 19998 cycles with measured frames: every 512th (40 <= 48)
    assert!(
        html.contains("every 512th of 19998 cycles overlaid"),
        "traces"
    );
    // without events.csv or rois.csv the sections say so
    assert!(html.contains("No alarm detector output (events.csv is missing)."));
    assert!(html.contains("rois.csv is missing, so there are no per-ROI translations"));
    assert!(html.contains("Every frame was measured"));
}

#[test]
fn a_calibration_against_its_reference() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path();
    let mut s = summary(1, 0, 0, "/nonexistent");
    s = s.replace(
        "\"end_state\": \"complete\"",
        "\"end_state\": \"failed: mv-producer died\"",
    );
    write(out, "summary.json", &s);
    // estimate = 1.002 x reference + 0.001 deg, except frame 3 (not measured)
    let refs = [0.0, -1.0, -0.5, 0.25, 0.5, 1.0];
    let mut rot = String::from("frame,phase,cycle,angle_deg,angle_se_deg,status,reason\n");
    let mut r = String::from("frame,phase,cycle,angle_deg,tx_px,ty_px\n");
    for (f, a) in refs.iter().enumerate() {
        let _ = writeln!(r, "{f},0,{f},{a},0,0");
        if f == 3 {
            let _ = writeln!(rot, "{f},0,{f},,,untrusted,ROIs disagree");
        } else {
            let _ = writeln!(rot, "{f},0,{f},{:.7},0.0002,ok,", 1.002 * a + 0.001);
        }
    }
    write(out, "rotation.csv", &rot);
    write(
        out,
        "harmonics.csv",
        "cycle,harmonic,pp_deg,pp_se_deg,phase_deg,phase_se_deg,mean_deg\n",
    );
    // the ROI state of frame 0: every translation zero
    let mut rois = String::from("roi,x,y,w,h,sigma_f,residual_px,dx_px,dy_px,used\n");
    for k in 0..6 {
        let _ = writeln!(rois, "{k},{},20,32,32,0.015,0,0,0,1", 10 + 40 * k);
    }
    write(out, "rois.csv", &rois);
    let refp = out.join("truth.csv");
    write(out, "truth.csv", &r);
    let w = write_report(
        out,
        &Options {
            reference: Some(refp),
        },
    )
    .unwrap();
    let html = std::fs::read_to_string(&w.path).unwrap();
    assert_self_contained(&html);
    let slope = data(&html, "slope", "data-value");
    assert!((slope - 1.002).abs() < 1e-7, "slope {slope}");
    // errors = 0.002 a + 0.001 deg: largest at a = 1: 3 mdeg
    let max = data(&html, "max-error-mdeg", "data-value");
    assert!((max - 3.0).abs() < 1e-3, "max error {max}");
    assert!(html.contains("6 frames listed, 5 of them measured"));
    assert!(html.contains("Reference frames without a measured angle: 3."));
    assert!(html.contains("Angle vs frame"));
    assert!(html.contains("phases = 1: a non-periodic recording"));
    assert!(html.contains("The run did not end cleanly"));
    assert!(html.contains("translations in rois.csv are all zero"));
    assert!(!html.contains("id=\"fig-pairs\""));
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&w.path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
    }
}

#[test]
fn errors_name_the_folder_or_file() {
    let d = tempfile::tempdir().unwrap();
    let missing = d.path().join("nope");
    let e = write_report(&missing, &Options::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("nope") && e.contains("does not exist"), "{e}");

    let out = d.path().join("empty");
    std::fs::create_dir(&out).unwrap();
    let e = write_report(&out, &Options::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("summary.json is missing"), "{e}");

    write(&out, "summary.json", "{ not json");
    let e = write_report(&out, &Options::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("summary.json") && e.contains("not a valid summary"),
        "{e}"
    );

    write(&out, "summary.json", &summary(16, 0, 0, "/x"));
    let e = write_report(&out, &Options::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("rotation.csv is missing"), "{e}");

    write(
        &out,
        "rotation.csv",
        "frame,phase,cycle,angle_deg,angle_se_deg,status\n0,0,0,zero,0,ok\n",
    );
    let e = write_report(&out, &Options::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("rotation.csv") && e.contains("angle_deg"), "{e}");

    write(
        &out,
        "rotation.csv",
        "frame,phase,cycle,angle_deg,angle_se_deg,status\n0,0,0,0,0,ok\n",
    );
    write(&out, "harmonics.csv", "cycle,harmonic\n0\n");
    let e = write_report(&out, &Options::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("harmonics.csv"), "{e}");
    std::fs::remove_file(out.join("harmonics.csv")).unwrap();

    let e = write_report(
        &out,
        &Options {
            reference: Some(out.join("ref.csv")),
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("reference") && e.contains("ref.csv"), "{e}");

    // and with the broken optional file gone the report is written
    assert!(write_report(&out, &Options::default()).is_ok());
    assert!(!out.join("report.html.tmp").exists());
}
