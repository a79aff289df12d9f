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
/// an eighth of the cost. A frame found ambiguous so is checked again on every row
/// ([`check`]'s `every_row`), which has 4x the z: a plate with little non-periodic content
/// (the generator's wide periodic plate at 800x600, seed 5: 3 of 11 frames) is told apart
/// there.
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
#[allow(clippy::too_many_arguments)]
fn ssd_after_step(
    templates: &[Template],
    spline: &Spline,
    statics: Option<&Spline>,
    angle: f64,
    t: &[[f64; 2]],
    valid: &[bool],
    extra: [f64; 2],
    stride: usize,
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
        for row in (0..tp.offs.len() / tp.cols).step_by(stride) {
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

/// Most hypotheses one check scores (the lattice of [`lattice`] is cut to the nearest).
pub(super) const MAX_HYPOTHESES: usize = 256;

/// The shifts to test against an estimate that may have slipped by up to `reach` px: every
/// combination `i p1 + j p2` of the two shortest independent candidate periods within
/// `reach` (at least the candidates themselves), nearest first, into `out` (cleared; at
/// most [`MAX_HYPOTHESES`], the reach shrunk to fit). The coarse stage can land several periods off when the plate
/// moved far since the warm start (the generator's wide periodic plate at 800x600: 5 hole
/// pitches along the rows and 1 across, 68 px), where the nearest periods are as wrong as
/// the estimate and only the true lattice point fits.
pub(super) fn lattice(periods: &[[f64; 2]], reach: f64, out: &mut Vec<[f64; 2]>) {
    out.clear();
    let norm = |p: &[f64; 2]| p[0].hypot(p[1]);
    let Some(p1) = periods
        .iter()
        .copied()
        .min_by(|a, b| norm(a).total_cmp(&norm(b)))
    else {
        return;
    };
    // the shortest one not along p1 (a comb alone has one direction)
    let p2 = periods
        .iter()
        .copied()
        .filter(|p| (p1[0] * p[1] - p1[1] * p[0]).abs() > 0.3 * norm(&p1) * norm(p))
        .min_by(|a, b| norm(a).total_cmp(&norm(b)));
    let reach = periods.iter().map(norm).fold(reach, f64::max);
    // about pi reach^2 / cell lattice points (2 reach / |p1| along a comb): the nearest fit
    let cell = p2.map(|p| (p1[0] * p[1] - p1[1] * p[0]).abs());
    let room = 0.8 * (MAX_HYPOTHESES - periods.len()) as f64;
    let reach = match cell {
        Some(a) => reach.min((room * a / std::f64::consts::PI).sqrt()),
        None => reach.min(0.5 * room * norm(&p1)),
    };
    let n1 = (reach / norm(&p1)).ceil() as i64 + 1;
    let n2 = p2.map_or(0, |p| (reach / norm(&p)).ceil() as i64 + 1);
    let q2 = p2.unwrap_or([0.0; 2]);
    for i in -n1..=n1 {
        for j in -n2..=n2 {
            let d = [
                i as f64 * p1[0] + j as f64 * q2[0],
                j as f64 * q2[1] + i as f64 * p1[1],
            ];
            if (i, j) != (0, 0) && norm(&d) <= reach + 1e-9 && out.len() < MAX_HYPOTHESES {
                out.push(d);
            }
        }
    }
    // the candidates themselves, where the lattice does not hold them (a period that is
    // not a lattice point: two structures of different pitch)
    for p in periods {
        if !out.iter().any(|d| (d[0] - p[0]).hypot(d[1] - p[1]) < 0.5) && out.len() < MAX_HYPOTHESES
        {
            out.push(*p);
        }
    }
    out.sort_by(|a, b| norm(a).total_cmp(&norm(b)));
}

/// Checks the converged per-ROI translations `t` (rotation `angle`) against every shift in
/// `shifts` (reference axes; `fits` is scratch of at least their length).
#[allow(clippy::too_many_arguments)]
pub(super) fn check(
    shifts: &[[f64; 2]],
    fits: &mut [Option<(f64, [f64; 2])>],
    templates: &[Template],
    spline: &Spline,
    statics: Option<&Spline>,
    angle: f64,
    t: &[[f64; 2]],
    valid: &[bool],
    every_row: bool,
) -> Verdict {
    let stride = if every_row { 1 } else { STRIDE };
    let Some((s0, n)) = ssd_after_step(
        templates,
        spline,
        statics,
        angle,
        t,
        valid,
        [0.0, 0.0],
        stride,
    ) else {
        return Verdict::Distinct(f64::INFINITY);
    };
    let var_r = (s0 / n as f64).max(1e-12);
    let mut worst_z = f64::INFINITY;
    let mut better: Option<(f64, [f64; 2])> = None;
    // one hypothesis per shift, independent of each other: in parallel; the verdict is
    // then taken in the shifts' order
    let fits = &mut fits[..shifts.len()];
    fits.par_iter_mut().zip(shifts).for_each(|(f, p)| {
        // a period of the content in reference axes moves with the plate's rotation
        let d = rotate(angle, *p);
        *f = ssd_after_step(templates, spline, statics, angle, t, valid, d, stride)
            .map(|(sj, _)| (sj, d));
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

#[cfg(test)]
mod tests {
    use super::*;

    fn has(out: &[[f64; 2]], p: [f64; 2]) -> bool {
        out.iter().any(|d| (d[0] - p[0]).hypot(d[1] - p[1]) < 1e-9)
    }

    /// The lattice of a hole grid within a reach: every combination of the two shortest
    /// independent periods out to the reach, nearest first, never the zero shift.
    #[test]
    fn lattice_holds_every_combination_within_the_reach_nearest_first() {
        let (p1, p2) = ([13.3, 0.4], [-0.3, 13.1]);
        let candidates = [p1, p2, [p1[0] + p2[0], p1[1] + p2[1]], [-p1[0], -p1[1]]];
        let mut out = Vec::with_capacity(MAX_HYPOTHESES);
        lattice(&candidates, 70.0, &mut out);
        // (5, 1) pitches: the slip seen on the wide periodic plate at 800x600
        let far = [5.0 * p1[0] + p2[0], 5.0 * p1[1] + p2[1]];
        assert!(has(&out, far), "{far:?} missing");
        assert!(has(&out, [-2.0 * p2[0], -2.0 * p2[1]]));
        assert!(!has(&out, [0.0, 0.0]));
        let norms: Vec<f64> = out.iter().map(|d| d[0].hypot(d[1])).collect();
        assert!(norms.windows(2).all(|w| w[0] <= w[1]), "not nearest first");
        assert!(norms.iter().all(|n| *n <= 70.0 + 1e-9));
        // about pi r^2 / cell points
        let expected = std::f64::consts::PI * 70.0 * 70.0 / (13.3 * 13.1);
        assert!(
            (out.len() as f64 - expected).abs() < 0.15 * expected,
            "{}",
            out.len()
        );
        // a reach below the candidates' own still holds them
        lattice(&candidates, 0.0, &mut out);
        for c in candidates {
            assert!(has(&out, c), "{c:?} missing at reach 0");
        }
    }

    /// A comb alone repeats along one direction; a huge reach is cut to the nearest
    /// MAX_HYPOTHESES; no periods, no shifts.
    #[test]
    fn lattice_of_a_comb_and_its_limits() {
        let mut out = Vec::with_capacity(MAX_HYPOTHESES);
        lattice(&[[9.0, 0.0], [-9.0, 0.0]], 40.0, &mut out);
        assert_eq!(out.len(), 8, "{out:?}");
        assert!(out.iter().all(|d| d[1] == 0.0));
        lattice(&[[9.0, 0.0], [0.0, 9.0]], 1e6, &mut out);
        assert!(out.len() <= MAX_HYPOTHESES && out.len() > MAX_HYPOTHESES / 2);
        lattice(&[], 50.0, &mut out);
        assert!(out.is_empty());
    }
}
