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

use crate::harmonics::{self, Harmonic, HarmonicsPlan};
use crate::image::Image;
use crate::plan::{FrameEstimate, FrameEstimator, Settings};
use crate::roi::RoiLayout;
use crate::window::Window;
use anyhow::{Context, Result, bail};
use iceoryx2::prelude::*;
use shared::Config;
use shared::services::{self, PeerState};
use shared::wire::{
    self, EstimateMsg, FrameHeader, HarmonicsMsg, MAX_HARMONICS, Status, estimate_kind,
    harmonics_kind,
};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

pub const ROLE: &str = "mv-estimator";
const PEER_POLL: Duration = Duration::from_millis(250);
/// How long the estimator waits for a producer that never shows up.
const STARTUP_TIMEOUT: Duration = Duration::from_secs(30);
const HARMONICS: usize = 3;
/// After a signal, how long the estimator keeps draining frames for the producer's end.
const DRAIN: Duration = Duration::from_millis(1500);

/// What one run did.
#[derive(Debug, Default, Clone)]
pub struct Report {
    pub frames: u64,
    pub ok: u64,
    pub not_ok: u64,
    pub dropped: u64,
    pub cycles: u64,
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

/// Per-cycle accumulation of the phase angles.
struct Cycle {
    cycle: u64,
    angles: Vec<f64>,
    ses: Vec<f64>,
    ok: Vec<bool>,
}

impl Cycle {
    fn new(phases: usize) -> Self {
        Self {
            cycle: 0,
            angles: vec![f64::NAN; phases],
            ses: vec![f64::NAN; phases],
            ok: vec![false; phases],
        }
    }
    fn reset(&mut self, cycle: u64) {
        self.cycle = cycle;
        self.ok.iter_mut().for_each(|v| *v = false);
    }
    fn complete(&self) -> bool {
        self.ok.iter().all(|&v| v)
    }
}

struct Run<'a> {
    cfg: &'a Config,
    run_id: u64,
    phases: usize,
    plan: Option<FrameEstimator>,
    ref_bits: u32,
    cycle: Cycle,
    window: Option<Window>,
    hplan: Option<HarmonicsPlan>,
    hbuf: Vec<Harmonic>,
    report: Report,
    expected: u64,
}

fn estimate_msg(run_id: u64, h: &FrameHeader) -> EstimateMsg {
    EstimateMsg {
        run_id,
        sequence: h.sequence,
        cycle: h.cycle,
        phase: h.phase,
        phases: h.phases,
        ..Default::default()
    }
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
    }
    m
}

impl Run<'_> {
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
                (Some(img), n)
            }
            None => (None, 1),
        };
        let layout = layout_for(self.cfg, w, hgt, mask.as_ref())?;
        let settings = Settings {
            mode: self.cfg.mode,
            flat_field: self.cfg.flat_field.unwrap_or(exposures >= 4),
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

    /// Measures one frame; returns its message.
    fn frame(&mut self, h: &FrameHeader, px: &[u16]) -> Result<EstimateMsg> {
        let mut msg = estimate_msg(self.run_id, h);
        if h.sequence > self.expected {
            msg.dropped_before = h.sequence - self.expected;
            self.report.dropped += msg.dropped_before;
        }
        self.expected = h.sequence + 1;
        self.report.frames += 1;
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
        } else {
            if self.plan.is_none() {
                self.init(h, px)?;
            }
            let plan = self.plan.as_mut().expect("initialised above");
            let (w, hh) = (plan.layout().width, plan.layout().height);
            if h.width as usize != w || h.height as usize != hh {
                msg.status = Status::Invalid as u32;
                wire::set_text(
                    &mut msg.text,
                    &format!(
                        "frame {}: size {}x{} differs from frame 0 ({w}x{hh})",
                        h.sequence, h.width, h.height
                    ),
                );
            } else if h.bit_depth != self.ref_bits {
                msg.status = Status::Invalid as u32;
                wire::set_text(
                    &mut msg.text,
                    &format!(
                        "frame {}: {}-bit frame in a {}-bit run",
                        h.sequence, h.bit_depth, self.ref_bits
                    ),
                );
            } else {
                let e = plan.estimate(px, h.stride as usize, h.bit_depth);
                fill(&mut msg, &e);
            }
        }
        msg.compute_us = t0.elapsed().as_secs_f64() * 1e6;
        let ok = msg.status == Status::Ok as u32;
        if ok {
            self.report.ok += 1;
        } else {
            self.report.not_ok += 1;
        }
        Ok(msg)
    }

    /// Updates the cycle and the window with a frame's result; returns the harmonics
    /// messages of a cycle that just completed.
    fn account(&mut self, msg: &EstimateMsg, out: &mut Vec<HarmonicsMsg>) {
        let phase = msg.phase as usize % self.phases;
        if msg.cycle != self.cycle.cycle {
            self.cycle.reset(msg.cycle);
        }
        let ok = msg.status == Status::Ok as u32;
        self.cycle.angles[phase] = msg.angle_deg;
        self.cycle.ses[phase] = msg.angle_se_deg;
        self.cycle.ok[phase] = ok;
        if let (Some(win), Some(plan)) = (self.window.as_mut(), self.plan.as_ref()) {
            win.push(phase, ok.then(|| (plan.roi_sums(), plan.roi_used())));
        }
        if phase + 1 == self.phases {
            self.report.cycles += 1;
            let nh = harmonics::reportable(self.phases, HARMONICS);
            if nh > 0 && self.cycle.complete() {
                let hp = self.hplan.as_mut().expect("planned for N >= 3");
                let hs = &mut self.hbuf[..nh];
                let mean = hp.analyze(&self.cycle.angles, &self.cycle.ses, hs);
                out.push(harmonics_msg(
                    self.run_id,
                    harmonics_kind::CYCLE,
                    msg.cycle,
                    1,
                    self.phases,
                    hs,
                    mean,
                ));
            }
            if nh > 0
                && let (Some(win), Some(plan)) = (self.window.as_mut(), self.plan.as_ref())
                && let Some(r) =
                    win.result(plan.centres(), plan.weights(), plan.reference_point(), nh)
            {
                out.push(harmonics_msg(
                    self.run_id,
                    harmonics_kind::WINDOW,
                    msg.cycle,
                    r.cycles as u32,
                    self.phases,
                    &r.harmonics,
                    r.mean_deg,
                ));
            }
        }
    }
}

/// Runs the estimator of `pipeline` until end of stream, a signal, `shutdown`, or a dead peer.
pub fn run(cfg: &Config, pipeline: &str, run_id: u64, shutdown: &AtomicBool) -> Result<Report> {
    cfg.validate()?;
    let node = services::create_node(ROLE, pipeline)?;
    let frames = services::open_frames(&node, pipeline, cfg.camera.is_none())?;
    let estimates = services::open_estimates(&node, pipeline)?;
    let harmonics_f = services::open_harmonics(&node, pipeline)?;
    let subscriber = frames.subscriber_builder().create().map_err(|e| {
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
    let harm_pub = harmonics_f
        .publisher_builder()
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .map_err(|e| anyhow::anyhow!("cannot publish harmonics: {e:?}"))?;
    if !services::wait_for_subscribers(&estimates, 1, Duration::from_secs(30))
        || !services::wait_for_subscribers(&harmonics_f, 1, Duration::from_secs(30))
    {
        bail!("mv-sink of pipeline {pipeline} did not subscribe within 30 s");
    }
    let phases = cfg.phases.max(1) as usize;
    let mut run = Run {
        cfg,
        run_id,
        phases,
        plan: None,
        ref_bits: 16,
        cycle: Cycle::new(phases),
        window: None,
        hplan: (phases >= 3).then(|| HarmonicsPlan::new(phases)),
        hbuf: vec![Harmonic::default(); HARMONICS],
        report: Report::default(),
        expected: 0,
    };
    // iceoryx2 0.10 can return Ok(0) (not delivered) from a send even with backpressure
    // when the sink's queue is full: send again while the sink is still subscribed.
    let send_est =
        |m: EstimateMsg| -> Result<()> { deliver(|| est_pub.send_copy(m), &estimates, pipeline) };
    let send_harm = |m: HarmonicsMsg| -> Result<()> {
        deliver(|| harm_pub.send_copy(m), &harmonics_f, pipeline)
    };
    let mut hout = Vec::with_capacity(4);
    let mut last_poll = Instant::now();
    let started = Instant::now();
    let (mut producer_seen, mut failure): (bool, Option<String>) = (false, None);
    let mut ended = false;
    let mut interrupted: Option<Instant> = None;
    'outer: loop {
        let mut got = false;
        loop {
            let sample = match subscriber.receive() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(e) => {
                    failure = Some(format!("receiving frames failed: {e:?}"));
                    break 'outer;
                }
            };
            got = true;
            producer_seen = true;
            let h = *sample.user_header();
            if h.format_version != wire::FORMAT_VERSION || h.run_id != run_id {
                continue;
            }
            if h.is_end() {
                ended = true;
                break 'outer;
            }
            let px: &[u16] = sample.payload();
            if !h.is_bad() && px.len() < h.pixel_count() {
                // a short payload is a bad frame, not a crash
                let mut msg = estimate_msg(run_id, &h);
                msg.status = Status::Invalid as u32;
                wire::set_text(
                    &mut msg.text,
                    &format!("frame {}: payload shorter than its header says", h.sequence),
                );
                run.report.frames += 1;
                run.report.not_ok += 1;
                run.expected = h.sequence + 1;
                send_est(msg)?;
                continue;
            }
            let msg = match run.frame(&h, px) {
                Ok(m) => m,
                Err(e) => {
                    failure = Some(format!("{e:#}"));
                    break 'outer;
                }
            };
            drop(sample);
            send_est(msg)?;
            hout.clear();
            run.account(&msg, &mut hout);
            for m in hout.drain(..) {
                send_harm(m)?;
            }
        }
        // SIGINT/SIGTERM (or `shutdown`): the producer got it too and ends its stream; keep
        // draining its last frames so no result of a frame already read is lost, for at most
        // DRAIN after the signal.
        match interrupted {
            Some(t) if t.elapsed() > DRAIN => break,
            Some(_) => {
                if !got {
                    std::thread::sleep(Duration::from_micros(200));
                }
            }
            None => {
                if shutdown.load(Ordering::Relaxed)
                    || (!got && node.wait(Duration::from_micros(200)).is_err())
                {
                    interrupted = Some(Instant::now());
                }
            }
        }
        if last_poll.elapsed() >= PEER_POLL {
            last_poll = Instant::now();
            match services::peer_state(pipeline, "mv-producer") {
                PeerState::Alive => producer_seen = true,
                PeerState::Dead => {
                    failure = Some("mv-producer died (no end of stream)".into());
                    break;
                }
                PeerState::Absent if producer_seen => {
                    // it may have exited right after its end-of-stream: drain once more
                    if let Ok(Some(s)) = subscriber.receive()
                        && s.user_header().is_end()
                    {
                        ended = true;
                        break;
                    }
                    failure = Some("mv-producer exited without end of stream".into());
                    break;
                }
                PeerState::Absent => {
                    if started.elapsed() > STARTUP_TIMEOUT {
                        failure = Some(format!(
                            "mv-producer of pipeline {pipeline} did not appear within {} s",
                            STARTUP_TIMEOUT.as_secs()
                        ));
                        break;
                    }
                }
            }
            if services::peer_state(pipeline, "mv-sink") == PeerState::Dead {
                bail!("mv-sink died; estimator of pipeline {pipeline} stops");
            }
        }
    }
    // end of stream for the sink, in every case, so it flushes and exits
    let end = EstimateMsg {
        run_id,
        kind: estimate_kind::END_OF_STREAM,
        sequence: run.expected,
        ..Default::default()
    };
    let mut end = end;
    if let Some(f) = &failure {
        wire::set_text(&mut end.text, f);
    } else if interrupted.is_some() {
        wire::set_text(&mut end.text, wire::INTERRUPTED);
    }
    send_est(end)?;
    if let Some(f) = failure {
        bail!("{f}");
    }
    if !ended {
        tracing::warn!("stopped by signal before end of stream");
    }
    run.report.interrupted = interrupted.is_some();
    Ok(run.report)
}

/// Sends until a subscriber received the message; gives up (error) once the sink is gone.
fn deliver<P: std::fmt::Debug + ZeroCopySend, E: std::fmt::Debug>(
    mut send: impl FnMut() -> Result<usize, E>,
    factory: &iceoryx2::service::port_factory::publish_subscribe::PortFactory<services::Ipc, P, ()>,
    pipeline: &str,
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
