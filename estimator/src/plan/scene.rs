//! Test support for the stage tests: a smooth, aperiodic analytic scene (Gaussian blobs
//! over a gentle gradient) rendered at any rigid pose by evaluating the scene at the
//! inverse-mapped point, never by resampling another image.

use super::Pose;
use crate::image::Image;

pub(super) struct Blobs {
    blobs: Vec<[f64; 4]>, // x, y, 1/(2 sigma^2), amplitude
}

impl Blobs {
    /// `count` blobs over a `w x h` frame (extending 40 px past it), seeded.
    pub(super) fn new(w: usize, h: usize, count: usize, seed: u64) -> Self {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let mut next = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let blobs = (0..count)
            .map(|_| {
                let sigma = 1.6 + 2.5 * next();
                [
                    next() * (w as f64 + 80.0) - 40.0,
                    next() * (h as f64 + 80.0) - 40.0,
                    1.0 / (2.0 * sigma * sigma),
                    (next() - 0.5) * 400.0,
                ]
            })
            .collect();
        Self { blobs }
    }

    fn at(&self, x: f64, y: f64) -> f64 {
        let mut v = 500.0 + 0.1 * x - 0.05 * y;
        for b in &self.blobs {
            let d2 = (x - b[0]).powi(2) + (y - b[1]).powi(2);
            if d2 * b[2] < 30.0 {
                v += b[3] * (-d2 * b[2]).exp();
            }
        }
        v
    }

    /// The scene moved by `pose` about `o`: the pixel at p shows the scene at the point that
    /// the pose maps to p (p = R(a)(q - o) + o + t, the crate's convention).
    pub(super) fn render(&self, w: usize, h: usize, o: [f64; 2], pose: Pose) -> Image {
        let (s, c) = pose.angle.sin_cos();
        let mut img = Image::zeros(w, h);
        for y in 0..h {
            for x in 0..w {
                let (ux, uy) = (x as f64 - o[0] - pose.t[0], y as f64 - o[1] - pose.t[1]);
                // inverse of x' = c ux + s uy, y' = -s ux + c uy
                let (qx, qy) = (c * ux - s * uy, s * ux + c * uy);
                img.data[y * w + x] = self.at(qx + o[0], qy + o[1]) as f32;
            }
        }
        img
    }
}
