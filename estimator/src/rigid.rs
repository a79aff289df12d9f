//! Rigid rotation and translation from the translations of many ROIs.
//!
//! - [`thesis_lsq`]: the thesis's closed forms, eq. 4.12-4.16 (unweighted) and 4.19-4.23
//!   (weights 1/sigma_f^2), small-angle model, in the thesis's own sign (see below).
//! - [`fit_rigid`]: beyond the thesis, the exact weighted rigid fit (2-D Procrustes, no
//!   small-angle approximation, so +/-5 degrees stays accurate), the translation of a stated
//!   reference point, the rms residual, an honest standard error, and outlier rejection.
//!
//! Sign: the thesis writes the model as `x2 = x1 - theta y1 + xs, y2 = theta x1 + y1 + ys`.
//! In microvision's convention (y down, a > 0 counter-clockwise on screen) a small rotation
//! moves a point by `dx = a (y - py)`, `dy = -a (x - px)`, so `a = -theta`.

/// Result of the thesis's least-squares estimator, in the thesis's sign.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThesisLsq {
    /// Rotation, radians, thesis sign (a = -theta).
    pub theta: f64,
    pub xs: f64,
    pub ys: f64,
    /// Squared error E (eq. 4.15 / 4.22).
    pub e: f64,
    /// E_rms = sqrt(E / N) (eq. 4.16 / 4.23).
    pub rms: f64,
}

/// Eq. 4.19-4.23 with weights `w` (all 1 gives eq. 4.12-4.16). `c` are ROI centres
/// (x_i1, y_i1), `d` their translations (dx_i, dy_i).
pub fn thesis_lsq(c: &[[f64; 2]], d: &[[f64; 2]], w: &[f64]) -> Option<ThesisLsq> {
    let n = c.len();
    if n < 2 || d.len() != n || w.len() != n {
        return None;
    }
    let (mut s, mut sx, mut sy, mut sxx, mut syy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let (mut sdx, mut sdy, mut sdxy, mut sdyx, mut sdx2, mut sdy2) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for i in 0..n {
        let (x, y) = (c[i][0], c[i][1]);
        let (dx, dy) = (d[i][0], d[i][1]);
        let wi = w[i];
        s += wi;
        sx += wi * x;
        sy += wi * y;
        sxx += wi * x * x;
        syy += wi * y * y;
        sdx += wi * dx;
        sdy += wi * dy;
        sdxy += wi * dx * y;
        sdyx += wi * dy * x;
        sdx2 += wi * dx * dx;
        sdy2 += wi * dy * dy;
    }
    let den = sy * sy - s * syy + sx * sx - s * sxx;
    if den == 0.0 || !den.is_finite() {
        return None;
    }
    let theta = (s * sdxy - sdx * sy - s * sdyx + sdy * sx) / den; // 4.12 / 4.19
    let xs = (sdx + theta * sy) / s; // 4.13 / 4.20
    let ys = (sdy - theta * sx) / s; // 4.14 / 4.21
    let e = sdx2 + sdy2 + s * (xs * xs + ys * ys) + theta * theta * (sxx + syy)
        - 2.0 * xs * sdx
        - 2.0 * ys * sdy
        + 2.0 * theta * (sdxy - xs * sy - sdyx + ys * sx); // 4.15 / 4.22
    Some(ThesisLsq {
        theta,
        xs,
        ys,
        e,
        rms: (e.max(0.0) / n as f64).sqrt(),
    })
}

/// An exact rigid fit: the map `p -> R(a) (p - o) + o + t` in microvision's convention.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidFit {
    /// Rotation, radians, counter-clockwise on screen positive.
    pub angle: f64,
    /// Standard error of the angle, radians (from the residuals and the ROI geometry).
    pub angle_se: f64,
    /// Translation of the reference point o.
    pub t: [f64; 2],
    /// Standard error of each translation component, px.
    pub t_se: f64,
    /// Unweighted rms residual of the used ROIs, px.
    pub rms: f64,
    pub used: usize,
    pub rejected: usize,
}

/// The factor that widens a standard error whose scale was estimated with `dof` degrees of
/// freedom, so that the estimate lies within 1.96 of it as often as a Student-t variable
/// lies within its 97.5 % quantile (95 %): `t(0.975, dof) / 1.96`, from the Cornish-Fisher
/// expansion of the t quantile in `1 / dof` to its fourth term (within 0.2 % of the tables
/// from 3 degrees of freedom up). A rigid fit on 3 ROIs has 3 degrees of freedom: its plain
/// SE covers the error within 2 SE only 86 % of the time, and the factor is 1.61; on 16
/// ROIs (29) it is 1.04. Measured without it on the wide plate without a mask at 960x540 (seed 102): frames
/// `ok` on 3 ROIs with errors of 2.8 of their SEs.
pub fn small_sample_widening(dof: usize) -> f64 {
    if dof == 0 {
        return f64::INFINITY;
    }
    let (z, n) = (1.959_963_984_540_054_f64, dof as f64);
    let (z3, z5, z7, z9) = (z.powi(3), z.powi(5), z.powi(7), z.powi(9));
    let t = z
        + (z3 + z) / (4.0 * n)
        + (5.0 * z5 + 16.0 * z3 + 3.0 * z) / (96.0 * n.powi(2))
        + (3.0 * z7 + 19.0 * z5 + 17.0 * z3 - 15.0 * z) / (384.0 * n.powi(3))
        + (79.0 * z9 + 776.0 * z7 + 1482.0 * z5 - 1920.0 * z3 - 945.0 * z) / (92160.0 * n.powi(4));
    t / z
}

/// A standard error of a fit on `rois` ROIs without its [`small_sample_widening`]: the
/// scale's own uncertainty averages out where many frames' errors are pooled (a cycle's
/// harmonics propagate 16 frames' SEs: their scales rest on 16 times the degrees of
/// freedom), so the propagation takes the plain SEs. (With the widened ones the p-p SE of
/// a run on 5 ROIs grew by 21 %, and a 1 % p-p drop no longer raised its alarm within 5
/// cycles.)
pub fn unwidened_se(se: f64, rois: usize) -> f64 {
    if rois < 2 {
        return se;
    }
    se / small_sample_widening(2 * rois - 3)
}

/// Applies rotation `a` (microvision convention) to a vector.
#[inline]
pub fn rotate(a: f64, v: [f64; 2]) -> [f64; 2] {
    let (s, c) = a.sin_cos();
    [c * v[0] + s * v[1], -s * v[0] + c * v[1]]
}

/// Weighted exact rigid fit of `c[i] -> c[i] + d[i]` over the ROIs with `keep[i]`; the
/// translation is reported for the reference point `o`. Returns None with fewer than 3 ROIs.
pub fn fit_rigid_subset(
    c: &[[f64; 2]],
    d: &[[f64; 2]],
    w: &[f64],
    keep: &[bool],
    o: [f64; 2],
) -> Option<RigidFit> {
    let (mut sw, mut cx, mut cy, mut qx, mut qy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let mut used = 0;
    for i in 0..c.len() {
        if !keep[i] {
            continue;
        }
        used += 1;
        sw += w[i];
        cx += w[i] * c[i][0];
        cy += w[i] * c[i][1];
        qx += w[i] * (c[i][0] + d[i][0]);
        qy += w[i] * (c[i][1] + d[i][1]);
    }
    if used < 3 || sw <= 0.0 {
        return None;
    }
    let (cx, cy, qx, qy) = (cx / sw, cy / sw, qx / sw, qy / sw);
    let (mut sdot, mut scross, mut suu) = (0.0, 0.0, 0.0);
    for i in 0..c.len() {
        if !keep[i] {
            continue;
        }
        let (ux, uy) = (c[i][0] - cx, c[i][1] - cy);
        let (vx, vy) = (c[i][0] + d[i][0] - qx, c[i][1] + d[i][1] - qy);
        sdot += w[i] * (ux * vx + uy * vy);
        scross += w[i] * (vx * uy - vy * ux);
        suu += w[i] * (ux * ux + uy * uy);
    }
    let angle = scross.atan2(sdot);
    // residuals
    let (mut sw_e2, mut e2) = (0.0, 0.0);
    for i in 0..c.len() {
        if !keep[i] {
            continue;
        }
        let r = rotate(angle, [c[i][0] - cx, c[i][1] - cy]);
        let ex = c[i][0] + d[i][0] - (r[0] + qx);
        let ey = c[i][1] + d[i][1] - (r[1] + qy);
        sw_e2 += w[i] * (ex * ex + ey * ey);
        e2 += ex * ex + ey * ey;
    }
    // k = variance per component of a unit-weight ROI; 2N observations, 3 parameters;
    // widened for the scale's own uncertainty when the ROIs are few
    let dof = 2 * used - 3;
    let k = sw_e2 / dof as f64 * small_sample_widening(dof).powi(2);
    let angle_se = (k / suu).sqrt();
    let ro = rotate(angle, [o[0] - cx, o[1] - cy]);
    let t = [ro[0] + qx - o[0], ro[1] + qy - o[1]];
    let lever2 = (o[0] - cx).powi(2) + (o[1] - cy).powi(2);
    let t_se = (k / sw + angle_se * angle_se * lever2).sqrt();
    Some(RigidFit {
        angle,
        angle_se,
        t,
        t_se,
        rms: (e2 / used as f64).sqrt(),
        used,
        rejected: 0,
    })
}

/// The largest set of ROIs that one rigid motion explains: every pair of `valid` ROIs (centres
/// `c`, translations `d`) at least `min_sep_px` apart proposes the motion that takes both
/// where they were measured, and each proposal counts the valid ROIs it places within
/// `tol_px` of their measured positions; the first proposal with the most wins. `out`
/// receives its members (false where none has 2). Returns their count. For frames whose
/// ROIs disagree because groups of them locked onto different periods of a repeating
/// structure: a group agrees within a fraction of a pixel, two groups differ by a period.
pub fn consensus(
    c: &[[f64; 2]],
    d: &[[f64; 2]],
    valid: &[bool],
    tol_px: f64,
    min_sep_px: f64,
    out: &mut Vec<bool>,
) -> usize {
    let n = c.len();
    let idx: Vec<usize> = (0..n).filter(|&i| valid[i]).collect();
    let at = |i: usize| [c[i][0] + d[i][0], c[i][1] + d[i][1]];
    let angle_of = |v: [f64; 2]| v[1].atan2(v[0]);
    let mut best: Option<(usize, f64, [f64; 2], [f64; 2])> = None;
    for (a, &i) in idx.iter().enumerate() {
        for &j in &idx[a + 1..] {
            let d0 = [c[j][0] - c[i][0], c[j][1] - c[i][1]];
            if d0[0].hypot(d0[1]) < min_sep_px {
                continue;
            }
            let (pi, pj) = (at(i), at(j));
            let d1 = [pj[0] - pi[0], pj[1] - pi[1]];
            // `rotate` turns by -angle in the atan2 sense
            let angle = angle_of(d0) - angle_of(d1);
            // the motion: q -> rotate(angle, q - c_i) + p_i
            let count = idx
                .iter()
                .filter(|&&k| {
                    let r = rotate(angle, [c[k][0] - c[i][0], c[k][1] - c[i][1]]);
                    let p = at(k);
                    (r[0] + pi[0] - p[0]).hypot(r[1] + pi[1] - p[1]) <= tol_px
                })
                .count();
            if best.is_none_or(|b| count > b.0) {
                best = Some((count, angle, c[i], pi));
            }
        }
    }
    out.clear();
    out.resize(n, false);
    let Some((count, angle, ci, pi)) = best else {
        return 0;
    };
    for &k in &idx {
        let r = rotate(angle, [c[k][0] - ci[0], c[k][1] - ci[1]]);
        let p = at(k);
        out[k] = (r[0] + pi[0] - p[0]).hypot(r[1] + pi[1] - p[1]) <= tol_px;
    }
    count
}

/// The angle of [`fit_rigid_subset`] with each kept ROI left out in turn: `out[i]` for a
/// kept ROI `i` (the full fit's angle for the others, and for all when fewer than 4 are
/// kept). O(1) per ROI from the fit's moments. These are the delete-one jackknife's
/// replicates: [`crate::cycle`] turns them into the standard errors of a cycle's harmonics
/// that also cover the errors a ROI makes alike in every frame. Returns the full angle.
pub fn leave_one_out_angles(
    c: &[[f64; 2]],
    d: &[[f64; 2]],
    w: &[f64],
    keep: &[bool],
    out: &mut [f64],
) -> Option<f64> {
    // moments about the kept centres' mean, so that no large coordinate cancels
    let used = keep.iter().filter(|&&k| k).count();
    if used < 3 {
        return None;
    }
    let mut p0 = [0.0; 2];
    for i in (0..c.len()).filter(|&i| keep[i]) {
        p0[0] += c[i][0] / used as f64;
        p0[1] += c[i][1] / used as f64;
    }
    // per ROI: w, w u, w v, w (u . v), w (v x u) with u = c - p0, v = u + d
    let term = |i: usize| {
        let u = [c[i][0] - p0[0], c[i][1] - p0[1]];
        let v = [u[0] + d[i][0], u[1] + d[i][1]];
        let wi = w[i];
        [
            wi,
            wi * u[0],
            wi * u[1],
            wi * v[0],
            wi * v[1],
            wi * (u[0] * v[0] + u[1] * v[1]),
            wi * (v[0] * u[1] - v[1] * u[0]),
        ]
    };
    let mut sum = [0.0f64; 7];
    for i in (0..c.len()).filter(|&i| keep[i]) {
        for (s, t) in sum.iter_mut().zip(term(i)) {
            *s += t;
        }
    }
    let angle = |m: &[f64; 7]| {
        let [sw, ux, uy, vx, vy, dot, cross] = *m;
        let sdot = dot - (ux * vx + uy * vy) / sw;
        let scross = cross - (vx * uy - vy * ux) / sw;
        scross.atan2(sdot)
    };
    let full = angle(&sum);
    for i in 0..c.len() {
        out[i] = full;
        if keep[i] && used > 3 {
            let t = term(i);
            let mut m = sum;
            for (s, t) in m.iter_mut().zip(t) {
                *s -= t;
            }
            if m[0] > 0.0 {
                out[i] = angle(&m);
            }
        }
    }
    Some(full)
}

/// When a ROI counts as an outlier of the rigid fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OutlierRule {
    /// Residual above this many times the median residual ...
    pub k: f64,
    /// ... and above this many pixels.
    pub floor_px: f64,
}

/// [`fit_rigid_subset`] over all ROIs with `valid[i]`, rejecting outliers one at a time: a
/// ROI whose residual exceeds `k_outlier` times the median residual (and `floor_px`) is
/// dropped and the fit repeated, while at least 3 ROIs and 2/3 of the valid ones remain.
/// `keep` receives the final selection.
// Parallel per-ROI slices plus caller-owned scratch (so the per-frame path never allocates).
#[allow(clippy::too_many_arguments)]
pub fn fit_rigid(
    c: &[[f64; 2]],
    d: &[[f64; 2]],
    w: &[f64],
    valid: &[bool],
    o: [f64; 2],
    rule: OutlierRule,
    keep: &mut Vec<bool>,
    scratch: &mut Vec<f64>,
) -> Option<RigidFit> {
    let (k_outlier, floor_px) = (rule.k, rule.floor_px);
    keep.clear();
    keep.extend_from_slice(valid);
    let n_valid = valid.iter().filter(|&&v| v).count();
    let mut rejected = 0;
    loop {
        let fit = fit_rigid_subset(c, d, w, keep, o)?;
        // residuals relative to the fitted map
        scratch.clear();
        let mut worst = (0usize, -1.0f64);
        for i in 0..c.len() {
            if !keep[i] {
                continue;
            }
            let e = residual(&fit, c[i], d[i], o);
            scratch.push(e);
            if e > worst.1 {
                worst = (i, e);
            }
        }
        scratch.sort_by(|a, b| a.total_cmp(b));
        let median = scratch[scratch.len() / 2];
        let remaining = fit.used - 1;
        if worst.1 > (k_outlier * median).max(floor_px)
            && remaining >= 3
            && remaining * 3 >= n_valid * 2
        {
            keep[worst.0] = false;
            rejected += 1;
            continue;
        }
        return Some(RigidFit { rejected, ..fit });
    }
}

/// Distance between the measured new position of ROI centre `c` and the fitted map's.
pub fn residual(fit: &RigidFit, c: [f64; 2], d: [f64; 2], o: [f64; 2]) -> f64 {
    let r = rotate(fit.angle, [c[0] - o[0], c[1] - o[1]]);
    let ex = c[0] + d[0] - (r[0] + o[0] + fit.t[0]);
    let ey = c[1] + d[1] - (r[1] + o[1] + fit.t[1]);
    (ex * ex + ey * ey).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two groups of ROIs, each rigid, one of them a period (13.3 px) off: the consensus is
    /// the larger group, whichever ROIs form it, and none of the other.
    #[test]
    fn consensus_is_the_largest_group_one_rigid_motion_explains() {
        let a = 0.05f64;
        let c: Vec<[f64; 2]> = (0..12)
            .map(|i| [40.0 + 70.0 * (i % 4) as f64, 30.0 + 60.0 * (i / 4) as f64])
            .collect();
        let o = [150.0, 90.0];
        let t = [3.1, -2.4];
        let truth = |q: [f64; 2]| {
            let r = rotate(a, [q[0] - o[0], q[1] - o[1]]);
            [r[0] + o[0] + t[0] - q[0], r[1] + o[1] + t[1] - q[1]]
        };
        // the bottom row (4 ROIs) one period off along x, the rest right to 0.01 px
        let d: Vec<[f64; 2]> = c
            .iter()
            .enumerate()
            .map(|(i, q)| {
                let e = truth(*q);
                let slip = if i >= 8 { 13.3 } else { 0.0 };
                [
                    e[0] + slip + 0.01 * ((i % 3) as f64 - 1.0),
                    e[1] - 0.005 * (i % 2) as f64,
                ]
            })
            .collect();
        let mut valid = vec![true; 12];
        valid[1] = false; // not converged: never a member
        let mut out = Vec::new();
        let n = consensus(&c, &d, &valid, 0.5, 20.0, &mut out);
        assert_eq!(n, 7);
        assert!((0..12).all(|i| out[i] == (i < 8 && i != 1)), "{out:?}");
        // the members' own fit is the truth
        let fit = fit_rigid_subset(&c, &d, &[1.0; 12], &out, o).unwrap();
        assert!((fit.angle - a).abs() < 1e-4 && (fit.t[0] - t[0]).abs() < 0.02);
        // no pair far enough apart: nothing
        assert_eq!(consensus(&c, &d, &valid, 0.5, 1e4, &mut out), 0);
        assert!(out.iter().all(|m| !m));
    }
    use nalgebra::{DMatrix, DVector};

    /// The widening against tabulated Student-t quantiles t(0.975, dof) / 1.96.
    #[test]
    fn small_sample_widening_matches_the_t_tables() {
        for (dof, t) in [(3, 3.182), (5, 2.571), (7, 2.365), (13, 2.160), (29, 2.045)] {
            let f = small_sample_widening(dof);
            let want = t / 1.959_964;
            assert!((f - want).abs() <= 0.002 * want, "dof {dof}: {f} vs {want}");
        }
        assert!(small_sample_widening(1000) < 1.002); // t(0.975, 1000) = 1.9623
        assert!(small_sample_widening(0).is_infinite());
    }

    fn grid() -> Vec<[f64; 2]> {
        let mut c = Vec::new();
        for j in 0..4 {
            for i in 0..6 {
                c.push([100.0 + 64.0 * i as f64, 80.0 + 64.0 * j as f64]);
            }
        }
        c
    }

    fn moved(c: &[[f64; 2]], a: f64, p: [f64; 2], t: [f64; 2]) -> Vec<[f64; 2]> {
        c.iter()
            .map(|q| {
                let r = rotate(a, [q[0] - p[0], q[1] - p[1]]);
                [r[0] + p[0] + t[0] - q[0], r[1] + p[1] + t[1] - q[1]]
            })
            .collect()
    }

    /// Pseudo-random but deterministic noise.
    fn noise(i: usize, k: usize) -> f64 {
        let v = ((i * 7919 + k * 104729) % 1000) as f64 / 1000.0;
        v - 0.5
    }

    #[test]
    fn thesis_closed_form_agrees_with_a_generic_least_squares_solve() {
        let c = grid();
        let mut d = moved(&c, 0.002, [300.0, 900.0], [0.4, -0.2]);
        for (i, di) in d.iter_mut().enumerate() {
            di[0] += 0.05 * noise(i, 0);
            di[1] += 0.05 * noise(i, 1);
        }
        let w: Vec<f64> = (0..c.len()).map(|i| 1.0 + (i % 5) as f64).collect();
        for weights in [vec![1.0; c.len()], w] {
            let th = thesis_lsq(&c, &d, &weights).unwrap();
            // generic weighted LS of the linear model dx = -theta y + xs, dy = theta x + ys
            let n = c.len();
            let mut a = DMatrix::zeros(2 * n, 3);
            let mut b = DVector::zeros(2 * n);
            for i in 0..n {
                let s = weights[i].sqrt();
                a[(2 * i, 0)] = -c[i][1] * s;
                a[(2 * i, 1)] = s;
                b[2 * i] = d[i][0] * s;
                a[(2 * i + 1, 0)] = c[i][0] * s;
                a[(2 * i + 1, 2)] = s;
                b[2 * i + 1] = d[i][1] * s;
            }
            let sol = a.clone().svd(true, true).solve(&b, 1e-14).unwrap();
            assert!(
                (th.theta - sol[0]).abs() < 1e-12,
                "{} vs {}",
                th.theta,
                sol[0]
            );
            assert!((th.xs - sol[1]).abs() < 1e-9);
            assert!((th.ys - sol[2]).abs() < 1e-9);
            let r = &a * &sol - &b;
            let e = r.norm_squared();
            assert!((th.e - e).abs() < 1e-9 * e.max(1.0), "E {} vs {}", th.e, e);
            assert!((th.rms - (e / n as f64).sqrt()).abs() < 1e-9);
        }
    }

    #[test]
    fn exact_fit_recovers_large_rotations_about_an_outside_pivot() {
        let c = grid();
        for deg in [-5.0f64, -1.0, 0.3, 5.0] {
            let a = deg.to_radians();
            let p = [-400.0, 700.0];
            let t = [1.25, -0.5];
            let d = moved(&c, a, p, t);
            let o = [320.0, 240.0];
            let w = vec![1.0; c.len()];
            let fit = fit_rigid_subset(&c, &d, &w, &vec![true; c.len()], o).unwrap();
            assert!((fit.angle - a).abs() < 1e-12);
            let ro = rotate(a, [o[0] - p[0], o[1] - p[1]]);
            let want = [ro[0] + p[0] + t[0] - o[0], ro[1] + p[1] + t[1] - o[1]];
            assert!((fit.t[0] - want[0]).abs() < 1e-9 && (fit.t[1] - want[1]).abs() < 1e-9);
            assert!(fit.rms < 1e-9);
            // the small-angle thesis estimate is biased at 5 degrees; the sign is opposite
            let th = thesis_lsq(&c, &d, &w).unwrap();
            assert!(th.theta.signum() == -a.signum());
        }
    }

    #[test]
    fn leave_one_out_angles_are_the_fits_without_each_roi() {
        let c = grid();
        let mut d = moved(&c, 0.004, [-300.0, 900.0], [0.7, -0.3]);
        for (i, di) in d.iter_mut().enumerate() {
            di[0] += 0.03 * noise(i, 0);
            di[1] += 0.03 * noise(i, 1);
        }
        let w: Vec<f64> = (0..c.len()).map(|i| 1.0 + (i % 3) as f64).collect();
        let mut keep = vec![true; c.len()];
        keep[5] = false;
        let mut out = vec![0.0; c.len()];
        let full = leave_one_out_angles(&c, &d, &w, &keep, &mut out).unwrap();
        let fit = fit_rigid_subset(&c, &d, &w, &keep, [0.0, 0.0]).unwrap();
        assert!((full - fit.angle).abs() < 1e-13);
        assert_eq!(out[5], full, "a ROI not kept changes nothing");
        for i in (0..c.len()).filter(|&i| keep[i]) {
            let mut k = keep.clone();
            k[i] = false;
            let want = fit_rigid_subset(&c, &d, &w, &k, [0.0, 0.0]).unwrap().angle;
            assert!(
                (out[i] - want).abs() < 1e-12,
                "ROI {i}: {} vs {want}",
                out[i]
            );
        }
    }

    #[test]
    fn outlier_roi_is_rejected() {
        let c = grid();
        let mut d = moved(&c, 0.01, [0.0, 0.0], [0.0, 0.0]);
        for (i, di) in d.iter_mut().enumerate() {
            di[0] += 0.01 * noise(i, 0);
            di[1] += 0.01 * noise(i, 1);
        }
        d[7][0] += 0.8; // a ROI dominated by stationary dust
        let w = vec![1.0; c.len()];
        let (mut keep, mut scratch) = (Vec::new(), Vec::new());
        let fit = fit_rigid(
            &c,
            &d,
            &w,
            &vec![true; c.len()],
            [0.0, 0.0],
            OutlierRule {
                k: 4.0,
                floor_px: 0.02,
            },
            &mut keep,
            &mut scratch,
        )
        .unwrap();
        assert_eq!(fit.rejected, 1);
        assert!(!keep[7]);
        assert!((fit.angle - 0.01).abs() < 1e-4);
    }

    #[test]
    fn standard_error_matches_the_scatter_over_seeds() {
        // Monte Carlo: SE from residuals vs the actual spread of the estimate
        let c = grid();
        let truth = moved(&c, 0.003, [200.0, 200.0], [0.0, 0.0]);
        let w = vec![1.0; c.len()];
        let mut errs = Vec::new();
        let mut ses = Vec::new();
        let mut state = 12345u64;
        let mut gauss = || {
            // Box-Muller on a xorshift generator
            let mut u = || {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 11) as f64 / (1u64 << 53) as f64
            };
            let (u1, u2) = (u().max(1e-300), u());
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        };
        for _ in 0..400 {
            let d: Vec<[f64; 2]> = truth
                .iter()
                .map(|t| [t[0] + 0.02 * gauss(), t[1] + 0.02 * gauss()])
                .collect();
            let fit = fit_rigid_subset(&c, &d, &w, &vec![true; c.len()], [0.0, 0.0]).unwrap();
            errs.push(fit.angle - 0.003);
            ses.push(fit.angle_se);
        }
        let sd = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
        let mean_se = ses.iter().sum::<f64>() / ses.len() as f64;
        assert!((mean_se / sd - 1.0).abs() < 0.15, "se {mean_se} vs sd {sd}");
        let within = errs
            .iter()
            .zip(&ses)
            .filter(|(e, s)| e.abs() <= 2.0 * **s)
            .count();
        assert!(
            within as f64 >= 0.9 * errs.len() as f64,
            "{within}/400 within 2 SE"
        );
    }
}
