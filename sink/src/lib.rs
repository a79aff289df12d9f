//! The sink of microvision: writes the results of one run.
//!
//! Layout:
//! - [`writer`]: [`ResultWriter`], pure file output (`rotation.csv`, `harmonics.csv`,
//!   `harmonics_window.csv`, `events.csv`, `rois.csv`, `summary.json`, SVG plots); no IPC,
//!   tests drive it directly;
//! - [`alarms`]: the change detector on the per-cycle harmonics, pure (no IO) so that other
//!   processes (the live view) run the same one;
//! - [`period`]: whether the angles repeat every `--phases` frames (a wrong phase count
//!   groups the wrong frames into cycles), pure;
//! - [`hook`]: [`hook::AlarmHook`], the `--on-alarm` command, started per alarm without ever
//!   waiting for it;
//! - `rows`: one struct per CSV file; its fields are the columns (header and rows come from
//!   it);
//! - `plot`: the SVG plots drawn by the writer at the end of a run, and `PlotData`, the
//!   bounded data the writer collects for them;
//! - [`run()`]: the `mv-sink` process loop: subscribes to the estimates, harmonics and ROI
//!   state of a pipeline, hands every message of its run to the writer, starts the alarm
//!   command, and ends on END_OF_STREAM, on SIGINT/SIGTERM or the shutdown flag, or when the
//!   estimator dies.

pub mod alarms;
pub mod hook;
pub mod period;
mod plot;
mod rows;
pub mod run;
pub mod writer;

pub use alarms::{Alarm, Detector};
pub use writer::{EndState, ResultWriter, RunMeta, Summary, WriterError, WriterReport};

pub use run::{RunOptions, SinkError, SinkReport, run, run_with};
