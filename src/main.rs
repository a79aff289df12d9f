//! `microvision`: the one command a user runs. Thin: parses flags and calls [`launch`] (run a
//! pipeline of three processes) or [`demo`] (synthesize a recording and run it).

mod demo;
mod launch;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Sub-pixel motion and in-plane rotation of MEMS devices from stroboscopic video.
#[derive(Parser, Debug)]
#[command(name = "microvision", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Measure a recording (--replay) or a live camera (--camera): runs mv-producer,
    /// mv-estimator and mv-sink as separate processes over shared memory.
    Run(launch::RunArgs),
    /// Write a synthetic recording with known truth (frames, background, mask, truth.csv).
    Synth(demo::SynthArgs),
    /// Synthesize a sinusoidal recording and run the whole pipeline on it.
    Demo(demo::DemoArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Run(a) => launch::run(a),
        Command::Synth(a) => demo::synth(a).map(|_| launch::Outcome::Complete),
        Command::Demo(a) => demo::demo(a),
    };
    match result {
        Ok(o) => o.exit_code(),
        Err(e) => {
            eprintln!("microvision: error: {e:#}");
            ExitCode::from(launch::EXIT_FAILED)
        }
    }
}
