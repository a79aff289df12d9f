//! The `mv-sink` process loop.
//!
//! Order of work: check the output folder (so a refusal costs nothing), create the node
//! `mv-sink/<pipeline>`, subscribe to the estimates and harmonics services (both without safe
//! overflow: the estimator blocks rather than dropping results) and to the ROI state (lossy,
//! optional: a run without it, or a failure to subscribe, only leaves `rois.csv` with its
//! header), create the writer, then loop: take the latest ROI state, drain harmonics (their
//! alarms start the `--on-alarm` command, [`crate::hook`]), drain a batch of estimates, reap
//! finished alarm commands, check the estimator's liveness every [`RunOptions::peer_check`],
//! sleep with `node.wait` when idle.
//!
//! Endings:
//! - END_OF_STREAM estimate: drain the harmonics, fill trailing gaps, finish `complete`;
//! - SIGINT/SIGTERM (`node.wait` errs) or the shutdown flag: finish `interrupted`, `Ok`;
//! - the estimator is Dead, or was seen and is now Absent without END_OF_STREAM: drain what
//!   is queued, finish `peer_died: mv-estimator`, return [`SinkError::PeerDied`];
//! - the estimator never appears within [`RunOptions::startup_timeout`]: finish
//!   `peer_died: mv-estimator (never appeared)`, return [`SinkError::PeerNeverAppeared`].
//!
//! Messages of another run id or wire-format version are counted (`ignored_foreign`) and
//! dropped: two runs on one pipeline name must not mix.

use crate::hook::AlarmHook;
use crate::writer::{Counts, EndState, ResultWriter, RunMeta, WriterError, WriterReport};
use iceoryx2::node::Node;
use iceoryx2::port::ReceiveError;
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use shared::Config;
use shared::services::{
    self, Heartbeat, Ipc, PeerState, ServiceError, create_node, open_estimates, open_harmonics,
    open_roi_state, peer_state,
};
use shared::wire::{EstimateMsg, FORMAT_VERSION, HarmonicsMsg, RoiStateMsg, estimate_kind};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Role (node name prefix) of this process.
pub const ROLE: &str = "mv-sink";
/// Role of the peer whose results the sink writes.
pub const ESTIMATOR: &str = "mv-estimator";
/// After a signal, how long the sink keeps draining results for the estimator's end of stream.
const DRAIN: Duration = Duration::from_millis(3000);
/// At the end of a run, how long the sink waits for `--on-alarm` commands still running.
const HOOK_GRACE: Duration = Duration::from_secs(5);

/// Errors of [`run`]. Each names the pipeline, service, peer or file concerned. In every
/// case the CSV rows received so far are on disk; for `PeerDied` and `PeerNeverAppeared`
/// the summary and plots are written too.
#[derive(Debug, thiserror::Error)]
pub enum SinkError {
    /// Creating the node or opening a service failed.
    #[error(transparent)]
    Service(#[from] ServiceError),
    /// Creating a subscriber failed (too many subscribers: another sink on this pipeline?).
    #[error("cannot subscribe to {service:?} (another sink on this pipeline?): {source}")]
    Subscribe {
        service: String,
        source: SubscriberCreateError,
    },
    /// Creating the heartbeat publisher failed.
    #[error("{0}")]
    Heartbeat(String),
    /// Receiving from a service failed.
    #[error("cannot receive from {service:?}: {source}")]
    Receive {
        service: String,
        source: ReceiveError,
    },
    /// Output folder or file trouble.
    #[error(transparent)]
    Writer(#[from] WriterError),
    /// The estimator died (or vanished) before END_OF_STREAM.
    #[error(
        "{peer} of pipeline {pipeline:?} died before the end of the stream; \
         {frames} frames written, results in {out}"
    )]
    PeerDied {
        peer: String,
        pipeline: String,
        frames: u64,
        out: PathBuf,
    },
    /// The estimator ended the stream early because of a failure upstream.
    #[error("the stream ended early: {reason}; {frames} frames written, results in {out}")]
    Upstream {
        reason: String,
        frames: u64,
        out: PathBuf,
    },
    /// The estimator did not appear in time.
    #[error("{peer} of pipeline {pipeline:?} did not appear within {waited:?}; is it running?")]
    PeerNeverAppeared {
        peer: String,
        pipeline: String,
        waited: Duration,
    },
}

/// Timing knobs of [`run_with`]; [`run`] uses the defaults.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Sleep of `node.wait` when both queues are empty.
    pub poll: Duration,
    /// Interval between liveness checks of the estimator (a death is noticed within this
    /// plus one poll; keep well under 2 s).
    pub peer_check: Duration,
    /// How long the estimator may take to appear.
    pub startup_timeout: Duration,
    /// Estimates handled before the harmonics queue is looked at again.
    pub batch: usize,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            poll: Duration::from_millis(2),
            peer_check: Duration::from_millis(250),
            startup_timeout: Duration::from_secs(30),
            batch: 256,
        }
    }
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct SinkReport {
    pub out_dir: PathBuf,
    pub end_state: EndState,
    pub counts: Counts,
    pub plot_errors: Vec<String>,
    pub wall: Duration,
}

impl SinkReport {
    fn new(r: WriterReport, started: Instant) -> Self {
        Self {
            out_dir: r.out_dir,
            end_state: r.end_state,
            counts: r.counts,
            plot_errors: r.plot_errors,
            wall: started.elapsed(),
        }
    }
}

/// Runs the sink of `pipeline` for run `run_id` with default [`RunOptions`]; see the module
/// docs. `shutdown` set to true ends the run like SIGINT.
pub fn run(
    cfg: &Config,
    pipeline: &str,
    run_id: u64,
    shutdown: &AtomicBool,
) -> Result<SinkReport, SinkError> {
    run_with(cfg, pipeline, run_id, shutdown, &RunOptions::default())
}

/// Why the loop of a run stops; [`Session::end`] turns it into the run's result.
enum Ending {
    /// END_OF_STREAM arrived: the frames the estimator saw, and the reason if the stream
    /// ended because of a failure upstream (empty otherwise).
    EndOfStream(u64, String),
    /// The caller's shutdown flag was set.
    Shutdown,
    /// SIGINT/SIGTERM, and no end of stream came within [`DRAIN`].
    Signal,
    /// The estimator is dead, or absent after it was seen, without END_OF_STREAM; holds the
    /// state found.
    PeerGone(PeerState),
    /// The estimator did not appear within [`RunOptions::startup_timeout`].
    NeverAppeared,
}

fn accept(version: u32, id: u64, run_id: u64) -> bool {
    version == FORMAT_VERSION && id == run_id
}

/// The IPC side of a run: the node and the two subscribers, with the service names their
/// errors carry.
struct Ports {
    // Fields drop in declaration order: harmonics, estimates, then the node, the order in
    // which they went when they were locals of `run_with`.
    harmonics: Subscriber<Ipc, HarmonicsMsg, ()>,
    estimates: Subscriber<Ipc, EstimateMsg, ()>,
    /// The estimator's ROI state (lossy); None if it could not be subscribed (logged).
    rois: Option<Subscriber<Ipc, RoiStateMsg, ()>>,
    /// Beats every round of the loop, so the launcher can tell a stuck sink.
    heartbeat: Heartbeat,
    node: Node<Ipc>,
    est_service: String,
    harm_service: String,
}

impl Ports {
    /// Creates the node `mv-sink/<pipeline>` and subscribes to the estimates, then the
    /// harmonics service of `pipeline`.
    fn open(pipeline: &str, run_id: u64) -> Result<Self, SinkError> {
        let node = create_node(ROLE, pipeline)?;
        let heartbeat = Heartbeat::new(&node, pipeline, shared::wire::role::SINK, run_id)
            .map_err(SinkError::Heartbeat)?;
        let est_service = services::estimates_service(pipeline);
        let harm_service = services::harmonics_service(pipeline);
        let estimates = open_estimates(&node, pipeline)?
            .subscriber_builder()
            .create()
            .map_err(|source| SinkError::Subscribe {
                service: est_service.clone(),
                source,
            })?;
        let harmonics = open_harmonics(&node, pipeline)?
            .subscriber_builder()
            .create()
            .map_err(|source| SinkError::Subscribe {
                service: harm_service.clone(),
                source,
            })?;
        // Display data only: a failure here must not cost the run its results.
        let rois = match open_roi_state(&node, pipeline) {
            Ok(f) => f
                .subscriber_builder()
                .create()
                .map_err(|e| {
                    tracing::warn!(
                        "cannot subscribe to {:?}; rois.csv stays empty: {e:?}",
                        services::roi_state_service(pipeline)
                    )
                })
                .ok(),
            Err(e) => {
                tracing::warn!("{e}; rois.csv stays empty");
                None
            }
        };
        Ok(Self {
            harmonics,
            estimates,
            rois,
            heartbeat,
            node,
            est_service,
            harm_service,
        })
    }
}

/// Creates the result writer in `cfg.out` and logs where the run goes.
fn create_writer(cfg: &Config, pipeline: &str, run_id: u64) -> Result<ResultWriter, SinkError> {
    let writer = ResultWriter::create(
        &cfg.out,
        cfg,
        RunMeta {
            pipeline: pipeline.to_string(),
            run_id,
        },
    )?;
    tracing::info!(
        "mv-sink: pipeline {pipeline:?}, run {run_id}, writing to {}",
        cfg.out.display()
    );
    Ok(writer)
}

/// [`run`] with explicit timing options (tests use short timeouts).
pub fn run_with(
    cfg: &Config,
    pipeline: &str,
    run_id: u64,
    shutdown: &AtomicBool,
    opt: &RunOptions,
) -> Result<SinkReport, SinkError> {
    let started = Instant::now();
    ResultWriter::check_out_dir(&cfg.out, cfg.force)?;
    let ports = Ports::open(pipeline, run_id)?;
    let writer = create_writer(cfg, pipeline, run_id)?;
    let hook = cfg.on_alarm.as_deref().map(|c| AlarmHook::new(c, &cfg.out));
    Session::new(ports, pipeline, run_id, opt, started, hook).run(writer, shutdown)
}

/// The state of a run's loop. The writer is not part of it: the steps that go on borrow
/// it, and [`Session::end`] takes it to finish it.
struct Session<'a> {
    ports: Ports,
    pipeline: &'a str,
    run_id: u64,
    opt: &'a RunOptions,
    started: Instant,
    /// The estimator was alive at a check or sent something (its absence then means gone).
    seen_estimator: bool,
    last_check: Option<Instant>,
    last_progress: Instant,
    /// When `node.wait` reported SIGINT/SIGTERM.
    interrupted: Option<Instant>,
    /// The `--on-alarm` command, if any.
    hook: Option<AlarmHook>,
}

impl<'a> Session<'a> {
    /// A session that has checked nothing yet; `started` is when the run began.
    fn new(
        ports: Ports,
        pipeline: &'a str,
        run_id: u64,
        opt: &'a RunOptions,
        started: Instant,
        hook: Option<AlarmHook>,
    ) -> Self {
        Self {
            ports,
            pipeline,
            run_id,
            opt,
            started,
            seen_estimator: false,
            last_check: None,
            last_progress: Instant::now(),
            interrupted: None,
            hook,
        }
    }

    /// Runs the loop until the run ends, then finishes the writer accordingly.
    fn run(
        mut self,
        mut writer: ResultWriter,
        shutdown: &AtomicBool,
    ) -> Result<SinkReport, SinkError> {
        let ending = self.serve(&mut writer, shutdown);
        let result = ending.and_then(|ending| {
            self.take_roi_state(&mut writer);
            self.end(writer, ending)
        });
        if let Some(h) = &mut self.hook {
            h.finish(HOOK_GRACE);
        }
        result
    }

    /// The loop: per round, check the shutdown flag, drain the harmonics, handle a batch of
    /// estimates, check the estimator every [`RunOptions::peer_check`], log progress, wait.
    /// Returns at the first ending found.
    fn serve(
        &mut self,
        writer: &mut ResultWriter,
        shutdown: &AtomicBool,
    ) -> Result<Ending, SinkError> {
        loop {
            self.ports.heartbeat.beat();
            if shutdown.load(Ordering::Relaxed) {
                return Ok(Ending::Shutdown);
            }
            self.take_roi_state(writer);
            if let Some(h) = &mut self.hook {
                h.poll();
            }
            let nh = self.drain_harmonics(writer)?;
            let (ne, end) = self.drain_estimates(writer, self.opt.batch)?;
            if let Some(end) = end {
                return Ok(end);
            }
            if nh + ne > 0 {
                self.seen_estimator = true;
            }
            if let Some(end) = self.check_estimator(writer)? {
                return Ok(end);
            }
            self.log_progress(writer);
            if let Some(end) = self.wait(nh + ne == 0) {
                return Ok(end);
            }
        }
    }

    /// Hands the latest ROI state of this run, if a new one is queued, to the writer (the
    /// queue is lossy and only the latest matters).
    fn take_roi_state(&self, writer: &mut ResultWriter) {
        let Some(sub) = &self.ports.rois else {
            return;
        };
        let mut latest = None;
        loop {
            match sub.receive() {
                Ok(Some(s)) => {
                    let m: &RoiStateMsg = &s;
                    if accept(m.format_version, m.run_id, self.run_id) {
                        latest = Some(s);
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!("cannot receive the ROI state: {e:?}");
                    break;
                }
            }
        }
        if let Some(s) = latest {
            writer.set_roi_state(&s);
        }
    }

    /// Drains the harmonics queue; returns how many were handled. Each alarm they raise
    /// starts the `--on-alarm` command.
    fn drain_harmonics(&mut self, writer: &mut ResultWriter) -> Result<usize, SinkError> {
        let mut n = 0;
        loop {
            let sample = self
                .ports
                .harmonics
                .receive()
                .map_err(|source| SinkError::Receive {
                    service: self.ports.harm_service.clone(),
                    source,
                })?;
            let Some(sample) = sample else {
                return Ok(n);
            };
            n += 1;
            let m: &HarmonicsMsg = &sample;
            if accept(m.format_version, m.run_id, self.run_id) {
                let alarms = writer.write_harmonics(m)?;
                if let Some(h) = &mut self.hook {
                    alarms.iter().for_each(|a| h.fire(a));
                }
            } else {
                writer.note_ignored();
            }
        }
    }

    /// Handles up to `max` estimates; returns how many, and the end of stream if it came.
    fn drain_estimates(
        &self,
        writer: &mut ResultWriter,
        max: usize,
    ) -> Result<(usize, Option<Ending>), SinkError> {
        let mut n = 0;
        while n < max {
            let sample = self
                .ports
                .estimates
                .receive()
                .map_err(|source| SinkError::Receive {
                    service: self.ports.est_service.clone(),
                    source,
                })?;
            let Some(sample) = sample else { break };
            n += 1;
            let m: &EstimateMsg = &sample;
            if !accept(m.format_version, m.run_id, self.run_id) {
                writer.note_ignored();
                continue;
            }
            match m.kind {
                estimate_kind::FRAME => writer.write_estimate(m)?,
                estimate_kind::END_OF_STREAM => {
                    let end = Ending::EndOfStream(m.sequence, shared::wire::text(&m.text));
                    return Ok((n, Some(end)));
                }
                k => {
                    tracing::warn!("estimate of unknown kind {k} ignored");
                    writer.note_ignored();
                }
            }
        }
        Ok((n, None))
    }

    /// Every [`RunOptions::peer_check`]: looks up the estimator. Gone (dead, or absent
    /// after it was seen): takes what it left queued ([`Session::drain_left_behind`]).
    /// Never seen within [`RunOptions::startup_timeout`]: [`Ending::NeverAppeared`].
    fn check_estimator(&mut self, writer: &mut ResultWriter) -> Result<Option<Ending>, SinkError> {
        let due = self
            .last_check
            .is_none_or(|t| t.elapsed() >= self.opt.peer_check);
        if !due {
            return Ok(None);
        }
        self.last_check = Some(Instant::now());
        let state = peer_state(self.pipeline, ESTIMATOR);
        let gone = match state {
            PeerState::Alive => {
                self.seen_estimator = true;
                false
            }
            PeerState::Dead => true,
            PeerState::Absent => self.seen_estimator,
        };
        if gone {
            return self.drain_left_behind(writer, state).map(Some);
        }
        if !self.seen_estimator && self.started.elapsed() >= self.opt.startup_timeout {
            return Ok(Some(Ending::NeverAppeared));
        }
        Ok(None)
    }

    /// The estimator is gone (`state`): whatever it sent before it went is still queued, so
    /// take it all first. Ends with its END_OF_STREAM if that is among it (a clean exit
    /// right after END_OF_STREAM ends up here too and is complete), else
    /// [`Ending::PeerGone`].
    fn drain_left_behind(
        &mut self,
        writer: &mut ResultWriter,
        state: PeerState,
    ) -> Result<Ending, SinkError> {
        loop {
            self.drain_harmonics(writer)?;
            let (n, end) = self.drain_estimates(writer, usize::MAX)?;
            if let Some(end) = end {
                return Ok(end);
            }
            if n == 0 {
                return Ok(Ending::PeerGone(state));
            }
        }
    }

    /// Logs the counts every 5 s.
    fn log_progress(&mut self, writer: &ResultWriter) {
        if self.last_progress.elapsed() >= Duration::from_secs(5) {
            self.last_progress = Instant::now();
            let c = writer.counts();
            tracing::info!(
                "mv-sink: {} frames ({} ok, {} dropped), {} cycles",
                c.frames,
                c.ok,
                c.dropped,
                c.cycles
            );
        }
    }

    /// Waits before the next round (`poll` when the round found nothing to do, else not
    /// at all) and notices SIGINT/SIGTERM; returns [`Ending::Signal`] once [`DRAIN`] has
    /// passed since the signal.
    fn wait(&mut self, idle: bool) -> Option<Ending> {
        // Busy or not, ask the node about SIGINT/SIGTERM once per round (a zero wait is one
        // syscall per batch).
        let nap = if idle { self.opt.poll } else { Duration::ZERO };
        // On SIGINT/SIGTERM keep draining until the estimator's end of stream (it drains the
        // producer's last frames first), for at most DRAIN: results already computed are kept.
        match self.interrupted {
            Some(t) if t.elapsed() > DRAIN => return Some(Ending::Signal),
            Some(_) => std::thread::sleep(nap),
            None => {
                if self.ports.node.wait(nap).is_err() {
                    self.interrupted = Some(Instant::now());
                }
            }
        }
        None
    }

    /// Finishes the writer as `ending` says and makes the run's result.
    fn end(&mut self, writer: ResultWriter, ending: Ending) -> Result<SinkReport, SinkError> {
        match ending {
            Ending::EndOfStream(frames, reason) => self.finish_stream(writer, frames, reason),
            Ending::Shutdown => {
                tracing::info!("mv-sink: shutdown requested");
                let r = writer.finish(EndState::Interrupted)?;
                Ok(SinkReport::new(r, self.started))
            }
            Ending::Signal => {
                tracing::info!("mv-sink: interrupted by signal");
                let r = writer.finish(EndState::Interrupted)?;
                Ok(SinkReport::new(r, self.started))
            }
            Ending::PeerGone(state) => {
                let how = if state == PeerState::Dead {
                    "died"
                } else {
                    "exited"
                };
                let pipeline = self.pipeline;
                tracing::error!(
                    "mv-sink: {ESTIMATOR} of pipeline {pipeline:?} {how} without end of stream"
                );
                let r = writer.finish(EndState::PeerDied(ESTIMATOR.to_string()))?;
                Err(SinkError::PeerDied {
                    peer: ESTIMATOR.to_string(),
                    pipeline: pipeline.to_string(),
                    frames: r.counts.frames,
                    out: r.out_dir,
                })
            }
            Ending::NeverAppeared => {
                writer.finish(EndState::PeerDied(format!("{ESTIMATOR} (never appeared)")))?;
                Err(SinkError::PeerNeverAppeared {
                    peer: ESTIMATOR.to_string(),
                    pipeline: self.pipeline.to_string(),
                    waited: self.opt.startup_timeout,
                })
            }
        }
    }

    /// After END_OF_STREAM: takes the last harmonics ([`Session::drain_until_quiet`]), fills
    /// the trailing gaps and finishes `interrupted` (the estimator was interrupted),
    /// `failed` (with [`SinkError::Upstream`]) or `complete`.
    fn finish_stream(
        &mut self,
        mut writer: ResultWriter,
        frames: u64,
        reason: String,
    ) -> Result<SinkReport, SinkError> {
        self.drain_until_quiet(&mut writer)?;
        writer.end_of_stream(frames)?;
        if reason == shared::wire::INTERRUPTED {
            let r = writer.finish(EndState::Interrupted)?;
            tracing::info!("mv-sink: interrupted: {} frames written", r.counts.frames);
            return Ok(SinkReport::new(r, self.started));
        }
        if !reason.is_empty() {
            tracing::error!("mv-sink: the stream ended early: {reason}");
            let r = writer.finish(EndState::Failed(reason.clone()))?;
            return Err(SinkError::Upstream {
                reason,
                frames: r.counts.frames,
                out: r.out_dir,
            });
        }
        let r = writer.finish(EndState::Complete)?;
        tracing::info!(
            "mv-sink: complete: {} frames ({} ok, {} dropped), {} cycles",
            r.counts.frames,
            r.counts.ok,
            r.counts.dropped,
            r.counts.cycles
        );
        Ok(SinkReport::new(r, self.started))
    }

    /// The estimator publishes a cycle's harmonics before the estimate that ends the
    /// stream, so they are queued already: drains the harmonics until quiet for a moment.
    fn drain_until_quiet(&mut self, writer: &mut ResultWriter) -> Result<(), SinkError> {
        let quiet = Duration::from_millis(20);
        let mut last = Instant::now();
        while last.elapsed() < quiet {
            if self.drain_harmonics(writer)? > 0 {
                last = Instant::now();
            } else {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        Ok(())
    }
}
