//! Reading what a run left in its output folder. Each CSV is streamed once into bounded
//! aggregates (see [`crate::stats`]), so a days-long run's files never have to fit in
//! memory. Columns are read by name; columns this report does not use are ignored, so a
//! later release that adds columns still reads. A cell that does not parse is an error
//! naming the file, the record and the column (`csv` says which).

use crate::ReportError;
use crate::stats::{Binned, StrideSample, Welford, unwrap_deg};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Most cycles overlaid in the angle-vs-phase figure.
pub const MAX_TRACES: usize = 48;
/// Most points of the angle-vs-frame figure (phases = 1).
pub const MAX_FRAME_POINTS: usize = 4000;
/// Most bins of a per-cycle figure.
pub const MAX_BINS: usize = 800;
/// Most rows of a per-cycle table (plus the last cycle).
pub const MAX_TABLE_ROWS: usize = 24;
/// Most alarms kept for the table and the markers (all are counted).
pub const MAX_EVENTS: usize = 2000;

fn csv_reader(path: &Path) -> Result<csv::Reader<std::fs::File>, ReportError> {
    let file = std::fs::File::open(path).map_err(|source| ReportError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(csv::ReaderBuilder::new().flexible(false).from_reader(file))
}

/// A CSV error naming the line and, for a cell that does not parse, its column.
fn csv_err(path: &Path, headers: Option<&csv::StringRecord>, e: csv::Error) -> ReportError {
    let reason = match (e.kind(), headers) {
        (csv::ErrorKind::Deserialize { pos, err }, Some(h)) => {
            let line = pos
                .as_ref()
                .map(|p| format!("line {}: ", p.line()))
                .unwrap_or_default();
            match err.field().and_then(|f| h.get(f as usize)) {
                Some(col) => format!("{line}column `{col}`: {}", err.kind()),
                None => format!("{line}{}", err.kind()),
            }
        }
        _ => e.to_string(),
    };
    ReportError::Csv {
        path: path.to_path_buf(),
        reason,
    }
}

/// The header of `rd` (an error names the file).
fn headers(
    path: &Path,
    rd: &mut csv::Reader<std::fs::File>,
) -> Result<csv::StringRecord, ReportError> {
    rd.headers().cloned().map_err(|e| csv_err(path, None, e))
}

/// `Ok(None)` when `path` does not exist (an optional file).
fn optional(path: &Path) -> Option<PathBuf> {
    path.exists().then(|| path.to_path_buf())
}

#[derive(Debug, Deserialize)]
struct RotationIn {
    frame: u64,
    phase: Option<u32>,
    cycle: Option<u64>,
    angle_deg: Option<f64>,
    angle_se_deg: Option<f64>,
    status: String,
}

/// One frame's point in a figure: (angle, its SE), degrees.
pub type AnglePoint = (f64, f64);

/// One cycle's frames: (phase, angle, SE), degrees.
pub type Trace = Vec<(u32, f64, f64)>;

/// A frame of the calibration comparison (Fig. 3-10).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Matched {
    pub frame: u64,
    pub reference_deg: f64,
    pub angle_deg: f64,
    pub se_deg: f64,
}

/// What `rotation.csv` holds, aggregated.
#[derive(Debug)]
pub struct Rotation {
    pub rows: u64,
    pub ok: u64,
    pub by_status: BTreeMap<String, u64>,
    pub phases: u32,
    /// Per phase (phases > 1): the ok frames' angles, and the sum of their SE^2.
    pub per_phase: Vec<(Welford, f64)>,
    /// Whole cycles (phases > 1), every k-th plus the last: (phase, angle, se) per frame.
    pub traces: StrideSample<Trace>,
    /// phases = 1: every k-th ok frame, key = frame.
    pub points: StrideSample<AnglePoint>,
    /// With a reference: the ok frames it lists.
    pub matched: Vec<Matched>,
    /// Reference frames whose row is missing or not ok.
    pub unmatched: Vec<u64>,
}

/// Streams `rotation.csv` (`phases` from the settings; `reference` = frame -> angle).
pub fn read_rotation(
    path: &Path,
    phases: u32,
    reference: Option<&BTreeMap<u64, f64>>,
) -> Result<Rotation, ReportError> {
    let mut rd = csv_reader(path)?;
    let head = headers(path, &mut rd)?;
    let phases = phases.max(1);
    let mut r = Rotation {
        rows: 0,
        ok: 0,
        by_status: BTreeMap::new(),
        phases,
        per_phase: vec![(Welford::default(), 0.0); phases as usize],
        traces: StrideSample::new(MAX_TRACES),
        points: StrideSample::new(MAX_FRAME_POINTS),
        matched: Vec::new(),
        unmatched: Vec::new(),
    };
    let mut current: Option<(u64, Trace)> = None;
    let mut seen_ok = std::collections::BTreeSet::new();
    for row in rd.deserialize::<RotationIn>() {
        let row = row.map_err(|e| csv_err(path, Some(&head), e))?;
        r.rows += 1;
        *r.by_status.entry(row.status.clone()).or_default() += 1;
        let angle = match (row.status.as_str(), row.angle_deg) {
            ("ok", Some(a)) if a.is_finite() => a,
            _ => continue,
        };
        r.ok += 1;
        let se = row.angle_se_deg.unwrap_or(f64::NAN);
        if let Some(refs) = reference
            && let Some(&ref_deg) = refs.get(&row.frame)
        {
            r.matched.push(Matched {
                frame: row.frame,
                reference_deg: ref_deg,
                angle_deg: angle,
                se_deg: se,
            });
            seen_ok.insert(row.frame);
        }
        if phases == 1 {
            r.points.push(row.frame, (angle, se));
            continue;
        }
        let (Some(phase), Some(cycle)) = (row.phase, row.cycle) else {
            continue;
        };
        if let Some(acc) = r.per_phase.get_mut(phase as usize) {
            acc.0.add(angle);
            if se.is_finite() {
                acc.1 += se * se;
            }
        }
        match &mut current {
            Some((c, pts)) if *c == cycle => pts.push((phase, angle, se)),
            _ => {
                if let Some((c, pts)) = current.take() {
                    r.traces.push(c, pts);
                }
                current = Some((cycle, vec![(phase, angle, se)]));
            }
        }
    }
    if let Some((c, pts)) = current.take() {
        r.traces.push(c, pts);
    }
    if let Some(refs) = reference {
        r.unmatched = refs
            .keys()
            .filter(|f| !seen_ok.contains(f))
            .copied()
            .collect();
    }
    Ok(r)
}

#[derive(Debug, Deserialize)]
struct HarmonicIn {
    cycle: u64,
    harmonic: u32,
    pp_deg: Option<f64>,
    pp_se_deg: Option<f64>,
    phase_deg: Option<f64>,
    phase_se_deg: Option<f64>,
    mean_deg: Option<f64>,
    #[serde(default)]
    window_cycles: Option<u32>,
}

/// One row of `harmonics.csv` or `harmonics_window.csv` (NaN = empty cell).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HarmonicRow {
    pub cycle: u64,
    pub pp_deg: f64,
    pub pp_se_deg: f64,
    pub phase_deg: f64,
    pub phase_se_deg: f64,
    pub mean_deg: f64,
    pub window_cycles: Option<u32>,
}

/// One harmonic over the run.
#[derive(Debug)]
pub struct Series {
    /// p-p per cycle (deg) with its SE as the band.
    pub pp: Binned,
    /// Phase per cycle (deg, unwrapped along the run) with its SE.
    pub phase: Binned,
    pub table: StrideSample<HarmonicRow>,
    pub pp_stats: Welford,
    pub pp_se_stats: Welford,
    pub phase_stats: Welford,
    last_phase: f64,
}

impl Series {
    fn new() -> Self {
        Self {
            pp: Binned::new(MAX_BINS),
            phase: Binned::new(MAX_BINS),
            table: StrideSample::new(MAX_TABLE_ROWS),
            pp_stats: Welford::default(),
            pp_se_stats: Welford::default(),
            phase_stats: Welford::default(),
            last_phase: f64::NAN,
        }
    }

    pub fn last(&self) -> Option<&HarmonicRow> {
        self.table.last().map(|(_, r)| r)
    }
}

/// `harmonics.csv` or `harmonics_window.csv`, by harmonic.
#[derive(Debug)]
pub struct Harmonics {
    pub rows: u64,
    pub series: BTreeMap<u32, Series>,
}

/// Streams a harmonics file; `Ok(None)` if it does not exist.
pub fn read_harmonics(path: &Path) -> Result<Option<Harmonics>, ReportError> {
    let Some(path) = optional(path) else {
        return Ok(None);
    };
    let mut rd = csv_reader(&path)?;
    let head = headers(&path, &mut rd)?;
    let mut h = Harmonics {
        rows: 0,
        series: BTreeMap::new(),
    };
    let nan = |x: Option<f64>| x.filter(|v| v.is_finite()).unwrap_or(f64::NAN);
    for row in rd.deserialize::<HarmonicIn>() {
        let row = row.map_err(|e| csv_err(&path, Some(&head), e))?;
        h.rows += 1;
        let s = h.series.entry(row.harmonic).or_insert_with(Series::new);
        let phase = unwrap_deg(s.last_phase, nan(row.phase_deg));
        if phase.is_finite() {
            s.last_phase = phase;
        }
        let r = HarmonicRow {
            cycle: row.cycle,
            pp_deg: nan(row.pp_deg),
            pp_se_deg: nan(row.pp_se_deg),
            phase_deg: nan(row.phase_deg),
            phase_se_deg: nan(row.phase_se_deg),
            mean_deg: nan(row.mean_deg),
            window_cycles: row.window_cycles,
        };
        s.pp.push(r.cycle, r.pp_deg, r.pp_se_deg);
        s.phase.push(r.cycle, phase, r.phase_se_deg);
        for (acc, v) in [
            (&mut s.pp_stats, r.pp_deg),
            (&mut s.pp_se_stats, r.pp_se_deg),
            (&mut s.phase_stats, phase),
        ] {
            if v.is_finite() {
                acc.add(v);
            }
        }
        s.table.push(r.cycle, r);
    }
    Ok(Some(h))
}

/// One change alarm (`events.csv`); the cells are shown as written.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Event {
    pub cycle: u64,
    pub quantity: String,
    #[serde(default)]
    pub harmonic: Option<String>,
    #[serde(default)]
    pub direction: Option<String>,
    #[serde(default)]
    pub size: Option<String>,
    #[serde(default)]
    pub z: Option<String>,
    #[serde(default)]
    pub baseline: Option<String>,
}

impl Event {
    /// Harmonic 1 unless the file says otherwise.
    pub fn harmonic_number(&self) -> u32 {
        self.harmonic
            .as_deref()
            .and_then(|h| h.trim().parse().ok())
            .unwrap_or(1)
    }
}

/// The alarms of `events.csv` (the first [`MAX_EVENTS`]) and how many there are in all;
/// `Ok(None)` if the file does not exist (no alarm detector ran).
pub fn read_events(path: &Path) -> Result<Option<(Vec<Event>, u64)>, ReportError> {
    let Some(path) = optional(path) else {
        return Ok(None);
    };
    let mut rd = csv_reader(&path)?;
    let head = headers(&path, &mut rd)?;
    let (mut v, mut n) = (Vec::new(), 0u64);
    for e in rd.deserialize::<Event>() {
        let e = e.map_err(|e| csv_err(&path, Some(&head), e))?;
        n += 1;
        if v.len() < MAX_EVENTS {
            v.push(e);
        }
    }
    Ok(Some((v, n)))
}

#[derive(Debug, Deserialize)]
struct RoiIn {
    #[serde(default)]
    roi: Option<usize>,
    x: usize,
    y: usize,
    w: usize,
    h: usize,
    #[serde(default)]
    sigma_f: Option<f64>,
    #[serde(default)]
    residual_px: Option<f64>,
    #[serde(default)]
    dx_px: Option<f64>,
    #[serde(default)]
    dy_px: Option<f64>,
    #[serde(default)]
    used: Option<String>,
    #[serde(default)]
    frame: Option<u64>,
}

/// One ROI as the report draws it.
#[derive(Debug, Clone, PartialEq)]
pub struct RoiInfo {
    pub index: usize,
    pub x: usize,
    pub y: usize,
    pub w: usize,
    pub h: usize,
    /// Fixed-pattern noise, relative to the background's mean brightness; None = not measured.
    pub sigma_f: Option<f64>,
    pub residual_px: Option<f64>,
    /// The ROI centre's translation in the frame of the ROI state, px.
    pub d_px: Option<[f64; 2]>,
    pub used: Option<bool>,
}

impl RoiInfo {
    pub fn centre(&self) -> [f64; 2] {
        [
            self.x as f64 + (self.w as f64 - 1.0) / 2.0,
            self.y as f64 + (self.h as f64 - 1.0) / 2.0,
        ]
    }
}

fn parse_bool(s: &str) -> Option<bool> {
    match s.trim().to_ascii_lowercase().as_str() {
        "1" | "true" | "yes" => Some(true),
        "0" | "false" | "no" => Some(false),
        _ => None,
    }
}

/// What `rois.csv` holds.
#[derive(Debug, Clone, PartialEq)]
pub struct RoisFile {
    pub rois: Vec<RoiInfo>,
    /// The frame the translations are from, when the file has a `frame` column.
    pub frame: Option<u64>,
}

/// `rois.csv`; `Ok(None)` if the file does not exist.
pub fn read_rois(path: &Path) -> Result<Option<RoisFile>, ReportError> {
    let Some(path) = optional(path) else {
        return Ok(None);
    };
    let mut rd = csv_reader(&path)?;
    let head = headers(&path, &mut rd)?;
    let mut v = Vec::new();
    let mut frame = None;
    for (i, r) in rd.deserialize::<RoiIn>().enumerate() {
        let r = r.map_err(|e| csv_err(&path, Some(&head), e))?;
        let used = match r.used.as_deref() {
            None | Some("") => None,
            Some(s) => Some(parse_bool(s).ok_or_else(|| ReportError::Csv {
                path: path.clone(),
                reason: format!(
                    "ROI row {}: `used` is {s:?}, expected 0/1 or true/false",
                    i + 1
                ),
            })?),
        };
        let fin = |x: Option<f64>| x.filter(|v| v.is_finite());
        frame = frame.or(r.frame);
        v.push(RoiInfo {
            index: r.roi.unwrap_or(i),
            x: r.x,
            y: r.y,
            w: r.w,
            h: r.h,
            sigma_f: fin(r.sigma_f),
            residual_px: fin(r.residual_px),
            d_px: match (fin(r.dx_px), fin(r.dy_px)) {
                (Some(a), Some(b)) => Some([a, b]),
                _ => None,
            },
            used,
        });
    }
    Ok(Some(RoisFile { rois: v, frame }))
}

/// A reference CSV: `frame` and `angle_deg` columns found by name (so the synth's
/// `truth.csv` works as well as a two-column file). Frames listed twice are an error.
pub fn read_reference(path: &Path) -> Result<BTreeMap<u64, f64>, ReportError> {
    let err = |reason: String| ReportError::Reference {
        path: path.to_path_buf(),
        reason,
    };
    let file = std::fs::File::open(path).map_err(|e| err(e.to_string()))?;
    let mut rd = csv::ReaderBuilder::new().flexible(false).from_reader(file);
    let headers = rd.headers().map_err(|e| err(e.to_string()))?.clone();
    let col = |name: &str| {
        headers
            .iter()
            .position(|h| h.trim() == name)
            .ok_or_else(|| {
                err(format!(
                    "no column `{name}` (columns: {}); expected `frame,angle_deg`",
                    headers.iter().collect::<Vec<_>>().join(",")
                ))
            })
    };
    let (fc, ac) = (col("frame")?, col("angle_deg")?);
    let mut map = BTreeMap::new();
    for (i, rec) in rd.records().enumerate() {
        let rec = rec.map_err(|e| err(e.to_string()))?;
        let line = i + 2;
        let cell = |c: usize| rec.get(c).unwrap_or("").trim();
        let frame: u64 = cell(fc).parse().map_err(|_| {
            err(format!(
                "line {line}: frame {:?} is not a frame number",
                cell(fc)
            ))
        })?;
        let angle: f64 = cell(ac)
            .parse()
            .ok()
            .filter(|a: &f64| a.is_finite())
            .ok_or_else(|| {
                err(format!(
                    "line {line}: angle_deg {:?} is not a number",
                    cell(ac)
                ))
            })?;
        if map.insert(frame, angle).is_some() {
            return Err(err(format!("line {line}: frame {frame} is listed twice")));
        }
    }
    if map.is_empty() {
        return Err(err("holds no rows".into()));
    }
    Ok(map)
}

/// `summary.json`, kept as JSON: the report shows every setting and count it finds, and
/// reads the few it needs by name, so summaries of other versions still render.
#[derive(Debug, Clone)]
pub struct Summary {
    pub json: serde_json::Value,
}

impl Summary {
    pub fn read(path: &Path) -> Result<Self, ReportError> {
        let text = std::fs::read_to_string(path).map_err(|source| ReportError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let json: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| ReportError::Summary {
                path: path.to_path_buf(),
                reason: e.to_string(),
            })?;
        if !json.get("settings").is_some_and(|s| s.is_object()) {
            return Err(ReportError::Summary {
                path: path.to_path_buf(),
                reason: "no `settings` object".into(),
            });
        }
        Ok(Self { json })
    }

    pub fn setting(&self, key: &str) -> Option<&serde_json::Value> {
        self.json
            .get("settings")
            .and_then(|s| s.get(key))
            .filter(|v| !v.is_null())
    }

    pub fn setting_path(&self, key: &str) -> Option<PathBuf> {
        self.setting(key)
            .and_then(|v| v.as_str())
            .map(PathBuf::from)
    }

    pub fn setting_u32(&self, key: &str) -> Option<u32> {
        self.setting(key)
            .and_then(|v| v.as_u64())
            .and_then(|v| u32::try_from(v).ok())
    }

    pub fn get(&self, key: &str) -> Option<&serde_json::Value> {
        self.json.get(key).filter(|v| !v.is_null())
    }

    pub fn count(&self, key: &str) -> Option<u64> {
        self.json
            .get("counts")
            .and_then(|c| c.get(key))
            .and_then(|v| v.as_u64())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn reference_columns_are_found_by_name() {
        let d = tempfile::tempdir().unwrap();
        let truth = write(
            d.path(),
            "truth.csv",
            "frame,phase,cycle,angle_deg,tx_px,ty_px\n0,0,0,0.0,0,0\n1,0,1,-0.5,0.1,0\n",
        );
        let m = read_reference(&truth).unwrap();
        assert_eq!(m.len(), 2);
        assert_eq!(m[&1], -0.5);
        let bad = write(d.path(), "bad.csv", "frame,angle\n0,1\n");
        let e = read_reference(&bad).unwrap_err().to_string();
        assert!(e.contains("bad.csv") && e.contains("angle_deg"), "{e}");
        let twice = write(d.path(), "twice.csv", "frame,angle_deg\n0,1\n0,2\n");
        let e = read_reference(&twice).unwrap_err().to_string();
        assert!(e.contains("listed twice") && e.contains("line 3"), "{e}");
        let text = write(d.path(), "text.csv", "frame,angle_deg\n0,abc\n");
        let e = read_reference(&text).unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("abc"), "{e}");
    }

    #[test]
    fn rotation_rows_are_aggregated_per_phase_and_matched() {
        let d = tempfile::tempdir().unwrap();
        let mut text =
            String::from("frame,phase,cycle,angle_deg,angle_se_deg,tx_px,status,reason\n");
        for f in 0..12u64 {
            let (p, c) = (f % 4, f / 4);
            if f == 5 {
                text += &format!("{f},{p},{c},,,,bad_frame,\"unreadable, truncated\"\n");
            } else {
                text += &format!("{f},{p},{c},{}.5,0.01,0,ok,\n", p);
            }
        }
        let p = write(d.path(), "rotation.csv", &text);
        let refs: BTreeMap<u64, f64> = [(1, 1.0), (5, 1.0), (99, 0.0)].into_iter().collect();
        let r = read_rotation(&p, 4, Some(&refs)).unwrap();
        assert_eq!((r.rows, r.ok), (12, 11));
        assert_eq!(r.by_status["bad_frame"], 1);
        assert_eq!(r.per_phase[1].0.n, 2); // frame 5 (phase 1) was bad
        assert_eq!(r.per_phase[2].0.mean, 2.5);
        assert_eq!(r.traces.items().len(), 3);
        assert_eq!(r.matched.len(), 1);
        assert_eq!(r.unmatched, vec![5, 99]);
        // a cell that does not parse names the file
        let bad = write(
            d.path(),
            "r2.csv",
            "frame,phase,cycle,angle_deg,angle_se_deg,status\nx,0,0,0,0,ok\n",
        );
        let e = read_rotation(&bad, 4, None).unwrap_err().to_string();
        assert!(e.contains("r2.csv"), "{e}");
        // a missing column too
        let bad = write(d.path(), "r3.csv", "frame,phase\n0,0\n");
        let e = read_rotation(&bad, 4, None).unwrap_err().to_string();
        assert!(e.contains("r3.csv") && e.contains("status"), "{e}");
    }

    #[test]
    fn harmonics_phase_is_unwrapped_along_the_run() {
        let d = tempfile::tempdir().unwrap();
        let p = write(
            d.path(),
            "h.csv",
            "cycle,harmonic,pp_deg,pp_se_deg,phase_deg,phase_se_deg,mean_deg\n\
             0,1,0.4,0.001,179.0,0.1,0\n1,1,0.4,0.001,-179.0,0.1,0\n2,1,0.41,0.001,-178.0,0.1,0\n\
             0,2,0.01,0.001,,,0\n",
        );
        let h = read_harmonics(&p).unwrap().unwrap();
        assert_eq!(h.rows, 4);
        let s = &h.series[&1];
        let ph: Vec<f64> = s.phase.bins().iter().map(|b| b.mean()).collect();
        assert_eq!(ph, vec![179.0, 181.0, 182.0]);
        assert_eq!(s.last().unwrap().cycle, 2);
        assert_eq!(h.series[&2].phase.bins().len(), 0); // empty phase cell: no point
        assert!(
            read_harmonics(&d.path().join("none.csv"))
                .unwrap()
                .is_none()
        );
    }

    #[test]
    fn rois_and_events_read_leniently() {
        let d = tempfile::tempdir().unwrap();
        let p = write(
            d.path(),
            "rois.csv",
            "roi,x,y,w,h,sigma_f,residual_px,dx_px,dy_px,used\n0,10,10,32,32,0.02,0.001,0.5,-0.25,1\n1,50,10,32,32,0.03,,,,0\n",
        );
        let RoisFile { rois: r, frame } = read_rois(&p).unwrap().unwrap();
        assert_eq!(frame, None);
        assert_eq!(r[0].d_px, Some([0.5, -0.25]));
        assert_eq!(r[0].used, Some(true));
        assert_eq!(r[1].d_px, None);
        assert_eq!(r[1].used, Some(false));
        assert_eq!(r[1].centre(), [65.5, 25.5]);
        let bad = write(d.path(), "rois2.csv", "roi,x,y,w,h,used\n0,1,1,4,4,maybe\n");
        let e = read_rois(&bad).unwrap_err().to_string();
        assert!(e.contains("rois2.csv") && e.contains("maybe"), "{e}");
        let ev = write(
            d.path(),
            "events.csv",
            "cycle,quantity,harmonic,direction,size,z,baseline\n180,pp,1,down,-0.03,-9.1,0.43\n",
        );
        let (v, n) = read_events(&ev).unwrap().unwrap();
        assert_eq!(n, 1);
        assert_eq!(v[0].cycle, 180);
        assert_eq!(v[0].harmonic_number(), 1);
        assert!(
            read_events(&d.path().join("events.csv.none"))
                .unwrap()
                .is_none()
        );
    }
}
