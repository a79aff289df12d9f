//! `microvision report OUT`: one self-contained `OUT/report.html` from the files a run left
//! in its output folder, with the thesis's figures (M. J. Gordon, *Rotation Analysis of a
//! Microfabricated Fatigue Test Structure*, MIT): angle vs phase (Fig. 3-3), the ROI layout
//! coloured by fixed-pattern noise (Fig. 3-5/3-6), ROI-pair estimates against inter-ROI
//! distance with the 1/d envelope (Fig. 3-8/3-9) and, given a reference, the calibration
//! (Fig. 3-10); plus the settings, counts, skipped frames, per-cycle and running-window
//! harmonics and the change alarms.
//!
//! Layout:
//! - [`input`]: reading `rotation.csv`, `harmonics*.csv`, `events.csv`, `rois.csv`,
//!   `summary.json` and the reference CSV, streamed into bounded aggregates;
//! - [`stats`]: the pure numbers (regression, pair analysis, downsampling);
//! - [`frame`]: frame 0 as an inline PNG, and the ROI layout when `rois.csv` is missing;
//! - [`svg`]: a small hand-built SVG chart;
//! - [`html`]: the page.
//!
//! Error policy: a missing results folder, `rotation.csv` or `summary.json`, a CSV that does
//! not parse or a bad reference file is an error naming the file and the reason. A missing
//! optional input (harmonics, alarms, ROI state, frame 0) is not: its section says what is
//! missing, and [`Written::notes`] lists it for the command line.

pub mod frame;
pub mod html;
pub mod input;
pub mod stats;
pub mod svg;

use std::io::Write;
use std::path::{Path, PathBuf};

/// The report's file name inside the results folder.
pub const REPORT_HTML: &str = "report.html";

/// Why no report was written.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The results folder does not exist.
    #[error("results folder {0} does not exist")]
    NoFolder(PathBuf),
    /// The results path is not a folder.
    #[error("{0} is not a folder (give the --out folder of a run)")]
    NotAFolder(PathBuf),
    /// A file every run writes is missing.
    #[error("{path} is missing: {dir} does not hold the results of a run")]
    Missing { path: PathBuf, dir: PathBuf },
    /// A file cannot be read.
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A CSV does not parse (the reason names the record and the column).
    #[error("{path}: {reason}")]
    Csv { path: PathBuf, reason: String },
    /// `summary.json` is not what the sink writes.
    #[error("{path}: not a valid summary: {reason}")]
    Summary { path: PathBuf, reason: String },
    /// The `--reference` file is missing or malformed.
    #[error("reference {path}: {reason}")]
    Reference { path: PathBuf, reason: String },
    /// Writing `report.html` failed.
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// What to put in the report beyond the run's own files.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// A CSV with columns `frame,angle_deg` (known angles of a calibration series; the
    /// synth's `truth.csv` works too).
    pub reference: Option<PathBuf>,
}

/// What [`write_report`] wrote.
#[derive(Debug, Clone)]
pub struct Written {
    pub path: PathBuf,
    /// Sections drawn without one of their inputs, and why (also said in the page).
    pub notes: Vec<String>,
}

/// Reads the results in `out` and writes `out/report.html`.
pub fn write_report(out: &Path, opts: &Options) -> Result<Written, ReportError> {
    if !out.exists() {
        return Err(ReportError::NoFolder(out.to_path_buf()));
    }
    if !out.is_dir() {
        return Err(ReportError::NotAFolder(out.to_path_buf()));
    }
    let required = |name: &str| {
        let p = out.join(name);
        if p.exists() {
            Ok(p)
        } else {
            Err(ReportError::Missing {
                path: p,
                dir: out.to_path_buf(),
            })
        }
    };
    let summary = input::Summary::read(&required("summary.json")?)?;
    let rotation_csv = required("rotation.csv")?;
    let reference = opts
        .reference
        .as_deref()
        .map(input::read_reference)
        .transpose()?;
    let phases = summary.setting_u32("phases").unwrap_or(1);
    let rotation = input::read_rotation(&rotation_csv, phases, reference.as_ref())?;
    let harmonics = input::read_harmonics(&out.join("harmonics.csv"))?;
    let window = input::read_harmonics(&out.join("harmonics_window.csv"))?;
    let events = input::read_events(&out.join("events.csv"))?;
    let rois_csv = input::read_rois(&out.join("rois.csv"))?;

    let mut notes = Vec::new();
    let frame0 = match summary.setting_path("replay") {
        Some(p) => frame::frame0(&p),
        None => Err(match summary.setting_path("camera") {
            Some(c) => format!("a camera run ({}) records no frames", c.display()),
            None => "summary.json names no recording".into(),
        }),
    };
    if let Err(why) = &frame0 {
        notes.push(format!("frame 0 not shown: {why}"));
    }
    let size = frame0
        .as_ref()
        .ok()
        .map(|f| (f.width, f.height))
        .or_else(|| {
            summary
                .setting_path("mask")
                .and_then(|p| frame::image_size(&p))
        })
        .or_else(|| {
            summary
                .setting_path("background")
                .and_then(|p| frame::image_size(&p))
        });
    let sigma_f_measured = summary.setting("background").is_some();
    let layout: Result<html::Layout, String> = match &rois_csv {
        Some(input::RoisFile { rois, frame }) => {
            // without frames, draw on the ROIs' bounding box plus a border
            let size = size.unwrap_or_else(|| {
                let w = rois.iter().map(|r| r.x + r.w).max().unwrap_or(1);
                let h = rois.iter().map(|r| r.y + r.h).max().unwrap_or(1);
                (w + 8, h + 8)
            });
            Ok(html::Layout {
                rois: rois.clone(),
                from: "from rois.csv, as the estimator laid them out".into(),
                frame: *frame,
                size,
                sigma_f_measured,
            })
        }
        None => {
            notes.push("rois.csv is missing: ROI layout recomputed from the settings".into());
            match size {
                None => Err("no frame size known (no frame 0, mask or background)".to_string()),
                Some((w, h)) => {
                    frame::layout_from_settings(out, &summary, w, h).map(|(rois, from)| {
                        html::Layout {
                            rois,
                            from: format!(
                                "rois.csv is missing: recomputed from the settings, {from}"
                            ),
                            frame: None,
                            size: (w, h),
                            sigma_f_measured,
                        }
                    })
                }
            }
        }
    };
    if let Err(why) = &layout {
        notes.push(format!("no ROI layout: {why}"));
    }
    let has_d = rois_csv
        .as_ref()
        .map(|f| f.rois.iter().filter(|x| x.d_px.is_some()).count() >= 3);
    match has_d {
        None => notes.push("no ROI-pair figure: rois.csv is missing".into()),
        Some(false) => notes.push("no ROI-pair figure: rois.csv lacks dx_px/dy_px".into()),
        Some(true) => {}
    }
    if events.is_none() && phases > 1 {
        notes.push("no alarm detector output (events.csv is missing)".into());
    }
    let page = html::render(&html::Inputs {
        out,
        summary: &summary,
        rotation: &rotation,
        harmonics: harmonics.as_ref(),
        window: window.as_ref(),
        events: events.as_ref(),
        layout: layout.as_ref().map_err(Clone::clone),
        frame0: frame0.as_ref().map_err(Clone::clone),
        rois_csv: has_d,
        reference: opts
            .reference
            .as_deref()
            .zip(reference.as_ref().map(|r| r.len())),
    });
    let path = out.join(REPORT_HTML);
    write_private(&path, page.as_bytes())?;
    Ok(Written { path, notes })
}

/// Writes `bytes` to `path` through a temporary file and a rename (a reader never sees half
/// a page), mode 0600 like every other result file.
fn write_private(path: &Path, bytes: &[u8]) -> Result<(), ReportError> {
    let tmp = path.with_extension("html.tmp");
    let err = |source| ReportError::Write {
        path: path.to_path_buf(),
        source,
    };
    let _ = std::fs::remove_file(&tmp);
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        o.mode(0o600);
    }
    let mut f = o.open(&tmp).map_err(err)?;
    f.write_all(bytes).map_err(err)?;
    drop(f);
    std::fs::rename(&tmp, path).map_err(err)
}
