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

use crate::fpn;
use crate::gradient::{DERIVATIVE, GradSums, PREFILTER, filter_separable, filter_separable_into};
use crate::image::Image;
use crate::interp::Spline;
use crate::pairs::{PairsEstimate, pairs_estimates};
use crate::rigid::{RigidFit, fit_rigid, rotate, thesis_lsq};
use crate::roi::RoiLayout;
pub use shared::config::Mode;
pub use shared::wire::Status;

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

/// Per-ROI data fixed at plan time.
struct Template {
    centre: [f64; 2],
    /// Pixel offsets from the centre.
    offs: Vec<[f32; 2]>,
    refv: Vec<f32>,
    gx: Vec<f32>,
    gy: Vec<f32>,
    /// Prefiltered reference (thesis mode).
    refp: Vec<f32>,
    /// Integer pixel positions of the ROI (thesis mode).
    px: Vec<[u32; 2]>,
    a: GradSums,
    /// Thesis linear bias compensation: true = bias * one-step estimate.
    bias: [[f64; 2]; 2],
    /// Iterative mode's Newton matrix: the inverse of sum g s^T (g: the residual weights,
    /// s: the spline gradient, i.e. the Jacobian of the resampled patch). The step
    /// -newton * b keeps the fixed point sum g r = 0 of the weights g while converging like
    /// Gauss-Newton on the resampling model.
    newton: [[f64; 2]; 2],
}

/// One coarse pyramid level: box average over `f x f` pixels.
struct Level {
    f: usize,
    w: usize,
    h: usize,
    frame: Vec<f32>,
    /// Template points: full-resolution position, reference value, gradient per full px.
    pts: Vec<[f32; 5]>,
}

impl Level {
    /// Bilinear sample of this level's frame at a full-resolution point.
    #[inline]
    fn sample(&self, x: f64, y: f64) -> Option<f32> {
        let half = (self.f as f64 - 1.0) / 2.0;
        let u = (x - half) / self.f as f64;
        let v = (y - half) / self.f as f64;
        if u < 0.0 || v < 0.0 || u >= (self.w - 1) as f64 || v >= (self.h - 1) as f64 {
            return None;
        }
        let (ui, vi) = (u as usize, v as usize);
        let (fu, fv) = ((u - ui as f64) as f32, (v - vi as f64) as f32);
        let i = vi * self.w + ui;
        let top = self.frame[i] * (1.0 - fu) + self.frame[i + 1] * fu;
        let bot = self.frame[i + self.w] * (1.0 - fu) + self.frame[i + self.w + 1] * fu;
        Some(top * (1.0 - fv) + bot * fv)
    }
}

/// A rigid pose: p -> R(angle)(p - o) + o + t.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose {
    pub angle: f64,
    pub t: [f64; 2],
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
}

impl FrameEstimate {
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
        }
    }
}

/// The estimator plan. Build once per run; call [`FrameEstimator::estimate`] per frame.
pub struct FrameEstimator {
    width: usize,
    height: usize,
    settings: Settings,
    layout: RoiLayout,
    templates: Vec<Template>,
    centres: Vec<[f64; 2]>,
    /// sigma_f^2 per ROI (1 without background).
    sigma_f2: Vec<f64>,
    weights: Vec<f64>,
    gain: Option<Vec<f32>>,
    o: [f64; 2],
    levels: Vec<Level>,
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
    keep: Vec<bool>,
    scratch: Vec<f64>,
    prev: Pose,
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
            (Some(b), true) => Some(fpn::flat_field_gain(b, settings.background_exposures < 4)),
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
        let ref_spline = Spline::from_image(&refimg);
        let (gx, gy) = reference_gradients(&refimg);
        let (sx, sy) = spline_gradients(&ref_spline);
        let pp = filter_separable(&refimg.data, w, h, &PREFILTER, &PREFILTER);
        let mut templates = Vec::with_capacity(layout.rois.len());
        for (i, r) in layout.rois.iter().enumerate() {
            let mut t = make_template(&refimg, [&gx, &gy], [&sx, &sy], &pp, r);
            if t.a.solve().is_none() {
                return Err(PlanError::Flat(i));
            }
            t.bias = calibrate_bias(&t, &ref_spline);
            templates.push(t);
        }
        let o = settings
            .reference_point
            .unwrap_or([(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0]);
        let levels = build_levels(&refimg, &layout, mask);
        let n = layout.rois.len();
        Ok(Self {
            width: w,
            height: h,
            centres: layout.centres(),
            layout,
            templates,
            sigma_f2,
            weights,
            gain,
            o,
            levels,
            frame: Image::zeros(w, h),
            framep: Image::zeros(w, h),
            ftmp: vec![0.0; w * h],
            spline: Spline::new(w, h),
            t: vec![[0.0; 2]; n],
            sums: vec![GradSums::default(); n],
            valid: vec![false; n],
            done: vec![false; n],
            done_angle: vec![0.0; n],
            keep: Vec::with_capacity(n),
            scratch: Vec::with_capacity(n),
            prev: Pose::default(),
            settings,
        })
    }

    pub fn layout(&self) -> &RoiLayout {
        &self.layout
    }
    pub fn settings(&self) -> &Settings {
        &self.settings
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
    pub fn roi_used(&self) -> &[bool] {
        &self.keep
    }
    /// Gradient sums of each ROI in the last frame, re-linearised so that `solve()` gives
    /// the ROI's total translation: these add over frames into running sums.
    pub fn roi_sums(&self) -> &[GradSums] {
        &self.sums
    }
    /// Forget the warm start (the next frame starts from the identity).
    pub fn reset_warm_start(&mut self) {
        self.prev = Pose::default();
    }

    /// Measures one frame (`stride` pixels per row, values below 2^bit_depth).
    pub fn estimate(&mut self, px: &[u16], stride: usize, bit_depth: u32) -> FrameEstimate {
        if px.len() < stride * (self.height - 1) + self.width || stride < self.width {
            return FrameEstimate::failed(Status::Invalid, "frame buffer smaller than the frame");
        }
        // blank / saturated
        let top = if bit_depth >= 16 {
            u16::MAX
        } else {
            ((1u32 << bit_depth) - 1) as u16
        };
        let (mut lo, mut hi, mut sat) = (u16::MAX, 0u16, 0usize);
        for r in 0..self.height {
            for &v in &px[r * stride..r * stride + self.width] {
                lo = lo.min(v);
                hi = hi.max(v);
                sat += (v >= top) as usize;
            }
        }
        if hi > top {
            return FrameEstimate::failed(
                Status::Invalid,
                "pixel values above the frame's declared bit depth",
            );
        }
        if sat * 2 > self.width * self.height {
            return FrameEstimate::failed(
                Status::Invalid,
                "saturated frame (over half the pixels at full scale)",
            );
        }
        if hi == lo {
            return FrameEstimate::failed(Status::Invalid, "blank frame (all pixels equal)");
        }
        self.frame.copy_from_u16(stride, px);
        if let Some(g) = &self.gain {
            for (v, g) in self.frame.data.iter_mut().zip(g) {
                *v *= g;
            }
        }
        self.estimate_prepared()
    }

    /// Measures a frame already held as an [`Image`] (raw values).
    pub fn estimate_image(&mut self, img: &Image) -> FrameEstimate {
        assert_eq!((img.width, img.height), (self.width, self.height));
        self.frame.data.copy_from_slice(&img.data);
        if let Some(g) = &self.gain {
            for (v, g) in self.frame.data.iter_mut().zip(g) {
                *v *= g;
            }
        }
        self.estimate_prepared()
    }

    fn estimate_prepared(&mut self) -> FrameEstimate {
        let (w, h) = (self.width, self.height);
        if self.settings.presmooth {
            smooth(&mut self.frame, &mut self.ftmp, &mut self.framep.data);
        }
        match self.settings.mode {
            Mode::Iterative => self.spline.fit(&self.frame),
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
        build_frame_levels(&self.frame, &mut self.levels);
        let mut attempts = 0;
        let mut last = FrameEstimate::failed(Status::NotConverged, "coarse stage found no start");
        for start in 0..2 {
            attempts += 1;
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
            let Some(pose) = pose else { continue };
            let mut est = self.fine(pose);
            est.attempts = attempts;
            if est.status == Status::Ok {
                self.prev = Pose {
                    angle: est.angle_deg.to_radians(),
                    t: [est.tx_px, est.ty_px],
                };
                return est;
            }
            last = est;
        }
        last.attempts = attempts;
        last
    }

    /// The fine stage from a coarse pose.
    fn fine(&mut self, pose: Pose) -> FrameEstimate {
        let n = self.templates.len();
        let mut angle = pose.angle;
        for i in 0..n {
            let c = self.templates[i].centre;
            let r = rotate(angle, [c[0] - self.o[0], c[1] - self.o[1]]);
            self.t[i] = [
                r[0] + self.o[0] + pose.t[0] - c[0],
                r[1] + self.o[1] + pose.t[1] - c[1],
            ];
        }
        let mut iterations = 0;
        match self.settings.mode {
            Mode::Thesis => {
                for i in 0..n {
                    let t0 = [self.t[i][0].round(), self.t[i][1].round()];
                    match thesis_step(&self.templates[i], &self.framep, t0) {
                        Some((d, s)) => {
                            self.t[i] = [t0[0] + d[0], t0[1] + d[1]];
                            self.sums[i] = s.with_offset(t0);
                            self.valid[i] = true;
                        }
                        None => self.valid[i] = false,
                    }
                }
                iterations = 1;
            }
            Mode::Iterative => {
                self.valid.iter_mut().for_each(|v| *v = true);
                self.done.iter_mut().for_each(|v| *v = false);
                let mut converged = false;
                // the angle's effect at the ROI corners
                let lever = self.templates[0]
                    .offs
                    .last()
                    .map_or(32.0, |q| (q[0].abs() + q[1].abs()) as f64);
                let tol = self.settings.tol_px;
                while iterations < self.settings.max_iterations {
                    iterations += 1;
                    let mut worst = 0.0f64;
                    for i in 0..n {
                        if !self.valid[i] {
                            continue;
                        }
                        // A ROI whose last update was below tol, resampled at an angle that
                        // has since moved its corners by less than tol, is converged: skip.
                        if self.done[i] && (angle - self.done_angle[i]).abs() * lever < tol {
                            continue;
                        }
                        match refine_step(&self.templates[i], &self.spline, angle, self.t[i]) {
                            Some((d, s)) => {
                                self.t[i][0] += d[0];
                                self.t[i][1] += d[1];
                                self.sums[i] = s;
                                let m = d[0].abs().max(d[1].abs());
                                worst = worst.max(m);
                                self.done[i] = m < tol;
                                self.done_angle[i] = angle;
                            }
                            None => self.valid[i] = false,
                        }
                    }
                    // refit the global angle that shapes each ROI's resampling grid
                    let Some(fit) = crate::rigid::fit_rigid_subset(
                        &self.centres,
                        &self.t,
                        &self.weights,
                        &self.valid,
                        self.o,
                    ) else {
                        return FrameEstimate::failed(
                            Status::Untrusted,
                            "fewer than 3 ROIs inside the frame",
                        );
                    };
                    let da = (fit.angle - angle).abs() * lever;
                    angle = fit.angle;
                    if worst < tol && da < tol {
                        converged = true;
                        break;
                    }
                }
                for i in 0..n {
                    self.sums[i] = self.sums[i].with_offset(self.t[i]);
                }
                if !converged {
                    let mut e = self.finish(iterations);
                    if e.status == Status::Ok {
                        e.status = Status::NotConverged;
                        e.reason = "fine stage did not converge to 1e-4 px";
                    }
                    return e;
                }
            }
        }
        self.finish(iterations)
    }

    /// Rigid fits on the current ROI translations.
    fn finish(&mut self, iterations: usize) -> FrameEstimate {
        let s = &self.settings;
        let Some(fit): Option<RigidFit> = fit_rigid(
            &self.centres,
            &self.t,
            &self.weights,
            &self.valid,
            self.o,
            crate::rigid::OutlierRule {
                k: s.outlier_k,
                floor_px: s.outlier_floor_px,
            },
            &mut self.keep,
            &mut self.scratch,
        ) else {
            let mut e = FrameEstimate::failed(Status::Untrusted, "fewer than 3 ROIs measurable");
            e.iterations = iterations;
            return e;
        };
        // thesis estimators on the kept ROIs
        let lsq = thesis_subset(&self.centres, &self.t, &self.keep, None);
        let wlsq = thesis_subset(&self.centres, &self.t, &self.keep, Some(&self.weights));
        let pairs = pairs_estimates(&self.centres, &self.t, &self.sigma_f2, &self.keep);
        let mut est = FrameEstimate {
            status: Status::Ok,
            reason: "",
            angle_deg: fit.angle.to_degrees(),
            angle_se_deg: fit.angle_se.to_degrees(),
            tx_px: fit.t[0],
            ty_px: fit.t[1],
            t_se_px: fit.t_se,
            rms_px: fit.rms,
            lsq_deg: lsq.map_or(f64::NAN, |v| -v.to_degrees()),
            wlsq_deg: wlsq.map_or(f64::NAN, |v| -v.to_degrees()),
            pairs: pairs.map(|p| PairsEstimate {
                mean: p.0.mean.to_degrees(),
                se: p.0.se.to_degrees(),
                pairs: p.0.pairs,
            }),
            pairs_weighted: pairs.map(|p| PairsEstimate {
                mean: p.1.mean.to_degrees(),
                se: p.1.se.to_degrees(),
                pairs: p.1.pairs,
            }),
            rois_used: fit.used,
            rois_rejected: fit.rejected,
            iterations,
            attempts: 0,
        };
        if fit.rms > s.rms_limit_px {
            est.status = Status::Untrusted;
            est.reason = "rms residual of the rigid fit above the limit (ROIs disagree)";
        }
        est
    }
}

/// The reference's gradient planes used to weight the residuals: the Farid-Simoncelli pair
/// in both modes. (The exact gradient of the spline interpolant was measured as the weight
/// too: it converges faster but weights the near-Nyquist content, where interpolation is
/// least accurate, and tripled the calibration error; it now only shapes the Newton step,
/// see [`spline_gradients`].)
fn reference_gradients(refimg: &Image) -> (Vec<f32>, Vec<f32>) {
    let (w, h) = (refimg.width, refimg.height);
    (
        filter_separable(&refimg.data, w, h, &DERIVATIVE, &PREFILTER),
        filter_separable(&refimg.data, w, h, &PREFILTER, &DERIVATIVE),
    )
}

/// The exact gradient of the reference's B-spline interpolant at every pixel: the Jacobian
/// of the resampled frame with respect to the ROI's translation, near convergence.
fn spline_gradients(spline: &Spline) -> (Vec<f32>, Vec<f32>) {
    let (w, h) = (spline.width, spline.height);
    let (mut gx, mut gy) = (vec![0.0; w * h], vec![0.0; w * h]);
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            let g = spline.gradient_at_pixel(x, y);
            gx[y * w + x] = g[0];
            gy[y * w + x] = g[1];
        }
    }
    (gx, gy)
}

/// Smooths `img` in place with PREFILTER along both axes (border pixels kept), using two
/// caller-owned scratch planes of the image's size.
fn smooth(img: &mut Image, tmp: &mut [f32], out: &mut [f32]) {
    let (w, h) = (img.width, img.height);
    out.copy_from_slice(&img.data); // keeps the 2-pixel border
    filter_separable_into(&img.data, w, h, &PREFILTER, &PREFILTER, tmp, out);
    img.data.copy_from_slice(out);
}

/// Thesis LSQ/WLSQ over the kept ROIs without allocating: returns theta (thesis sign).
fn thesis_subset(c: &[[f64; 2]], d: &[[f64; 2]], keep: &[bool], w: Option<&[f64]>) -> Option<f64> {
    // Small fixed-size buffers would need a bound; ROI counts are modest, so use the
    // weights-as-mask form: a weight 0 removes a ROI from every sum of eq. 4.19-4.21.
    let n = c.len();
    let mut buf = [0.0f64; 1024];
    if n > buf.len() {
        return None;
    }
    for i in 0..n {
        buf[i] = if keep[i] {
            w.map_or(1.0, |w| w[i])
        } else {
            0.0
        };
    }
    thesis_lsq(c, d, &buf[..n]).map(|r| r.theta)
}

/// One Gauss-Newton step of the iterative gradient method for one ROI: the frame resampled
/// at `centre + t + R(angle) q` against the reference. Returns the update of t and the sums
/// (linearised at t), or None if the ROI left the frame.
fn refine_step(
    tp: &Template,
    spline: &Spline,
    angle: f64,
    t: [f64; 2],
) -> Option<([f64; 2], GradSums)> {
    let (s, c) = angle.sin_cos();
    let bx0 = tp.centre[0] + t[0];
    let by0 = tp.centre[1] + t[1];
    let (mut bx, mut by) = (0.0f64, 0.0f64);
    for k in 0..tp.offs.len() {
        let q = tp.offs[k];
        let (qx, qy) = (q[0] as f64, q[1] as f64);
        let x = bx0 + c * qx + s * qy;
        let y = by0 - s * qx + c * qy;
        if !spline.inside(x, y) {
            return None;
        }
        let r = (spline.sample(x, y) - tp.refv[k]) as f64;
        bx += tp.gx[k] as f64 * r;
        by += tp.gy[k] as f64 * r;
    }
    let sums = GradSums {
        sxt: bx,
        syt: by,
        ..tp.a
    };
    if !(bx.is_finite() && by.is_finite()) || tp.newton == [[0.0; 2]; 2] {
        return None;
    }
    let n = tp.newton;
    let d = [
        -(n[0][0] * bx + n[0][1] * by),
        -(n[1][0] * bx + n[1][1] * by),
    ];
    Some((rotate(angle, d), sums))
}

/// Thesis mode: one linear step at integer offset `t0` on the prefiltered frame, with the
/// ROI's linear bias compensation.
fn thesis_step(tp: &Template, framep: &Image, t0: [f64; 2]) -> Option<([f64; 2], GradSums)> {
    let (ox, oy) = (t0[0] as i64, t0[1] as i64);
    let (w, h) = (framep.width as i64, framep.height as i64);
    let (mut bx, mut by) = (0.0f64, 0.0f64);
    for k in 0..tp.px.len() {
        let x = tp.px[k][0] as i64 + ox;
        let y = tp.px[k][1] as i64 + oy;
        if x < 2 || y < 2 || x >= w - 2 || y >= h - 2 {
            return None;
        }
        let r = (framep.data[(y * w + x) as usize] - tp.refp[k]) as f64;
        bx += tp.gx[k] as f64 * r;
        by += tp.gy[k] as f64 * r;
    }
    let sums = GradSums {
        sxt: bx,
        syt: by,
        ..tp.a
    };
    let d = sums.solve()?;
    let m = tp.bias;
    Some((
        [
            m[0][0] * d[0] + m[0][1] * d[1],
            m[1][0] * d[0] + m[1][1] * d[1],
        ],
        sums,
    ))
}

/// The thesis's linear bias compensation for one ROI: the reference resampled at known
/// shifts s1 = (0.5, 0), s2 = (0, 0.5) gives one-step estimates e1, e2; the compensation
/// M = [s1 s2] [e1 e2]^-1 maps a one-step estimate to the true shift.
fn calibrate_bias(tp: &Template, ref_spline: &Spline) -> [[f64; 2]; 2] {
    let shift = 0.5;
    let mut est = [[0.0; 2]; 2];
    for (col, s) in [[shift, 0.0], [0.0, shift]].iter().enumerate() {
        // content moved by +s: F(x) = Ref(x - s); prefilter F on the ROI window
        let (x0, y0) = (tp.px[0][0] as i64, tp.px[0][1] as i64);
        let (x1, y1) = (
            tp.px.last().unwrap()[0] as i64,
            tp.px.last().unwrap()[1] as i64,
        );
        let (ww, wh) = ((x1 - x0 + 5) as usize, (y1 - y0 + 5) as usize);
        let mut win = vec![0.0f32; ww * wh];
        let mut ok = true;
        for j in 0..wh {
            for i in 0..ww {
                let x = (x0 - 2 + i as i64) as f64 - s[0];
                let y = (y0 - 2 + j as i64) as f64 - s[1];
                if !ref_spline.inside(x, y) {
                    ok = false;
                    continue;
                }
                win[j * ww + i] = ref_spline.sample(x, y);
            }
        }
        if !ok {
            return [[1.0, 0.0], [0.0, 1.0]];
        }
        let p = filter_separable(&win, ww, wh, &PREFILTER, &PREFILTER);
        let (mut bx, mut by) = (0.0, 0.0);
        for k in 0..tp.px.len() {
            let i = (tp.px[k][0] as i64 - x0 + 2) as usize;
            let j = (tp.px[k][1] as i64 - y0 + 2) as usize;
            let r = (p[j * ww + i] - tp.refp[k]) as f64;
            bx += tp.gx[k] as f64 * r;
            by += tp.gy[k] as f64 * r;
        }
        let Some(d) = (GradSums {
            sxt: bx,
            syt: by,
            ..tp.a
        })
        .solve() else {
            return [[1.0, 0.0], [0.0, 1.0]];
        };
        est[0][col] = d[0];
        est[1][col] = d[1];
    }
    // M = S E^-1 with S = shift * I
    let det = est[0][0] * est[1][1] - est[0][1] * est[1][0];
    if det.abs() < 1e-12 {
        return [[1.0, 0.0], [0.0, 1.0]];
    }
    let k = shift / det;
    [
        [k * est[1][1], -k * est[0][1]],
        [-k * est[1][0], k * est[0][0]],
    ]
}

/// Coarse levels f = 2, 4, ... down to about 48 px on the long side, template = the mask
/// (or the ROIs' bounding box) dilated so that the moving part's outline is included.
fn build_levels(refimg: &Image, layout: &RoiLayout, mask: Option<&Image>) -> Vec<Level> {
    let (w, h) = (refimg.width, refimg.height);
    let inside = |x: usize, y: usize| -> bool {
        match mask {
            Some(m) => m.at(x, y) > 0.0,
            None => layout
                .rois
                .iter()
                .any(|r| x >= r.x && x < r.x + r.w && y >= r.y && y < r.y + r.h),
        }
    };
    let mut levels = Vec::new();
    // Start at 4x: the fine stage converges from a 4x estimate (~0.1 px), and the 2x level
    // cost a fifth of the frame time. Tiny frames start at 2x.
    let mut f = if w / 4 >= 24 && h / 4 >= 24 { 4 } else { 2 };
    while w / f >= 12 && h / f >= 12 {
        let (lw, lh) = (w / f, h / f);
        let mut img = vec![0.0f32; lw * lh];
        let mut ins = vec![false; lw * lh];
        box_down(&refimg.data, w, f, lw, lh, &mut img);
        for j in 0..lh {
            for i in 0..lw {
                let (cx, cy) = (i * f + f / 2, j * f + f / 2);
                ins[j * lw + i] = inside(cx.min(w - 1), cy.min(h - 1));
            }
        }
        // dilate by 2 coarse pixels to include the outline
        let mut dil = ins.clone();
        for j in 0..lh {
            for i in 0..lw {
                if ins[j * lw + i] {
                    for dj in -2i64..=2 {
                        for di in -2i64..=2 {
                            let (a, b) = (i as i64 + di, j as i64 + dj);
                            if a >= 0 && b >= 0 && (a as usize) < lw && (b as usize) < lh {
                                dil[b as usize * lw + a as usize] = true;
                            }
                        }
                    }
                }
            }
        }
        let mut pts = Vec::new();
        let half = (f as f32 - 1.0) / 2.0;
        for j in 1..lh - 1 {
            for i in 1..lw - 1 {
                if !dil[j * lw + i] {
                    continue;
                }
                let k = j * lw + i;
                let gx = (img[k + 1] - img[k - 1]) / (2.0 * f as f32);
                let gy = (img[k + lw] - img[k - lw]) / (2.0 * f as f32);
                pts.push([
                    i as f32 * f as f32 + half,
                    j as f32 * f as f32 + half,
                    img[k],
                    gx,
                    gy,
                ]);
            }
        }
        levels.push(Level {
            f,
            w: lw,
            h: lh,
            frame: vec![0.0; lw * lh],
            pts,
        });
        if w.max(h) / f <= 48 {
            break;
        }
        f *= 2;
    }
    levels
}

fn box_down(src: &[f32], w: usize, f: usize, lw: usize, lh: usize, out: &mut [f32]) {
    let inv = 1.0 / (f * f) as f32;
    for j in 0..lh {
        for i in 0..lw {
            let mut s = 0.0f32;
            for y in j * f..j * f + f {
                for v in &src[y * w + i * f..y * w + i * f + f] {
                    s += v;
                }
            }
            out[j * lw + i] = s * inv;
        }
    }
}

/// Each level from the one below it (levels double their factor), the first from the frame.
fn build_frame_levels(frame: &Image, levels: &mut [Level]) {
    for k in 0..levels.len() {
        let (below, rest) = levels.split_at_mut(k);
        let l = &mut rest[0];
        match below.last() {
            Some(p) => box_down(&p.frame, p.w, 2, l.w, l.h, &mut l.frame),
            None => box_down(&frame.data, frame.width, l.f, l.w, l.h, &mut l.frame),
        }
    }
}

/// Gauss-Newton rigid fit at each coarse level from the coarsest, starting at `start`.
fn coarse_refine(levels: &[Level], o: [f64; 2], start: Pose, count: usize) -> Option<Pose> {
    let mut pose = start;
    for l in levels[..count].iter().rev() {
        pose = gauss_newton(l, o, pose, 12)?;
    }
    Some(pose)
}

fn gauss_newton(l: &Level, o: [f64; 2], mut pose: Pose, iters: usize) -> Option<Pose> {
    use nalgebra::{Matrix3, Vector3};
    for _ in 0..iters {
        let (s, c) = pose.angle.sin_cos();
        let mut hm = Matrix3::<f64>::zeros();
        let mut b = Vector3::<f64>::zeros();
        let mut used = 0usize;
        for p in &l.pts {
            let (ux, uy) = (p[0] as f64 - o[0], p[1] as f64 - o[1]);
            let x = c * ux + s * uy + o[0] + pose.t[0];
            let y = -s * ux + c * uy + o[1] + pose.t[1];
            let Some(v) = l.sample(x, y) else { continue };
            used += 1;
            let r = (v - p[2]) as f64;
            // frame gradient ~ R * reference gradient
            let (g0, g1) = (p[3] as f64, p[4] as f64);
            let (fx, fy) = (c * g0 + s * g1, -s * g0 + c * g1);
            let da = [-s * ux + c * uy, -c * ux - s * uy];
            let j = Vector3::new(fx * da[0] + fy * da[1], fx, fy);
            hm += j * j.transpose();
            b += j * r;
        }
        if used < 16 {
            return None;
        }
        let delta = hm.cholesky()?.solve(&(-b));
        pose.angle += delta[0];
        pose.t[0] += delta[1];
        pose.t[1] += delta[2];
        if !pose.angle.is_finite() {
            return None;
        }
        if delta[1].abs() + delta[2].abs() + delta[0].abs() * 200.0 < 0.005 * l.f as f64 {
            break;
        }
    }
    Some(pose)
}

/// Exhaustive search at the coarsest level: angles within +/-max_angle in steps of about
/// one coarse pixel at the template's radius, translations over a range that covers a
/// rotation about a pivot up to 1.5 frame sizes away; the pose of least mean squared
/// difference is returned.
fn coarse_search(levels: &[Level], o: [f64; 2], max_angle: f64, size: usize) -> Option<Pose> {
    let l = levels.last()?;
    let radius = l
        .pts
        .iter()
        .map(|p| ((p[0] as f64 - o[0]).powi(2) + (p[1] as f64 - o[1]).powi(2)).sqrt())
        .fold(1.0, f64::max);
    let da = l.f as f64 / radius;
    let na = (max_angle / da).ceil() as i64;
    let trange = (max_angle * 1.5 * size as f64 + 0.05 * size as f64) / l.f as f64;
    let nt = trange.ceil() as i64;
    let mut best = (f64::INFINITY, Pose::default());
    for ia in -na..=na {
        let a = ia as f64 * da;
        let (s, c) = a.sin_cos();
        for iy in -nt..=nt {
            for ix in -nt..=nt {
                let t = [ix as f64 * l.f as f64, iy as f64 * l.f as f64];
                let (mut ssd, mut n) = (0.0f64, 0usize);
                for p in &l.pts {
                    let (ux, uy) = (p[0] as f64 - o[0], p[1] as f64 - o[1]);
                    let x = c * ux + s * uy + o[0] + t[0];
                    let y = -s * ux + c * uy + o[1] + t[1];
                    if let Some(v) = l.sample(x, y) {
                        let r = (v - p[2]) as f64;
                        ssd += r * r;
                        n += 1;
                    }
                }
                // require most of the template to overlap the frame
                if n * 4 >= l.pts.len() * 3 {
                    let m = ssd / n as f64;
                    if m < best.0 {
                        best = (m, Pose { angle: a, t });
                    }
                }
            }
        }
    }
    best.0.is_finite().then_some(best.1)
}

/// Builds the template of one ROI from a (flat-fielded) reference and its filtered planes.
fn make_template(
    refimg: &Image,
    [gx, gy]: [&[f32]; 2],
    [sx, sy]: [&[f32]; 2],
    pp: &[f32],
    r: &crate::roi::Roi,
) -> Template {
    let w = refimg.width;
    let c = r.centre();
    let mut t = Template {
        centre: c,
        offs: Vec::new(),
        refv: Vec::new(),
        gx: Vec::new(),
        gy: Vec::new(),
        refp: Vec::new(),
        px: Vec::new(),
        a: GradSums::default(),
        bias: [[1.0, 0.0], [0.0, 1.0]],
        newton: [[0.0; 2]; 2],
    };
    let mut m = [[0.0f64; 2]; 2];
    for y in r.y..r.y + r.h {
        for x in r.x..r.x + r.w {
            let k = y * w + x;
            t.offs
                .push([(x as f64 - c[0]) as f32, (y as f64 - c[1]) as f32]);
            t.refv.push(refimg.data[k]);
            t.gx.push(gx[k]);
            t.gy.push(gy[k]);
            t.refp.push(pp[k]);
            t.px.push([x as u32, y as u32]);
            let (a, b) = (gx[k] as f64, gy[k] as f64);
            t.a.sxx += a * a;
            t.a.sxy += a * b;
            t.a.syy += b * b;
            t.a.n += 1.0;
            let (u, v) = (sx[k] as f64, sy[k] as f64);
            m[0][0] += a * u;
            m[0][1] += a * v;
            m[1][0] += b * u;
            m[1][1] += b * v;
        }
    }
    let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
    if det.abs() > 1e-12 * (m[0][0].abs() + m[1][1].abs()).powi(2) {
        t.newton = [
            [m[1][1] / det, -m[0][1] / det],
            [-m[1][0] / det, m[0][0] / det],
        ];
    }
    t
}

/// The translation of one ROI's content between `reference` and `frame` by the gradient
/// method, without rotation: `iterative` resamples until the update is below `tol_px`;
/// `thesis` takes one step at the rounded `start` with the linear bias compensation.
/// Returns the translation and the number of steps, or None (ROI left the frame, no
/// texture, or no convergence within `max_iter`).
pub fn track_translation(
    reference: &Image,
    frame: &Image,
    roi: crate::roi::Roi,
    start: [f64; 2],
    mode: Mode,
    tol_px: f64,
    max_iter: usize,
) -> Option<([f64; 2], usize)> {
    let (w, h) = (reference.width, reference.height);
    let (gx, gy) = reference_gradients(reference);
    let (sx, sy) = spline_gradients(&Spline::from_image(reference));
    let pp = filter_separable(&reference.data, w, h, &PREFILTER, &PREFILTER);
    let mut tp = make_template(reference, [&gx, &gy], [&sx, &sy], &pp, &roi);
    tp.a.solve()?;
    match mode {
        Mode::Thesis => {
            tp.bias = calibrate_bias(&tp, &Spline::from_image(reference));
            let framep = Image {
                width: w,
                height: h,
                data: filter_separable(&frame.data, w, h, &PREFILTER, &PREFILTER),
            };
            let t0 = [start[0].round(), start[1].round()];
            let (d, _) = thesis_step(&tp, &framep, t0)?;
            Some(([t0[0] + d[0], t0[1] + d[1]], 1))
        }
        Mode::Iterative => {
            let spline = Spline::from_image(frame);
            let mut t = start;
            for it in 1..=max_iter {
                let (d, _) = refine_step(&tp, &spline, 0.0, t)?;
                t[0] += d[0];
                t[1] += d[1];
                if d[0].abs().max(d[1].abs()) < tol_px {
                    return Some((t, it));
                }
            }
            None
        }
    }
}
