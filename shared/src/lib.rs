//! The wire contract of microvision: one place for every process.
//!
//! Layout:
//! - [`wire`]: the `#[repr(C)]` shared-memory types (frame header, per-frame estimate,
//!   per-cycle harmonics) and their flags and status codes;
//! - [`services`]: service names derived from a pipeline name, and the helpers that open
//!   each service with identical settings on both sides;
//! - [`config`]: the configuration type (TOML file, same key names as the command-line flags);
//! - [`logging`]: the one log set-up of every process;
//! - [`grey`]: grey pixels from colour and floating-point images, for frames and mirror
//!   stacks alike;
//! - [`imagej`]: the layout of ImageJ's TIFF stacks of more than 4 GiB, which both the
//!   producer (frames) and the estimator (a mirror stack) read.
//!
//! Frames travel as `[u16]` slices with a [`wire::FrameHeader`] user header, written straight
//! into the loaned shared-memory sample by the producer: nothing is copied between processes.

pub mod config;
pub mod grey;
pub mod imagej;
pub mod logging;
pub mod services;
pub mod wire;

pub use config::{Config, ConfigError};
pub use wire::{EstimateMsg, FrameHeader, HarmonicsMsg};
