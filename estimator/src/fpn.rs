//! Fixed-pattern noise from a background (mirror) image (thesis 3.4.1): per ROI, sigma_f is
//! the standard deviation of brightness inside the ROI. Weights are 1/sigma_f^2 for the
//! weighted least squares (eq. 4.17) and d^2/sigma_f^2 (sum over the pair) for the pairs
//! (eq. 3.19). Also flat-field correction: frames divided by the normalised background.

use crate::image::Image;
use crate::roi::RoiLayout;

/// sigma_f^2 of every ROI of `layout` in `background`, relative to the background's mean
/// brightness (so the value does not depend on exposure). Never below `floor`.
pub fn roi_variances(background: &Image, layout: &RoiLayout, floor: f64) -> Vec<f64> {
    let mean = background.mean().max(1e-12);
    layout
        .rois
        .iter()
        .map(|r| {
            let (mut s, mut s2) = (0.0f64, 0.0f64);
            for y in r.y..r.y + r.h {
                for x in r.x..r.x + r.w {
                    let v = background.at(x, y) as f64 / mean;
                    s += v;
                    s2 += v * v;
                }
            }
            let n = (r.w * r.h) as f64;
            let var = (s2 - s * s / n) / (n - 1.0);
            var.max(floor)
        })
        .collect()
}

/// The flat-field gain map: `mean(background) / background`, so that `frame * gain` removes
/// multiplicative fixed-pattern noise (vignetting, pixel gain, dust on the optics). Pixels
/// of the background below 5% of its mean (dead) get gain 1.
/// `keep`: None for an averaged background (the per-pixel gain), Some for a single
/// exposure (its gain smoothed, with that share of its pixel-to-pixel pattern put back; see
/// [`gain_share`]).
pub fn flat_field_gain(background: &Image, keep: Option<f32>) -> Vec<f32> {
    let mean = background.mean() as f32;
    let Some(keep) = keep else {
        // an averaged background (many exposures): its per-pixel gain is worth keeping
        return background
            .data
            .iter()
            .map(|&b| if b > 0.05 * mean { mean / b } else { 1.0 })
            .collect();
    };
    // A single mirror frame carries its own shot noise (about 1% per pixel at 8000 e-),
    // which dividing by it would imprint on every frame as a new static pattern. Smooth it
    // with the 5-tap prefilter twice (sigma ~1.2 px): vignetting and dust (blobs of 3-15 px)
    // survive, the per-pixel noise drops ~4x. Measured in tests/accuracy.rs.
    let (w, h) = (background.width, background.height);
    let twice = smoothed_twice(&background.data, w, h);
    let smooth: Vec<f32> = (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            if x >= 4 && y >= 4 && x + 4 < w && y + 4 < h {
                twice[i]
            } else {
                background.data[i]
            }
        })
        .collect();
    // with `keep` of the pixel-to-pixel pattern put back (see `gain_share`)
    smooth
        .iter()
        .zip(&background.data)
        .map(|(&b, &raw)| b + keep * (raw - b))
        .map(|b| if b > 0.05 * mean { mean / b } else { 1.0 })
        .collect()
}

/// `data` (w x h) through the 5-tap prefilter twice along both axes (sigma ~1.2 px).
fn smoothed_twice(data: &[f32], w: usize, h: usize) -> Vec<f32> {
    let k = crate::gradient::PREFILTER;
    let once = crate::gradient::filter_separable(data, w, h, &k, &k);
    crate::gradient::filter_separable(&once, w, h, &k, &k)
}

/// A single exposure's flat field keeps its pixel-to-pixel pattern (weighted by
/// [`gain_share`]) from this share on, where pixel gain has at least 3 times the variance of
/// the exposure's shot noise (3 % gain against about 1 % shot noise: 0.89); below it only
/// the smoothed gain (vignetting, dust) is kept, and the pipeline leaves the flat field off
/// unless asked. On 640x480 sinusoids with one exposure, 3 % and 5 % gain: p-p bias +1.66 /
/// +1.13 / +2.47 mdeg without a flat field, +0.11 / +0.49 / +0.17 with this one.
pub const GAIN_SHARE_MIN: f64 = 0.75;

/// The share of a single background exposure's pixel-to-pixel pattern that is pixel gain,
/// the rest being that exposure's own shot noise: the regression slope of `frame`'s
/// high-pass (the frame less its smoothed self) on the background's relative high-pass
/// times the frame's local level. Pixel gain is in both images, the background's shot noise
/// in one, and the frame's own content is independent of both, so the slope estimates
/// `var(gain) / (var(gain) + var(shot))`, the weight that keeps the most of the gain pattern
/// for the least of the noise. Measured on the generator (mirror at 900 DN, 8800 e-: shot
/// noise 1.07 %): 0.46 with 1 % pixel gain (0.47 expected), 0.77 with 2 % (0.78), 0.89 with 3
/// % (0.89), 0.97 with 5 % (0.96), 0.18 with 1 % gain and a quarter of the full well (0.18).
pub fn gain_share(background: &Image, frame: &Image) -> Option<f64> {
    let (w, h) = (background.width, background.height);
    if frame.width != w || frame.height != h || w < 16 || h < 16 {
        return None;
    }
    let (bs, fs) = rayon::join(
        || smoothed_twice(&background.data, w, h),
        || smoothed_twice(&frame.data, w, h),
    );
    let (mut sxy, mut sxx) = (0.0f64, 0.0f64);
    for y in 4..h - 4 {
        for x in 4..w - 4 {
            let i = y * w + x;
            if bs[i] <= 0.0 {
                continue;
            }
            let z = ((background.data[i] - bs[i]) / bs[i] * fs[i]) as f64;
            let f = (frame.data[i] - fs[i]) as f64;
            sxy += z * f;
            sxx += z * z;
        }
    }
    (sxx > 0.0).then(|| sxy / sxx)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::roi::Roi;

    #[test]
    fn variance_per_roi_and_flat_field() {
        let (w, h) = (64, 32);
        let mut bg = Image::zeros(w, h);
        for y in 0..h {
            for x in 0..w {
                // left half flat, right half with a checker pattern of +-10%
                let v = if x < 32 {
                    1000.0
                } else if (x + y) % 2 == 0 {
                    1100.0
                } else {
                    900.0
                };
                bg.data[y * w + x] = v;
            }
        }
        let layout = RoiLayout::new(
            w,
            h,
            vec![
                Roi {
                    x: 4,
                    y: 4,
                    w: 20,
                    h: 20,
                },
                Roi {
                    x: 36,
                    y: 4,
                    w: 20,
                    h: 20,
                },
            ],
        )
        .unwrap();
        let v = roi_variances(&bg, &layout, 1e-12);
        assert!(v[0] < 1e-10);
        // +-100 around a mean of 1000 => sigma 0.1 (times n/(n-1))
        assert!((v[1] - 0.01 * 400.0 / 399.0).abs() < 1e-6, "{}", v[1]);
    }

    #[test]
    fn flat_field_removes_smooth_shading_and_not_pixel_noise() {
        // vignetting-like quadratic falloff plus a +-2% per-pixel checker ("shot noise")
        let (w, h) = (80, 60);
        let mut bg = Image::zeros(w, h);
        let shade = |x: usize, y: usize| {
            let (dx, dy) = (x as f64 - 40.0, y as f64 - 30.0);
            1000.0 * (1.0 - 0.05 * (dx * dx + dy * dy) / 2500.0)
        };
        for y in 0..h {
            for x in 0..w {
                let n = if (x + y) % 2 == 0 { 1.02 } else { 0.98 };
                bg.data[y * w + x] = (shade(x, y) * n) as f32;
            }
        }
        let g = flat_field_gain(&bg, Some(0.0));
        let mean = bg.mean();
        // a frame with the shading but without the background's pixel noise comes out flat
        for y in 8..h - 8 {
            for x in 8..w - 8 {
                let c = shade(x, y) * g[y * w + x] as f64;
                assert!((c / mean - 1.0).abs() < 0.003, "({x},{y}) {}", c / mean);
            }
        }
    }
}
