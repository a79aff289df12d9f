//! `mv-view`: the live view of one microvision pipeline run. Thin: flags, config, logging,
//! exit code; the work is in the `view` library.

use clap::Parser;
use shared::Config;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use view::ListenAddr;

/// Serves a read-only web page with the live results of one pipeline run.
#[derive(Debug, Parser)]
#[command(name = "mv-view", version)]
struct Args {
    /// Pipeline name (service names derive from it).
    #[arg(long)]
    pipeline: String,
    /// Run id; messages of other runs are ignored.
    #[arg(long)]
    run_id: u64,
    /// TOML config file (keys are the long flag names); its `live` is the address.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Address to listen on, host:port (default: the config's `live`, else 127.0.0.1:8750).
    #[arg(long, value_name = "ADDR")]
    live: Option<String>,
}

fn setup(args: &Args) -> anyhow::Result<(Config, ListenAddr)> {
    let mut cfg = match &args.config {
        Some(path) => Config::load(path)?,
        None => Config::default(),
    };
    if let Some(a) = &args.live {
        cfg.live = Some(a.clone());
    }
    cfg.validate()?;
    let text = cfg.live.as_deref().unwrap_or(view::DEFAULT_ADDR);
    let addr = ListenAddr::parse(text)?;
    Ok((cfg, addr))
}

fn main() -> ExitCode {
    shared::logging::init();
    let args = Args::parse();
    // SIGINT/SIGTERM reach the loop through the iceoryx2 node; nothing sets this flag here.
    static SHUTDOWN: AtomicBool = AtomicBool::new(false);
    let result = setup(&args).and_then(|(cfg, addr)| {
        let on_listen = |local| {
            if addr.is_loopback() {
                tracing::info!("mv-view: serving http://{local}/");
            } else {
                tracing::warn!(
                    "mv-view: serving http://{local}/ on a non-loopback address: anyone who \
                     can reach this machine can watch the run (read-only)"
                );
            }
        };
        view::run(
            &cfg,
            &args.pipeline,
            args.run_id,
            &addr,
            &SHUTDOWN,
            on_listen,
        )
        .map_err(anyhow::Error::from)
    });
    match result {
        // stopped by a signal: the normal end of a server
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("mv-view: error: {e:#}");
            ExitCode::from(1)
        }
    }
}
