//! The spatio-temporal gradient method for the translation of one ROI (Horn; Davis and
//! Freeman 1998): brightness constancy `It + Ix dx + Iy dy = 0`, solved in the least-squares
//! sense over the ROI's pixels from the 2x2 normal equations.
//!
//! Derivative filters: the 5-tap matched prefilter/derivative pair of Farid and Simoncelli
//! (2004). A plain central difference underestimates the derivative of a component of
//! frequency w by sin(w)/w (10% at w = 0.8 rad/px, which the NA 0.4 optics pass); the
//! matched pair keeps the ratio of derivative to prefiltered signal accurate to well under
//! 1% over the band, which is what makes the one-step (thesis) estimate nearly unbiased
//! for small motions. In `iterative` mode the fixed point (zero residual after resampling)
//! does not depend on the filter at all; the filter only sets the convergence rate.

use std::ops::{Add, AddAssign, Sub, SubAssign};

/// Prefilter taps (sum 1).
pub const PREFILTER: [f64; 5] = [0.030320, 0.249724, 0.439911, 0.249724, 0.030320];
/// Derivative taps, as correlation (`d/dx f (x) = sum_j D[j+2] f(x+j)`), normalised so a
/// ramp of slope 1 gives exactly 1.
pub const DERIVATIVE: [f64; 5] = [
    -0.104550 / 1.002_830,
    -0.292315 / 1.002_830,
    0.0,
    0.292315 / 1.002_830,
    0.104550 / 1.002_830,
];

/// The five gradient sums of one ROI (and its pixel count). They add and subtract, so the
/// pipeline keeps running sums per phase over a window of frames at O(ROIs) cost per frame.
///
/// Convention: `sxt = sum Ix * It`, `syt = sum Iy * It`, with `It = frame - reference`; the
/// translation of the image content is `d = -A^-1 [sxt, syt]`, `A = [[sxx, sxy], [sxy, syy]]`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GradSums {
    pub sxx: f64,
    pub sxy: f64,
    pub syy: f64,
    pub sxt: f64,
    pub syt: f64,
    pub n: f64,
}

impl GradSums {
    /// Determinant of the 2x2 normal matrix.
    pub fn det(&self) -> f64 {
        self.sxx * self.syy - self.sxy * self.sxy
    }

    /// The least-squares translation, or None when the ROI has no texture in some direction
    /// (the normal matrix is singular relative to its scale).
    pub fn solve(&self) -> Option<[f64; 2]> {
        let det = self.det();
        let tr = self.sxx + self.syy;
        if det.partial_cmp(&(1e-9 * tr * tr)) != Some(std::cmp::Ordering::Greater)
            || !det.is_finite()
        {
            return None;
        }
        let dx = -(self.syy * self.sxt - self.sxy * self.syt) / det;
        let dy = -(self.sxx * self.syt - self.sxy * self.sxt) / det;
        Some([dx, dy])
    }

    /// The same sums re-expressed about another linearisation point: sums accumulated with
    /// the frame resampled at offset `t` are shifted so that [`GradSums::solve`] returns the
    /// total translation `t + d` (exact for the linear model: A is the reference's).
    pub fn with_offset(mut self, t: [f64; 2]) -> Self {
        self.sxt -= self.sxx * t[0] + self.sxy * t[1];
        self.syt -= self.sxy * t[0] + self.syy * t[1];
        self
    }

    /// Cramer-Rao covariance of the translation for white noise of variance `sigma2` in
    /// BOTH images (reference and frame): `2 sigma^2 A^-1`, with A from noise-free gradients.
    pub fn crb(&self, sigma2: f64) -> Option<[[f64; 2]; 2]> {
        let det = self.det();
        if det <= 0.0 {
            return None;
        }
        let k = 2.0 * sigma2 / det;
        Some([[k * self.syy, -k * self.sxy], [-k * self.sxy, k * self.sxx]])
    }
}

impl Add for GradSums {
    type Output = Self;
    fn add(mut self, o: Self) -> Self {
        self += o;
        self
    }
}
impl AddAssign for GradSums {
    fn add_assign(&mut self, o: Self) {
        self.sxx += o.sxx;
        self.sxy += o.sxy;
        self.syy += o.syy;
        self.sxt += o.sxt;
        self.syt += o.syt;
        self.n += o.n;
    }
}
impl Sub for GradSums {
    type Output = Self;
    fn sub(mut self, o: Self) -> Self {
        self -= o;
        self
    }
}
impl SubAssign for GradSums {
    fn sub_assign(&mut self, o: Self) {
        self.sxx -= o.sxx;
        self.sxy -= o.sxy;
        self.syy -= o.syy;
        self.sxt -= o.sxt;
        self.syt -= o.syt;
        self.n -= o.n;
    }
}

/// Separable correlation of `src` (w x h) with `kx` along x and `ky` along y, evaluated
/// only where the full 5x5 support is inside; the 2-pixel border is left 0.
pub fn filter_separable(src: &[f32], w: usize, h: usize, kx: &[f64; 5], ky: &[f64; 5]) -> Vec<f32> {
    let mut tmp = vec![0.0f32; w * h];
    let mut out = vec![0.0f32; w * h];
    filter_separable_into(src, w, h, kx, ky, &mut tmp, &mut out);
    out
}

/// [`filter_separable`] into caller-owned buffers (`tmp` and `out` of `w * h`), so a
/// per-frame caller allocates nothing. The 2-pixel border of `out` is left as it was.
pub fn filter_separable_into(
    src: &[f32],
    w: usize,
    h: usize,
    kx: &[f64; 5],
    ky: &[f64; 5],
    tmp: &mut [f32],
    out: &mut [f32],
) {
    use rayon::prelude::*;
    if w == 0 || h == 0 {
        return;
    }
    // rows in parallel, each computed as before (the same sums in the same order)
    tmp[..w * h]
        .par_chunks_exact_mut(w)
        .zip(src[..w * h].par_chunks_exact(w))
        .for_each(|(t, row)| {
            for x in 2..w.saturating_sub(2) {
                let a = kx[0] * row[x - 2] as f64
                    + kx[1] * row[x - 1] as f64
                    + kx[2] * row[x] as f64
                    + kx[3] * row[x + 1] as f64
                    + kx[4] * row[x + 2] as f64;
                t[x] = a as f32;
            }
        });
    let tmp = &tmp[..w * h];
    out[..w * h]
        .par_chunks_exact_mut(w)
        .enumerate()
        .filter(|(y, _)| *y >= 2 && *y + 2 < h)
        .for_each(|(y, o)| {
            for x in 2..w.saturating_sub(2) {
                let a = ky[0] * tmp[(y - 2) * w + x] as f64
                    + ky[1] * tmp[(y - 1) * w + x] as f64
                    + ky[2] * tmp[y * w + x] as f64
                    + ky[3] * tmp[(y + 1) * w + x] as f64
                    + ky[4] * tmp[(y + 2) * w + x] as f64;
                o[x] = a as f32;
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sums_add_and_subtract() {
        let a = GradSums {
            sxx: 1.0,
            sxy: 0.5,
            syy: 2.0,
            sxt: 0.3,
            syt: -0.1,
            n: 10.0,
        };
        let b = GradSums {
            sxx: 3.0,
            sxy: -0.5,
            syy: 1.0,
            sxt: 0.2,
            syt: 0.4,
            n: 5.0,
        };
        let c = a + b - b;
        for (u, v) in [(c.sxx, a.sxx), (c.sxy, a.sxy), (c.syt, a.syt), (c.n, a.n)] {
            assert!((u - v).abs() < 1e-12);
        }
    }

    #[test]
    fn solve_inverts_the_normal_equations() {
        // A d = -b for d = (0.3, -0.7)
        let (sxx, sxy, syy) = (4.0, 1.0, 3.0);
        let d = [0.3, -0.7];
        let s = GradSums {
            sxx,
            sxy,
            syy,
            sxt: -(sxx * d[0] + sxy * d[1]),
            syt: -(sxy * d[0] + syy * d[1]),
            n: 1.0,
        };
        let got = s.solve().unwrap();
        assert!((got[0] - 0.3).abs() < 1e-12 && (got[1] + 0.7).abs() < 1e-12);
        // re-linearising about t gives the total translation t + d
        let t = [1.5, 2.0];
        let s2 = GradSums {
            sxt: -(sxx * d[0] + sxy * d[1]),
            syt: -(sxy * d[0] + syy * d[1]),
            ..s
        }
        .with_offset(t);
        let g2 = s2.solve().unwrap();
        assert!((g2[0] - 1.8).abs() < 1e-12 && (g2[1] - 1.3).abs() < 1e-12);
    }

    #[test]
    fn singular_roi_has_no_solution() {
        let s = GradSums {
            sxx: 5.0,
            sxy: 0.0,
            syy: 0.0,
            sxt: 1.0,
            syt: 0.0,
            n: 4.0,
        };
        assert!(s.solve().is_none());
    }

    #[test]
    fn derivative_of_a_ramp_is_one_and_of_a_sinusoid_is_accurate() {
        let w = 32;
        let ramp: Vec<f32> = (0..w * 8).map(|i| (i % w) as f32 * 2.0).collect();
        let d = filter_separable(&ramp, w, 8, &DERIVATIVE, &PREFILTER);
        assert!((d[4 * w + 10] - 2.0).abs() < 1e-4);
        // sinusoid of 0.8 rad/px: derivative / prefiltered signal vs exact w*cos/sin ratio
        let f = 0.8f64;
        let s: Vec<f32> = (0..w * 8)
            .map(|i| ((i % w) as f64 * f).sin() as f32)
            .collect();
        let dx = filter_separable(&s, w, 8, &DERIVATIVE, &PREFILTER);
        let px = filter_separable(&s, w, 8, &PREFILTER, &PREFILTER);
        // amplitude ratio via energy over a row
        let (mut ed, mut ep) = (0.0, 0.0);
        for x in 4..28 {
            ed += (dx[4 * w + x] as f64).powi(2);
            ep += (px[4 * w + x] as f64).powi(2);
        }
        let ratio = (ed / ep).sqrt() / f;
        assert!((ratio - 1.0).abs() < 0.02, "derivative gain {ratio}");
    }
}
