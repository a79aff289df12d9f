//! The sink of microvision: writes the results of one run.
//!
//! Layout:
//! - [`writer`]: [`ResultWriter`], pure file output (`rotation.csv`, `harmonics.csv`,
//!   `harmonics_window.csv`, `summary.json`, SVG plots); no IPC, tests drive it directly;
//! - `rows`: one struct per CSV file; its fields are the columns (header and rows come from
//!   it);
//! - `plot`: the SVG plots drawn by the writer at the end of a run, and `PlotData`, the
//!   bounded data the writer collects for them;
//! - [`run()`]: the `mv-sink` process loop: subscribes to the estimates and harmonics of a
//!   pipeline, hands every message of its run to the writer, and ends on END_OF_STREAM, on
//!   SIGINT/SIGTERM or the shutdown flag, or when the estimator dies.

mod plot;
mod rows;
pub mod run;
pub mod writer;

pub use writer::{EndState, ResultWriter, RunMeta, Summary, WriterError, WriterReport};

pub use run::{RunOptions, SinkError, SinkReport, run, run_with};
