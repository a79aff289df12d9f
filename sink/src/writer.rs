//! The result writer: `rotation.csv`, `harmonics.csv`, `harmonics_window.csv`,
//! `events.csv` (change alarms), `rois.csv` (the latest ROI state), `summary.json` and the
//! SVG plots of one run. No IPC in here; the tests drive it directly.
//!
//! Alarms: every cycle's harmonics go through the change detector ([`crate::alarms`]); each
//! alarm becomes a row of `events.csv` and an entry of the summary's `alarms`, and
//! [`ResultWriter::write_harmonics`] hands it back so that the caller can act on it (the
//! process runs `--on-alarm`).
//!
//! Durability policy: every CSV row is written as one record and flushed at once, so a
//! crash (even SIGKILL) loses nothing that was handed to the writer and never leaves a
//! half-written row. `summary.json` is replaced atomically (write `summary.json.tmp`, then
//! rename) every [`SUMMARY_EVERY_CYCLES`] cycles or [`SUMMARY_EVERY`], so a crashed run still
//! leaves a valid summary with end state `running`. `rois.csv` is a snapshot, not a log: it
//! holds its header from the start and is replaced the same way (tmp file, rename) with each
//! summary after a new ROI state arrived, and at the end.
//!
//! Files are created with mode 0600 (read-write for the owner only; the umask can only take
//! bits away): results are the owner's. A folder that `create` makes gets mode 0700. The SVG
//! plots, which plotters creates with the umask's mode, are set to 0600 once drawn. An
//! existing folder, and a CSV overwritten with `force`, keep their mode.
//!
//! Cells: a NaN or infinite value is written as an empty cell. A frame whose status is not
//! `ok` keeps its row; its measurement cells (angles, translations, rms) are empty whatever
//! the estimator sent, while the diagnostic counters (`rois_used`, `rois_rejected`,
//! `iterations`, `compute_us`) are kept because they help explain why it failed.

use crate::alarms::{Alarm, Detector, Settings};
use crate::plot::{self, PlotData};
use crate::rows::{self, EventRow, HarmonicRow, RoiRow, RotationRow, WindowRow};
use serde::{Deserialize, Serialize};
use shared::Config;
use shared::wire::{
    EstimateMsg, HarmonicsMsg, MAX_ROI_STATE, RoiState, RoiStateMsg, Status, harmonics_kind, text,
};
use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// Columns of `rotation.csv`, in order. The file's header is made from the fields of
/// `rows::RotationRow`; a unit test keeps this list equal to it.
pub const ROTATION_HEADER: [&str; 21] = [
    "frame",
    "phase",
    "cycle",
    "angle_deg",
    "angle_se_deg",
    "tx_px",
    "ty_px",
    "rms_px",
    "status",
    "rois_used",
    "rois_rejected",
    "iterations",
    "angle_lsq_deg",
    "angle_wlsq_deg",
    "angle_pairs_deg",
    "angle_pairs_se_deg",
    "angle_pairs_w_deg",
    "angle_pairs_w_se_deg",
    "compute_us",
    "reason",
    "latency_ms",
];

/// Columns of `harmonics.csv`, in order (the fields of `rows::HarmonicRow`, checked by a unit
/// test).
pub const HARMONICS_HEADER: [&str; 7] = [
    "cycle",
    "harmonic",
    "pp_deg",
    "pp_se_deg",
    "phase_deg",
    "phase_se_deg",
    "mean_deg",
];

/// Columns of `harmonics_window.csv`: those of `harmonics.csv` plus `window_cycles`
/// (`cycle` is the last cycle in the window); the fields of `rows::WindowRow`, checked by a unit
/// test.
pub const WINDOW_HEADER: [&str; 8] = [
    "cycle",
    "harmonic",
    "pp_deg",
    "pp_se_deg",
    "phase_deg",
    "phase_se_deg",
    "mean_deg",
    "window_cycles",
];

/// Columns of `events.csv` (the fields of `rows::EventRow`, checked by a unit test).
pub const EVENTS_HEADER: [&str; 7] = [
    "cycle",
    "quantity",
    "harmonic",
    "direction",
    "size",
    "z",
    "baseline",
];

/// Columns of `rois.csv` (the fields of `rows::RoiRow`, checked by a unit test).
pub const ROIS_HEADER: [&str; 10] = [
    "roi",
    "x",
    "y",
    "w",
    "h",
    "sigma_f",
    "residual_px",
    "dx_px",
    "dy_px",
    "used",
];

pub const ROTATION_CSV: &str = "rotation.csv";
pub const HARMONICS_CSV: &str = "harmonics.csv";
pub const WINDOW_CSV: &str = "harmonics_window.csv";
pub const EVENTS_CSV: &str = "events.csv";
pub const ROIS_CSV: &str = "rois.csv";
pub const SUMMARY_JSON: &str = "summary.json";
pub const ANGLE_SVG: &str = "angle_vs_phase.svg";
pub const PP_SVG: &str = "pp_per_cycle.svg";

/// Files whose presence means "this folder already holds results".
const RESULT_FILES: [&str; 6] = [
    ROTATION_CSV,
    HARMONICS_CSV,
    WINDOW_CSV,
    EVENTS_CSV,
    ROIS_CSV,
    SUMMARY_JSON,
];

/// Whether `out_dir`'s results are those of a run that wrote no frame's row (its
/// `rotation.csv` holds this writer's header and nothing else: a setup that failed, such
/// as a mask of the wrong size), which a new run may replace without `--force`: there is
/// nothing in them to lose but the failure's message, and refusing made the corrected
/// command fail too. Any other content is protected.
fn measured_nothing(out_dir: &Path) -> bool {
    let Ok(text) = std::fs::read_to_string(out_dir.join(ROTATION_CSV)) else {
        return false;
    };
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    lines
        .next()
        .is_some_and(|h| h.trim_end() == ROTATION_HEADER.join(","))
        && lines.next().is_none()
}

/// The summary is rewritten after this many completed cycles...
pub const SUMMARY_EVERY_CYCLES: u64 = 10;
/// ...or when this much time has passed since the last rewrite (checked on each message).
pub const SUMMARY_EVERY: Duration = Duration::from_secs(2);

/// At most this many non-ok frames are listed one by one in `summary.json` (all are counted
/// and all keep their row in `rotation.csv`); bounds the summary of a long soak run.
pub const MAX_SKIPPED_LISTED: usize = 100_000;

/// Errors of the writer. Setup errors (folder, files) name the path; I/O errors while
/// running name the file. Plot failures are not errors: they are logged and reported in
/// [`WriterReport::plot_errors`] so they can never cost the CSVs.
#[derive(Debug, thiserror::Error)]
pub enum WriterError {
    /// The folder already holds results and `force` was not given.
    #[error(
        "output folder {dir} already holds results ({file}); choose another --out or pass --force to overwrite"
    )]
    ResultsExist { dir: PathBuf, file: String },
    /// The output path exists but is not a folder.
    #[error("output path {0} exists and is not a folder")]
    NotADirectory(PathBuf),
    /// Creating the folder or a file failed.
    #[error("cannot create {path}: {source}")]
    Create {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Writing a CSV row failed (disk full, ...).
    #[error("cannot write {path}: {source}")]
    Csv { path: PathBuf, source: csv::Error },
    /// Writing or renaming `summary.json` failed.
    #[error("cannot write {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Identity of the run, written into `summary.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunMeta {
    pub pipeline: String,
    pub run_id: u64,
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EndState {
    /// Still running (periodic summaries; what a crashed run leaves behind).
    Running,
    /// END_OF_STREAM received.
    Complete,
    /// SIGINT/SIGTERM or the caller's shutdown flag.
    Interrupted,
    /// A peer process died or vanished; holds its name.
    PeerDied(String),
    /// The stream ended early because an upstream process failed; holds the reason the
    /// estimator sent with its end of stream (e.g. "mv-producer died (no end of stream)").
    Failed(String),
}

impl std::fmt::Display for EndState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Running => f.write_str("running"),
            Self::Complete => f.write_str("complete"),
            Self::Interrupted => f.write_str("interrupted"),
            Self::PeerDied(name) => write!(f, "peer_died: {name}"),
            Self::Failed(reason) => write!(f, "failed: {reason}"),
        }
    }
}

/// One non-ok frame as listed in `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Skipped {
    pub frame: u64,
    pub status: String,
    pub reason: String,
}

/// Frame and message counts.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Counts {
    /// Rows in `rotation.csv` (received frames plus dropped ones).
    pub frames: u64,
    pub ok: u64,
    /// Rows per status word (`ok`, `bad_frame`, ..., `dropped`).
    pub by_status: BTreeMap<String, u64>,
    /// Rows with status `dropped` (lost before the estimator or between estimator and sink).
    pub dropped: u64,
    /// Of those, the frames the sink itself found missing (sequence gaps it filled in).
    pub dropped_seen_by_sink: u64,
    /// Estimates that arrived with a sequence at or below one already written (not written).
    pub out_of_order: u64,
    /// Messages of another run id or wire-format version (ignored).
    pub ignored_foreign: u64,
    /// Completed cycles (rows groups in `harmonics.csv`).
    pub cycles: u64,
    /// Running-window results received.
    pub window_results: u64,
    /// Non-ok frames beyond [`MAX_SKIPPED_LISTED`] that are counted but not listed.
    pub skipped_not_listed: u64,
}

/// One harmonic of a harmonics result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Harmonic {
    pub harmonic: u32,
    pub pp_deg: Option<f64>,
    pub pp_se_deg: Option<f64>,
    pub phase_deg: Option<f64>,
    pub phase_se_deg: Option<f64>,
}

/// The latest running-window harmonics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WindowHarmonics {
    /// Last cycle in the window.
    pub cycle: u64,
    pub window_cycles: u32,
    pub mean_deg: Option<f64>,
    pub harmonics: Vec<Harmonic>,
}

/// Statistics of the estimator's per-frame compute time.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ComputeStats {
    pub frames: u64,
    pub mean_us: Option<f64>,
    /// Quantiles from a log histogram: within 1 % of the exact value.
    pub p50_us: Option<f64>,
    pub p99_us: Option<f64>,
    pub max_us: Option<f64>,
}

/// Timings of the run as seen by the sink.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Timings {
    /// Unix time the writer was created, seconds.
    pub started_unix_s: f64,
    /// Seconds from writer creation to this summary.
    pub wall_s: f64,
    /// Rows per wall second.
    pub frames_per_s: f64,
    pub compute_us: ComputeStats,
    /// End-to-end latency, capture to row (the rows' `latency_ms`).
    #[serde(default)]
    pub latency_ms: LatencyStats,
}

/// Statistics of the rows' end-to-end latency (`latency_ms`), ms.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencyStats {
    /// Rows with a latency.
    pub frames: u64,
    /// Quantiles from a log histogram: within 1 % of the exact value.
    pub p50: Option<f64>,
    pub p99: Option<f64>,
    pub max: Option<f64>,
}

/// The content of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub tool: String,
    pub version: String,
    pub run: RunMeta,
    pub end_state: String,
    pub settings: Config,
    pub counts: Counts,
    /// Every non-ok frame (up to [`MAX_SKIPPED_LISTED`]) with its status and reason.
    pub skipped: Vec<Skipped>,
    /// Latest running-window harmonics, if any arrived.
    pub window: Option<WindowHarmonics>,
    pub timings: Timings,
    /// Plots that could not be drawn (the CSVs are unaffected).
    pub plot_errors: Vec<String>,
    /// Every change alarm so far, as in `events.csv`.
    #[serde(default)]
    pub alarms: Vec<Alarm>,
    /// The static layer's relative uncertainty of the motion's scale that every `pp_se_deg`
    /// (and frame `angle_se_deg`) includes, from the latest harmonics; None before any.
    #[serde(default)]
    pub static_layer_scale_se: Option<f64>,
    /// Set when the first frames' angles repeat every `repeats_every` frames rather than
    /// every `--phases` ([`crate::period`]): the harmonics then group the wrong frames.
    #[serde(default)]
    pub period_check: Option<crate::period::PeriodMismatch>,
}

/// What [`ResultWriter::finish`] hands back.
#[derive(Debug, Clone)]
pub struct WriterReport {
    pub out_dir: PathBuf,
    pub end_state: EndState,
    pub counts: Counts,
    pub plot_errors: Vec<String>,
}

/// Log histogram of compute times: 1 % wide buckets, so quantiles are within 1 % and the
/// memory does not grow with the run length.
#[derive(Debug, Default)]
struct LogHistogram {
    buckets: BTreeMap<i32, u64>,
    n: u64,
    sum: f64,
    max: f64,
}

impl LogHistogram {
    const STEP: f64 = 0.01; // ln(1.01) is close enough to 1 %

    fn add(&mut self, x: f64) {
        if !x.is_finite() || x < 0.0 {
            return;
        }
        let key = if x <= 0.0 {
            i32::MIN
        } else {
            (x.ln() / Self::STEP).floor() as i32
        };
        *self.buckets.entry(key).or_default() += 1;
        self.n += 1;
        self.sum += x;
        self.max = self.max.max(x);
    }

    fn quantile(&self, q: f64) -> Option<f64> {
        if self.n == 0 {
            return None;
        }
        let rank = ((q * self.n as f64).ceil() as u64).clamp(1, self.n);
        let mut seen = 0;
        for (&k, &c) in &self.buckets {
            seen += c;
            if seen >= rank {
                if k == i32::MIN {
                    return Some(0.0);
                }
                let mid = ((k as f64 + 0.5) * Self::STEP).exp();
                return Some(mid.min(self.max));
            }
        }
        Some(self.max)
    }

    fn stats(&self) -> ComputeStats {
        ComputeStats {
            frames: self.n,
            mean_us: (self.n > 0).then(|| self.sum / self.n as f64),
            p50_us: self.quantile(0.5),
            p99_us: self.quantile(0.99),
            max_us: (self.n > 0).then_some(self.max),
        }
    }
}

/// Writes the results of one run into one folder. See the module docs for the policies.
pub struct ResultWriter {
    dir: PathBuf,
    cfg: Config,
    meta: RunMeta,
    rotation: csv::Writer<File>,
    harmonics: csv::Writer<File>,
    window_csv: csv::Writer<File>,
    events: csv::Writer<File>,
    /// The change detector, fed every cycle's harmonics.
    detector: Detector,
    alarms: Vec<Alarm>,
    /// The latest ROI state: its frame and ROIs; `rois_dirty` until written to `rois.csv`.
    rois: Option<(u64, Vec<RoiState>)>,
    rois_dirty: bool,
    /// Next expected frame sequence (rows are keyed by sequence, gaps are filled).
    next_seq: u64,
    /// Last written real frame: (sequence, phase, cycle), to place the frames of a gap.
    last_frame: Option<(u64, u32, u64)>,
    counts: Counts,
    skipped: Vec<Skipped>,
    window: Option<WindowHarmonics>,
    /// See [`Summary::static_layer_scale_se`].
    scale_se: Option<f64>,
    /// Whether the angles repeat every `phases` frames ([`crate::period`]).
    period: crate::period::PeriodCheck,
    compute: LogHistogram,
    /// `latency_ms` of the rows, ms.
    latency: LogHistogram,
    plot: PlotData,
    started: Instant,
    started_unix_s: f64,
    last_summary: Instant,
    cycles_at_last_summary: u64,
    finished: bool,
}

fn open_new(path: &Path) -> Result<File, WriterError> {
    let mut o = OpenOptions::new();
    o.write(true).create(true).truncate(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        o.mode(0o600); // results are the owner's: readable and writable by the owner only
    }
    o.open(path).map_err(|source| WriterError::Create {
        path: path.to_path_buf(),
        source,
    })
}

/// Opens `dir/name` for rows of type `T` and writes its header (made from `T`'s fields).
/// Rows are written with `serialize`; `has_headers(false)` because the header is already
/// there, even for a file that never gets a row.
fn csv_file<T: Serialize + Default>(
    dir: &Path,
    name: &str,
) -> Result<csv::Writer<File>, WriterError> {
    let path = dir.join(name);
    let mut w = csv::WriterBuilder::new()
        .has_headers(false)
        .from_writer(open_new(&path)?);
    rows::header::<T>()
        .and_then(|h| w.write_record(&h))
        .and_then(|_| w.flush().map_err(csv::Error::from))
        .map_err(|source| WriterError::Csv { path, source })?;
    Ok(w)
}

/// The warning of a phase count the angles do not repeat with.
fn warn_period(v: &crate::period::PeriodMismatch) {
    tracing::warn!(
        "the angles repeat every {} frames, not every {} (--phases): the harmonics group the \
         wrong frames into cycles; check the strobe's phase count (their differences {} frames \
         apart are {:.0}x those {} apart)",
        v.repeats_every,
        v.phases,
        v.phases,
        v.ratio,
        v.repeats_every
    );
}

fn opt(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

impl ResultWriter {
    /// Creates (or checks) `out_dir`, refuses one that already holds results unless
    /// `cfg.force`, writes the CSV headers and a first `summary.json` (end state `running`).
    pub fn create(out_dir: &Path, cfg: &Config, meta: RunMeta) -> Result<Self, WriterError> {
        let dir = out_dir.to_path_buf();
        Self::check_out_dir(&dir, cfg.force)?;
        if dir.exists() {
            if cfg.force {
                // Stale plots of the old run must not sit next to the new CSVs.
                for f in [ANGLE_SVG, PP_SVG, "summary.json.tmp", "rois.csv.tmp"] {
                    let _ = std::fs::remove_file(dir.join(f));
                }
            }
        } else {
            let mut b = std::fs::DirBuilder::new();
            b.recursive(true);
            #[cfg(unix)]
            {
                use std::os::unix::fs::DirBuilderExt;
                b.mode(0o700);
            }
            b.create(&dir).map_err(|source| WriterError::Create {
                path: dir.clone(),
                source,
            })?;
        }

        let rotation = csv_file::<RotationRow<'static>>(&dir, ROTATION_CSV)?;
        let harmonics = csv_file::<HarmonicRow>(&dir, HARMONICS_CSV)?;
        let window_csv = csv_file::<WindowRow>(&dir, WINDOW_CSV)?;
        let events = csv_file::<EventRow>(&dir, EVENTS_CSV)?;
        // header only until an ROI state arrives
        csv_file::<RoiRow>(&dir, ROIS_CSV)?;

        let now = Instant::now();
        let mut w = Self {
            dir,
            cfg: cfg.clone(),
            meta,
            rotation,
            harmonics,
            window_csv,
            events,
            detector: Detector::new(Settings::new(cfg.baseline_cycles)),
            alarms: Vec::new(),
            rois: None,
            rois_dirty: false,
            next_seq: 0,
            last_frame: None,
            counts: Counts::default(),
            skipped: Vec::new(),
            window: None,
            scale_se: None,
            period: crate::period::PeriodCheck::new(cfg.phases as usize),
            compute: LogHistogram::default(),
            latency: LogHistogram::default(),
            plot: PlotData::new(cfg.phases),
            started: now,
            started_unix_s: SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map(|d| d.as_secs_f64())
                .unwrap_or(0.0),
            last_summary: now,
            cycles_at_last_summary: 0,
            finished: false,
        };
        w.write_summary(&EndState::Running, &[])?;
        Ok(w)
    }

    /// Checks that `out_dir` may receive results: missing, or a folder without results, or
    /// `force`. Changes nothing ([`ResultWriter::create`] calls it too; the process calls it
    /// first so a refusal happens before any IPC).
    pub fn check_out_dir(out_dir: &Path, force: bool) -> Result<(), WriterError> {
        if !out_dir.exists() {
            return Ok(());
        }
        if !out_dir.is_dir() {
            return Err(WriterError::NotADirectory(out_dir.to_path_buf()));
        }
        if !force
            && !measured_nothing(out_dir)
            && let Some(f) = RESULT_FILES.iter().find(|f| out_dir.join(f).exists())
        {
            return Err(WriterError::ResultsExist {
                dir: out_dir.to_path_buf(),
                file: f.to_string(),
            });
        }
        Ok(())
    }

    /// The output folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Counts so far.
    pub fn counts(&self) -> &Counts {
        &self.counts
    }

    /// The sequence the next frame should have.
    pub fn next_sequence(&self) -> u64 {
        self.next_seq
    }

    /// Counts a message of another run or wire version that was ignored.
    pub fn note_ignored(&mut self) {
        self.counts.ignored_foreign += 1;
    }

    fn rot_err(&self, source: csv::Error) -> WriterError {
        WriterError::Csv {
            path: self.dir.join(ROTATION_CSV),
            source,
        }
    }

    fn write_rotation_row(&mut self, row: &RotationRow<'_>) -> Result<(), WriterError> {
        let r = self
            .rotation
            .serialize(row)
            .and_then(|_| self.rotation.flush().map_err(csv::Error::from));
        r.map_err(|e| self.rot_err(e))
    }

    fn count_row(&mut self, frame: u64, status: Status, reason: &str) {
        self.counts.frames += 1;
        *self
            .counts
            .by_status
            .entry(status.as_str().to_string())
            .or_default() += 1;
        match status {
            Status::Ok => self.counts.ok += 1,
            s => {
                if s == Status::Dropped {
                    self.counts.dropped += 1;
                }
                if self.skipped.len() < MAX_SKIPPED_LISTED {
                    self.skipped.push(Skipped {
                        frame,
                        status: s.as_str().to_string(),
                        reason: reason.to_string(),
                    });
                } else {
                    self.counts.skipped_not_listed += 1;
                }
            }
        }
    }

    /// Writes `dropped` rows for sequences `self.next_seq..upto`. `anchor` = (sequence,
    /// phase, cycle) of a real frame used to place the missing ones on the phase grid.
    /// The last `at_source` of them the source itself lost (see
    /// [`EstimateMsg::lost_at_source`]).
    fn fill_gap(
        &mut self,
        upto: u64,
        anchor: Option<(u64, u32, u64)>,
        at_source: u64,
    ) -> Result<(), WriterError> {
        let phases = self.cfg.phases.max(1) as u64;
        while self.next_seq < upto {
            let seq = self.next_seq;
            let phase_cycle = anchor.or(self.last_frame).and_then(|(s, p, c)| {
                let g = (c * phases + p as u64) as i128 + seq as i128 - s as i128;
                (g >= 0).then(|| {
                    let g = g as u64;
                    (g % phases, g / phases)
                })
            });
            let reason = if seq + at_source >= upto {
                format!(
                    "lost at the source (frame {seq}: a camera's sequence gap, or a file \
                     missing from the recording's numbering)"
                )
            } else {
                format!("lost in transport (sequence gap at frame {seq})")
            };
            self.write_rotation_row(&RotationRow::dropped(seq, phase_cycle, &reason))?;
            self.count_row(seq, Status::Dropped, &reason);
            self.counts.dropped_seen_by_sink += 1;
            self.next_seq += 1;
        }
        Ok(())
    }

    /// Writes the row of one frame estimate (kind FRAME), after `dropped` rows for any
    /// sequence gap before it. An estimate whose sequence was already written is counted
    /// in `out_of_order` and not written.
    pub fn write_estimate(&mut self, m: &EstimateMsg) -> Result<(), WriterError> {
        if m.sequence < self.next_seq {
            tracing::warn!(
                frame = m.sequence,
                expected = self.next_seq,
                "estimate out of order or repeated; not written"
            );
            self.counts.out_of_order += 1;
            return Ok(());
        }
        let anchor = Some((m.sequence, m.phase, m.cycle));
        self.fill_gap(m.sequence, anchor, m.lost_at_source)?;

        let status = Status::from_code(m.status);
        let ok = status == Status::Ok;
        let mut reason = text(&m.text);
        if reason.is_empty() && status == Status::Dropped {
            reason = "lost before the estimator".into();
        }
        // from the frame's capture to this row, on the same (wall) clock as the producer's
        let latency_ms = (m.capture_ns > 0 && status != Status::Dropped)
            .then(|| (shared::wire::now_ns() as f64 - m.capture_ns as f64) / 1e6);
        self.write_rotation_row(&RotationRow::estimate(m, status, &reason, latency_ms))?;
        if let Some(l) = latency_ms {
            self.latency.add(l.max(0.0));
        }
        self.count_row(m.sequence, status, &reason);
        if status != Status::Dropped {
            self.compute.add(m.compute_us);
        }
        if ok {
            self.plot
                .add_frame(m.sequence, m.phase, m.cycle, m.angle_deg, m.angle_se_deg);
        }
        if status != Status::Dropped {
            let angle = if ok { m.angle_deg } else { f64::NAN };
            if let Some(v) = self.period.push(m.sequence, angle) {
                warn_period(&v);
            }
        }
        self.last_frame = Some((m.sequence, m.phase, m.cycle));
        self.next_seq = m.sequence + 1;
        self.maybe_summary()
    }

    /// Handles the END_OF_STREAM estimate: `frames` (its sequence) is the number of frames
    /// the estimator saw; missing trailing frames get `dropped` rows.
    pub fn end_of_stream(&mut self, frames: u64) -> Result<(), WriterError> {
        if let Some(v) = self.period.judge_once() {
            warn_period(&v);
        }
        self.fill_gap(frames, None, 0)
    }

    /// Writes one harmonics result: a CYCLE result into `harmonics.csv` (one row per
    /// harmonic) and through the change detector, a WINDOW result into
    /// `harmonics_window.csv` and the summary's `window`. Returns the alarms this result
    /// raised (already in `events.csv` and the summary).
    pub fn write_harmonics(&mut self, m: &HarmonicsMsg) -> Result<Vec<Alarm>, WriterError> {
        let is_window = m.kind == harmonics_kind::WINDOW;
        self.scale_se = opt(m.scale_se);
        let (w, name) = if is_window {
            (&mut self.window_csv, WINDOW_CSV)
        } else {
            (&mut self.harmonics, HARMONICS_CSV)
        };
        let r: Result<(), csv::Error> = (|| {
            if is_window {
                WindowRow::rows(m).try_for_each(|row| w.serialize(row))?;
            } else {
                HarmonicRow::rows(m).try_for_each(|row| w.serialize(row))?;
            }
            w.flush()?;
            Ok(())
        })();
        r.map_err(|source| WriterError::Csv {
            path: self.dir.join(name),
            source,
        })?;

        if is_window {
            self.counts.window_results += 1;
            let n = rows::harmonic_count(m);
            self.window = Some(WindowHarmonics {
                cycle: m.cycle,
                window_cycles: m.window_cycles,
                mean_deg: opt(m.mean_deg),
                harmonics: (0..n)
                    .map(|k| Harmonic {
                        harmonic: k as u32 + 1,
                        pp_deg: opt(m.pp_deg[k]),
                        pp_se_deg: opt(m.pp_se_deg[k]),
                        phase_deg: opt(m.phase_deg[k]),
                        phase_se_deg: opt(m.phase_se_deg[k]),
                    })
                    .collect(),
            });
            self.maybe_summary()?;
            return Ok(Vec::new());
        }
        self.counts.cycles += 1;
        if m.count > 0 {
            self.plot.add_pp(m.cycle, m.pp_deg[0], m.pp_se_deg[0]);
        }
        let alarms = self.detector.push_msg(m);
        for a in &alarms {
            self.write_event(a)?;
        }
        if alarms.is_empty() {
            self.maybe_summary()?;
        } else {
            // an alarm is news: the summary says so at once
            self.write_summary(&EndState::Running, &[])?;
        }
        Ok(alarms)
    }

    /// Appends an alarm to `events.csv` (flushed), the summary and the plot.
    fn write_event(&mut self, a: &Alarm) -> Result<(), WriterError> {
        tracing::warn!(
            "alarm: cycle {}: {} of harmonic {} stepped {} by {:.6} deg ({:.1} SE) from {:.6} deg",
            a.cycle,
            a.quantity.as_str(),
            a.harmonic,
            a.direction.as_str(),
            a.size,
            a.z,
            a.baseline
        );
        self.events
            .serialize(EventRow::from(a))
            .and_then(|_| self.events.flush().map_err(csv::Error::from))
            .map_err(|source| WriterError::Csv {
                path: self.dir.join(EVENTS_CSV),
                source,
            })?;
        self.plot.add_alarm(a);
        self.alarms.push(a.clone());
        Ok(())
    }

    /// Keeps `m` as the latest ROI state (its first `count` ROIs, at most
    /// [`MAX_ROI_STATE`]); `rois.csv` gets it with the next summary.
    pub fn set_roi_state(&mut self, m: &RoiStateMsg) {
        let n = (m.count as usize).min(MAX_ROI_STATE);
        self.rois = Some((m.sequence, m.rois[..n].to_vec()));
        self.rois_dirty = true;
    }

    /// The alarms so far.
    pub fn alarms(&self) -> &[Alarm] {
        &self.alarms
    }

    /// Replaces `rois.csv` with the latest ROI state (tmp file, then rename).
    fn write_rois(&mut self) -> Result<(), WriterError> {
        let Some((_, rois)) = &self.rois else {
            return Ok(());
        };
        let path = self.dir.join(ROIS_CSV);
        let tmp_name = "rois.csv.tmp";
        let mut w = csv_file::<RoiRow>(&self.dir, tmp_name)?;
        let csv_err = |source| WriterError::Csv {
            path: path.clone(),
            source,
        };
        for (i, r) in rois.iter().enumerate() {
            w.serialize(RoiRow::new(i, r)).map_err(csv_err)?;
        }
        w.flush().map_err(|source| WriterError::Io {
            path: path.clone(),
            source,
        })?;
        drop(w);
        std::fs::rename(self.dir.join(tmp_name), &path).map_err(|source| WriterError::Io {
            path: path.clone(),
            source,
        })?;
        self.rois_dirty = false;
        Ok(())
    }

    fn maybe_summary(&mut self) -> Result<(), WriterError> {
        if self.counts.cycles >= self.cycles_at_last_summary + SUMMARY_EVERY_CYCLES
            || self.last_summary.elapsed() >= SUMMARY_EVERY
        {
            self.write_summary(&EndState::Running, &[])?;
        }
        Ok(())
    }

    /// The summary as it would be written now.
    pub fn summary(&self, end: &EndState, plot_errors: &[String]) -> Summary {
        let wall_s = self.started.elapsed().as_secs_f64();
        Summary {
            tool: "microvision mv-sink".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            run: self.meta.clone(),
            end_state: end.to_string(),
            settings: self.cfg.clone(),
            counts: self.counts.clone(),
            skipped: self.skipped.clone(),
            window: self.window.clone(),
            static_layer_scale_se: self.scale_se,
            period_check: self.period.mismatch(),
            timings: Timings {
                started_unix_s: self.started_unix_s,
                wall_s,
                frames_per_s: if wall_s > 0.0 {
                    self.counts.frames as f64 / wall_s
                } else {
                    0.0
                },
                compute_us: self.compute.stats(),
                latency_ms: LatencyStats {
                    frames: self.latency.n,
                    p50: self.latency.quantile(0.5),
                    p99: self.latency.quantile(0.99),
                    max: (self.latency.n > 0).then_some(self.latency.max),
                },
            },
            plot_errors: plot_errors.to_vec(),
            alarms: self.alarms.clone(),
        }
    }

    /// Writes `summary.json` atomically (tmp file + rename), and `rois.csv` if a new ROI
    /// state came since it was last written.
    pub fn write_summary(
        &mut self,
        end: &EndState,
        plot_errors: &[String],
    ) -> Result<(), WriterError> {
        if self.rois_dirty {
            self.write_rois()?;
        }
        let s = self.summary(end, plot_errors);
        let path = self.dir.join(SUMMARY_JSON);
        let tmp = self.dir.join("summary.json.tmp");
        let io = |source| WriterError::Io {
            path: path.clone(),
            source,
        };
        let text = serde_json::to_vec_pretty(&s).map_err(|e| io(std::io::Error::other(e)))?;
        let mut f = open_new(&tmp)?;
        f.write_all(&text).map_err(io)?;
        f.write_all(b"\n").map_err(io)?;
        // No fsync: the rename is atomic against a crashed process; surviving a power cut
        // is not a goal, and fsync every 2 s would cost a laptop disk more than it buys.
        drop(f);
        std::fs::rename(&tmp, &path).map_err(io)?;
        self.last_summary = Instant::now();
        self.cycles_at_last_summary = self.counts.cycles;
        Ok(())
    }

    /// Draws the plots (failures are logged and returned, never fatal).
    pub fn write_plots(&self) -> Vec<String> {
        let mut errors = Vec::new();
        if let Err(e) = plot::angle_plot(&self.dir.join(ANGLE_SVG), &self.plot) {
            tracing::warn!("cannot draw {ANGLE_SVG}: {e}");
            errors.push(format!("{ANGLE_SVG}: {e}"));
        }
        if let Err(e) = plot::pp_plot(&self.dir.join(PP_SVG), &self.plot) {
            tracing::warn!("cannot draw {PP_SVG}: {e}");
            errors.push(format!("{PP_SVG}: {e}"));
        }
        // plotters creates its files with the umask's mode; make them owner-only like the rest
        #[cfg(unix)]
        for f in [ANGLE_SVG, PP_SVG] {
            use std::os::unix::fs::PermissionsExt;
            let _ =
                std::fs::set_permissions(self.dir.join(f), std::fs::Permissions::from_mode(0o600));
        }
        errors
    }

    /// Flushes the CSVs, draws the plots and writes the final summary with `end`.
    pub fn finish(mut self, end: EndState) -> Result<WriterReport, WriterError> {
        self.finished = true;
        let flush = |w: &mut csv::Writer<File>, name: &str, dir: &Path| {
            w.flush().map_err(|source| WriterError::Io {
                path: dir.join(name),
                source,
            })
        };
        flush(&mut self.rotation, ROTATION_CSV, &self.dir)?;
        flush(&mut self.harmonics, HARMONICS_CSV, &self.dir)?;
        flush(&mut self.window_csv, WINDOW_CSV, &self.dir)?;
        flush(&mut self.events, EVENTS_CSV, &self.dir)?;
        let plot_errors = self.write_plots();
        self.write_summary(&end, &plot_errors)?;
        Ok(WriterReport {
            out_dir: self.dir.clone(),
            end_state: end,
            counts: self.counts.clone(),
            plot_errors,
        })
    }
}

impl Drop for ResultWriter {
    fn drop(&mut self) {
        if !self.finished {
            // Dropped without finish (an error path or a panic): the CSVs are already
            // flushed row by row; leave the summary as last written, marked as such.
            tracing::warn!(
                "result writer for {} dropped without finish; summary.json says \"running\"",
                self.dir.display()
            );
        }
    }
}
