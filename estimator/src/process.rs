//! The `mv-estimator` process: subscribes to the frames of a pipeline, runs the core on each,
//! and publishes per-frame estimates, per-cycle harmonics and the running window.
//!
//! Policy:
//! - Frame 0 (the first frame of the run) is the reference; if it cannot be read the run
//!   cannot be measured and the process exits with an error naming it.
//! - A bad, mis-sized or mis-typed frame keeps its row: it is published with a status and
//!   the reason, and the run goes on.
//! - Overflow: the frames service uses backpressure for replay (the producer waits, no frame
//!   is lost) and drop-oldest for a live camera; every sequence gap is counted and reported
//!   (`dropped_before`), never silent. Results are published with backpressure: a slow sink
//!   slows the estimator, never loses results.
//! - A dead or vanished producer or sink is noticed within 2 s (iceoryx2 node liveness);
//!   the estimator then publishes what it has, ends the stream and exits with an error that
//!   names the dead process.

use crate::cycle::{CycleTracker, PathVerdict, Placement, Trajectory};
use crate::harmonics::Harmonic;
use crate::image::Image;
use crate::pivot::{PivotLine, PivotVerdict};
use crate::plan::{AMBIGUOUS_PERIODS, FrameEstimate, FrameEstimator, Settings, StageTimes, layers};
use crate::roi::RoiLayout;
use crate::window::Window;
use anyhow::{Context, Result, bail};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSub;
use shared::Config;
use shared::services::{self, Heartbeat, Ipc, PeerState};
use shared::wire::{
    self, EstimateMsg, FrameHeader, HarmonicsMsg, MAX_HARMONICS, MAX_ROI_STATE, RoiStateMsg,
    Status, estimate_kind, harmonics_kind,
};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

pub const ROLE: &str = "mv-estimator";
const PEER_POLL: Duration = Duration::from_millis(250);
/// How long the estimator waits for a producer that never shows up.
const STARTUP_TIMEOUT: Duration = Duration::from_secs(30);
const HARMONICS: usize = 3;
/// The reason of an `ok` frame that the period check alone left `ambiguous` and the smooth
/// path of the frames before it placed ([`Run::vouch_by_path`]).
const VOUCHED_BY_PATH: &str = "periodic structure: a pose shifted by whole periods fits the frame \
                               about as well; the smooth path of the frames before it places it";
/// The reason of an `ok` frame of the learning cycle that the period check alone left
/// `ambiguous` and the cycle's unwrapped path placed ([`Run::judge_by_learnt_cycle`]).
const VOUCHED_BY_LEARNT: &str = "periodic structure: a pose shifted by whole periods fits the \
                                 frame about as well; the learning cycle's smooth path places it";
/// The reason of a frame of the learning cycle a period off the cycle's unwrapped path.
const OFF_LEARNT_CYCLE: &str = "periodic structure: the pose is one period off the smooth path \
                                of the learning cycle";
/// The reason of an `ok` frame that the period check alone left `ambiguous` and the pivot
/// of the run's frames placed ([`Run::vouch_by_pivot`]).
const VOUCHED_BY_PIVOT: &str = "periodic structure: a pose shifted by whole periods fits the \
                                frame about as well; the pivot the frames turn about places it";
/// The reason of an `ok` frame a period from other frames (the same phase of the cycle
/// before, the smooth path, the learning cycle's) but on the curve of the pivot the frames
/// turn about ([`Run::overrule_by_pivot`]).
const ON_PIVOT: &str = "periodic structure: the pose lies a whole period from the frames it \
                        was checked against, but on the pivot the frames turn about";
/// The reason of an `ok` frame whose image fit a pose a period away better, measured at the
/// pose on the curve of the pivot the frames turn about ([`Run::check_pivot`]).
const PLACED_BY_PIVOT: &str = "periodic structure: measured again at the pose the pivot the \
                               frames turn about puts it at, a whole period from the one its \
                               image chose";
/// The reason of a frame a period off the curve of the pivot the frames turn about, that did
/// not converge on the curve when measured from there ([`Run::check_pivot`]).
const OFF_PIVOT: &str = "periodic structure: the pose is one period off the pivot the frames \
                         turn about";
/// A frame measured again on the pivot's curve ([`Run::measure_on_pivot`]) must give the
/// angle of its first measurement to within this many of their combined SEs.
const SAME_ANGLE_SE: f64 = 3.0;
/// Frames a pivot is sought from at least ([`crate::pivot::PivotLine`]; two cycles of a
/// strobed recording, when more).
const PIVOT_SEEK_FRAMES: usize = 16;
/// How far, in shortest periods, [`crate::cycle::unwrap_cycle`] looks for a learning frame's
/// slip (two periods along, and the diagonals).
const UNWRAP_REACH_PERIODS: f64 = 2.5;
/// The reason of a frame made `untrusted` by [`layers::STILL_UNTRUSTED`].
const STILL_DOMINATES: &str = "much of the texture inside the ROIs stays still (a substrate as \
                               bright as the plate?): the angle may be pulled towards zero by \
                               more than a tenth of itself; choose ROIs on the plate's own \
                               structure";
/// Frames held to find the moving part of a non-periodic recording (a calibration series).
const AUTO_MASK_FRAMES: usize = 8;

/// Frames of a non-periodic recording (a calibration series) that the static layer is
/// learnt from; a strobed one uses its first cycle.
const STATIC_LAYER_FRAMES: usize = 16;
/// Shortest interval between two ROI state messages (displays need a few per second).
const ROI_STATE_EVERY: Duration = Duration::from_millis(250);
/// How long the estimator waits for the sink to subscribe.
const SINK_TIMEOUT: Duration = Duration::from_secs(30);
/// After a signal, how long the estimator keeps draining frames for the producer's end.
const DRAIN: Duration = Duration::from_millis(1500);
/// How long a failing estimator keeps its result publishers after the end of stream: a
/// sink that has not received from them yet loses what they queued when they go (as the
/// frames do, see `services::attached_service`). A run that fails at its first frame (an
/// unreadable reference) lost frame 0's row and the failure's message so on a loaded
/// machine. Well inside the launcher's grace before it signals the others.
const FAIL_LINGER: Duration = Duration::from_millis(300);

/// What one run did.
#[derive(Debug, Default, Clone)]
pub struct Report {
    pub frames: u64,
    pub ok: u64,
    pub not_ok: u64,
    /// Lost in transport (before the estimator).
    pub dropped: u64,
    /// Lost by the source (camera sequence gaps, files missing from the numbering).
    pub lost_at_source: u64,
    pub cycles: u64,
    /// Frames measured two at a time (beside the next or the previous frame).
    pub paired: u64,
    /// Stopped by SIGINT/SIGTERM (after draining the producer's last frames).
    pub interrupted: bool,
}

/// Builds the ROI layout of a run from the config: an explicit list, or tiles over the mask,
/// or (neither given) tiles over the whole frame.
pub fn layout_for(
    cfg: &Config,
    width: usize,
    height: usize,
    mask: Option<&Image>,
) -> Result<RoiLayout> {
    let size = cfg.roi_size as usize;
    if let Some(path) = &cfg.rois {
        return Ok(RoiLayout::from_file(path, width, height)?);
    }
    if let (Some(m), Some(path)) = (mask, &cfg.mask) {
        return Ok(RoiLayout::from_mask(m, size, path)?);
    }
    Ok(RoiLayout::rectangle(
        width,
        height,
        crate::roi::Roi {
            x: 0,
            y: 0,
            w: width,
            h: height,
        },
        size,
    )?)
}

struct Run<'a> {
    cfg: &'a Config,
    run_id: u64,
    phases: usize,
    plan: Option<FrameEstimator>,
    /// A second copy of the plan, made once the plan is complete (built, static layer
    /// learnt) in a strobed run: it measures the odd frames, the plan the even ones, so
    /// that two frames can be measured at once on two or more threads ([`Run::frame_pair`]).
    /// Each copy's state (kept rates, period rechecks) follows the same frames whatever the
    /// timing and the number of threads, so the results do not depend on either.
    twin: Option<FrameEstimator>,
    ref_bits: u32,
    cycles: CycleTracker,
    /// Per phase (periodic recordings only): the last ok frame's translation and angle.
    last_pose: Vec<Option<([f64; 2], f64)>>,
    /// The warm start before the current frame (restored when its estimate is suspect).
    warm: ([f64; 2], f64),
    /// The smooth path of the frames' poses, for [`Run::check_path`].
    path: Trajectory,
    /// The lattice of the plan's periods that [`Run::check_path`] looks for slips by
    /// (computed at the first check: the periods are fixed for a run).
    lattice: Vec<[f64; 2]>,
    /// The learning cycle's frames on its unwrapped path ([`crate::cycle::unwrap_cycle`]):
    /// sequence number and translation, judged by [`Run::judge_by_learnt_cycle`].
    learnt_path: Vec<(u64, [f64; 2])>,
    /// The pivot the frames turn about, for [`Run::check_pivot`] and
    /// [`Run::vouch_by_pivot`].
    pivot: PivotLine,
    window: Option<Window>,
    report: Report,
    expected: u64,
    /// The first frames, held until the moving part is found in them (start without a
    /// mask) and the static layer is learnt from them.
    held: Option<Vec<(FrameHeader, Vec<u16>)>>,
    /// Frames to hold (one cycle, or the first steps of a calibration series).
    hold_count: usize,
    /// The mask found from the held frames.
    auto_mask: Option<Image>,
}

/// Where [`Run::place_by_pivot`] put a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
enum OnPivot {
    /// On the curve, as measured.
    On,
    /// A period off it, and measured again there: `ok` ([`Run::measure_on_pivot`]).
    Measured,
    /// A period off it, not measured again (or that failed): the translation on it.
    Off([f64; 2]),
    /// Not placed (no curve, or an angle it does not judge).
    Unplaced,
}

/// The copy of the plan that measures frame `sequence`: the twin the odd ones, once it
/// exists (see [`Run::twin`]); the fields apart, so a caller can borrow others beside it.
fn copy_for<'p>(
    plan: &'p Option<FrameEstimator>,
    twin: &'p Option<FrameEstimator>,
    sequence: u64,
) -> Option<&'p FrameEstimator> {
    match twin {
        Some(t) if sequence % 2 == 1 => Some(t),
        _ => plan.as_ref(),
    }
}

/// Whether a held frame is whole and of the first good frame's size and bit depth.
fn like_the_first((h, px): &&(FrameHeader, Vec<u16>), h0: &FrameHeader) -> bool {
    !h.is_bad()
        && (h.width, h.height, h.bit_depth) == (h0.width, h0.height, h0.bit_depth)
        && px.len() >= h.pixel_count()
}

/// Frames of `w x h` pixels given with a row stride, each copied without its padding
/// (what [`crate::automask`] takes).
fn dense_frames<'a>(
    frames: impl Iterator<Item = (&'a [u16], usize)>,
    w: usize,
    h: usize,
) -> Vec<Vec<u16>> {
    frames
        .map(|(px, stride)| {
            (0..h)
                .flat_map(|r| px[r * stride..r * stride + w].iter().copied())
                .collect()
        })
        .collect()
}

/// Whether the run learns the static layer from its first frames.
fn learns_static(cfg: &Config) -> bool {
    cfg.static_layer && cfg.mode == shared::config::Mode::Iterative
}

/// Why a background (mirror) image cannot be one: all pixels equal, or over half of them
/// at a full scale (8, 10, 12, 14 or 16 bits).
fn blank_background(img: &Image) -> Option<&'static str> {
    let (lo, hi) = img
        .data
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    let full = [8, 10, 12, 14, 16]
        .iter()
        .any(|b| hi == ((1u32 << b) - 1) as f32);
    let at_top = img.data.iter().filter(|&&v| v == hi).count();
    if lo == hi {
        Some("blank (all pixels equal)")
    } else if full && at_top * 2 > img.data.len() {
        Some("saturated (over half the pixels at full scale)")
    } else {
        None
    }
}

fn estimate_msg(run_id: u64, h: &FrameHeader) -> EstimateMsg {
    EstimateMsg {
        run_id,
        sequence: h.sequence,
        cycle: h.cycle,
        phase: h.phase,
        phases: h.phases,
        capture_ns: h.timestamp_ns,
        ..Default::default()
    }
}

/// "frame 5 (frames/frame_00005.png)": the frame's index and, for frames read from files,
/// where it came from (the producer puts the file, and the page of a TIFF stack, in a good
/// frame's header text).
fn frame_label(h: &FrameHeader) -> String {
    let at = wire::text(&h.text);
    if at.is_empty() {
        format!("frame {}", h.sequence)
    } else {
        format!("frame {} ({at})", h.sequence)
    }
}

/// Marks `msg` invalid with `reason` prefixed by the frame's label, and says so on stderr
/// (as the producer does for bad frames).
fn set_invalid(msg: &mut EstimateMsg, h: &FrameHeader, reason: &str) {
    let text = format!("{}: {reason}", frame_label(h));
    eprintln!("mv-estimator: invalid {text}");
    msg.status = Status::Invalid as u32;
    wire::set_text(&mut msg.text, &text);
}

fn fill(msg: &mut EstimateMsg, e: &FrameEstimate) {
    msg.status = e.status as u32;
    msg.rois_used = e.rois_used as u32;
    msg.rois_rejected = e.rois_rejected as u32;
    msg.iterations = e.iterations as u32;
    if e.status == Status::Ok {
        msg.angle_deg = e.angle_deg;
        msg.angle_se_deg = e.angle_se_deg;
        msg.tx_px = e.tx_px;
        msg.ty_px = e.ty_px;
        msg.rms_px = e.rms_px;
        // why an `ok` frame is trusted where that is not plain (a pose placed by the path
        // or the pivot)
        wire::set_text(&mut msg.text, e.reason);
        msg.angle_lsq_deg = e.lsq_deg;
        msg.angle_wlsq_deg = e.wlsq_deg;
        if let Some(p) = e.pairs {
            msg.angle_pairs_deg = p.mean;
            msg.angle_pairs_se_deg = p.se;
        }
        if let Some(p) = e.pairs_weighted {
            msg.angle_pairs_w_deg = p.mean;
            msg.angle_pairs_w_se_deg = p.se;
        }
    } else {
        msg.rms_px = e.rms_px;
        wire::set_text(&mut msg.text, e.reason);
    }
}

fn harmonics_msg(
    run_id: u64,
    kind: u32,
    cycle: u64,
    window: u32,
    phases: usize,
    hs: &[Harmonic],
    mean: f64,
) -> HarmonicsMsg {
    let mut m = HarmonicsMsg {
        run_id,
        kind,
        cycle,
        window_cycles: window,
        phases: phases as u32,
        count: hs.len().min(MAX_HARMONICS) as u32,
        mean_deg: mean,
        ..Default::default()
    };
    for (j, h) in hs.iter().take(MAX_HARMONICS).enumerate() {
        m.pp_deg[j] = h.pp;
        m.pp_se_deg[j] = h.pp_se;
        m.phase_deg[j] = h.phase.to_degrees();
        m.phase_se_deg[j] = h.phase_se.to_degrees();
        m.pp_noise_se_deg[j] = h.pp_noise_se;
        m.phase_noise_se_deg[j] = h.phase_noise_se.to_degrees();
    }
    m
}

impl<'a> Run<'a> {
    fn new(cfg: &'a Config, run_id: u64) -> Self {
        let phases = cfg.phases.max(1) as usize;
        Self {
            cfg,
            run_id,
            phases,
            plan: None,
            twin: None,
            ref_bits: 16,
            cycles: CycleTracker::new(phases, HARMONICS),
            last_pose: vec![None; phases],
            warm: ([0.0; 2], 0.0),
            path: Trajectory::new(phases),
            lattice: Vec::new(),
            learnt_path: Vec::new(),
            pivot: PivotLine::new(PIVOT_SEEK_FRAMES.max(2 * phases)),
            window: None,
            report: Report::default(),
            expected: 0,
            held: (cfg.mask.is_none() && cfg.rois.is_none() || learns_static(cfg)).then(Vec::new),
            hold_count: match (phases >= 3, learns_static(cfg)) {
                (true, _) => phases,
                (false, true) => STATIC_LAYER_FRAMES,
                (false, false) => AUTO_MASK_FRAMES,
            },
            auto_mask: None,
        }
    }

    /// Whether frames are being held for the automatic mask.
    fn holding(&self) -> bool {
        self.held.is_some()
    }

    /// Holds a copy of a frame (header only for a bad one); true once enough are held.
    fn hold(&mut self, h: &FrameHeader, px: &[u16]) -> bool {
        let n = self.hold_count;
        let held = self.held.get_or_insert_with(Vec::new);
        let keep = if h.is_bad() { &[][..] } else { px };
        held.push((*h, keep.to_vec()));
        held.len() >= n
    }

    /// The held frames, after finding the moving part in them when no mask was given.
    fn take_held(&mut self) -> Result<Vec<(FrameHeader, Vec<u16>)>> {
        if self.cfg.mask.is_none() && self.cfg.rois.is_none() {
            self.find_mask()
        } else {
            Ok(self.held.take().unwrap_or_default())
        }
    }

    /// Learns the static layer from the held frames that can be measured (the reference's
    /// size and bit depth), once the plan is built from the first of them.
    fn learn_static(&mut self, held: &[(FrameHeader, Vec<u16>)]) -> Result<()> {
        if !learns_static(self.cfg) {
            return Ok(());
        }
        let Some((h0, px0)) = held
            .iter()
            .find(|(h, px)| !h.is_bad() && !px.is_empty() && px.len() >= h.pixel_count())
        else {
            return Ok(());
        };
        if self.plan.is_none() {
            self.init(h0, px0)?;
        }
        let frames: Vec<(&[u16], usize)> = held
            .iter()
            .filter(|f| like_the_first(f, h0))
            .map(|(h, px)| (&px[..], h.stride as usize))
            .collect();
        self.check_mask(&frames, h0);
        let plan = self.plan.as_mut().expect("initialised above");
        let t0 = Instant::now();
        let learnt = plan.learn_static(&frames, h0.bit_depth);
        let took = learning_times(plan.learned_times(), t0.elapsed());
        let scale_se = plan.scale_se();
        self.cycles.set_scale_se(scale_se);
        if let Some(win) = self.window.as_mut() {
            win.set_scale_se(scale_se);
        }
        match &learnt {
            Some(r) => tracing::info!(
                "static layer separated from {} frames: the {} class shows it (its texture \
                 changes along the plate's path by {:.3} DN^2, the plate's own by {:.3}; on \
                 the sensor it changes by {:.3}); plate {:.0} DN, static layer {:.0} DN{}; \
                 {}; {took}",
                r.frames,
                if r.bright_static {
                    "brighter"
                } else {
                    "darker"
                },
                r.change[0],
                r.change[1],
                r.change[2],
                r.levels[0],
                r.levels[1],
                r.texture_dn
                    .map_or(String::new(), |t| format!(" (texture {t:.1} DN rms)")),
                r.scale.map_or(
                    "too little of it seen to size its uncertainty".to_string(),
                    |u| format!(
                        "a hole interior showed it at {} of the {} px the model samples, the \
                         rest is filled: the motion's scale is uncertain by {:.3} % (in every \
                         SE; {:.3} % with a texture that correlates over a pixel or two, {})",
                        u.observed,
                        u.sampled,
                        100.0 * u.scale_se,
                        100.0 * u.short_range_se,
                        u.long_range_se.map_or(
                            "too little of it seen directly to size it at every lag".to_string(),
                            |l| format!(
                                "{:.3} % with the texture seen around the plate",
                                100.0 * l
                            )
                        )
                    )
                )
            ),
            None => tracing::info!(
                "no static layer inside the ROIs (or too little motion in the first {} frames); \
                 {took}",
                frames.len()
            ),
        }
        if let Some(r) = learnt.as_ref().filter(|r| r.taken_back > 0) {
            tracing::info!(
                "periodic structure: {} of the learning frames lay a whole period off the pivot \
                 the others turn about, and were taken back onto it before the layers were \
                 fitted",
                r.taken_back
            );
        }
        if let Some(share) = plan.still_share() {
            tracing::warn!(
                "much of the texture inside the ROIs stays still while the plate moves (along \
                 the plate's path it changes {:.1} % as much as on the sensor; the generator's \
                 recordings: 0.1-0.6 %): every angle and p-p is pulled towards zero, by up to \
                 {:.1} % of itself, which every standard error now includes (a substrate about \
                 as bright as the plate, or more textured?); choose ROIs on the plate's own \
                 structure, or see the README's Known limits",
                100.0 * share,
                100.0 * plan.still_pull()
            );
        }
        if let Some((contrast, texture)) = learnt.as_ref().and_then(|r| r.weak_contrast()) {
            tracing::warn!(
                "the plate and the static layer seen through its holes differ by {contrast:.0} \
                 DN, less than {} times that layer's own texture ({texture:.1} DN rms): their \
                 separation is poorly conditioned, and angles may be off by more than their \
                 standard errors (a substrate brighter than the plate, in focus: see the \
                 README's Known limits)",
                crate::plan::layers::WEAK_CONTRAST
            );
        }
        // the held frames are measured again with the layers, each from its own pose of
        // the learning pass (a confirmed same-phase start: no coarse stage)
        if self.phases >= 3 {
            let measured = held.iter().filter(|f| like_the_first(f, h0));
            for ((h, _), pose) in measured.zip(plan.learned_poses()) {
                if let Some(p) = pose {
                    self.last_pose[h.phase as usize % self.phases] =
                        Some((p.t, p.angle.to_degrees()));
                }
            }
            self.unwrap_learning_cycle(held, h0);
        }
        self.seed_pivot(held, h0);
        Ok(())
    }

    /// Periodic structure: the pivot sought from the learning frames' poses (on the learning
    /// cycle's unwrapped path where it has one), before they are measured again.
    fn seed_pivot(&mut self, held: &[(FrameHeader, Vec<u16>)], h0: &FrameHeader) {
        if !self.path_lattice() {
            return;
        }
        let Some(plan) = self.plan.as_ref() else {
            return;
        };
        let points: Vec<(f64, [f64; 2])> = held
            .iter()
            .filter(|f| like_the_first(f, h0))
            .zip(plan.learned_poses())
            .filter_map(|((h, _), p)| {
                let p = (*p)?;
                let t = self
                    .learnt_path
                    .iter()
                    .find(|(s, _)| *s == h.sequence)
                    .map_or(p.t, |(_, u)| *u);
                Some((p.angle, t))
            })
            .collect();
        let through = held.last().map_or(0, |(h, _)| h.sequence);
        self.pivot.seed(&points, through, &self.lattice);
        if let Some(p) = self.pivot.pivot() {
            tracing::info!(
                "periodic structure: the learning frames turn about a pivot at ({:.0}, {:.0}) px \
                 from the reference point ({} frames within {:.2} px rms of its curve); a pose \
                 a period off it is measured again on it, or `ambiguous`",
                p.u[0],
                p.u[1],
                p.fitted,
                p.rms
            );
        }
    }

    /// Periodic structure in a strobed recording: the learning cycle's poses unwrapped to
    /// their smooth path ([`crate::cycle::unwrap_cycle`]); a pose a period off it is taken
    /// back (its phase's same-phase start with it), and the frames are judged by that path
    /// when they are measured again ([`Run::judge_by_learnt_cycle`]).
    fn unwrap_learning_cycle(&mut self, held: &[(FrameHeader, Vec<u16>)], h0: &FrameHeader) {
        if !self.path_lattice() {
            return;
        }
        let Some(plan) = self.plan.as_ref() else {
            return;
        };
        let s0 = h0.sequence;
        let pts: Vec<(u64, [f64; 2], f64, usize)> = held
            .iter()
            .filter(|f| like_the_first(f, h0))
            .zip(plan.learned_poses())
            .filter_map(|((h, _), p)| {
                p.map(|p| {
                    (
                        h.sequence - s0,
                        p.t,
                        p.angle,
                        h.phase as usize % self.phases,
                    )
                })
            })
            .take_while(|p| p.0 < self.phases as u64)
            .collect();
        let reach = UNWRAP_REACH_PERIODS * crate::cycle::shortest_period(&self.lattice);
        let path: Vec<_> = pts.iter().map(|p| (p.0, p.1, p.2)).collect();
        let Some(shifts) = crate::cycle::unwrap_cycle(&path, self.phases, &self.lattice, reach)
        else {
            return;
        };
        let mut taken_back = 0;
        for (p, q) in pts.iter().zip(&shifts) {
            let u = [p.1[0] - q[0], p.1[1] - q[1]];
            if q != &[0.0, 0.0] {
                taken_back += 1;
                self.last_pose[p.3] = Some((u, p.2.to_degrees()));
            }
            self.learnt_path.push((s0 + p.0, u));
        }
        if taken_back > 0 {
            tracing::info!(
                "periodic structure: {taken_back} of the learning cycle's {} poses lay a period \
                 off its smooth path and were taken back",
                pts.len()
            );
        }
    }

    /// A frame of the learning cycle measured again, against the cycle's unwrapped path
    /// (`u`, its translation there): an `ok` pose a period off it is `ambiguous` (the next
    /// frame starts from `u`); a pose that the period check left `ambiguous` but lies on it
    /// is `ok` (the smooth cycle is unique, [`crate::cycle::unwrap_cycle`]). The path of the
    /// frames after it goes on from `u`.
    fn judge_by_learnt_cycle(&mut self, h: &FrameHeader, e: &mut FrameEstimate, u: [f64; 2]) {
        let shortest = crate::cycle::shortest_period(&self.lattice);
        let d = [e.tx_px - u[0], e.ty_px - u[1]];
        let on_path = d[0].hypot(d[1]) < 0.25 * shortest;
        let angle = e.angle_deg;
        if e.status == Status::Ok
            && !on_path
            && crate::cycle::slipped_by(d, angle.to_radians(), &self.lattice, 0.25 * shortest)
                .is_some()
        {
            e.status = Status::Ambiguous;
            e.reason = OFF_LEARNT_CYCLE;
            self.start_next_from(h.sequence, u, angle);
        } else if e.status == Status::Ambiguous && e.reason == AMBIGUOUS_PERIODS && on_path {
            e.status = Status::Ok;
            e.reason = VOUCHED_BY_LEARNT;
        }
        self.path
            .seed(h.sequence, h.phase as usize % self.phases, u);
    }

    /// Warns when the given mask misses what moves in the held frames (an inverted mask:
    /// see [`crate::automask::misses_the_motion`]).
    fn check_mask(&self, frames: &[(&[u16], usize)], h0: &FrameHeader) {
        let Some(path) = self.cfg.mask.as_deref() else {
            return;
        };
        let (w, hh) = (h0.width as usize, h0.height as usize);
        let Ok(mask) = Image::load_sized(path, w, hh) else {
            return;
        };
        let dense = dense_frames(frames.iter().copied(), w, hh);
        let refs: Vec<&[u16]> = dense.iter().map(|f| &f[..]).collect();
        if let Some(m) = crate::automask::misses_the_motion(&mask, &refs, w, hh) {
            tracing::warn!(
                "the mask {} covers mostly pixels that do not move in the first {} frames \
                 ({:.0} % of it moves), while {:.0} % of what moves lies outside it: is it \
                 inverted? (non-zero must mark the moving part) The results measure what \
                 the mask covers",
                path.display(),
                refs.len(),
                100.0 * m.inside_moving,
                100.0 * m.moving_outside
            );
        }
    }

    /// Finds the moving part in the held frames (the good ones of the first good frame's
    /// size) and writes it to `out/mask_auto.png`; returns the held frames, in order.
    fn find_mask(&mut self) -> Result<Vec<(FrameHeader, Vec<u16>)>> {
        let held = self.held.take().unwrap_or_default();
        let Some((h0, _)) = held.iter().find(|(h, px)| !h.is_bad() && !px.is_empty()) else {
            return Ok(held); // nothing readable: frame 0's own error will say so
        };
        let (w, hh, stride) = (h0.width as usize, h0.height as usize, h0.stride as usize);
        let frames = dense_frames(
            held.iter()
                .filter(|f| like_the_first(f, h0))
                .map(|(_, px)| (&px[..], stride)),
            w,
            hh,
        );
        let refs: Vec<&[u16]> = frames.iter().map(|f| &f[..]).collect();
        let rough = crate::automask::moving_mask(&refs, w, hh).map_err(|e| {
            anyhow::anyhow!("no --mask or --rois given, and the moving part was not found: {e}")
        })?;
        let mask = refine_mask(&refs, w, hh, rough, self.cfg);
        let path = self.cfg.out.join("mask_auto.png");
        write_mask_png(&path, &mask).with_context(|| format!("cannot write {}", path.display()))?;
        tracing::info!(
            "no mask given: the moving part found in the first {} frames, written to {}",
            refs.len(),
            path.display()
        );
        self.auto_mask = Some(mask);
        Ok(held)
    }

    /// Builds the plan from the reference frame.
    fn init(&mut self, h: &FrameHeader, px: &[u16]) -> Result<()> {
        let (w, hgt) = (h.width as usize, h.height as usize);
        let reference = Image::from_u16(w, hgt, h.stride as usize, px);
        let mask = self
            .cfg
            .mask
            .as_deref()
            .map(|p| Image::load_sized(p, w, hgt).with_context(|| format!("mask {}", p.display())))
            .transpose()?;
        let (background, exposures) = match self.cfg.background.as_deref() {
            Some(p) => {
                let (img, n) = Image::load_sized_counted(p, w, hgt)
                    .with_context(|| format!("background {}", p.display()))?;
                match blank_background(&img) {
                    // (it was used as it is, without a word: flat weights, no flat field).
                    // Not an error: a noise-free synthetic recording's mirror is uniform.
                    Some(why) => {
                        tracing::warn!(
                            "background {}: {why}: it shows no fixed-pattern noise; the run \
                             goes on as without --background (equal ROI weights, no flat field)",
                            p.display()
                        );
                        (None, 1)
                    }
                    None => (Some(img), n),
                }
            }
            None => (None, 1),
        };
        let mask = mask.or_else(|| self.auto_mask.clone());
        let layout = match (&self.auto_mask, &self.cfg.mask, &self.cfg.rois) {
            (Some(m), None, None) => RoiLayout::from_mask_fitted(
                m,
                self.cfg.roi_size as usize,
                Path::new("mask_auto.png"),
            )?,
            _ => layout_for(self.cfg, w, hgt, mask.as_ref())?,
        };
        // one exposure: how much of its pixel-to-pixel pattern is pixel gain
        let share = match &background {
            // (not measured when the flat field is forced off: nothing would use it)
            Some(b) if exposures < 4 && self.cfg.flat_field != Some(false) => {
                crate::fpn::gain_share(b, &reference)
            }
            _ => None,
        };
        let flat_field = self
            .cfg
            .flat_field
            .unwrap_or_else(|| Settings::flat_field_default_for(exposures, share));
        if let Some(s) = share {
            tracing::info!(
                "one mirror exposure: {:.0} % of its pixel-to-pixel pattern is pixel gain, the \
                 rest its shot noise; flat field {}",
                100.0 * s,
                match (flat_field, s >= crate::fpn::GAIN_SHARE_MIN) {
                    (true, true) => "on, with that share of the pattern",
                    (true, false) => "on, smoothed (vignetting and dust only)",
                    (false, _) => "off",
                }
            );
        }
        let settings = Settings {
            mode: self.cfg.mode,
            flat_field,
            pixel_gain_share: share,
            max_angle_deg: self.cfg.max_angle_deg,
            background_exposures: exposures,
            ..Settings::default()
        };
        let n_rois = layout.rois.len();
        let plan = FrameEstimator::new(
            &reference,
            layout,
            background.as_ref(),
            mask.as_ref(),
            settings,
        )
        .context("cannot build the estimator from frame 0")?;
        tracing::info!(
            "{n_rois} ROIs of {} px, reference {w}x{hgt}",
            self.cfg.roi_size
        );
        self.window = Some(Window::new(
            self.phases,
            n_rois,
            self.cfg.window_cycles as usize,
        ));
        self.ref_bits = h.bit_depth;
        self.plan = Some(plan);
        Ok(())
    }

    /// Counts the frames lost before `h` (by the source, or in transport) and `h` itself.
    fn count(&mut self, msg: &mut EstimateMsg, h: &FrameHeader) {
        if h.sequence > self.expected {
            msg.dropped_before = h.sequence - self.expected;
            if h.flags & wire::flags::GAP != 0 {
                msg.lost_at_source = h.dropped.min(msg.dropped_before);
            }
            self.report.dropped += msg.dropped_before - msg.lost_at_source;
            self.report.lost_at_source += msg.lost_at_source;
        }
        self.expected = h.sequence + 1;
        self.report.frames += 1;
    }

    /// The plan that measures frame `sequence` (see [`copy_for`]).
    fn plan_for(&self, sequence: u64) -> Option<&FrameEstimator> {
        copy_for(&self.plan, &self.twin, sequence)
    }
    fn plan_for_mut(&mut self, sequence: u64) -> Option<&mut FrameEstimator> {
        match &mut self.twin {
            Some(t) if sequence % 2 == 1 => Some(t),
            _ => self.plan.as_mut(),
        }
    }

    /// Makes the twin once the plan is complete (see [`Run::twin`]).
    fn make_twin(&mut self) {
        if self.twin.is_none()
            && self.phases >= 3
            && !self.holding()
            && let Some(plan) = self.plan.as_mut()
        {
            let mut twin = plan.clone();
            plan.share_rechecks(&mut twin);
            self.twin = Some(twin);
        }
    }

    /// Whether a received frame is this run's (this wire format, this run id).
    fn ours(&self, h: &FrameHeader) -> bool {
        h.format_version == wire::FORMAT_VERSION && h.run_id == self.run_id
    }

    /// A strobed run's pose of the same phase in the last cycle (the nearest start).
    fn same_phase(&self, h: &FrameHeader) -> Option<([f64; 2], f64)> {
        (self.phases >= 3)
            .then(|| self.last_pose[h.phase as usize % self.phases])
            .flatten()
    }

    /// Whether `h` is a frame the plan can measure as it is (good, the reference's size and
    /// bit depth, a same-phase pose to start from): what [`Run::frame_pair`] needs.
    fn plain(&self, h: &FrameHeader, px: &[u16]) -> bool {
        let Some(plan) = &self.plan else {
            return false;
        };
        !h.is_bad()
            && px.len() >= h.pixel_count()
            && (h.width as usize, h.height as usize) == (plan.layout().width, plan.layout().height)
            && h.bit_depth == self.ref_bits
            && self.same_phase(h).is_some()
    }

    /// Whether `a` may be measured beside the next frame: a plain frame, with the twin and
    /// a second thread to measure on (one thread would only hold `a`'s result back until
    /// the next frame is measured).
    fn may_pair(&self, h: &FrameHeader, px: &[u16]) -> bool {
        self.twin.is_some() && rayon::current_num_threads() >= 2 && self.plain(h, px)
    }

    /// Whether `a` and `b` can be measured at once: `a` may pair, and `b` is the next frame,
    /// plain too (so one goes to the plan and one to the twin).
    fn pairs(&self, (ha, pa): (&FrameHeader, &[u16]), (hb, pb): (&FrameHeader, &[u16])) -> bool {
        self.may_pair(ha, pa) && hb.sequence == ha.sequence + 1 && self.plain(hb, pb)
    }

    /// The run's first frame, when it cannot be the reference (the producer could not
    /// read it, its payload is short, or it is blank or saturated): its `bad_frame` or
    /// `invalid` message, for the results, and
    /// the error that stops the run. Frame 0 is the reference: a later frame in its place
    /// would measure every frame against the wrong pose, `ok` (it did, before this check,
    /// whenever the run held its first frames: without a mask, or learning the static
    /// layer).
    fn unreadable_reference(
        &mut self,
        h: &FrameHeader,
        px: &[u16],
    ) -> Option<(EstimateMsg, String)> {
        let first = self.plan.is_none()
            && self.report.frames == 0
            && self.held.as_ref().is_none_or(|v| v.is_empty());
        if !first {
            return None;
        }
        let short = px.len() < h.pixel_count() || (h.stride as usize) < h.width as usize;
        let unusable = (!h.is_bad() && !short)
            .then(|| {
                let (w, hh) = (h.width as usize, h.height as usize);
                crate::plan::unusable(px, h.stride as usize, w, hh, h.bit_depth)
            })
            .flatten();
        if !(h.is_bad() || short || unusable.is_some()) {
            return None;
        }
        let mut msg = estimate_msg(self.run_id, h);
        self.count(&mut msg, h);
        let why = if h.is_bad() {
            msg.status = Status::BadFrame as u32;
            msg.text = h.text;
            format!("is unreadable: {}", wire::text(&h.text))
        } else {
            // (an all-zero reference blamed its first ROI: "no texture in some direction")
            let why = unusable.unwrap_or("payload shorter than its header says");
            set_invalid(&mut msg, h, why);
            format!("cannot be measured: {}", wire::text(&msg.text))
        };
        self.tally(&msg);
        Some((msg, format!("frame {} (the reference) {why}", h.sequence)))
    }

    /// Measures one frame; returns its message.
    fn frame(&mut self, h: &FrameHeader, px: &[u16]) -> Result<EstimateMsg> {
        let mut msg = estimate_msg(self.run_id, h);
        self.count(&mut msg, h);
        let t0 = Instant::now();
        if h.is_bad() {
            if self.plan.is_none() {
                bail!(
                    "frame {} (the reference) is unreadable: {}",
                    h.sequence,
                    wire::text(&h.text)
                );
            }
            msg.status = Status::BadFrame as u32;
            msg.text = h.text;
        } else if px.len() < h.pixel_count() {
            // a short payload is a bad frame, not a crash
            set_invalid(&mut msg, h, "payload shorter than its header says");
        } else {
            if self.plan.is_none() {
                self.init(h, px)?;
            }
            self.make_twin();
            let (warm, twin, same_phase) = (self.warm, self.twin.is_some(), self.same_phase(h));
            let bits = self.ref_bits;
            let plan = self.plan_for_mut(h.sequence).expect("initialised above");
            let (w, hh) = (plan.layout().width, plan.layout().height);
            if h.width as usize != w || h.height as usize != hh {
                let why = format!(
                    "size {}x{} differs from frame 0 ({w}x{hh})",
                    h.width, h.height
                );
                set_invalid(&mut msg, h, &why);
            } else if h.bit_depth != bits {
                let why = format!("{}-bit frame in a {}-bit run", h.bit_depth, bits);
                set_invalid(&mut msg, h, &why);
            } else {
                // a strobed recording: the same phase of the last cycle is the nearest pose;
                // without one, the last ok frame's (which the other copy may have measured)
                match same_phase {
                    Some((t, angle)) => plan.set_phase_warm_start(angle, t),
                    None if twin => plan.set_warm_start(warm.1, warm.0),
                    None => {}
                }
                let e = plan.estimate(px, h.stride as usize, h.bit_depth);
                self.finish(&mut msg, h, px, e);
            }
        }
        msg.compute_us = t0.elapsed().as_secs_f64() * 1e6;
        self.tally(&msg);
        Ok(msg)
    }

    /// Measures two consecutive frames at once, `a` on its copy of the plan and `b` on the
    /// other (see [`Run::pairs`]); returns their messages in frame order.
    fn frame_pair(
        &mut self,
        (ha, pa): (&FrameHeader, &[u16]),
        (hb, pb): (&FrameHeader, &[u16]),
    ) -> [EstimateMsg; 2] {
        let (mut ma, mut mb) = (estimate_msg(self.run_id, ha), estimate_msg(self.run_id, hb));
        self.count(&mut ma, ha);
        self.count(&mut mb, hb);
        let (sa, sb) = (self.same_phase(ha), self.same_phase(hb));
        let (Some(plan), Some(twin)) = (self.plan.as_mut(), self.twin.as_mut()) else {
            unreachable!("pairs() holds: both copies exist");
        };
        let (pl_a, pl_b) = if ha.sequence % 2 == 1 {
            (twin, plan)
        } else {
            (plan, twin)
        };
        let job =
            |plan: &mut FrameEstimator, h: &FrameHeader, px: &[u16], s: Option<([f64; 2], f64)>| {
                let t0 = Instant::now();
                if let Some((t, angle)) = s {
                    plan.set_phase_warm_start(angle, t);
                }
                let e = plan.estimate(px, h.stride as usize, h.bit_depth);
                (e, t0.elapsed().as_secs_f64() * 1e6)
            };
        let ((ea, ua), (eb, ub)) = rayon::join(|| job(pl_a, ha, pa, sa), || job(pl_b, hb, pb, sb));
        self.report.paired += 2;
        for (msg, h, px, e, us) in [(&mut ma, ha, pa, ea, ua), (&mut mb, hb, pb, eb, ub)] {
            self.finish(msg, h, px, e);
            msg.compute_us = us;
            self.tally(msg);
        }
        [ma, mb]
    }

    /// A measured frame's estimate into its message (after the period-jump check).
    fn finish(&mut self, msg: &mut EstimateMsg, h: &FrameHeader, px: &[u16], mut e: FrameEstimate) {
        let image_ambiguous = e.status == Status::Ambiguous && e.reason == AMBIGUOUS_PERIODS;
        let measured_ok = e.status == Status::Ok;
        let learnt = self
            .learnt_path
            .iter()
            .find(|(s, _)| *s == h.sequence)
            .map(|(_, u)| *u);
        if let Some(u) = learnt {
            self.judge_by_learnt_cycle(h, &mut e, u);
        } else if image_ambiguous && self.phases >= 3 {
            self.vouch_by_path(h, &mut e);
        }
        if image_ambiguous && e.status == Status::Ambiguous {
            self.vouch_by_pivot(h, px, &mut e);
        }
        if e.status == Status::Ambiguous && self.phases >= 3 {
            // the pose this phase started from may itself be a period off: the next cycle's
            // frame of this phase starts afresh (the coarse stage and the full period check)
            self.last_pose[h.phase as usize % self.phases] = None;
        }
        if e.status == Status::Ok {
            self.check_period_jump(h, &mut e);
        }
        if self.phases >= 3 && !image_ambiguous && learnt.is_none() {
            self.check_path(h, &mut e);
        }
        if measured_ok && e.status == Status::Ambiguous {
            self.overrule_by_pivot(h, px, &mut e);
        }
        if e.status == Status::Ok && !image_ambiguous {
            self.check_pivot(h, px, &mut e);
        }
        // (after the jump check: the pose stays a warm start, it is measured as well as the
        // recording allows)
        if e.status == Status::Ok
            && self.plan.as_ref().map_or(0.0, |p| p.still_pull()) > layers::STILL_UNTRUSTED
        {
            e.status = Status::Untrusted;
            e.reason = STILL_DOMINATES;
        }
        if e.status == Status::Invalid {
            set_invalid(msg, h, e.reason);
        } else {
            fill(msg, &e);
        }
    }

    fn tally(&mut self, msg: &EstimateMsg) {
        if msg.status == Status::Ok as u32 {
            self.report.ok += 1;
        } else {
            self.report.not_ok += 1;
        }
    }

    /// Whether the plan has periods for the path to look for slips by: then their lattice
    /// is in `lattice` (computed at the first call: the periods are fixed for a run).
    fn path_lattice(&mut self) -> bool {
        let Some(plan) = self.plan.as_ref() else {
            return false;
        };
        if plan.periods().is_empty() {
            return false;
        }
        if self.lattice.is_empty() {
            self.lattice = crate::plan::period_lattice(plan.periods(), crate::plan::PATH_REACH_PX);
        }
        true
    }

    /// The warm start after frame `seq`: translation `t` at `angle` (degrees), here and in
    /// the copy of the plan that measured that frame.
    fn start_next_from(&mut self, seq: u64, t: [f64; 2], angle: f64) {
        self.warm = (t, angle);
        if let Some(plan) = self.plan_for_mut(seq) {
            plan.set_warm_start(angle, t);
        }
    }

    /// Strobed recordings: an ok pose a whole period off the smooth path of the frames
    /// before it ([`crate::cycle::Trajectory`]) is `ambiguous`, and the next frame starts
    /// from the pose on the path.
    fn check_path(&mut self, h: &FrameHeader, e: &mut FrameEstimate) {
        if !self.path_lattice() {
            return;
        }
        if e.status != Status::Ok {
            // left out of the path (a gap the extrapolation allows for)
            return;
        }
        let t = [e.tx_px, e.ty_px];
        let angle = e.angle_deg;
        let phase = h.phase as usize % self.phases;
        let verdict = self
            .path
            .check(h.sequence, phase, t, angle.to_radians(), &self.lattice);
        match verdict {
            PathVerdict::Pass => return,
            PathVerdict::Slipped(back) => {
                e.reason = "periodic structure: the pose is one period off the smooth path of \
                            the frames before it";
                self.start_next_from(h.sequence, back, angle);
            }
            PathVerdict::CannotTell => {
                e.reason = "periodic structure: the pose is one period off the smooth path of \
                            the frames before it, and which of them slipped is not known";
            }
        }
        e.status = Status::Ambiguous;
        self.last_pose[phase] = None;
    }

    /// Strobed recordings: a frame that the period check left `ambiguous` (its image fits a
    /// pose shifted by whole periods about as well) is `ok` where the smooth path of the
    /// frames before it vouches for it ([`crate::cycle::Trajectory::place`]); the reason
    /// says so. Where the path puts it a period off, it stays `ambiguous` and the next frame
    /// starts from the pose on the path.
    fn vouch_by_path(&mut self, h: &FrameHeader, e: &mut FrameEstimate) {
        if !self.path_lattice() {
            return;
        }
        let phase = h.phase as usize % self.phases;
        let angle = e.angle_deg;
        let t = [e.tx_px, e.ty_px];
        match self
            .path
            .place(h.sequence, phase, t, angle.to_radians(), &self.lattice)
        {
            Placement::Vouched => {
                e.status = Status::Ok;
                e.reason = VOUCHED_BY_PATH;
            }
            // still `ambiguous`, but the next frame starts from the pose on the path
            Placement::Back(back) => {
                self.start_next_from(h.sequence, back, angle);
            }
            Placement::OnPath | Placement::Unplaced => {}
        }
    }

    /// Periodic structure: an ok pose a whole period off the curve of the pivot the frames
    /// turn about ([`crate::pivot`]) is measured again from the pose a period back, on the
    /// curve ([`FrameEstimator::estimate_at`]): where it converges there, that is the
    /// frame's `ok` answer (the reason says so), otherwise the frame is `ambiguous` and the
    /// next frame starts from the pose on the curve. A pose on the curve follows it (its
    /// drift).
    fn check_pivot(&mut self, h: &FrameHeader, px: &[u16], e: &mut FrameEstimate) {
        if !self.path_lattice() {
            return;
        }
        let angle = e.angle_deg;
        let t = [e.tx_px, e.ty_px];
        let back = match self
            .pivot
            .judge(h.sequence, angle.to_radians(), t, &self.lattice)
        {
            PivotVerdict::Slipped(back) => back,
            PivotVerdict::Moved => {
                tracing::warn!(
                    "periodic structure: from frame {} on, every frame lies a whole period off \
                     the pivot the frames turned about: the device moved (a knock?); the pivot \
                     is no longer used",
                    h.sequence
                );
                return;
            }
            PivotVerdict::On | PivotVerdict::NotJudged => return,
        };
        if self.pivot.may_place() && self.measure_on_pivot(h, px, e, back) {
            return;
        }
        e.status = Status::Ambiguous;
        e.reason = OFF_PIVOT;
        self.start_next_from(h.sequence, back, angle);
        if self.phases >= 3 {
            self.last_pose[h.phase as usize % self.phases] = None;
        }
    }

    /// Measures a frame again from `back`, the pose on the pivot's curve a period from its
    /// own ([`FrameEstimator::estimate_at`]); where it converges there and on the curve, at
    /// the angle the first measurement gave ([`SAME_ANGLE_SE`]), that is the frame's `ok`
    /// answer, with the reason [`PLACED_BY_PIVOT`], and the next frame and this phase's next
    /// start from it. Returns whether it did.
    fn measure_on_pivot(
        &mut self,
        h: &FrameHeader,
        px: &[u16],
        e: &mut FrameEstimate,
        back: [f64; 2],
    ) -> bool {
        let near = crate::pivot::JUDGE_SHARE * crate::cycle::shortest_period(&self.lattice);
        let plan = self
            .plan_for_mut(h.sequence)
            .expect("a measured frame has a plan");
        let again = plan.estimate_at(px, h.stride as usize, h.bit_depth, e.angle_deg, back);
        // converged on the curve, and at the angle the first measurement gave (a shift by a
        // period moves every ROI alike, so both fits see the same rotation; where they
        // disagree, the still content pulls one of them, and which is not known)
        let consistent = (again.angle_deg - e.angle_deg).abs()
            <= SAME_ANGLE_SE * again.angle_se_deg.hypot(e.angle_se_deg);
        let placed = again.status == Status::Ok
            && consistent
            && (again.tx_px - back[0]).hypot(again.ty_px - back[1]) < near
            && self.pivot.on_curve(
                again.angle_deg.to_radians(),
                [again.tx_px, again.ty_px],
                &self.lattice,
            );
        if !placed {
            // the warm start as it was (the measurement moved the plan's)
            let (t, angle) = self.warm;
            self.start_next_from(h.sequence, t, angle);
            return false;
        }
        let (iterations, attempts) = (e.iterations, e.attempts);
        *e = FrameEstimate {
            reason: PLACED_BY_PIVOT,
            iterations: iterations + again.iterations,
            attempts: attempts + again.attempts,
            ..again
        };
        let (t, angle) = ([e.tx_px, e.ty_px], e.angle_deg);
        self.start_next_from(h.sequence, t, angle);
        if self.phases >= 3 {
            self.last_pose[h.phase as usize % self.phases] = Some((t, angle));
        }
        true
    }

    /// Periodic structure: where the curve of the pivot the frames turn about puts a frame
    /// that its image or a check against other frames left `ambiguous`
    /// ([`crate::pivot::PivotLine::place`]); a frame a period off it is measured again from
    /// the pose on it ([`Run::measure_on_pivot`]) while the frames in a row off it are few
    /// ([`crate::pivot::PivotLine::may_place`]).
    fn place_by_pivot(&mut self, h: &FrameHeader, px: &[u16], e: &mut FrameEstimate) -> OnPivot {
        if !self.path_lattice() {
            return OnPivot::Unplaced;
        }
        let t = [e.tx_px, e.ty_px];
        match self.pivot.place(e.angle_deg.to_radians(), t, &self.lattice) {
            Some(None) => OnPivot::On,
            Some(Some(back)) if self.pivot.may_place() && self.measure_on_pivot(h, px, e, back) => {
                OnPivot::Measured
            }
            Some(Some(back)) => OnPivot::Off(back),
            None => OnPivot::Unplaced,
        }
    }

    /// Periodic structure: an `ok` frame that a check against other frames made `ambiguous`
    /// (a period from the same phase of the cycle before, from the smooth path or from the
    /// learning cycle's) is `ok` again where it lies on the curve of the pivot the frames
    /// turn about: then those frames slipped, not this one; the next frame, and this phase's
    /// next, start from it. A period off the curve, it is measured again there
    /// ([`Run::place_by_pivot`]).
    fn overrule_by_pivot(&mut self, h: &FrameHeader, px: &[u16], e: &mut FrameEstimate) {
        if self.place_by_pivot(h, px, e) != OnPivot::On {
            return;
        }
        let (angle, t) = (e.angle_deg, [e.tx_px, e.ty_px]);
        e.status = Status::Ok;
        e.reason = ON_PIVOT;
        self.start_next_from(h.sequence, t, angle);
        if self.phases >= 3 {
            self.last_pose[h.phase as usize % self.phases] = Some((t, angle));
        }
    }

    /// Periodic structure: a frame that the period check left `ambiguous` is `ok` where it
    /// lies on the curve of the pivot the frames turn about; a period off it, it is measured
    /// again there ([`Run::place_by_pivot`]), and where that is not done or fails the next
    /// frame starts from the pose on the curve.
    fn vouch_by_pivot(&mut self, h: &FrameHeader, px: &[u16], e: &mut FrameEstimate) {
        match self.place_by_pivot(h, px, e) {
            OnPivot::On => {
                e.status = Status::Ok;
                e.reason = VOUCHED_BY_PIVOT;
            }
            OnPivot::Off(back) => self.start_next_from(h.sequence, back, e.angle_deg),
            OnPivot::Measured | OnPivot::Unplaced => {}
        }
    }

    /// Periodic recordings: an ok pose that moved by about one period against the same phase
    /// of the previous cycle is `ambiguous`, and the warm start goes back to the pose before
    /// it, so a slip is never inherited by the next frame.
    fn check_period_jump(&mut self, h: &FrameHeader, e: &mut FrameEstimate) {
        let Some(plan) = self.plan.as_ref() else {
            return;
        };
        let t = [e.tx_px, e.ty_px];
        if self.phases >= 3 {
            let phase = h.phase as usize % self.phases;
            // both copies of the plan have the same periods
            if let Some((prev, _)) = self.last_pose[phase]
                && crate::cycle::jumped_a_period(t, prev, e.angle_deg.to_radians(), plan.periods())
            {
                e.status = Status::Ambiguous;
                e.reason = "periodic structure: the pose jumped by one period against the same \
                            phase of the previous cycle";
                let warm = self.warm;
                self.start_next_from(h.sequence, warm.0, warm.1);
                return;
            }
            self.last_pose[phase] = Some((t, e.angle_deg));
        }
        self.warm = (t, e.angle_deg);
    }

    /// Updates the cycle and the window with a frame's result; appends the harmonics
    /// messages of a cycle that just closed (the cycle's own, then the window's).
    fn account(&mut self, msg: &EstimateMsg, out: &mut Vec<HarmonicsMsg>) {
        let phase = msg.phase as usize % self.phases;
        let ok = msg.status == Status::Ok as u32;
        // the per-frame state (ROI sums, leave-one-out angles) of the copy that measured it
        let measured_by = copy_for(&self.plan, &self.twin, msg.sequence);
        if let (Some(win), Some(plan)) = (self.window.as_mut(), measured_by) {
            win.push(
                msg.cycle,
                phase,
                ok.then(|| (plan.roi_sums(), plan.roi_used())),
            );
        }
        let leave_out = measured_by.map_or(&[][..], |p| p.leave_one_out_deg());
        // the cycle pools its frames: their SEs without the few-ROI widening
        // (and without the static layer's scale term, common to the cycle's frames: the
        // cycle's p-p SE takes it whole)
        let scale_se = measured_by.map_or(0.0, |p| p.scale_se());
        let se = crate::rigid::unwidened_se(
            crate::plan::without_scale_se(msg.angle_se_deg, msg.angle_deg, scale_se),
            msg.rois_used as usize,
        );
        let measured = ok.then_some((msg.angle_deg, se, leave_out));
        let Some(closed) = self.cycles.push(msg.cycle, phase, measured) else {
            return;
        };
        self.report.cycles += 1;
        if let Some((hs, mean)) = closed.harmonics {
            let m = harmonics_msg(
                self.run_id,
                harmonics_kind::CYCLE,
                closed.cycle,
                1,
                self.phases,
                hs,
                mean,
            );
            out.push(HarmonicsMsg { scale_se, ..m });
        }
        let nh = self.cycles.reportable();
        if nh > 0
            && let (Some(win), Some(plan)) = (self.window.as_mut(), self.plan.as_ref())
            && let Some(r) = win.result(plan.centres(), plan.weights(), plan.reference_point(), nh)
        {
            let m = harmonics_msg(
                self.run_id,
                harmonics_kind::WINDOW,
                msg.cycle,
                r.cycles as u32,
                self.phases,
                &r.harmonics,
                r.mean_deg,
            );
            out.push(HarmonicsMsg { scale_se, ..m });
        }
    }
}

/// The second step of the automatic mask: ROIs on the first (rough) mask measure the held
/// frames' poses; [`crate::automask::extend_by_motion`] adds what moves with those poses
/// though the first mask's threshold missed it (nearer the pivot), then
/// [`crate::automask::extend_slow`] what moves too little to tell (by its look in frame 0),
/// and [`crate::automask::refine`] erodes away the band they swept. Falls back to the rough
/// mask when it has no room for ROIs (down to a quarter of the run's size) or the refined one
/// has none at the run's size.
fn refine_mask(refs: &[&[u16]], w: usize, h: usize, rough: Image, cfg: &Config) -> Image {
    let size = cfg.roi_size as usize;
    // the poses only steer the mask: where the first mask is too small for ROIs of the run's
    // size (its threshold found only the fastest part), smaller ones measure them
    let Some(layout) = [size, size / 2, size / 4]
        .into_iter()
        .filter(|&s| s >= 16)
        .find_map(|s| RoiLayout::from_mask_fitted(&rough, s, Path::new("mask_auto.png")).ok())
    else {
        return rough;
    };
    let Some((poses, o)) = poses_on(refs, w, h, &rough, layout) else {
        return rough;
    };
    let moved = crate::automask::extend_by_motion(&rough, refs, &poses, o);
    let grown = crate::automask::extend_slow(&moved, refs[0], &poses, o);
    let refined = crate::automask::refine(&grown, &poses, o);
    match RoiLayout::from_mask_fitted(&refined, size, Path::new("mask_auto.png")) {
        Ok(_) => refined,
        Err(_) => rough,
    }
}

/// Each frame's rigid pose: angle in radians and translation of the reference point, px;
/// None where the frame is not `ok`.
pub(crate) type Poses = Vec<Option<(f64, [f64; 2])>>;

/// The held frames' [`Poses`] measured with `layout` on `mask`, and the reference point; None
/// when no estimator can be built on them.
pub(crate) fn poses_on(
    refs: &[&[u16]],
    w: usize,
    h: usize,
    mask: &Image,
    layout: RoiLayout,
) -> Option<(Poses, [f64; 2])> {
    let reference = Image::from_u16(w, h, w, refs[0]);
    let mut fe =
        FrameEstimator::new(&reference, layout, None, Some(mask), Settings::default()).ok()?;
    let poses = refs
        .iter()
        .map(|f| {
            let e = fe.estimate(f, w, 16);
            (e.status == Status::Ok).then(|| (e.angle_deg.to_radians(), [e.tx_px, e.ty_px]))
        })
        .collect();
    Some((poses, fe.reference_point()))
}

/// Writes a 0/1 mask as an 8-bit PNG (255 = moving), owner-only like every result file.
fn write_mask_png(path: &Path, mask: &Image) -> Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let img = ::image::GrayImage::from_fn(mask.width as u32, mask.height as u32, |x, y| {
        ::image::Luma([if mask.at(x as usize, y as usize) > 0.0 {
            255
        } else {
            0
        }])
    });
    let mut png = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut png),
        ::image::ImageFormat::Png,
    )?;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(path)?;
    f.write_all(&png)?;
    Ok(())
}

/// Fills `out` with the layout of `plan` and each ROI's fit in the frame of `msg`: its
/// translation, and its residual about the frame's rigid motion (NaN when the frame or the
/// ROI was not measured).
fn roi_state(out: &mut RoiStateMsg, run_id: u64, plan: &FrameEstimator, msg: &EstimateMsg) {
    let layout = plan.layout();
    let ok = msg.status == Status::Ok as u32;
    out.run_id = run_id;
    out.sequence = msg.sequence;
    out.width = layout.width as u32;
    out.height = layout.height as u32;
    out.angle_deg = msg.angle_deg;
    out.tx_px = msg.tx_px;
    out.ty_px = msg.ty_px;
    let n = layout.rois.len().min(MAX_ROI_STATE);
    out.count = n as u32;
    let (o, a) = (plan.reference_point(), msg.angle_deg.to_radians());
    let (valid, used, t) = (plan.roi_valid(), plan.roi_used(), plan.roi_translations());
    let rois = layout.rois.iter().zip(plan.centres()).zip(t);
    for (i, ((r, &c), &ti)) in rois.take(n).enumerate() {
        let measured = ok && valid.get(i).copied().unwrap_or(false);
        // predicted translation of the centre under the frame's rigid motion
        let pose = crate::plan::Pose {
            angle: a,
            t: [msg.tx_px, msg.ty_px],
        };
        let p = pose.apply(o, c);
        let pred = [p[0] - c[0], p[1] - c[1]];
        let nan = f32::NAN;
        out.rois[i] = wire::RoiState {
            x: r.x as u32,
            y: r.y as u32,
            w: r.w as u32,
            h: r.h as u32,
            sigma_f: plan.sigma_f2()[i].sqrt() as f32,
            residual_px: if measured {
                (ti[0] - pred[0]).hypot(ti[1] - pred[1]) as f32
            } else {
                nan
            },
            dx_px: if measured { ti[0] as f32 } else { nan },
            dy_px: if measured { ti[1] as f32 } else { nan },
            used: (measured && used.get(i).copied().unwrap_or(false)) as u32,
            _reserved: 0,
        };
    }
}

/// The estimator's iceoryx2 ports: frames in, estimates and harmonics out, heartbeats.
struct Ports<'p> {
    pipeline: &'p str,
    node: Node<Ipc>,
    frames: Subscriber<Ipc, [u16], FrameHeader>,
    frames_f: PubSub<Ipc, [u16], FrameHeader>,
    /// Tells the producer that `frames` attached to its new publisher (see
    /// [`services::attached_notifier`]); None when the service could not be opened.
    attached: Option<Notifier<Ipc>>,
    /// The frames publishers `frames` was last connected to.
    publishers: usize,
    estimates: PubSub<Ipc, EstimateMsg, ()>,
    harmonics: PubSub<Ipc, HarmonicsMsg, ()>,
    est_pub: Publisher<Ipc, EstimateMsg, ()>,
    harm_pub: Publisher<Ipc, HarmonicsMsg, ()>,
    /// Lossy: the ROI layout and residuals for displays.
    roi_pub: Publisher<Ipc, RoiStateMsg, ()>,
    roi_sent: Option<Instant>,
    heartbeat: Heartbeat,
}

impl<'p> Ports<'p> {
    /// Creates the node and every port; waits for the sink to subscribe.
    fn open(cfg: &Config, pipeline: &'p str, run_id: u64) -> Result<Self> {
        let node = services::create_node(ROLE, pipeline)?;
        let heartbeat = Heartbeat::new(&node, pipeline, wire::role::ESTIMATOR, run_id)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let frames_f = services::open_frames(&node, pipeline, cfg.camera.is_none())?;
        let estimates = services::open_estimates(&node, pipeline)?;
        let harmonics = services::open_harmonics(&node, pipeline)?;
        let frames = frames_f.subscriber_builder().create().map_err(|e| {
            anyhow::anyhow!(
                "cannot subscribe to {}: {e:?}",
                services::frames_service(pipeline)
            )
        })?;
        let est_pub = estimates
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(|e| anyhow::anyhow!("cannot publish estimates: {e:?}"))?;
        let harm_pub = harmonics
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(|e| anyhow::anyhow!("cannot publish harmonics: {e:?}"))?;
        let attached = services::attached_notifier(&node, pipeline)
            .inspect_err(|e| tracing::warn!("{e}; the producer waits a fixed pause instead"))
            .ok();
        let roi_pub = services::open_roi_state(&node, pipeline)?
            .publisher_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("cannot publish the ROI state: {e:?}"))?;
        let mut ports = Self {
            pipeline,
            node,
            frames,
            frames_f,
            attached,
            publishers: 0,
            estimates,
            harmonics,
            est_pub,
            harm_pub,
            roi_pub,
            roi_sent: None,
            heartbeat,
        };
        ports.wait_for_sink()?;
        Ok(ports)
    }

    /// When a frames publisher appeared since the last call: attaches to it now and tells the
    /// producer, which waits for that word before its first frame.
    fn attach(&mut self) {
        let n = self.frames_f.dynamic_config().number_of_publishers();
        if n > self.publishers {
            if self.frames.update_connections().is_err() {
                return; // tried again on the next call
            }
            if let Some(notifier) = &self.attached {
                let _ = notifier.notify_with_custom_event_id(services::ATTACHED);
            }
        }
        self.publishers = n;
    }

    /// Tells the producer that this estimator reads no more frames, so that it may drop its
    /// publisher (samples still queued when it goes can be lost: see
    /// [`services::attached_service`]).
    fn end_taken(&self) {
        if let Some(notifier) = &self.attached {
            let _ = notifier.notify_with_custom_event_id(services::END_TAKEN);
        }
    }

    /// Waits (beating) until the sink subscribed to both result services.
    fn wait_for_sink(&mut self) -> Result<()> {
        let deadline = Instant::now() + SINK_TIMEOUT;
        while self.estimates.dynamic_config().number_of_subscribers() == 0
            || self.harmonics.dynamic_config().number_of_subscribers() == 0
        {
            self.heartbeat.beat();
            // a producer that started first waits for the word before its first frame
            self.attach();
            if Instant::now() >= deadline {
                bail!(
                    "mv-sink of pipeline {} did not subscribe within {} s",
                    self.pipeline,
                    SINK_TIMEOUT.as_secs()
                );
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        Ok(())
    }

    // iceoryx2 0.10 can return Ok(0) (not delivered) from a send even with backpressure
    // when the sink's queue is full: send again while the sink is still subscribed.
    fn send_estimate(&mut self, m: EstimateMsg) -> Result<()> {
        let publisher = &self.est_pub;
        deliver(
            || publisher.send_copy(m),
            &self.estimates,
            self.pipeline,
            &mut self.heartbeat,
        )
    }

    /// Publishes the ROI state of the frame just measured, at most every ROI_STATE_EVERY
    /// (the first one right after frame 0). Lossy and never blocking: a display's loss.
    fn send_roi_state(&mut self, run: &Run, msg: &EstimateMsg) {
        if self.roi_sent.is_some_and(|t| t.elapsed() < ROI_STATE_EVERY) {
            return;
        }
        let Some(plan) = run.plan_for(msg.sequence) else {
            return;
        };
        self.roi_sent = Some(Instant::now());
        let Ok(sample) = self.roi_pub.loan_uninit() else {
            return;
        };
        let mut sample = sample.write_payload(RoiStateMsg::default());
        roi_state(sample.payload_mut(), run.run_id, plan, msg);
        let _ = sample.send();
    }

    fn send_harmonics(&mut self, m: HarmonicsMsg) -> Result<()> {
        let publisher = &self.harm_pub;
        deliver(
            || publisher.send_copy(m),
            &self.harmonics,
            self.pipeline,
            &mut self.heartbeat,
        )
    }
}

/// Why the frame loop stopped.
enum Stop {
    /// The producer's end of stream arrived.
    Ended,
    /// A signal (or `shutdown`), after draining.
    Interrupted,
    /// A failure upstream (dead producer, unreadable reference, transport error).
    Failed(String),
}

/// The loop's view of the producer and of the signal.
struct Watch {
    started: Instant,
    last_poll: Instant,
    producer_seen: bool,
    interrupted: Option<Instant>,
}

/// Receives and measures every frame queued now; `Ok(Some(stop))` when the stream ended
/// or failed, `Ok(None)` when the queue is empty (`got` says whether any frame came). Two
/// frames queued one after the other are measured at once when [`Run::pairs`] allows it,
/// and published in their order.
fn drain_queue(
    ports: &mut Ports,
    run: &mut Run,
    hout: &mut Vec<HarmonicsMsg>,
    got: &mut bool,
) -> Result<Option<Stop>> {
    let mut next = None;
    loop {
        ports.heartbeat.beat();
        let sample = match next.take() {
            Some(s) => s,
            None => match ports.frames.receive() {
                Ok(Some(s)) => s,
                Ok(None) => return Ok(None),
                Err(e) => {
                    return Ok(Some(Stop::Failed(format!(
                        "receiving frames failed: {e:?}"
                    ))));
                }
            },
        };
        *got = true;
        let h = *sample.user_header();
        if !run.ours(&h) {
            continue;
        }
        if h.is_end() {
            // a recording shorter than the frames held: find the mask in what there is
            return Ok(Some(release_held(ports, run, hout)?.unwrap_or(Stop::Ended)));
        }
        if let Some((msg, why)) = run.unreadable_reference(&h, sample.payload()) {
            drop(sample);
            publish(ports, run, &msg, hout)?;
            return Ok(Some(Stop::Failed(why)));
        }
        if run.holding() {
            let enough = run.hold(&h, sample.payload());
            drop(sample);
            if enough && let Some(stop) = release_held(ports, run, hout)? {
                return Ok(Some(stop));
            }
            continue;
        }
        if run.may_pair(&h, sample.payload()) {
            // the next frame, when it is queued already (an error is met again below)
            if let Ok(Some(second)) = ports.frames.receive() {
                let h2 = *second.user_header();
                if run.ours(&h2)
                    && !h2.is_end()
                    && run.pairs((&h, sample.payload()), (&h2, second.payload()))
                {
                    let msgs = run.frame_pair((&h, sample.payload()), (&h2, second.payload()));
                    drop(sample);
                    drop(second);
                    for msg in &msgs {
                        publish(ports, run, msg, hout)?;
                    }
                    continue;
                }
                next = Some(second);
            }
        }
        let msg = match run.frame(&h, sample.payload()) {
            Ok(m) => m,
            Err(e) => return Ok(Some(Stop::Failed(format!("{e:#}")))),
        };
        drop(sample);
        publish(ports, run, &msg, hout)?;
    }
}

/// Publishes one frame's estimate, the ROI state, and the harmonics of a cycle it closes.
fn publish(
    ports: &mut Ports,
    run: &mut Run,
    msg: &EstimateMsg,
    hout: &mut Vec<HarmonicsMsg>,
) -> Result<()> {
    ports.send_estimate(*msg)?;
    ports.send_roi_state(run, msg);
    hout.clear();
    run.account(msg, hout);
    for m in hout.drain(..) {
        ports.send_harmonics(m)?;
    }
    Ok(())
}

/// Runs `f`, a start-up step that can take seconds (the automatic mask, the static layer's
/// learning: its 16 frames through the coarse stage and the full period check), on a
/// scoped thread while this one keeps beating: the launcher's stall watchdog must not take
/// a long start for a hung process (an 800x600 wide plate with a bright substrate on a
/// loaded machine learnt for more than the default 10 s and was killed as stuck). A panic
/// in `f` goes on as this thread's.
fn beating<T: Send>(heartbeat: &mut Heartbeat, f: impl FnOnce() -> T + Send) -> T {
    while_calling(|| heartbeat.beat(), f)
}

/// Runs `f` on a scoped thread and calls `tick` on this one every 10 ms until it is done
/// (see [`beating`]).
fn while_calling<T: Send>(mut tick: impl FnMut(), f: impl FnOnce() -> T + Send) -> T {
    std::thread::scope(|s| {
        let job = s.spawn(f);
        while !job.is_finished() {
            tick();
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        job.join().unwrap_or_else(|p| std::panic::resume_unwind(p))
    })
}

/// The held frames: finds the moving part in them (start without a mask), learns the
/// static layer from them, then measures and publishes them in order. `Some(stop)` when
/// that failed.
fn release_held(
    ports: &mut Ports,
    run: &mut Run,
    hout: &mut Vec<HarmonicsMsg>,
) -> Result<Option<Stop>> {
    if !run.holding() {
        return Ok(None);
    }
    let held = match beating(&mut ports.heartbeat, || run.take_held()) {
        Ok(h) => h,
        Err(e) => return Ok(Some(Stop::Failed(format!("{e:#}")))),
    };
    if let Err(e) = beating(&mut ports.heartbeat, || run.learn_static(&held)) {
        return Ok(Some(Stop::Failed(format!("{e:#}"))));
    }
    // two at a time where they pair (the twin exists from the first of them on)
    let mut rest = held.iter().peekable();
    while let Some((h, px)) = rest.next() {
        ports.heartbeat.beat();
        if let Some((h2, px2)) = rest.peek()
            && run.pairs((h, px), (h2, px2))
        {
            rest.next();
            for msg in run.frame_pair((h, px), (h2, px2)) {
                publish(ports, run, &msg, hout)?;
            }
            continue;
        }
        let msg = match run.frame(h, px) {
            Ok(m) => m,
            Err(e) => return Ok(Some(Stop::Failed(format!("{e:#}")))),
        };
        publish(ports, run, &msg, hout)?;
    }
    Ok(None)
}

impl Watch {
    /// After SIGINT/SIGTERM (or `shutdown`) the producer got it too and ends its stream;
    /// the loop keeps draining its last frames, so no result of a frame already read is
    /// lost, for at most DRAIN. Returns true when the drain time is over.
    fn signal(&mut self, node: &Node<Ipc>, shutdown: &AtomicBool, got: bool) -> bool {
        match self.interrupted {
            Some(t) if t.elapsed() > DRAIN => return true,
            Some(_) => {
                if !got {
                    std::thread::sleep(Duration::from_micros(200));
                }
            }
            None => {
                if shutdown.load(Ordering::Relaxed)
                    || (!got && node.wait(Duration::from_micros(200)).is_err())
                {
                    self.interrupted = Some(Instant::now());
                }
            }
        }
        false
    }

    /// Every PEER_POLL: is the producer alive, gone after its end, or never seen? Is the
    /// sink dead? Returns why the loop must stop, if it must.
    fn peers(&mut self, ports: &mut Ports) -> Result<Option<Stop>> {
        if self.last_poll.elapsed() < PEER_POLL {
            return Ok(None);
        }
        self.last_poll = Instant::now();
        let pipeline = ports.pipeline;
        let stop = match services::peer_state(pipeline, "mv-producer") {
            PeerState::Alive => {
                self.producer_seen = true;
                None
            }
            PeerState::Dead => Some(Stop::Failed("mv-producer died (no end of stream)".into())),
            PeerState::Absent if self.producer_seen => {
                // it may have exited right after its end-of-stream: drain once more
                match ports.frames.receive() {
                    Ok(Some(s)) if s.user_header().is_end() => Some(Stop::Ended),
                    _ => Some(Stop::Failed(
                        "mv-producer exited without end of stream".into(),
                    )),
                }
            }
            PeerState::Absent if self.started.elapsed() > STARTUP_TIMEOUT => {
                Some(Stop::Failed(format!(
                    "mv-producer of pipeline {pipeline} did not appear within {} s",
                    STARTUP_TIMEOUT.as_secs()
                )))
            }
            PeerState::Absent => None,
        };
        if stop.is_none() && services::peer_state(pipeline, "mv-sink") == PeerState::Dead {
            bail!("mv-sink died; estimator of pipeline {pipeline} stops");
        }
        Ok(stop)
    }
}

/// Sends the end of stream to the sink in every case, so that it flushes and exits; its
/// text says why a run that did not end cleanly ended.
fn send_end(ports: &mut Ports, run: &Run, stop: &Stop) -> Result<()> {
    let mut end = EstimateMsg {
        run_id: run.run_id,
        kind: estimate_kind::END_OF_STREAM,
        sequence: run.expected,
        ..Default::default()
    };
    match stop {
        Stop::Failed(f) => wire::set_text(&mut end.text, f),
        Stop::Interrupted => wire::set_text(&mut end.text, wire::INTERRUPTED),
        Stop::Ended => {}
    }
    ports.send_estimate(end)
}

/// Runs the estimator of `pipeline` until end of stream, a signal, `shutdown`, or a dead peer.
pub fn run(cfg: &Config, pipeline: &str, run_id: u64, shutdown: &AtomicBool) -> Result<Report> {
    cfg.validate()?;
    // the estimator's own pool (`threads` workers, 0 = one per core): the ROIs of a sweep,
    // the prefilter's strips and the period hypotheses run on it
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(cfg.threads as usize)
        .thread_name(|i| format!("mv-estimator-{i}"))
        .build()
        .context("cannot start the estimator's worker threads")?;
    tracing::info!(threads = pool.current_num_threads(), "estimator workers");
    if (3..7).contains(&cfg.phases) {
        // harmonic k of N samples per cycle also receives the device's harmonics N-k, N+k, ...
        tracing::warn!(
            "{n} phases per cycle: harmonic 1 also receives the device's harmonic {} (aliasing; \
             no standard error covers it): use 8-16 phases for harmonics",
            cfg.phases - 1,
            n = cfg.phases
        );
    }
    pool.install(|| run_on_pool(cfg, pipeline, run_id, shutdown))
}

fn run_on_pool(cfg: &Config, pipeline: &str, run_id: u64, shutdown: &AtomicBool) -> Result<Report> {
    let mut ports = Ports::open(cfg, pipeline, run_id)?;
    let mut run = Run::new(cfg, run_id);
    let mut hout = Vec::with_capacity(4);
    let mut watch = Watch {
        started: Instant::now(),
        last_poll: Instant::now(),
        producer_seen: false,
        interrupted: None,
    };
    let stop = loop {
        let mut got = false;
        ports.attach();
        if let Some(stop) = drain_queue(&mut ports, &mut run, &mut hout, &mut got)? {
            break stop;
        }
        // a frames publisher is the producer's: seen even when it exits between two polls
        watch.producer_seen |= got || ports.publishers > 0;
        if watch.signal(&ports.node, shutdown, got) {
            break Stop::Interrupted;
        }
        if let Some(stop) = watch.peers(&mut ports)? {
            break stop;
        }
    };
    ports.end_taken();
    // frames still held for the automatic mask keep their rows after a signal too
    let stop = match stop {
        Stop::Interrupted => release_held(&mut ports, &mut run, &mut hout)?.unwrap_or(stop),
        // a failure upstream (a dead producer) still gives the frames already read their rows,
        // when the mask can be found in them; the run's failure stays the one reported
        Stop::Failed(f) => {
            let _ = release_held(&mut ports, &mut run, &mut hout);
            Stop::Failed(f)
        }
        s => s,
    };
    // A signal that arrived while the stream ended still counts as an interruption. The
    // launcher signals the estimator before the producer, so when the producer's end comes
    // first (it reacts at once) the estimator's own signal is already pending: ask the node.
    let stop = match stop {
        Stop::Ended
            if watch.interrupted.is_some()
                || shutdown.load(Ordering::Relaxed)
                || ports.node.wait(Duration::ZERO).is_err() =>
        {
            Stop::Interrupted
        }
        s => s,
    };
    send_end(&mut ports, &run, &stop)?;
    if matches!(stop, Stop::Failed(_)) {
        let until = Instant::now() + FAIL_LINGER;
        while Instant::now() < until {
            ports.heartbeat.beat();
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    match stop {
        Stop::Failed(f) => bail!("{f}"),
        Stop::Interrupted => {
            tracing::warn!("stopped by signal");
            run.report.interrupted = true;
        }
        Stop::Ended => {}
    }
    Ok(run.report)
}

/// Sends until a subscriber received the message; gives up (error) once the sink is gone.
fn deliver<P: std::fmt::Debug + ZeroCopySend, E: std::fmt::Debug>(
    mut send: impl FnMut() -> Result<usize, E>,
    factory: &PubSub<Ipc, P, ()>,
    pipeline: &str,
    heartbeat: &mut Heartbeat,
) -> Result<()> {
    let start = Instant::now();
    let mut last_check = start;
    let mut tries = 0u64;
    loop {
        match send() {
            Ok(n) if n > 0 => return Ok(()),
            Ok(_) => {}
            Err(e) => bail!("sending results failed: {e:?}"),
        }
        tries += 1;
        heartbeat.beat();
        if factory.dynamic_config().number_of_subscribers() == 0 {
            bail!("mv-sink of pipeline {pipeline} is gone; results could not be delivered");
        }
        // a stalled sink (full disk, stopped process) is waited for; a dead one ends the run
        if last_check.elapsed() >= PEER_POLL {
            last_check = Instant::now();
            if services::peer_state(pipeline, "mv-sink") != PeerState::Alive {
                bail!("mv-sink of pipeline {pipeline} died; results could not be delivered");
            }
        }
        // spin briefly (the common case is a queue that frees within microseconds), then
        // back off so a stalled sink does not cost a core
        if tries < 1000 {
            std::thread::yield_now();
        } else {
            std::thread::sleep(Duration::from_micros(500));
        }
    }
}

/// The learning step's time as the log reports it: the learning frames' stages (summed over
/// them), then the separation of the layers with the rest.
fn learning_times(l: StageTimes, total: Duration) -> String {
    let staged = l.total_us();
    let total = total.as_secs_f64() * 1e3;
    format!(
        "learning took {total:.0} ms: measuring the frames {:.0} (prefilter {:.0}, pyramid \
         {:.0}, coarse {:.0}, fine {:.0}, period check {:.0}), the separation and the rest {:.0}",
        staged / 1e3,
        l.prefilter_us / 1e3,
        l.pyramid_us / 1e3,
        l.coarse_us / 1e3,
        l.fine_us / 1e3,
        l.periods_us / 1e3,
        (total - staged / 1e3).max(0.0),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A long start-up step runs on another thread while this one keeps ticking (the
    /// heartbeat), and its value, or its panic, comes back.
    #[test]
    fn a_long_step_runs_while_this_thread_ticks() {
        let mut ticks = 0;
        let v = while_calling(
            || ticks += 1,
            || {
                std::thread::sleep(std::time::Duration::from_millis(200));
                7
            },
        );
        assert_eq!(v, 7);
        // every 10 ms over 200 ms (a loaded machine sleeps longer)
        assert!(ticks >= 3, "{ticks} ticks");
        let r = std::panic::catch_unwind(|| while_calling(|| {}, || panic!("in the step")));
        assert!(r.is_err());
    }
}
