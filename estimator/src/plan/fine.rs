//! The fine stage, the gradient method per ROI: iterative sweeps (B-spline resampling at the
//! ROI's translation and the global rotation, Newton steps) or the thesis's one step with
//! its linear bias compensation.

use super::template::Template;
use super::{FrameEstimate, FrameEstimator, Mode, Pose, Status};
use crate::gradient::GradSums;
use crate::image::Image;
use crate::interp::{LANES, Spline, lane};
use crate::rigid::rotate;
use rayon::prelude::*;

/// Sweeps after which a ROI that still moves by more than [`WANDER_PX`] in one sweep
/// leaves the frame's fit. The fine stage converges in 2-3 sweeps from a start within a
/// pixel; a ROI on structure that fixes its position along one direction only (comb
/// fingers that run out of the ROI, with the static substrate between them: the automatic
/// mask's comb on a 1024x768 calibration, seed 33) slides along it by 0.3-0.5 px a sweep
/// for all 40 sweeps, and the others converge slowly with it (the global angle couples
/// them): 10 of 11 frames ended `not_converged`; with this rule all 11 are ok, max 0.15
/// mdeg (the generator's mask: 0.14).
pub const WANDER_AFTER: usize = 8;

/// See [`WANDER_AFTER`], px (10x the default tolerance).
pub const WANDER_PX: f64 = 1e-3;

/// The ROIs' measured contraction rates stand in for the rates of a frame's first updates
/// for this many fine stages; then they are measured again (every ROI makes at least two
/// updates). All at once: a frame that measures only some ROIs' rates still needs a second
/// sweep, in which the angle's update since the first resamples every ROI (tried in turn,
/// 1/8 a frame: GN steps per ROI 1.41 -> 1.86 at 320x240, 1.13 -> 1.70 at 640x480).
pub const RATE_FRAMES: usize = 8;

impl FrameEstimator {
    /// The fine stage from a coarse pose.
    pub(super) fn fine(&mut self, pose: Pose) -> FrameEstimate {
        // without a confirmation the fine stage always answers
        self.fine_from(pose, None).unwrap_or_else(|| {
            FrameEstimate::failed(Status::NotConverged, "fine stage gave no estimate")
        })
    }

    /// The fine stage from `pose`; with `confirm`, None (nothing measured) as soon as the
    /// first sweep moves any ROI by more than `confirm` px: the pose was not near enough to
    /// start from without the coarse stage (iterative mode only).
    pub(super) fn fine_from(&mut self, pose: Pose, confirm: Option<f64>) -> Option<FrameEstimate> {
        let n = self.templates.len();
        let mut angle = pose.angle;
        for i in 0..n {
            let c = self.templates[i].centre;
            let p = pose.apply(self.o, c);
            self.t[i] = [p[0] - c[0], p[1] - c[1]];
        }
        let mut iterations = 0;
        match self.settings.mode {
            Mode::Thesis => {
                for i in 0..n {
                    let t0 = [self.t[i][0].round(), self.t[i][1].round()];
                    match thesis_step(&self.templates[i], &self.framep, t0) {
                        Some((d, s)) => {
                            self.t[i] = [t0[0] + d[0], t0[1] + d[1]];
                            // sums that solve to the bias-compensated translation, so that
                            // the running window averages what the frame reports
                            self.sums[i] = GradSums {
                                sxt: 0.0,
                                syt: 0.0,
                                ..s
                            }
                            .with_offset(self.t[i]);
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
                self.last_step.iter_mut().for_each(|v| *v = f64::INFINITY);
                let mut last_da = f64::INFINITY;
                // the rates of the first updates, from earlier frames, measured again on
                // every RATE_FRAMES-th fine stage (one later where that frame rechecks the
                // periods)
                if !self.defer_rates {
                    if self.fine_runs.is_multiple_of(RATE_FRAMES) {
                        self.rate.iter_mut().for_each(|r| *r = f64::INFINITY);
                        self.angle_rate = f64::INFINITY;
                    }
                    self.fine_runs += 1;
                }
                let mut converged = false;
                // the angle's effect at the ROI corners
                let lever = self.templates[0]
                    .offs
                    .last()
                    .map_or(32.0, |q| (q[0].abs() + q[1].abs()) as f64);
                let tol = self.settings.tol_px;
                while iterations < self.settings.max_iterations {
                    iterations += 1;
                    // the ROIs of one sweep are independent: in parallel, each with the
                    // same arithmetic whatever the thread count (the max is order-free)
                    let (templates, spline) = (&self.templates, &self.spline);
                    let statics = self.statics.as_deref();
                    let (worst, largest, steps) = (
                        templates.par_iter(),
                        self.t.par_iter_mut(),
                        self.sums.par_iter_mut(),
                        self.valid.par_iter_mut(),
                        (
                            self.done.par_iter_mut(),
                            self.done_angle.par_iter_mut(),
                            self.last_step.par_iter_mut(),
                            self.rate.par_iter_mut(),
                        ),
                    )
                        .into_par_iter()
                        .map(|(tp, t, sums, valid, (done, done_angle, last, rate))| {
                            // A ROI whose error left is below tol, resampled at an angle
                            // that has since moved its corners by less than tol, is
                            // converged: skip.
                            if !*valid || (*done && (angle - *done_angle).abs() * lever < tol) {
                                return (0.0, 0.0, 0);
                            }
                            match refine_step(tp, spline, statics, angle, *t) {
                                // a ROI still moving by WANDER_PX after WANDER_AFTER sweeps
                                // is not converging: it leaves the frame's fit
                                Some((d, _))
                                    if iterations > WANDER_AFTER
                                        && d[0].abs().max(d[1].abs()) > WANDER_PX =>
                                {
                                    *valid = false;
                                    (0.0, 0.0, 1)
                                }
                                Some((d, s)) => {
                                    t[0] += d[0];
                                    t[1] += d[1];
                                    *sums = s;
                                    let m = d[0].abs().max(d[1].abs());
                                    let left = error_left(m, next_rate(m, *last, rate));
                                    *last = m;
                                    *done = left < tol;
                                    *done_angle = angle;
                                    (left, m, 1)
                                }
                                None => {
                                    *valid = false;
                                    (0.0, 0.0, 1)
                                }
                            }
                        })
                        .reduce(
                            || (0.0, 0.0, 0),
                            |a, b| (a.0.max(b.0), a.1.max(b.1), a.2 + b.2),
                        );
                    self.times.roi_steps += steps;
                    // a start is confirmed by the size of its first updates
                    if iterations == 1 && confirm.is_some_and(|c| largest.is_nan() || largest > c) {
                        return None;
                    }
                    // refit the global angle that shapes each ROI's resampling grid
                    let Some(fit) = crate::rigid::fit_rigid_subset(
                        &self.centres,
                        &self.t,
                        &self.weights,
                        &self.valid,
                        self.o,
                    ) else {
                        return Some(FrameEstimate::failed(
                            Status::Untrusted,
                            "fewer than 3 ROIs inside the frame and converging",
                        ));
                    };
                    let step_da = (fit.angle - angle).abs() * lever;
                    let da = error_left(step_da, next_rate(step_da, last_da, &mut self.angle_rate));
                    last_da = step_da;
                    angle = fit.angle;
                    if worst < tol && da < tol {
                        converged = true;
                        break;
                    }
                }
                // sums that solve exactly to each ROI's translation (the fixed point of the
                // weighted residual, not one more Newton step), so the running window
                // averages what the frames report
                for i in 0..n {
                    self.sums[i] = GradSums {
                        sxt: 0.0,
                        syt: 0.0,
                        ..self.sums[i]
                    }
                    .with_offset(self.t[i]);
                }
                if !converged {
                    let mut e = self.finish(iterations);
                    if e.status == Status::Ok {
                        e.status = Status::NotConverged;
                        e.reason = "fine stage did not converge to 1e-4 px";
                    }
                    return Some(e);
                }
            }
        }
        Some(self.finish(iterations))
    }
}

/// The error left after an update of size `step` px at the contraction rate `q`: the
/// a-posteriori bound of a contraction, `step q / (1 - q)`, where the rate is below 1/2;
/// otherwise (no rate known, or no contraction) the step itself. The fine sweeps contract
/// at q ~ 0.001-0.01 (1534x1024 sinusoid, 10th-90th percentile), so a sweep whose update is
/// still 10x the tolerance may already be the last: the stage stops on what is left of the
/// error, not on the size of its last step.
pub(super) fn error_left(step: f64, q: f64) -> f64 {
    if q < 0.5 { step * q / (1.0 - q) } else { step }
}

/// The rate for [`error_left`] after an update of `step` px that followed one of `prev`
/// (infinite: this is the frame's first): measured, `step / prev`, and kept in `rate` for
/// the first updates of the next frames; for a first update the rate kept from an earlier
/// frame (infinite when none, or due to be measured again: see [`RATE_FRAMES`]).
pub(super) fn next_rate(step: f64, prev: f64, rate: &mut f64) -> f64 {
    if prev.is_finite() {
        let q = step / prev;
        if q.is_finite() {
            *rate = q;
        }
        q
    } else {
        *rate
    }
}

/// One Gauss-Newton step of the iterative gradient method for one ROI: the frame resampled
/// at `centre + t + R(angle) q` against the reference. Returns the update of t and the sums
/// (linearised at t), or None if the ROI left the frame.
#[multiversion::multiversion(targets("x86_64+avx2+fma"))]
pub(super) fn refine_step(
    tp: &Template,
    spline: &Spline,
    statics: Option<&Spline>,
    angle: f64,
    t: [f64; 2],
) -> Option<([f64; 2], GradSums)> {
    let (s, c) = angle.sin_cos();
    let at = |q| tp.point(t, (s, c), q);
    // the rotated rectangle is convex: inside at its four corners means inside everywhere
    let (first, last) = (tp.offs[0], tp.offs[tp.offs.len() - 1]);
    for q in [first, last, [first[0], last[1]], [last[0], first[1]]] {
        let [x, y] = at(q);
        if !spline.inside(x, y) {
            return None;
        }
    }
    let (mut bx, mut by) = (0.0f64, 0.0f64);
    for (row, offs) in tp.offs.chunks_exact(tp.cols).enumerate() {
        // along a row the offset grows by one pixel in x: the point moves by (c, -s); the
        // row's weighted residuals summed lane by lane in f32 (a row of at most a few
        // hundred terms), the rows in f64
        let (mut ax, mut ay) = ([0.0f32; LANES], [0.0f32; LANES]);
        tp.residual_blocks(spline, statics, row, at(offs[0]), [c, -s], |k0, m, r| {
            let (gx, gy) = (lane(&tp.gx[k0..k0 + m]), lane(&tp.gy[k0..k0 + m]));
            for j in 0..LANES {
                ax[j] += gx[j] * r[j];
                ay[j] += gy[j] * r[j];
            }
        });
        bx += ax.iter().map(|v| *v as f64).sum::<f64>();
        by += ay.iter().map(|v| *v as f64).sum::<f64>();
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
pub(super) fn thesis_step(
    tp: &Template,
    framep: &Image,
    t0: [f64; 2],
) -> Option<([f64; 2], GradSums)> {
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

#[cfg(test)]
mod tests {
    use super::super::scene::Blobs;
    use super::super::template::{make_template, reference_gradients, spline_gradients};
    use super::*;
    use crate::gradient::{PREFILTER, filter_separable};
    use crate::roi::Roi;

    /// The error left is the contraction's a-posteriori bound once a rate is seen, and the
    /// step itself before (first step, or no contraction).
    #[test]
    fn error_left_is_the_contraction_bound() {
        let left = error_left(1e-3, 0.01);
        assert!((left - 1e-3 * 0.01 / 0.99).abs() < 1e-18, "{left}");
        // a geometric sequence: the bound is the exact sum of the steps still to come
        let (q, step) = (0.2f64, 0.05);
        let rest: f64 = (1..200).map(|k| step * q.powi(k)).sum();
        assert!((error_left(step, q) - rest).abs() < 1e-15);
        assert_eq!(error_left(1e-3, f64::INFINITY), 1e-3);
        assert_eq!(error_left(1e-3, 0.7), 1e-3);
        assert!(error_left(f64::NAN, 0.01).is_nan());
    }

    /// A measured rate is used and kept; a first update uses the kept one.
    #[test]
    fn next_rate_measures_keeps_and_reuses() {
        let mut kept = f64::INFINITY;
        // a frame's first update, no rate kept: none
        assert_eq!(next_rate(1e-2, f64::INFINITY, &mut kept), f64::INFINITY);
        // its second: measured and kept
        assert_eq!(next_rate(1e-4, 1e-2, &mut kept), 0.01);
        assert_eq!(kept, 0.01);
        // the next frame's first update uses it
        assert_eq!(next_rate(5e-3, f64::INFINITY, &mut kept), 0.01);
        // 0/0 measures nothing
        assert!(next_rate(0.0, 0.0, &mut kept).is_nan());
        assert_eq!(kept, 0.01);
    }

    /// Newton steps of one ROI converge on a translated scene from a start 0.4 px off.
    #[test]
    fn refine_steps_converge_to_the_translation() {
        let (w, h) = (160, 160);
        let o = [79.5, 79.5];
        let scene = Blobs::new(w, h, 300, 5);
        let reference = scene.render(w, h, o, Pose::default());
        let truth = [0.37, -1.21];
        let frame = scene.render(
            w,
            h,
            o,
            Pose {
                angle: 0.0,
                t: truth,
            },
        );
        let (gx, gy) = reference_gradients(&reference);
        let ref_spline = Spline::from_image(&reference);
        let (sx, sy) = spline_gradients(&ref_spline);
        let pp = filter_separable(&reference.data, w, h, &PREFILTER, &PREFILTER);
        let roi = Roi {
            x: 48,
            y: 48,
            w: 64,
            h: 64,
        };
        let tp = make_template(&reference, [&gx, &gy], [&sx, &sy], &pp, &roi);
        let spline = Spline::from_image(&frame);
        let mut t = [truth[0] - 0.4, truth[1] + 0.4];
        let mut steps = 0;
        loop {
            let (d, _) = refine_step(&tp, &spline, None, 0.0, t).expect("inside the frame");
            t = [t[0] + d[0], t[1] + d[1]];
            steps += 1;
            if d[0].abs().max(d[1].abs()) < 1e-5 || steps == 20 {
                break;
            }
        }
        assert!(steps < 10, "{steps} steps");
        assert!(
            (t[0] - truth[0]).abs() < 2e-3 && (t[1] - truth[1]).abs() < 2e-3,
            "{t:?} vs {truth:?}"
        );
        // a ROI pushed out of the frame is refused, not extrapolated
        assert!(refine_step(&tp, &spline, None, 0.0, [100.0, 0.0]).is_none());
    }
}
