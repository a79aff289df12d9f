//! `microvision`: the one command a user runs. Thin: parses flags and calls [`launch`] (run a
//! pipeline of three processes), [`demo`] (synthesize a recording and run it) or the `report`
//! library (write `report.html` from a run's results).

mod demo;
mod launch;

use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;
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
    // boxed: the run flags are many, and the enum would be as large as all of them
    Run(Box<launch::RunArgs>),
    /// Write a synthetic recording with known truth (frames, background, mask, truth.csv).
    Synth(demo::SynthArgs),
    /// Synthesize a sinusoidal recording and run the whole pipeline on it.
    Demo(demo::DemoArgs),
    /// Write OUT/report.html from a run's results: one self-contained page (inline SVG and
    /// CSS) with the settings, counts, harmonics and the thesis's figures.
    Report(ReportArgs),
}

#[derive(Args, Debug)]
struct ReportArgs {
    /// The results folder of a run (its --out).
    out: PathBuf,
    /// CSV of known angles (columns frame,angle_deg; a synth truth.csv works): adds the
    /// calibration figure (estimated vs reference angle, regression slope, residuals).
    #[arg(long)]
    reference: Option<PathBuf>,
}

fn report(a: ReportArgs) -> anyhow::Result<launch::Outcome> {
    let opts = report::Options {
        reference: a.reference,
    };
    let w = report::write_report(&a.out, &opts)?;
    for n in &w.notes {
        eprintln!("microvision report: note: {n}");
    }
    println!("report: {}", w.path.display());
    Ok(launch::Outcome::Complete)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Run(a) => launch::run(*a),
        Command::Synth(a) => demo::synth(a).map(|_| launch::Outcome::Complete),
        Command::Demo(a) => demo::demo(a),
        Command::Report(a) => report(a),
    };
    match result {
        Ok(o) => o.exit_code(),
        Err(e) => {
            eprintln!("microvision: error: {e:#}");
            ExitCode::from(launch::EXIT_FAILED)
        }
    }
}
