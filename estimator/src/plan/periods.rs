//! Periodic structure: a perforated plate's etch-hole grid and its comb repeat, so a pose
//! shifted by one period can fit a frame almost as well as the true one, and the
//! coarse-to-fine fit can lock onto a neighbouring period without any residual telling.
//!
//! At plan time [`find_periods`] measures the reference's self-similarity over the ROIs at
//! every integer shift within a radius and keeps the shifts where the ROIs look alike (local
//! minima of the mean squared difference well below its median): the candidate periods. Per
//! frame, [`Hypotheses::check`] compares the converged pose with the pose shifted by each
//! period, at full resolution over every ROI, through the frame's spline. Each hypothesis's
//! sum of squared residuals is taken after one linear (Gauss-Newton) translation step, so a
//! period known to a fraction of a pixel still scores as well as it can. What tells the
//! periods apart is the non-periodic content: grain, specks, defects, the outline.
//!
//! Decision, with `var_r` the residual variance per pixel at the estimate (noise of both
//! images, `2 sigma^2`), `n` the pixels compared and `D` the excess squared residual of a
//! period hypothesis over the estimate. With `d` the difference between the two periods'
//! content, `E[D] = sum d^2` and `Var[D] = 4 var_r sum d^2 + 3 n var_r^2`: the second term is
//! the noise of D when the periods are alike (d = 0; the frame's noise enters the two sums at
//! different pixels). So `z = D / sqrt(4 var_r D + 3 n var_r^2)`. D < 0 beyond that noise (a
//! neighbouring period fits better): the fit locked onto the wrong period and restarts
//! there. z below [`AMBIGUITY_Z`]: the periods cannot be told apart, the frame is
//! `ambiguous`.

use super::template::Template;
use crate::image::Image;
use crate::interp::Spline;
use crate::rigid::rotate;
use rayon::prelude::*;

/// Separation (in noise standard deviations) below which two periods are not told apart.
/// 5 sigma: with a handful of candidate periods per frame and frames by the million, a
/// false `ok` from noise alone stays below one in a million frames.
pub const AMBIGUITY_Z: f64 = 5.0;

/// Most candidate periods kept (the strongest self-similarities).
const MAX_PERIODS: usize = 8;

/// A shift is a candidate period when its mean squared difference is below this fraction
/// of the median over all shifts.
const ALIKE: f64 = 0.35;

/// Every STRIDE-th ROI row (whole rows: a sixteenth of the pixels, read as contiguous
/// lines) enters the per-frame check: the periods' separation z grows as the square root
/// of the pixels compared, and on the project's recordings it is 50-100 at every second
/// pixel, so a sixteenth of them (z 17.6 or more) keeps a wide margin over [`AMBIGUITY_Z`] at
/// an eighth of the cost.
const STRIDE: usize = 16;

/// Shifts closer than this to zero are the peak of the autocorrelation itself, not a period.
const MIN_PERIOD_PX: f64 = 4.0;

/// The candidate periods of a reference (shifts of the content, px, reference axes).
pub(super) fn find_periods(refimg: &Image, templates: &[Template], radius: usize) -> Vec<[f64; 2]> {
    let (w, h) = (refimg.width as i64, refimg.height as i64);
    let r = radius as i64;
    let side = (2 * r + 1) as usize;
    // ROI pixels on a stride-2 grid (a quarter of them: plenty for a mean)
    let mut pts: Vec<(i64, i64, f32)> = Vec::new();
    for tp in templates {
        for (k, p) in tp.px.iter().enumerate() {
            if p[0] % 2 == 0 && p[1] % 2 == 0 {
                pts.push((p[0] as i64, p[1] as i64, tp.refv[k]));
            }
        }
    }
    if pts.is_empty() {
        return Vec::new();
    }
    let mut s = vec![f64::NAN; side * side];
    // one row of shifts per task (each shift's sum in the same order on any thread)
    s.par_chunks_mut(side).enumerate().for_each(|(j, row)| {
        let dy = j as i64 - r;
        for dx in -r..=r {
            let (mut acc, mut n) = (0.0f64, 0usize);
            for &(x, y, v) in &pts {
                let (u, q) = (x + dx, y + dy);
                if u >= 0 && q >= 0 && u < w && q < h {
                    let d = (refimg.data[(q * w + u) as usize] - v) as f64;
                    acc += d * d;
                    n += 1;
                }
            }
            if n * 2 >= pts.len() {
                row[(dx + r) as usize] = acc / n as f64;
            }
        }
    });
    let mut finite: Vec<f64> = s.iter().copied().filter(|v| v.is_finite()).collect();
    if finite.is_empty() {
        return Vec::new();
    }
    finite.sort_by(f64::total_cmp);
    let median = finite[finite.len() / 2];
    let at = |i: i64, j: i64| -> f64 {
        if i < 0 || j < 0 || i >= side as i64 || j >= side as i64 {
            f64::NAN
        } else {
            s[j as usize * side + i as usize]
        }
    };
    let mut found: Vec<(f64, [f64; 2])> = Vec::new();
    for j in 1..side as i64 - 1 {
        for i in 1..side as i64 - 1 {
            let v = at(i, j);
            let (dx, dy) = ((i - r) as f64, (j - r) as f64);
            if !v.is_finite() || v > ALIKE * median || dx.hypot(dy) < MIN_PERIOD_PX {
                continue;
            }
            let mut minimum = true;
            for (a, b) in [
                (-1, -1),
                (0, -1),
                (1, -1),
                (-1, 0),
                (1, 0),
                (-1, 1),
                (0, 1),
                (1, 1),
            ] {
                let u = at(i + a, j + b);
                if u.is_finite() && u < v {
                    minimum = false;
                }
            }
            if !minimum {
                continue;
            }
            // sub-pixel position: a parabola through the neighbours on each axis
            let sub = |m: f64, c: f64, p: f64| {
                let den = m - 2.0 * c + p;
                if den > 0.0 && m.is_finite() && p.is_finite() {
                    (0.5 * (m - p) / den).clamp(-0.5, 0.5)
                } else {
                    0.0
                }
            };
            let ox = sub(at(i - 1, j), v, at(i + 1, j));
            let oy = sub(at(i, j - 1), v, at(i, j + 1));
            found.push((v, [dx + ox, dy + oy]));
        }
    }
    found.sort_by(|a, b| a.0.total_cmp(&b.0));
    found.truncate(MAX_PERIODS);
    found.into_iter().map(|(_, d)| d).collect()
}

/// The outcome of the period check of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Verdict {
    /// Every candidate period fits clearly worse than the estimate (smallest z given).
    Distinct(f64),
    /// A candidate fits about as well: the smallest z.
    Ambiguous(f64),
    /// The candidate shift (frame axes, px) fits better: restart from the estimate + it.
    Better([f64; 2]),
}

/// Sum of squared residuals over every STRIDE-th pixel of the ROIs at translations `t` (with
/// `extra` added to each) and rotation `angle`, after one linear translation step; with
/// the number of pixels. None when a ROI leaves the frame.
fn ssd_after_step(
    templates: &[Template],
    spline: &Spline,
    statics: Option<&Spline>,
    angle: f64,
    t: &[[f64; 2]],
    valid: &[bool],
    extra: [f64; 2],
) -> Option<(f64, usize)> {
    let (s, c) = angle.sin_cos();
    let (mut ss, mut bx, mut by) = (0.0f64, 0.0f64, 0.0f64);
    let (mut axx, mut axy, mut ayy) = (0.0f64, 0.0f64, 0.0f64);
    let mut n = 0usize;
    for (i, tp) in templates.iter().enumerate() {
        if !valid[i] {
            continue;
        }
        let ti = [t[i][0] + extra[0], t[i][1] + extra[1]];
        let at = |q| tp.point(ti, (s, c), q);
        // every STRIDE-th row of the ROI, whole: contiguous lines of points
        for row in (0..tp.offs.len() / tp.cols).step_by(STRIDE) {
            let k0 = row * tp.cols;
            let (p0, p1) = (at(tp.offs[k0]), at(tp.offs[k0 + tp.cols - 1]));
            if !spline.inside(p0[0], p0[1]) || !spline.inside(p1[0], p1[1]) {
                return None;
            }
            tp.residuals_line(spline, statics, row, p0, [c, -s], |k, r| {
                let r = r as f64;
                let (gx, gy) = (tp.gx[k] as f64, tp.gy[k] as f64);
                ss += r * r;
                bx += gx * r;
                by += gy * r;
                axx += gx * gx;
                axy += gx * gy;
                ayy += gy * gy;
                n += 1;
            });
        }
    }
    let det = axx * ayy - axy * axy;
    if n == 0 || det <= 0.0 {
        return None;
    }
    // least squares over a translation: the drop is b^T A^-1 b
    let drop = (ayy * bx * bx - 2.0 * axy * bx * by + axx * by * by) / det;
    Some(((ss - drop).max(0.0), n))
}

/// Checks the converged per-ROI translations `t` (rotation `angle`) against every period.
pub(super) fn check(
    periods: &[[f64; 2]],
    templates: &[Template],
    spline: &Spline,
    statics: Option<&Spline>,
    angle: f64,
    t: &[[f64; 2]],
    valid: &[bool],
) -> Verdict {
    let Some((s0, n)) = ssd_after_step(templates, spline, statics, angle, t, valid, [0.0, 0.0])
    else {
        return Verdict::Distinct(f64::INFINITY);
    };
    let var_r = (s0 / n as f64).max(1e-12);
    let mut worst_z = f64::INFINITY;
    let mut better: Option<(f64, [f64; 2])> = None;
    // one hypothesis per period, independent of each other: in parallel; the verdict is
    // then taken in the periods' order
    let mut fits = [None; MAX_PERIODS];
    let fits = &mut fits[..periods.len().min(MAX_PERIODS)];
    fits.par_iter_mut().zip(periods).for_each(|(f, p)| {
        // a period of the content in reference axes moves with the plate's rotation
        let d = rotate(angle, *p);
        *f = ssd_after_step(templates, spline, statics, angle, t, valid, d).map(|(sj, _)| (sj, d));
    });
    for &(sj, d) in fits.iter().flatten() {
        // (a hypothesis that leaves the frame cannot be the pose)
        let excess = sj - s0;
        let z = excess / (4.0 * var_r * excess.abs() + 3.0 * n as f64 * var_r * var_r).sqrt();
        if z < -AMBIGUITY_Z {
            if better.is_none_or(|(e, _)| excess < e) {
                better = Some((excess, d));
            }
            continue;
        }
        worst_z = worst_z.min(z);
    }
    if let Some((_, d)) = better {
        return Verdict::Better(d);
    }
    if worst_z < AMBIGUITY_Z {
        Verdict::Ambiguous(worst_z)
    } else {
        Verdict::Distinct(worst_z)
    }
}
