//! The per-frame estimator: a plan built once from the reference frame (frame 0), the ROI
//! layout and the optional background and mask; [`FrameEstimator::estimate`] then measures
//! each frame against the reference without allocating.
//!
//! Stages of one frame:
//! 1. **Checks**: size and blank/saturated frames give [`Status::Invalid`].
//! 2. **Flat field** (`flat_field`; the pipeline turns it on when the background averages
//!    at least 4 exposures): frame times `mean(bg)/bg`. Measured on the synthetic sinusoid
//!    (4 cycles, noise and FPN on): worst p-p error 0.33 mdeg without, 0.53 mdeg with a single
//!    mirror exposure (its shot noise is imprinted on every frame; the gain is then smoothed,
//!    which helps but not enough), 0.30 mdeg with a 16-exposure average (gain unsmoothed).
//! 3. **Coarse stage**: a box pyramid (down to ~48 px) of the masked region *including its
//!    edges*; a Gauss-Newton rigid fit (angle, translation) from the previous frame's
//!    estimate, level by level. At the coarsest level the etch-hole grid (pitch ~13 px) is
//!    averaged away, so the fit locks onto aperiodic cues (the plate's outline, the comb,
//!    specks) and no ROI starts more than a fraction of a pitch from the truth. If the fine
//!    stage then fails, an exhaustive search over angle and translation at the coarsest level
//!    restarts it.
//! 4. **Fine stage** per ROI, the gradient method:
//!    - `iterative`: the ROI's pixels are resampled (cubic B-spline) at the current estimate
//!      (the ROI's translation plus the current global rotation, so the rotation inside a
//!      64-px ROI, 1.1 px at 1 degree, does not bias its translation) and the 2x2 normal
//!      equations with the reference's gradients give the update; the global angle is refit
//!      after each sweep; repeat until every update is below `tol_px` (1e-4 px).
//!    - `thesis`: one linear step at the integer-rounded coarse estimate with the linear
//!      bias compensation of the thesis, calibrated per ROI on the reference frame itself
//!      (the reference resampled at known shifts of 0.5 px in x and y gives the 2x2 matrix
//!      that maps the one-step estimate to the true shift).
//! 5. **Rotation**: exact weighted rigid fit with outlier rejection (primary), plus the
//!    thesis's LSQ/WLSQ and the ROI-pairs means on the same ROI translations.
//!
//! Layout, one file per stage (each with its unit tests): `template.rs` (per-ROI data from
//! the reference, the thesis bias calibration), `coarse.rs` (the box pyramid, its
//! Gauss-Newton fit and the exhaustive search), `fine.rs` (the gradient-method sweeps),
//! `fit.rs` (the rigid fits on the ROI translations), `track.rs` (one ROI's translation on
//! its own, for tests and calibration tools); this file holds the settings and the driver.

use crate::fpn;
use crate::gradient::{GradSums, PREFILTER, filter_separable, filter_separable_into};
use crate::image::Image;
use crate::interp::{Spline, sample_lines};
use crate::roi::RoiLayout;
use coarse::{Level, build_frame_levels, build_levels, coarse_refine, coarse_search};
use rayon::prelude::*;
use std::sync::Arc;
use template::{
    Template, calibrate_bias, make_template, reference_gradients, residual_weights,
    spline_gradients,
};

pub use crate::pairs::PairsEstimate;
pub use shared::config::Mode;
pub use shared::wire::Status;
pub use track::track_translation;

mod coarse;
mod consensus;
mod fine;
mod fit;
pub mod layers;
mod periods;
pub mod photometric;
#[cfg(test)]
mod scene;
mod template;
mod texture;
mod track;

/// A same-phase warm start ([`FrameEstimator::set_phase_warm_start`]) is confirmed when the
/// fine stage's first sweep moves no ROI by more than this, px: well inside the gradient
/// method's capture range, and far below a period of the structures it could confuse.
pub const DIRECT_CONFIRM_PX: f64 = 0.5;

/// How far a slip the smooth-path check ([`crate::cycle::Trajectory`]) looks for, px: the
/// reach of its lattice of periods ([`period_lattice`]). The coarse stage was seen to land
/// 4 hole pitches along the rows and 3 across off (32 px; 6.5 px pitch at 1 um/px).
pub const PATH_REACH_PX: f64 = 128.0;

/// The reason of a frame that the period check leaves `ambiguous`.
pub const AMBIGUOUS_PERIODS: &str = "periodic structure: a pose shifted by whole periods fits the \
                                     frame about as well (within 5 sigma); the estimate may be \
                                     off by a whole period";

/// A residual whose neighbours correlate more than this along the rows has structure in
/// it: the warm start's answer is compared with the exhaustive search's (see
/// [`periods::whiteness`]: measured at most 0.18 at the right pose, at least 0.48 on the
/// wrong part of a repeating structure).
pub const STRUCTURED_RHO: f64 = 0.35;

/// The correlation of neighbouring residuals that noise alone gives (the resampling's
/// interpolation correlates the frame's noise; measured at most 0.18 at the right pose).
pub const NOISE_RHO: f64 = 0.2;

/// A residual whose structure (its neighbour covariance beyond [`NOISE_RHO`]) exceeds what
/// a misalignment by this many px would leave, at a pose the search did not confirm, makes
/// the frame `untrusted`. Measured as that misalignment: at most 0.05 px at the right pose
/// (noise-free renders, the in-focus substrate not yet separated; 0 with noise), 0.135-0.143
/// px on the wrong part of a repeating structure. The search's own answer, with no warm
/// start's to compare it with, is held to the same.
pub const MISMATCH_PX: f64 = 0.09;

/// The search's answer replaces the warm start's when its residual variance is below this
/// fraction of the other's.
pub const SEARCH_BETTER: f64 = 0.8;

/// Rows beyond the ROIs' rectangles at a same-phase start's pose that the frame's spline is
/// fitted over (the spline's 4x4 taps reach 2 px, the confirmed sweep moves a ROI by at most
/// [`DIRECT_CONFIRM_PX`]; a ROI that leaves them anyway has the frame fitted again in full).
const NEAR_ROWS: f64 = 8.0;

/// Of the frames started from a confirmed same-phase pose, every RECHECK_EVERY-th goes
/// through the period check (see `estimate_prepared`). The gap alternates between
/// RECHECK_EVERY and RECHECK_EVERY + 1, two checks in every 17 frames, and 17 is prime to
/// every phase count (and to the 8 phases one of two workers taking alternate frames
/// sees), so that every phase is rechecked in turn. A fixed gap of 8
/// with 16 phases on two workers rechecked the same phase of every cycle and never the
/// other 15.
pub const RECHECK_EVERY: usize = 8;

/// Settings of the estimator (defaults chosen by measurement; see the tests).
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    pub mode: Mode,
    pub flat_field: bool,
    pub max_angle_deg: f64,
    pub tol_px: f64,
    pub max_iterations: usize,
    /// Point whose translation is reported; None = image centre ((W-1)/2, (H-1)/2).
    pub reference_point: Option<[f64; 2]>,
    /// A ROI whose rigid-fit residual exceeds this many times the median is an outlier.
    pub outlier_k: f64,
    /// ... and exceeds this many pixels.
    pub outlier_floor_px: f64,
    /// A fit whose rms residual exceeds this is not trusted.
    pub rms_limit_px: f64,
    /// Smooth reference and frames with the 5-tap prefilter (both axes) before everything
    /// else: removes the near-Nyquist content that the B-spline cannot interpolate without
    /// a shift-dependent error.
    pub presmooth: bool,
    /// Exposures averaged into the background image (pages of a TIFF stack). With fewer
    /// than 4 the flat-field gain is smoothed, since one exposure's shot noise would
    /// otherwise be imprinted on every frame; with more the per-pixel gain is kept.
    pub background_exposures: usize,
    /// Check every estimate against the reference's periods (etch-hole grid, comb): a pose
    /// one period off must fit clearly worse, or the frame is `ambiguous` (iterative mode).
    pub check_periods: bool,
    /// Largest period looked for, px. Two structures of different pitch repeat together
    /// only at a common multiple: the generator's etch holes (6 um) and comb (8 um) every 24
    /// um, 53 px. With 24 px, on the wide plate without a mask (the automatic mask takes in
    /// the comb) no period along the rows was found at all, and frames came back `ok` one or
    /// two common periods (53 and 106 px) off (800x600, seeds 42-44).
    pub period_radius_px: usize,
    /// With fewer than 4 background exposures: the share of the background's pixel-to-pixel
    /// pattern that is pixel gain ([`fpn::gain_share`]), from [`fpn::GAIN_SHARE_MIN`] kept
    /// in the flat field with that weight. None: the plan measures it when it needs it.
    pub pixel_gain_share: Option<f64>,
}

impl Settings {
    /// The automatic flat-field choice for a background averaged over `exposures` mirror
    /// exposures: on from 4 exposures, off below (one exposure's shot noise would become a
    /// static pattern on every frame). Measured: `flat_field_default_is_chosen_by_measurement`.
    pub fn flat_field_default(exposures: usize) -> bool {
        exposures >= 4
    }

    /// [`Settings::flat_field_default`], and on for a single exposure whose pixel-to-pixel
    /// pattern is mostly pixel gain (`share` of it, [`fpn::gain_share`], at least
    /// [`fpn::GAIN_SHARE_MIN`]).
    pub fn flat_field_default_for(exposures: usize, share: Option<f64>) -> bool {
        Self::flat_field_default(exposures) || share.is_some_and(|s| s >= fpn::GAIN_SHARE_MIN)
    }
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            mode: Mode::Iterative,
            flat_field: false,
            max_angle_deg: 6.0,
            tol_px: 1e-4,
            max_iterations: 40,
            reference_point: None,
            outlier_k: 5.0,
            outlier_floor_px: 0.03,
            rms_limit_px: 0.3,
            presmooth: false,
            background_exposures: 1,
            check_periods: true,
            period_radius_px: 64,
            pixel_gain_share: None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("{what} is {got_w}x{got_h}, frames are {want_w}x{want_h}")]
    Size {
        what: &'static str,
        got_w: usize,
        got_h: usize,
        want_w: usize,
        want_h: usize,
    },
    #[error(
        "ROI {0} has no texture in some direction (singular gradient matrix); choose other ROIs"
    )]
    Flat(usize),
    #[error("fewer than 3 ROIs")]
    TooFewRois,
}

/// A rigid pose: p -> R(angle)(p - o) + o + t.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose {
    pub angle: f64,
    pub t: [f64; 2],
}

impl Pose {
    /// Where point `p` goes: R(angle)(p - o) + o + t.
    #[inline]
    pub fn apply(&self, o: [f64; 2], p: [f64; 2]) -> [f64; 2] {
        let r = crate::rigid::rotate(self.angle, [p[0] - o[0], p[1] - o[1]]);
        [r[0] + o[0] + self.t[0], r[1] + o[1] + self.t[1]]
    }

    /// The point that goes to `x` (the inverse of [`Pose::apply`]).
    #[inline]
    pub fn unapply(&self, o: [f64; 2], x: [f64; 2]) -> [f64; 2] {
        self.unapplier(o).at(x)
    }

    /// [`Pose::unapply`] about `o` with the sine and cosine taken once, for many points.
    pub fn unapplier(&self, o: [f64; 2]) -> Unapply {
        let (s, c) = self.angle.sin_cos();
        Unapply { s, c, o, t: self.t }
    }

    /// How far the pose moves a point of the `w` x `h` frame at most, px: the largest move
    /// of one of its corners (the motion is affine, its length convex).
    pub fn reach(&self, o: [f64; 2], w: usize, h: usize) -> f64 {
        let (w, h) = (w as f64, h as f64);
        [[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]]
            .iter()
            .map(|&c| {
                let d = self.apply(o, c);
                (d[0] - c[0]).hypot(d[1] - c[1])
            })
            .fold(0.0, f64::max)
    }
}

/// [`Pose::unapply`] ready for many points ([`Pose::unapplier`]).
#[derive(Debug, Clone, Copy)]
pub struct Unapply {
    s: f64,
    c: f64,
    o: [f64; 2],
    t: [f64; 2],
}

impl Unapply {
    /// The point that goes to `x`.
    #[inline]
    pub fn at(&self, x: [f64; 2]) -> [f64; 2] {
        let v = [x[0] - self.o[0] - self.t[0], x[1] - self.o[1] - self.t[1]];
        [
            self.c * v[0] - self.s * v[1] + self.o[0],
            self.s * v[0] + self.c * v[1] + self.o[1],
        ]
    }
}

/// The estimate of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameEstimate {
    pub status: Status,
    /// Why the status is not ok ("" when ok).
    pub reason: &'static str,
    pub angle_deg: f64,
    pub angle_se_deg: f64,
    pub tx_px: f64,
    pub ty_px: f64,
    pub t_se_px: f64,
    pub rms_px: f64,
    pub lsq_deg: f64,
    pub wlsq_deg: f64,
    pub pairs: Option<PairsEstimate>,
    pub pairs_weighted: Option<PairsEstimate>,
    pub rois_used: usize,
    pub rois_rejected: usize,
    pub iterations: usize,
    /// Starts tried (1 = the warm start sufficed).
    pub attempts: usize,
    /// How far (in noise standard deviations) the nearest other period fits worse than the
    /// estimate; infinite when the reference has no period or the check is off.
    pub period_z: f64,
}

impl FrameEstimate {
    /// The estimate's rigid pose (angle in radians, translation of the reference point).
    fn pose(&self) -> Pose {
        Pose {
            angle: self.angle_deg.to_radians(),
            t: [self.tx_px, self.ty_px],
        }
    }

    fn failed(status: Status, reason: &'static str) -> Self {
        Self {
            status,
            reason,
            angle_deg: f64::NAN,
            angle_se_deg: f64::NAN,
            tx_px: f64::NAN,
            ty_px: f64::NAN,
            t_se_px: f64::NAN,
            rms_px: f64::NAN,
            lsq_deg: f64::NAN,
            wlsq_deg: f64::NAN,
            pairs: None,
            pairs_weighted: None,
            rois_used: 0,
            rois_rejected: 0,
            iterations: 0,
            attempts: 0,
            period_z: f64::INFINITY,
        }
    }
}

/// Time spent in each stage of the last frame, microseconds (a stage that did not run: 0).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    /// Checks (blank, saturated, bit depth).
    pub prepare_us: f64,
    /// Spline coefficients (iterative; the conversion to f32 with the flat-field gain fused
    /// into its first pass) or the conversion and the 5-tap prefilter (thesis).
    pub prefilter_us: f64,
    /// The frame's coarse pyramid (and the f32 frame it is built from).
    pub pyramid_us: f64,
    /// Coarse Gauss-Newton from the warm start, and the exhaustive search when it fails.
    pub coarse_us: f64,
    /// Fine sweeps, including the rigid fits after them.
    pub fine_us: f64,
    /// The period check.
    pub periods_us: f64,
    /// Gauss-Newton steps of single ROIs in the fine sweeps (a count, not a time).
    pub roi_steps: usize,
}

impl StageTimes {
    /// Adds `o`'s times and counts to these.
    pub fn add(&mut self, o: &StageTimes) {
        self.prepare_us += o.prepare_us;
        self.prefilter_us += o.prefilter_us;
        self.pyramid_us += o.pyramid_us;
        self.coarse_us += o.coarse_us;
        self.fine_us += o.fine_us;
        self.periods_us += o.periods_us;
        self.roi_steps += o.roi_steps;
    }

    /// The stages' times added up, microseconds.
    pub fn total_us(&self) -> f64 {
        self.prepare_us
            + self.prefilter_us
            + self.pyramid_us
            + self.coarse_us
            + self.fine_us
            + self.periods_us
    }
}

/// What [`FrameEstimator::learn_static`] fitted the layers to.
#[derive(Debug, Clone)]
pub struct StaticReport {
    /// Frames measured `ok` and used.
    pub frames: usize,
    /// The largest displacement of a frame corner among them, px.
    pub reach_px: f64,
    /// The texture variance along the plate's path of the class that shows the static
    /// layer and of the plate's own class, and of the static class on the sensor (DN^2).
    pub change: [f64; 3],
    /// Whether the brighter of the reference's two classes shows the static layer.
    pub bright_static: bool,
    /// The angle's relative uncertainty left where the static layer was filled (None when
    /// it cannot be told: too little of it observed).
    pub scale: Option<layers::ScaleUncertainty>,
    /// The mean levels of the plate and of the static layer, DN ([`layers::Layers::levels`]).
    pub levels: [f64; 2],
    /// The observed static layer's texture, DN rms (None with too little of it observed).
    pub texture_dn: Option<f64>,
    /// Learning frames whose pose lay a whole period off the curve of the pivot the
    /// learning frames turn about, and were taken back onto it before the layers were
    /// fitted ([`crate::pivot`]).
    pub taken_back: usize,
}

impl StaticReport {
    /// Whether the plate and the static layer differ by less than
    /// [`layers::WEAK_CONTRAST`] times the static layer's texture: the separation is poorly
    /// conditioned (the contrast and the texture, DN, when so).
    pub fn weak_contrast(&self) -> Option<(f64, f64)> {
        let contrast = (self.levels[0] - self.levels[1]).abs();
        self.texture_dn
            .filter(|t| contrast < layers::WEAK_CONTRAST * t)
            .map(|t| (contrast, t))
    }
}

/// About as many pixels as [`FrameEstimator::brightness`] samples (rows of every kept ROI,
/// every so many pixels along them): its ratio is then known to about 1.2e-3 on the
/// generator's recordings. Measured per frame (2026-12-21, p50): 20 us at 320x240 (16 ROIs),
/// 85 us at 1534x1024 (105 ROIs).
const PHOTO_SAMPLES: usize = 1024;

/// The lattice of `periods` (content shifts, px, reference axes: the candidate periods of
/// [`FrameEstimator::periods`]): every combination of its two shortest independent periods
/// within `reach` px, nearest first (at most 1,024; see the period check's own lattice).
pub fn period_lattice(periods: &[[f64; 2]], reach: f64) -> Vec<[f64; 2]> {
    let mut out = Vec::new();
    periods::lattice(periods, reach, &mut out);
    out
}

/// A frame's angle SE (degrees) without the static layer's scale term of
/// [`FrameEstimator::scale_se`]: the part that is independent from frame to frame, which a
/// cycle pools (the scale term is common to the cycle's frames and enters its p-p SE whole).
pub fn without_scale_se(angle_se_deg: f64, angle_deg: f64, scale_se: f64) -> f64 {
    let s = scale_se * angle_deg;
    (angle_se_deg * angle_se_deg - s * s).max(0.0).sqrt()
}

/// The estimator plan. Build once per run; call [`FrameEstimator::estimate`] per frame.
#[derive(Clone)]
pub struct FrameEstimator {
    width: usize,
    height: usize,
    settings: Settings,
    layout: RoiLayout,
    /// Shared with the twin (see `process`): built once, changed only by
    /// [`FrameEstimator::install_layers`] (copy on write).
    templates: Arc<Vec<Template>>,
    centres: Vec<[f64; 2]>,
    /// sigma_f^2 per ROI (1 without background).
    sigma_f2: Vec<f64>,
    weights: Vec<f64>,
    gain: Option<Vec<f32>>,
    /// The reference as measured against (flat-fielded).
    refimg: Image,
    /// The static layer's spline once separated ([`FrameEstimator::learn_static`]).
    statics: Option<Arc<Spline>>,
    /// The poses of the frames [`FrameEstimator::separate_static`] measured last (None where
    /// not `ok`).
    learned: Vec<Option<Pose>>,
    /// The stage times of those frames, summed.
    learned_times: StageTimes,
    o: [f64; 2],
    levels: Vec<Level>,
    /// Candidate periods of the reference (content shifts, px, reference axes).
    periods: Vec<[f64; 2]>,
    /// The longest shift a recheck of a confirmed start scores ([`periods::recheck_reach`]).
    recheck_reach: f64,
    times: StageTimes,
    // per-frame scratch (allocated once)
    frame: Image,
    framep: Image,
    ftmp: Vec<f32>,
    spline: Spline,
    t: Vec<[f64; 2]>,
    sums: Vec<GradSums>,
    valid: Vec<bool>,
    /// Fine stage: ROI converged at its last update, and the angle it was resampled at.
    done: Vec<bool>,
    done_angle: Vec<f64>,
    /// Fine stage: the size of each ROI's last update, px (infinite before its first).
    last_step: Vec<f64>,
    /// Fine stage, kept from frame to frame: each ROI's contraction rate (the ratio of its
    /// second update to its first, as last measured; infinite: none), for the error left
    /// after a frame's first update; and the same for the global angle's updates.
    rate: Vec<f64>,
    angle_rate: f64,
    /// Fine stages run (iterative mode), for when the rates are measured again.
    fine_runs: usize,
    /// This frame rechecks the periods from a confirmed start: the rates' measurement, due
    /// or not, waits for the next fine stage (each doubles a frame's cost; not both in one).
    defer_rates: bool,
    keep: Vec<bool>,
    /// Per ROI: the change of the frame's angle, degrees, when that ROI is left out of the
    /// rigid fit (0 for ROIs not used).
    leave_out: Vec<f64>,
    scratch: Vec<f64>,
    /// Per-ROI weights of the thesis subset fits.
    wbuf: Vec<f64>,
    prev: Pose,
    /// The frame's brightness correction (the factor its values are multiplied by in the
    /// conversion, [`photometric`]), None when it needs none.
    photo: Option<f32>,
    /// `prev` is the pose of the same phase of an earlier cycle (set for the next frame
    /// only): the fine stage starts from it directly, and the coarse stage runs only when
    /// its first sweep does not confirm it.
    direct: bool,
    /// A pose placed from outside the image ([`FrameEstimator::estimate_at`]), for the
    /// frame being measured.
    placed: Option<Pose>,
    /// Confirmed same-phase starts since the last period check, and that check's z.
    unchecked: usize,
    /// The checks so far, whose parity picks the next gap ([`RECHECK_EVERY`]).
    checks: usize,
    /// Confirmed starts still to be rechecked whatever the gap: the frames the static layer
    /// was learnt from, whose poses passed a period check made without it (see
    /// [`FrameEstimator::learn_static`]).
    must_recheck: usize,
    /// The angle's relative standard error from the static layer's filled pixels
    /// ([`layers::scale_uncertainty`]), 0 without a learnt layer.
    scale_se: f64,
    /// The learning frames' texture change inside the ROIs on the sensor and along the
    /// plate's path ([`layers::motion_share`]); None before any learning.
    motion_share: Option<[f64; 2]>,
    last_z: f64,
    /// The period check's shifts and their fits (scratch), and the largest move of a
    /// frame from its start in this run, px.
    shifts: Vec<[f64; 2]>,
    /// The frame's own start (the warm start before it) and the largest move before it.
    start: Pose,
    max_move_start: f64,
    close: Vec<[f64; 2]>,
    z: Vec<f64>,
    roi_fits: Vec<Option<periods::RoiFit>>,
    /// The ROIs of [`crate::rigid::consensus`] (scratch of one per ROI).
    members: Vec<bool>,
    max_move: f64,
    /// The mean squared gradient of the reference's spline over the ROI pixels (DN^2/px^2):
    /// a residual of `grad_energy * d^2` per pixel is what a misalignment by d px leaves.
    grad_energy: f64,
}

impl FrameEstimator {
    /// Builds the plan from the reference frame (raw, as read), the ROIs, and optionally the
    /// background (mirror) image and the mask of the moving part.
    pub fn new(
        reference: &Image,
        layout: RoiLayout,
        background: Option<&Image>,
        mask: Option<&Image>,
        settings: Settings,
    ) -> Result<Self, PlanError> {
        let (w, h) = (reference.width, reference.height);
        let check = |what, img: &Image| {
            if img.width != w || img.height != h {
                Err(PlanError::Size {
                    what,
                    got_w: img.width,
                    got_h: img.height,
                    want_w: w,
                    want_h: h,
                })
            } else {
                Ok(())
            }
        };
        check(
            "the ROI layout's frame",
            &Image::zeros(layout.width, layout.height),
        )?;
        if let Some(b) = background {
            check("the background image", b)?;
        }
        if let Some(m) = mask {
            check("the mask image", m)?;
        }
        if layout.rois.len() < 3 {
            return Err(PlanError::TooFewRois);
        }
        let gain = match (background, settings.flat_field) {
            (Some(b), true) => {
                // one exposure: its smoothed gain, with the pattern's gain share put back
                let keep = (settings.background_exposures < 4).then(|| {
                    settings
                        .pixel_gain_share
                        .or_else(|| fpn::gain_share(b, reference))
                        .filter(|s| *s >= fpn::GAIN_SHARE_MIN)
                        .map_or(0.0, |s| s.min(1.0) as f32)
                });
                Some(fpn::flat_field_gain(b, keep))
            }
            _ => None,
        };
        let sigma_f2 = match background {
            Some(b) => fpn::roi_variances(b, &layout, 1e-8),
            None => vec![1.0; layout.rois.len()],
        };
        let weights: Vec<f64> = {
            let mean = sigma_f2.iter().sum::<f64>() / sigma_f2.len() as f64;
            sigma_f2.iter().map(|s| mean / s).collect()
        };
        let mut refimg = reference.clone();
        if let Some(g) = &gain {
            for (v, g) in refimg.data.iter_mut().zip(g) {
                *v *= g;
            }
        }
        if settings.presmooth {
            smooth(&mut refimg, &mut vec![0.0; w * h], &mut vec![0.0; w * h]);
        }
        // independent full-frame passes, side by side
        let ((ref_spline, (sx, sy)), ((gx, gy), pp)) = rayon::join(
            || {
                let s = Spline::from_image(&refimg);
                let g = spline_gradients(&s);
                (s, g)
            },
            || {
                rayon::join(
                    || match settings.mode {
                        Mode::Iterative => residual_weights(&refimg),
                        Mode::Thesis => reference_gradients(&refimg),
                    },
                    || filter_separable(&refimg.data, w, h, &PREFILTER, &PREFILTER),
                )
            },
        );
        // the ROIs' templates in parallel; the first flat one (in ROI order) is the error
        let templates = layout
            .rois
            .par_iter()
            .enumerate()
            .map(|(i, r)| {
                let mut t = make_template(&refimg, [&gx, &gy], [&sx, &sy], &pp, r);
                if t.a.solve().is_none() {
                    return Err(PlanError::Flat(i));
                }
                // (the thesis mode's one-step compensation; the iterative mode converges)
                if settings.mode == Mode::Thesis {
                    t.bias = calibrate_bias(&t, &ref_spline);
                }
                Ok(t)
            })
            .collect::<Vec<_>>()
            .into_iter()
            .collect::<Result<Vec<_>, _>>()?;
        let grad_energy = {
            let (mut e, mut n) = (0.0f64, 0usize);
            for t in &templates {
                for p in &t.px {
                    let k = p[1] as usize * w + p[0] as usize;
                    e += (sx[k] as f64).powi(2) + (sy[k] as f64).powi(2);
                    n += 1;
                }
            }
            e / n.max(1) as f64
        };
        let o = settings
            .reference_point
            .unwrap_or([(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0]);
        let (levels, periods) = rayon::join(
            || build_levels(&refimg, &layout, mask),
            || {
                if settings.check_periods && settings.mode == Mode::Iterative {
                    periods::find_periods(&refimg, &templates, settings.period_radius_px)
                } else {
                    Vec::new()
                }
            },
        );
        let n = layout.rois.len();
        let recheck_reach = periods::recheck_reach(&periods);
        Ok(Self {
            width: w,
            height: h,
            centres: layout.centres(),
            layout,
            templates: Arc::new(templates),
            sigma_f2,
            weights,
            gain,
            refimg,
            statics: None,
            learned: Vec::new(),
            learned_times: StageTimes::default(),
            o,
            levels,
            periods,
            recheck_reach,
            times: StageTimes::default(),
            frame: Image::zeros(w, h),
            framep: Image::zeros(w, h),
            ftmp: vec![0.0; w * h],
            spline: Spline::new(w, h),
            t: vec![[0.0; 2]; n],
            sums: vec![GradSums::default(); n],
            valid: vec![false; n],
            done: vec![false; n],
            done_angle: vec![0.0; n],
            last_step: vec![f64::INFINITY; n],
            rate: vec![f64::INFINITY; n],
            angle_rate: f64::INFINITY,
            fine_runs: 0,
            defer_rates: false,
            keep: Vec::with_capacity(n),
            leave_out: vec![0.0; n],
            scratch: Vec::with_capacity(n),
            wbuf: Vec::with_capacity(n),
            prev: Pose::default(),
            photo: None,
            direct: false,
            placed: None,
            unchecked: 0,
            must_recheck: 0,
            motion_share: None,
            checks: 0,
            scale_se: 0.0,
            last_z: f64::INFINITY,
            shifts: Vec::with_capacity(periods::MAX_HYPOTHESES),
            start: Pose::default(),
            max_move_start: 0.0,
            close: Vec::with_capacity(periods::MAX_HYPOTHESES),
            z: vec![0.0; periods::MAX_HYPOTHESES],
            roi_fits: vec![None; n],
            members: vec![false; n],
            max_move: 0.0,
            grad_energy,
            settings,
        })
    }

    pub fn layout(&self) -> &RoiLayout {
        &self.layout
    }
    pub fn settings(&self) -> &Settings {
        &self.settings
    }
    /// The angle's relative standard error left by the static layer where no hole interior
    /// showed it ([`layers::scale_uncertainty`]); 0 without a learnt layer. It is part of
    /// every frame's `angle_se_deg` (`hypot(se, scale_se * angle)`) and of a cycle's p-p SE.
    pub fn scale_se(&self) -> f64 {
        self.scale_se
    }

    /// ROI centres (x, y).
    pub fn centres(&self) -> &[[f64; 2]] {
        &self.centres
    }
    /// sigma_f^2 per ROI from the background (all 1 without one).
    pub fn sigma_f2(&self) -> &[f64] {
        &self.sigma_f2
    }
    /// Relative WLSQ weights (mean sigma_f^2 / sigma_f^2).
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }
    /// The reference point whose translation is reported.
    pub fn reference_point(&self) -> [f64; 2] {
        self.o
    }
    /// Translation of each ROI centre in the last frame, px.
    pub fn roi_translations(&self) -> &[[f64; 2]] {
        &self.t
    }
    /// Whether each ROI was measurable in the last frame.
    pub fn roi_valid(&self) -> &[bool] {
        &self.valid
    }
    /// Whether each ROI was used by the last rigid fit (not an outlier).
    /// Per ROI: how much the last frame's angle (degrees) moves when that ROI is left out of
    /// its rigid fit, 0 for the ROIs it did not use: the delete-one jackknife replicates
    /// behind the cycles' standard errors ([`crate::cycle`]).
    pub fn leave_one_out_deg(&self) -> &[f64] {
        &self.leave_out
    }

    pub fn roi_used(&self) -> &[bool] {
        &self.keep
    }
    /// Gradient sums of each ROI in the last frame, re-linearised so that `solve()` gives
    /// the ROI's total translation: these add over frames into running sums.
    pub fn roi_sums(&self) -> &[GradSums] {
        &self.sums
    }
    /// Time per stage of the last frame (for benchmarks and the per-stage report).
    pub fn stage_times(&self) -> StageTimes {
        self.times
    }
    /// The reference's candidate periods (content shifts, px), empty when it has none.
    pub fn periods(&self) -> &[[f64; 2]] {
        &self.periods
    }
    /// Forget the warm start (the next frame starts from the identity).
    pub fn reset_warm_start(&mut self) {
        self.prev = Pose::default();
        self.direct = false;
    }
    /// Start the next frame from the pose of the same strobe phase in an earlier cycle
    /// (angle in degrees, translation of the reference point in px). Such a pose differs
    /// from the frame's only by drift, so the fine stage starts from it directly; when its
    /// first sweep moves a ROI by more than [`DIRECT_CONFIRM_PX`], the frame goes through the
    /// coarse stage as usual (from this pose). Iterative mode; for the next frame only.
    pub fn set_phase_warm_start(&mut self, angle_deg: f64, t: [f64; 2]) {
        self.set_warm_start(angle_deg, t);
        self.direct = self.settings.mode == Mode::Iterative;
    }
    /// Start the next frame from this pose (angle in degrees, translation of the reference
    /// point in px), e.g. to keep a suspect estimate out of the warm start.
    pub fn set_warm_start(&mut self, angle_deg: f64, t: [f64; 2]) {
        self.prev = Pose {
            angle: angle_deg.to_radians(),
            t,
        };
        self.direct = false;
    }

    /// Separates the static layer (the substrate through the holes) from the moving plate
    /// with the two-layer model of [`layers`], from `frames` (u16 buffers with their
    /// strides, of this plan's size; the reference may be one of them): each is measured
    /// with the model so far, then the layers are fitted to those that came out `ok`, and
    /// every later frame is measured against the plate layer alone. Iterative mode only;
    /// None (nothing changed) with fewer than 3 `ok` frames or a plate that did not move.
    pub fn learn_static(
        &mut self,
        frames: &[(&[u16], usize)],
        bit_depth: u32,
    ) -> Option<StaticReport> {
        let learnt = self
            .separate_static(frames, bit_depth)
            .map(|(fit, report)| self.install_separated(fit, report));
        // what stays still and the layer may not have taken out: its pull, as a bound
        self.scale_se = self.scale_se.hypot(self.still_pull());
        learnt
    }

    /// The relative pull towards zero motion that [`layers::still_pull`] bounds from the
    /// learning frames' [`layers::motion_share`], 0 before any learning or below
    /// [`layers::STILL_SHARE_WARN`]. Part of [`FrameEstimator::scale_se`].
    pub fn still_pull(&self) -> f64 {
        self.motion_share.map_or(0.0, layers::still_pull)
    }

    /// Installs the layers [`FrameEstimator::separate_static`] separated and completes its
    /// report (the layer's texture and scale uncertainty).
    fn install_separated(&mut self, fit: layers::Layers, mut report: StaticReport) -> StaticReport {
        let (w, h) = (self.width, self.height);
        let texture = fit.texture;
        report.texture_dn = texture.map(|t| t.rms());
        self.install_layers(&fit.plate, &fit.hole, fit.statics);
        let poses: Vec<Pose> = self.learned.iter().flatten().copied().collect();
        report.scale = texture.and_then(|t| {
            let f = layers::scale_functional(
                &self.templates,
                &self.centres,
                &self.weights,
                self.o,
                &poses,
                &fit.observed,
                layers::texture_reach(t.sigma()),
                (w, h),
            )?;
            let long = fit.still.as_ref().and_then(|still| {
                texture::functional_variance(&f.g, f.origin, f.size, still, (w, h))
            });
            Some(layers::scale_uncertainty(&f, t, long.map(f64::sqrt)))
        });
        self.scale_se = report.scale.map_or(0.0, |u| u.scale_se);
        // The learning frames' poses passed a period check made without the static layer,
        // which pulls every pose towards the reference's: where the plate's own
        // non-periodic content is weak, a pose one period nearer zero motion fitted better
        // (a plate with a third of the grain and the pivot 2.5 frame widths out, 13.3 px of
        // motion: 4 of 16 frames one hole pitch off, and every cycle after them). Each is
        // checked again, with the layer, when it is measured again from that pose.
        self.must_recheck = poses.len();
        report
    }

    /// How much the learning frames' texture inside the ROIs changes along the plate's path
    /// against on the sensor ([`layers::motion_share`]), where that share exceeds
    /// [`layers::STILL_SHARE_WARN`]: a good part of what the ROIs see stays still.
    pub fn still_share(&self) -> Option<f64> {
        self.motion_share
            .map(|[moving, still]| still / moving.max(1e-12))
            .filter(|r| *r > layers::STILL_SHARE_WARN)
    }

    /// Splits the rechecks still due after [`FrameEstimator::learn_static`] between this
    /// copy and `other`, a clone of it that measures every second frame.
    pub fn share_rechecks(&mut self, other: &mut FrameEstimator) {
        let n = self.must_recheck;
        (self.must_recheck, other.must_recheck) = (n.div_ceil(2), n / 2);
    }

    /// The first half of [`FrameEstimator::learn_static`]: measures `frames` with the model
    /// so far and separates the layers, without installing them.
    pub fn separate_static(
        &mut self,
        frames: &[(&[u16], usize)],
        bit_depth: u32,
    ) -> Option<(layers::Layers, StaticReport)> {
        if self.settings.mode != Mode::Iterative {
            return None;
        }
        // the frames' pixels, for the still texture (`frames` names their splines below)
        let raw = frames;
        let mut measured = Vec::with_capacity(frames.len());
        let mut reach = 0.0f64;
        let (w, h) = (self.width, self.height);
        self.learned.clear();
        self.learned_times = StageTimes::default();
        // every frame through the coarse stage and a full spline (its copy is kept)
        self.reset_warm_start();
        for &(px, stride) in frames {
            let e = self.estimate(px, stride, bit_depth);
            self.learned_times.add(&self.times);
            if e.status != Status::Ok {
                self.learned.push(None);
                continue;
            }
            let pose = e.pose();
            self.learned.push(Some(pose));
            reach = reach.max(pose.reach(self.o, w, h));
            measured.push((self.spline.detached(), pose));
        }
        self.reset_warm_start();
        if measured.len() < 3 || reach < 0.1 {
            return None;
        }
        let taken_back = self.onto_pivot(&mut measured);
        let mut region = vec![false; w * h];
        for tp in self.templates.iter() {
            for p in &tp.px {
                region[p[1] as usize * w + p[0] as usize] = true;
            }
        }
        let frames: Vec<(&Spline, Pose)> = measured.iter().map(|(s, p)| (s, *p)).collect();
        self.motion_share = Some(layers::motion_share(&region, w, &frames, self.o));
        let mut fit = layers::separate(&self.refimg, &region, &frames, self.o)?;
        fit.still = fit.texture.and_then(|t| {
            texture::still_pixels(
                raw,
                self.gain.as_deref(),
                &self.refimg.data,
                (w, h),
                fit.levels[1],
                t.rms(),
            )
        });
        let report = StaticReport {
            frames: measured.len(),
            reach_px: reach,
            change: fit.change,
            bright_static: fit.bright_static,
            scale: None,
            levels: fit.levels,
            texture_dn: None,
            taken_back,
        };
        Some((fit, report))
    }

    /// Periodic structure: the learning frames' poses that lie a whole period off the curve
    /// of the pivot they turn about ([`crate::pivot::consensus`]) are taken back onto it,
    /// here and in [`FrameEstimator::learned_poses`], so that the layers are fitted at the
    /// poses the plate had: a static layer fitted at poses a period off makes the right
    /// pose fit worse than the slipped one when the frames are measured again. The angle
    /// stays (a shift by a period moves every ROI alike). Returns how many were taken back.
    fn onto_pivot(&mut self, measured: &mut [(Spline, Pose)]) -> usize {
        if self.periods.is_empty() {
            return 0;
        }
        let lattice = period_lattice(&self.periods, PATH_REACH_PX);
        let points: Vec<(f64, [f64; 2])> = measured.iter().map(|(_, p)| (p.angle, p.t)).collect();
        let Some(pivot) = crate::pivot::consensus(&points, &lattice) else {
            return 0;
        };
        let mut taken_back = 0;
        let learned = self.learned.iter_mut().flatten();
        for ((_, pose), learnt) in measured.iter_mut().zip(learned) {
            if let Some(s) = crate::pivot::shift_off(&pivot, pose.angle, pose.t, &lattice)
                && s != [0.0; 2]
            {
                pose.t = [pose.t[0] - s[0], pose.t[1] - s[1]];
                *learnt = *pose;
                taken_back += 1;
            }
        }
        taken_back
    }

    /// The poses at which the last [`FrameEstimator::learn_static`] (or
    /// [`FrameEstimator::separate_static`]) measured its frames, in their order, None where
    /// not `ok`: same-phase warm starts for measuring those frames again with the layers
    /// (they passed the period check, so a start confirmed from them needs no coarse stage).
    pub fn learned_poses(&self) -> &[Option<Pose>] {
        &self.learned
    }

    /// The stage times of the frames the last [`FrameEstimator::separate_static`] measured,
    /// summed over them (start-up's share of each stage).
    pub fn learned_times(&self) -> StageTimes {
        self.learned_times
    }

    /// Measures every later frame with the two-layer model of [`layers`]: `plate` (the
    /// plate's own appearance) and `hole` (its transmission of the static layer) on the
    /// reference's pixel grid, `statics` (the static layer) on the sensor's, all
    /// full-frame and in the reference's (flat-fielded) units.
    pub fn install_layers(&mut self, plate: &[f32], hole: &[f32], statics: Vec<f32>) {
        let (w, h) = (self.width, self.height);
        assert!(plate.len() == w * h && hole.len() == w * h && statics.len() == w * h);
        self.scale_se = 0.0;
        for tp in Arc::make_mut(&mut self.templates).iter_mut() {
            tp.refv.clear();
            tp.hole.clear();
            for p in &tp.px {
                let k = p[1] as usize * w + p[0] as usize;
                tp.refv.push(plate[k]);
                tp.hole.push(hole[k]);
            }
            tp.hole_rows = tp
                .hole
                .chunks_exact(tp.cols)
                .map(|r| r.iter().any(|v| v.abs() > 1e-3))
                .collect();
        }
        // only sampled: the coefficients alone, without the fit's scratch planes
        self.statics = Some(Arc::new(
            Spline::from_image(&Image {
                width: w,
                height: h,
                data: statics,
            })
            .detached(),
        ));
    }

    /// Measures one frame (`stride` pixels per row, values below 2^bit_depth).
    pub fn estimate(&mut self, px: &[u16], stride: usize, bit_depth: u32) -> FrameEstimate {
        self.times = StageTimes::default();
        let t0 = std::time::Instant::now();
        if px.len() < stride * (self.height - 1) + self.width || stride < self.width {
            return FrameEstimate::failed(Status::Invalid, "frame buffer smaller than the frame");
        }
        if let Some(why) = unusable(px, stride, self.width, self.height, bit_depth) {
            return FrameEstimate::failed(Status::Invalid, why);
        }
        self.times.prepare_us = micros(t0);
        self.estimate_prepared(Some((px, stride)))
    }

    /// Measures one frame from a pose placed from outside its image (angle in degrees,
    /// translation of the reference point in px): the fine stage from that pose, without the
    /// coarse stage or the period check. For a pose that the run's other frames place a
    /// whole period from the one the period check chose (the pivot they turn about,
    /// [`crate::pivot`]); the caller checks that it converged there.
    pub fn estimate_at(
        &mut self,
        px: &[u16],
        stride: usize,
        bit_depth: u32,
        angle_deg: f64,
        t: [f64; 2],
    ) -> FrameEstimate {
        self.set_warm_start(angle_deg, t);
        self.placed = Some(self.prev);
        let e = self.estimate(px, stride, bit_depth);
        self.placed = None;
        e
    }

    /// The frame's brightness against the model's at `pose` ([`photometric`]): the frame's
    /// spline (as converted, with the correction so far) at every `k`-th pixel of evenly
    /// spaced rows of each ROI the rigid fit kept, so that about [`PHOTO_SAMPLES`] pixels are
    /// sampled, against the plate and the static layer there. Along rows, because points
    /// spread over the frame cost a cache miss each (a test of every pixel for a grid of
    /// every 8th pixel of every 8th row took 1.1 ms of a 1534x1024 frame); every ROI, because
    /// the static layer's texture under the moving holes moves a few ROIs' mean by up to 0.6
    /// % (whole rows of 1 ROI in 7 did). None where too few samples fall inside the spline.
    pub fn brightness(&self, pose: Pose) -> Option<photometric::Brightness> {
        let mut fit = photometric::Fit::default();
        // (no collected list of them: the per-frame path allocates nothing)
        let kept = || {
            self.templates
                .iter()
                .zip(&self.keep)
                .filter_map(|(tp, k)| k.then_some(tp))
        };
        let cols = kept().next().map_or(1, |tp| tp.cols.max(1));
        let n_kept = kept().count().max(1);
        // `rows_each` rows of every kept ROI, every `stride`-th pixel along them
        let rows_each = PHOTO_SAMPLES.div_ceil(n_kept * cols).max(1);
        let stride = (n_kept * cols * rows_each).div_ceil(PHOTO_SAMPLES).max(1);
        for tp in kept() {
            let (n, rows) = (tp.cols, tp.px.len() / tp.cols.max(1));
            let m = n.div_ceil(stride);
            for r in 0..rows_each.min(rows) {
                let k0 = (2 * r + 1) * rows / (2 * rows_each.min(rows)) * n;
                let (a, b) = (tp.px[k0], tp.px[k0 + (m - 1) * stride]);
                let x0 = pose.apply(self.o, [a[0] as f64, a[1] as f64]);
                let x1 = pose.apply(self.o, [b[0] as f64, b[1] as f64]);
                if m < 2 || !(self.spline.inside(x0[0], x0[1]) && self.spline.inside(x1[0], x1[1]))
                {
                    continue;
                }
                let step = (m - 1) as f64;
                let d = [(x1[0] - x0[0]) / step, (x1[1] - x0[1]) / step];
                let at = |j: usize| k0 + j * stride;
                match (self.statics.as_deref(), tp.hole.is_empty()) {
                    (Some(st), false) => {
                        sample_lines([&self.spline, st], x0, d, m, |j, [v, sv]| {
                            let k = at(j);
                            fit.add(tp.refv[k] as f64 + tp.hole[k] as f64 * sv as f64, v as f64)
                        })
                    }
                    _ => self
                        .spline
                        .sample_line(x0, d, m, |j, v| fit.add(tp.refv[at(j)] as f64, v as f64)),
                }
            }
        }
        fit.solve()
    }

    /// The frame as f32, flat-fielded, into `self.frame` (rows in parallel).
    fn convert(&mut self, px: &[u16], stride: usize) {
        let w = self.width;
        let (gain, photo) = (self.gain.as_deref(), self.photo);
        self.frame
            .data
            .par_chunks_exact_mut(w)
            .with_min_len(32)
            .enumerate()
            .for_each(|(r, row)| convert_row(px, stride, (gain, photo), w, r, 0, row));
    }

    /// The frame's spline, from its u16 buffer when given (conversion and flat field fused
    /// into the prefilter), else from `self.frame`; over `rows` only when given.
    fn fit_spline(&mut self, raw: Option<(&[u16], usize)>, rows: Option<(usize, usize)>) {
        let w = self.width;
        match raw {
            Some((px, stride)) => {
                let (gain, photo) = (self.gain.as_deref(), self.photo);
                self.spline.fit_rows_with(
                    |y, x0, dst| convert_row(px, stride, (gain, photo), w, y, x0, dst),
                    rows,
                );
            }
            None => match rows {
                Some((lo, hi)) => self.spline.fit_rows(&self.frame, lo, hi),
                None => self.spline.fit(&self.frame),
            },
        }
    }

    /// The sensor rows the ROIs' samples take near `pose`: their rectangles mapped by it,
    /// [`NEAR_ROWS`] and `reach` px beyond; None when that is most of the frame.
    fn rows_near(&self, pose: Pose, reach: f64) -> Option<(usize, usize)> {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for tp in self.templates.iter() {
            let (a, b) = (tp.offs[0], tp.offs[tp.offs.len() - 1]);
            for q in [a, b, [a[0], b[1]], [b[0], a[1]]] {
                let p = [tp.centre[0] + q[0] as f64, tp.centre[1] + q[1] as f64];
                let y = pose.apply(self.o, p)[1];
                lo = lo.min(y);
                hi = hi.max(y);
            }
        }
        let h = self.height as f64;
        let lo = (lo - NEAR_ROWS - reach).floor().clamp(0.0, h) as usize;
        let hi = (hi + NEAR_ROWS + reach).ceil().clamp(0.0, h) as usize;
        (hi > lo && 4 * (hi - lo) < 3 * self.height).then_some((lo, hi))
    }

    /// How far `to` puts any ROI centre from where this frame's start (the warm start before
    /// it) put it, px.
    fn moved_from_start(&self, to: Pose) -> f64 {
        self.centres
            .iter()
            .map(|c| {
                let (a, b) = (self.start.apply(self.o, *c), to.apply(self.o, *c));
                (a[0] - b[0]).hypot(a[1] - b[1])
            })
            .fold(0.0, f64::max)
    }

    /// The period check of the converged ROI translations at `angle` against the shifts in
    /// `self.shifts`: over the ROIs the rigid fit kept, or with `group` over the consensus
    /// group's ([`consensus`]). A first pass on every [`periods::STRIDE`]-th row (or
    /// [`periods::SPARSE`]-th, with many shifts); before an `Ambiguous` stands, the shifts
    /// that fit about as well again on every row (4x the z of a sixteenth).
    fn period_verdict(&mut self, angle: f64, group: bool) -> periods::Verdict {
        let valid = if group { &self.members } else { &self.keep };
        let mut fr = periods::Frame {
            templates: &self.templates,
            spline: &self.spline,
            statics: self.statics.as_deref(),
            stride: if self.shifts.len() > periods::DENSE_MAX {
                periods::SPARSE
            } else {
                periods::STRIDE
            },
        };
        let (roi_fits, z) = (&mut self.roi_fits, &mut self.z);
        let verdict = periods::check(&fr, &self.shifts, angle, &self.t, valid, roi_fits, z);
        let periods::Verdict::Ambiguous(_) = verdict else {
            return verdict;
        };
        self.close.clear();
        // the smallest z of the shifts that are not rescored
        let mut rest = f64::INFINITY;
        for (p, zj) in self.shifts.iter().zip(z.iter()) {
            if *zj < periods::AMBIGUITY_Z {
                self.close.push(*p);
            } else {
                rest = rest.min(*zj);
            }
        }
        fr.stride = 1;
        match periods::check(&fr, &self.close, angle, &self.t, valid, roi_fits, z) {
            periods::Verdict::Distinct(zr) => periods::Verdict::Distinct(zr.min(rest)),
            v => v,
        }
    }

    /// The period check of an `ok` estimate: when a neighbouring period fits better, the
    /// fine stage restarts there (once); when one fits about as well, the frame is
    /// `ambiguous`.
    fn settle_period(&mut self, est: FrameEstimate, confirmed: bool) -> FrameEstimate {
        if self.periods.is_empty() || self.settings.mode != Mode::Iterative {
            return est;
        }
        let mut est = est;
        // how far the estimate may have slipped: as far as it moved from its start, or as
        // far as any frame of this run moved (a start that stopped short of the truth), and
        // twice that when the coarse stage found it; for a confirmed same-phase start, the
        // candidates and the lattice's nearest points (`periods::recheck_lattice`)
        let moved = if confirmed {
            0.0
        } else {
            let m = self.moved_from_start(est.pose());
            self.max_move = self.max_move.max(m);
            (2.0 * m).max(self.max_move)
        };
        if confirmed {
            periods::recheck_lattice(&self.periods, &mut self.shifts);
        } else {
            periods::lattice(&self.periods, moved, &mut self.shifts);
        }
        for restart in 0..2 {
            let angle = est.angle_deg.to_radians();
            let verdict = self.period_verdict(angle, false);
            match verdict {
                periods::Verdict::Distinct(z) => {
                    est.period_z = z;
                    return est;
                }
                periods::Verdict::Ambiguous(z) => {
                    est.period_z = z;
                    break;
                }
                periods::Verdict::Better(d) if restart == 0 => {
                    let pose = Pose {
                        angle,
                        t: [est.tx_px + d[0], est.ty_px + d[1]],
                    };
                    let (iterations, attempts) = (est.iterations, est.attempts);
                    est = self.fine(pose);
                    est.iterations += iterations;
                    est.attempts = attempts + 1;
                    if est.status != Status::Ok {
                        return est;
                    }
                }
                periods::Verdict::Better(_) => {
                    est.period_z = 0.0;
                    break;
                }
            }
        }
        est.status = Status::Ambiguous;
        est.reason = AMBIGUOUS_PERIODS;
        est
    }

    /// Measures a frame already held as an [`Image`] (raw values).
    pub fn estimate_image(&mut self, img: &Image) -> FrameEstimate {
        assert_eq!((img.width, img.height), (self.width, self.height));
        self.times = StageTimes::default();
        self.frame.data.copy_from_slice(&img.data);
        if let Some(g) = &self.gain {
            for (v, g) in self.frame.data.iter_mut().zip(g) {
                *v *= g;
            }
        }
        self.estimate_prepared(None)
    }

    /// The stages after the checks. `raw` is the frame's u16 buffer when `self.frame` has
    /// not been filled from it yet: the iterative mode's spline then reads it directly
    /// (conversion and flat field fused into the prefilter's first pass: one pass over
    /// memory less), and `self.frame` is filled only if the coarse stage needs it.
    fn estimate_prepared(&mut self, raw: Option<(&[u16], usize)>) -> FrameEstimate {
        let state = self.pass_state();
        let est = self.estimate_pass(raw);
        if raw.is_none()
            || self.settings.mode != Mode::Iterative
            || !(est.angle_deg.is_finite() && est.tx_px.is_finite() && est.ty_px.is_finite())
        {
            return est;
        }
        // the brightness at the measured pose, against the frame as converted: where it
        // changed, the frame is measured again with the correction, from the same start
        let Some(b) = self.brightness(est.pose()).filter(photometric::significant) else {
            return est;
        };
        let a = self.photo.unwrap_or(1.0);
        self.photo = Some(a / b.gain as f32);
        self.restore_pass_state(state);
        let mut again = self.estimate_pass(raw);
        again.attempts += est.attempts;
        again
    }

    /// What a pass of [`FrameEstimator::estimate_pass`] changes of the state it carries
    /// from frame to frame (the warm start, the largest move, the period checks due, the
    /// last z), for a second pass from the same start.
    fn pass_state(&self) -> PassState {
        PassState {
            prev: self.prev,
            direct: self.direct,
            max_move: self.max_move,
            unchecked: self.unchecked,
            checks: self.checks,
            must_recheck: self.must_recheck,
            last_z: self.last_z,
        }
    }

    /// Puts back what [`FrameEstimator::pass_state`] took.
    fn restore_pass_state(&mut self, s: PassState) {
        self.prev = s.prev;
        self.direct = s.direct;
        self.max_move = s.max_move;
        self.unchecked = s.unchecked;
        self.checks = s.checks;
        self.must_recheck = s.must_recheck;
        self.last_z = s.last_z;
    }

    /// One pass of [`FrameEstimator::estimate_prepared`], with the brightness correction
    /// as it stands.
    fn estimate_pass(&mut self, mut raw: Option<(&[u16], usize)>) -> FrameEstimate {
        let (w, h) = (self.width, self.height);
        (self.start, self.max_move_start) = (self.prev, self.max_move);
        let t = std::time::Instant::now();
        if let Some((px, stride)) = raw
            && (self.settings.presmooth || self.settings.mode == Mode::Thesis)
        {
            self.convert(px, stride);
            raw = None;
        }
        if self.settings.presmooth {
            smooth(&mut self.frame, &mut self.ftmp, &mut self.framep.data);
        }
        // a confirmed same-phase start samples only near its pose: the spline over those
        // rows (a recheck of the periods scores poses shifted by the periods: as far
        // beyond as the longest shift it scores)
        let recheck =
            self.must_recheck > 0 || self.unchecked + 1 >= RECHECK_EVERY + (self.checks & 1);
        let rows = self
            .direct
            .then(|| self.rows_near(self.prev, if recheck { self.recheck_reach } else { 0.0 }));
        match self.settings.mode {
            Mode::Iterative => self.fit_spline(raw, rows.flatten()),
            Mode::Thesis => filter_separable_into(
                &self.frame.data,
                w,
                h,
                &PREFILTER,
                &PREFILTER,
                &mut self.ftmp,
                &mut self.framep.data,
            ),
        }
        self.times.prefilter_us = micros(t);
        if let Some(pose) = self.placed {
            let t = std::time::Instant::now();
            let est = self.fine(pose);
            self.times.fine_us += micros(t);
            return self.settle(est, 1, false, false).estimate();
        }
        let mut attempts = 0;
        if std::mem::take(&mut self.direct) {
            attempts += 1;
            let t = std::time::Instant::now();
            self.defer_rates = recheck;
            let mut est = self.fine_from(self.prev, Some(DIRECT_CONFIRM_PX));
            if est.is_some() && self.spline.is_partial() && self.valid.iter().any(|v| !v) {
                // a ROI left the rows fitted (or the frame, or did not converge): again
                // over every row, so that the answer is the one a full fit gives
                let t = std::time::Instant::now();
                self.fit_spline(raw, None);
                self.times.prefilter_us += micros(t);
                est = self.fine_from(self.prev, Some(DIRECT_CONFIRM_PX));
            }
            self.defer_rates = false;
            self.times.fine_us += micros(t);
            if let Some(est) = est {
                // A confirmed start lies within DIRECT_CONFIRM_PX of a pose that passed the
                // period check one cycle ago, and a period is at least MIN_PERIOD_PX: it
                // cannot have slipped one. So the check runs on every RECHECK_EVERY-th such
                // frame only (the others report that check's z).
                let check = recheck;
                if let Settled::Final(done) = self.settle(est, attempts, check, true) {
                    return done;
                }
            }
        }
        // the coarse stage: the frame's pyramid, then the warm start, then a search
        if self.spline.is_partial() {
            let t = std::time::Instant::now();
            self.fit_spline(raw, None);
            self.times.prefilter_us += micros(t);
        }
        let t = std::time::Instant::now();
        if let Some((px, stride)) = raw {
            self.convert(px, stride);
        }
        build_frame_levels(&self.frame, &mut self.levels);
        self.times.pyramid_us = micros(t);
        let mut last = FrameEstimate::failed(Status::NotConverged, "coarse stage found no start");
        let mut first: Option<(FrameEstimate, f64, f64)> = None;
        let prev = self.prev;
        for start in 0..2 {
            attempts += 1;
            let t_coarse = std::time::Instant::now();
            let pose = if start == 0 {
                coarse_refine(&self.levels, self.o, self.prev, self.levels.len())
            } else {
                match coarse_search(
                    &self.levels,
                    self.o,
                    self.settings.max_angle_deg.to_radians(),
                    self.width.max(self.height),
                ) {
                    Some(p) => coarse_refine(&self.levels, self.o, p, self.levels.len()),
                    None => None,
                }
            };
            self.times.coarse_us += micros(t_coarse);
            let Some(pose) = pose else { continue };
            let t = std::time::Instant::now();
            let est = self.fine_by_consensus(pose);
            self.times.fine_us += micros(t);
            match self.settle(est, attempts, true, false) {
                Settled::Final(done) if done.status == Status::Ok && start == 0 => {
                    // the warm start's answer; a residual with structure in it (a pose on
                    // the wrong part of a repeating structure) looks again by the search
                    match self.whiteness(&done) {
                        Some((var, lag)) if lag > STRUCTURED_RHO * var => {
                            first = Some((done, var, lag));
                        }
                        _ => return done,
                    }
                }
                Settled::Final(done) => {
                    let Some((f, var0, lag0)) = first else {
                        // the search's own answer, with nothing to compare it with
                        return match self.whiteness(&done) {
                            Some((var, lag)) if done.status == Status::Ok => {
                                self.mismatch(done, var, lag, prev)
                            }
                            _ => done,
                        };
                    };
                    if done.status == Status::Ok && self.same_pose(&f, &done) {
                        return done;
                    }
                    // elsewhere: the search's answer stands where it fits clearly better
                    if done.status == Status::Ok
                        && let Some((var1, lag1)) = self.whiteness(&done)
                        && var1 < SEARCH_BETTER * var0
                    {
                        return self.mismatch(done, var1, lag1, prev);
                    }
                    return self.unconfirmed(f, var0, lag0, attempts, prev);
                }
                // what the start ended with (after the period check: never the unchecked
                // estimate, which may be the one a better-fitting period disowned)
                Settled::Failed(failed) => last = failed,
            }
        }
        if let Some((f, var0, lag0)) = first {
            return self.unconfirmed(f, var0, lag0, attempts, prev);
        }
        last.attempts = attempts;
        last
    }

    /// The residual's variance and neighbour correlation at `est` (see
    /// [`periods::whiteness`]).
    fn whiteness(&self, est: &FrameEstimate) -> Option<(f64, f64)> {
        periods::whiteness(
            &self.templates,
            &self.spline,
            self.statics.as_deref(),
            est.angle_deg.to_radians(),
            &self.t,
            &self.keep,
        )
    }

    /// Whether two estimates put every ROI within [`DIRECT_CONFIRM_PX`] of each other.
    fn same_pose(&self, a: &FrameEstimate, b: &FrameEstimate) -> bool {
        let (pa, pb) = (a.pose(), b.pose());
        self.centres.iter().all(|c| {
            let (u, v) = (pa.apply(self.o, *c), pb.apply(self.o, *c));
            (u[0] - v[0]).hypot(u[1] - v[1]) < DIRECT_CONFIRM_PX
        })
    }

    /// The warm start's answer `f` (residual variance `var` and neighbour covariance `lag`
    /// there), which the search did not confirm: measured again from its pose, so that the
    /// per-ROI state matches it, and `untrusted` when its residual's structure exceeds what
    /// a misalignment by [`MISMATCH_PX`] would leave (`prev`: the warm start before this
    /// frame, which an untrusted frame leaves as it was).
    fn unconfirmed(
        &mut self,
        f: FrameEstimate,
        var: f64,
        lag: f64,
        attempts: usize,
        prev: Pose,
    ) -> FrameEstimate {
        let pose = f.pose();
        let est = self.fine(pose);
        let est = self.settle(est, attempts + 1, true, false).estimate();
        if est.status != Status::Ok {
            // neither answer stands: the next frame starts where this one did
            self.prev = prev;
            return est;
        }
        // judged where it ended (the period check may have moved it)
        let (var, lag) = self.whiteness(&est).unwrap_or((var, lag));
        self.mismatch(est, var, lag, prev)
    }

    /// `est` made `untrusted` when its residual (variance `var`, neighbour covariance
    /// `lag`) holds more structure than a misalignment by [`MISMATCH_PX`] would leave; the
    /// warm start is then put back to `prev`.
    fn mismatch(
        &mut self,
        mut est: FrameEstimate,
        var: f64,
        lag: f64,
        prev: Pose,
    ) -> FrameEstimate {
        let excess = (lag - NOISE_RHO * var).max(0.0) / self.grad_energy.max(1e-12);
        if est.status == Status::Ok && excess > MISMATCH_PX * MISMATCH_PX {
            est.status = Status::Untrusted;
            est.reason = "the frame does not match the reference at the pose found (structure \
                          left in the residual, not confirmed by another start): a repeating \
                          structure matched at the wrong place?";
            self.prev = prev;
            self.max_move = self.max_move_start;
        }
        est
    }

    /// The end of one start: the period check of an ok estimate, then the answer (an ok
    /// estimate becomes the warm start; an ambiguous one is final, since another start
    /// cannot tell the periods apart either, and never a warm start), or `Failed` with what
    /// the start ended with, to try the next start. That is never the estimate from before
    /// the check: where a pose shifted by whole periods fits better and the fine stage
    /// cannot measure there, the start has failed (the generator's wide plate without a
    /// mask at 800x600, seed 43: a frame came back `ok` 160 px off, the unchecked estimate
    /// of a start whose check had found the true pose fitting better).
    fn settle(
        &mut self,
        mut est: FrameEstimate,
        attempts: usize,
        check_periods: bool,
        confirmed: bool,
    ) -> Settled {
        est.attempts = attempts;
        if est.status == Status::Ok && check_periods {
            let t = std::time::Instant::now();
            est = self.settle_period(est, confirmed);
            self.times.periods_us += micros(t);
            self.last_z = est.period_z;
            self.unchecked = 0;
            self.checks += 1;
            self.must_recheck = self.must_recheck.saturating_sub(usize::from(confirmed));
        } else if est.status == Status::Ok {
            est.period_z = self.last_z;
            self.unchecked += 1;
        }
        match est.status {
            Status::Ambiguous => Settled::Final(est),
            Status::Ok => {
                self.prev = est.pose();
                Settled::Final(est)
            }
            _ => Settled::Failed(est),
        }
    }
}

/// How one start ended ([`FrameEstimator::settle`]).
enum Settled {
    /// The frame's answer (ok or ambiguous).
    Final(FrameEstimate),
    /// What the start ended with, to try the next start.
    Failed(FrameEstimate),
}

impl Settled {
    fn estimate(self) -> FrameEstimate {
        match self {
            Settled::Final(e) | Settled::Failed(e) => e,
        }
    }
}

/// See [`FrameEstimator::pass_state`].
#[derive(Clone, Copy)]
struct PassState {
    prev: Pose,
    direct: bool,
    max_move: f64,
    unchecked: usize,
    checks: usize,
    must_recheck: usize,
    last_z: f64,
}

/// Pixels `x0..x0 + dst.len()` of row `y` of a u16 frame (`stride` per row) as f32, times the
/// flat-field gain (frame width `w`) and the brightness correction ([`photometric`]) where
/// there are.
fn convert_row(
    px: &[u16],
    stride: usize,
    (gain, photo): (Option<&[f32]>, Option<f32>),
    w: usize,
    y: usize,
    x0: usize,
    dst: &mut [f32],
) {
    let src = &px[y * stride + x0..y * stride + x0 + dst.len()];
    match gain {
        Some(g) => {
            let g = &g[y * w + x0..y * w + x0 + dst.len()];
            for ((d, &s), &g) in dst.iter_mut().zip(src).zip(g) {
                *d = s as f32 * g;
            }
        }
        None => {
            for (d, &s) in dst.iter_mut().zip(src) {
                *d = s as f32;
            }
        }
    }
    if let Some(a) = photo {
        for d in dst.iter_mut() {
            *d *= a;
        }
    }
}

/// Why a frame cannot be measured at all, from its pixels (`stride` per row, `w x h`,
/// values below 2^bit_depth): values above the bit depth, over half the pixels at full
/// scale, or all pixels equal. None when it can.
pub fn unusable(
    px: &[u16],
    stride: usize,
    w: usize,
    h: usize,
    bit_depth: u32,
) -> Option<&'static str> {
    let top = if bit_depth >= 16 {
        u16::MAX
    } else {
        ((1u32 << bit_depth) - 1) as u16
    };
    // rows in parallel; min, max and a count do not depend on the order. The count of
    // saturated pixels is only taken when some pixel is at full scale.
    let rows = |r: usize| &px[r * stride..r * stride + w];
    let (lo, hi) = (0..h)
        .into_par_iter()
        .with_min_len(32)
        .map(|r| {
            let row = rows(r);
            let lo = row.iter().copied().fold(u16::MAX, u16::min);
            let hi = row.iter().copied().fold(0, u16::max);
            (lo, hi)
        })
        .reduce(|| (u16::MAX, 0), |a, b| (a.0.min(b.0), a.1.max(b.1)));
    let sat = if hi >= top {
        (0..h)
            .into_par_iter()
            .with_min_len(32)
            .map(|r| rows(r).iter().filter(|&&v| v >= top).count())
            .sum::<usize>()
    } else {
        0
    };
    if hi > top {
        Some("pixel values above the frame's declared bit depth")
    } else if sat * 2 > w * h {
        Some("saturated frame (over half the pixels at full scale)")
    } else if hi == lo {
        Some("blank frame (all pixels equal)")
    } else {
        None
    }
}

fn micros(since: std::time::Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e6
}

/// Smooths `img` in place with PREFILTER along both axes (border pixels kept), using two
/// caller-owned scratch planes of the image's size.
fn smooth(img: &mut Image, tmp: &mut [f32], out: &mut [f32]) {
    let (w, h) = (img.width, img.height);
    out.copy_from_slice(&img.data); // keeps the 2-pixel border
    filter_separable_into(&img.data, w, h, &PREFILTER, &PREFILTER, tmp, out);
    img.data.copy_from_slice(out);
}

#[cfg(test)]
mod tests {
    use super::scene::Blobs;
    use super::*;

    /// The unapplier (and so `unapply`) undoes `apply`.
    #[test]
    fn the_unapplier_inverts_the_pose() {
        let (o, p) = (
            [319.5, 239.5],
            Pose {
                angle: 0.087,
                t: [3.25, -41.5],
            },
        );
        let b = p.unapplier(o);
        for x in [[0.0, 0.0], [639.0, 12.5], [-80.0, 900.0]] {
            let u = b.at(x);
            let back = p.apply(o, u);
            assert!((back[0] - x[0]).abs() < 1e-9 && (back[1] - x[1]).abs() < 1e-9);
        }
    }

    /// The whole plan on a rigid, noise-free scene: the claim of `interp` (the B-spline's
    /// error leaves well below 0.1 millidegree) and the driver's warm start, end to end.
    #[test]
    fn a_rigid_noise_free_scene_is_measured_well_below_a_tenth_of_a_millidegree() {
        let (w, h) = (320, 240);
        let o = [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0];
        let scene = Blobs::new(w, h, 900, 3);
        let reference = scene.render(w, h, o, Pose::default());
        let layout = RoiLayout::rectangle(
            w,
            h,
            crate::roi::Roi {
                x: 16,
                y: 16,
                w: w - 32,
                h: h - 32,
            },
            48,
        )
        .unwrap();
        let mut fe =
            FrameEstimator::new(&reference, layout, None, None, Settings::default()).unwrap();
        for (k, deg) in [0.0, 0.3, -0.7, 1.0, 2.5].into_iter().enumerate() {
            let t = [0.4 * k as f64, -0.9 * k as f64];
            let pose = Pose {
                angle: f64::to_radians(deg),
                t,
            };
            let est = fe.estimate_image(&scene.render(w, h, o, pose));
            assert_eq!(est.status, Status::Ok, "{deg} deg: {est:?}");
            let err_mdeg = (est.angle_deg - deg).abs() * 1e3;
            assert!(err_mdeg < 0.1, "{deg} deg: error {err_mdeg} mdeg");
            assert!((est.tx_px - t[0]).abs() < 2e-3 && (est.ty_px - t[1]).abs() < 2e-3);
        }
    }

    /// A same-phase warm start near the pose skips the coarse stage and measures the same;
    /// one too far off is not confirmed by the first sweep, and the coarse stage still finds
    /// the pose.
    #[test]
    fn a_same_phase_warm_start_is_used_only_when_the_first_sweep_confirms_it() {
        let (w, h) = (320, 240);
        let o = [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0];
        let scene = Blobs::new(w, h, 900, 3);
        let reference = scene.render(w, h, o, Pose::default());
        let roi = crate::roi::Roi {
            x: 16,
            y: 16,
            w: w - 32,
            h: h - 32,
        };
        let layout = RoiLayout::rectangle(w, h, roi, 48).unwrap();
        let mut fe =
            FrameEstimator::new(&reference, layout, None, None, Settings::default()).unwrap();
        let truth = Pose {
            angle: f64::to_radians(0.8),
            t: [1.3, -0.6],
        };
        let frame = scene.render(w, h, o, truth);
        fe.reset_warm_start();
        let cold = fe.estimate_image(&frame);
        assert_eq!(cold.status, Status::Ok);
        for (off, direct) in [(0.1, true), (3.0, false)] {
            fe.set_phase_warm_start(0.8, [1.3 + off, -0.6]);
            let e = fe.estimate_image(&frame);
            assert_eq!(e.status, Status::Ok, "{off} px off: {e:?}");
            assert_eq!(e.attempts == 1, direct, "{off} px off: {e:?}");
            assert_eq!(fe.stage_times().coarse_us == 0.0, direct, "{off} px off");
            assert!(
                (e.angle_deg - cold.angle_deg).abs() * 1e3 < 0.01,
                "{off}: {e:?}"
            );
            assert!((e.tx_px - cold.tx_px).abs() < 1e-3 && (e.ty_px - cold.ty_px).abs() < 1e-3);
        }
    }

    /// The phases whose frames went through the period check, of `cycles` cycles after the
    /// first, for one estimator that sees the phases `seen` of a 16-phase recording (all of
    /// them, or every other one as one of two workers taking alternate frames does).
    fn rechecked_phases(seen: &[usize], cycles: usize) -> Vec<usize> {
        let (w, h) = (320, 240);
        let o = [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0];
        let scene = Blobs::new(w, h, 900, 5);
        let reference = scene.render(w, h, o, Pose::default());
        let roi = crate::roi::Roi {
            x: 16,
            y: 16,
            w: w - 32,
            h: h - 32,
        };
        let layout = RoiLayout::rectangle(w, h, roi, 48).unwrap();
        let mut fe =
            FrameEstimator::new(&reference, layout, None, None, Settings::default()).unwrap();
        let frames: Vec<_> = (0..16)
            .map(|k| {
                let a = (2.0 * std::f64::consts::PI * k as f64 / 16.0).sin();
                let pose = Pose {
                    angle: f64::to_radians(0.5 * a),
                    t: [0.7 * a, -0.3 * a],
                };
                scene.render(w, h, o, pose)
            })
            .collect();
        let mut last: Vec<Option<FrameEstimate>> = vec![None; 16];
        let mut checked = Vec::new();
        for cycle in 0..=cycles {
            for &k in seen {
                match &last[k] {
                    Some(e) => fe.set_phase_warm_start(e.angle_deg, [e.tx_px, e.ty_px]),
                    None => fe.reset_warm_start(),
                }
                let e = fe.estimate_image(&frames[k]);
                assert_eq!(e.status, Status::Ok, "cycle {cycle} phase {k}: {e:?}");
                if cycle > 0 && fe.stage_times().periods_us > 0.0 {
                    checked.push(k);
                }
                last[k] = Some(e);
            }
        }
        checked.sort_unstable();
        checked.dedup();
        checked
    }

    #[test]
    fn a_static_layer_near_the_plates_level_is_poorly_conditioned() {
        let report = |levels: [f64; 2], texture_dn: Option<f64>| StaticReport {
            frames: 16,
            reach_px: 10.0,
            change: [50.0, 5.0, 0.0],
            bright_static: levels[1] > levels[0],
            scale: None,
            levels,
            texture_dn,
            taken_back: 0,
        };
        // the generator's default, and its sweep's bright substrate: well apart
        assert_eq!(report([720.0, 260.0], Some(10.8)).weak_contrast(), None);
        assert_eq!(report([300.0, 700.0], Some(29.0)).weak_contrast(), None);
        // a substrate at 550 DN under a plate at 450 (the probe's frames 12 mdeg off)
        let (c, t) = report([450.0, 550.0], Some(21.9)).weak_contrast().unwrap();
        assert!((c - 100.0).abs() < 1e-9 && t == 21.9);
        // nothing to say without an observed texture
        assert_eq!(report([450.0, 550.0], None).weak_contrast(), None);
    }

    #[test]
    fn every_phase_is_rechecked_for_periods_in_turn() {
        // 17 frames hold two rechecks: after 9 cycles of 16 phases (or 17 of the 8 phases
        // one of two workers sees) every phase has had one
        let all: Vec<usize> = (0..16).collect();
        assert_eq!(rechecked_phases(&all, 9), all);
        let even: Vec<usize> = (0..16).step_by(2).collect();
        assert_eq!(rechecked_phases(&even, 17), even);
    }
}
