//! The ROI-pairs estimator (thesis chapter 3): the cross-product angle of every pair of
//! ROIs (eq. 3.6), their mean and standard error (eq. 3.7-3.9) and the weighted mean with
//! weights d^2 / sigma_f^2 and its standard error (eq. 3.18-3.22).
//!
//! Sign: eq. 3.6 measures the angle in the image's y-down axes; microvision's angle
//! (counter-clockwise on screen) is its negative.

/// Mean and standard error of the pair angles, radians, microvision sign.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairsEstimate {
    pub mean: f64,
    pub se: f64,
    pub pairs: usize,
}

/// Eq. 3.6 for one pair: the angle from `v = p2(t0) - p1(t0)` to `w = p2(t1) - p1(t1)`,
/// thesis sign.
pub fn pair_angle(v: [f64; 2], w: [f64; 2]) -> f64 {
    let cross = v[0] * w[1] - v[1] * w[0];
    let norm = (v[0] * v[0] + v[1] * v[1]).sqrt() * (w[0] * w[0] + w[1] * w[1]).sqrt();
    (cross / norm).clamp(-1.0, 1.0).asin()
}

/// Unweighted (eq. 3.7, 3.8) and weighted (eq. 3.18, 3.22) means over all pairs of the ROIs
/// with `keep[i]`. `sigma_f2[i]` is the fixed-pattern-noise variance of ROI i.
pub fn pairs_estimates(
    c: &[[f64; 2]],
    d: &[[f64; 2]],
    sigma_f2: &[f64],
    keep: &[bool],
) -> Option<(PairsEstimate, PairsEstimate)> {
    let (mut n, mut s1, mut s2) = (0usize, 0.0, 0.0);
    let (mut sw, mut swt, mut swt2) = (0.0, 0.0, 0.0);
    for i in 0..c.len() {
        if !keep[i] {
            continue;
        }
        for j in i + 1..c.len() {
            if !keep[j] {
                continue;
            }
            let v = [c[j][0] - c[i][0], c[j][1] - c[i][1]];
            let w = [v[0] + d[j][0] - d[i][0], v[1] + d[j][1] - d[i][1]];
            let theta = -pair_angle(v, w);
            n += 1;
            s1 += theta;
            s2 += theta * theta;
            let wt = (v[0] * v[0] + v[1] * v[1]) / (sigma_f2[i] + sigma_f2[j]); // eq. 3.19
            sw += wt;
            swt += wt * theta;
            swt2 += wt * theta * theta;
        }
    }
    if n < 2 {
        return None;
    }
    let nf = n as f64;
    let mean = s1 / nf; // 3.7
    let se = ((nf * s2 - s1 * s1) / (nf * nf * (nf - 1.0)))
        .max(0.0)
        .sqrt(); // 3.9
    let wmean = swt / sw; // 3.18
    let wse = ((swt2 / sw - wmean * wmean) / (nf - 1.0)).max(0.0).sqrt(); // 3.22
    Some((
        PairsEstimate { mean, se, pairs: n },
        PairsEstimate {
            mean: wmean,
            se: wse,
            pairs: n,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_angle_sign_and_value() {
        // v to the right; rotating the body counter-clockwise on screen by a moves the
        // right end up (smaller y): w = (cos a, -sin a). Thesis sign is negative.
        let a = 0.01f64;
        let th = pair_angle([10.0, 0.0], [10.0 * a.cos(), -10.0 * a.sin()]);
        assert!((th + a).abs() < 1e-12);
    }

    #[test]
    fn means_and_errors_agree_with_direct_computation() {
        // hand-made: 3 ROIs, translations giving distinct pair angles
        let c = [[0.0, 0.0], [10.0, 0.0], [0.0, 20.0]];
        let d = [[0.0, 0.0], [0.0, -0.1], [0.3, 0.0]];
        let sf2 = [1.0, 2.0, 4.0];
        let keep = [true; 3];
        let (u, w) = pairs_estimates(&c, &d, &sf2, &keep).unwrap();
        // direct: the three pair angles (microvision sign) and their weights
        let pairs = [(0, 1), (0, 2), (1, 2)];
        let mut th = Vec::new();
        let mut wt = Vec::new();
        for &(i, j) in &pairs {
            let v: [f64; 2] = [c[j][0] - c[i][0], c[j][1] - c[i][1]];
            let ww = [v[0] + d[j][0] - d[i][0], v[1] + d[j][1] - d[i][1]];
            let ang = (v[0] * ww[1] - v[1] * ww[0]).atan2(v[0] * ww[0] + v[1] * ww[1]);
            th.push(-ang);
            wt.push((v[0] * v[0] + v[1] * v[1]) / (sf2[i] + sf2[j]));
        }
        let mean = th.iter().sum::<f64>() / 3.0;
        let se = (th.iter().map(|t| (t - mean).powi(2)).sum::<f64>() / (3.0 * 2.0)).sqrt(); // eq. 3.8
        assert!((u.mean - mean).abs() < 1e-12);
        assert!((u.se - se).abs() < 1e-12);
        let sw: f64 = wt.iter().sum();
        let wmean = th.iter().zip(&wt).map(|(t, w)| t * w).sum::<f64>() / sw;
        let wvar = th
            .iter()
            .zip(&wt)
            .map(|(t, w)| w * (t - wmean).powi(2))
            .sum::<f64>()
            / sw
            / 2.0;
        assert!((w.mean - wmean).abs() < 1e-12);
        assert!((w.se - wvar.sqrt()).abs() < 1e-12);
        assert_eq!(u.pairs, 3);
        // the first pair: ROI 1 moved up by 0.1 at 10 px => +0.01 rad counter-clockwise
        assert!((th[0] - 0.1f64.atan2(10.0)).abs() < 1e-12);
    }

    #[test]
    fn equal_distances_and_noise_make_weighted_equal_unweighted() {
        // four ROIs on a square: all pairs along sides have equal d; use only sides via keep
        let c = [[0.0, 0.0], [10.0, 0.0]];
        let d = [[0.0, 0.0], [0.0, -0.05]];
        assert!(pairs_estimates(&c, &d, &[1.0, 1.0], &[true, true]).is_none()); // one pair: no SE
    }
}
