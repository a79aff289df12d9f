//! The rotation estimation core of microvision, a pure library (no IPC, no files in the
//! math), and the `mv-estimator` process built on it. Its test oracle, the analytic
//! recording generator, is the `synth` crate (a dev-dependency only).
//!
//! Layout, in the order of the method:
//! - [`image`]: gray `f32` images and loading of masks and backgrounds;
//! - [`roi`]: ROI layouts (tiles over a mask, explicit lists, rectangles);
//! - [`automask`]: the moving part found from the first frames, for a start without a mask;
//! - [`fpn`]: fixed-pattern noise per ROI from a background image, flat-field gain;
//! - [`gradient`]: derivative filters and the per-ROI gradient sums ([`gradient::GradSums`]);
//! - [`interp`]: cubic B-spline resampling;
//! - [`rigid`]: thesis LSQ/WLSQ closed forms and the exact weighted rigid fit;
//! - [`pairs`]: the ROI-pairs estimator;
//! - [`harmonics`]: per-cycle DFT with propagated errors;
//! - [`plan`]: the per-frame estimator that ties them together;
//! - [`cycle`]: per-cycle bookkeeping (cycle closing, per-cycle harmonics), pure;
//! - [`pivot`]: the pivot a rotating device turns about, against period slips, pure;
//! - [`window`]: running per-phase sums over the last W cycles;
//! - [`process`]: the `mv-estimator` loop over iceoryx2 (the only module with IPC).
//!
//! The per-frame hot loops (the fine stage's Gauss-Newton step, the period check's step,
//! the spline prefilter's column pass and transpose) are compiled twice with the
//! `multiversion` crate: for the baseline x86-64 target and for AVX2 + FMA, chosen once at
//! run time from the CPU. The arithmetic is the same (no fused multiply-adds: Rust does
//! not contract `a * b + c`), so both give the same results bit for bit; the AVX2 build
//! has the VEX encodings' non-destructive operands. Measured in the README (Speed).

pub mod automask;
pub mod cycle;
pub mod fpn;
pub mod gradient;
pub mod harmonics;
pub mod image;
pub mod interp;
pub mod pairs;
pub mod pivot;
pub mod plan;
pub mod process;
pub mod rigid;
pub mod roi;
pub mod window;
