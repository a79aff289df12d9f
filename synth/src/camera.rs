//! The camera: fixed-pattern noise (vignetting, gain non-uniformity, dust on the optics, all
//! fixed on the sensor), photon shot noise and read noise, 10-bit quantisation.

use rand::Rng;
use rand::rngs::StdRng;
use rand_distr::StandardNormal;

use super::config::SynthConfig;
use super::rng::{STREAM_DUST, STREAM_PRNU, stream};

/// Largest value of the 10-bit sensor.
pub const MAX_DN: u16 = 1023;

pub(crate) struct Camera {
    width: usize,
    /// Multiplicative gain per pixel (`None` without fixed-pattern noise).
    gain: Option<Vec<f64>>,
    /// DN per electron (`1023 / full_well`).
    dn_per_e: f64,
    read_var: f64,
}

impl Camera {
    pub(crate) fn new(cfg: &SynthConfig) -> Camera {
        let cam = &cfg.camera;
        let (w, h) = (cfg.width as usize, cfg.height as usize);
        let gain = cfg.fpn.then(|| {
            let (cx, cy) = (0.5 * (w as f64 - 1.0), 0.5 * (h as f64 - 1.0));
            let r2max = cx * cx + cy * cy;
            let mut prnu = stream(cfg.seed, STREAM_PRNU);
            let mut g: Vec<f64> = (0..w * h)
                .map(|i| {
                    let (dx, dy) = ((i % w) as f64 - cx, (i / w) as f64 - cy);
                    let vig = 1.0 - cam.vignetting * (dx * dx + dy * dy) / r2max;
                    let n: f64 = prnu.sample(StandardNormal);
                    vig * (1.0 + cam.prnu * n)
                })
                .collect();
            let mut rng = stream(cfg.seed, STREAM_DUST);
            for _ in 0..cam.dust_spots {
                let mut uni = |lo: f64, hi: f64| lo + (hi - lo) * rng.random::<f64>();
                let (x, y) = (uni(0.0, w as f64 - 1.0), uni(0.0, h as f64 - 1.0));
                let sigma = 0.25 * uni(cam.dust_size_px[0], cam.dust_size_px[1]);
                let depth = uni(cam.dust_depth[0], cam.dust_depth[1]);
                let reach = (5.0 * sigma).ceil() as isize;
                let (xi, yi) = (x.round() as isize, y.round() as isize);
                for r in (yi - reach).max(0)..=(yi + reach).min(h as isize - 1) {
                    for c in (xi - reach).max(0)..=(xi + reach).min(w as isize - 1) {
                        let (dx, dy) = (c as f64 - x, r as f64 - y);
                        let d = depth * (-(dx * dx + dy * dy) / (2.0 * sigma * sigma)).exp();
                        g[r as usize * w + c as usize] *= 1.0 - d;
                    }
                }
            }
            g
        });
        Camera {
            width: w,
            gain,
            dn_per_e: f64::from(MAX_DN) / cam.full_well_e,
            read_var: cam.read_noise_dn * cam.read_noise_dn,
        }
    }

    /// Converts row `r` of an optical image (DN) to sensor values: gain map, then (with
    /// `rng`) Gaussian-approximated shot noise (variance `S * DN/e`) plus read noise, then
    /// clamping to 0..=1023 and rounding.
    pub(crate) fn expose_row(
        &self,
        r: usize,
        optical: &[f64],
        light: f64,
        mut rng: Option<&mut StdRng>,
        out: &mut [u16],
    ) {
        let gain = self
            .gain
            .as_ref()
            .map(|g| &g[r * self.width..(r + 1) * self.width]);
        for (c, (o, &e)) in out.iter_mut().zip(optical).enumerate() {
            let mut s = e * light * gain.map_or(1.0, |g| g[c]);
            if let Some(rng) = rng.as_deref_mut() {
                let n: f64 = rng.sample(StandardNormal);
                s += n * (s.max(0.0) * self.dn_per_e + self.read_var).sqrt();
            }
            // Round half up; `as` truncates the clamped, non-negative value (no libm call).
            *o = (s.clamp(0.0, f64::from(MAX_DN)) + 0.5) as u16;
        }
    }
}
