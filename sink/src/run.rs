//! The `mv-sink` process loop.
//!
//! Order of work: check the output folder (so a refusal costs nothing), create the node
//! `mv-sink/<pipeline>`, subscribe to the estimates and harmonics services (both without safe
//! overflow: the estimator blocks rather than dropping results), create the writer, then loop:
//! drain harmonics, drain a batch of estimates, check the estimator's liveness every
//! [`RunOptions::peer_check`], sleep with `node.wait` when idle.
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

use crate::writer::{Counts, EndState, ResultWriter, RunMeta, WriterError, WriterReport};
use iceoryx2::port::ReceiveError;
use iceoryx2::port::subscriber::SubscriberCreateError;
use shared::Config;
use shared::services::{
    self, PeerState, ServiceError, create_node, open_estimates, open_harmonics, peer_state,
};
use shared::wire::{EstimateMsg, FORMAT_VERSION, HarmonicsMsg, estimate_kind};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Role (node name prefix) of this process.
pub const ROLE: &str = "mv-sink";
/// Role of the peer whose results the sink writes.
pub const ESTIMATOR: &str = "mv-estimator";
/// After a signal, how long the sink keeps draining results for the estimator's end of stream.
const DRAIN: Duration = Duration::from_millis(3000);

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

enum Flow {
    Continue,
    /// Frames seen, and the reason if the stream ended because of a failure upstream.
    EndOfStream(u64, String),
}

fn accept(version: u32, id: u64, run_id: u64) -> bool {
    version == FORMAT_VERSION && id == run_id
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

    let node = create_node(ROLE, pipeline)?;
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

    let mut writer = ResultWriter::create(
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

    let mut seen_estimator = false;
    let mut last_check: Option<Instant> = None;
    let mut last_progress = Instant::now();

    // Drains the harmonics queue; returns how many were handled.
    let drain_harmonics = |writer: &mut ResultWriter| -> Result<usize, SinkError> {
        let mut n = 0;
        loop {
            let sample = harmonics.receive().map_err(|source| SinkError::Receive {
                service: harm_service.clone(),
                source,
            })?;
            let Some(sample) = sample else {
                return Ok(n);
            };
            n += 1;
            let m: &HarmonicsMsg = &sample;
            if accept(m.format_version, m.run_id, run_id) {
                writer.write_harmonics(m)?;
            } else {
                writer.note_ignored();
            }
        }
    };
    // Handles up to `max` estimates; returns how many and whether the stream ended.
    let drain_estimates =
        |writer: &mut ResultWriter, max: usize| -> Result<(usize, Flow), SinkError> {
            let mut n = 0;
            while n < max {
                let sample = estimates.receive().map_err(|source| SinkError::Receive {
                    service: est_service.clone(),
                    source,
                })?;
                let Some(sample) = sample else { break };
                n += 1;
                let m: &EstimateMsg = &sample;
                if !accept(m.format_version, m.run_id, run_id) {
                    writer.note_ignored();
                    continue;
                }
                match m.kind {
                    estimate_kind::FRAME => writer.write_estimate(m)?,
                    estimate_kind::END_OF_STREAM => {
                        return Ok((
                            n,
                            Flow::EndOfStream(m.sequence, shared::wire::text(&m.text)),
                        ));
                    }
                    k => {
                        tracing::warn!("estimate of unknown kind {k} ignored");
                        writer.note_ignored();
                    }
                }
            }
            Ok((n, Flow::Continue))
        };
    // After END_OF_STREAM: the estimator publishes a cycle's harmonics before the estimate
    // that ends the stream, so they are queued already; drain until quiet for a moment.
    let finish_stream =
        |mut writer: ResultWriter, frames: u64, reason: String| -> Result<SinkReport, SinkError> {
            let quiet = Duration::from_millis(20);
            let mut last = Instant::now();
            while last.elapsed() < quiet {
                if drain_harmonics(&mut writer)? > 0 {
                    last = Instant::now();
                } else {
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
            writer.end_of_stream(frames)?;
            if reason == shared::wire::INTERRUPTED {
                let r = writer.finish(EndState::Interrupted)?;
                tracing::info!("mv-sink: interrupted: {} frames written", r.counts.frames);
                return Ok(SinkReport::new(r, started));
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
            Ok(SinkReport::new(r, started))
        };

    let mut interrupted: Option<Instant> = None;
    loop {
        if shutdown.load(Ordering::Relaxed) {
            tracing::info!("mv-sink: shutdown requested");
            let r = writer.finish(EndState::Interrupted)?;
            return Ok(SinkReport::new(r, started));
        }
        let nh = drain_harmonics(&mut writer)?;
        let (ne, flow) = drain_estimates(&mut writer, opt.batch)?;
        if let Flow::EndOfStream(frames, reason) = flow {
            return finish_stream(writer, frames, reason);
        }
        if nh + ne > 0 {
            seen_estimator = true;
        }

        if last_check.is_none_or(|t| t.elapsed() >= opt.peer_check) {
            last_check = Some(Instant::now());
            let state = peer_state(pipeline, ESTIMATOR);
            let gone = match state {
                PeerState::Alive => {
                    seen_estimator = true;
                    false
                }
                PeerState::Dead => true,
                PeerState::Absent => seen_estimator,
            };
            if gone {
                // Whatever it sent before it went is still queued: take it first. A clean
                // exit right after END_OF_STREAM ends up here too and is complete.
                loop {
                    drain_harmonics(&mut writer)?;
                    let (n, flow) = drain_estimates(&mut writer, usize::MAX)?;
                    if let Flow::EndOfStream(frames, reason) = flow {
                        return finish_stream(writer, frames, reason);
                    }
                    if n == 0 {
                        break;
                    }
                }
                let how = if state == PeerState::Dead {
                    "died"
                } else {
                    "exited"
                };
                tracing::error!(
                    "mv-sink: {ESTIMATOR} of pipeline {pipeline:?} {how} without end of stream"
                );
                let r = writer.finish(EndState::PeerDied(ESTIMATOR.to_string()))?;
                return Err(SinkError::PeerDied {
                    peer: ESTIMATOR.to_string(),
                    pipeline: pipeline.to_string(),
                    frames: r.counts.frames,
                    out: r.out_dir,
                });
            }
            if !seen_estimator && started.elapsed() >= opt.startup_timeout {
                writer.finish(EndState::PeerDied(format!("{ESTIMATOR} (never appeared)")))?;
                return Err(SinkError::PeerNeverAppeared {
                    peer: ESTIMATOR.to_string(),
                    pipeline: pipeline.to_string(),
                    waited: opt.startup_timeout,
                });
            }
        }

        if last_progress.elapsed() >= Duration::from_secs(5) {
            last_progress = Instant::now();
            let c = writer.counts();
            tracing::info!(
                "mv-sink: {} frames ({} ok, {} dropped), {} cycles",
                c.frames,
                c.ok,
                c.dropped,
                c.cycles
            );
        }

        // Busy or not, ask the node about SIGINT/SIGTERM once per round (a zero wait is one
        // syscall per batch).
        let nap = if nh + ne == 0 {
            opt.poll
        } else {
            Duration::ZERO
        };
        // On SIGINT/SIGTERM keep draining until the estimator's end of stream (it drains the
        // producer's last frames first), for at most DRAIN: results already computed are kept.
        match interrupted {
            Some(t) if t.elapsed() > DRAIN => {
                tracing::info!("mv-sink: interrupted by signal");
                let r = writer.finish(EndState::Interrupted)?;
                return Ok(SinkReport::new(r, started));
            }
            Some(_) => std::thread::sleep(nap),
            None => {
                if node.wait(nap).is_err() {
                    interrupted = Some(Instant::now());
                }
            }
        }
    }
}
