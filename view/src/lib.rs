//! The live view of a microvision run (`mv-view`): a further subscriber of the pipeline's
//! results that serves a read-only web page, so that a slow browser never slows the sink.
//!
//! Layout:
//! - [`model`]: the view's state and the JSON it serves (`/api/state`, `/api/series`,
//!   `/api/waveform`, `/api/rois`); pure, no IPC, bounded memory;
//! - [`frame`]: the latest frame, downsampled to 8 bits, as PNG;
//! - [`http`]: the HTTP threads (GET only) and the compiled-in page (`assets/`, with
//!   uPlot vendored from npm), answering from the latest [`model::Snapshot`];
//! - [`addr`]: the listen address (loopback by default);
//! - [`run()`]: the process loop: drains every queue each round, publishes snapshots,
//!   serves until SIGINT/SIGTERM, also after the end of stream.
//!
//! Alarms: the view runs the sink's change detector (`sink::alarms::Detector`, with the
//! run's `baseline-cycles`) on the per-cycle harmonics it receives, the same messages the
//! sink gets, so the page shows the alarms that `events.csv` gets; they are in
//! `/api/state` and `/api/series` (`alarms`, the columns of `events.csv`).

pub mod addr;
pub mod frame;
pub mod http;
pub mod model;
pub mod run;

pub use addr::{DEFAULT_ADDR, ListenAddr};
pub use run::{ViewError, ViewOptions, ViewReport, run, run_with};
