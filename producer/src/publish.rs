//! The producer's run loop: frames from a [`FrameSource`] into the frames service.
//!
//! Order of events: create the node `mv-producer/<pipeline>`, open the frames service
//! (backpressure for replay, drop-oldest for a camera), read ahead to the first good frame
//! to size the publisher, wait for the estimator's subscriber and for its word that it has
//! attached to the new publisher (without that the first samples can vanish, iceoryx2 #923:
//! see [`services::attached_listener`]; at most [`RunOptions::attach_timeout`], cut short by a
//! stop or a dead estimator; the fixed pause [`RunOptions::connect_settle`] only when the word
//! cannot come because its service could not be opened), then one sample per frame:
//! loan `stride * height` pixels, fill the [`FrameHeader`], copy the decoded pixels in once
//! (`write_from_slice`; writing into the loan in place would need `unsafe`
//! `assume_init`, which the workspace denies), send. A good frame read from a file carries
//! its location (`file` or `file, page N`) in the header's `text`; a camera frame's `text`
//! is empty. A frame that cannot be read is sent as
//! a header with [`flags::BAD_FRAME`], an empty slice and the error text. The last sample
//! is [`flags::END_OF_STREAM`] with `sequence` = number of frames, also after SIGINT/SIGTERM
//! or the shutdown flag.
//!
//! Supervision: a watchdog thread owns the node. It sleeps in `node.wait()` (which returns
//! on SIGINT/SIGTERM), watches the caller's shutdown flag and polls
//! [`peer_state`](shared::services::peer_state) of the estimator every 200 ms. A blocked `send()` (backpressure, the
//! estimator is slow) is released through the publisher's backpressure handler when the
//! estimator is gone, so the producer exits within about 0.5 s with an error naming it.
//!
//! Heartbeat: right after the node, the run opens its [`Heartbeat`] (role
//! [`wire::role::PRODUCER`]) and beats from every loop of the publishing thread: reading
//! ahead, the wait for subscribers, the settle pause, pacing (in sleeps of at most 20 ms),
//! the frame loop, every send and the backpressure handler of a blocked send. So a
//! producer that legitimately waits keeps beating, and one that is stopped or stuck does
//! not. The watchdog thread never beats (it would hide a stuck loop).

use crate::source::{Frame, FrameError, FrameSource, Read};
use iceoryx2::port::event_id::EventId;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::{AllocationStrategy, BackpressureStrategy};
use shared::Config;
use shared::services::{self, Heartbeat, Ipc, PeerState, ServiceError};
use shared::wire::{self, FrameHeader, flags};
use std::cell::RefCell;
use std::collections::VecDeque;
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
    /// The pause between seeing the subscriber and the first frame when the frames-attached
    /// service could not be opened, so that no word can come (see [`run_with`]).
    pub connect_settle: Duration,
    /// The longest wait, listening, for the subscribers' word that they attached to the new
    /// publisher. Frames sent before a subscriber attaches are lost, so this is long: a
    /// loaded machine can delay the word by seconds. A stop or a dead peer ends it early.
    pub attach_timeout: Duration,
    /// The longest wait after the end of stream for the subscribers' word that they read no
    /// more frames, before the publisher goes (see [`services::END_TAKEN`]). A dead or
    /// exited peer ends it at once; a stop cuts it to `shutdown_grace`.
    pub end_timeout: Duration,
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
            attach_timeout: Duration::from_secs(10),
            end_timeout: Duration::from_secs(30),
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
    #[error("cannot start the heartbeat of pipeline {pipeline:?}: {reason}")]
    Heartbeat { pipeline: String, reason: String },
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
        (Some(path), None) => {
            let source: Box<dyn FrameSource> =
                crate::files::open_replay(path).map_err(RunError::Source)?;
            Ok(if cfg.loop_replay {
                // the passes after the first from memory, as a camera: no decoding
                Box::new(crate::looped::Looped::new(
                    source,
                    crate::looped::DEFAULT_BUDGET_BYTES,
                ))
            } else {
                source
            })
        }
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
    /// Whether the stop flag is raised now or within `d`.
    fn stopping_within(&self, d: Duration) -> bool {
        let until = Instant::now() + d;
        loop {
            if self.stop.load(Ordering::Relaxed) {
                return true;
            }
            if Instant::now() >= until {
                return false;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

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
    let heartbeat =
        Heartbeat::new(&node, pipeline, wire::role::PRODUCER, run_id).map_err(|reason| {
            RunError::Heartbeat {
                pipeline: pipeline.to_string(),
                reason,
            }
        })?;
    // declared after the node, so an early return drops the heartbeat first
    let beating = Beating::install(heartbeat);
    let backpressure = !source.is_live();
    let factory = services::open_frames(&node, pipeline, backpressure)?;
    // listening before the publisher exists, so that no word of its subscribers is missed
    let attached = services::attached_listener(&node, pipeline)
        .inspect_err(|e| tracing::warn!("{e}; the first frame waits a fixed pause instead"))
        .ok();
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
        .run(&mut *source, &factory, attached.as_ref());
        drop(attached);
        drop(beating);
        sup.done.store(true, Ordering::Relaxed);
        // the node outlives the ports (frames: dropped inside `run`; the listener; heartbeat:
        // with `beating`) and the factory
        let node = watch.join().expect("the watchdog does not panic");
        drop(factory);
        drop(node);
        result
    })
}

type FramesFactory =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u16], FrameHeader>;
type FramesPublisher = iceoryx2::port::publisher::Publisher<Ipc, [u16], FrameHeader>;

/// Longest sleep between two heartbeats in a wait (pacing, settling); well below
/// [`services::HEARTBEAT_EVERY`], so a waiting producer never misses a beat.
const SLEEP_SLICE: Duration = Duration::from_millis(20);

/// A blocked send (the estimator's queue full) retries this often before it sleeps between
/// retries.
const BLOCKED_RETRIES: u64 = 4;

/// The sleep between two retries of a blocked send from the [`BLOCKED_RETRIES`]th on.
/// iceoryx2 itself yields between retries, 10,000 times before it sleeps: a producer that
/// waits for the estimator took 23 % of a 320x240 replay's CPU time on 2 cores, most of it
/// in `sched_yield`, from the estimator's two workers. The estimator's queue of 4 frames
/// covers the wake-up's delay (measured in the README's pipeline bench).
const BLOCKED_SLEEP: Duration = Duration::from_micros(100);

thread_local! {
    /// The heartbeat of the run on this thread. It lives here, not in [`Publishing`],
    /// because the frames publisher's backpressure handler, which must beat while a send
    /// is blocked, has to be `Send + 'static` and so cannot hold the (single-threaded)
    /// heartbeat publisher; it runs on the sending thread, which is the run's thread.
    static HEARTBEAT: RefCell<Option<Heartbeat>> = const { RefCell::new(None) };
}

/// Beats this thread's heartbeat, if a run installed one (cheap; sends at most every
/// [`services::HEARTBEAT_EVERY`]).
fn beat() {
    HEARTBEAT.with(|cell| {
        if let Ok(mut heartbeat) = cell.try_borrow_mut()
            && let Some(heartbeat) = heartbeat.as_mut()
        {
            heartbeat.beat();
        }
    });
}

/// Keeps a heartbeat installed as this thread's (see [`HEARTBEAT`]); dropping the guard
/// drops the heartbeat and its publisher (do so before the node).
struct Beating;

impl Beating {
    /// Installs `heartbeat` as this thread's until the guard is dropped.
    fn install(heartbeat: Heartbeat) -> Self {
        HEARTBEAT.with(|cell| *cell.borrow_mut() = Some(heartbeat));
        Beating
    }
}

impl Drop for Beating {
    fn drop(&mut self) {
        let heartbeat = HEARTBEAT.with(|cell| cell.borrow_mut().take());
        drop(heartbeat);
    }
}

/// An item read from the source, kept while reading ahead to the first good frame.
enum Item {
    Frame,
    Bad(String),
}

/// Where reading the source stands: the frame buffer, items read ahead and not yet sent.
#[derive(Default)]
struct Reader {
    /// The last frame read (the buffer is reused).
    frame: Frame,
    /// Items read while sizing the publisher, sent first, in order.
    pending: VecDeque<Item>,
    /// The recording ended while reading ahead.
    ended: bool,
    /// Items read in the current pass; `--loop` rewinds only after a pass that read some.
    items_this_pass: u64,
}

/// What the frame loop does next.
enum Next {
    /// Send this item.
    Item(Item),
    /// Nothing to send yet (camera poll timeout, or the recording was just rewound).
    Again,
    /// The recording is over.
    End,
    /// The source cannot go on; end the stream, then report this.
    Fatal(FrameError),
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
    /// The error that ends the run when the estimator `how` ("died", "exited").
    fn peer_error(&self, how: &'static str, frames: u64) -> RunError {
        RunError::PeerGone {
            role: self.opts.peer_role.clone(),
            pipeline: self.pipeline.to_string(),
            how,
            frames,
        }
    }

    /// Creates the frames publisher, sized for `max_len` pixels, with the give-up handler.
    fn create_publisher(
        &self,
        factory: &FramesFactory,
        max_len: usize,
    ) -> Result<FramesPublisher, RunError> {
        let sup = self.sup.clone();
        let grace = self.opts.shutdown_grace;
        // `Retry` (not FollowBackpressureStrategy, after which iceoryx2 stops asking) keeps
        // this handler in the loop of a blocked send, so it can give up when the estimator
        // is gone or a shutdown has waited long enough, and beat while it waits.
        let handler = move |info: &BackpressureInfo| {
            beat();
            if sup.peer_gone().is_some()
                || (sup.stop.load(Ordering::Relaxed) && info.elapsed_time > grace)
            {
                BackpressureAction::DiscardDataAndFail
            } else {
                if info.retries >= BLOCKED_RETRIES {
                    std::thread::sleep(BLOCKED_SLEEP);
                }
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

    /// The header fields every sample of frame `sequence` shares: run, sequence, phase.
    fn header(&self, sequence: u64) -> FrameHeader {
        let phases = u64::from(self.cfg.phases.max(1));
        // the index in the recording (or the camera's), shifted by the phase of the first
        // frame (an unpaced replay ignored the offset, a paced one did not)
        let k = sequence + u64::from(self.cfg.phase_offset);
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
        beat();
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
                // Delivered to nobody. iceoryx2 0.10's send() can return Ok(0) under load
                // even with backpressure, from an orphaned connection (upstream iceoryx2
                // issues #923 and #1641); re-attach for the next frame. The receiver counts
                // the gap.
                let _ = publisher.update_connections();
                Ok(false)
            }
            Ok(_) => Ok(true),
            Err(e) => match self.sup.peer_gone() {
                Some(how) => Err(self.peer_error(how, frames)),
                // a shutdown that waited out its grace period on a full queue, or a send
                // blocked on a full queue that SIGINT/SIGTERM cut short before the watchdog
                // (which polls every 20 ms) raised the stop flag: an interruption, not a
                // failure
                None if self.sup.stopping_within(Duration::from_millis(200)) => Ok(false),
                None => Err(send_err(format!("{e:?}"))),
            },
        }
    }

    /// Sleeps until frame `sequence` is due at `fps` (schedule from `start`: no drift);
    /// returns the time it was due, ns since the Unix epoch (None when not paced): a paced
    /// replay stands for a camera, so that is the frame's capture time.
    fn pace(&self, start: Instant, sequence: u64) -> Option<u64> {
        if self.cfg.fps <= 0.0 || !self.backpressure {
            return None;
        }
        let due = start + Duration::from_secs_f64(sequence as f64 / self.cfg.fps);
        loop {
            beat();
            let now = Instant::now();
            if now >= due || self.sup.stop.load(Ordering::Relaxed) {
                let late = now.saturating_duration_since(due).as_nanos() as u64;
                return Some(crate::source::now_ns().saturating_sub(late));
            }
            std::thread::sleep((due - now).min(SLEEP_SLICE));
        }
    }

    /// Waits for the subscribers; `Ok(false)` when a stop was requested meanwhile.
    fn wait_for_subscribers(&self, factory: &FramesFactory) -> Result<bool, RunError> {
        let start = Instant::now();
        loop {
            beat();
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

    /// Publishes the recording: size, wait for the estimator, every frame, END_OF_STREAM.
    fn run(
        &self,
        source: &mut dyn FrameSource,
        factory: &FramesFactory,
        attached: Option<&Listener<Ipc>>,
    ) -> Result<RunStats, RunError> {
        let mut reader = Reader::default();
        let mut stats = RunStats::default();
        let max_len = self.read_ahead(source, &mut reader)?;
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
        self.connect(&publisher, attached);
        let start = Instant::now();
        let fatal = self.publish_frames(source, &publisher, &mut reader, &mut stats, start)?;
        stats.elapsed = start.elapsed();
        self.send_end(&publisher, &mut stats)?;
        self.await_end_taken(attached);
        match fatal {
            Some(e) => Err(RunError::Source(e)),
            None => Ok(stats),
        }
    }

    /// Pixels to size the publisher for: the camera format, or the first good frame (read
    /// ahead; bad frames before it are kept in `reader`, to be sent first, in order).
    fn read_ahead(
        &self,
        source: &mut dyn FrameSource,
        reader: &mut Reader,
    ) -> Result<usize, RunError> {
        if let Some((w, h)) = source.size_hint() {
            return Ok(w as usize * h as usize);
        }
        loop {
            beat();
            match source.read_into(&mut reader.frame) {
                Ok(Read::Frame) => {
                    reader.pending.push_back(Item::Frame);
                    return Ok(reader.frame.pixels.len());
                }
                Ok(Read::Pending) => continue,
                Ok(Read::End) => {
                    reader.ended = true;
                    return Ok(1);
                }
                Err(e) if e.is_fatal() => return Err(RunError::Source(e)),
                Err(e) => reader.pending.push_back(Item::Bad(e.to_string())),
            }
        }
    }

    /// Attaches the subscribers to the new publisher before its first sample.
    fn connect(&self, publisher: &FramesPublisher, attached: Option<&Listener<Ipc>>) {
        // The subscriber count says a subscriber registered, not that it has attached to this
        // (new) publisher: a subscriber created before the publisher attaches in its next
        // `receive()`, and samples sent before that are lost (iceoryx2 #923). Connect
        // explicitly, then wait for each subscriber's word that it attached: as long as
        // `attach_timeout` (a stop or a dead peer ends the wait, and the frame loop reports
        // it), or, when the word cannot come (no listener), the settle pause.
        let _ = publisher.update_connections();
        let Some(listener) = attached else {
            std::thread::sleep(self.opts.connect_settle);
            let _ = publisher.update_connections();
            return;
        };
        self.await_words(
            listener,
            services::ATTACHED,
            self.opts.attach_timeout,
            None,
            "attached to the frames publisher: sending anyway (frames sent before it attaches \
             are lost)",
        );
        let _ = publisher.update_connections();
    }

    /// Keeps the publisher (the caller drops it after) until each subscriber said that it
    /// reads no more frames: samples still queued when their publisher goes can be lost to a
    /// subscriber that has not received from it yet (see [`services::attached_service`]).
    /// Without a listener nothing can be heard, and nothing is waited for.
    fn await_end_taken(&self, attached: Option<&Listener<Ipc>>) {
        if let Some(listener) = attached {
            self.await_words(
                listener,
                services::END_TAKEN,
                self.opts.end_timeout,
                Some(self.opts.shutdown_grace),
                "took the end of stream: the publisher goes (frames it had not read yet may be \
                 lost)",
            );
        }
    }

    /// Waits (beating) until each subscriber has notified `id` on `listener`, or a dead or
    /// exited peer ends the wait, or `limit` passes (then warns that no word came: "no word
    /// from <peer> within <limit> s that it <missing>"). A stop ends the wait at once, or with
    /// `on_stop`, shortens `limit` to it.
    fn await_words(
        &self,
        listener: &Listener<Ipc>,
        id: EventId,
        limit: Duration,
        on_stop: Option<Duration>,
        missing: &str,
    ) {
        let start = Instant::now();
        let mut words = 0usize;
        while words < self.opts.subscribers && self.sup.peer_gone().is_none() {
            beat();
            let limit = match (self.sup.stop.load(Ordering::Relaxed), on_stop) {
                (false, _) => limit,
                (true, None) => return,
                (true, Some(grace)) => limit.min(grace),
            };
            let Some(left) = limit.checked_sub(start.elapsed()).filter(|d| !d.is_zero()) else {
                tracing::warn!(
                    "no word from {} within {} s that it {missing}",
                    self.opts.peer_role,
                    limit.as_secs_f64()
                );
                return;
            };
            let wait = left.min(SLEEP_SLICE);
            let heard = listener.timed_wait(
                |e| {
                    if e.id == id {
                        words += e.count.max(1) as usize;
                    }
                },
                wait,
            );
            if heard.is_err() {
                std::thread::sleep(wait);
            }
        }
    }

    /// The frame loop: sends items until the end, a stop, or a fatal source error (returned).
    fn publish_frames(
        &self,
        source: &mut dyn FrameSource,
        publisher: &FramesPublisher,
        reader: &mut Reader,
        stats: &mut RunStats,
        start: Instant,
    ) -> Result<Option<FrameError>, RunError> {
        let mut seq: u64 = 0;
        let mut fatal = None;
        reader.items_this_pass = reader.pending.len() as u64;
        loop {
            beat();
            if self.sup.stop.load(Ordering::Relaxed) {
                stats.interrupted = true;
                break;
            }
            if let Some(how) = self.sup.peer_gone() {
                return Err(self.peer_error(how, seq));
            }
            let item = match self.next_item(source, reader, stats) {
                Next::Item(item) => item,
                Next::Again => continue,
                Next::End => break,
                Next::Fatal(e) => {
                    fatal = Some(e);
                    break;
                }
            };
            let sent = match item {
                Item::Frame => self.send_frame(publisher, &reader.frame, seq, start, stats)?,
                Item::Bad(text) => self.send_bad(publisher, &text, seq, start, stats)?,
            };
            seq = sent + 1;
            stats.frames = seq;
            self.report_progress(seq, start);
        }
        stats.frames = seq;
        Ok(fatal)
    }

    /// The next item: a read-ahead one, else the next read (rewinding at the end if `--loop`).
    fn next_item(
        &self,
        source: &mut dyn FrameSource,
        reader: &mut Reader,
        stats: &mut RunStats,
    ) -> Next {
        if let Some(item) = reader.pending.pop_front() {
            return Next::Item(item);
        }
        if reader.ended {
            return Next::End;
        }
        match source.read_into(&mut reader.frame) {
            Ok(Read::Frame) => {
                reader.items_this_pass += 1;
                Next::Item(Item::Frame)
            }
            Ok(Read::Pending) => Next::Again,
            Ok(Read::End) => {
                stats.passes += 1;
                if self.cfg.loop_replay && reader.items_this_pass > 0 {
                    reader.items_this_pass = 0;
                    match source.rewind() {
                        Ok(()) => Next::Again,
                        Err(e) => Next::Fatal(e),
                    }
                } else {
                    Next::End
                }
            }
            Err(e) if e.is_fatal() => Next::Fatal(e),
            Err(e) => {
                reader.items_this_pass += 1;
                Next::Item(Item::Bad(e.to_string()))
            }
        }
    }

    /// Sends a good frame at its pace, after the frames the camera lost; returns its sequence.
    fn send_frame(
        &self,
        publisher: &FramesPublisher,
        frame: &Frame,
        seq: u64,
        start: Instant,
        stats: &mut RunStats,
    ) -> Result<u64, RunError> {
        let seq = seq + frame.skipped;
        stats.skipped += frame.skipped;
        let mut h = self.header(seq);
        describe_frame(&mut h, frame);
        if let Some(due_ns) = self.pace(start, seq) {
            h.timestamp_ns = due_ns;
        }
        if !self.send(publisher, h, &frame.pixels, seq)? {
            stats.undelivered += 1;
        }
        Ok(seq)
    }

    /// Sends a bad frame (flag, empty slice, `text`) at its pace, logged once; returns `seq`.
    fn send_bad(
        &self,
        publisher: &FramesPublisher,
        text: &str,
        seq: u64,
        start: Instant,
        stats: &mut RunStats,
    ) -> Result<u64, RunError> {
        let mut h = self.header(seq);
        h.flags |= flags::BAD_FRAME;
        wire::set_text(&mut h.text, text);
        if stats.passes == 0 {
            // once per recording, not once per --loop pass
            eprintln!("mv-producer: bad frame {seq}: {text}");
        }
        stats.bad_frames += 1;
        self.pace(start, seq);
        if !self.send(publisher, h, &[], seq)? {
            stats.undelivered += 1;
        }
        Ok(seq)
    }

    /// Writes a progress line to stderr every [`RunOptions::progress_every`] frames.
    fn report_progress(&self, frames: u64, start: Instant) {
        if self.opts.progress_every > 0 && frames.is_multiple_of(self.opts.progress_every) {
            eprintln!(
                "mv-producer: {frames} frames ({:.1} frames/s)",
                frames as f64 / start.elapsed().as_secs_f64().max(1e-9)
            );
        }
    }

    /// Sends END_OF_STREAM with `sequence` = the number of frames sent.
    fn send_end(&self, publisher: &FramesPublisher, stats: &mut RunStats) -> Result<(), RunError> {
        let mut h = self.header(stats.frames);
        h.flags = flags::END_OF_STREAM;
        if !self.send(publisher, h, &[], stats.frames)? {
            stats.undelivered += 1;
        }
        Ok(())
    }
}

/// Fills the header of a good frame from the frame: size, depth, acquisition time, the
/// camera's lost frames ([`flags::GAP`]) and, for a frame read from a file, its location
/// (`file` or `file, page N`) in `text`; a camera frame's `text` stays empty.
fn describe_frame(h: &mut FrameHeader, frame: &Frame) {
    if frame.skipped > 0 {
        h.flags |= flags::GAP;
        h.dropped = frame.skipped;
    }
    h.width = frame.width;
    h.height = frame.height;
    h.stride = frame.width;
    h.bit_depth = frame.bit_depth;
    h.timestamp_ns = frame.timestamp_ns;
    if let Some(at) = &frame.location {
        wire::set_text(&mut h.text, &at.to_string());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::Location;

    fn frame(location: Option<Location>) -> Frame {
        Frame {
            width: 4,
            height: 2,
            bit_depth: 12,
            pixels: vec![0; 8],
            name: "somewhere".into(),
            location,
            timestamp_ns: 7,
            skipped: 0,
        }
    }

    #[test]
    fn a_file_frame_names_its_location_and_a_camera_frame_nothing() {
        let mut h = FrameHeader::default();
        describe_frame(
            &mut h,
            &frame(Some(Location {
                file: "frames/frame_00005.png".into(),
                page: None,
            })),
        );
        assert_eq!(wire::text(&h.text), "frames/frame_00005.png");
        assert_eq!((h.width, h.height, h.stride, h.bit_depth), (4, 2, 4, 12));
        assert_eq!(h.timestamp_ns, 7);

        let mut h = FrameHeader::default();
        describe_frame(
            &mut h,
            &frame(Some(Location {
                file: "stack.tif".into(),
                page: Some(3),
            })),
        );
        assert_eq!(wire::text(&h.text), "stack.tif, page 3");

        let mut h = FrameHeader::default();
        let mut camera = frame(None);
        camera.skipped = 2;
        describe_frame(&mut h, &camera);
        assert_eq!(wire::text(&h.text), "");
        assert_eq!((h.flags & flags::GAP, h.dropped), (flags::GAP, 2));
    }
}
