//! The producer's run loop: frames from a [`FrameSource`] into the frames service.
//!
//! Order of events: create the node `mv-producer/<pipeline>`, open the frames service
//! (backpressure for replay, drop-oldest for a camera), read ahead to the first good frame
//! to size the publisher, wait for the estimator's subscriber (plus
//! [`RunOptions::connect_settle`] so that it attaches to the new publisher: without it the
//! first samples can vanish, iceoryx2 #923), then one sample per frame:
//! loan `stride * height` pixels, fill the [`FrameHeader`], copy the decoded pixels in once
//! (`write_from_slice`; writing into the loan in place would need `unsafe`
//! `assume_init`, which the workspace denies), send. A frame that cannot be read is sent as
//! a header with [`flags::BAD_FRAME`], an empty slice and the error text. The last sample
//! is [`flags::END_OF_STREAM`] with `sequence` = number of frames, also after SIGINT/SIGTERM
//! or the shutdown flag.
//!
//! Supervision: a watchdog thread owns the node. It sleeps in `node.wait()` (which returns
//! on SIGINT/SIGTERM), watches the caller's shutdown flag and polls
//! [`peer_state`] of the estimator every 200 ms. A blocked `send()` (backpressure, the
//! estimator is slow) is released through the publisher's backpressure handler when the
//! estimator is gone, so the producer exits within about 0.5 s with an error naming it.

use crate::source::{Frame, FrameError, FrameSource, Read};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::{AllocationStrategy, BackpressureStrategy};
use shared::Config;
use shared::services::{self, Ipc, PeerState, ServiceError};
use shared::wire::{self, FrameHeader, flags};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::time::{Duration, Instant};

/// Role (node-name prefix) of this process.
pub const ROLE: &str = "mv-producer";
/// Role of the process that consumes the frames.
pub const ESTIMATOR_ROLE: &str = "mv-estimator";

/// Tunables of [`run_with`]; [`RunOptions::default`] is what `mv-producer` uses.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// How long to wait for the estimator's subscriber before the first frame.
    pub subscriber_timeout: Duration,
    /// Subscribers to wait for.
    pub subscribers: usize,
    /// Role whose death ends the run with an error.
    pub peer_role: String,
    /// How often the watchdog lists the nodes.
    pub peer_poll: Duration,
    /// How long a blocked send may keep retrying after a shutdown request.
    pub shutdown_grace: Duration,
    /// Write a progress line to stderr every this many frames (0 = never).
    pub progress_every: u64,
    /// Pause between seeing the subscriber and the first frame, so that it attaches to the
    /// new publisher (see [`run_with`]).
    pub connect_settle: Duration,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            subscriber_timeout: Duration::from_secs(30),
            subscribers: 1,
            peer_role: ESTIMATOR_ROLE.to_string(),
            peer_poll: Duration::from_millis(200),
            shutdown_grace: Duration::from_secs(2),
            progress_every: 0,
            connect_settle: Duration::from_millis(100),
        }
    }
}

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunStats {
    /// Frames sent (good and bad), = the END_OF_STREAM sequence.
    pub frames: u64,
    /// Of those, bad frames (BAD_FRAME headers).
    pub bad_frames: u64,
    /// Frames the camera driver lost (sequence advanced past them).
    pub skipped: u64,
    /// Samples `send()` reported as delivered to nobody (`Ok(0)`).
    pub undelivered: u64,
    /// Completed passes over the recording (`--loop`).
    pub passes: u64,
    /// Stopped early by a signal or the shutdown flag.
    pub interrupted: bool,
    /// From the first frame to END_OF_STREAM.
    pub elapsed: Duration,
}

/// Failures that end a run. Bad frames are not among them.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Service(#[from] ServiceError),
    #[error(transparent)]
    Source(FrameError),
    #[error("cannot create the publisher of {service}: {reason}")]
    Publisher { service: String, reason: String },
    #[error(
        "no subscriber on {service} after {waited:?}: is {role} running for pipeline {pipeline:?}?"
    )]
    NoSubscriber {
        service: String,
        role: String,
        pipeline: String,
        waited: Duration,
    },
    #[error("{role} of pipeline {pipeline:?} {how}; stopping after {frames} frames")]
    PeerGone {
        role: String,
        pipeline: String,
        how: &'static str,
        frames: u64,
    },
    #[error("sending frame {sequence} on {service} failed: {reason}")]
    Send {
        service: String,
        sequence: u64,
        reason: String,
    },
}

/// Opens the source the configuration names (`replay` or `camera`).
pub fn open_source(cfg: &Config) -> Result<Box<dyn FrameSource>, RunError> {
    match (&cfg.replay, &cfg.camera) {
        (Some(path), None) => crate::files::open_replay(path)
            .map(|s| s as Box<dyn FrameSource>)
            .map_err(RunError::Source),
        (None, Some(dev)) => {
            if cfg.loop_replay {
                return Err(RunError::Config(
                    "--loop needs --replay (a camera cannot restart)".into(),
                ));
            }
            crate::camera::CameraSource::open(dev)
                .map(|c| Box::new(c) as Box<dyn FrameSource>)
                .map_err(|e| RunError::Source(e.into()))
        }
        (None, None) => Err(RunError::Config(
            "give --replay PATH or --camera DEVICE".into(),
        )),
        (Some(_), Some(_)) => Err(RunError::Config(
            "give either --replay or --camera, not both".into(),
        )),
    }
}

/// Runs the producer of `pipeline` with the default [`RunOptions`].
pub fn run(
    cfg: &Config,
    pipeline: &str,
    run_id: u64,
    shutdown: &AtomicBool,
) -> Result<RunStats, RunError> {
    run_with(cfg, pipeline, run_id, shutdown, &RunOptions::default())
}

/// Why the estimator is considered gone (0 = not gone).
const PEER_DEAD: u8 = 1;
const PEER_EXITED: u8 = 2;

/// Flags shared between the publishing loop, the watchdog and the backpressure handler.
#[derive(Default)]
struct Supervision {
    /// SIGINT/SIGTERM or the caller's shutdown flag.
    stop: AtomicBool,
    /// 0 (not gone), PEER_DEAD or PEER_EXITED.
    peer: AtomicU8,
    /// Set by the loop when it is finished; ends the watchdog.
    done: AtomicBool,
}

impl Supervision {
    fn peer_gone(&self) -> Option<&'static str> {
        match self.peer.load(Ordering::Relaxed) {
            PEER_DEAD => Some("died"),
            PEER_EXITED => Some("exited"),
            _ => None,
        }
    }
}

fn watchdog(
    node: iceoryx2::node::Node<Ipc>,
    sup: &Supervision,
    shutdown: &AtomicBool,
    pipeline: &str,
    opts: &RunOptions,
) -> iceoryx2::node::Node<Ipc> {
    let mut seen_alive = false;
    let mut last_poll: Option<Instant> = None;
    while !sup.done.load(Ordering::Relaxed) {
        if node.wait(Duration::from_millis(20)).is_err() || shutdown.load(Ordering::Relaxed) {
            sup.stop.store(true, Ordering::Relaxed);
        }
        if last_poll.is_none_or(|t| t.elapsed() >= opts.peer_poll) {
            last_poll = Some(Instant::now());
            match services::peer_state(pipeline, &opts.peer_role) {
                PeerState::Alive => seen_alive = true,
                PeerState::Dead => sup.peer.store(PEER_DEAD, Ordering::Relaxed),
                PeerState::Absent if seen_alive => sup.peer.store(PEER_EXITED, Ordering::Relaxed),
                PeerState::Absent => {}
            }
        }
    }
    node
}

/// [`run`] with explicit [`RunOptions`] (tests shorten the timeouts).
pub fn run_with(
    cfg: &Config,
    pipeline: &str,
    run_id: u64,
    shutdown: &AtomicBool,
    opts: &RunOptions,
) -> Result<RunStats, RunError> {
    cfg.validate()
        .map_err(|e| RunError::Config(e.to_string()))?;
    let mut source = open_source(cfg)?;
    let node = services::create_node(ROLE, pipeline)?;
    let backpressure = !source.is_live();
    let factory = services::open_frames(&node, pipeline, backpressure)?;
    let sup = Arc::new(Supervision::default());
    // The first wait installs iceoryx2's SIGINT/SIGTERM handlers (lazily, process-wide):
    // from here on a signal ends the run cleanly instead of killing the process.
    if node.wait(Duration::ZERO).is_err() {
        sup.stop.store(true, Ordering::Relaxed);
    }

    std::thread::scope(|s| {
        let watch = {
            let sup = &*sup;
            s.spawn(move || watchdog(node, sup, shutdown, pipeline, opts))
        };
        let result = Publishing {
            cfg,
            pipeline,
            run_id,
            opts,
            sup: sup.clone(),
            backpressure,
            service: services::frames_service(pipeline),
        }
        .run(&mut *source, &factory);
        sup.done.store(true, Ordering::Relaxed);
        // the node outlives the publisher (dropped inside `run`) and the factory
        let node = watch.join().expect("the watchdog does not panic");
        drop(factory);
        drop(node);
        result
    })
}

type FramesFactory =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u16], FrameHeader>;
type FramesPublisher = iceoryx2::port::publisher::Publisher<Ipc, [u16], FrameHeader>;

/// An item read from the source, kept while reading ahead to the first good frame.
enum Item {
    Frame,
    Bad(String),
}

struct Publishing<'a> {
    cfg: &'a Config,
    pipeline: &'a str,
    run_id: u64,
    opts: &'a RunOptions,
    sup: Arc<Supervision>,
    backpressure: bool,
    service: String,
}

impl Publishing<'_> {
    fn peer_error(&self, how: &'static str, frames: u64) -> RunError {
        RunError::PeerGone {
            role: self.opts.peer_role.clone(),
            pipeline: self.pipeline.to_string(),
            how,
            frames,
        }
    }

    fn create_publisher(
        &self,
        factory: &FramesFactory,
        max_len: usize,
    ) -> Result<FramesPublisher, RunError> {
        let sup = self.sup.clone();
        let grace = self.opts.shutdown_grace;
        // `Retry` (not FollowBackpressureStrategy, after which iceoryx2 stops asking) keeps
        // this handler in the loop of a blocked send, so it can give up when the estimator
        // is gone or a shutdown has waited long enough.
        let handler = move |info: &BackpressureInfo| {
            if sup.peer_gone().is_some()
                || (sup.stop.load(Ordering::Relaxed) && info.elapsed_time > grace)
            {
                BackpressureAction::DiscardDataAndFail
            } else {
                BackpressureAction::Retry
            }
        };
        factory
            .publisher_builder()
            .initial_max_slice_len(max_len.max(1))
            .allocation_strategy(AllocationStrategy::BestFit)
            .max_loaned_samples(2)
            .backpressure_strategy(if self.backpressure {
                BackpressureStrategy::RetryUntilDelivered
            } else {
                BackpressureStrategy::DiscardData
            })
            .set_backpressure_handler(handler)
            .create()
            .map_err(|e| RunError::Publisher {
                service: self.service.clone(),
                reason: format!("{e:?}"),
            })
    }

    fn header(&self, sequence: u64) -> FrameHeader {
        let phases = u64::from(self.cfg.phases.max(1));
        // replay: the phase is the index in the recording; camera: shifted by the phase of
        // the first exposure
        let k = if self.backpressure {
            sequence
        } else {
            sequence + u64::from(self.cfg.phase_offset)
        };
        FrameHeader {
            run_id: self.run_id,
            sequence,
            phase: (k % phases) as u32,
            cycle: k / phases,
            phases: phases as u32,
            timestamp_ns: crate::source::now_ns(),
            ..Default::default()
        }
    }

    /// Sends one sample; returns whether it reached a subscriber.
    fn send(
        &self,
        publisher: &FramesPublisher,
        header: FrameHeader,
        pixels: &[u16],
        frames: u64,
    ) -> Result<bool, RunError> {
        let send_err = |reason: String| RunError::Send {
            service: self.service.clone(),
            sequence: header.sequence,
            reason,
        };
        let mut sample = publisher
            .loan_slice_uninit(pixels.len())
            .map_err(|e| send_err(format!("loan of {} pixels: {e:?}", pixels.len())))?;
        *sample.user_header_mut() = header;
        let sample = sample.write_from_slice(pixels);
        match sample.send() {
            Ok(0) => {
                // Delivered to nobody: possibly an orphaned connection (iceoryx2 #923/#1641,
                // FACTS.md); re-attach for the next frame. The receiver counts the gap.
                let _ = publisher.update_connections();
                Ok(false)
            }
            Ok(_) => Ok(true),
            Err(e) => match self.sup.peer_gone() {
                Some(how) => Err(self.peer_error(how, frames)),
                // a shutdown that waited out its grace period on a full queue
                None if self.sup.stop.load(Ordering::Relaxed) => Ok(false),
                None => Err(send_err(format!("{e:?}"))),
            },
        }
    }

    /// Sleeps until frame `sequence` is due at `fps` (schedule from `start`: no drift).
    fn pace(&self, start: Instant, sequence: u64) {
        if self.cfg.fps <= 0.0 || !self.backpressure {
            return;
        }
        let due = start + Duration::from_secs_f64(sequence as f64 / self.cfg.fps);
        loop {
            let now = Instant::now();
            if now >= due || self.sup.stop.load(Ordering::Relaxed) {
                return;
            }
            std::thread::sleep((due - now).min(Duration::from_millis(20)));
        }
    }

    fn wait_for_subscribers(&self, factory: &FramesFactory) -> Result<bool, RunError> {
        let start = Instant::now();
        loop {
            if services::wait_for_subscribers(
                factory,
                self.opts.subscribers,
                Duration::from_millis(50),
            ) {
                return Ok(true);
            }
            if self.sup.stop.load(Ordering::Relaxed) {
                return Ok(false);
            }
            if let Some(how) = self.sup.peer_gone() {
                return Err(self.peer_error(how, 0));
            }
            if start.elapsed() >= self.opts.subscriber_timeout {
                return Err(RunError::NoSubscriber {
                    service: self.service.clone(),
                    role: self.opts.peer_role.clone(),
                    pipeline: self.pipeline.to_string(),
                    waited: self.opts.subscriber_timeout,
                });
            }
        }
    }

    fn run(
        &self,
        source: &mut dyn FrameSource,
        factory: &FramesFactory,
    ) -> Result<RunStats, RunError> {
        let mut frame = Frame::default();
        let mut stats = RunStats::default();
        let mut pending: std::collections::VecDeque<Item> = Default::default();
        let mut fatal: Option<FrameError> = None;
        let mut ended = false;

        // Size the publisher: from the camera format, or by reading ahead to the first good
        // frame (bad frames before it are kept and sent first, in order).
        let max_len = match source.size_hint() {
            Some((w, h)) => w as usize * h as usize,
            None => loop {
                match source.read_into(&mut frame) {
                    Ok(Read::Frame) => {
                        pending.push_back(Item::Frame);
                        break frame.pixels.len();
                    }
                    Ok(Read::Pending) => continue,
                    Ok(Read::End) => {
                        ended = true;
                        break 1;
                    }
                    Err(e) if e.is_fatal() => return Err(RunError::Source(e)),
                    Err(e) => pending.push_back(Item::Bad(e.to_string())),
                }
            },
        };
        let publisher = self.create_publisher(factory, max_len)?;
        eprintln!(
            "mv-producer: {}: waiting for {} on {}",
            source.describe(),
            self.opts.peer_role,
            self.service
        );
        if !self.wait_for_subscribers(factory)? {
            stats.interrupted = true;
            self.send_end(&publisher, &mut stats)?;
            return Ok(stats);
        }

        // The subscriber count says a subscriber registered, not that it has attached to this
        // (new) publisher: a subscriber created before the publisher attaches in its next
        // `receive()`, and samples sent before that are lost (iceoryx2 #923). Connect
        // explicitly and give subscribers a moment to poll once.
        let _ = publisher.update_connections();
        std::thread::sleep(self.opts.connect_settle);
        let _ = publisher.update_connections();
        let start = Instant::now();
        let mut seq: u64 = 0;
        let mut items_this_pass = pending.len() as u64;
        loop {
            if self.sup.stop.load(Ordering::Relaxed) {
                stats.interrupted = true;
                break;
            }
            if let Some(how) = self.sup.peer_gone() {
                return Err(self.peer_error(how, seq));
            }
            let item = match pending.pop_front() {
                Some(item) => item,
                None if ended => break,
                None => match source.read_into(&mut frame) {
                    Ok(Read::Frame) => {
                        items_this_pass += 1;
                        Item::Frame
                    }
                    Ok(Read::Pending) => continue,
                    Ok(Read::End) => {
                        stats.passes += 1;
                        if self.cfg.loop_replay && items_this_pass > 0 {
                            items_this_pass = 0;
                            if let Err(e) = source.rewind() {
                                fatal = Some(e);
                                break;
                            }
                            continue;
                        }
                        break;
                    }
                    Err(e) if e.is_fatal() => {
                        fatal = Some(e);
                        break;
                    }
                    Err(e) => {
                        items_this_pass += 1;
                        Item::Bad(e.to_string())
                    }
                },
            };
            match item {
                Item::Frame => {
                    seq += frame.skipped;
                    stats.skipped += frame.skipped;
                    let mut h = self.header(seq);
                    if frame.skipped > 0 {
                        h.flags |= flags::GAP;
                        h.dropped = frame.skipped;
                    }
                    h.width = frame.width;
                    h.height = frame.height;
                    h.stride = frame.width;
                    h.bit_depth = frame.bit_depth;
                    h.timestamp_ns = frame.timestamp_ns;
                    self.pace(start, seq);
                    if !self.send(&publisher, h, &frame.pixels, seq)? {
                        stats.undelivered += 1;
                    }
                }
                Item::Bad(text) => {
                    let mut h = self.header(seq);
                    h.flags |= flags::BAD_FRAME;
                    wire::set_text(&mut h.text, &text);
                    if stats.passes == 0 {
                        // once per recording, not once per --loop pass
                        eprintln!("mv-producer: bad frame {seq}: {text}");
                    }
                    stats.bad_frames += 1;
                    self.pace(start, seq);
                    if !self.send(&publisher, h, &[], seq)? {
                        stats.undelivered += 1;
                    }
                }
            }
            seq += 1;
            stats.frames = seq;
            if self.opts.progress_every > 0 && seq.is_multiple_of(self.opts.progress_every) {
                eprintln!(
                    "mv-producer: {seq} frames ({:.1} frames/s)",
                    seq as f64 / start.elapsed().as_secs_f64().max(1e-9)
                );
            }
        }
        stats.frames = seq;
        stats.elapsed = start.elapsed();
        self.send_end(&publisher, &mut stats)?;
        match fatal {
            Some(e) => Err(RunError::Source(e)),
            None => Ok(stats),
        }
    }

    fn send_end(&self, publisher: &FramesPublisher, stats: &mut RunStats) -> Result<(), RunError> {
        let mut h = self.header(stats.frames);
        h.flags = flags::END_OF_STREAM;
        if !self.send(publisher, h, &[], stats.frames)? {
            stats.undelivered += 1;
        }
        Ok(())
    }
}
