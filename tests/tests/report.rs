//! `microvision report` on real runs: a small calibration series (`--phases 1`) and a small
//! sinusoid, each with its synth truth as the reference. The page must be self-contained,
//! hold every section, give a calibration slope within 1e-3 of 1, and render in headless
//! Chromium (screenshots kept in target/test-artifacts).

use std::path::Path;
use synth::{Format, Scenario};
use tests::*;

/// Runs the pipeline on a fresh small recording of `scenario` and then `microvision report`
/// with the truth as reference; returns the page and the results folder.
fn run_and_report(
    tmp: &Path,
    scenario: Scenario,
    phases: u32,
) -> (String, std::path::PathBuf, std::path::PathBuf) {
    let rec_dir = tmp.join("rec");
    let out = tmp.join("out");
    timed("synth", || synth(&rec_dir, small(scenario), Format::Png));
    let mut args = run_args(&rec_dir.join("frames"), &rec_dir, phases, &out);
    args.extend(["--roi-size", "32"].map(String::from));
    let o = timed("run", || run_microvision(&args));
    assert_success(&o, "run");
    let truth = rec_dir.join("truth.csv");
    let o = timed("report", || {
        run_microvision(&[
            "report".to_string(),
            out.display().to_string(),
            "--reference".into(),
            truth.display().to_string(),
        ])
    });
    assert!(
        o.status.success(),
        "microvision report failed: {}",
        describe(&o)
    );
    let page = out.join("report.html");
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("report.html"),
        "report does not say where it wrote: {}",
        describe(&o)
    );
    let html = std::fs::read_to_string(&page)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", page.display()));
    (html, out, page)
}

/// No address, script or external source anywhere; every `href` is a data URI.
fn assert_self_contained(html: &str) {
    for bad in [
        "http://", "https://", "<script", "src=", "<link", "@import", "url(http",
    ] {
        assert!(!html.contains(bad), "the report holds {bad:?}");
    }
    let mut images = 0;
    for (k, _) in html.match_indices("href=\"") {
        assert!(
            html[k + 6..].starts_with("data:image/png;base64,"),
            "href to something other than an inline PNG: {}",
            &html[k..(k + 60).min(html.len())]
        );
        images += 1;
    }
    assert_eq!(images, 1, "frame 0 embedded once");
}

fn assert_headings(html: &str, headings: &[&str]) {
    for h in headings {
        assert!(
            html.contains(&format!(">{h}</h2>")),
            "heading {h:?} missing"
        );
    }
}

/// A numeric attribute of the element with `id`.
fn data(html: &str, id: &str, attr: &str) -> f64 {
    let v = html_attr(html, id, attr).unwrap_or_else(|| panic!("the report has no #{id} {attr}"));
    v.parse()
        .unwrap_or_else(|e| panic!("#{id} {attr}={v:?}: {e}"))
}

/// Renders `page` into target/test-artifacts/`name` with a window of `size` and checks the
/// screenshot: that size, ink on at least 3 % of it (text, tables, plots) and colour on at
/// least `min_colour` of it (the plots' series, the ROI outlines: a page whose figures failed
/// to render is gray text only).
fn screenshot(page: &Path, name: &str, (w, h): (u32, u32), min_colour: f64) {
    let png = test_artifacts_dir().join(name);
    let url = format!("file://{}", page.canonicalize().unwrap().display());
    timed("chromium screenshot", || {
        chromium_screenshot(&url, &png, w, h)
    });
    let img = image::open(&png)
        .unwrap_or_else(|e| panic!("{} is not a PNG: {e}", png.display()))
        .into_rgb8();
    assert_eq!((img.width(), img.height()), (w, h), "screenshot size");
    let inked = img
        .pixels()
        .filter(|p| p.0.iter().any(|&c| c < 235))
        .count();
    let coloured = img
        .pixels()
        .filter(|p| {
            let (lo, hi) = (p.0.iter().min().unwrap(), p.0.iter().max().unwrap());
            hi - lo > 60
        })
        .count();
    let n = (w * h) as f64;
    let (ink, colour) = (inked as f64 / n, coloured as f64 / n);
    println!(
        "{}: {:.1} % of the pixels inked, {:.2} % coloured",
        png.display(),
        ink * 100.0,
        colour * 100.0
    );
    assert!(
        ink > 0.03,
        "{} looks empty ({:.2} % inked)",
        png.display(),
        ink * 100.0
    );
    assert!(
        colour > min_colour,
        "{} has no coloured pixels ({:.3} %): no figure rendered",
        png.display(),
        colour * 100.0
    );
}

#[test]
fn report_of_a_calibration_series() {
    ensure_built();
    let tmp = tempdir();
    let (html, out, page) = run_and_report(tmp.path(), Scenario::calibration(), 1);
    assert_self_contained(&html);
    assert_headings(
        &html,
        &[
            "Settings and counts",
            "Harmonics: p-p and phase per cycle and for the running window",
            "Angle vs frame",
            "p-p and phase per cycle",
            "ROI layout over frame 0",
            "ROI pairs against inter-ROI distance",
            "Calibration against the reference",
        ],
    );
    let rows = read_rotation(&out);
    let slope = data(&html, "slope", "data-value");
    let slope_se = data(&html, "slope-se", "data-value");
    let max_err = data(&html, "max-error-mdeg", "data-value");
    println!(
        "calibration ({} frames): slope {slope:.6} +/- {slope_se:.6}, max |error| {max_err:.3} mdeg",
        rows.len()
    );
    assert!(
        (slope - 1.0).abs() < 1e-3,
        "calibration slope {slope} is not within 1e-3 of 1"
    );
    // the page's error agrees with one computed here from the CSVs
    let truth = read_truth(&out.parent().unwrap().join("rec"));
    let (worst, _) = max_angle_error_mdeg(&rows, &truth);
    assert!(
        (worst - max_err).abs() < 1e-3,
        "page {max_err} vs csv {worst}"
    );
    assert!(html.contains(&format!(
        "{} frames listed, {} of them measured",
        truth.len(),
        rows.len()
    )));
    assert!(html.contains("phases = 1: a non-periodic recording"));
    // the top 3000 px of a calibration's page reach the ROI layout over frame 0 (measured:
    // 0.8 % coloured)
    screenshot(&page, "report-calibration.png", (1200, 3000), 0.002);
}

#[test]
fn report_of_a_sinusoid() {
    ensure_built();
    let tmp = tempdir();
    let (html, out, page) = run_and_report(tmp.path(), sinusoid_cycles(4), 16);
    assert_self_contained(&html);
    assert_headings(
        &html,
        &[
            "Settings and counts",
            "Harmonics: p-p and phase per cycle and for the running window",
            "Angle vs phase",
            "p-p and phase per cycle",
            "ROI layout over frame 0",
            "ROI pairs against inter-ROI distance",
            "Calibration against the reference",
        ],
    );
    for id in [
        "fig-angle",
        "fig-pp",
        "fig-phase",
        "fig-rois",
        "fig-cal",
        "fig-cal-err",
    ] {
        assert!(
            html.contains(&format!("id=\"{id}\"")),
            "figure {id} missing"
        );
    }
    // the mean p-p of the page's title is the mean of harmonics.csv
    let h = read_harmonics(&out);
    let pp: Vec<f64> = h
        .iter()
        .filter(|r| r.harmonic == 1)
        .filter_map(|r| r.pp_deg)
        .collect();
    assert_eq!(pp.len(), 4, "4 cycles of harmonic 1");
    let mean = pp.iter().sum::<f64>() / pp.len() as f64;
    assert!(
        html.contains(&format!("Harmonic 1 p-p about its mean of {mean:.5} deg")),
        "p-p title with the mean {mean:.5}"
    );
    assert!(html.contains("Harmonic 1: per cycle") && html.contains("Running window (latest)"));
    // every ROI of the run is outlined, labelled by its sigma_f (a background was given)
    let rois = html.matches("<title>ROI ").count();
    assert!(rois >= 3, "{rois} ROIs outlined");
    assert!(html.contains("sigma_f ranges from"), "sigma_f scale");
    // the ROI pairs: drawn from rois.csv when the sink wrote translations, else said why
    if out.join("rois.csv").exists() && html.contains("id=\"fig-pairs\"") {
        let frac = data(&html, "pairs-within", "data-fraction");
        println!("ROI pairs inside +/- 2 sigma: {:.1} %", frac * 100.0);
        assert!((0.6..=1.0).contains(&frac), "{frac}");
    } else {
        // the ROI state is sent a few times per second: a run shorter than that may leave
        // only frame 0's, whose translations are all zero
        assert!(
            html.contains("rois.csv is missing")
                || html.contains("rois.csv lacks")
                || html.contains("translations in rois.csv are all zero"),
            "no pair figure and no reason given"
        );
    }
    let slope = data(&html, "slope", "data-value");
    println!("sinusoid against its truth: slope {slope:.6}");
    assert!((slope - 1.0).abs() < 5e-3, "sinusoid slope {slope}");
    // the top 3000 px of a periodic run's page: tables and the angle-vs-phase figure
    // (measured: 0.11 % coloured); the whole page has every figure (0.43 %)
    screenshot(&page, "report.png", (1200, 3000), 0.0003);
    screenshot(&page, "report-full.png", (1200, 9000), 0.002);
}

#[test]
fn report_errors_name_the_culprit() {
    ensure_built();
    let tmp = tempdir();
    let missing = tmp.path().join("no-such-run");
    let o = run_microvision(&["report".to_string(), missing.display().to_string()]);
    assert_eq!(o.status.code(), Some(2), "{}", describe(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("no-such-run") && err.contains("does not exist"),
        "{err}"
    );
    let empty = tmp.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let o = run_microvision(&["report".to_string(), empty.display().to_string()]);
    assert_eq!(o.status.code(), Some(2), "{}", describe(&o));
    assert!(String::from_utf8_lossy(&o.stderr).contains("summary.json is missing"));
}
