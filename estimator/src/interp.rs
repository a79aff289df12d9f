//! Cubic B-spline interpolation (Unser 1999): a prefilter turns samples into spline
//! coefficients once per frame; sampling then costs 16 multiply-adds.
//!
//! Why a B-spline and not cubic convolution (Keys): the B-spline interpolant of a smooth,
//! well-sampled image has a much smaller, nearly shift-invariant error, which is what the
//! fixed point of the iterative gradient method depends on. On a rigid noise-free scene it
//! leaves well below 0.1 millidegree (see the tests in `plan`).

use crate::image::Image;

const POLE: f64 = -0.267_949_192_431_122_7; // sqrt(3) - 2

/// In-place causal + anticausal recursive filter over one line with mirror boundaries.
fn prefilter_line(c: &mut [f32]) {
    let n = c.len();
    if n < 2 {
        return;
    }
    let z = POLE;
    let lambda = (1.0 - z) * (1.0 - 1.0 / z); // gain = 6
    // Causal initialisation: truncated sum of the mirrored signal.
    let horizon = n.min(24);
    let mut zn = z;
    let mut sum = c[0] as f64 * lambda;
    for &v in c.iter().take(horizon).skip(1) {
        sum += zn * v as f64 * lambda;
        zn *= z;
    }
    let mut prev = sum;
    c[0] = prev as f32;
    for v in c.iter_mut().skip(1) {
        prev = *v as f64 * lambda + z * prev;
        *v = prev as f32;
    }
    // Anticausal initialisation (mirror boundary).
    let last = (z / (z * z - 1.0)) * (c[n - 1] as f64 + z * c[n - 2] as f64);
    c[n - 1] = last as f32;
    let mut next = last;
    for i in (0..n - 1).rev() {
        next = z * (next - c[i] as f64);
        c[i] = next as f32;
    }
}

/// Spline coefficients of an image; reuse one `Spline` per frame size (no allocation).
#[derive(Debug, Clone)]
pub struct Spline {
    pub width: usize,
    pub height: usize,
    coef: Vec<f32>,
    /// One row of scratch for the vertical pass.
    column: Vec<f32>,
}

impl Spline {
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            coef: vec![0.0; width * height],
            column: vec![0.0; width],
        }
    }

    /// Computes the coefficients of `img` (same size as this spline).
    pub fn fit(&mut self, img: &Image) {
        assert_eq!((img.width, img.height), (self.width, self.height));
        self.coef.copy_from_slice(&img.data);
        for row in self.coef.chunks_exact_mut(self.width) {
            prefilter_line(row);
        }
        // Vertical pass row by row (contiguous, vectorisable) instead of column by column.
        let (w, h) = (self.width, self.height);
        if h >= 2 {
            let z = POLE as f32;
            let lambda = ((1.0 - POLE) * (1.0 - 1.0 / POLE)) as f32;
            let acc = &mut self.column;
            acc.iter_mut().for_each(|a| *a = 0.0);
            let mut zn = 1.0f32;
            for k in 0..h.min(24) {
                for (a, &v) in acc.iter_mut().zip(&self.coef[k * w..(k + 1) * w]) {
                    *a += zn * v;
                }
                zn *= z;
            }
            for (c, a) in self.coef[..w].iter_mut().zip(acc.iter()) {
                *c = a * lambda;
            }
            for y in 1..h {
                let (prev, cur) = self.coef[(y - 1) * w..(y + 1) * w].split_at_mut(w);
                for (c, p) in cur.iter_mut().zip(prev.iter()) {
                    *c = *c * lambda + z * *p;
                }
            }
            let k = z / (z * z - 1.0);
            {
                let (prev, last) = self.coef[(h - 2) * w..h * w].split_at_mut(w);
                for (c, p) in last.iter_mut().zip(prev.iter()) {
                    *c = k * (*c + z * *p);
                }
            }
            for y in (0..h - 1).rev() {
                let (cur, next) = self.coef[y * w..(y + 2) * w].split_at_mut(w);
                for (c, n) in cur.iter_mut().zip(next.iter()) {
                    *c = z * (*n - *c);
                }
            }
        }
    }

    pub fn from_image(img: &Image) -> Self {
        let mut s = Self::new(img.width, img.height);
        s.fit(img);
        s
    }

    /// The exact gradient of the spline interpolant at pixel centre (x, y) (1 <= x < w-1,
    /// 1 <= y < h-1): the B-spline's derivative weights (-1/2, 0, 1/2) along one axis and its
    /// value weights (1/6, 4/6, 1/6) along the other. Using it as the reference gradient
    /// makes the iterative method's Gauss-Newton step consistent with the resampling.
    pub fn gradient_at_pixel(&self, x: usize, y: usize) -> [f32; 2] {
        let c = |dx: isize, dy: isize| {
            self.coef[(y as isize + dy) as usize * self.width + (x as isize + dx) as usize]
        };
        let gx =
            ((c(1, -1) - c(-1, -1)) + 4.0 * (c(1, 0) - c(-1, 0)) + (c(1, 1) - c(-1, 1))) / 12.0;
        let gy =
            ((c(-1, 1) - c(-1, -1)) + 4.0 * (c(0, 1) - c(0, -1)) + (c(1, 1) - c(1, -1))) / 12.0;
        [gx, gy]
    }

    /// True when (x, y) can be sampled without touching the border (one pixel margin).
    #[inline]
    pub fn inside(&self, x: f64, y: f64) -> bool {
        x >= 1.0 && y >= 1.0 && x < (self.width - 2) as f64 && y < (self.height - 2) as f64
    }

    /// Interpolated value at (x, y); the caller guarantees [`Spline::inside`].
    #[inline]
    pub fn sample(&self, x: f64, y: f64) -> f32 {
        // x, y >= 1 (see `inside`): truncation is the floor, without a libm call
        let (xi, yi) = (x as usize, y as usize);
        let wx = weights((x - xi as f64) as f32);
        let wy = weights((y - yi as f64) as f32);
        let x0 = xi - 1;
        let y0 = yi - 1;
        let mut acc = 0.0f32;
        for (j, wyj) in wy.iter().enumerate() {
            let row = &self.coef[(y0 + j) * self.width + x0..(y0 + j) * self.width + x0 + 4];
            let r = row[0] * wx[0] + row[1] * wx[1] + row[2] * wx[2] + row[3] * wx[3];
            acc += r * wyj;
        }
        acc
    }
}

#[inline]
fn weights(t: f32) -> [f32; 4] {
    let t2 = t * t;
    let t3 = t2 * t;
    let omt = 1.0 - t;
    [
        omt * omt * omt / 6.0,
        (4.0 - 6.0 * t2 + 3.0 * t3) / 6.0,
        (1.0 + 3.0 * t + 3.0 * t2 - 3.0 * t3) / 6.0,
        t3 / 6.0,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn smooth(w: usize, h: usize) -> Image {
        let mut img = Image::zeros(w, h);
        for y in 0..h {
            for x in 0..w {
                img.data[y * w + x] =
                    (100.0 + 30.0 * ((x as f64) * 0.3).sin() * ((y as f64) * 0.2).cos()) as f32;
            }
        }
        img
    }

    #[test]
    fn interpolates_the_samples() {
        let img = smooth(40, 30);
        let s = Spline::from_image(&img);
        for y in 2..27 {
            for x in 2..37 {
                let v = s.sample(x as f64, y as f64);
                assert!(
                    (v - img.at(x, y)).abs() < 2e-3,
                    "({x},{y}) {v} vs {}",
                    img.at(x, y)
                );
            }
        }
    }

    #[test]
    fn gradient_at_pixel_matches_a_finite_difference_of_samples() {
        let img = smooth(40, 30);
        let s = Spline::from_image(&img);
        for (x, y) in [(10usize, 10usize), (20, 15), (33, 22)] {
            let g = s.gradient_at_pixel(x, y);
            let e = 1e-3;
            let fx = (s.sample(x as f64 + e, y as f64) - s.sample(x as f64 - e, y as f64))
                / (2.0 * e as f32);
            let fy = (s.sample(x as f64, y as f64 + e) - s.sample(x as f64, y as f64 - e))
                / (2.0 * e as f32);
            assert!(
                (g[0] - fx).abs() < 0.05 && (g[1] - fy).abs() < 0.05,
                "{g:?} vs ({fx}, {fy})"
            );
        }
    }

    #[test]
    fn reproduces_a_smooth_function_between_samples() {
        let img = smooth(40, 30);
        let s = Spline::from_image(&img);
        let mut max_err = 0.0f64;
        for k in 0..200 {
            let x = 8.0 + (k as f64 * 0.137) % 24.0;
            let y = 8.0 + (k as f64 * 0.291) % 14.0;
            let exact = 100.0 + 30.0 * (x * 0.3).sin() * (y * 0.2).cos();
            max_err = max_err.max((s.sample(x, y) as f64 - exact).abs());
        }
        // the sampled function has 0.3 rad/px: a cubic spline is good to ~1e-3 of the amplitude
        assert!(max_err < 0.05, "max error {max_err}");
    }
}
