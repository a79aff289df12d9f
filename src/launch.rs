//! `microvision run`: spawns mv-sink, mv-estimator and mv-producer (its direct children)
//! under a unique pipeline name, shows progress, waits for the end of stream, and exits
//! non-zero with the failing process's message if one fails.
//!
//! Exit codes (documented in the README):
//! - 0: every frame measured;
//! - 1: the run completed but some frames were not measured (bad, invalid, untrusted or
//!   lost); `summary.json` lists each with its reason;
//! - 2: a process failed (bad setup, a crashed peer, ...);
//! - 130: interrupted (Ctrl-C / SIGTERM); results written so far are flushed.

use anyhow::{Context, Result, bail};
use clap::Args;
use shared::Config;
use shared::services::{self, Ipc};
use shared::wire::{self, HeartbeatMsg};
use std::io::{IsTerminal, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

pub const EXIT_SKIPPED: u8 = 1;
pub const EXIT_FAILED: u8 = 2;
pub const EXIT_INTERRUPTED: u8 = 130;

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Complete,
    Skipped,
    Interrupted,
}

impl Outcome {
    pub fn exit_code(self) -> ExitCode {
        match self {
            Outcome::Complete => ExitCode::SUCCESS,
            Outcome::Skipped => ExitCode::from(EXIT_SKIPPED),
            Outcome::Interrupted => ExitCode::from(EXIT_INTERRUPTED),
        }
    }
}

/// Flags of `microvision run`; the same names are the keys of the `--config` TOML file.
#[derive(Args, Debug, Clone, Default)]
pub struct RunArgs {
    /// A directory of PNG/TIFF frames (file-name order) or a multi-page TIFF stack.
    #[arg(long, conflicts_with = "camera")]
    pub replay: Option<PathBuf>,
    /// A V4L2 camera device such as /dev/video0.
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// Strobe phases per drive cycle (1 = non-periodic, e.g. a calibration series).
    #[arg(long)]
    pub phases: Option<u32>,
    /// Phase of the first frame (0..phases), for a camera or a replay.
    #[arg(long)]
    pub phase_offset: Option<u32>,
    /// Background (mirror) image: fixed-pattern-noise weights and flat field.
    #[arg(long)]
    pub background: Option<PathBuf>,
    /// Mask of the moving part in frame 0 (nonzero = moving); ROIs tile it.
    #[arg(long)]
    pub mask: Option<PathBuf>,
    /// Explicit ROI list (CSV x,y,w,h or TOML [[roi]]).
    #[arg(long)]
    pub rois: Option<PathBuf>,
    /// ROI side, pixels (16..=256, default 64).
    #[arg(long)]
    pub roi_size: Option<u32>,
    /// Output folder (default ./out); results go straight into it.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// TOML config file; flags given here override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Replay pacing, frames per second (default: as fast as possible).
    #[arg(long)]
    pub fps: Option<f64>,
    /// Replay the recording again and again (soak runs); stop with Ctrl-C. The passes after
    /// the first come from memory when the recording fits in 1 GiB and every frame decoded.
    #[arg(long = "loop")]
    pub loop_replay: bool,
    /// Cycles in the running-window estimate (default 10).
    #[arg(long)]
    pub window_cycles: Option<u32>,
    /// Translation mode: iterative (default) or thesis.
    #[arg(long, value_parser = parse_mode)]
    pub mode: Option<shared::config::Mode>,
    /// Divide frames by the normalised background (default: automatic, on when the
    /// background is a stack of >= 4 exposures).
    #[arg(long, conflicts_with = "no_flat_field")]
    pub flat_field: bool,
    /// Never divide frames by the background.
    #[arg(long)]
    pub no_flat_field: bool,
    /// Largest rotation the coarse search covers, degrees (default 6).
    #[arg(long)]
    pub max_angle_deg: Option<f64>,
    /// Overwrite results already in --out.
    #[arg(long)]
    pub force: bool,
    /// Seconds a process may make no progress (no heartbeat) before the run is stopped
    /// as stuck, naming it (default 10; longer than the slowest frame).
    #[arg(long)]
    pub stall_timeout: Option<f64>,
    /// Cycles whose p-p and phase form the change alarms' baseline (default 50).
    #[arg(long)]
    pub baseline_cycles: Option<u32>,
    /// Command run once per change alarm, with the event in MV_ALARM_* environment
    /// variables; it never blocks the pipeline.
    #[arg(long)]
    pub on_alarm: Option<String>,
    /// Estimator worker threads (default 0 = one per core); the results do not depend
    /// on it.
    #[arg(long)]
    pub threads: Option<u32>,
    /// Do not separate the static layer (the substrate seen through the etch holes) from
    /// the moving plate; by default it is learnt from the first frames.
    #[arg(long)]
    pub no_static_layer: bool,
    /// Serve a read-only live view of the run (mv-view) on ADDR (host:port, default
    /// 127.0.0.1:8750; loopback unless given). It stays up after the run until Ctrl-C.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = live::DEFAULT_ADDR)]
    pub live: Option<String>,
}

fn parse_mode(s: &str) -> Result<shared::config::Mode, String> {
    match s {
        "iterative" => Ok(shared::config::Mode::Iterative),
        "thesis" => Ok(shared::config::Mode::Thesis),
        _ => Err(format!("unknown mode {s:?} (iterative or thesis)")),
    }
}

/// The effective configuration: the file, then the flags.
pub fn config(a: &RunArgs) -> Result<Config> {
    let mut c = match &a.config {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    if let Some(v) = &a.replay {
        c.replay = Some(v.clone());
        c.camera = None;
    }
    if let Some(v) = &a.camera {
        c.camera = Some(v.clone());
        c.replay = None;
    }
    macro_rules! set {
        ($($f:ident),*) => { $( if let Some(v) = a.$f.clone() { c.$f = v.into(); } )* };
    }
    set!(
        phases,
        phase_offset,
        roi_size,
        out,
        fps,
        window_cycles,
        mode,
        max_angle_deg,
        stall_timeout,
        baseline_cycles,
        threads
    );
    if a.on_alarm.is_some() {
        c.on_alarm = a.on_alarm.clone();
    }
    if a.live.is_some() {
        c.live = a.live.clone();
    }
    if a.background.is_some() {
        c.background = a.background.clone();
    }
    if a.mask.is_some() {
        c.mask = a.mask.clone();
    }
    if a.rois.is_some() {
        c.rois = a.rois.clone();
    }
    if a.loop_replay {
        c.loop_replay = true;
    }
    if a.flat_field {
        c.flat_field = Some(true);
    }
    if a.no_flat_field {
        c.flat_field = Some(false);
    }
    if a.force {
        c.force = true;
    }
    if a.no_static_layer {
        c.static_layer = false;
    }
    c.validate()?;
    if c.replay.is_none() && c.camera.is_none() {
        bail!("give --replay PATH (a folder of frames or a TIFF stack) or --camera /dev/videoN");
    }
    Ok(c)
}

/// Checks the inputs before any process starts, so that a typo fails fast and clearly.
/// Returns the frames a replay will produce (for the progress ETA; counted once here: a
/// folder's TIFF files are opened to count their pages); None for a camera or a loop.
fn preflight(c: &Config) -> Result<Option<u64>> {
    let mut frames = None;
    if let Some(p) = &c.replay {
        if !p.exists() {
            bail!("replay path {} does not exist", p.display());
        }
        if !p.is_dir() && producer::files::is_tiff(p) {
            let n = producer::files::count_tiff_pages(p)
                .with_context(|| format!("replay stack {}", p.display()))?;
            if n == 0 {
                // (it said "holds 0 pages, fewer than one cycle" of a PNG named .tif)
                bail!(
                    "replay stack {} is not a readable TIFF file (its header does not decode)",
                    p.display()
                );
            }
            if n < c.phases as usize && !c.loop_replay {
                bail!(
                    "replay stack {} holds {n} pages, fewer than one cycle of {} phases",
                    p.display(),
                    c.phases
                );
            }
            frames = Some(n as u64);
        }
        if p.is_dir() {
            let n = producer::files::count_folder_frames(p)
                .with_context(|| format!("replay folder {}", p.display()))?;
            if n == 0 {
                bail!("replay folder {} holds no PNG or TIFF frames", p.display());
            }
            if n < c.phases as usize && !c.loop_replay {
                bail!(
                    "replay folder {} holds {n} frames, fewer than one cycle of {} phases",
                    p.display(),
                    c.phases
                );
            }
            frames = Some(n as u64);
        }
    }
    if c.loop_replay {
        frames = None;
    }
    for (what, p) in [
        ("background", &c.background),
        ("mask", &c.mask),
        ("ROI list", &c.rois),
    ] {
        if let Some(p) = p {
            std::fs::File::open(p).with_context(|| format!("{what} {}", p.display()))?;
        }
    }
    sink::writer::ResultWriter::check_out_dir(&c.out, c.force)?;
    Ok(frames)
}

fn sibling(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot locate the microvision executable")?;
    let p = exe.with_file_name(name);
    if !p.exists() {
        bail!(
            "{} not found next to {} (build the whole workspace: cargo build --release --workspace)",
            name,
            exe.display()
        );
    }
    Ok(p)
}

fn unique_pipeline() -> (String, u64) {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    let id = nanos ^ ((std::process::id() as u64) << 32);
    (
        format!("mv{}-{:x}", std::process::id(), nanos & 0xffff_ffff),
        id,
    )
}

/// A child process of the run.
struct Proc {
    name: &'static str,
    child: Child,
    status: Option<std::process::ExitStatus>,
    /// Last heartbeat (or the spawn time, before the first).
    last_beat: Instant,
}

/// Sends `sig` to a child (never to anything else: the pid is the child's own).
fn signal(child: &Child, sig: rustix::process::Signal) {
    let _ = rustix::process::kill_process(rustix::process::Pid::from_child(child), sig);
}

/// The run's config file for the children; removed when the run ends, however it ends.
struct ChildConfig {
    path: PathBuf,
}

impl ChildConfig {
    fn write(pipeline: &str, cfg: &Config) -> Result<Self> {
        let path = std::env::temp_dir().join(format!("microvision-{pipeline}.toml"));
        std::fs::write(&path, cfg.to_toml())
            .with_context(|| format!("cannot write {}", path.display()))?;
        Ok(Self { path })
    }
}

impl Drop for ChildConfig {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Starts sink, estimator and producer in that order; if one cannot start, stops the ones
/// already running.
fn spawn_all(pipeline: &str, run_id: u64, cfg_path: &Path) -> Result<Vec<Proc>> {
    let spawn = |name: &'static str| -> Result<Proc> {
        let child = Command::new(sibling(name)?)
            .arg("--pipeline")
            .arg(pipeline)
            .arg("--run-id")
            .arg(run_id.to_string())
            .arg("--config")
            .arg(cfg_path)
            .spawn()
            .with_context(|| format!("cannot start {name}"))?;
        Ok(Proc {
            name,
            child,
            status: None,
            last_beat: Instant::now(),
        })
    };
    let mut started: Vec<Proc> = Vec::with_capacity(3);
    for name in ["mv-sink", "mv-estimator", "mv-producer"] {
        match spawn(name) {
            Ok(p) => started.push(p),
            Err(e) => {
                for p in &mut started {
                    let _ = p.child.kill();
                    let _ = p.child.wait();
                }
                return Err(e);
            }
        }
    }
    Ok(started)
}

/// After the first failure, how long the other processes get to notice it and exit on
/// their own (they flush their results), before they are sent SIGTERM ...
const STOP_GRACE: Duration = Duration::from_millis(1000);
/// ... and then SIGKILL: every run ends within 2 s of a peer's death.
const KILL_AFTER: Duration = Duration::from_millis(1800);
/// A child found killed by a signal this soon after a peer's error exit is named as the
/// cause instead (well before STOP_GRACE, after which the launcher's own signals kill).
const CAUSE_WINDOW: Duration = Duration::from_millis(500);
/// Poll period of the supervision loop: how soon the end of the last child is seen (the
/// run's own end; 50 ms was 7 % of a 320x240 run of 256 frames).
const POLL: Duration = Duration::from_millis(5);
/// How often the progress reads the new rows of rotation.csv.
const PROGRESS_POLL: Duration = Duration::from_millis(50);

/// Watches the children: exits, heartbeats (a stuck child), the user's signal.
struct Supervisor {
    procs: Vec<Proc>,
    beats: iceoryx2::port::subscriber::Subscriber<Ipc, HeartbeatMsg, ()>,
    // keeps the launcher's node (and so its subscription) alive for the run
    _node: iceoryx2::node::Node<Ipc>,
    run_id: u64,
    stall_timeout: Duration,
    interrupted: Arc<AtomicBool>,
    forwarded: bool,
    failure: Option<(String, Instant)>,
    /// Whether the failure so far is a child's error exit (a peer's death may be its cause).
    failure_by_exit: bool,
    terminated: bool,
    /// The live view's state in this run (`--live`; see [`live`]).
    live: live::LiveState,
}

impl Supervisor {
    /// Subscribes to the pipeline's heartbeats; call before the children start, so that no
    /// beat is missed.
    fn new(
        pipeline: &str,
        run_id: u64,
        stall_timeout: f64,
        interrupted: Arc<AtomicBool>,
    ) -> Result<Self> {
        let node = services::create_node("microvision", pipeline)?;
        let beats = services::open_heartbeat(&node, pipeline)?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("cannot subscribe to the heartbeats: {e:?}"))?;
        Ok(Self {
            procs: Vec::new(),
            beats,
            _node: node,
            run_id,
            stall_timeout: Duration::from_secs_f64(stall_timeout),
            interrupted,
            forwarded: false,
            failure: None,
            failure_by_exit: false,
            terminated: false,
            live: live::LiveState::default(),
        })
    }

    fn interrupted(&self) -> bool {
        self.interrupted.load(Ordering::SeqCst)
    }

    fn fail(&mut self, msg: String) {
        if self.failure.is_none() && !self.interrupted() {
            self.failure = Some((msg, Instant::now()));
        }
    }

    /// Collects the exit of every child that ended; a non-zero exit is the run's failure.
    /// A child killed by a signal is the cause over one that exited with an error: its
    /// peers see it die and exit with their own error (`mv-producer died`), and may be
    /// reaped first, in the same pass or the one before (within [`CAUSE_WINDOW`]).
    fn reap(&mut self) {
        let mut failed: Option<(String, bool)> = None;
        for p in self.procs.iter_mut().filter(|p| p.status.is_none()) {
            if let Ok(Some(st)) = p.child.try_wait() {
                p.status = Some(st);
                let killed = st.code().is_none();
                if !st.success() && failed.as_ref().is_none_or(|(_, k)| killed && !k) {
                    failed = Some((format!("{} failed ({st})", p.name), killed));
                }
            }
        }
        match failed {
            Some((f, true))
                if self.failure_by_exit
                    && !self.terminated
                    && !self.interrupted()
                    && self
                        .failure
                        .as_ref()
                        .is_some_and(|(_, at)| at.elapsed() < CAUSE_WINDOW) =>
            {
                // the message only: the grace before stopping the others runs from the
                // first exit
                if let Some((m, _)) = &mut self.failure {
                    *m = f;
                }
                self.failure_by_exit = false;
            }
            Some((f, killed)) => {
                if self.failure.is_none() && !self.interrupted() {
                    self.failure_by_exit = !killed;
                }
                self.fail(f);
            }
            None => {}
        }
    }

    /// A SIGTERM sent to the launcher alone is forwarded once, so the children flush and
    /// exit (children in the terminal's process group got a Ctrl-C themselves).
    fn forward_signal(&mut self) {
        if self.interrupted() && !self.forwarded {
            self.forwarded = true;
            for p in self.procs.iter().filter(|p| p.status.is_none()) {
                signal(&p.child, rustix::process::Signal::TERM);
            }
        }
    }

    /// Reads the heartbeats; a running child whose last beat is older than the stall
    /// timeout is stuck: it is killed (so its peers see a dead process, flush and exit) and
    /// named as the run's failure. The oldest silence is the cause: a process blocked
    /// behind a stuck peer still beats while it waits.
    fn watch_heartbeats(&mut self) {
        while let Ok(Some(b)) = self.beats.receive() {
            let b = *b;
            if b.format_version != wire::FORMAT_VERSION || b.run_id != self.run_id {
                continue;
            }
            let name = wire::role::name(b.role);
            if let Some(p) = self.procs.iter_mut().find(|p| p.name == name) {
                p.last_beat = Instant::now();
            }
        }
        if self.failure.is_some() || self.interrupted() {
            return;
        }
        let stuck = self
            .procs
            .iter()
            .filter(|p| p.status.is_none() && p.last_beat.elapsed() > self.stall_timeout)
            .max_by_key(|p| p.last_beat.elapsed());
        if let Some(p) = stuck {
            let msg = format!(
                "{} is stuck: no progress for {:.1} s (stopped or hung; --stall-timeout {} s)",
                p.name,
                p.last_beat.elapsed().as_secs_f64(),
                self.stall_timeout.as_secs_f64()
            );
            eprintln!("microvision: {msg}; stopping the run");
            signal(&p.child, rustix::process::Signal::KILL);
            self.fail(msg);
        }
    }

    /// After a failure, the others get STOP_GRACE to exit on their own, then SIGTERM, then
    /// at KILL_AFTER SIGKILL; no sleeping here (the loop keeps polling).
    fn stop_stragglers(&mut self) {
        let Some((_, since)) = &self.failure else {
            return;
        };
        let since = since.elapsed();
        if since > KILL_AFTER {
            for p in self.procs.iter_mut().filter(|p| p.status.is_none()) {
                let _ = p.child.kill();
            }
        } else if since > STOP_GRACE && !self.terminated {
            self.terminated = true;
            for p in self.procs.iter().filter(|p| p.status.is_none()) {
                signal(&p.child, rustix::process::Signal::TERM);
            }
        }
    }

    /// Supervises until every child has exited; returns the first failure.
    fn run(&mut self, progress: &mut Progress) -> Option<String> {
        let mut polled: Option<Instant> = None;
        loop {
            self.reap();
            if self.procs.iter().all(|p| p.status.is_some()) {
                break;
            }
            self.forward_signal();
            self.watch_heartbeats();
            self.stop_stragglers();
            if polled.is_none_or(|t| t.elapsed() >= PROGRESS_POLL) {
                polled = Some(Instant::now());
                if !self.live_after_pipeline(progress) {
                    progress.poll();
                }
            }
            std::thread::sleep(POLL);
        }
        self.failure.take().map(|(m, _)| m)
    }
}

/// Counts the rows the sink has flushed to rotation.csv (reads only the new bytes).
struct Progress {
    path: PathBuf,
    offset: u64,
    lines: u64,
    rows: u64,
    total: Option<u64>,
    /// When the run started: an older rotation.csv is an earlier run's.
    since: std::time::SystemTime,
    start: Instant,
    last_print: Instant,
    /// `latency_ms` of the rows read since the last progress line.
    latency: Vec<f64>,
    bar: Option<indicatif::ProgressBar>,
}

impl Progress {
    fn new(out: &Path, total: Option<u64>) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let b = match total {
                Some(t) => indicatif::ProgressBar::new(t),
                None => indicatif::ProgressBar::new_spinner(),
            };
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frames {per_sec} ETA {eta}{msg}",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            b
        });
        Self {
            path: out.join("rotation.csv"),
            since: std::time::SystemTime::now(),
            offset: 0,
            lines: 0,
            rows: 0,
            total,
            start: Instant::now(),
            last_print: Instant::now(),
            latency: Vec::new(),
            bar,
        }
    }

    fn poll(&mut self) {
        let Ok(mut f) = std::fs::File::open(&self.path) else {
            return;
        };
        // a rotation.csv from an earlier run (--force into the same folder) is not counted:
        // this run's sink truncates it and writes its header after `since`
        let fresh = f
            .metadata()
            .and_then(|m| m.modified())
            .is_ok_and(|t| t >= self.since);
        if !fresh {
            return;
        }
        if f.seek(SeekFrom::Start(self.offset)).is_err() {
            return;
        }
        let mut buf = Vec::new();
        if f.read_to_end(&mut buf).is_ok() {
            // whole lines only; a line still being written is read next time
            let whole = buf.iter().rposition(|&b| b == b'\n').map_or(0, |p| p + 1);
            self.offset += whole as u64;
            for line in buf[..whole]
                .split(|&b| b == b'\n')
                .filter(|l| !l.is_empty())
            {
                self.lines += 1;
                // latency_ms is the last column (numeric, never quoted)
                let last = line.rsplit(|&b| b == b',').next().unwrap_or_default();
                let ms = std::str::from_utf8(last)
                    .ok()
                    .and_then(|s| s.parse::<f64>().ok());
                if let Some(ms) = ms {
                    self.latency.push(ms);
                }
            }
            self.rows = self.lines.saturating_sub(1); // the header is the first line
        }
        let fps = self.rows as f64 / self.start.elapsed().as_secs_f64().max(1e-3);
        if let Some(b) = &self.bar {
            b.set_position(self.rows);
            if self.last_print.elapsed() >= Duration::from_secs(1) {
                self.last_print = Instant::now();
                b.set_message(latency_text(&mut self.latency));
            }
        } else if self.last_print.elapsed() >= Duration::from_secs(5) {
            self.last_print = Instant::now();
            let eta = self
                .total
                .map(|t| {
                    format!(
                        ", ETA {:.0} s",
                        (t.saturating_sub(self.rows)) as f64 / fps.max(1e-3)
                    )
                })
                .unwrap_or_default();
            let latency = latency_text(&mut self.latency);
            eprintln!(
                "microvision: {} frames, {fps:.0} frames/s{eta}{latency}",
                self.rows
            );
        }
    }

    fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}

/// ", latency p50 1.2 ms p99 3.4 ms" over `latency` (the rows since the last progress
/// line), "" when none had one; clears it.
fn latency_text(latency: &mut Vec<f64>) -> String {
    if latency.is_empty() {
        return String::new();
    }
    latency.sort_by(f64::total_cmp);
    let at = |q: f64| latency[((latency.len() - 1) as f64 * q).round() as usize];
    let text = format!(", latency p50 {:.1} ms p99 {:.1} ms", at(0.5), at(0.99));
    latency.clear();
    text
}

/// Runs a pipeline with the given configuration.
pub fn run_config(cfg: &Config) -> Result<Outcome> {
    let live = live::address(cfg)?;
    let frames = preflight(cfg)?;
    let (pipeline, run_id) = unique_pipeline();
    let child_cfg = ChildConfig::write(&pipeline, cfg)?;
    let interrupted = Arc::new(AtomicBool::new(false));
    {
        let flag = interrupted.clone();
        let _ = ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst));
    }
    let mut sup = Supervisor::new(&pipeline, run_id, cfg.stall_timeout, interrupted.clone())?;
    if let Some(addr) = &live
        && !sup.start_view(addr, &pipeline, run_id, &child_cfg.path)?
    {
        return Ok(Outcome::Interrupted);
    }
    let procs = spawn_all(&pipeline, run_id, &child_cfg.path);
    let procs = procs.inspect_err(|_| sup.stop_view())?;
    sup.procs.extend(procs);
    let mut progress = Progress::new(&cfg.out, frames);
    let failure = sup.run(&mut progress);
    // with a live view the rows were counted when the pipeline ended (no stale line now)
    if !sup.live.pipeline_ended {
        progress.poll();
    }
    progress.finish();
    drop(child_cfg);
    // Ctrl-C after the pipeline ended only closes the live view: the run's own outcome
    let interrupted = interrupted.load(Ordering::SeqCst) && !sup.live.ended_before_signal;
    outcome(cfg, failure, interrupted, progress.rows)
}

/// The run's outcome from how it ended, with the user's last line.
fn outcome(cfg: &Config, failure: Option<String>, interrupted: bool, rows: u64) -> Result<Outcome> {
    if let Some(msg) = failure {
        bail!("{msg}; results written so far are in {}", cfg.out.display());
    }
    let latency = summary_latency(&cfg.out);
    if interrupted {
        eprintln!(
            "microvision: interrupted{latency}; results so far are in {}",
            cfg.out.display()
        );
        return Ok(Outcome::Interrupted);
    }
    let skipped = count_not_ok(&cfg.out.join("rotation.csv"))?;
    eprintln!(
        "microvision: {rows} frames, {skipped} not measured{latency}; results in {}",
        cfg.out.display()
    );
    Ok(if skipped > 0 {
        Outcome::Skipped
    } else {
        Outcome::Complete
    })
}

/// ", latency p50 1.2 ms p99 3.4 ms" from the run's `summary.json` ("" without one).
fn summary_latency(out: &Path) -> String {
    let Ok(text) = std::fs::read_to_string(out.join(sink::writer::SUMMARY_JSON)) else {
        return String::new();
    };
    let Ok(s) = serde_json::from_str::<sink::writer::Summary>(&text) else {
        return String::new();
    };
    match (s.timings.latency_ms.p50, s.timings.latency_ms.p99) {
        (Some(p50), Some(p99)) => format!(", latency p50 {p50:.1} ms p99 {p99:.1} ms"),
        _ => String::new(),
    }
}

/// Rows of rotation.csv whose status is not `ok`.
pub fn count_not_ok(path: &Path) -> Result<u64> {
    let mut rd =
        csv::Reader::from_path(path).with_context(|| format!("cannot read {}", path.display()))?;
    let idx = rd
        .headers()?
        .iter()
        .position(|h| h == "status")
        .context("rotation.csv has no status column")?;
    let mut n = 0;
    for r in rd.records() {
        if r?.get(idx) != Some("ok") {
            n += 1;
        }
    }
    Ok(n)
}

pub fn run(a: RunArgs) -> Result<Outcome> {
    let cfg = config(&a)?;
    run_config(&cfg)
}

/// `--live`: the live view `mv-view`, a fourth child that serves a read-only page of the
/// run. It starts first, and the pipeline only once it has bound its address and beaten
/// (so a port in use fails the run before any frame is read); it subscribes to the results
/// after the sink (see `view::run`). When the pipeline has ended the launcher keeps
/// waiting for it until Ctrl-C, and then exits with the run's own outcome; a failure of
/// the pipeline still ends the run (exit 2) and stops the view with the others. The
/// heartbeat watchdog covers it like the other three.
mod live {
    use anyhow::{Context, Result, bail};
    use shared::Config;
    use std::time::Duration;

    /// The process name of the view (also its heartbeat role's name).
    pub const VIEW: &str = "mv-view";
    /// The address of a bare `--live`: loopback only.
    pub const DEFAULT_ADDR: &str = "127.0.0.1:8750";
    /// How long the view may take to bind its address and beat once.
    pub const START_TIMEOUT: Duration = Duration::from_secs(10);
    /// How long a stopped view may take to exit before it is killed.
    pub const STOP_TIMEOUT: Duration = Duration::from_secs(2);

    /// The live view's part of a run.
    #[derive(Debug, Default)]
    pub struct LiveState {
        /// The page's URL, once the view is up.
        pub url: Option<String>,
        /// The three pipeline processes have all exited.
        pub pipeline_ended: bool,
        /// ... and that happened before any Ctrl-C (which then only closes the view).
        pub ended_before_signal: bool,
    }

    /// The checked `live` address of `cfg` (None without `--live`); warns on stderr when
    /// it is not a loopback address.
    pub fn address(cfg: &Config) -> Result<Option<String>> {
        let Some(text) = &cfg.live else {
            return Ok(None);
        };
        let addrs: Vec<std::net::SocketAddr> = std::net::ToSocketAddrs::to_socket_addrs(text)
            .with_context(|| format!("--live {text:?}: not a host:port address"))?
            .collect();
        if addrs.is_empty() {
            bail!("--live {text:?}: resolves to no address");
        }
        if !addrs.iter().all(|a| a.ip().is_loopback()) {
            eprintln!(
                "microvision: warning: the live view listens on {text}, which is not a loopback \
                 address: anyone who can reach this machine can watch the run (read-only)"
            );
        }
        Ok(Some(text.clone()))
    }
}

impl Supervisor {
    /// Starts mv-view and waits until it beats (it has bound `addr` and opened its node);
    /// `Ok(false)` when Ctrl-C came first. An early exit or a silent view is an error.
    fn start_view(
        &mut self,
        addr: &str,
        pipeline: &str,
        run_id: u64,
        cfg_path: &Path,
    ) -> Result<bool> {
        let child = Command::new(sibling(live::VIEW)?)
            .arg("--pipeline")
            .arg(pipeline)
            .arg("--run-id")
            .arg(run_id.to_string())
            .arg("--config")
            .arg(cfg_path)
            .spawn()
            .with_context(|| format!("cannot start {}", live::VIEW))?;
        let mut p = Proc {
            name: live::VIEW,
            child,
            status: None,
            last_beat: Instant::now(),
        };
        let start = Instant::now();
        loop {
            let mut beat = false;
            while let Ok(Some(b)) = self.beats.receive() {
                beat |= b.format_version == wire::FORMAT_VERSION
                    && b.run_id == self.run_id
                    && b.role == wire::role::VIEW;
            }
            if beat {
                break;
            }
            if let Ok(Some(st)) = p.child.try_wait() {
                bail!("{} failed ({st}) before the run started", live::VIEW);
            }
            if self.interrupted() {
                stop_child(&mut p);
                return Ok(false);
            }
            if start.elapsed() > live::START_TIMEOUT {
                let _ = p.child.kill();
                let _ = p.child.wait();
                bail!(
                    "{} did not start within {} s",
                    live::VIEW,
                    live::START_TIMEOUT.as_secs()
                );
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        p.last_beat = Instant::now();
        self.procs.push(p);
        let url = format!("http://{addr}/");
        eprintln!("live view: {url}");
        self.live.url = Some(url);
        Ok(true)
    }

    /// Stops a running mv-view (the pipeline could not be started).
    fn stop_view(&mut self) {
        for p in self
            .procs
            .iter_mut()
            .filter(|p| p.name == live::VIEW && p.status.is_none())
        {
            stop_child(p);
        }
    }

    /// With a live view: once the three pipeline processes have exited, notes whether that
    /// was before any Ctrl-C, closes the progress display and says once that the view
    /// stays up. Returns whether the pipeline has ended (no progress left to show).
    fn live_after_pipeline(&mut self, progress: &mut Progress) -> bool {
        let Some(url) = self.live.url.clone() else {
            return false;
        };
        if self.live.pipeline_ended {
            return true;
        }
        let ended = self
            .procs
            .iter()
            .filter(|p| p.name != live::VIEW)
            .all(|p| p.status.is_some());
        if !ended {
            return false;
        }
        self.live.pipeline_ended = true;
        self.live.ended_before_signal = !self.interrupted();
        progress.poll();
        progress.finish();
        if self.failure.is_none() && !self.interrupted() {
            eprintln!(
                "microvision: the run has ended ({} frames); the live view stays up at {url} \
                 until Ctrl-C",
                progress.rows
            );
        }
        true
    }
}

/// SIGTERM to a child, then SIGKILL if it has not exited within [`live::STOP_TIMEOUT`].
fn stop_child(p: &mut Proc) {
    signal(&p.child, rustix::process::Signal::TERM);
    let start = Instant::now();
    while start.elapsed() < live::STOP_TIMEOUT {
        if let Ok(Some(st)) = p.child.try_wait() {
            p.status = Some(st);
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = p.child.kill();
    p.status = p.child.wait().ok();
}
