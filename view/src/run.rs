//! The `mv-view` process: the iceoryx2 loop that feeds the [`Model`] and the HTTP server
//! that shows it.
//!
//! Order of work: bind the HTTP address (a port in use fails before anything else), create
//! the node `mv-view/<pipeline>` and the heartbeat, subscribe to the ROI state at once, then
//! loop, beating every round:
//! - subscribe to the estimates and harmonics only once another subscriber (the sink) is
//!   on both: the estimator starts publishing as soon as it sees *a* subscriber, so a view
//!   that came first would let it start before the sink and cost the sink its first rows;
//! - subscribe to the frames only after the first estimate: the producer starts sending
//!   when it sees a subscriber, and the view must not be mistaken for the estimator;
//! - every round, drain every queue: ROI state (lossy, keep the last), frames (backpressure
//!   in replay: each sample is dropped at once, at most one per [`ViewOptions::frame_every`]
//!   is downsampled first), harmonics (kept aside), estimates, then the harmonics (a
//!   cycle's last estimate is sent before its harmonics, so once both queues are drained in
//!   that order the cycle's waveform is whole);
//! - every [`ViewOptions::peer_check`] look up the estimator: gone without an end of
//!   stream is `peer_died: mv-estimator`;
//! - publish a snapshot for the HTTP threads at most every [`ViewOptions::publish_every`].
//!
//! The view never ends on its own: after the end of stream it keeps serving the final
//! state until SIGINT/SIGTERM (`node.wait` errs) or the shutdown flag.

use crate::addr::ListenAddr;
use crate::frame;
use crate::http::{HttpError, HttpServer, Shared};
use crate::model::Model;
use iceoryx2::node::Node;
use iceoryx2::port::ReceiveError;
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::service::port_factory::PortFactory as _;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use shared::Config;
use shared::services::{self, Heartbeat, Ipc, PeerState, ServiceError};
use shared::wire::{self, EstimateMsg, FrameHeader, HarmonicsMsg, RoiStateMsg};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Role (node name prefix) of this process.
pub const ROLE: &str = "mv-view";
const ESTIMATOR: &str = "mv-estimator";

/// Errors of [`run`]; each names the address, service or port concerned.
#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    #[error(transparent)]
    Http(#[from] HttpError),
    #[error(transparent)]
    Service(#[from] ServiceError),
    #[error("{0}")]
    Heartbeat(String),
    #[error("cannot subscribe to {service:?}: {source}")]
    Subscribe {
        service: String,
        source: SubscriberCreateError,
    },
    #[error("cannot receive from {service:?}: {source}")]
    Receive {
        service: String,
        source: ReceiveError,
    },
}

/// Timing knobs of [`run_with`].
#[derive(Debug, Clone)]
pub struct ViewOptions {
    /// Sleep of `node.wait` per round. The frames service has 4 slots per subscriber, so
    /// a 1 ms round keeps up with 4000 frames/s (replay measured 109 frames/s at 640x480).
    pub poll: Duration,
    pub peer_check: Duration,
    /// Shortest interval between two snapshots for the HTTP threads.
    pub publish_every: Duration,
    /// Shortest interval between two downsampled frames.
    pub frame_every: Duration,
    pub http_threads: usize,
}

impl Default for ViewOptions {
    fn default() -> Self {
        Self {
            poll: Duration::from_millis(1),
            peer_check: Duration::from_millis(250),
            publish_every: Duration::from_millis(100),
            frame_every: Duration::from_secs(1),
            http_threads: 4,
        }
    }
}

/// What a finished view reports.
#[derive(Debug, Clone)]
pub struct ViewReport {
    /// The end state shown when the view stopped.
    pub end_state: String,
    pub frames: u64,
}

/// Runs the view of `pipeline`, run `run_id`, on `addr` with default options; `on_listen`
/// is called with the bound address once the server is up.
pub fn run(
    cfg: &Config,
    pipeline: &str,
    run_id: u64,
    addr: &ListenAddr,
    shutdown: &AtomicBool,
    on_listen: impl FnOnce(std::net::SocketAddr),
) -> Result<ViewReport, ViewError> {
    run_with(
        cfg,
        pipeline,
        run_id,
        addr,
        shutdown,
        on_listen,
        &ViewOptions::default(),
    )
}

/// The ports of the view; subscribers appear as the run gets going (module docs).
struct Ports {
    node: Node<Ipc>,
    heartbeat: Heartbeat,
    estimates_f: PortFactory<Ipc, EstimateMsg, ()>,
    harmonics_f: PortFactory<Ipc, HarmonicsMsg, ()>,
    frames_f: PortFactory<Ipc, [u16], FrameHeader>,
    rois: Subscriber<Ipc, RoiStateMsg, ()>,
    estimates: Option<Subscriber<Ipc, EstimateMsg, ()>>,
    harmonics: Option<Subscriber<Ipc, HarmonicsMsg, ()>>,
    frames: Option<Subscriber<Ipc, [u16], FrameHeader>>,
    /// The frames could not be subscribed (both slots taken): the view goes on without.
    frames_refused: bool,
    est_service: String,
    harm_service: String,
    frames_service: String,
    rois_service: String,
}

impl Ports {
    fn open(cfg: &Config, pipeline: &str, run_id: u64) -> Result<Self, ViewError> {
        let node = services::create_node(ROLE, pipeline)?;
        let heartbeat = Heartbeat::new(&node, pipeline, wire::role::VIEW, run_id)
            .map_err(ViewError::Heartbeat)?;
        let rois_service = services::roi_state_service(pipeline);
        let rois = services::open_roi_state(&node, pipeline)?
            .subscriber_builder()
            .create()
            .map_err(|source| ViewError::Subscribe {
                service: rois_service.clone(),
                source,
            })?;
        Ok(Self {
            estimates_f: services::open_estimates(&node, pipeline)?,
            harmonics_f: services::open_harmonics(&node, pipeline)?,
            frames_f: services::open_frames(&node, pipeline, cfg.camera.is_none())?,
            node,
            heartbeat,
            rois,
            estimates: None,
            harmonics: None,
            frames: None,
            frames_refused: false,
            est_service: services::estimates_service(pipeline),
            harm_service: services::harmonics_service(pipeline),
            frames_service: services::frames_service(pipeline),
            rois_service,
        })
    }

    /// Subscribes to the results once the sink is on both services (module docs).
    fn subscribe_results(&mut self) -> Result<(), ViewError> {
        if self.estimates.is_some() {
            return Ok(());
        }
        let sink_on = |n: usize| n >= 1;
        if !(sink_on(self.estimates_f.dynamic_config().number_of_subscribers())
            && sink_on(self.harmonics_f.dynamic_config().number_of_subscribers()))
        {
            return Ok(());
        }
        let harmonics = self
            .harmonics_f
            .subscriber_builder()
            .create()
            .map_err(|source| ViewError::Subscribe {
                service: self.harm_service.clone(),
                source,
            })?;
        let estimates = self
            .estimates_f
            .subscriber_builder()
            .create()
            .map_err(|source| ViewError::Subscribe {
                service: self.est_service.clone(),
                source,
            })?;
        tracing::info!("mv-view: subscribed to the results");
        self.harmonics = Some(harmonics);
        self.estimates = Some(estimates);
        Ok(())
    }

    /// Subscribes to the frames (after the first estimate; module docs). A refusal (both
    /// subscriber slots taken, e.g. a second view) only costs the picture.
    fn subscribe_frames(&mut self) {
        if self.frames.is_some() || self.frames_refused {
            return;
        }
        match self.frames_f.subscriber_builder().create() {
            Ok(s) => self.frames = Some(s),
            Err(e) => {
                self.frames_refused = true;
                tracing::warn!(
                    "mv-view: cannot subscribe to {:?} ({e}); no frame will be shown",
                    self.frames_service
                );
            }
        }
    }
}

/// [`run`] with explicit options.
pub fn run_with(
    cfg: &Config,
    pipeline: &str,
    run_id: u64,
    addr: &ListenAddr,
    shutdown: &AtomicBool,
    on_listen: impl FnOnce(std::net::SocketAddr),
    opt: &ViewOptions,
) -> Result<ViewReport, ViewError> {
    let mut model = Model::new(run_id, cfg.phases, cfg.window_cycles, cfg.baseline_cycles);
    let shared = Arc::new(Shared::new(model.snapshot(Instant::now())));
    let server = HttpServer::start(addr, shared.clone(), opt.http_threads)?;
    on_listen(server.local);
    let mut ports = Ports::open(cfg, pipeline, run_id)?;
    ports.heartbeat.beat();
    let mut lp = Loop {
        opt,
        pipeline,
        last_frame: None,
        frame_warned: false,
        last_check: None,
        seen_estimator: false,
        last_publish: Instant::now(),
        harmonics: Vec::new(),
    };
    loop {
        ports.heartbeat.beat();
        if shutdown.load(Ordering::Relaxed) {
            break;
        }
        lp.round(&mut ports, &mut model)?;
        let now = Instant::now();
        model.tick(now);
        if model.is_dirty() && now.duration_since(lp.last_publish) >= opt.publish_every {
            shared.publish(model.snapshot(now));
            lp.last_publish = now;
        }
        if ports.node.wait(opt.poll).is_err() {
            tracing::info!("mv-view: stopped by signal");
            break;
        }
    }
    let s = model.snapshot(Instant::now());
    shared.publish(s.clone());
    server.stop();
    Ok(ViewReport {
        end_state: s.state.end_state,
        frames: s.state.frames,
    })
}

/// The loop's own bookkeeping.
struct Loop<'a> {
    opt: &'a ViewOptions,
    pipeline: &'a str,
    last_frame: Option<Instant>,
    frame_warned: bool,
    last_check: Option<Instant>,
    seen_estimator: bool,
    last_publish: Instant,
    /// Harmonics of this round, applied after the estimates.
    harmonics: Vec<HarmonicsMsg>,
}

impl Loop<'_> {
    /// One round: subscriptions, every queue, the estimator's liveness.
    fn round(&mut self, ports: &mut Ports, model: &mut Model) -> Result<(), ViewError> {
        ports.subscribe_results()?;
        self.drain_rois(ports, model)?;
        self.drain_frames(ports, model)?;
        self.harmonics.clear();
        if let Some(sub) = &ports.harmonics {
            while let Some(s) = sub.receive().map_err(|source| ViewError::Receive {
                service: ports.harm_service.clone(),
                source,
            })? {
                ports.heartbeat.beat();
                self.harmonics.push(*s);
            }
        }
        self.drain_estimates(ports, model)?;
        for h in &self.harmonics {
            model.on_harmonics(h);
        }
        if model.has_estimates() {
            ports.subscribe_frames();
        }
        if self.estimator_gone(model) {
            // it may have sent its end of stream just before it exited: take that first
            self.drain_estimates(ports, model)?;
            model.peer_died(ESTIMATOR);
        }
        Ok(())
    }

    fn drain_estimates(&mut self, ports: &mut Ports, model: &mut Model) -> Result<(), ViewError> {
        let Some(sub) = &ports.estimates else {
            return Ok(());
        };
        while let Some(s) = sub.receive().map_err(|source| ViewError::Receive {
            service: ports.est_service.clone(),
            source,
        })? {
            ports.heartbeat.beat();
            if model.on_estimate(&s, Instant::now(), shared::wire::now_ns()) {
                self.seen_estimator = true;
            }
        }
        Ok(())
    }

    fn drain_rois(&mut self, ports: &mut Ports, model: &mut Model) -> Result<(), ViewError> {
        while let Some(s) = ports.rois.receive().map_err(|source| ViewError::Receive {
            service: ports.rois_service.clone(),
            source,
        })? {
            // about 40 KB each, a few per second: copied into the model right away
            model.on_roi_state(&s);
        }
        Ok(())
    }

    /// Takes every queued frame, keeps its timestamp, and downsamples at most one per
    /// [`ViewOptions::frame_every`]; each sample is released before the next is taken.
    fn drain_frames(&mut self, ports: &mut Ports, model: &mut Model) -> Result<(), ViewError> {
        let Some(sub) = &ports.frames else {
            return Ok(());
        };
        while let Some(s) = sub.receive().map_err(|source| ViewError::Receive {
            service: ports.frames_service.clone(),
            source,
        })? {
            ports.heartbeat.beat();
            let h = *s.user_header();
            if !model.on_frame_header(&h) || h.is_end() || h.is_bad() {
                continue;
            }
            let due = self
                .last_frame
                .is_none_or(|t| t.elapsed() >= self.opt.frame_every);
            if !due {
                continue;
            }
            self.last_frame = Some(Instant::now());
            match frame::downsample(&h, s.payload()) {
                Ok(f) => model.set_frame(f),
                Err(e) if !self.frame_warned => {
                    self.frame_warned = true;
                    tracing::warn!("mv-view: {e}; not shown");
                }
                Err(_) => {}
            }
        }
        Ok(())
    }

    /// Every [`ViewOptions::peer_check`] while the stream runs: whether the estimator is
    /// gone (dead, or absent after it was seen) without an end of stream.
    fn estimator_gone(&mut self, model: &Model) -> bool {
        if model.end_state().is_final() {
            return false;
        }
        if self
            .last_check
            .is_some_and(|t| t.elapsed() < self.opt.peer_check)
        {
            return false;
        }
        self.last_check = Some(Instant::now());
        match services::peer_state(self.pipeline, ESTIMATOR) {
            PeerState::Alive => {
                self.seen_estimator = true;
                false
            }
            PeerState::Dead => true,
            PeerState::Absent => self.seen_estimator,
        }
    }
}
