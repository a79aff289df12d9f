//! Service names derived from a pipeline name, so that concurrent pipelines never cross,
//! and the helpers that open each service with identical settings on both sides.
//!
//! Every process of a pipeline creates one node named `<role>/<pipeline>` with
//! [`create_node`] (roles: `mv-producer`, `mv-estimator`, `mv-sink`); [`peer_state`] finds the
//! other processes by that name. The `open_*` helpers use `open_or_create`, so it does not
//! matter which process comes first, and they fix every service setting in one place, so
//! both sides always agree (iceoryx2 refuses to open a service with other settings).
//!
//! Sizing of the frames service: the shared-memory data segment of a publisher holds about
//! `(max_loaned + max_subscribers x (buffer + borrowed)) x frame size`, so the limits here
//! are small on purpose: `(2 + 2 x (4 + 2)) x 32 MiB = 448 MiB` for the largest frame
//! (4096 x 4096 x u16), 42 MiB for a 1534 x 1024 camera.
//!
//! Publishers of frames size their slices from the first frame
//! (`initial_max_slice_len(stride * height)`) with `AllocationStrategy::BestFit`
//! (`iceoryx2::prelude::AllocationStrategy`) so that a later, larger frame still fits (the
//! segment grows once) while the normal case never reallocates.
//!
//! Transport does not guarantee delivery even with backpressure (iceoryx2 0.10: `send()` can
//! return `Ok(0)` under load): subscribers must count gaps in `FrameHeader::sequence`.

use crate::wire::{self, EstimateMsg, FrameHeader, HarmonicsMsg, HeartbeatMsg, RoiStateMsg};
use core::fmt::Debug;
use iceoryx2::node::{Node, NodeBuilder, NodeCreationFailure, NodeState, NodeView};
use iceoryx2::port::event_id::EventId;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::{CallbackProgression, IceoryxSend, NodeName, ServiceName, ZeroCopySend};
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::port_factory::PortFactory as _;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use std::sync::Once;
use std::time::{Duration, Instant};

/// The iceoryx2 service flavour of microvision: inter-process, single-threaded ports.
pub type Ipc = iceoryx2::service::ipc::Service;

/// Subscriber queue depth of the frames service (frames waiting for the estimator).
const FRAMES_BUFFER: usize = 4;
/// Frames a subscriber may hold at once.
const FRAMES_BORROWED: usize = 2;
/// Subscribers of the frames service: the estimator and one spare (a live viewer).
const FRAMES_SUBSCRIBERS: usize = 2;
/// Publishers: one producer, plus one so that a restart can open the service before the
/// stale publisher of a crashed run is cleaned up.
const MAX_PUBLISHERS: usize = 2;
/// Queue depth of the small result services (estimates, harmonics).
const RESULTS_BUFFER: usize = 256;
/// Subscribers of the result services (the sink and spares).
const RESULTS_SUBSCRIBERS: usize = 4;

/// Failures of creating a node or opening a service. Each message names the node or service.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The role or pipeline name does not make a valid iceoryx2 node name (too long, bad
    /// characters).
    #[error("invalid node name {name:?}: {reason}")]
    InvalidNodeName { name: String, reason: String },
    /// iceoryx2 could not create the node (permissions, corrupted `/tmp/iceoryx2`, ...).
    #[error("cannot create iceoryx2 node {name:?}: {cause}")]
    CreateNode {
        name: String,
        cause: NodeCreationFailure,
    },
    /// The pipeline name does not make a valid service name.
    #[error("invalid service name {service:?}: {reason}")]
    InvalidServiceName { service: String, reason: String },
    /// The service exists with other settings or types: another version of microvision, the
    /// other side opened the frames with another `backpressure`, or a run of the same
    /// pipeline name is still active.
    #[error(
        "service {service:?} exists with incompatible settings or types \
         (another run with this pipeline name, or another microvision version?): {cause}"
    )]
    Incompatible {
        service: String,
        cause: PublishSubscribeOpenOrCreateError,
    },
    /// Any other failure of opening or creating the service.
    #[error("cannot open or create service {service:?}: {cause}")]
    Open {
        service: String,
        cause: PublishSubscribeOpenOrCreateError,
    },
}

/// Liveness of a peer process, from the iceoryx2 node list.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerState {
    /// A node of that role and pipeline exists and its process runs.
    Alive,
    /// Only nodes whose process died (crash, SIGKILL) were found; they have been cleaned up,
    /// so the next call says [`PeerState::Absent`].
    Dead,
    /// No node of that role and pipeline (not started yet, or exited cleanly).
    Absent,
}

/// Name of the frames service of `pipeline`.
pub fn frames_service(pipeline: &str) -> String {
    format!("microvision/{pipeline}/frames")
}

/// Name of the per-frame estimates service of `pipeline`.
pub fn estimates_service(pipeline: &str) -> String {
    format!("microvision/{pipeline}/estimates")
}

/// Name of the per-cycle harmonics service of `pipeline`.
pub fn harmonics_service(pipeline: &str) -> String {
    format!("microvision/{pipeline}/harmonics")
}

/// Name of the ROI state service of `pipeline` (see [`open_roi_state`]).
pub fn roi_state_service(pipeline: &str) -> String {
    format!("microvision/{pipeline}/rois")
}

/// Name of the heartbeat service of `pipeline` (see [`Heartbeat`]).
pub fn heartbeat_service(pipeline: &str) -> String {
    format!("microvision/{pipeline}/heartbeat")
}

/// Name of the event service by which the estimator says that its frames subscriber has
/// attached to a new frames publisher. A subscriber created before a publisher attaches to
/// it only in its next `receive()` (or `update_connections()`), and samples sent before that
/// are lost (iceoryx2 #923). So the estimator notifies on this service
/// ([`attached_notifier`]) once its frames subscriber has connected to a publisher it had not
/// seen, and the producer, listening ([`attached_listener`]) from before it creates its
/// publisher, sends its first frame on that notification instead of after a fixed pause.
///
/// The estimator also notifies ([`END_TAKEN`]) once it has stopped reading frames, at the end
/// of the stream or for any other reason, and the producer keeps its publisher until then:
/// samples still queued when their publisher goes away are lost to a subscriber that had not
/// yet received from it (measured with iceoryx2 0.10: a recording that fits in the queue,
/// sent in full before the estimator's first `receive()`, arrived as nothing).
pub fn attached_service(pipeline: &str) -> String {
    format!("microvision/{pipeline}/frames-attached")
}

/// The event on [`attached_service`]: the subscriber attached to the new frames publisher.
pub const ATTACHED: EventId = EventId::new(0);
/// The event on [`attached_service`]: the subscriber stopped reading frames (it took the end
/// of stream, or it stops for another reason); the publisher may go.
pub const END_TAKEN: EventId = EventId::new(1);

/// The node name of `role` in `pipeline`: `<role>/<pipeline>`.
fn node_name(role: &str, pipeline: &str) -> String {
    format!("{role}/{pipeline}")
}

/// Sets the iceoryx2 log level (Warn, or `IOX2_LOG_LEVEL`) and loads the global config once.
///
/// Without a config file iceoryx2 warns "No config file was loaded" when the global config is
/// first used; the defaults are what microvision wants, so that one warning is silenced by
/// loading the config at level Error, unless the user asked for a level.
fn init_iceoryx2() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        use iceoryx2::prelude::{LogLevel, set_log_level, set_log_level_from_env_or};
        if std::env::var_os("IOX2_LOG_LEVEL").is_some() {
            set_log_level_from_env_or(LogLevel::Warn);
            let _ = iceoryx2::config::Config::global_config();
        } else {
            set_log_level(LogLevel::Error);
            let _ = iceoryx2::config::Config::global_config();
            set_log_level(LogLevel::Warn);
        }
    });
}

/// Creates a node named `<role>/<pipeline>` (e.g. `mv-producer/run7`), first cleaning the
/// stale resources of dead nodes (crashed runs). Sets the iceoryx2 log level to Warn unless
/// `IOX2_LOG_LEVEL` is set.
///
/// The node handles SIGINT/SIGTERM: `node.wait(..)` returns an error after such a signal.
pub fn create_node(role: &str, pipeline: &str) -> Result<Node<Ipc>, ServiceError> {
    init_iceoryx2();
    let name = node_name(role, pipeline);
    let node_name = NodeName::new(&name).map_err(|e| ServiceError::InvalidNodeName {
        name: name.clone(),
        reason: format!("{e:?}"),
    })?;
    let node = NodeBuilder::new()
        .name(&node_name)
        .create::<Ipc>()
        .map_err(|cause| ServiceError::CreateNode {
            name: name.clone(),
            cause,
        })?;
    // Node creation already cleans dead nodes by default (config); do it explicitly so that
    // a changed config does not bring back stale services of crashed runs.
    node.try_cleanup_dead_nodes();
    Ok(node)
}

fn service_name(service: &str) -> Result<ServiceName, ServiceError> {
    ServiceName::new(service).map_err(|e| ServiceError::InvalidServiceName {
        service: service.to_string(),
        reason: format!("{e:?}"),
    })
}

fn open_error(service: String, cause: PublishSubscribeOpenOrCreateError) -> ServiceError {
    use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError as O;
    match cause {
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            O::IncompatibleTypes
            | O::IncompatibleMessagingPattern
            | O::IncompatibleAttributes
            | O::IncompatibleOverflowBehavior
            | O::DoesNotSupportRequestedMinBufferSize
            | O::DoesNotSupportRequestedMinHistorySize
            | O::DoesNotSupportRequestedMinSubscriberBorrowedSamples
            | O::DoesNotSupportRequestedAmountOfPublishers
            | O::DoesNotSupportRequestedAmountOfSubscribers
            | O::DoesNotSupportRequestedAmountOfNodes
            | O::VersionMismatch,
        ) => ServiceError::Incompatible { service, cause },
        _ => ServiceError::Open { service, cause },
    }
}

/// Opens (or creates) the frames service of `pipeline`: `[u16]` slices with a
/// [`FrameHeader`] user header.
///
/// `backpressure = true` (replay): no safe overflow, so a publisher with
/// `BackpressureStrategy::RetryUntilDelivered` blocks instead of dropping frames.
/// `backpressure = false` (live camera): safe overflow, the oldest queued frame is dropped.
/// Both sides must pass the same value (`cfg.camera.is_none()`), otherwise the second
/// opener gets [`ServiceError::Incompatible`].
pub fn open_frames(
    node: &Node<Ipc>,
    pipeline: &str,
    backpressure: bool,
) -> Result<PortFactory<Ipc, [u16], FrameHeader>, ServiceError> {
    let service = frames_service(pipeline);
    node.service_builder(&service_name(&service)?)
        .publish_subscribe::<[u16]>()
        .user_header::<FrameHeader>()
        .enable_safe_overflow(!backpressure)
        .history_size(0)
        .subscriber_max_buffer_size(FRAMES_BUFFER)
        .subscriber_max_borrowed_samples(FRAMES_BORROWED)
        .max_subscribers(FRAMES_SUBSCRIBERS)
        .max_publishers(MAX_PUBLISHERS)
        .open_or_create()
        .map_err(|e| open_error(service, e))
}

/// Opens (or creates) the per-frame estimates service of `pipeline`. Always without safe
/// overflow: results are never dropped silently (publish with
/// `BackpressureStrategy::RetryUntilDelivered`).
pub fn open_estimates(
    node: &Node<Ipc>,
    pipeline: &str,
) -> Result<PortFactory<Ipc, EstimateMsg, ()>, ServiceError> {
    let service = estimates_service(pipeline);
    node.service_builder(&service_name(&service)?)
        .publish_subscribe::<EstimateMsg>()
        .enable_safe_overflow(false)
        .history_size(0)
        .subscriber_max_buffer_size(RESULTS_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .max_subscribers(RESULTS_SUBSCRIBERS)
        .max_publishers(MAX_PUBLISHERS)
        .open_or_create()
        .map_err(|e| open_error(service, e))
}

/// Opens (or creates) the per-cycle harmonics service of `pipeline`; same policy as
/// [`open_estimates`].
pub fn open_harmonics(
    node: &Node<Ipc>,
    pipeline: &str,
) -> Result<PortFactory<Ipc, HarmonicsMsg, ()>, ServiceError> {
    let service = harmonics_service(pipeline);
    node.service_builder(&service_name(&service)?)
        .publish_subscribe::<HarmonicsMsg>()
        .enable_safe_overflow(false)
        .history_size(0)
        .subscriber_max_buffer_size(RESULTS_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .max_subscribers(RESULTS_SUBSCRIBERS)
        .max_publishers(MAX_PUBLISHERS)
        .open_or_create()
        .map_err(|e| open_error(service, e))
}

/// Opens (or creates) the ROI state service of `pipeline`: lossy (safe overflow), with
/// history 1 so that a display that subscribes late still gets the layout.
pub fn open_roi_state(
    node: &Node<Ipc>,
    pipeline: &str,
) -> Result<PortFactory<Ipc, RoiStateMsg, ()>, ServiceError> {
    let service = roi_state_service(pipeline);
    node.service_builder(&service_name(&service)?)
        .publish_subscribe::<RoiStateMsg>()
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(1)
        .max_subscribers(RESULTS_SUBSCRIBERS)
        .max_publishers(MAX_PUBLISHERS)
        .open_or_create()
        .map_err(|e| open_error(service, e))
}

/// Opens (or creates) the event service named by [`attached_service`]. Errors are returned
/// as text: the producer then falls back to the fixed pause.
fn open_attached(node: &Node<Ipc>, pipeline: &str) -> Result<EventFactory<Ipc>, String> {
    let service = attached_service(pipeline);
    node.service_builder(&service_name(&service).map_err(|e| e.to_string())?)
        .event()
        .open_or_create()
        .map_err(|e| format!("cannot open {service}: {e:?}"))
}

/// The estimator's port on the frames-attached service (see [`attached_service`]).
pub fn attached_notifier(node: &Node<Ipc>, pipeline: &str) -> Result<Notifier<Ipc>, String> {
    open_attached(node, pipeline)?
        .notifier_builder()
        .create()
        .map_err(|e| format!("cannot notify on {}: {e:?}", attached_service(pipeline)))
}

/// The producer's port on the frames-attached service (see [`attached_service`]).
pub fn attached_listener(node: &Node<Ipc>, pipeline: &str) -> Result<Listener<Ipc>, String> {
    open_attached(node, pipeline)?
        .listener_builder()
        .create()
        .map_err(|e| format!("cannot listen on {}: {e:?}", attached_service(pipeline)))
}

/// Opens (or creates) the heartbeat service of `pipeline`. Unlike the result services it
/// drops the oldest beat when a subscriber falls behind (safe overflow): a beat is news
/// only while it is fresh, and a stalled watcher must never block a process.
pub fn open_heartbeat(
    node: &Node<Ipc>,
    pipeline: &str,
) -> Result<PortFactory<Ipc, HeartbeatMsg, ()>, ServiceError> {
    let service = heartbeat_service(pipeline);
    node.service_builder(&service_name(&service)?)
        .publish_subscribe::<HeartbeatMsg>()
        .enable_safe_overflow(true)
        .history_size(0)
        .subscriber_max_buffer_size(16)
        .subscriber_max_borrowed_samples(1)
        .max_subscribers(2)
        // one per role, plus a spare for a restarted process whose stale port is not yet
        // cleaned up
        .max_publishers(wire::role::COUNT + 1)
        .open_or_create()
        .map_err(|e| open_error(service, e))
}

/// Shortest interval between two beats of one process.
pub const HEARTBEAT_EVERY: Duration = Duration::from_millis(100);

/// A process's heartbeat publisher: call [`Heartbeat::beat`] from every loop (work and
/// waits alike); it sends at most every [`HEARTBEAT_EVERY`], costs one clock read otherwise,
/// never blocks and never fails the caller (a missing watcher is not an error).
pub struct Heartbeat {
    publisher: iceoryx2::port::publisher::Publisher<Ipc, HeartbeatMsg, ()>,
    msg: HeartbeatMsg,
    last: Option<Instant>,
}

impl Heartbeat {
    /// Opens the heartbeat service of `pipeline` on `node` for the process of `role`.
    pub fn new(node: &Node<Ipc>, pipeline: &str, role: u32, run_id: u64) -> Result<Self, String> {
        let factory = open_heartbeat(node, pipeline).map_err(|e| e.to_string())?;
        let publisher = factory
            .publisher_builder()
            .create()
            .map_err(|e| format!("cannot publish heartbeats: {e:?}"))?;
        Ok(Self {
            publisher,
            msg: HeartbeatMsg {
                format_version: wire::FORMAT_VERSION,
                role,
                run_id,
                beats: 0,
            },
            last: None,
        })
    }

    /// Sends a beat unless one went out less than [`HEARTBEAT_EVERY`] ago.
    pub fn beat(&mut self) {
        if self.last.is_some_and(|t| t.elapsed() < HEARTBEAT_EVERY) {
            return;
        }
        self.last = Some(Instant::now());
        self.msg.beats += 1;
        let _ = self.publisher.send_copy(self.msg);
    }
}

/// Liveness of the process with `role` (e.g. `"mv-estimator"`) in `pipeline`, from the
/// iceoryx2 node list (node names `<role>/<pipeline>`, see [`create_node`]). Nodes of dead
/// processes are cleaned up on the way (their stale subscribers disappear from the services).
///
/// A listing failure (permissions) reads as [`PeerState::Absent`].
pub fn peer_state(pipeline: &str, role: &str) -> PeerState {
    init_iceoryx2();
    let wanted = node_name(role, pipeline);
    let mut alive = false;
    let mut dead = Vec::new();
    let listed = Node::<Ipc>::list(iceoryx2::config::Config::global_config(), |state| {
        match state {
            NodeState::Alive(view) => {
                if view.details().as_ref().map(|d| d.name().as_str()) == Some(wanted.as_str()) {
                    alive = true;
                    return CallbackProgression::Stop;
                }
            }
            NodeState::Dead(view) => {
                if view.details().as_ref().map(|d| d.name().as_str()) == Some(wanted.as_str()) {
                    dead.push(view);
                }
            }
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => {}
        }
        CallbackProgression::Continue
    });
    if listed.is_err() {
        return PeerState::Absent;
    }
    let found_dead = !dead.is_empty();
    for view in dead {
        // Another process may be cleaning the same node; either way it is gone.
        let _ = view.try_remove_stale_resources();
    }
    if alive {
        PeerState::Alive
    } else if found_dead {
        PeerState::Dead
    } else {
        PeerState::Absent
    }
}

/// Blocks until the service of `factory` has at least `n` subscribers or `timeout` elapses;
/// returns whether the subscribers are there. Polls every millisecond (this is a start-up
/// wait, not a hot path). Works for every publish-subscribe service of [`open_frames`],
/// [`open_estimates`] and [`open_harmonics`].
///
/// A registered subscriber has not necessarily attached to a publisher created after it:
/// it does so in its next `receive()`, and samples sent before that can be lost (measured
/// here with iceoryx2 0.10; upstream issue #923). Publishers should call
/// `update_connections()` and wait for the subscribers' word on [`attached_listener`] (or, without
/// one, a short settle time: the producer waits at most 100 ms) before the first sample;
/// subscribers should call `receive()` regularly from the start.
pub fn wait_for_subscribers<Payload, UserHeader>(
    factory: &PortFactory<Ipc, Payload, UserHeader>,
    n: usize,
    timeout: Duration,
) -> bool
where
    Payload: Debug + IceoryxSend + ?Sized,
    UserHeader: Debug + ZeroCopySend,
{
    let deadline = Instant::now() + timeout;
    loop {
        if factory.dynamic_config().number_of_subscribers() >= n {
            return true;
        }
        if Instant::now() >= deadline {
            return false;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{self, flags};
    use iceoryx2::prelude::{AllocationStrategy, BackpressureStrategy};
    use std::sync::atomic::{AtomicU32, Ordering};

    fn unique_pipeline(tag: &str) -> String {
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        format!(
            "test-{tag}-{}-{}",
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::Relaxed)
        )
    }

    #[test]
    fn names_derive_from_the_pipeline() {
        assert_eq!(frames_service("p1"), "microvision/p1/frames");
        assert_eq!(estimates_service("p1"), "microvision/p1/estimates");
        assert_eq!(harmonics_service("p1"), "microvision/p1/harmonics");
        assert_ne!(frames_service("a"), frames_service("b"));
        assert_eq!(node_name("mv-producer", "p1"), "mv-producer/p1");
    }

    #[test]
    fn too_long_node_name_is_a_clear_error() {
        let long = "x".repeat(300);
        let e = create_node("mv-producer", &long).unwrap_err();
        assert!(matches!(e, ServiceError::InvalidNodeName { .. }), "{e}");
        assert!(e.to_string().contains("mv-producer/xxx"), "{e}");
    }

    #[test]
    fn frames_round_trip_in_one_process() {
        let pipeline = unique_pipeline("frames");
        let pub_node = create_node("mv-producer", &pipeline).unwrap();
        let sub_node = create_node("mv-estimator", &pipeline).unwrap();
        // the subscriber side opens first, the publisher second: both orders must work
        let sub_service = open_frames(&sub_node, &pipeline, true).unwrap();
        let pub_service = open_frames(&pub_node, &pipeline, true).unwrap();
        let subscriber = sub_service.subscriber_builder().create().unwrap();
        assert!(wait_for_subscribers(
            &pub_service,
            1,
            Duration::from_secs(1)
        ));
        assert!(!wait_for_subscribers(
            &pub_service,
            2,
            Duration::from_millis(20)
        ));

        let (w, h, stride) = (3u32, 2u32, 4u32);
        let publisher = pub_service
            .publisher_builder()
            .initial_max_slice_len((stride * h) as usize)
            .allocation_strategy(AllocationStrategy::BestFit)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .unwrap();
        let pixels: Vec<u16> = (0..(stride * h) as u16).collect();
        let mut sample = publisher.loan_slice_uninit((stride * h) as usize).unwrap();
        *sample.user_header_mut() = FrameHeader {
            run_id: 7,
            sequence: 0,
            width: w,
            height: h,
            stride,
            bit_depth: 12,
            ..Default::default()
        };
        let sample = sample.write_from_slice(&pixels);
        assert_eq!(sample.send().unwrap(), 1);

        // a bad frame: empty slice, text
        let mut bad = publisher.loan_slice_uninit(0).unwrap();
        bad.user_header_mut().flags = flags::BAD_FRAME;
        bad.user_header_mut().sequence = 1;
        wire::set_text(
            &mut bad.user_header_mut().text,
            "frame 1 (x.png): truncated",
        );
        bad.write_from_slice(&[]).send().unwrap();

        let got = subscriber.receive().unwrap().expect("a frame");
        assert_eq!(got.user_header().run_id, 7);
        assert_eq!(got.user_header().pixel_count(), pixels.len());
        assert_eq!(got.payload(), &pixels[..]);
        let got = subscriber.receive().unwrap().expect("the bad frame");
        assert!(got.user_header().is_bad());
        assert_eq!(got.payload().len(), 0);
        assert_eq!(
            wire::text(&got.user_header().text),
            "frame 1 (x.png): truncated"
        );
    }

    #[test]
    fn mismatched_backpressure_is_incompatible() {
        let pipeline = unique_pipeline("mismatch");
        let node = create_node("mv-producer", &pipeline).unwrap();
        let _first = open_frames(&node, &pipeline, true).unwrap();
        let e = open_frames(&node, &pipeline, false).unwrap_err();
        assert!(matches!(e, ServiceError::Incompatible { .. }), "{e}");
        assert!(e.to_string().contains(&frames_service(&pipeline)), "{e}");
    }

    #[test]
    fn results_services_open_twice() {
        let pipeline = unique_pipeline("results");
        let node = create_node("mv-estimator", &pipeline).unwrap();
        let a = open_estimates(&node, &pipeline).unwrap();
        let _b = open_estimates(&node, &pipeline).unwrap();
        let _h1 = open_harmonics(&node, &pipeline).unwrap();
        let _h2 = open_harmonics(&node, &pipeline).unwrap();
        let sink = create_node("mv-sink", &pipeline).unwrap();
        let s = open_estimates(&sink, &pipeline).unwrap();
        let subscriber = s.subscriber_builder().create().unwrap();
        let publisher = a
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .unwrap();
        publisher
            .send_copy(EstimateMsg {
                sequence: 5,
                ..Default::default()
            })
            .unwrap();
        assert_eq!(subscriber.receive().unwrap().unwrap().sequence, 5);
    }

    #[test]
    fn peer_state_sees_live_and_absent_nodes() {
        let pipeline = unique_pipeline("peer");
        assert_eq!(peer_state(&pipeline, "mv-estimator"), PeerState::Absent);
        let node = create_node("mv-estimator", &pipeline).unwrap();
        assert_eq!(peer_state(&pipeline, "mv-estimator"), PeerState::Alive);
        assert_eq!(peer_state(&pipeline, "mv-sink"), PeerState::Absent);
        drop(node);
        assert_eq!(peer_state(&pipeline, "mv-estimator"), PeerState::Absent);
    }
}
