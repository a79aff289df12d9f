//! The view's state: fed message by message by the IPC loop ([`crate::run`]), read by the
//! HTTP threads as immutable [`Snapshot`]s. No IPC and no clock of its own (every method
//! that needs the time takes it), so the tests drive it directly.
//!
//! Memory is bounded whatever the length of the run: the per-cycle series is kept in at
//! most [`MAX_POINTS`] bins (adjacent bins merge, doubling their width, when it would grow
//! past that), the waveforms of at most [`PENDING_CYCLES`] open cycles and of the last
//! `min(window_cycles, MAX_WINDOW_WAVEFORMS)` completed ones are held, and the frame
//! timestamps used for the latency in a ring of [`TIMESTAMPS`].

use crate::frame::Frame8;
use serde::Serialize;
use shared::wire::{
    self, EstimateMsg, FrameHeader, HarmonicsMsg, RoiStateMsg, Status, estimate_kind,
    harmonics_kind,
};
use sink::alarms::{Detector, Settings};
use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Most points of the per-cycle series (the page plots every one).
pub const MAX_POINTS: usize = 2000;
/// Cycles whose estimates are collected before their harmonics arrive.
const PENDING_CYCLES: usize = 8;
/// Most completed waveforms kept for the running-window mean per phase.
pub const MAX_WINDOW_WAVEFORMS: usize = 10_000;
/// Frame timestamps kept to match estimates to (latency).
const TIMESTAMPS: usize = 256;
/// Latencies over which the reported one is the median.
const LATENCIES: usize = 16;
/// Interval of the frames-per-second estimate.
const RATE_EVERY: Duration = Duration::from_secs(1);

/// How the run stands, as the page and `/api/state` show it (`end_state`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EndState {
    /// No estimate has arrived yet.
    Waiting,
    /// Estimates arrive; no end of stream yet.
    Running,
    /// The end of stream came after every frame (the view keeps serving).
    Complete,
    /// The stream ended because of SIGINT/SIGTERM.
    Interrupted,
    /// The stream ended early because of a failure upstream (the estimator's reason).
    Failed(String),
    /// The estimator died or vanished without an end of stream.
    PeerDied(String),
}

impl EndState {
    /// The word of `summary.json`'s `end_state` (`failed: ...`, `peer_died: ...`).
    pub fn as_text(&self) -> String {
        match self {
            Self::Waiting => "waiting".into(),
            Self::Running => "running".into(),
            Self::Complete => "complete".into(),
            Self::Interrupted => "interrupted".into(),
            Self::Failed(r) => format!("failed: {r}"),
            Self::PeerDied(p) => format!("peer_died: {p}"),
        }
    }

    /// Whether the stream is over (nothing more will arrive).
    pub fn is_final(&self) -> bool {
        !matches!(self, Self::Waiting | Self::Running)
    }
}

/// A change alarm: the sink's own type (the columns of `events.csv`), raised here by the
/// same detector on the same harmonics.
pub use sink::alarms::Alarm;

/// One harmonic of a cycle or of the window, degrees; `None` where the estimator sent NaN.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HarmonicOut {
    pub harmonic: u32,
    pub pp_deg: Option<f64>,
    pub pp_se_deg: Option<f64>,
    pub phase_deg: Option<f64>,
    pub phase_se_deg: Option<f64>,
}

/// The harmonics of the last completed cycle, or of the running window.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HarmonicsOut {
    pub cycle: u64,
    /// Cycles in the result (1 for a cycle).
    pub cycles: u32,
    pub mean_deg: Option<f64>,
    pub harmonics: Vec<HarmonicOut>,
}

fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

impl HarmonicsOut {
    fn from_msg(m: &HarmonicsMsg) -> Self {
        let n = (m.count as usize).min(wire::MAX_HARMONICS);
        Self {
            cycle: m.cycle,
            cycles: m.window_cycles,
            mean_deg: finite(m.mean_deg),
            harmonics: (0..n)
                .map(|j| HarmonicOut {
                    harmonic: j as u32 + 1,
                    pp_deg: finite(m.pp_deg[j]),
                    pp_se_deg: finite(m.pp_se_deg[j]),
                    phase_deg: finite(m.phase_deg[j]),
                    phase_se_deg: finite(m.phase_se_deg[j]),
                })
                .collect(),
        }
    }

    fn first(&self) -> Option<&HarmonicOut> {
        self.harmonics.first()
    }
}

/// `/api/state`: the numbers of the page's header. Field names are part of the page's and
/// the tests' contract.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StateOut {
    /// As a decimal string: a u64 does not fit a JavaScript number.
    pub run_id: String,
    pub phases: u32,
    /// Frames of the run so far (highest sequence + 1, lost ones included).
    pub frames: u64,
    /// Frames measured (status ok).
    pub ok: u64,
    /// Frames received but not measured (bad, invalid, not converged, untrusted).
    pub not_ok: u64,
    /// Frames lost before the estimator (camera drop-oldest, transport gaps).
    pub lost: u64,
    /// Estimates that did not reach the view (sequence gaps in its own stream).
    pub view_missed: u64,
    /// Last completed cycle and its harmonic 1 (`None` before the first).
    pub cycle: Option<u64>,
    pub pp_deg: Option<f64>,
    pub pp_se_deg: Option<f64>,
    pub phase_deg: Option<f64>,
    pub phase_se_deg: Option<f64>,
    /// Every harmonic of the last completed cycle.
    pub latest: Option<HarmonicsOut>,
    /// The running-window result.
    pub window: Option<HarmonicsOut>,
    /// Angle of the last frame received, and its standard error.
    pub angle_deg: Option<f64>,
    pub angle_se_deg: Option<f64>,
    /// Frames per second over the last second or so.
    pub frames_per_s: f64,
    /// Frames per second since the first estimate.
    pub mean_frames_per_s: f64,
    /// Frame read (or acquisition) to estimate received, median of the last few, ms;
    /// `None` until the view sees both (it subscribes to the frames after the first
    /// estimate).
    pub latency_ms: Option<f64>,
    pub alarms: Vec<Alarm>,
    /// `waiting`, `running`, `complete`, `interrupted`, `failed: ...`, `peer_died: ...`.
    pub end_state: String,
    /// Changes whenever `/api/series` changes (the page refetches only then).
    pub series_version: u64,
    /// Changes whenever `/api/waveform` changes.
    pub waveform_version: u64,
    /// Sequence of the frame behind `/frame.png` and of the ROI state (`None` before).
    pub frame_seq: Option<u64>,
    pub roi_seq: Option<u64>,
}

/// `/api/series`: harmonic 1 per cycle over the whole run, at most [`MAX_POINTS`] points.
/// Columns of equal length; with `bin_cycles > 1` each point is the mean of up to that many
/// consecutive cycles (`pp_min`/`pp_max` their range, the SE the rms of their SEs, the
/// phase their circular mean).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SeriesOut {
    pub bin_cycles: u64,
    /// Cycles that went into the series.
    pub cycles_total: u64,
    /// The bin's mean cycle index.
    pub cycle: Vec<f64>,
    pub n: Vec<u32>,
    pub pp_deg: Vec<Option<f64>>,
    pub pp_se_deg: Vec<Option<f64>>,
    pub pp_min_deg: Vec<Option<f64>>,
    pub pp_max_deg: Vec<Option<f64>>,
    pub phase_deg: Vec<Option<f64>>,
    pub phase_se_deg: Vec<Option<f64>>,
    pub window: Option<HarmonicsOut>,
    pub alarms: Vec<Alarm>,
}

/// `/api/waveform`: the last completed cycle, angle per strobe phase with SE, and the mean
/// per phase over the last completed cycles of the window.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WaveformOut {
    pub cycle: Option<u64>,
    pub phases: u32,
    pub angle_deg: Vec<Option<f64>>,
    pub angle_se_deg: Vec<Option<f64>>,
    pub window_mean_deg: Vec<Option<f64>>,
    /// Completed cycles in the window mean.
    pub window_cycles: usize,
}

/// `/api/rois`: the ROI layout with each ROI's latest residual.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RoisOut {
    pub sequence: u64,
    pub width: u32,
    pub height: u32,
    pub angle_deg: Option<f64>,
    pub rois: Vec<RoiOut>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RoiOut {
    pub x: u32,
    pub y: u32,
    pub w: u32,
    pub h: u32,
    pub sigma_f: Option<f32>,
    /// Residual about the frame's rigid fit, px (`None`: not measured in that frame).
    pub residual_px: Option<f32>,
    /// Used by the rigid fit (false: rejected as an outlier, or not measured).
    pub used: bool,
}

/// Everything one HTTP request may read, immutable; pieces that rarely change are shared.
#[derive(Debug, Clone)]
pub struct Snapshot {
    pub state: StateOut,
    pub series: Arc<SeriesOut>,
    pub waveform: Arc<WaveformOut>,
    pub rois: Option<Arc<RoisOut>>,
    pub frame: Option<Arc<Frame8>>,
}

/// Harmonic 1 of the cycles of one bin of the series.
#[derive(Debug, Clone, Copy)]
struct Bin {
    /// `cycle / width` of its cycles (bins are aligned, so merging pairs is exact).
    index: u64,
    cycles: u32,
    cycle_sum: f64,
    pp: Acc,
    pp_se2: Acc,
    phase_sin: Acc,
    phase_cos: Acc,
    phase_se2: Acc,
    /// The phase of a one-cycle bin as received (a circular mean would round it).
    phase_single: f64,
    pp_min: f64,
    pp_max: f64,
}

/// Sum and count of the finite values added.
#[derive(Debug, Clone, Copy, Default)]
struct Acc {
    sum: f64,
    n: u32,
}

impl Acc {
    fn add(&mut self, v: f64) {
        if v.is_finite() {
            self.sum += v;
            self.n += 1;
        }
    }
    fn merge(&mut self, o: Acc) {
        self.sum += o.sum;
        self.n += o.n;
    }
    fn mean(&self) -> Option<f64> {
        (self.n > 0).then(|| self.sum / self.n as f64)
    }
}

impl Bin {
    fn new(index: u64, cycle: u64, h: &HarmonicOut) -> Self {
        let mut b = Self {
            index,
            cycles: 0,
            cycle_sum: 0.0,
            pp: Acc::default(),
            pp_se2: Acc::default(),
            phase_sin: Acc::default(),
            phase_cos: Acc::default(),
            phase_se2: Acc::default(),
            phase_single: f64::NAN,
            pp_min: f64::INFINITY,
            pp_max: f64::NEG_INFINITY,
        };
        b.add(cycle, h);
        b
    }

    fn add(&mut self, cycle: u64, h: &HarmonicOut) {
        let v = |o: Option<f64>| o.unwrap_or(f64::NAN);
        let (pp, phase) = (v(h.pp_deg), v(h.phase_deg));
        self.cycles += 1;
        self.cycle_sum += cycle as f64;
        self.pp.add(pp);
        self.pp_se2.add(v(h.pp_se_deg).powi(2));
        if pp.is_finite() {
            self.pp_min = self.pp_min.min(pp);
            self.pp_max = self.pp_max.max(pp);
        }
        let rad = phase.to_radians();
        self.phase_sin.add(rad.sin());
        self.phase_cos.add(rad.cos());
        self.phase_se2.add(v(h.phase_se_deg).powi(2));
        self.phase_single = if self.cycles == 1 { phase } else { f64::NAN };
    }

    fn merge(&mut self, o: &Bin) {
        self.cycles += o.cycles;
        self.cycle_sum += o.cycle_sum;
        self.pp.merge(o.pp);
        self.pp_se2.merge(o.pp_se2);
        self.phase_sin.merge(o.phase_sin);
        self.phase_cos.merge(o.phase_cos);
        self.phase_se2.merge(o.phase_se2);
        self.phase_single = f64::NAN;
        self.pp_min = self.pp_min.min(o.pp_min);
        self.pp_max = self.pp_max.max(o.pp_max);
    }

    fn phase(&self) -> Option<f64> {
        if self.cycles == 1 {
            return finite(self.phase_single);
        }
        let (s, c) = (self.phase_sin.mean()?, self.phase_cos.mean()?);
        finite(s.atan2(c).to_degrees())
    }
}

/// The per-cycle series in at most `max` aligned bins of `width` cycles.
#[derive(Debug, Clone)]
struct Series {
    bins: Vec<Bin>,
    width: u64,
    max: usize,
    total: u64,
}

impl Series {
    fn new(max: usize) -> Self {
        Self {
            bins: Vec::new(),
            width: 1,
            max: max.max(2),
            total: 0,
        }
    }

    fn push(&mut self, cycle: u64, h: &HarmonicOut) {
        self.total += 1;
        let index = cycle / self.width;
        match self.bins.last_mut() {
            Some(b) if b.index == index => b.add(cycle, h),
            _ => {
                self.bins.push(Bin::new(index, cycle, h));
                while self.bins.len() > self.max {
                    self.compact();
                }
            }
        }
    }

    /// Doubles the bin width: merges the bins that fall into one wider bin.
    fn compact(&mut self) {
        self.width *= 2;
        let mut out: Vec<Bin> = Vec::with_capacity(self.bins.len() / 2 + 1);
        for b in self.bins.drain(..) {
            let index = b.index / 2;
            match out.last_mut() {
                Some(o) if o.index == index => o.merge(&b),
                _ => out.push(Bin { index, ..b }),
            }
        }
        self.bins = out;
    }

    fn out(&self, window: Option<HarmonicsOut>, alarms: Vec<Alarm>) -> SeriesOut {
        let rms = |a: &Acc| a.mean().map(f64::sqrt);
        let range = |v: f64| v.is_finite().then_some(v);
        SeriesOut {
            bin_cycles: self.width,
            cycles_total: self.total,
            cycle: self
                .bins
                .iter()
                .map(|b| b.cycle_sum / b.cycles as f64)
                .collect(),
            n: self.bins.iter().map(|b| b.cycles).collect(),
            pp_deg: self.bins.iter().map(|b| b.pp.mean()).collect(),
            pp_se_deg: self.bins.iter().map(|b| rms(&b.pp_se2)).collect(),
            pp_min_deg: self.bins.iter().map(|b| range(b.pp_min)).collect(),
            pp_max_deg: self.bins.iter().map(|b| range(b.pp_max)).collect(),
            phase_deg: self.bins.iter().map(|b| b.phase()).collect(),
            phase_se_deg: self.bins.iter().map(|b| rms(&b.phase_se2)).collect(),
            window,
            alarms,
        }
    }
}

/// Angle and SE per strobe phase of one cycle (NaN = not measured or not received).
#[derive(Debug, Clone)]
struct Wave {
    angle: Vec<f64>,
    se: Vec<f64>,
}

impl Wave {
    fn new(phases: usize) -> Self {
        Self {
            angle: vec![f64::NAN; phases],
            se: vec![f64::NAN; phases],
        }
    }
}

/// The state of one view. See the module docs.
#[derive(Debug)]
pub struct Model {
    run_id: u64,
    phases: usize,
    window_cap: usize,
    end: EndState,
    /// Next sequence expected in the view's own estimate stream.
    next_seq: u64,
    frames: u64,
    ok: u64,
    not_ok: u64,
    lost: u64,
    view_missed: u64,
    last_angle: (f64, f64),
    latest: Option<HarmonicsOut>,
    window: Option<HarmonicsOut>,
    alarms: Vec<Alarm>,
    /// The change detector of `sink::alarms`, fed every cycle's harmonics in order.
    detector: Detector,
    series: Series,
    series_version: u64,
    pending: BTreeMap<u64, Wave>,
    last_wave: Option<(u64, Wave)>,
    window_waves: VecDeque<Wave>,
    waveform_version: u64,
    timestamps: VecDeque<(u64, u64)>,
    latencies: VecDeque<f64>,
    first_estimate: Option<Instant>,
    rate_mark: Option<(Instant, u64)>,
    frames_per_s: f64,
    rois: Option<Arc<RoisOut>>,
    frame: Option<Arc<Frame8>>,
    /// Something a snapshot shows changed since the last [`Model::snapshot`].
    dirty: bool,
    series_cache: Option<Arc<SeriesOut>>,
    waveform_cache: Option<Arc<WaveformOut>>,
}

impl Model {
    /// An empty model of run `run_id` with `phases` strobe phases, a running window of
    /// `window_cycles` cycles and the alarms' baseline of `baseline_cycles` cycles.
    pub fn new(run_id: u64, phases: u32, window_cycles: u32, baseline_cycles: u32) -> Self {
        Self {
            run_id,
            phases: phases.max(1) as usize,
            window_cap: (window_cycles.max(1) as usize).min(MAX_WINDOW_WAVEFORMS),
            end: EndState::Waiting,
            next_seq: 0,
            frames: 0,
            ok: 0,
            not_ok: 0,
            lost: 0,
            view_missed: 0,
            last_angle: (f64::NAN, f64::NAN),
            latest: None,
            window: None,
            alarms: Vec::new(),
            detector: Detector::new(Settings::new(baseline_cycles)),
            series: Series::new(MAX_POINTS),
            series_version: 0,
            pending: BTreeMap::new(),
            last_wave: None,
            window_waves: VecDeque::new(),
            waveform_version: 0,
            timestamps: VecDeque::with_capacity(TIMESTAMPS),
            latencies: VecDeque::with_capacity(LATENCIES),
            first_estimate: None,
            rate_mark: None,
            frames_per_s: 0.0,
            rois: None,
            frame: None,
            dirty: true,
            series_cache: None,
            waveform_cache: None,
        }
    }

    /// Whether a message carries this run's id and wire version.
    fn ours(&self, version: u32, run_id: u64) -> bool {
        version == wire::FORMAT_VERSION && run_id == self.run_id
    }

    /// Whether any estimate of this run arrived (the estimator is up and measuring).
    pub fn has_estimates(&self) -> bool {
        self.first_estimate.is_some()
    }

    pub fn end_state(&self) -> &EndState {
        &self.end
    }

    /// The estimator is gone without an end of stream.
    pub fn peer_died(&mut self, peer: &str) {
        if !self.end.is_final() {
            self.end = EndState::PeerDied(peer.to_string());
            self.dirty = true;
        }
    }

    /// One estimate; `now_ns` is the wall clock (ns since the Unix epoch) at its receipt,
    /// `now` the monotonic one. Returns false for a message of another run.
    pub fn on_estimate(&mut self, m: &EstimateMsg, now: Instant, now_ns: u64) -> bool {
        if !self.ours(m.format_version, m.run_id) {
            return false;
        }
        self.dirty = true;
        if self.first_estimate.is_none() {
            self.first_estimate = Some(now);
            self.rate_mark = Some((now, 0));
        }
        if m.kind == estimate_kind::END_OF_STREAM {
            let text = wire::text(&m.text);
            self.frames = self.frames.max(m.sequence);
            self.end = if text.is_empty() {
                EndState::Complete
            } else if text == wire::INTERRUPTED {
                EndState::Interrupted
            } else {
                EndState::Failed(text)
            };
            return true;
        }
        if m.kind != estimate_kind::FRAME {
            return true;
        }
        if self.end == EndState::Waiting {
            self.end = EndState::Running;
        }
        if m.sequence > self.next_seq {
            // the estimator's own gap (`dropped_before`) never reached anyone: not the view's
            self.view_missed += (m.sequence - self.next_seq).saturating_sub(m.dropped_before);
        }
        self.next_seq = self.next_seq.max(m.sequence + 1);
        self.frames = self.frames.max(m.sequence + 1);
        self.lost += m.dropped_before;
        let status = Status::from_code(m.status);
        match status {
            Status::Ok => self.ok += 1,
            Status::Dropped => self.lost += 1,
            _ => self.not_ok += 1,
        }
        let ok = status == Status::Ok;
        self.last_angle = if ok {
            (m.angle_deg, m.angle_se_deg)
        } else {
            (f64::NAN, f64::NAN)
        };
        if let Some(&(_, ts)) = self.timestamps.iter().find(|(s, _)| *s == m.sequence)
            && now_ns >= ts
        {
            if self.latencies.len() == LATENCIES {
                self.latencies.pop_front();
            }
            self.latencies.push_back((now_ns - ts) as f64 / 1e6);
        }
        if self.phases > 1 && ok {
            let phase = m.phase as usize % self.phases;
            let wave = self
                .pending
                .entry(m.cycle)
                .or_insert_with(|| Wave::new(self.phases));
            wave.angle[phase] = m.angle_deg;
            wave.se[phase] = m.angle_se_deg;
            while self.pending.len() > PENDING_CYCLES {
                self.pending.pop_first();
            }
        }
        true
    }

    /// One harmonics result (a cycle's or the window's). Feed it after the estimates that
    /// were queued with it: the estimator sends a cycle's last estimate before the cycle's
    /// harmonics, and the waveform is taken from the estimates held at this moment.
    pub fn on_harmonics(&mut self, m: &HarmonicsMsg) -> bool {
        if !self.ours(m.format_version, m.run_id) {
            return false;
        }
        self.dirty = true;
        let h = HarmonicsOut::from_msg(m);
        if m.kind == harmonics_kind::WINDOW {
            self.window = Some(h);
            self.series_cache = None;
            return true;
        }
        if m.kind != harmonics_kind::CYCLE {
            return true;
        }
        if let Some(h1) = h.first() {
            self.series.push(m.cycle, h1);
            self.series_version += 1;
            self.series_cache = None;
        }
        for a in self.detector.push_msg(m) {
            tracing::warn!(
                "mv-view: alarm at cycle {}: {} of harmonic {} {} by {:.6} deg (z = {:.1})",
                a.cycle,
                a.quantity.as_str(),
                a.harmonic,
                a.direction.as_str(),
                a.size,
                a.z
            );
            self.alarms.push(a);
        }
        let wave = self
            .pending
            .remove(&m.cycle)
            .unwrap_or_else(|| Wave::new(self.phases));
        self.pending.retain(|&c, _| c > m.cycle);
        if self.window_waves.len() == self.window_cap {
            self.window_waves.pop_front();
        }
        self.window_waves.push_back(wave.clone());
        self.last_wave = Some((m.cycle, wave));
        self.waveform_version += 1;
        self.waveform_cache = None;
        self.latest = Some(h);
        true
    }

    /// The ROI state of a frame (copies the `count` ROIs in use).
    pub fn on_roi_state(&mut self, m: &RoiStateMsg) -> bool {
        if !self.ours(m.format_version, m.run_id) {
            return false;
        }
        let n = (m.count as usize).min(wire::MAX_ROI_STATE);
        let opt = |v: f32| v.is_finite().then_some(v);
        self.rois = Some(Arc::new(RoisOut {
            sequence: m.sequence,
            width: m.width,
            height: m.height,
            angle_deg: finite(m.angle_deg),
            rois: m.rois[..n]
                .iter()
                .map(|r| RoiOut {
                    x: r.x,
                    y: r.y,
                    w: r.w,
                    h: r.h,
                    sigma_f: opt(r.sigma_f),
                    residual_px: opt(r.residual_px),
                    used: r.used != 0,
                })
                .collect(),
        }));
        self.dirty = true;
        true
    }

    /// A frame's header (its timestamp, for the latency). Returns false for another run's.
    pub fn on_frame_header(&mut self, h: &FrameHeader) -> bool {
        if !self.ours(h.format_version, h.run_id) {
            return false;
        }
        if !h.is_end() && h.timestamp_ns > 0 {
            if self.timestamps.len() == TIMESTAMPS {
                self.timestamps.pop_front();
            }
            self.timestamps.push_back((h.sequence, h.timestamp_ns));
        }
        true
    }

    /// The latest downsampled frame.
    pub fn set_frame(&mut self, f: Frame8) {
        self.frame = Some(Arc::new(f));
        self.dirty = true;
    }

    /// Updates the frame rate once per [`RATE_EVERY`]; call every round, idle or not, so
    /// that the rate falls to 0 when frames stop.
    pub fn tick(&mut self, now: Instant) {
        let Some((t, n)) = self.rate_mark else {
            return;
        };
        let dt = now.saturating_duration_since(t);
        if dt >= RATE_EVERY {
            let fps = (self.frames - n) as f64 / dt.as_secs_f64();
            if fps != self.frames_per_s {
                self.frames_per_s = fps;
                self.dirty = true;
            }
            self.rate_mark = Some((now, self.frames));
        }
    }

    /// Whether anything shown changed since the last snapshot.
    pub fn is_dirty(&self) -> bool {
        self.dirty
    }

    fn latency_ms(&self) -> Option<f64> {
        if self.latencies.is_empty() {
            return None;
        }
        let mut v: Vec<f64> = self.latencies.iter().copied().collect();
        v.sort_by(f64::total_cmp);
        Some(v[v.len() / 2])
    }

    fn waveform(&self) -> WaveformOut {
        let opt = |v: &Vec<f64>| v.iter().map(|&x| finite(x)).collect();
        let mut sum = vec![0.0; self.phases];
        let mut n = vec![0u32; self.phases];
        for w in &self.window_waves {
            for (p, &a) in w.angle.iter().enumerate() {
                if a.is_finite() {
                    sum[p] += a;
                    n[p] += 1;
                }
            }
        }
        let mean = sum
            .iter()
            .zip(&n)
            .map(|(&s, &k)| (k > 0).then(|| s / k as f64))
            .collect();
        let (cycle, angle, se) = match &self.last_wave {
            Some((c, w)) => (Some(*c), opt(&w.angle), opt(&w.se)),
            None => (None, Vec::new(), Vec::new()),
        };
        WaveformOut {
            cycle,
            phases: self.phases as u32,
            angle_deg: angle,
            angle_se_deg: se,
            window_mean_deg: if self.window_waves.is_empty() {
                Vec::new()
            } else {
                mean
            },
            window_cycles: self.window_waves.len(),
        }
    }

    /// The immutable view of the state for the HTTP threads; `now` for the mean rate.
    pub fn snapshot(&mut self, now: Instant) -> Snapshot {
        self.dirty = false;
        let series = self
            .series_cache
            .get_or_insert_with(|| {
                Arc::new(self.series.out(self.window.clone(), self.alarms.clone()))
            })
            .clone();
        let waveform = match &self.waveform_cache {
            Some(w) => w.clone(),
            None => {
                let w = Arc::new(self.waveform());
                self.waveform_cache = Some(w.clone());
                w
            }
        };
        let h1 = self.latest.as_ref().and_then(|h| h.first().copied());
        let mean_frames_per_s = self
            .first_estimate
            .map(|t| now.saturating_duration_since(t).as_secs_f64())
            .filter(|&s| s > 0.0)
            .map_or(0.0, |s| self.frames as f64 / s);
        Snapshot {
            state: StateOut {
                run_id: self.run_id.to_string(),
                phases: self.phases as u32,
                frames: self.frames,
                ok: self.ok,
                not_ok: self.not_ok,
                lost: self.lost,
                view_missed: self.view_missed,
                cycle: self.latest.as_ref().map(|h| h.cycle),
                pp_deg: h1.and_then(|h| h.pp_deg),
                pp_se_deg: h1.and_then(|h| h.pp_se_deg),
                phase_deg: h1.and_then(|h| h.phase_deg),
                phase_se_deg: h1.and_then(|h| h.phase_se_deg),
                latest: self.latest.clone(),
                window: self.window.clone(),
                angle_deg: finite(self.last_angle.0),
                angle_se_deg: finite(self.last_angle.1),
                frames_per_s: self.frames_per_s,
                mean_frames_per_s,
                latency_ms: self.latency_ms(),
                alarms: self.alarms.clone(),
                end_state: self.end.as_text(),
                series_version: self.series_version,
                waveform_version: self.waveform_version,
                frame_seq: self.frame.as_ref().map(|f| f.sequence),
                roi_seq: self.rois.as_ref().map(|r| r.sequence),
            },
            series,
            waveform,
            rois: self.rois.clone(),
            frame: self.frame.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const RUN: u64 = 42;

    fn h1(pp: f64, phase: f64) -> HarmonicOut {
        HarmonicOut {
            harmonic: 1,
            pp_deg: Some(pp),
            pp_se_deg: Some(0.001),
            phase_deg: Some(phase),
            phase_se_deg: Some(0.1),
        }
    }

    fn estimate(seq: u64, phases: u32, angle: f64) -> EstimateMsg {
        EstimateMsg {
            run_id: RUN,
            sequence: seq,
            cycle: seq / phases as u64,
            phase: (seq % phases as u64) as u32,
            phases,
            angle_deg: angle,
            angle_se_deg: 0.001,
            ..Default::default()
        }
    }

    fn cycle_harmonics(cycle: u64, pp: f64) -> HarmonicsMsg {
        let mut m = HarmonicsMsg {
            run_id: RUN,
            cycle,
            count: 3,
            phases: 4,
            mean_deg: 0.0,
            ..Default::default()
        };
        m.pp_deg[..3].copy_from_slice(&[pp, pp / 10.0, pp / 100.0]);
        m.pp_se_deg[..3].fill(0.0005);
        m.phase_deg[..3].copy_from_slice(&[30.0, -60.0, 120.0]);
        m.phase_se_deg[..3].fill(0.1);
        m
    }

    fn eos(frames: u64, text: &str) -> EstimateMsg {
        let mut m = EstimateMsg {
            run_id: RUN,
            kind: estimate_kind::END_OF_STREAM,
            sequence: frames,
            ..Default::default()
        };
        wire::set_text(&mut m.text, text);
        m
    }

    #[test]
    fn series_is_exact_until_the_bound_then_merges_pairs() {
        let mut s = Series::new(8);
        for c in 0..8 {
            s.push(c, &h1(1.0 + c as f64, 10.0));
        }
        let o = s.out(None, Vec::new());
        assert_eq!(o.bin_cycles, 1);
        assert_eq!(o.pp_deg.len(), 8);
        assert_eq!(o.pp_deg[3], Some(4.0));
        assert_eq!(
            o.phase_deg[3],
            Some(10.0),
            "a one-cycle bin keeps its phase exactly"
        );
        s.push(8, &h1(9.0, 10.0));
        let o = s.out(None, Vec::new());
        assert_eq!(o.bin_cycles, 2);
        assert_eq!(o.cycle, vec![0.5, 2.5, 4.5, 6.5, 8.0]);
        assert_eq!(o.n, vec![2, 2, 2, 2, 1]);
        assert_eq!(o.pp_deg[0], Some(1.5));
        assert_eq!((o.pp_min_deg[1], o.pp_max_deg[1]), (Some(3.0), Some(4.0)));
        assert_eq!(o.cycles_total, 9);
    }

    #[test]
    fn a_long_run_stays_within_max_points_and_keeps_the_mean() {
        let mut s = Series::new(MAX_POINTS);
        let n = 100_000u64;
        let mut sum = 0.0;
        for c in 0..n {
            let pp = 0.43 + 1e-4 * ((c % 7) as f64);
            sum += pp;
            s.push(c, &h1(pp, 30.0));
        }
        let o = s.out(None, Vec::new());
        assert!(o.pp_deg.len() <= MAX_POINTS, "{} points", o.pp_deg.len());
        assert!(o.pp_deg.len() > MAX_POINTS / 2, "{} points", o.pp_deg.len());
        assert_eq!(o.n.iter().map(|&k| k as u64).sum::<u64>(), n);
        let mean: f64 = o
            .pp_deg
            .iter()
            .zip(&o.n)
            .map(|(p, &k)| p.unwrap() * k as f64)
            .sum::<f64>()
            / n as f64;
        assert!((mean - sum / n as f64).abs() < 1e-12, "{mean}");
        // the SE of a bin is the rms of its cycles' SEs: all equal here
        assert!(
            o.pp_se_deg
                .iter()
                .all(|s| (s.unwrap() - 0.001).abs() < 1e-15)
        );
    }

    #[test]
    fn phase_of_a_bin_is_a_circular_mean() {
        let mut s = Series::new(2);
        s.push(0, &h1(1.0, 179.0));
        s.push(1, &h1(1.0, -179.0));
        s.push(2, &h1(1.0, 0.0)); // forces a merge of cycles 0 and 1
        let o = s.out(None, Vec::new());
        let p = o.phase_deg[0].unwrap();
        assert!(
            (p.abs() - 180.0).abs() < 1e-9,
            "mean of 179 and -179 is +-180, got {p}"
        );
    }

    #[test]
    fn waveform_is_the_last_cycle_and_the_window_mean_per_phase() {
        let phases = 4;
        let mut m = Model::new(RUN, phases, 2, 50);
        let t = Instant::now();
        // cycle c, phase p: angle c + p / 10
        for c in 0..3u64 {
            for p in 0..phases as u64 {
                let seq = c * 4 + p;
                m.on_estimate(&estimate(seq, phases, c as f64 + p as f64 / 10.0), t, 0);
            }
            m.on_harmonics(&cycle_harmonics(c, 0.4 + c as f64));
        }
        let s = m.snapshot(t);
        assert_eq!(s.waveform.cycle, Some(2));
        assert_eq!(
            s.waveform.angle_deg,
            vec![Some(2.0), Some(2.1), Some(2.2), Some(2.3)]
        );
        // window of 2: cycles 1 and 2
        assert_eq!(s.waveform.window_cycles, 2);
        for (p, v) in s.waveform.window_mean_deg.iter().enumerate() {
            let want = 1.5 + p as f64 / 10.0;
            assert!((v.unwrap() - want).abs() < 1e-12, "phase {p}: {v:?}");
        }
        assert_eq!(s.state.cycle, Some(2));
        assert_eq!(s.state.pp_deg, Some(2.4));
        assert_eq!(s.state.phase_deg, Some(30.0));
        assert_eq!(s.state.latest.as_ref().unwrap().harmonics.len(), 3);
        assert_eq!(s.series.pp_deg, vec![Some(0.4), Some(1.4), Some(2.4)]);
        assert_eq!(s.state.end_state, "running");
    }

    #[test]
    fn a_phase_not_measured_is_a_gap_not_a_zero() {
        let mut m = Model::new(RUN, 4, 10, 50);
        let t = Instant::now();
        for seq in 0..4 {
            let mut e = estimate(seq, 4, 1.0);
            if seq == 2 {
                e.status = Status::Untrusted as u32;
                e.angle_deg = f64::NAN;
            }
            m.on_estimate(&e, t, 0);
        }
        m.on_harmonics(&cycle_harmonics(0, 0.4));
        let s = m.snapshot(t);
        assert_eq!(s.waveform.angle_deg[2], None);
        assert_eq!(s.waveform.window_mean_deg[2], None);
        assert_eq!(s.waveform.window_mean_deg[1], Some(1.0));
        assert_eq!((s.state.ok, s.state.not_ok), (3, 1));
    }

    #[test]
    fn end_of_stream_says_how_the_run_ended() {
        let t = Instant::now();
        for (text, want) in [
            ("", "complete"),
            (wire::INTERRUPTED, "interrupted"),
            ("frame 0 unreadable", "failed: frame 0 unreadable"),
        ] {
            let mut m = Model::new(RUN, 16, 10, 50);
            assert_eq!(m.snapshot(t).state.end_state, "waiting");
            m.on_estimate(&estimate(0, 16, 0.1), t, 0);
            m.on_estimate(&eos(5, text), t, 0);
            m.peer_died("mv-estimator"); // after the end: changes nothing
            let s = m.snapshot(t).state;
            assert_eq!(s.end_state, want);
            assert_eq!(s.frames, 5, "the end of stream counts the frames");
        }
        let mut m = Model::new(RUN, 16, 10, 50);
        m.on_estimate(&estimate(0, 16, 0.1), t, 0);
        m.peer_died("mv-estimator");
        assert_eq!(m.snapshot(t).state.end_state, "peer_died: mv-estimator");
    }

    #[test]
    fn lost_frames_and_the_views_own_gaps_are_told_apart() {
        let mut m = Model::new(RUN, 16, 10, 50);
        let t = Instant::now();
        m.on_estimate(&estimate(0, 16, 0.0), t, 0);
        // frames 1 and 2 lost before the estimator, reported with frame 3
        let mut e = estimate(3, 16, 0.0);
        e.dropped_before = 2;
        m.on_estimate(&e, t, 0);
        // frame 4's estimate never reached the view
        m.on_estimate(&estimate(5, 16, 0.0), t, 0);
        let s = m.snapshot(t).state;
        assert_eq!((s.frames, s.lost, s.view_missed, s.ok), (6, 2, 1, 3));
    }

    #[test]
    fn messages_of_another_run_are_ignored() {
        let mut m = Model::new(RUN, 16, 10, 50);
        let t = Instant::now();
        let mut e = estimate(0, 16, 0.0);
        e.run_id = RUN + 1;
        assert!(!m.on_estimate(&e, t, 0));
        let mut e = estimate(0, 16, 0.0);
        e.format_version += 1;
        assert!(!m.on_estimate(&e, t, 0));
        let mut h = cycle_harmonics(0, 0.4);
        h.run_id = 7;
        assert!(!m.on_harmonics(&h));
        let s = m.snapshot(t).state;
        assert_eq!((s.frames, s.cycle), (0, None));
    }

    #[test]
    fn latency_is_receipt_minus_frame_timestamp() {
        let mut m = Model::new(RUN, 16, 10, 50);
        let t = Instant::now();
        assert_eq!(m.snapshot(t).state.latency_ms, None);
        for seq in 0..5u64 {
            let h = FrameHeader {
                run_id: RUN,
                sequence: seq,
                timestamp_ns: 1_000_000_000 + seq * 1_000_000,
                ..Default::default()
            };
            m.on_frame_header(&h);
            // received 3 ms after its timestamp
            let now_ns = h.timestamp_ns + 3_000_000;
            m.on_estimate(&estimate(seq, 16, 0.0), t, now_ns);
        }
        let l = m.snapshot(t).state.latency_ms.unwrap();
        assert!((l - 3.0).abs() < 1e-9, "{l}");
    }

    #[test]
    fn frame_rate_follows_the_frames_and_falls_to_zero() {
        let mut m = Model::new(RUN, 16, 10, 50);
        let t0 = Instant::now();
        m.on_estimate(&estimate(0, 16, 0.0), t0, 0);
        for seq in 1..50 {
            m.on_estimate(&estimate(seq, 16, 0.0), t0, 0);
        }
        m.tick(t0 + Duration::from_secs(2));
        // 49 frames after the first, plus the first one counted at t0: 50 frames in 2 s
        assert!((m.snapshot(t0).state.frames_per_s - 25.0).abs() < 1e-9);
        m.tick(t0 + Duration::from_secs(4));
        assert_eq!(m.snapshot(t0).state.frames_per_s, 0.0);
    }

    #[test]
    fn state_json_has_the_public_fields() {
        let mut m = Model::new(RUN, 16, 10, 50);
        let v = serde_json::to_value(&m.snapshot(Instant::now()).state).unwrap();
        for k in [
            "frames",
            "cycle",
            "pp_deg",
            "pp_se_deg",
            "phase_deg",
            "phase_se_deg",
            "frames_per_s",
            "lost",
            "alarms",
            "latency_ms",
            "end_state",
        ] {
            assert!(v.get(k).is_some(), "{k} missing from {v}");
        }
        assert!(v["alarms"].as_array().unwrap().is_empty());
        assert!(v["latency_ms"].is_null());
        assert_eq!(v["run_id"], "42");
    }

    /// The sink's detector runs here: a step in the p-p after a steady baseline raises an
    /// alarm that reaches the state and the series, and nothing before it.
    #[test]
    fn a_p_p_step_raises_an_alarm_in_the_view() {
        let mut m = Model::new(RUN, 4, 10, 10);
        let t = Instant::now();
        // noise of +-0.3 SE (deterministic), SE 0.5 mdeg; a 10 mdeg drop (20 SE) at cycle 30
        for c in 0..40u64 {
            let wiggle = [0.00015, -0.0001, 0.00005, -0.00015, 0.0001][c as usize % 5];
            let pp = if c < 30 { 0.43 } else { 0.42 } + wiggle;
            m.on_harmonics(&cycle_harmonics(c, pp));
            if c < 30 {
                assert!(
                    m.snapshot(t).state.alarms.is_empty(),
                    "alarm before the step, cycle {c}"
                );
            }
        }
        let s = m.snapshot(t);
        let a = s.state.alarms.first().expect("no alarm after a 20-SE drop");
        assert_eq!(a.quantity.as_str(), "pp");
        assert_eq!(a.direction.as_str(), "down");
        assert!((30..=33).contains(&a.cycle), "alarm at cycle {}", a.cycle);
        assert_eq!(s.series.alarms.len(), s.state.alarms.len());
        let v = serde_json::to_value(&s.state.alarms[0]).unwrap();
        assert_eq!(
            (v["quantity"].as_str(), v["direction"].as_str()),
            (Some("pp"), Some("down"))
        );
    }
}
