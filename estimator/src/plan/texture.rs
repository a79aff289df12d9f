//! The static layer's texture at every lag, measured where the sensor sees it directly.
//!
//! Where no hole interior showed the static layer during the learning frames, it is filled
//! from its neighbours and wrong by about its own texture. [`super::layers::scale_uncertainty`]
//! sizes what that does to the motion's scale with a texture that correlates over a pixel
//! or two only. A texture with structure at the scale of the hole pitch (an in-focus
//! substrate: its grain, films and patterns, the release etch that went through the holes)
//! makes the fill error alike at every hole, and then it does not average out over the
//! holes: on the generator's 320x240 long run, seed 7, the scale came out +1.10 % off
//! against a short-range uncertainty of 0.23 %, and on a 640x480 sinusoid, seed 413,
//! +0.36 % against 0.09 %. To first order the error is `<G, dS>` (the scale functional of
//! [`super::layers::Functional`], measured +1.08 % and +0.24 % there with the generator's
//! true layer), so its variance is `sum_d A_G(d) C(d)`: `A_G` the functional's
//! autocorrelation and `C` the texture's autocovariance at every lag `d` (the sum of
//! `|FFT G|^2` against the texture's power spectrum).
//!
//! `C` is measured on the sensor pixels that see the static layer directly: those that stay
//! still over the learning frames and whose level is the static layer's (around the plate
//! and through its holes; the plate's own pixels move or are brighter or darker), less
//! their local mean (vignetting and large dust are long-range, but the fill gets them
//! right; with them the figure on ordinary recordings was 1.5-2.5x the true substrate's).
//! At lag 0 the frames' temporal noise, which the filled layer does not carry, is taken out.
//! Against the same sum over the generator's true substrate, with noise: 0.50 % against
//! 0.50 % on seed 7, 0.29 % against 0.35 % on seed 413, 0.08-0.29 % against 0.05-0.24 % on
//! ten ordinary seeds. It needs the texture around the plate to be the texture under it;
//! where it is not (other films, structures at the static layer's level) the figure is an
//! estimate of the same kind as the short-range one, and the larger of the two is taken.

use rayon::prelude::*;
use rustfft::FftPlanner;
use rustfft::num_complex::Complex;

/// Fewer still pixels than this leave the long-range uncertainty unmeasured.
pub const MIN_STILL_PX: usize = 4096;

/// A lag's autocovariance is used where at least this many still pixel pairs show it.
const MIN_PAIRS: f64 = 100.0;

/// A still pixel's values over the learning frames vary by at most this many times the
/// frame's median pixel variance (mostly still pixels: the temporal noise), plus 0.25 DN^2
/// (a noise-free recording's median is 0).
const STILL_VAR_RATIO: f32 = 3.0;

/// A still pixel's level lies within this many texture rms of the static layer's level.
const LEVEL_RMS: f64 = 4.0;

/// The sensor pixels that see the static layer directly, and the values there.
pub struct Still {
    /// Row-major, `width * height`.
    pub px: Vec<bool>,
    /// The reference's texture there, less its local mean ([`DETREND_PX`]); 0 elsewhere.
    pub values: Vec<f32>,
    /// The texture's variance less the temporal noise's, DN^2 (the autocovariance at lag 0).
    pub lag0: f64,
    pub count: usize,
}

/// The pixels of the frames (`u16`, with their strides, `w` x `h`; at least 3) that stay
/// still and whose `reference` value (in the reference's units: the frames' values times
/// `gain`) lies within [`LEVEL_RMS`] texture `rms` of the static `level`. None with fewer
/// than [`MIN_STILL_PX`].
pub fn still_pixels(
    frames: &[(&[u16], usize)],
    gain: Option<&[f32]>,
    reference: &[f32],
    (w, h): (usize, usize),
    level: f64,
    rms: f64,
) -> Option<Still> {
    let n = frames.len();
    if n < 3 {
        return None;
    }
    // frame `f`'s row `y` in the reference's units, into `out`
    let row_into = |f: usize, y: usize, out: &mut [f32]| {
        let (px, stride) = frames[f];
        let src = &px[y * stride..y * stride + w];
        match gain {
            Some(g) => {
                for ((o, v), g) in out.iter_mut().zip(src).zip(&g[y * w..(y + 1) * w]) {
                    *o = *v as f32 * g;
                }
            }
            None => {
                for (o, v) in out.iter_mut().zip(src) {
                    *o = *v as f32;
                }
            }
        }
    };
    // each pixel's variance over the frames, row by row (about the first frame's value)
    let mut var = vec![0.0f32; w * h];
    var.par_chunks_exact_mut(w)
        .enumerate()
        .for_each(|(y, out)| {
            let (mut first, mut cur) = (vec![0.0f32; w], vec![0.0f32; w]);
            let (mut s1, mut s2) = (vec![0.0f32; w], vec![0.0f32; w]);
            row_into(0, y, &mut first);
            for f in 1..n {
                row_into(f, y, &mut cur);
                for (((a, b), c), d) in s1.iter_mut().zip(&mut s2).zip(&cur).zip(&first) {
                    let e = c - d;
                    *a += e;
                    *b += e * e;
                }
            }
            let nf = n as f32;
            for ((o, a), b) in out.iter_mut().zip(&s1).zip(&s2) {
                *o = (b - a * a / nf) / (nf - 1.0);
            }
        });
    let mut sample: Vec<f32> = var.iter().step_by(7).copied().collect();
    let mid = sample.len() / 2;
    let median = *sample.select_nth_unstable_by(mid, f32::total_cmp).1;
    let limit = STILL_VAR_RATIO * median + 0.25;
    let px: Vec<bool> = var
        .iter()
        .zip(reference)
        .map(|(v, r)| *v <= limit && (*r as f64 - level).abs() < LEVEL_RMS * rms)
        .collect();
    let count = px.iter().filter(|v| **v).count();
    if count < MIN_STILL_PX {
        return None;
    }
    // the texture less its local mean over the still pixels (vignetting and large dust are
    // filled from the neighbours as they are; what is left is what the fill gets wrong)
    let values = detrended(reference, &px, (w, h), DETREND_PX);
    // lag 0 less the temporal noise: half the mean square difference of the last two frames
    // (neither is the reference, which may be the first), the second scaled to the first's
    // brightness
    let [mut sa, mut sb, mut saa, mut sab, mut sbb, mut c0] = [0.0f64; 6];
    let (mut ra, mut rb) = (vec![0.0f32; w], vec![0.0f32; w]);
    for y in 0..h {
        row_into(n - 1, y, &mut ra);
        row_into(n - 2, y, &mut rb);
        for x in (0..w).filter(|&x| px[y * w + x]) {
            let (va, vb) = (ra[x] as f64, rb[x] as f64);
            sa += va;
            sb += vb;
            saa += va * va;
            sab += va * vb;
            sbb += vb * vb;
            c0 += (values[y * w + x] as f64).powi(2);
        }
    }
    // sum (a - r b)^2
    let ratio = if sb > 0.0 { sa / sb } else { 1.0 };
    let d2 = saa - 2.0 * ratio * sab + ratio * ratio * sbb;
    let c = count as f64;
    let lag0 = (c0 / c - d2 / c / 2.0).max(0.0);
    Some(Still {
        px,
        values,
        lag0,
        count,
    })
}

/// The half-width, px, of the box whose mean over the still pixels is taken out of the
/// texture (the fill reaches 6 px from what was seen; vignetting and dust vary over tens).
const DETREND_PX: usize = 16;

/// `v` less its mean over the pixels of `m` in a box of `2 r + 1` px around each (0 off
/// `m`), by summed-area tables.
fn detrended(v: &[f32], m: &[bool], (w, h): (usize, usize), r: usize) -> Vec<f32> {
    let (sw, sh) = (w + 1, h + 1);
    let mut sv = vec![0.0f64; sw * sh];
    let mut sn = vec![0.0f64; sw * sh];
    for y in 0..h {
        let (mut rv, mut rn) = (0.0f64, 0.0f64);
        for x in 0..w {
            let k = y * w + x;
            if m[k] {
                rv += v[k] as f64;
                rn += 1.0;
            }
            let s = (y + 1) * sw + x + 1;
            sv[s] = sv[s - sw] + rv;
            sn[s] = sn[s - sw] + rn;
        }
    }
    let boxed = |t: &[f64], x0: usize, y0: usize, x1: usize, y1: usize| {
        t[y1 * sw + x1] - t[y0 * sw + x1] - t[y1 * sw + x0] + t[y0 * sw + x0]
    };
    let mut out = vec![0.0f32; w * h];
    out.par_chunks_exact_mut(w)
        .enumerate()
        .for_each(|(y, row)| {
            let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
            for (x, o) in row.iter_mut().enumerate() {
                let k = y * w + x;
                if !m[k] {
                    continue;
                }
                let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
                let n = boxed(&sn, x0, y0, x1, y1);
                *o = (v[k] as f64 - boxed(&sv, x0, y0, x1, y1) / n) as f32;
            }
        });
    out
}

/// The variance of `<g, dS>` for `dS` a field with the autocovariance of the texture over
/// the `still` pixels (`w` x `h`, row-major; `g` on a box of `size` pixels from `origin`,
/// row-major), at every lag that [`MIN_PAIRS`] pixel pairs show; lag 0 from
/// [`Still::lag0`]. The texture is taken within half the box's size around the box (the
/// transforms' size grows with the region's: on a 1534x1024 frame this takes a quarter off
/// them). None when it comes out not positive: the estimate need not be positive definite,
/// and where the functional's autocorrelation spans many lags of both signs its sum cancels
/// (1534x1024 sinusoid: -2e-8 with a quarter of the box around it, 3e-8 with half, 5e-8
/// over the whole frame, against 2e-8 from the short-range model; a spectrum clipped at 0
/// is positive but doubles the figure on every recording).
pub fn functional_variance(
    g: &[f64],
    [x0, y0]: [usize; 2],
    [bw, bh]: [usize; 2],
    still: &Still,
    (w, h): (usize, usize),
) -> Option<f64> {
    let values = &still.values;
    let (xa, xb) = (x0.saturating_sub(bw / 2), (x0 + bw + bw / 2).min(w));
    let (ya, yb) = (y0.saturating_sub(bh / 2), (y0 + bh + bh / 2).min(h));
    let (rw, rh) = (xb - xa, yb - ya);
    let (nx, ny) = (smooth_size(rw + bw), smooth_size(rh + bh));
    let zero = Complex::new(0.0f32, 0.0);
    let (mut sum, mut c) = (0.0f64, 0usize);
    for y in ya..yb {
        let span = y * w + xa..y * w + xb;
        for (v, _) in values[span.clone()]
            .iter()
            .zip(&still.px[span])
            .filter(|(_, s)| **s)
        {
            sum += *v as f64;
            c += 1;
        }
    }
    if (c as f64) < MIN_PAIRS {
        return None;
    }
    let mean = sum / c as f64;
    // the texture (real) and the still pixels' indicator (imaginary), transformed together
    let mut x = vec![zero; nx * ny];
    x.par_chunks_exact_mut(nx)
        .take(rh)
        .enumerate()
        .for_each(|(y, row)| {
            for (xx, o) in row[..rw].iter_mut().enumerate() {
                let k = (y + ya) * w + xx + xa;
                if still.px[k] {
                    *o = Complex::new((values[k] as f64 - mean) as f32, 1.0);
                }
            }
        });
    let mut gg = vec![zero; nx * ny];
    gg.par_chunks_exact_mut(nx)
        .take(bh)
        .zip(g.par_chunks_exact(bw))
        .for_each(|(row, src)| {
            for (o, v) in row.iter_mut().zip(src) {
                *o = Complex::new(*v as f32, 0.0);
            }
        });
    let mut planner = FftPlanner::new();
    fft2(&mut planner, &mut x, nx, ny, false);
    fft2(&mut planner, &mut gg, nx, ny, false);
    // |A|^2 + i |B|^2 from X = A + i B (A, B the transforms of the two real parts)
    let spectra: Vec<Complex<f32>> = (0..nx * ny)
        .into_par_iter()
        .with_min_len(nx)
        .map(|k| {
            let (kx, ky) = (k % nx, k / nx);
            let m = ((ny - ky) % ny) * nx + (nx - kx) % nx;
            let (p, q) = (x[k], x[m].conj());
            let a = (p + q) * 0.5;
            let b = (p - q) * Complex::new(0.0f32, -0.5);
            Complex::new(a.norm_sqr(), b.norm_sqr())
        })
        .collect();
    x = spectra;
    fft2(&mut planner, &mut x, nx, ny, true);
    // the autocovariance at every lag (0 where too few pairs show it), and its spectrum
    let norm = (nx * ny) as f32;
    x.par_iter_mut().enumerate().for_each(|(k, v)| {
        // whole counts, within the transforms' rounding
        let pairs = (v.im / norm).round();
        let cov = if k == 0 {
            still.lag0 as f32
        } else if pairs < MIN_PAIRS as f32 {
            0.0
        } else {
            v.re / norm / pairs
        };
        *v = Complex::new(cov, 0.0);
    });
    fft2(&mut planner, &mut x, nx, ny, false);
    // sum_d A_G(d) C(d) = sum_k |FFT G(k)|^2 P(k) / (nx ny), P the spectrum of the
    // estimated autocovariance, in rows summed in their order (the same arithmetic on any
    // number of threads)
    let rows: Vec<f64> = x
        .par_chunks_exact(nx)
        .zip(gg.par_chunks_exact(nx))
        .map(|(pr, gr)| {
            pr.iter()
                .zip(gr)
                .map(|(p, g)| g.norm_sqr() as f64 * p.re as f64)
                .sum::<f64>()
        })
        .collect();
    let var = rows.iter().sum::<f64>() / (nx * ny) as f64;
    (var > 0.0).then_some(var)
}

/// The smallest size at least `n` whose only prime factors are 2, 3 and 5.
fn smooth_size(n: usize) -> usize {
    (n.max(1)..)
        .find(|&m| {
            let mut k = m;
            for p in [2, 3, 5] {
                while k % p == 0 {
                    k /= p;
                }
            }
            k == 1
        })
        .expect("a smooth size exists")
}

/// The 2-D discrete Fourier transform of `d` (`nx` per row, `ny` rows) in place, forward or
/// inverse (unnormalised): the rows, then the columns through a transposed copy.
fn fft2(
    planner: &mut FftPlanner<f32>,
    d: &mut [Complex<f32>],
    nx: usize,
    ny: usize,
    inverse: bool,
) {
    let plan = |planner: &mut FftPlanner<f32>, n| {
        if inverse {
            planner.plan_fft_inverse(n)
        } else {
            planner.plan_fft_forward(n)
        }
    };
    let (fx, fy) = (plan(planner, nx), plan(planner, ny));
    let rows = |data: &mut [Complex<f32>], f: &std::sync::Arc<dyn rustfft::Fft<f32>>, n| {
        data.par_chunks_mut(n * 8).for_each(|block| {
            let mut scratch = vec![Complex::new(0.0, 0.0); f.get_inplace_scratch_len()];
            for row in block.chunks_exact_mut(n) {
                f.process_with_scratch(row, &mut scratch);
            }
        });
    };
    rows(d, &fx, nx);
    let mut t = vec![Complex::new(0.0, 0.0); nx * ny];
    transpose(d, &mut t, nx, ny);
    rows(&mut t, &fy, ny);
    transpose(&t, d, ny, nx);
}

/// `dst` (`h` per row, `w` rows) = the transpose of `src` (`w` per row, `h` rows), in
/// blocks of rows of `dst`.
fn transpose(src: &[Complex<f32>], dst: &mut [Complex<f32>], w: usize, h: usize) {
    dst.par_chunks_mut(h * 16)
        .enumerate()
        .for_each(|(b, block)| {
            let x0 = b * 16;
            for y in 0..h {
                for (i, row) in block.chunks_exact_mut(h).enumerate() {
                    row[y] = src[y * w + x0 + i];
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The variance by FFT against the direct double sum, on a small frame with a random
    /// texture, some pixels still: `sum_{q, q'} g(q) g(q') C(q - q')` with `C` counted
    /// directly over the still pixel pairs.
    #[test]
    fn the_functional_variance_is_the_direct_double_sum() {
        let (w, h) = (40usize, 30usize);
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut u = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let values: Vec<f32> = (0..w * h)
            .map(|k| (10.0 * ((k % w) as f64 * 0.7).sin() + 3.0 * u()) as f32)
            .collect();
        let px: Vec<bool> = (0..w * h).map(|_| u() < 0.8).collect();
        let count = px.iter().filter(|v| **v).count();
        // a box whose region (half its size around it) is the whole frame
        let ([x0, y0], [bw, bh]) = ([10usize, 8usize], [20usize, 16usize]);
        let g: Vec<f64> = (0..bw * bh).map(|_| u()).collect();
        let still = Still {
            px: px.clone(),
            values: values.clone(),
            lag0: 42.0,
            count,
        };
        let got = functional_variance(&g, [x0, y0], [bw, bh], &still, (w, h)).unwrap();
        let mean = (0..w * h)
            .filter(|&k| px[k])
            .map(|k| values[k] as f64)
            .sum::<f64>()
            / count as f64;
        // the autocovariance at every lag the box's pairs take, counted directly
        let (lx, ly) = (bw as i64 - 1, bh as i64 - 1);
        let mut cov = vec![None; ((2 * lx + 1) * (2 * ly + 1)) as usize];
        for dy in -ly..=ly {
            for dx in -lx..=lx {
                let (mut s, mut n) = (0.0f64, 0.0f64);
                for y in 0..h as i64 {
                    for x in 0..w as i64 {
                        let (x2, y2) = (x + dx, y + dy);
                        if x2 < 0 || y2 < 0 || x2 >= w as i64 || y2 >= h as i64 {
                            continue;
                        }
                        let k = (y * w as i64 + x) as usize;
                        let k2 = (y2 * w as i64 + x2) as usize;
                        if px[k] && px[k2] {
                            s += (values[k] as f64 - mean) * (values[k2] as f64 - mean);
                            n += 1.0;
                        }
                    }
                }
                let c = if dx == 0 && dy == 0 {
                    42.0
                } else {
                    s / n.max(1.0)
                };
                cov[((dy + ly) * (2 * lx + 1) + dx + lx) as usize] = (n >= MIN_PAIRS).then_some(c);
            }
        }
        let mut want = 0.0;
        for a in 0..bw * bh {
            for b in 0..bw * bh {
                let dx = (b % bw) as i64 - (a % bw) as i64;
                let dy = (b / bw) as i64 - (a / bw) as i64;
                if let Some(c) = cov[((dy + ly) * (2 * lx + 1) + dx + lx) as usize] {
                    want += g[a] * g[b] * c;
                }
            }
        }
        assert!(
            (got - want).abs() < 1e-5 * want.abs().max(1.0),
            "{got} against {want}"
        );
    }

    /// Seed 7 of the generator's 320x240 long run (4 cycles, noise and fixed-pattern noise)
    /// has an in-focus substrate whose filled part errs alike at every hole: its first-order
    /// scale error, `<G, S - S_filled>` with the generator's true substrate `S`, is +0.95 %,
    /// 4.2 times the short-range SE (0.23 %) and 1.9 times the long-range one (0.49 %). The
    /// long-range SE, from the texture around the plate, agrees with the same sum over the
    /// true substrate at every pixel (0.50 %).
    #[test]
    fn the_long_range_term_sees_a_fill_error_alike_at_every_hole() {
        use super::super::{FrameEstimator, Pose, Settings, layers};
        use crate::image::Image;
        use crate::roi::RoiLayout;
        use synth::{Recording, Scenario, SynthConfig};
        let rec = Recording::new(SynthConfig {
            scenario: Scenario::long_run_cycles(4),
            seed: 7,
            width: 320,
            height: 240,
            ..SynthConfig::default()
        })
        .unwrap();
        let (w, h) = (rec.width(), rec.height());
        let frames: Vec<Vec<u16>> = (0..16).map(|i| rec.render_frame(i)).collect();
        let mask = Image {
            width: w,
            height: h,
            data: rec.mask().iter().map(|&v| v as f32).collect(),
        };
        let layout = RoiLayout::from_mask(&mask, 32, std::path::Path::new("mask")).unwrap();
        let mut bg = Image::zeros(w, h);
        for (a, v) in bg.data.iter_mut().zip(rec.background_exposure(0)) {
            *a = v as f32;
        }
        let reference = Image::from_u16(w, h, w, &frames[0]);
        let mut fe = FrameEstimator::new(
            &reference,
            layout,
            Some(&bg),
            Some(&mask),
            Settings::default(),
        )
        .unwrap();
        let held: Vec<(&[u16], usize)> = frames.iter().map(|f| (&f[..], w)).collect();
        let (fit, _) = fe.separate_static(&held, 10).expect("separated");
        let u = fe
            .learn_static(&held, 10)
            .and_then(|r| r.scale)
            .expect("sized");
        let long = u
            .long_range_se
            .expect("the texture around the plate is seen");
        assert_eq!(u.scale_se, long.max(u.short_range_se));
        // the first-order scale error with the generator's true substrate
        let mut truth = vec![0.0f32; w * h];
        rec.render_optical_into(
            &synth::Pose {
                angle_deg: 0.0,
                tx_px: 1e5,
                ty_px: 0.0,
            },
            &mut truth,
        );
        let poses: Vec<Pose> = fe.learned.iter().flatten().copied().collect();
        let f = layers::scale_functional(
            &fe.templates,
            &fe.centres,
            &fe.weights,
            fe.o,
            &poses,
            &fit.observed,
            3,
            (w, h),
        )
        .unwrap();
        let ([x0, y0], [bw, bh]) = (f.origin, f.size);
        let mut first_order = 0.0;
        for (k, g) in f.g.iter().enumerate() {
            let q = (k / bw + y0) * w + k % bw + x0;
            first_order += g * (fit.statics[q] - truth[q]) as f64;
        }
        // the same sum over the true substrate at every pixel
        let every = vec![true; w * h];
        let values = detrended(&truth, &every, (w, h), DETREND_PX);
        let lag0 = values.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / (w * h) as f64;
        let true_se = functional_variance(
            &f.g,
            [x0, y0],
            [bw, bh],
            &Still {
                px: every,
                values,
                lag0,
                count: w * h,
            },
            (w, h),
        )
        .unwrap()
        .sqrt();
        println!(
            "seed 7: first-order scale error {:+.3} %, SE short-range {:.3} %, long-range {:.3} % \
             (the true substrate's {:.3} %)",
            100.0 * first_order,
            100.0 * u.short_range_se,
            100.0 * long,
            100.0 * true_se
        );
        assert!(
            first_order.abs() > 3.0 * u.short_range_se,
            "{first_order} {u:?}"
        );
        assert!(first_order.abs() < 2.5 * u.scale_se, "{first_order} {u:?}");
        assert!(
            (0.7..1.4).contains(&(long / true_se)),
            "long-range {long} against the true substrate's {true_se}"
        );
    }

    #[test]
    fn smooth_sizes_have_only_small_factors() {
        assert_eq!(smooth_size(7), 8);
        assert_eq!(smooth_size(1534 + 700), 2250);
        assert_eq!(smooth_size(1), 1);
    }
}
