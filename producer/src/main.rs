//! `mv-producer`: publishes a replayed recording or a live camera on a pipeline's frames
//! service. Flags override the `--config` file (same key names).

use anyhow::Context;
use clap::Parser;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;

#[derive(Debug, Parser)]
#[command(name = "mv-producer", version, about = "microvision frame producer")]
struct Args {
    /// Pipeline name: every process of one run uses the same one.
    #[arg(long)]
    pipeline: String,
    /// Run id written into every frame header.
    #[arg(long)]
    run_id: u64,
    /// TOML configuration (keys = the long flag names).
    #[arg(long)]
    config: Option<PathBuf>,
    /// A directory of PNG/TIFF frames, a multi-page TIFF stack or one image file.
    #[arg(long, conflicts_with = "camera")]
    replay: Option<PathBuf>,
    /// A V4L2 camera device such as /dev/video0.
    #[arg(long)]
    camera: Option<PathBuf>,
    /// Strobe phases per drive cycle.
    #[arg(long)]
    phases: Option<u32>,
    /// Phase of the first frame (camera or replay).
    #[arg(long)]
    phase_offset: Option<u32>,
    /// Replay pacing in frames per second (0 = as fast as possible).
    #[arg(long)]
    fps: Option<f64>,
    /// Replay the recording again and again (after the first pass from memory when the
    /// recording fits in 1 GiB and every frame decoded).
    #[arg(long = "loop")]
    loop_replay: bool,
}

fn config(args: &Args) -> anyhow::Result<shared::Config> {
    let mut cfg = match &args.config {
        Some(path) => shared::Config::load(path)?,
        None => shared::Config::default(),
    };
    if let Some(p) = &args.replay {
        cfg.replay = Some(p.clone());
        cfg.camera = None;
    }
    if let Some(d) = &args.camera {
        cfg.camera = Some(d.clone());
        cfg.replay = None;
    }
    if let Some(v) = args.phases {
        cfg.phases = v;
    }
    if let Some(v) = args.phase_offset {
        cfg.phase_offset = v;
    }
    if let Some(v) = args.fps {
        cfg.fps = v;
    }
    if args.loop_replay {
        cfg.loop_replay = true;
    }
    cfg.validate()?;
    Ok(cfg)
}

fn run(args: Args) -> anyhow::Result<()> {
    let cfg = config(&args)?;
    // SIGINT/SIGTERM are handled by the iceoryx2 node inside `run`; nothing sets this flag
    // in the binary.
    let shutdown = AtomicBool::new(false);
    let opts = producer::RunOptions {
        progress_every: 1000,
        ..Default::default()
    };
    let stats = producer::run_with(&cfg, &args.pipeline, args.run_id, &shutdown, &opts)
        .with_context(|| format!("mv-producer, pipeline {:?}", args.pipeline))?;
    eprintln!(
        "mv-producer: {} frames ({} bad, {} lost by the camera or missing from the numbering, {} undelivered) in {:.2} s{}",
        stats.frames,
        stats.bad_frames,
        stats.skipped,
        stats.undelivered,
        stats.elapsed.as_secs_f64(),
        if stats.interrupted {
            ", interrupted"
        } else {
            ""
        }
    );
    Ok(())
}

fn main() -> ExitCode {
    shared::logging::init();
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("mv-producer: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
