//! The page: one HTML document with inline CSS and inline SVG, no script, no font, no image
//! and no style sheet fetched from anywhere (frame 0 is a `data:` URI). Every section says
//! what it shows in the thesis's terms, and says so plainly when its input is missing.

use crate::frame::Frame0;
use crate::input::{Event, Harmonics, Matched, RoiInfo, Rotation, Series, Summary};
use crate::stats::{self, PairsAnalysis, Regression, envelope_mdeg};
use crate::svg::{BLUE, Chart, GREEN, GREY, ORANGE, PURPLE, RED, SKY, Swatch, esc, extent, padded};
use std::fmt::Write as _;
use std::path::Path;

/// Skipped frames listed one by one (the rest are counted).
pub const MAX_SKIPPED_ROWS: usize = 25;
/// Alarms listed one by one.
pub const MAX_ALARM_ROWS: usize = 50;
/// ROI pairs drawn (all are used for the numbers).
pub const MAX_PAIR_POINTS: usize = 20_000;
/// The envelope factor of Fig. 3-8: +/- 2 sigma.
pub const ENVELOPE_K: f64 = 2.0;
/// Size of the charts in SVG units (scaled to the page column).
const CHART: (f64, f64) = (1000.0, 340.0);

/// The ROI layout as the report shows it.
#[derive(Debug, Clone)]
pub struct Layout {
    pub rois: Vec<RoiInfo>,
    /// Where the layout came from (rois.csv or the settings).
    pub from: String,
    /// The frame the per-ROI translations are from, when rois.csv says.
    pub frame: Option<u64>,
    /// Frame size the layout is drawn on.
    pub size: (usize, usize),
    /// sigma_f was measured (a background was given).
    pub sigma_f_measured: bool,
}

/// Everything a page is made of.
pub struct Inputs<'a> {
    pub out: &'a Path,
    pub summary: &'a Summary,
    pub rotation: &'a Rotation,
    pub harmonics: Option<&'a Harmonics>,
    pub window: Option<&'a Harmonics>,
    pub events: Option<&'a (Vec<Event>, u64)>,
    /// The layout, or why there is none.
    pub layout: Result<&'a Layout, String>,
    /// Frame 0, or why it is not shown.
    pub frame0: Result<&'a Frame0, String>,
    /// rois.csv: None = missing; Some(has translations).
    pub rois_csv: Option<bool>,
    /// The reference CSV and how many frames it lists.
    pub reference: Option<(&'a Path, usize)>,
}

fn num(v: f64, d: usize) -> String {
    if v.is_finite() {
        let s = format!("{v:.d$}");
        // no "-0.000"
        if s.trim_start_matches('-')
            .chars()
            .all(|c| c == '0' || c == '.')
        {
            s.trim_start_matches('-').to_string()
        } else {
            s
        }
    } else {
        "—".into()
    }
}

fn json_cell(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::Null => "not set".into(),
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// `table` of plain-text cells (escaped here).
fn table(head: &[&str], rows: &[Vec<String>], class: &str) -> String {
    let mut s = format!("<table class=\"{class}\"><thead><tr>");
    for h in head {
        let _ = write!(s, "<th>{}</th>", esc(h));
    }
    s.push_str("</tr></thead><tbody>\n");
    for r in rows {
        s.push_str("<tr>");
        for c in r {
            let _ = write!(s, "<td>{}</td>", esc(c));
        }
        s.push_str("</tr>\n");
    }
    s.push_str("</tbody></table>\n");
    s
}

fn para(text: &str) -> String {
    format!("<p>{}</p>\n", esc(text))
}

fn note(text: &str) -> String {
    format!("<p class=\"note\">{}</p>\n", esc(text))
}

fn figure(svg: &str, caption: &str) -> String {
    format!(
        "<figure>{svg}<figcaption>{}</figcaption></figure>\n",
        esc(caption)
    )
}

/// "2026-12-16 03:36:08 UTC" from Unix seconds (proleptic Gregorian, days to civil).
pub fn utc(unix_s: f64) -> String {
    if !unix_s.is_finite() || unix_s < 0.0 {
        return "unknown".into();
    }
    let secs = unix_s as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // H. Hinnant's civil_from_days
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02} UTC",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

const CSS: &str = r#"
body { font: 15px/1.45 "DejaVu Sans", "Liberation Sans", Arial, sans-serif; color: #1d1d1d;
       margin: 0 auto; max-width: 1120px; padding: 16px 24px 48px; background: #fff; }
h1 { font-size: 26px; margin: 8px 0 4px; }
h2 { font-size: 20px; margin: 34px 0 8px; padding-top: 8px; border-top: 2px solid #ccd; }
h3 { font-size: 16px; margin: 20px 0 6px; }
p.sub { color: #555; margin: 0 0 12px; }
p.note { color: #8a4b00; background: #fff6e5; border-left: 4px solid #e69f00; padding: 6px 10px; }
table { border-collapse: collapse; margin: 6px 0 12px; font-size: 13px; }
th, td { border: 1px solid #d4d4dc; padding: 3px 8px; text-align: left; vertical-align: top; }
th { background: #eef0f6; }
td { font-variant-numeric: tabular-nums; }
table.kv td:first-child { font-family: "DejaVu Sans Mono", monospace; white-space: nowrap; }
table.kv td:last-child { max-width: 330px; overflow-wrap: anywhere; }
table.reasons td:last-child { word-break: break-word; max-width: 780px; }
.cols { display: flex; flex-wrap: wrap; gap: 24px; align-items: flex-start; }
figure { margin: 10px 0 18px; }
figcaption { font-size: 13px; color: #444; max-width: 1000px; margin-top: 4px; }
svg.chart { width: 100%; max-width: 1000px; height: auto; display: block; }
svg.chart text { font-family: "DejaVu Sans", "Liberation Sans", Arial, sans-serif; fill: #222; }
svg.chart text.tick { font-size: 12px; }
svg.chart text.axis { font-size: 13px; }
svg.chart text.title { font-size: 14px; font-weight: bold; }
svg.chart text.legend { font-size: 12px; }
svg.chart text.mark { font-size: 11px; }
svg.chart text.note { font-size: 16px; fill: #a33; }
svg.chart line.grid { stroke: #e4e4ea; stroke-width: 1; }
svg.layout { width: 100%; max-width: 1000px; height: auto; display: block; background: #d8d8d8; }
svg.layout text { font-family: "DejaVu Sans", Arial, sans-serif; paint-order: stroke; stroke: #000; }
.scale { display: flex; align-items: center; gap: 8px; font-size: 13px; margin: 6px 0; }
.scale .bar { width: 260px; height: 14px; border: 1px solid #666; }
.big { font-size: 17px; }
details summary { cursor: pointer; color: #234; }
footer { margin-top: 40px; color: #666; font-size: 12px; }
"#;

/// The whole page.
pub fn render(i: &Inputs<'_>) -> String {
    let mut s = String::new();
    let title = format!("microvision report: {}", i.out.display());
    let _ = write!(
        s,
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n\
         <title>{}</title>\n<style>{CSS}</style>\n</head>\n<body>\n",
        esc(&title)
    );
    let _ = writeln!(s, "<h1>microvision report</h1>");
    let replay = i
        .summary
        .setting_path("replay")
        .map(|p| format!("replay {}", p.display()))
        .or_else(|| {
            i.summary
                .setting_path("camera")
                .map(|p| format!("camera {}", p.display()))
        })
        .unwrap_or_else(|| "no source recorded".into());
    let _ = writeln!(
        s,
        "<p class=\"sub\">Results in {} ({}); in-plane rotation by the gradient method and the \
         exact weighted rigid fit, harmonics by DFT with propagated errors (Gordon, MIT, \
         chapters 3-4 and appendix A).</p>",
        esc(&i.out.display().to_string()),
        esc(&replay)
    );
    s += &glance(i);
    s += &settings_section(i);
    s += &harmonics_section(i);
    s += &angle_section(i);
    s += &cycles_section(i);
    s += &layout_section(i);
    s += &pairs_section(i);
    s += &calibration_section(i);
    let _ = writeln!(
        s,
        "<footer>Written by <code>microvision report</code> {} from the files in {}. \
         One self-contained file: inline CSS and SVG, frame 0 as a data URI; no script and \
         nothing fetched from anywhere.</footer>\n</body>\n</html>",
        env!("CARGO_PKG_VERSION"),
        esc(&i.out.display().to_string())
    );
    s
}

/// The key results in one paragraph, before the details.
fn glance(i: &Inputs<'_>) -> String {
    let r = i.rotation;
    let mut parts = vec![format!("{} of {} frames measured", r.ok, r.rows)];
    if r.phases > 1 {
        if let Some(sr) = i.harmonics.and_then(|h| h.series.get(&1)) {
            parts.push(format!(
                "{} cycles, harmonic-1 p-p {} deg on average (SD over cycles {} mdeg)",
                sr.pp_stats.n,
                num(sr.pp_stats.mean, 5),
                num(sr.pp_stats.sd() * 1000.0, 3)
            ));
        }
        if let Some(w) = i
            .window
            .and_then(|w| w.series.get(&1))
            .and_then(|s| s.last())
        {
            parts.push(format!(
                "running window at cycle {}: p-p {} deg +/- {} mdeg, phase {} +/- {} deg",
                w.cycle,
                num(w.pp_deg, 5),
                num(w.pp_se_deg * 1000.0, 3),
                num(w.phase_deg, 3),
                num(w.phase_se_deg, 3)
            ));
        }
        parts.push(match i.events {
            None => "no alarm detector output".into(),
            Some((_, 0)) => "no change alarms".into(),
            Some((_, n)) => format!("{n} change alarms"),
        });
    }
    if i.reference.is_some() {
        let x: Vec<f64> = r.matched.iter().map(|m| m.reference_deg).collect();
        let y: Vec<f64> = r.matched.iter().map(|m| m.angle_deg).collect();
        if let Some(reg) = stats::regression(&x, &y) {
            parts.push(format!(
                "calibration slope {} +/- {}",
                num(reg.slope, 6),
                num(reg.slope_se, 6)
            ));
        }
    }
    format!(
        "<p class=\"big\" id=\"glance\">{}.</p>\n",
        esc(&parts.join("; "))
    )
}

fn settings_section(i: &Inputs<'_>) -> String {
    let sm = i.summary;
    let mut s = String::from("<section id=\"settings\">\n<h2>Settings and counts</h2>\n");
    let end = sm
        .get("end_state")
        .map(json_cell)
        .unwrap_or_else(|| "unknown".into());
    let t = sm.get("timings");
    let f = |k: &str| {
        t.and_then(|t| t.get(k))
            .and_then(|v| v.as_f64())
            .unwrap_or(f64::NAN)
    };
    let _ = writeln!(
        s,
        "<p class=\"big\">End state: <b id=\"end-state\">{}</b>. Started {}, {} s of wall \
         time, {} frames/s.</p>",
        esc(&end),
        esc(&utc(f("started_unix_s"))),
        num(f("wall_s"), 1),
        num(f("frames_per_s"), 1)
    );
    if end != "complete" {
        s += &note(&format!(
            "The run did not end cleanly (end state {end}): the files hold what was written \
             until then."
        ));
    }
    let mut kv: Vec<Vec<String>> = Vec::new();
    if let Some(obj) = sm.get("settings").and_then(|v| v.as_object()) {
        for (k, v) in obj {
            kv.push(vec![k.clone(), json_cell(v)]);
        }
    }
    let mut counts: Vec<Vec<String>> = Vec::new();
    if let Some(obj) = sm.get("counts").and_then(|v| v.as_object()) {
        for (k, v) in obj {
            let cell = match v.as_object() {
                Some(m) => m
                    .iter()
                    .map(|(a, b)| format!("{a} {}", json_cell(b)))
                    .collect::<Vec<_>>()
                    .join(", "),
                None => json_cell(v),
            };
            counts.push(vec![k.clone(), cell]);
        }
    }
    counts.push(vec![
        "rows in rotation.csv".into(),
        format!("{} ({} ok)", i.rotation.rows, i.rotation.ok),
    ]);
    if let Some(c) = t.and_then(|t| t.get("compute_us")) {
        let g = |k: &str| c.get(k).and_then(|v| v.as_f64()).unwrap_or(f64::NAN);
        counts.push(vec![
            "estimator time per frame".into(),
            format!(
                "mean {} us, p50 {} us, p99 {} us, max {} us",
                num(g("mean_us"), 0),
                num(g("p50_us"), 0),
                num(g("p99_us"), 0),
                num(g("max_us"), 0)
            ),
        ]);
    }
    s.push_str("<div class=\"cols\"><div>\n<h3>Settings</h3>\n");
    s += &table(&["setting", "value"], &kv, "kv");
    s.push_str("</div><div>\n<h3>Counts</h3>\n");
    s += &table(&["count", "value"], &counts, "kv");
    s.push_str("</div></div>\n");
    if let Some(frames) = sm.count("frames")
        && frames != i.rotation.rows
    {
        s += &note(&format!(
            "summary.json counts {frames} frames, rotation.csv holds {} rows (the summary is \
             rewritten every few seconds; a crashed run leaves it behind).",
            i.rotation.rows
        ));
    }

    s.push_str("<h3>Skipped frames</h3>\n");
    let skipped: Vec<&serde_json::Value> = sm
        .get("skipped")
        .and_then(|v| v.as_array())
        .map(|a| a.iter().collect())
        .unwrap_or_default();
    let not_listed = sm.count("skipped_not_listed").unwrap_or(0);
    if skipped.is_empty() && not_listed == 0 {
        s += &para("Every frame was measured: no frame was skipped.");
    } else {
        let rows: Vec<Vec<String>> = skipped
            .iter()
            .take(MAX_SKIPPED_ROWS)
            .map(|v| {
                let g = |k: &str| v.get(k).map(json_cell).unwrap_or_default();
                vec![g("frame"), g("status"), g("reason")]
            })
            .collect();
        s += &table(&["frame", "status", "reason"], &rows, "reasons");
        let more = skipped.len().saturating_sub(MAX_SKIPPED_ROWS) as u64 + not_listed;
        if more > 0 {
            let _ = writeln!(s, "<p id=\"skipped-more\">and {more} more</p>");
        }
    }
    s.push_str("</section>\n");
    s
}

fn phases(i: &Inputs<'_>) -> u32 {
    i.rotation.phases
}

fn harmonic_table(sr: &Series) -> String {
    let items = sr.table.items();
    let rows: Vec<Vec<String>> = items
        .iter()
        .map(|(_, r)| {
            vec![
                r.cycle.to_string(),
                num(r.pp_deg, 5),
                num(r.pp_se_deg * 1000.0, 3),
                num(r.phase_deg, 3),
                num(r.phase_se_deg, 3),
                num(r.mean_deg, 5),
            ]
        })
        .collect();
    table(
        &[
            "cycle",
            "p-p (deg)",
            "p-p SE (mdeg)",
            "phase (deg)",
            "phase SE (deg)",
            "mean angle (deg)",
        ],
        &rows,
        "num",
    )
}

fn harmonics_section(i: &Inputs<'_>) -> String {
    let mut s = String::from(
        "<section id=\"harmonics\">\n<h2>Harmonics: p-p and phase per cycle and for the running window</h2>\n",
    );
    if phases(i) == 1 {
        s += &para(
            "phases = 1: a non-periodic recording (e.g. a calibration series, every frame \
             against frame 0). Harmonics need at least 3 phases per cycle, so there are none.",
        );
        s.push_str("</section>\n");
        return s;
    }
    s += &para(
        "Each cycle's N angles go through a DFT X[k]; p-p = 4|X[k]|/N and phase = arg X[k], \
         with standard errors propagated from each frame's SE (thesis appendix A, eq. \
         A.13-A.15). The running window estimates the same from the per-phase sums of the last \
         W cycles.",
    );
    let Some(h) = i.harmonics else {
        s += &note("harmonics.csv is missing: no per-cycle harmonics to show.");
        s.push_str("</section>\n");
        return s;
    };
    if h.series.is_empty() {
        s += &note("harmonics.csv holds no cycle: no cycle was completed (all N phases measured).");
    }
    // the running window's latest result per harmonic
    if let Some(w) = i.window {
        let rows: Vec<Vec<String>> = w
            .series
            .iter()
            .filter_map(|(k, sr)| sr.last().map(|r| (k, r)))
            .map(|(k, r)| {
                vec![
                    k.to_string(),
                    r.cycle.to_string(),
                    r.window_cycles.map(|c| c.to_string()).unwrap_or_default(),
                    num(r.pp_deg, 5),
                    num(r.pp_se_deg * 1000.0, 3),
                    num(r.phase_deg, 3),
                    num(r.phase_se_deg, 3),
                ]
            })
            .collect();
        s.push_str("<h3>Running window (latest)</h3>\n");
        if rows.is_empty() {
            s += &para("harmonics_window.csv holds no result.");
        } else {
            s += &table(
                &[
                    "harmonic",
                    "last cycle",
                    "cycles in window",
                    "p-p (deg)",
                    "p-p SE (mdeg)",
                    "phase (deg)",
                    "phase SE (deg)",
                ],
                &rows,
                "num",
            );
        }
    } else {
        s += &note("harmonics_window.csv is missing: no running-window result.");
    }
    for (k, sr) in &h.series {
        let n = sr.table.pushed();
        let _ = writeln!(s, "<h3>Harmonic {k}: per cycle</h3>");
        s += &para(&format!(
            "{n} cycles. p-p: mean {} deg, scatter over cycles (SD) {} mdeg, mean reported SE {} \
             mdeg. Phase: mean {} deg, SD {} deg.",
            num(sr.pp_stats.mean, 5),
            num(sr.pp_stats.sd() * 1000.0, 3),
            num(sr.pp_se_stats.mean * 1000.0, 3),
            num(sr.phase_stats.mean, 3),
            num(sr.phase_stats.sd(), 3),
        ));
        s += &harmonic_table(sr);
        if sr.table.stride() > 1 {
            s += &para(&format!(
                "Downsampled: every {}th cycle and the last one of {n}.",
                sr.table.stride()
            ));
        }
    }
    s.push_str("</section>\n");
    s
}

const TRACE: &str = "#9fb3c8";

fn angle_section(i: &Inputs<'_>) -> String {
    let r = i.rotation;
    let periodic = phases(i) > 1;
    let mut s = String::from("<section id=\"angle\">\n");
    if !periodic {
        s.push_str("<h2>Angle vs frame</h2>\n");
        let pts = r.points.items();
        if pts.is_empty() {
            s += &note("No frame was measured: nothing to draw.");
            s.push_str("</section>\n");
            return s;
        }
        let xs = extent(pts.iter().map(|p| p.0 as f64)).unwrap_or((0.0, 1.0));
        let ys = extent(
            pts.iter()
                .flat_map(|(_, (a, e))| [a - e.max(0.0), a + e.max(0.0)]),
        )
        .unwrap_or((-1.0, 1.0));
        let mut c = Chart::new(
            "fig-angle",
            CHART,
            (xs.0 - 0.5, xs.1 + 0.5),
            padded(ys.0, ys.1, 0.06),
        )
        .labels("frame", "angle (deg)")
        .title("Rotation of every frame relative to frame 0")
        .integer_x();
        let xy: Vec<(f64, f64)> = pts.iter().map(|(f, (a, _))| (*f as f64, *a)).collect();
        c.line(&xy, SKY, 1.0, false);
        c.error_bars(
            &pts.iter()
                .map(|(f, (a, e))| (*f as f64, *a, *e))
                .collect::<Vec<_>>(),
            BLUE,
            1.0,
        );
        c.markers(&xy, 3.0, BLUE);
        c.legend("angle of the frame, +/- 1 SE", BLUE, Swatch::Dot);
        let mut cap = format!(
            "Angle of each measured frame ({} of {} rows ok), error bars +/- 1 SE from the fit \
             residuals and the ROI geometry (usually smaller than the markers).",
            r.ok, r.rows
        );
        if r.points.stride() > 1 {
            cap += &format!(" Downsampled: every {}th frame.", r.points.stride());
        }
        s += &figure(&c.finish(), &cap);
        s.push_str("</section>\n");
        return s;
    }
    s.push_str("<h2>Angle vs phase</h2>\n");
    let n = r.phases as usize;
    let traces = r.traces.items();
    let mean: Vec<(f64, f64, f64)> = r
        .per_phase
        .iter()
        .enumerate()
        .filter(|(_, (w, _))| w.n > 0)
        .map(|(p, (w, se2))| {
            let e = if w.n >= 2 { w.se_of_mean() } else { se2.sqrt() };
            (p as f64, w.mean, e)
        })
        .collect();
    if mean.is_empty() {
        s += &note("No frame was measured: nothing to draw.");
        s.push_str("</section>\n");
        return s;
    }
    let ys = extent(
        traces
            .iter()
            .flat_map(|(_, pts)| pts.iter().map(|p| p.1))
            .chain(mean.iter().flat_map(|m| [m.1 - m.2, m.1 + m.2])),
    )
    .unwrap_or((-1.0, 1.0));
    let mut c = Chart::new(
        "fig-angle",
        CHART,
        (-0.5, n as f64 - 0.5),
        padded(ys.0, ys.1, 0.06),
    )
    .labels("strobe phase", "angle (deg)")
    .title(&format!("Rotation vs phase, {n} phases per cycle"))
    .integer_x();
    let few = traces.len() <= 12;
    let last_cycle = r.traces.last().map(|l| l.0);
    for (cy, pts) in &traces {
        let mut pts = pts.clone();
        pts.sort_by_key(|p| p.0);
        let xy: Vec<(f64, f64)> = pts.iter().map(|p| (p.0 as f64, p.1)).collect();
        let latest = Some(*cy) == last_cycle;
        if latest {
            continue;
        }
        c.line(&xy, TRACE, 1.0, false);
        if few {
            c.error_bars(
                &pts.iter()
                    .map(|p| (p.0 as f64, p.1, p.2))
                    .collect::<Vec<_>>(),
                TRACE,
                0.8,
            );
        }
    }
    if let Some((cy, pts)) = r.traces.last() {
        let mut pts = pts.clone();
        pts.sort_by_key(|p| p.0);
        let xy: Vec<(f64, f64)> = pts.iter().map(|p| (p.0 as f64, p.1)).collect();
        c.line(&xy, ORANGE, 1.5, false);
        c.error_bars(
            &pts.iter()
                .map(|p| (p.0 as f64, p.1, p.2))
                .collect::<Vec<_>>(),
            ORANGE,
            1.0,
        );
        c.markers(&xy, 2.5, ORANGE);
        c.legend(
            &format!("latest cycle ({cy}), +/- 1 SE"),
            ORANGE,
            Swatch::Line,
        );
    }
    let mxy: Vec<(f64, f64)> = mean.iter().map(|m| (m.0, m.1)).collect();
    c.line(&mxy, BLUE, 1.5, false);
    c.error_bars(&mean, BLUE, 1.5);
    c.markers(&mxy, 3.5, BLUE);
    c.legend("mean over cycles, +/- 1 SE of the mean", BLUE, Swatch::Dot);
    let cycles = r.traces.pushed();
    let shown = if r.traces.stride() > 1 {
        format!(
            "every {}th of {cycles} cycles overlaid (and the latest)",
            r.traces.stride()
        )
    } else {
        format!("all {cycles} cycles overlaid")
    };
    c.legend(
        &format!("single cycles ({} drawn)", traces.len()),
        TRACE,
        Swatch::Line,
    );
    let cap = format!(
        "Angular position through the drive cycle (as thesis Fig. 3-3, here each frame \
         against frame 0 by the exact rigid fit): {shown}. Blue: the mean per phase with the \
         standard error of the mean over cycles (a single cycle: the frame's own SE); light \
         lines: single cycles{}.",
        if few { " with their frames' SE" } else { "" }
    );
    s += &figure(&c.finish(), &cap);
    s.push_str("</section>\n");
    s
}

/// One per-cycle chart: `value(bin mean)` about `centre`, scaled by `scale`.
struct CycleChart<'a> {
    id: &'a str,
    title: String,
    ylabel: &'a str,
    series: &'a stats::Binned,
    window: Option<&'a stats::Binned>,
    centre: f64,
    scale: f64,
    alarms: Vec<&'a Event>,
    window_label: String,
}

fn cycle_chart(cc: &CycleChart<'_>) -> String {
    let (m, k) = (cc.centre, cc.scale);
    let tr = |v: f64| (v - m) * k;
    let bins = cc.series.bins();
    let wbins = cc.window.map(|w| w.bins()).unwrap_or(&[]);
    let xs =
        extent(bins.iter().flat_map(|b| [b.first as f64, b.last as f64])).unwrap_or((0.0, 1.0));
    let ys = extent(
        bins.iter()
            .flat_map(|b| [tr(b.lo), tr(b.hi)])
            .chain(wbins.iter().map(|b| tr(b.mean()))),
    )
    .unwrap_or((-1.0, 1.0));
    let mut c = Chart::new(
        cc.id,
        CHART,
        (xs.0 - 0.5, xs.1 + 0.5),
        padded(ys.0, ys.1, 0.08),
    )
    .labels("cycle", cc.ylabel)
    .title(&cc.title)
    .integer_x();
    let band: Vec<(f64, f64, f64)> = bins
        .iter()
        .map(|b| (b.centre(), tr(b.lo), tr(b.hi)))
        .collect();
    c.band(&band, BLUE, 0.22);
    let xy: Vec<(f64, f64)> = bins.iter().map(|b| (b.centre(), tr(b.mean()))).collect();
    c.line(&xy, BLUE, 1.2, false);
    if bins.len() <= 200 {
        c.markers(&xy, 2.5, BLUE);
    }
    c.legend(
        if cc.series.width() > 1 {
            "bin mean"
        } else {
            "per cycle"
        },
        BLUE,
        Swatch::Line,
    );
    c.legend(
        if cc.series.width() > 1 {
            "extent of +/- 1 SE in the bin"
        } else {
            "+/- 1 SE"
        },
        BLUE,
        Swatch::Band,
    );
    if !wbins.is_empty() {
        let wxy: Vec<(f64, f64)> = wbins.iter().map(|b| (b.centre(), tr(b.mean()))).collect();
        c.line(&wxy, GREEN, 1.5, true);
        c.legend(&cc.window_label, GREEN, Swatch::Dashed);
    }
    let label = cc.alarms.len() <= 12;
    for e in &cc.alarms {
        let text = format!("{} {}", e.quantity, e.direction.as_deref().unwrap_or(""));
        c.vline(e.cycle as f64, RED, label.then_some(text.trim()));
    }
    if !cc.alarms.is_empty() {
        c.legend("change alarm", RED, Swatch::Dashed);
    }
    c.hline(0.0, GREY, true);
    c.finish()
}

fn cycles_section(i: &Inputs<'_>) -> String {
    let mut s = String::from("<section id=\"cycles\">\n<h2>p-p and phase per cycle</h2>\n");
    let alarm_text = match i.events {
        None => "no alarm detector output (events.csv is missing)".to_string(),
        Some((_, 0)) => "no alarms (events.csv holds none)".to_string(),
        Some((_, n)) => format!("{n} change alarms (events.csv)"),
    };
    if phases(i) == 1 {
        s += &para("phases = 1: no cycles, so no per-cycle p-p or phase.");
        s += &para(&format!("Alarms: {alarm_text}."));
        s.push_str("</section>\n");
        return s;
    }
    let Some(sr) = i.harmonics.and_then(|h| h.series.get(&1)) else {
        s += &note("No harmonic-1 results (harmonics.csv is missing or holds no cycle).");
        s += &para(&format!("Alarms: {alarm_text}."));
        s.push_str("</section>\n");
        return s;
    };
    let events: &[Event] = i.events.map(|e| e.0.as_slice()).unwrap_or(&[]);
    let of = |q: &str| -> Vec<&Event> {
        events
            .iter()
            .filter(|e| e.quantity == q && e.harmonic_number() == 1)
            .collect()
    };
    let win = i.window.and_then(|w| w.series.get(&1));
    let wc = i
        .summary
        .setting_u32("window-cycles")
        .map(|w| format!("running window (W = {w} cycles)"))
        .unwrap_or_else(|| "running window".into());
    let pp = CycleChart {
        id: "fig-pp",
        title: format!(
            "Harmonic 1 p-p about its mean of {} deg",
            num(sr.pp_stats.mean, 5)
        ),
        ylabel: "p-p - mean (mdeg)",
        series: &sr.pp,
        window: win.map(|w| &w.pp),
        centre: sr.pp_stats.mean,
        scale: 1000.0,
        alarms: of("pp"),
        window_label: wc.clone(),
    };
    let cap_bins = if sr.pp.width() > 1 {
        format!(
            " Downsampled for the plot: bins of {} cycles, the line the bin mean, the band the \
             full extent of the cycles' +/- 1 SE in the bin (no excursion is hidden).",
            sr.pp.width()
        )
    } else {
        String::new()
    };
    s += &figure(
        &cycle_chart(&pp),
        &format!(
            "Peak-to-peak rotation of each completed cycle (harmonic 1) in millidegrees about \
             its mean, with its propagated standard error (eq. A.13-A.15) as the band; dashed \
             green: the running-window estimate; red: change alarms.{cap_bins}"
        ),
    );
    let ph = CycleChart {
        id: "fig-phase",
        title: format!(
            "Harmonic 1 phase about its mean of {} deg",
            num(sr.phase_stats.mean, 3)
        ),
        ylabel: "phase - mean (deg)",
        series: &sr.phase,
        window: win.map(|w| &w.phase),
        centre: sr.phase_stats.mean,
        scale: 1.0,
        alarms: of("phase"),
        window_label: wc,
    };
    s += &figure(
        &cycle_chart(&ph),
        &format!(
            "Phase of harmonic 1 per cycle (unwrapped along the run) about its mean, +/- 1 SE \
             (eq. A.15); red: change alarms.{cap_bins}"
        ),
    );
    s.push_str("<h3>Alarms</h3>\n");
    match i.events {
        None => s += &para("No alarm detector output (events.csv is missing)."),
        Some((_, 0)) => s += &para("No alarms: the change detector raised none."),
        Some((v, n)) => {
            let rows: Vec<Vec<String>> = v
                .iter()
                .take(MAX_ALARM_ROWS)
                .map(|e| {
                    let o = |x: &Option<String>| x.clone().unwrap_or_default();
                    vec![
                        e.cycle.to_string(),
                        e.quantity.clone(),
                        o(&e.harmonic),
                        o(&e.direction),
                        o(&e.size),
                        o(&e.z),
                        o(&e.baseline),
                    ]
                })
                .collect();
            s += &table(
                &[
                    "cycle",
                    "quantity",
                    "harmonic",
                    "direction",
                    "size",
                    "z",
                    "baseline",
                ],
                &rows,
                "num",
            );
            let more = n.saturating_sub(MAX_ALARM_ROWS.min(v.len()) as u64);
            if more > 0 {
                let _ = writeln!(s, "<p>and {more} more</p>");
            }
            let other = v.iter().filter(|e| e.harmonic_number() != 1).count();
            if other > 0 {
                s += &para(&format!(
                    "{other} of these concern harmonics other than 1 and are listed, not marked."
                ));
            }
        }
    }
    s.push_str("</section>\n");
    s
}

/// The colour of `t` in 0..=1 on a blue-yellow-red scale (low sigma_f blue).
pub fn heat(t: f64) -> String {
    const STOPS: [(f64, [f64; 3]); 5] = [
        (0.0, [44.0, 123.0, 182.0]),
        (0.25, [120.0, 190.0, 220.0]),
        (0.5, [250.0, 240.0, 140.0]),
        (0.75, [253.0, 174.0, 97.0]),
        (1.0, [215.0, 25.0, 28.0]),
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let k = STOPS.iter().position(|s| s.0 >= t).unwrap_or(4).max(1);
    let (a, b) = (STOPS[k - 1], STOPS[k]);
    let f = (t - a.0) / (b.0 - a.0);
    let c: Vec<u8> = (0..3)
        .map(|j| (a.1[j] + f * (b.1[j] - a.1[j])).round() as u8)
        .collect();
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

fn layout_section(i: &Inputs<'_>) -> String {
    let mut s = String::from("<section id=\"rois\">\n<h2>ROI layout over frame 0</h2>\n");
    let lay = match &i.layout {
        Ok(l) => *l,
        Err(why) => {
            s += &note(&format!("No ROI layout to draw: {why}."));
            s.push_str("</section>\n");
            return s;
        }
    };
    let (w, h) = lay.size;
    let mut svg = format!(
        "<svg class=\"layout\" id=\"fig-rois\" viewBox=\"0 0 {w} {h}\" width=\"{w}\" height=\"{h}\" role=\"img\">\n"
    );
    match &i.frame0 {
        Ok(f) => {
            let _ = writeln!(
                svg,
                "<image x=\"0\" y=\"0\" width=\"{w}\" height=\"{h}\" preserveAspectRatio=\"none\" href=\"data:image/png;base64,{}\"/>",
                f.png_base64
            );
        }
        Err(_) => {
            let _ = writeln!(
                svg,
                "<rect x=\"0\" y=\"0\" width=\"{w}\" height=\"{h}\" fill=\"#3a3a3a\"/>"
            );
        }
    }
    let sig: Vec<f64> = lay.rois.iter().filter_map(|r| r.sigma_f).collect();
    let (lo, hi) = extent(sig.iter().copied()).unwrap_or((0.0, 1.0));
    let colour = |r: &RoiInfo| match r.sigma_f {
        Some(v) if lay.sigma_f_measured => heat(if hi > lo { (v - lo) / (hi - lo) } else { 0.5 }),
        _ => "#00e5ff".to_string(),
    };
    let stroke = (w.max(h) as f64 / 450.0).max(1.0);
    for r in &lay.rois {
        let col = colour(r);
        let dash = if r.used == Some(false) {
            format!(
                " stroke-dasharray=\"{:.1} {:.1}\"",
                stroke * 3.0,
                stroke * 2.0
            )
        } else {
            String::new()
        };
        let _ = writeln!(
            svg,
            "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"{col}\" fill-opacity=\"0.18\" stroke=\"{col}\" stroke-width=\"{stroke:.1}\"{dash}><title>ROI {} at ({}, {}) {}x{}{}</title></rect>",
            r.x,
            r.y,
            r.w,
            r.h,
            r.index,
            r.x,
            r.y,
            r.w,
            r.h,
            r.sigma_f
                .filter(|_| lay.sigma_f_measured)
                .map(|v| format!(", sigma_f {:.3} %", v * 100.0))
                .unwrap_or_default()
        );
        let fs = (r.w.min(r.h) as f64 / 4.2).clamp(6.0, 30.0);
        let _ = writeln!(
            svg,
            "<text x=\"{:.1}\" y=\"{:.1}\" font-size=\"{fs:.1}\" fill=\"#fff\" stroke-width=\"{:.1}\">{}</text>",
            r.x as f64 + fs * 0.3,
            r.y as f64 + fs * 1.05,
            fs * 0.18,
            r.index
        );
        if lay.sigma_f_measured
            && let Some(v) = r.sigma_f
        {
            let _ = writeln!(
                svg,
                "<text x=\"{:.1}\" y=\"{:.1}\" font-size=\"{:.1}\" fill=\"#fff\" stroke-width=\"{:.1}\">{:.2}%</text>",
                r.x as f64 + fs * 0.3,
                (r.y + r.h) as f64 - fs * 0.35,
                fs * 0.85,
                fs * 0.15,
                v * 100.0
            );
        }
    }
    svg.push_str("</svg>\n");
    let frame_text = match &i.frame0 {
        Ok(f) => format!(
            "Frame 0 ({}, {}x{}{}), contrast-stretched to its 0.5-99.5 % range.",
            f.origin,
            f.width,
            f.height,
            if f.scale > 1 {
                format!(", shown at 1/{}", f.scale)
            } else {
                String::new()
            }
        ),
        Err(why) => {
            format!("Frame 0 is not available ({why}): the layout is drawn on a blank frame.")
        }
    };
    let frame_text = if i.frame0.is_err() {
        // said once, in the note above the figure
        s += &note(&frame_text);
        "Blank frame.".to_string()
    } else {
        frame_text
    };
    let sigma_text = if lay.sigma_f_measured {
        format!(
            "Each ROI is outlined in the colour of its fixed-pattern noise sigma_f: the standard \
             deviation of the background (mirror) image's brightness inside the ROI, relative \
             to its mean (thesis 3.4.1, Fig. 3-5/3-6); labels: ROI number and sigma_f in %. \
             sigma_f ranges from {:.3} % to {:.3} % here; the weighted fits weight each ROI by \
             1/sigma_f^2.",
            lo * 100.0,
            hi * 100.0
        )
    } else {
        "No background image was given, so sigma_f was not measured: every ROI has the same \
         weight. Labels: ROI number."
            .to_string()
    };
    let dashed = if lay.rois.iter().any(|r| r.used == Some(false)) {
        match lay.frame {
            Some(f) => format!(" Dashed: not used by the rigid fit in frame {f}."),
            None => " Dashed: not used by the rigid fit in the frame of rois.csv.".into(),
        }
    } else {
        String::new()
    };
    s += &figure(
        &svg,
        &format!(
            "{} ROIs ({}). {frame_text} {sigma_text}{dashed}",
            lay.rois.len(),
            lay.from
        ),
    );
    if lay.sigma_f_measured && hi > lo {
        let _ = writeln!(
            s,
            "<div class=\"scale\"><span>sigma_f {:.3} %</span><span class=\"bar\" style=\"background: linear-gradient(to right, {}, {}, {}, {}, {})\"></span><span>{:.3} %</span></div>",
            lo * 100.0,
            heat(0.0),
            heat(0.25),
            heat(0.5),
            heat(0.75),
            heat(1.0),
            hi * 100.0
        );
        let pct: Vec<f64> = sig.iter().map(|v| v * 100.0).collect();
        if let Some((h0, hw, counts)) = stats::histogram(&pct, 12.min(pct.len().max(3))) {
            let top = *counts.iter().max().unwrap_or(&1) as f64;
            let mut c = Chart::new(
                "fig-sigma",
                (1000.0, 240.0),
                (h0 - hw * 0.5, h0 + hw * (counts.len() as f64 + 0.5)),
                (0.0, top * 1.15),
            )
            .labels("sigma_f (% of the mean background brightness)", "ROIs")
            .title("Histogram of sigma_f over the ROIs (as thesis Fig. 3-6, bottom)");
            for (k, &n) in counts.iter().enumerate() {
                let x0 = h0 + hw * k as f64;
                let col: &'static str = if n > 0 { BLUE } else { GREY };
                c.rect((x0 + hw * 0.05, 0.0), (x0 + hw * 0.95, n as f64), col, 0.5);
            }
            s += &figure(
                &c.finish(),
                "ROIs holding dust or defects on the optics stand out with high sigma_f.",
            );
        }
    }
    let rows: Vec<Vec<String>> = lay
        .rois
        .iter()
        .map(|r| {
            let o = |v: Option<f64>, d: usize| v.map(|x| num(x, d)).unwrap_or_else(|| "—".into());
            vec![
                r.index.to_string(),
                format!("{}, {}", r.x, r.y),
                format!("{}x{}", r.w, r.h),
                if lay.sigma_f_measured {
                    o(r.sigma_f.map(|v| v * 100.0), 3)
                } else {
                    "—".into()
                },
                o(r.residual_px, 4),
                o(r.d_px.map(|d| d[0]), 4),
                o(r.d_px.map(|d| d[1]), 4),
                match r.used {
                    Some(true) => "yes".into(),
                    Some(false) => "no".into(),
                    None => "—".into(),
                },
            ]
        })
        .collect();
    let _ = writeln!(
        s,
        "<details><summary>Table of the {} ROIs</summary>",
        lay.rois.len()
    );
    s += &table(
        &[
            "ROI",
            "x, y",
            "size",
            "sigma_f (%)",
            "residual (px)",
            "dx (px)",
            "dy (px)",
            "used",
        ],
        &rows,
        "num",
    );
    s.push_str("</details>\n</section>\n");
    s
}

fn pairs_section(i: &Inputs<'_>) -> String {
    let mut s =
        String::from("<section id=\"pairs\">\n<h2>ROI pairs against inter-ROI distance</h2>\n");
    let why = match (i.rois_csv, &i.layout) {
        (None, _) => Some("rois.csv is missing, so there are no per-ROI translations to pair"),
        (Some(false), _) => Some(
            "rois.csv lacks the per-ROI translations (dx_px, dy_px), so the pairs cannot be drawn",
        ),
        (Some(true), Err(_)) => Some("no ROI layout"),
        _ => None,
    };
    if let Some(w) = why {
        s += &note(&format!("{w}."));
        s.push_str("</section>\n");
        return s;
    }
    let Ok(lay) = &i.layout else {
        unreachable!("checked above");
    };
    let with_d: Vec<&RoiInfo> = lay.rois.iter().filter(|r| r.d_px.is_some()).collect();
    let c: Vec<[f64; 2]> = with_d.iter().map(|r| r.centre()).collect();
    let d: Vec<[f64; 2]> = with_d.iter().map(|r| r.d_px.unwrap_or([0.0; 2])).collect();
    let used: Vec<bool> = with_d.iter().map(|r| r.used != Some(false)).collect();
    // the estimator's state of frame 0 (all translations zero) has no pair spread to show
    let moved = d.iter().map(|v| v[0].hypot(v[1])).fold(0.0, f64::max);
    if moved < 1e-6 {
        s += &note(&format!(
            "The ROI translations in rois.csv are all zero (the ROI state of {}, the reference \
             frame itself), so the pairs have nothing to show.",
            lay.frame
                .map(|f| format!("frame {f}"))
                .unwrap_or_else(|| "frame 0".into())
        ));
        s.push_str("</section>\n");
        return s;
    }
    let Some(p) = stats::pairs_analysis(&c, &d, &used, ENVELOPE_K) else {
        s += &note("Fewer than 3 ROIs were measured in the frame of rois.csv: no pairs to draw.");
        s.push_str("</section>\n");
        return s;
    };
    s += &pairs_figures(&p, lay.frame);
    s.push_str("</section>\n");
    s
}

fn pairs_figures(p: &PairsAnalysis, frame: Option<u64>) -> String {
    let mut s = String::new();
    let frame = frame
        .map(|f| format!("frame {f}"))
        .unwrap_or_else(|| "the frame of rois.csv".into());
    let dmin = p.pairs.iter().map(|q| q.d_px).fold(f64::INFINITY, f64::min);
    let dmax = p.pairs.iter().map(|q| q.d_px).fold(0.0, f64::max);
    let env_top = envelope_mdeg(p.k, p.sigma_t_px, dmin);
    let ymax = p
        .pairs
        .iter()
        .map(|q| q.dev_mdeg.abs())
        .fold(env_top, f64::max)
        .max(1e-9)
        * 1.08;
    let mut ch = Chart::new("fig-pairs", CHART, (0.0, dmax * 1.04), (-ymax, ymax))
        .labels(
            "inter-ROI distance d (px)",
            "pair angle - rigid angle (mdeg)",
        )
        .title(&format!(
            "{} pairs of {} ROIs in {frame}: rigid angle {} deg, sigma_t {} px",
            p.pairs.len(),
            p.rois_used,
            num(p.angle_rad.to_degrees(), 5),
            num(p.sigma_t_px, 4)
        ));
    let stride = p.pairs.len().div_ceil(MAX_PAIR_POINTS).max(1);
    let pts: Vec<(f64, f64)> = p
        .pairs
        .iter()
        .step_by(stride)
        .map(|q| (q.d_px, q.dev_mdeg))
        .collect();
    ch.markers(&pts, 1.8, BLUE);
    let curve = |sign: f64| -> Vec<(f64, f64)> {
        (0..=120)
            .map(|k| {
                let dd = dmin + (dmax - dmin) * k as f64 / 120.0;
                (dd, sign * envelope_mdeg(p.k, p.sigma_t_px, dd))
            })
            .collect()
    };
    ch.line(&curve(1.0), RED, 1.5, false);
    ch.line(&curve(-1.0), RED, 1.5, false);
    ch.hline(0.0, GREY, true);
    ch.legend("one ROI pair (eq. 3.6)", BLUE, Swatch::Dot);
    ch.legend(
        &format!("+/- {} sigma_t sqrt(2) / d", p.k),
        RED,
        Swatch::Line,
    );
    let frac = p.within as f64 / p.pairs.len().max(1) as f64;
    let mut cap = format!(
        "Each dot is the rotation from one pair of ROIs (thesis eq. 3.6, from the ROI \
         centres' translations in {frame}) minus the frame's rigid angle from the same \
         translations, against the pair's distance d (as thesis Fig. 3-8). Close pairs scatter \
         more: with a per-component translation noise sigma_t (here {} px, from the rigid \
         fit's residuals, sum |e|^2 / (2N - 3)) a pair's SD is sigma_t sqrt(2) / d (eq. 3.12). \
         <span id=\"pairs-within\" data-fraction=\"{frac:.4}\" data-angle-deg=\"{:.7}\" \
         data-sigma-t-px=\"{:.6}\">{} of {} pairs ({:.1} %) lie \
         inside +/- {} sigma</span>; about 95 % are expected for independent Gaussian noise.",
        num(p.sigma_t_px, 4),
        p.angle_rad.to_degrees(),
        p.sigma_t_px,
        p.within,
        p.pairs.len(),
        frac * 100.0,
        p.k
    );
    if stride > 1 {
        cap += &format!(" Every {stride}th pair is drawn; all are counted.");
    }
    // the caption holds one span of our own: built from numbers only, so not escaped
    let _ = writeln!(
        s,
        "<figure>{}<figcaption>{cap}</figcaption></figure>",
        ch.finish()
    );
    // Fig. 3-9: binned SD against the 1/d curve
    let bmax = p
        .bins
        .iter()
        .flat_map(|b| [b.rms_mdeg, b.expected_mdeg])
        .fold(0.0, f64::max)
        .max(1e-9);
    let mut cb = Chart::new(
        "fig-pairs-sd",
        CHART,
        (0.0, dmax * 1.04),
        (0.0, bmax * 1.15),
    )
    .labels(
        "inter-ROI distance d (px)",
        "rms of the pair deviations (mdeg)",
    )
    .title(&format!(
        "Spread of the pair estimates in bins of about {} pairs",
        stats::PAIRS_PER_BIN
    ));
    let bx: Vec<(f64, f64)> = p.bins.iter().map(|b| (b.d_mean_px, b.rms_mdeg)).collect();
    cb.markers(&bx, 4.0, BLUE);
    cb.line(&bx, BLUE, 1.0, false);
    let expect: Vec<(f64, f64)> = (0..=120)
        .map(|k| {
            let dd = dmin + (dmax - dmin) * k as f64 / 120.0;
            (dd, envelope_mdeg(1.0, p.sigma_t_px, dd))
        })
        .collect();
    cb.line(&expect, PURPLE, 1.5, true);
    cb.legend("rms per distance bin", BLUE, Swatch::Dot);
    cb.legend("sigma_t sqrt(2) / d", PURPLE, Swatch::Dashed);
    s += &figure(
        &cb.finish(),
        "The standard deviation of the pair estimates falls as 1/d (as thesis Fig. 3-9, bins \
         of about 30 pairs); departures from the curve come from ROIs whose noise differs \
         (their sigma_f) and from pairs sharing ROIs.",
    );
    s
}

fn calibration_section(i: &Inputs<'_>) -> String {
    let mut s =
        String::from("<section id=\"calibration\">\n<h2>Calibration against the reference</h2>\n");
    let Some((path, listed)) = i.reference else {
        s += &para(
            "No reference given. With `microvision report OUT --reference CSV` (columns \
             frame,angle_deg: the known angles of a calibration series, such as the synth's \
             truth.csv) this section compares the estimated angles with the known ones (as \
             thesis Fig. 3-10).",
        );
        s.push_str("</section>\n");
        return s;
    };
    let m: &[Matched] = &i.rotation.matched;
    s += &para(&format!(
        "Reference {}: {listed} frames listed, {} of them measured in this run.",
        path.display(),
        m.len()
    ));
    if !i.rotation.unmatched.is_empty() {
        let list: Vec<String> = i
            .rotation
            .unmatched
            .iter()
            .take(20)
            .map(u64::to_string)
            .collect();
        let more = i.rotation.unmatched.len().saturating_sub(20);
        s += &note(&format!(
            "Reference frames without a measured angle: {}{}.",
            list.join(", "),
            if more > 0 {
                format!(" and {more} more")
            } else {
                String::new()
            }
        ));
    }
    let x: Vec<f64> = m.iter().map(|p| p.reference_deg).collect();
    let y: Vec<f64> = m.iter().map(|p| p.angle_deg).collect();
    let Some(reg) = stats::regression(&x, &y) else {
        s += &note("Fewer than 3 frames with distinct reference angles: no regression.");
        s.push_str("</section>\n");
        return s;
    };
    let err: Vec<(f64, f64, f64)> = m
        .iter()
        .map(|p| {
            (
                p.reference_deg,
                (p.angle_deg - p.reference_deg) * 1000.0,
                p.se_deg * 1000.0,
            )
        })
        .collect();
    let max_err = err.iter().map(|e| e.1.abs()).fold(0.0, f64::max);
    let rms_err = (err.iter().map(|e| e.1 * e.1).sum::<f64>() / err.len() as f64).sqrt();
    s += &calibration_stats(&reg, max_err, rms_err);
    let xs = extent(x.iter().copied()).unwrap_or((-1.0, 1.0));
    let ys = extent(y.iter().copied()).unwrap_or((-1.0, 1.0));
    let xr = padded(xs.0, xs.1, 0.05);
    let mut c = Chart::new(
        "fig-cal",
        CHART,
        xr,
        padded(ys.0.min(xs.0), ys.1.max(xs.1), 0.05),
    )
    .labels("reference angle (deg)", "estimated angle (deg)")
    .title(&format!(
        "Estimated vs reference angle: slope {} +/- {}",
        num(reg.slope, 6),
        num(reg.slope_se, 6)
    ));
    c.line(&[(xr.0, xr.0), (xr.1, xr.1)], GREY, 1.0, true);
    c.line(
        &[
            (xr.0, reg.intercept + reg.slope * xr.0),
            (xr.1, reg.intercept + reg.slope * xr.1),
        ],
        RED,
        1.2,
        false,
    );
    let pts: Vec<(f64, f64)> = x.iter().copied().zip(y.iter().copied()).collect();
    c.markers(&pts, 3.5, BLUE);
    c.legend("frame", BLUE, Swatch::Dot);
    c.legend("regression line", RED, Swatch::Line);
    c.legend("identity", GREY, Swatch::Dashed);
    s += &figure(
        &c.finish(),
        "Linearity of the estimates over the reference's range (as thesis Fig. 3-10, top; \
         there the slope was 1.0018). Each point is one frame measured against frame 0, not a \
         peak-to-peak value.",
    );
    let es = extent(
        err.iter()
            .flat_map(|e| [e.1 - e.2.max(0.0), e.1 + e.2.max(0.0)]),
    )
    .unwrap_or((-1.0, 1.0));
    let mut c2 = Chart::new(
        "fig-cal-err",
        CHART,
        xr,
        padded(es.0.min(0.0), es.1.max(0.0), 0.1),
    )
    .labels("reference angle (deg)", "estimated - reference (mdeg)")
    .title(&format!(
        "Error per frame: max |error| {} mdeg, rms {} mdeg",
        num(max_err, 3),
        num(rms_err, 3)
    ));
    c2.hline(0.0, GREY, true);
    c2.error_bars(&err, BLUE, 1.0);
    c2.markers(
        &err.iter().map(|e| (e.0, e.1)).collect::<Vec<_>>(),
        3.5,
        BLUE,
    );
    c2.legend(
        "error (eq. 3.23), +/- 1 SE of the estimate",
        BLUE,
        Swatch::Dot,
    );
    s += &figure(
        &c2.finish(),
        "Accuracy: the estimated minus the reference angle (thesis eq. 3.23, Fig. 3-10 \
         bottom), in millidegrees, with the estimate's standard error as error bars (the \
         reference's own error is not known to the report and not included).",
    );
    s.push_str("</section>\n");
    s
}

fn calibration_stats(reg: &Regression, max_err: f64, rms_err: f64) -> String {
    format!(
        "<p class=\"big\" id=\"calibration-stats\">Regression of the estimate on the reference \
         over {} frames: slope <b><span id=\"slope\" data-value=\"{:.9}\">{}</span></b> +/- \
         <span id=\"slope-se\" data-value=\"{:.3e}\">{}</span> (1 SE), intercept {} +/- {} mdeg, \
         residual rms {} mdeg. Error against the reference: max |error| \
         <span id=\"max-error-mdeg\" data-value=\"{:.6}\">{}</span> mdeg, rms {} mdeg.</p>\n",
        reg.n,
        reg.slope,
        num(reg.slope, 6),
        reg.slope_se,
        num(reg.slope_se, 6),
        num(reg.intercept * 1000.0, 3),
        num(reg.intercept_se * 1000.0, 3),
        num(reg.resid_rms * 1000.0, 3),
        max_err,
        num(max_err, 3),
        num(rms_err, 3)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_dates() {
        assert_eq!(utc(0.0), "1970-01-01 00:00:00 UTC");
        assert_eq!(utc(951_782_400.0), "2000-02-29 00:00:00 UTC");
        assert_eq!(utc(1_797_392_168.4), "2026-12-16 03:36:08 UTC");
        assert_eq!(utc(f64::NAN), "unknown");
    }

    #[test]
    fn heat_scale_ends_and_middle() {
        assert_eq!(heat(0.0), "#2c7bb6");
        assert_eq!(heat(1.0), "#d7191c");
        assert_eq!(heat(0.5), "#faf08c");
        assert_eq!(heat(f64::NAN), heat(0.0));
    }

    #[test]
    fn numbers_never_show_minus_zero() {
        assert_eq!(num(-0.00001, 3), "0.000");
        assert_eq!(num(-0.5, 1), "-0.5");
        assert_eq!(num(f64::NAN, 2), "—");
    }
}
