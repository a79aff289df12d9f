//! `mv-estimator`: the estimator process of a microvision pipeline (thin over
//! `estimator::process`).

use clap::Parser;
use shared::Config;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;

/// Measures every frame of a pipeline against frame 0 and publishes the estimates.
#[derive(Parser, Debug)]
#[command(name = "mv-estimator", version, about)]
struct Args {
    /// Pipeline name (service names derive from it).
    #[arg(long)]
    pipeline: String,
    /// Run id shared by the three processes of the run.
    #[arg(long, default_value_t = 0)]
    run_id: u64,
    /// TOML config file (keys = the long flag names).
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long)]
    phases: Option<u32>,
    #[arg(long)]
    background: Option<PathBuf>,
    #[arg(long)]
    mask: Option<PathBuf>,
    #[arg(long)]
    rois: Option<PathBuf>,
    #[arg(long)]
    roi_size: Option<u32>,
    #[arg(long)]
    window_cycles: Option<u32>,
    /// Worker threads (0 = one per core).
    #[arg(long)]
    threads: Option<u32>,
    /// Live camera run (drop-oldest on the frames service instead of backpressure).
    #[arg(long)]
    camera: Option<PathBuf>,
}

fn main() -> ExitCode {
    shared::logging::init();
    let args = Args::parse();
    match run(args) {
        Ok(r) => {
            eprintln!(
                "mv-estimator: {} frames ({} ok, {} not measured, {} lost at the source, {} lost \
                 in transport), {} cycles, {} measured two at a time",
                r.frames, r.ok, r.not_ok, r.lost_at_source, r.dropped, r.cycles, r.paired
            );
            if r.interrupted {
                ExitCode::from(130)
            } else {
                ExitCode::SUCCESS
            }
        }
        Err(e) => {
            eprintln!("mv-estimator: error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run(a: Args) -> anyhow::Result<estimator::process::Report> {
    let mut cfg = match &a.config {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    if let Some(v) = a.phases {
        cfg.phases = v;
    }
    if a.background.is_some() {
        cfg.background = a.background;
    }
    if a.mask.is_some() {
        cfg.mask = a.mask;
    }
    if a.rois.is_some() {
        cfg.rois = a.rois;
    }
    if let Some(v) = a.roi_size {
        cfg.roi_size = v;
    }
    if let Some(v) = a.window_cycles {
        cfg.window_cycles = v;
    }
    if let Some(v) = a.threads {
        cfg.threads = v;
    }
    if a.camera.is_some() {
        cfg.camera = a.camera;
        cfg.replay = None;
    }
    cfg.validate()?;
    let shutdown = AtomicBool::new(false);
    estimator::process::run(&cfg, &a.pipeline, a.run_id, &shutdown)
}
