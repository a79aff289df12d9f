//! `mv-sink`: writes the results of one microvision pipeline run. Thin: flags, config, logging,
//! exit code; the work is in the `sink` library.

use clap::Parser;
use shared::Config;
use sink::EndState;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;

/// Writes rotation.csv, harmonics.csv, summary.json and SVG plots of one pipeline run.
#[derive(Debug, Parser)]
#[command(name = "mv-sink", version)]
struct Args {
    /// Pipeline name (service names derive from it).
    #[arg(long)]
    pipeline: String,
    /// Run id; messages of other runs are ignored.
    #[arg(long)]
    run_id: u64,
    /// TOML config file (keys are the long flag names); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output folder (results go straight into it).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Overwrite results already in the output folder.
    #[arg(long)]
    force: bool,
}

fn config(args: &Args) -> anyhow::Result<Config> {
    let mut cfg = match &args.config {
        Some(path) => Config::load(path)?,
        None => Config::default(),
    };
    if let Some(out) = &args.out {
        cfg.out = out.clone();
    }
    if args.force {
        cfg.force = true;
    }
    cfg.validate()?;
    Ok(cfg)
}

fn main() -> ExitCode {
    shared::logging::init();
    let args = Args::parse();
    // SIGINT/SIGTERM reach the loop through the iceoryx2 node; nothing sets this flag here.
    static SHUTDOWN: AtomicBool = AtomicBool::new(false);
    let result = config(&args).and_then(|cfg| {
        sink::run(&cfg, &args.pipeline, args.run_id, &SHUTDOWN).map_err(anyhow::Error::from)
    });
    match result {
        Ok(report) if report.end_state == EndState::Interrupted => ExitCode::from(130),
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("mv-sink: error: {e:#}");
            ExitCode::from(1)
        }
    }
}
