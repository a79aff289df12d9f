//! The producer of microvision: frame sources and the `mv-producer` process.
//!
//! Layout:
//! - [`source`]: the [`FrameSource`] trait, [`Frame`] and the per-frame error type;
//! - [`files`]: replay of a directory of PNG/TIFF frames, a multi-page TIFF stack or one file;
//! - [`looped`]: `--loop` replay, whose passes after the first come from memory;
//! - [`camera`]: a V4L2 camera, and [`camera::convert_buffer`] (buffer -> pixels, pure);
//! - [`publish`]: the run loop that publishes frames on the pipeline's frames service
//!   ([`publish::run`]), used by `src/main.rs` and by tests.

pub mod camera;
pub mod files;
pub mod looped;
pub mod publish;
pub mod source;

pub use publish::{RunError, RunOptions, RunStats, run, run_with};
pub use source::{Frame, FrameError, FrameSource, Read};
