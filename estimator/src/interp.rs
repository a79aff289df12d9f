//! Cubic B-spline interpolation (Unser 1999): a prefilter turns samples into spline
//! coefficients once per frame; sampling then costs 16 multiply-adds.
//!
//! Why a B-spline and not cubic convolution (Keys): the B-spline interpolant of a smooth,
//! well-sampled image has a much smaller, nearly shift-invariant error, which is what the
//! fixed point of the iterative gradient method depends on. On a rigid noise-free scene it
//! leaves well below 0.1 millidegree (see the tests of `plan`).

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
    column: Vec<f32>,
}

impl Spline {
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            coef: vec![0.0; width * height],
            column: vec![0.0; height],
        }
    }

    /// Computes the coefficients of `img` (same size as this spline).
    pub fn fit(&mut self, img: &Image) {
        assert_eq!((img.width, img.height), (self.width, self.height));
        self.coef.copy_from_slice(&img.data);
        for row in self.coef.chunks_exact_mut(self.width) {
            prefilter_line(row);
        }
        for x in 0..self.width {
            for y in 0..self.height {
                self.column[y] = self.coef[y * self.width + x];
            }
            prefilter_line(&mut self.column);
            for y in 0..self.height {
                self.coef[y * self.width + x] = self.column[y];
            }
        }
    }

    pub fn from_image(img: &Image) -> Self {
        let mut s = Self::new(img.width, img.height);
        s.fit(img);
        s
    }

    /// True when (x, y) can be sampled without touching the border (one pixel margin).
    #[inline]
    pub fn inside(&self, x: f64, y: f64) -> bool {
        x >= 1.0 && y >= 1.0 && x < (self.width - 2) as f64 && y < (self.height - 2) as f64
    }

    /// Interpolated value at (x, y); the caller guarantees [`Spline::inside`].
    #[inline]
    pub fn sample(&self, x: f64, y: f64) -> f32 {
        let xi = x.floor();
        let yi = y.floor();
        let wx = weights((x - xi) as f32);
        let wy = weights((y - yi) as f32);
        let x0 = xi as usize - 1;
        let y0 = yi as usize - 1;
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
