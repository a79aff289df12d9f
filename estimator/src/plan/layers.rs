//! Static content inside the mask: the two-layer model of the image.
//!
//! The substrate seen through the etch holes, in focus under a surface-micromachined plate,
//! stays still while the plate moves. Compared pixel by pixel with the reference, it pulls
//! every ROI towards zero motion. Weights fixed to the reference cannot remove it: at the
//! hole edges the point-spread function mixes the moving edge with the static substrate.
//!
//! The model: at sensor pixel `x` of frame `k` with pose `T_k`, plate point `u = T_k^-1 x`,
//!
//! ```text
//! I_k(x) = A(u) + H(u) S(x)
//! ```
//!
//! `A` is the plate's own appearance and `H` how much of the static layer it lets through
//! (its blurred transmission: 1 inside a hole, 0 on the plate, in between at the edges);
//! both move with the plate. `S` is the static layer on the sensor. The reference frame is
//! `A + H S` at the identity, so the residual the gradient method drives to zero becomes
//! `I_k(T_k q) - H(q) S(T_k q) - A(q)`, exact at the true pose.
//!
//! The layers come from frames with known poses (the first frames of a run, measured
//! without the model):
//! 1. **Two classes.** Otsu's threshold splits the reference over the ROIs; each class's
//!    interior is the class eroded by [`EDGE_PX`]. The class that shows the static layer is
//!    the one whose values change along the plate's path, measured as the correlation of
//!    neighbouring pixels' changes (white noise does not correlate; a texture does). It must
//!    change there clearly more than the other class does, and clearly more than it changes
//!    at fixed sensor pixels (dust on the optics over a bright plate changes along the
//!    plate's path too, but the plate's grain then changes under the sensor's pixels).
//!    Otherwise there is no static layer to take out and nothing is separated.
//! 2. **The static layer `S`** at a sensor pixel is the mean of the frames in which a hole
//!    interior lies over it; pixels never seen so are filled from their neighbours.
//! 3. **The transmission `H`**: 1 in the hole interiors, 0 in the plate interiors, and at
//!    the edges the mixing ratio of the reference, `H = (B - Ref) / (B - S)` (alpha
//!    matting), with `B` the plate's brightness filled in from the plate interior.
//! 4. **The plate** `A = Ref - H S`.
//!
//! Measured on the generator's in-focus substrate (noise-free +/-1 deg calibration, see the
//! accuracy tests): with the true layers the error is that of a uniform substrate.

use super::{Pose, Unapply};
use crate::automask::{erode, otsu};
use crate::image::Image;
use crate::interp::Spline;
use rayon::prelude::*;

/// Below this ratio of the contrast between the plate and the static layer to the static
/// layer's own texture (rms), the separation is poorly conditioned and the log says so: the
/// transmission at the hole edges, `(B - Ref) / (B - S)`, then divides by a contrast the
/// texture moves by a good part of itself. Measured (probe of 2026-12-21): the generator's
/// default 460 DN against 10.8 DN rms (42) and its other sweep cases (14 or more) are
/// measured right; a substrate at 550 DN under a plate at 450 (ratio 4.4, 2.3 with twice
/// the texture) gave calibration frames `ok` but 12-44 mdeg off, 650 under 350 with 8 %
/// texture (5.8) a long run's p-p 11 mdeg low, and 700 under 300 with 12 % texture (4.8)
/// one of four sinusoids' p-p 12 mdeg low.
pub const WEAK_CONTRAST: f64 = 10.0;

/// Above this ratio of [`motion_share`]'s `still` to its `moving`, the log warns that a good
/// part of what the ROIs see stays still and pulls every angle towards zero. Measured on the
/// learning frames: 0.001-0.006 on every recording of `scripts/sweep.sh` checked (the
/// generator's default, a bright or strongly textured substrate, low light, 0.3 and 0.7
/// um/px, NA 0.25, big holes, weak grain, the long runs), and on the probe's failures 0.039
/// (a 320x240 long run at 650 / 350 DN with 8 % texture, p-p 11 mdeg low), 0.056 (550 /
/// 450 DN calibration, 12 mdeg off), 0.11 (700 / 300 DN with 12 % texture, p-p 12 mdeg
/// low), 0.25 (550 / 450 DN with 8 % texture, 38 of 64 frames wrong) and 0.62 (substrate and
/// plate both at 500 DN: 30-60 % low).
pub const STILL_SHARE_WARN: f64 = 0.02;

/// The relative pull towards zero motion that content which stays still may leave in every
/// angle and translation, as a share of the measured value, bounded from [`motion_share`]'s
/// `[moving, still]`: 0 where `r = still / moving` is within [`STILL_SHARE_WARN`] (the static
/// layer's separation, where the recording has one, takes it out: the generator's
/// recordings, `r` = 0.001-0.006, are measured right), else `r`. The gradient method weighs
/// each pixel's residual by its gradient: for a small motion `d` the still content's
/// residual, `grad S . d`, pulls the estimate by `G_S / (G_S + G_M)` of `d` (`G`: the two
/// kinds of content's gradient energy, whose ratio `still / moving` measures), which leaves
/// `G_M / (G_S + G_M)` of it: the pull is `r` times what is measured. A motion beyond the
/// still texture's correlation length pulls less, and a separated layer takes out part of
/// it, so this is a bound. Measured against it (2026-12-21, the probe's bright substrates):
/// a 550 / 450 DN calibration, `r` 0.056, errors up to 1.2 % of the angle; a 550 / 450 DN
/// sinusoid with 8 % texture, `r` 0.20, errors 3-14 %; a 500 / 500 DN sinusoid, `r` 0.62,
/// errors 80-220 % of the measured angle (45-69 % of the true one).
pub fn still_pull([moving, still]: [f64; 2]) -> f64 {
    let r = still / moving.max(1e-12);
    if r > STILL_SHARE_WARN && r.is_finite() {
        r
    } else {
        0.0
    }
}

/// Above this [`still_pull`], every frame that would be `ok` is `untrusted` instead: the
/// scale of the motion is not known to better than a tenth, ten times the thesis's
/// accuracy over +/-1 deg (10 mdeg). The probe's 550 / 450 DN sinusoid with 8 % texture
/// (`r` 0.20, errors 3-14 %) and 500 / 500 DN (0.62) lie above it, the 550 / 450 DN
/// calibration (0.056, errors within 1.2 %) below, `ok` with the pull in its SEs.
pub const STILL_UNTRUSTED: f64 = 0.1;

/// How much the texture inside the ROIs (`region`, the reference's pixels) changes over
/// `frames` at fixed sensor pixels and along the plate's path: `[moving, still]`, DN^2 (see
/// [`change`]). Content that moves with the plate changes on the sensor and not along its
/// path; content that stays still, the other way round. Where `still` exceeds `moving`,
/// most of what the ROIs see does not move with the plate, and every estimate is pulled
/// towards zero motion (a substrate as bright as the plate: the holes' edges vanish and
/// its texture outweighs the plate's grain; the probe's 500 / 500 DN sinusoid came out 30-60
/// % low, every frame `ok`).
pub fn motion_share(
    region: &[bool],
    w: usize,
    frames: &[(&Spline, Pose)],
    o: [f64; 2],
) -> [f64; 2] {
    let mut pixels = every_second(region, w);
    // an even subsample beyond MOTION_SHARE_POINTS
    let step = pixels.len().div_ceil(MOTION_SHARE_POINTS).max(1);
    if step > 1 {
        pixels = pixels.into_iter().step_by(step).collect();
    }
    [
        change(&pixels, w, frames, o, false, region),
        change(&pixels, w, frames, o, true, region),
    ]
}

/// At most this many pixels enter [`motion_share`] (an even subsample beyond): its two means
/// are then known to about 1 %, far finer than the 3x margins of [`STILL_SHARE_WARN`] on
/// either side, and a 1534x1024 frame's 105 ROIs take 24 ms of the start instead of 109
/// (a 640x480 frame's 16 ROIs of 64 px hold exactly this many on every second row and
/// column).
const MOTION_SHARE_POINTS: usize = 16_384;

/// The pixels of `mask` (`w` per row) on every second row and column (that have a right
/// neighbour): the sample [`change`] takes.
fn every_second(mask: &[bool], w: usize) -> Vec<usize> {
    (0..mask.len())
        .filter(|&k| {
            mask[k] && (k % w).is_multiple_of(2) && (k / w).is_multiple_of(2) && k % w + 1 < w
        })
        .collect()
}

/// ROIs per partial sum of [`scale_uncertainty`].
const SCALE_CHUNK: usize = 16;

/// The width of the band around a class boundary where the point-spread function mixes the
/// two layers, px (a well-focused objective sampled at about 2 px per resolution element).
pub const EDGE_PX: usize = 2;

/// Plate pixels beyond the ROIs that enter the model (the spline of `A` and `H` reaches 2 px).
const MARGIN: usize = 4;

/// The static class's texture must change along the plate's path this many times more than
/// the plate's own class does. The plate is rigid, but what is fixed on the sensor over it
/// (dust on the optics, vignetting, pixel gain without a flat field) changes along its path
/// too: measured 3.7 DN^2 on the plate against 14.6 through the holes on the generator's
/// noisy sinusoid (0.4 deg p-p), 0 against 65 on its noise-free calibration (+/-1 deg).
/// It must also change along the path this many times more than on the sensor: with the
/// faint substrate of the demo, the bright plate (dust over it) changes by 4.7 DN^2 along
/// its path against 1.0 through the holes, but by 3.3 on the sensor; the in-focus
/// substrate changes by 14-86 along the path and by -4..18 on the sensor.
const STATIC_RATIO: f64 = 2.0;

/// The separated layers, on full-frame grids (`plate` and `hole` in reference coordinates,
/// `statics` on the sensor).
pub struct Layers {
    pub plate: Vec<f32>,
    pub hole: Vec<f32>,
    pub statics: Vec<f32>,
    /// Where the static layer was seen through a hole interior (elsewhere it is filled).
    pub observed: Vec<bool>,
    /// The texture variance seen along the plate's path by the static class and the plate's
    /// class, and by the static class on the sensor (DN^2; see step 1 of the module's
    /// description).
    pub change: [f64; 3],
    /// Whether the static class is the bright one.
    pub bright_static: bool,
    /// The mean levels of the plate's class interior (in the reference) and of the
    /// observed static layer, DN.
    pub levels: [f64; 2],
    /// The observed static layer's texture ([`observed_texture`]; None with too little of
    /// it observed).
    pub(super) texture: Option<ObservedTexture>,
    /// The sensor pixels that see the static layer directly (set by the caller, which has
    /// the frames' pixels: [`super::texture::still_pixels`]).
    pub still: Option<super::texture::Still>,
}

/// The mean of `v` over the pixels of `m`, None when `m` has none.
fn mean_where(v: &[f32], m: &[bool]) -> Option<f32> {
    let (mut s, mut n) = (0.0f64, 0usize);
    for (x, _) in v.iter().zip(m).filter(|(_, k)| **k) {
        s += *x as f64;
        n += 1;
    }
    (n > 0).then(|| (s / n as f64) as f32)
}

/// The index of the pixel nearest to `p` in a `w` x `h` frame (`f64::round`, halves away
/// from zero), None outside it. Without a libm call: a comparison, an addition and a
/// truncation (two `round` calls per frame and sensor pixel were a tenth of the
/// separation's time).
#[inline]
fn nearest_pixel(p: [f64; 2], w: usize, h: usize) -> Option<usize> {
    let inside = |u: f64, n: usize| u > -0.5 && u < n as f64 - 0.5;
    (inside(p[0], w) && inside(p[1], h)).then(|| (p[1] + 0.5) as usize * w + (p[0] + 0.5) as usize)
}

/// `region` (w*h) grown by `m` pixels (square element).
fn dilate(region: &[bool], w: usize, h: usize, m: usize) -> Vec<bool> {
    let inverse: Vec<bool> = region.iter().map(|v| !v).collect();
    erode(&inverse, w, h, m).iter().map(|v| !v).collect()
}

/// Fills the pixels of `v` not `known` (and inside `within`) from their known 8-neighbours,
/// ring by ring, for at most `passes` rings; what is left gets `fallback`. Each ring reads
/// only what the rings before it filled. Only the ring's front is visited: the pixels next
/// to a known one, then those next to what the last ring filled (a scan of every unknown
/// pixel per ring took 60 ms of a 1534x1024 run's start).
fn fill(
    v: &mut [f32],
    known: &mut [bool],
    within: &[bool],
    w: usize,
    h: usize,
    passes: usize,
    fallback: f32,
) {
    // the 3x3 neighbourhood of pixel k (itself included), clipped to the frame, row by row
    let near = |k: usize| {
        let (x, y) = (k % w, k / w);
        let (x0, x1) = (x.saturating_sub(1), (x + 1).min(w - 1));
        (y.saturating_sub(1)..=(y + 1).min(h - 1)).flat_map(move |yy| yy * w + x0..=yy * w + x1)
    };
    let open = |k: usize, known: &[bool]| within[k] && !known[k];
    // the first ring's front: every open pixel with a known neighbour
    let mut front: Vec<usize> = (0..w * h)
        .into_par_iter()
        .with_min_len(w)
        .filter(|&k| open(k, known) && near(k).any(|j| known[j]))
        .collect();
    let mut queued = vec![false; w * h];
    let mut next: Vec<(usize, f32)> = Vec::new();
    for _ in 0..passes {
        if front.is_empty() {
            break;
        }
        next.clear();
        next.par_extend(front.par_iter().filter_map(|&k| {
            let (mut s, mut n) = (0.0f32, 0u32);
            for j in near(k) {
                if known[j] {
                    s += v[j];
                    n += 1;
                }
            }
            (n > 0).then(|| (k, s / n as f32))
        }));
        for &(k, val) in &next {
            v[k] = val;
            known[k] = true;
        }
        // the next ring's front: the open neighbours of what this ring filled
        front.clear();
        for &(k, _) in &next {
            for j in near(k) {
                if open(j, known) && !queued[j] {
                    queued[j] = true;
                    front.push(j);
                }
            }
        }
        for &k in &front {
            queued[k] = false;
        }
    }
    for k in (0..w * h).filter(|&k| open(k, known)) {
        v[k] = fallback;
    }
}

/// How much a class's values change together at neighbouring pixels over the frames: the
/// mean over `pixels` of the frames' covariance of the values at `q` and `q + (1, 0)`.
/// `along_path`: at the plate points `q` (where the frames show them); otherwise at the
/// sensor pixels `q`, in the frames where the plate points seen there lie in `class` (a
/// static layer does not change there, a moving one does).
fn change(
    pixels: &[usize],
    w: usize,
    frames: &[(&Spline, Pose)],
    o: [f64; 2],
    along_path: bool,
    class: &[bool],
) -> f64 {
    let h = class.len() / w;
    let in_class = |p: [f64; 2]| nearest_pixel(p, w, h).is_some_and(|k| class[k]);
    let (s, n) = pixels
        .par_iter()
        .map(|&k| {
            let q = [(k % w) as f64, (k / w) as f64];
            let q1 = [q[0] + 1.0, q[1]];
            let mut vals = [[0.0f64; 2]; 64];
            let mut m = 0;
            for (spl, p) in frames.iter().take(64) {
                let (a, b) = if along_path {
                    (p.apply(o, q), p.apply(o, q1))
                } else if in_class(p.unapply(o, q)) && in_class(p.unapply(o, q1)) {
                    (q, q1)
                } else {
                    continue;
                };
                if spl.inside(a[0], a[1]) && spl.inside(b[0], b[1]) {
                    vals[m] = [spl.sample(a[0], a[1]) as f64, spl.sample(b[0], b[1]) as f64];
                    m += 1;
                }
            }
            if m < 3 {
                return (0.0, 0.0);
            }
            let mean = vals[..m]
                .iter()
                .fold([0.0; 2], |a, v| [a[0] + v[0], a[1] + v[1]]);
            let mean = [mean[0] / m as f64, mean[1] / m as f64];
            let c = vals[..m]
                .iter()
                .map(|v| (v[0] - mean[0]) * (v[1] - mean[1]))
                .sum::<f64>()
                / (m - 1) as f64;
            (c, 1.0)
        })
        .reduce(|| (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
    if n > 0.0 { s / n } else { 0.0 }
}

/// Separates the static layer from the plate (see the module's description). `reference`
/// is the (flat-fielded) reference, `region` the plate pixels to model (the ROIs), `frames`
/// the splines of frames measured at `Pose`s about `o` (the reference may be one of them,
/// at the identity). None when no class shows a static layer.
pub fn separate(
    reference: &Image,
    region: &[bool],
    frames: &[(&Spline, Pose)],
    o: [f64; 2],
) -> Option<Layers> {
    let (w, h) = (reference.width, reference.height);
    let plate_px = dilate(region, w, h, MARGIN);
    let rv = &reference.data;
    let values: Vec<f32> = rv
        .iter()
        .zip(&plate_px)
        .filter(|(_, p)| **p)
        .map(|(v, _)| *v)
        .collect();
    let t = otsu(&values)?;
    let bright: Vec<bool> = rv
        .iter()
        .zip(&plate_px)
        .map(|(v, p)| *p && *v > t)
        .collect();
    let dark: Vec<bool> = rv
        .iter()
        .zip(&plate_px)
        .map(|(v, p)| *p && *v <= t)
        .collect();
    let (bi, di) = (erode(&bright, w, h, EDGE_PX), erode(&dark, w, h, EDGE_PX));
    let sample = |m: &[bool]| every_second(m, w);
    let (pb, pd) = (sample(&bi), sample(&di));
    let (cb, cd) = (
        change(&pb, w, frames, o, true, &bi),
        change(&pd, w, frames, o, true, &di),
    );
    let bright_static = cb > cd;
    let (hole_in, plate_in) = if bright_static { (bi, di) } else { (di, bi) };
    let (path, other) = if bright_static { (cb, cd) } else { (cd, cb) };
    // the static class must also stay still on the sensor (see STATIC_RATIO)
    let on_sensor = if bright_static { &pb } else { &pd };
    let still = change(on_sensor, w, frames, o, false, &hole_in);
    let change = [path, other, still];
    if !(path > STATIC_RATIO * other.max(0.0)
        && path > STATIC_RATIO * still.max(0.0)
        && path > 1e-6)
    {
        return None;
    }
    // the sensor pixels that some frame's plate region covers, with the 4x4 taps a sample
    // there reads: each sensor pixel mapped back into each frame's plate coordinates lands
    // within 3 px of a plate pixel (a gather in parallel rows; the scatter of every plate
    // pixel's taps took 0.32 s of a 1534x1024 run's start)
    let near_plate = dilate(&plate_px, w, h, 3);
    // a sensor pixel that some frame maps back onto `near_plate` lies within that frame's
    // reach of it (+1 for the rounding)
    let reach = frames
        .iter()
        .map(|(_, p)| p.reach(o, w, h))
        .fold(0.0f64, f64::max);
    let candidate = dilate(&near_plate, w, h, reach.ceil() as usize + 1);
    let back: Vec<Unapply> = frames.iter().map(|(_, p)| p.unapplier(o)).collect();
    let mut sensor_px = vec![false; w * h];
    sensor_px
        .par_chunks_exact_mut(w)
        .zip(candidate.par_chunks_exact(w))
        .enumerate()
        .for_each(|(y, (row, near))| {
            for (x, covered) in row.iter_mut().enumerate().filter(|(x, _)| near[*x]) {
                *covered = back.iter().any(|b| {
                    nearest_pixel(b.at([x as f64, y as f64]), w, h).is_some_and(|k| near_plate[k])
                });
            }
        });
    // 2. the static layer: the mean of the frames that show it through a hole interior
    let mut known = vec![false; w * h];
    let mut statics = vec![0.0f32; w * h];
    statics
        .par_chunks_exact_mut(w)
        .zip(known.par_chunks_exact_mut(w))
        .enumerate()
        .for_each(|(y, (srow, krow))| {
            for x in 0..w {
                if !sensor_px[y * w + x] {
                    continue;
                }
                let xs = [x as f64, y as f64];
                let (mut s, mut n) = (0.0f64, 0u32);
                for ((spl, _), b) in frames.iter().zip(&back) {
                    let Some(k) = nearest_pixel(b.at(xs), w, h) else {
                        continue;
                    };
                    if hole_in[k] && spl.inside(xs[0], xs[1]) {
                        s += spl.sample(xs[0], xs[1]) as f64;
                        n += 1;
                    }
                }
                if n > 0 {
                    srow[x] = (s / n as f64) as f32;
                    krow[x] = true;
                }
            }
        });
    let level = mean_where(&statics, &known)?;
    let observed = known.clone();
    fill(
        &mut statics,
        &mut known,
        &sensor_px,
        w,
        h,
        2 * EDGE_PX + 2,
        level,
    );
    // the plate's brightness near the edges, from its interior
    let mut bplate = rv.clone();
    let mut bknown = plate_in.clone();
    let plate_level = mean_where(rv, &plate_in)?;
    fill(
        &mut bplate,
        &mut bknown,
        &plate_px,
        w,
        h,
        2 * EDGE_PX + 2,
        plate_level,
    );
    // 3. the transmission: 1 and 0 in the two classes' interiors; at the edges the
    // reference's mixing ratio of the plate's brightness and the static layer
    let mut hole = vec![0.0f32; w * h];
    for k in (0..w * h).filter(|&k| plate_px[k]) {
        hole[k] = if hole_in[k] {
            1.0
        } else if plate_in[k] {
            0.0
        } else {
            let (bv, sv) = (bplate[k], statics[k]);
            let contrast = bv - sv;
            if contrast.abs() > 1e-3 * (bv.abs() + sv.abs()) {
                ((bv - rv[k]) / contrast).clamp(0.0, 1.0)
            } else if (rv[k] > t) == bright_static {
                1.0
            } else {
                0.0
            }
        };
    }
    // 4. the plate
    let plate: Vec<f32> = rv
        .iter()
        .zip(&hole)
        .zip(&statics)
        .map(|((r, hv), sv)| r - hv * sv)
        .collect();
    let texture = observed_texture(&observed, &statics, w);
    Some(Layers {
        plate,
        hole,
        statics,
        observed,
        change,
        bright_static,
        levels: [plate_level as f64, level as f64],
        texture,
        still: None,
    })
}

/// The observed static layer's variance, DN^2, and the sigma, px, of the Gaussian-filtered
/// white noise whose neighbours correlate as its do (see [`scale_uncertainty`]).
#[derive(Clone, Copy, Debug)]
pub(super) struct ObservedTexture {
    var: f64,
    sigma: f64,
}

impl ObservedTexture {
    /// The texture's spread, DN rms.
    pub(super) fn rms(&self) -> f64 {
        self.var.sqrt()
    }

    /// The correlation length, px.
    pub(super) fn sigma(&self) -> f64 {
        self.sigma
    }
}

/// [`ObservedTexture`] of `statics` over the `observed` pixels (`w` per row); None with too
/// few of them or no spread.
fn observed_texture(observed: &[bool], statics: &[f32], w: usize) -> Option<ObservedTexture> {
    let ks: Vec<usize> = (0..observed.len()).filter(|&k| observed[k]).collect();
    if ks.len() < 16 {
        return None;
    }
    let mean = ks.iter().map(|&k| statics[k] as f64).sum::<f64>() / ks.len() as f64;
    let var = ks
        .iter()
        .map(|&k| (statics[k] as f64 - mean).powi(2))
        .sum::<f64>()
        / ks.len() as f64;
    let (mut c1, mut n1) = (0.0f64, 0usize);
    for &k in &ks {
        if k % w + 1 < w && observed[k + 1] {
            c1 += (statics[k] as f64 - mean) * (statics[k + 1] as f64 - mean);
            n1 += 1;
        }
    }
    if n1 < 8 || var <= 0.0 {
        return None;
    }
    // a Gaussian-filtered white noise correlates at lag 1 as exp(-1 / (4 sigma^2))
    let rho = (c1 / n1 as f64 / var).clamp(0.05, 0.95);
    Some(ObservedTexture {
        var,
        sigma: (-1.0 / (4.0 * rho.ln())).sqrt(),
    })
}

/// The angle's relative (scale) uncertainty left by the static layer where no hole interior
/// showed it during the learning frames (there it is filled from its neighbours, and wrong
/// by about its own texture's spread).
///
/// The filled values' error is modelled as a random field with the statics' own spread and
/// correlation length (measured over the observed pixels: a Gaussian-filtered white noise
/// whose neighbours correlate as the observed texture's do). To first order, a change `dS`
/// of the static layer moves ROI `i`'s translation in frame `k` by
/// `R(a_k) N_i sum_q g(q) H(q) (dS(T_k q) - dS(q))` (the Newton step of the fine stage with
/// the model's residual `frame - H S(T q) - (Ref - H S(q))`), and the angle by the rigid
/// fit's sensitivity `w_i (u_y, -u_x) / sum w |u|^2` to each ROI's translation. The scale
/// error is the regression slope of those angle changes on the learning frames' angles, a
/// linear functional `<G, dS>` of the field; its standard deviation, for the field
/// `dS = spread / |K| (K * white)` on the filled pixels (`M`), is
/// `spread / |K| * |K * (M G)|`: no random draws.
///
/// Measured: 0.22-0.27 % on the generator's 320x240 long runs (8 random draws of the field
/// through the whole estimator: 0.23-0.32 %), 0.09-0.11 % on its 640x480 sinusoids (draws
/// 0.11-0.14 %), 0.022 % on the +/-1 deg calibration (draws 0.016 %). The scale errors left
/// on those recordings: -0.32..+0.43 % over 16 seeds (0.23 % rms; seed 7 +1.1 %),
/// -0.10..+0.26 %, +0.035 %. The accuracy test
/// `static_layer_scale_uncertainty_matches_random_draws` checks it against 16 draws.
///
/// That is [`ScaleUncertainty::short_range_se`]; `scale_se` is the larger of it and
/// `long_range_se`, the same functional against the texture's autocovariance at every lag
/// ([`super::texture`]), which sees a fill error alike at every hole.
pub(super) fn scale_uncertainty(
    functional: &Functional,
    ObservedTexture { var, sigma }: ObservedTexture,
    long_range_se: Option<f64>,
) -> ScaleUncertainty {
    let r = texture_reach(sigma);
    let Functional {
        g,
        size: [bw, bh],
        observed: seen,
        sampled,
        ..
    } = functional;
    let (bw, bh) = (*bw, *bh);
    let kern: Vec<f64> = (0..=2 * r)
        .map(|i| {
            let d = i as f64 - r as f64;
            (-d * d / (2.0 * sigma * sigma)).exp()
        })
        .collect();
    let knorm2: f64 = {
        let s1: f64 = kern.iter().map(|v| v * v).sum();
        s1 * s1
    };
    // each output the taps' sum in their order, the taps that fall outside the box left
    // out; along y, whole rows at a time
    let blur_x = |src: &[f64]| -> Vec<f64> {
        let mut out = vec![0.0f64; bw * bh];
        out.par_chunks_exact_mut(bw)
            .zip(src.par_chunks_exact(bw))
            .for_each(|(row, s)| {
                for (x, o) in row.iter_mut().enumerate() {
                    let mut acc = 0.0;
                    if x >= r && x + r < bw {
                        for (kv, v) in kern.iter().zip(&s[x - r..=x + r]) {
                            acc += kv * v;
                        }
                    } else {
                        for (j, kv) in kern.iter().enumerate() {
                            if let Some(v) = (x + j).checked_sub(r).and_then(|xx| s.get(xx)) {
                                acc += kv * v;
                            }
                        }
                    }
                    *o = acc;
                }
            });
        out
    };
    let blur_y = |src: &[f64]| -> Vec<f64> {
        let mut out = vec![0.0f64; bw * bh];
        out.par_chunks_exact_mut(bw)
            .enumerate()
            .for_each(|(y, row)| {
                for (j, kv) in kern.iter().enumerate() {
                    let Some(yy) = (y + j).checked_sub(r).filter(|yy| *yy < bh) else {
                        continue;
                    };
                    for (o, v) in row.iter_mut().zip(&src[yy * bw..(yy + 1) * bw]) {
                        *o += kv * v;
                    }
                }
            });
        out
    };
    let kg = blur_y(&blur_x(g));
    let norm2: f64 = kg.iter().map(|v| v * v).sum();
    let short_range_se = (var / knorm2 * norm2).sqrt();
    ScaleUncertainty {
        scale_se: long_range_se.map_or(short_range_se, |l| l.max(short_range_se)),
        short_range_se,
        long_range_se,
        spread: var.sqrt(),
        sigma_px: sigma,
        observed: *seen,
        sampled: *sampled,
    }
}

/// The margin, px, of the short-range texture model's blur (3 sigma).
pub(super) fn texture_reach(sigma: f64) -> usize {
    (3.0 * sigma).ceil() as usize
}

/// The functional `G` of [`scale_uncertainty`], on a box that holds every sensor pixel the
/// ROIs reach at `poses`, with `pad` px of margin.
#[allow(clippy::too_many_arguments)]
pub(super) fn scale_functional(
    templates: &[super::template::Template],
    centres: &[[f64; 2]],
    weights: &[f64],
    o: [f64; 2],
    poses: &[Pose],
    observed: &[bool],
    pad: usize,
    (w, h): (usize, usize),
) -> Option<Functional> {
    if poses.len() < 3 {
        return None;
    }
    // the rigid fit's angle sensitivity to each ROI's translation (sensor axes)
    let (sw, sx, sy) = centres
        .iter()
        .zip(weights)
        .fold((0.0, 0.0, 0.0), |(s, x, y), (c, w)| {
            (s + w, x + w * c[0], y + w * c[1])
        });
    let (cx, cy) = (sx / sw, sy / sw);
    let suu: f64 = centres
        .iter()
        .zip(weights)
        .map(|(c, w)| w * ((c[0] - cx).powi(2) + (c[1] - cy).powi(2)))
        .sum();
    let sens: Vec<[f64; 2]> = centres
        .iter()
        .zip(weights)
        .map(|(c, w)| [w * (c[1] - cy) / suu, -w * (c[0] - cx) / suu])
        .collect();
    // the slope's weights over the frames
    let am = poses.iter().map(|p| p.angle).sum::<f64>() / poses.len() as f64;
    let saa: f64 = poses.iter().map(|p| (p.angle - am).powi(2)).sum();
    if saa <= 0.0 {
        return None;
    }
    // G: the slope's linear functional of dS, on a box of sensor pixels that holds every
    // point the ROIs' pixels reach, with `pad` px of margin (the short-range model's blur)
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for tp in templates.iter().filter(|tp| !tp.hole.is_empty()) {
        for p in [tp.px[0], tp.px[tp.px.len() - 1]] {
            for pose in poses.iter().chain([&Pose::default()]) {
                let x = pose.apply(o, [p[0] as f64, p[1] as f64]);
                for i in 0..2 {
                    lo[i] = lo[i].min(x[i]);
                    hi[i] = hi[i].max(x[i]);
                }
            }
        }
    }
    if lo[0] > hi[0] {
        return None;
    }
    let pad = (pad + 3) as f64;
    let x0 = (lo[0] - pad).floor().max(0.0) as usize;
    let y0 = (lo[1] - pad).floor().max(0.0) as usize;
    let x1 = ((hi[0] + pad).ceil() as usize).min(w);
    let y1 = ((hi[1] + pad).ceil() as usize).min(h);
    let (bw, bh) = (x1 - x0, y1 - y0);
    let trig: Vec<(f64, f64, f64)> = poses
        .iter()
        .map(|p| {
            let (sn, cs) = p.angle.sin_cos();
            (sn, cs, (p.angle - am) / saa)
        })
        .collect();
    let scatter = |mut g: Vec<f64>, (tp, s): (&super::template::Template, &[f64; 2])| {
        if tp.hole.is_empty() {
            return g;
        }
        for (pose, &(sn, cs, ak)) in poses.iter().zip(&trig) {
            // v = N^T R(-a) s: the angle's sensitivity to the template-axes step
            let rr = [cs * s[0] - sn * s[1], sn * s[0] + cs * s[1]];
            let n = tp.newton;
            let v = [
                n[0][0] * rr[0] + n[1][0] * rr[1],
                n[0][1] * rr[0] + n[1][1] * rr[1],
            ];
            for (k, p) in tp.px.iter().enumerate() {
                let hv = tp.hole[k] as f64;
                if hv.abs() < 1e-4 {
                    continue;
                }
                let coef = ak * hv * (v[0] * tp.gx[k] as f64 + v[1] * tp.gy[k] as f64);
                let (qx, qy) = (p[0] as f64 - o[0], p[1] as f64 - o[1]);
                // `Pose::apply` with the pose's sine and cosine
                let x = cs * qx + sn * qy + o[0] + pose.t[0] - x0 as f64;
                let y = -sn * qx + cs * qy + o[1] + pose.t[1] - y0 as f64;
                // x, y >= 0: truncation is the floor, without a libm call
                if x < 0.0 || y < 0.0 {
                    continue;
                }
                let (ix, iy) = (x as usize, y as usize);
                if ix + 1 >= bw || iy + 1 >= bh {
                    continue;
                }
                let (tx, ty) = (x - ix as f64, y - iy as f64);
                let b = iy * bw + ix;
                g[b] += coef * (1.0 - tx) * (1.0 - ty);
                g[b + 1] += coef * tx * (1.0 - ty);
                g[b + bw] += coef * (1.0 - tx) * ty;
                g[b + bw + 1] += coef * tx * ty;
                g[(p[1] as usize - y0) * bw + p[0] as usize - x0] -= coef;
            }
        }
        g
    };
    // boxes of a fixed number of ROIs each (a few MB each at 1534x1024), summed in their
    // order: the same arithmetic on any number of threads
    let grids: Vec<Vec<f64>> = templates
        .par_chunks(SCALE_CHUNK)
        .zip(sens.par_chunks(SCALE_CHUNK))
        .map(|(tps, ss)| {
            tps.iter()
                .zip(ss)
                .fold(vec![0.0f64; bw * bh], |g, (tp, s)| scatter(g, (tp, s)))
        })
        .collect();
    let mut g = vec![0.0f64; bw * bh];
    g.par_chunks_mut(bw).enumerate().for_each(|(y, row)| {
        for grid in &grids {
            for (a, b) in row.iter_mut().zip(&grid[y * bw..(y + 1) * bw]) {
                *a += b;
            }
        }
    });
    drop(grids);
    // only the filled pixels are uncertain (counted among those the model samples)
    let (mut sampled, mut seen) = (0usize, 0usize);
    for (y, row) in g.chunks_exact_mut(bw).enumerate() {
        for (x, gv) in row.iter_mut().enumerate() {
            if *gv != 0.0 {
                sampled += 1;
                if observed[(y + y0) * w + x + x0] {
                    seen += 1;
                    *gv = 0.0;
                }
            }
        }
    }
    Some(Functional {
        g,
        origin: [x0, y0],
        size: [bw, bh],
        observed: seen,
        sampled,
    })
}

/// The scale error's linear functional of the static layer's error `dS` on the filled
/// pixels (see [`scale_uncertainty`]): `g` on the box of `size` sensor pixels from
/// `origin`, 0 at the observed pixels.
pub(super) struct Functional {
    pub g: Vec<f64>,
    pub origin: [usize; 2],
    pub size: [usize; 2],
    pub observed: usize,
    pub sampled: usize,
}

/// See [`scale_uncertainty`].
#[derive(Clone, Copy, Debug)]
pub struct ScaleUncertainty {
    /// The angle's relative standard error (a fraction of the angle): the larger of the
    /// two below.
    pub scale_se: f64,
    /// With the texture correlated over a pixel or two (the closed form).
    pub short_range_se: f64,
    /// With the texture's own autocovariance at every lag, measured where the sensor sees
    /// the static layer directly ([`super::texture`]); None where too little of it is seen.
    pub long_range_se: Option<f64>,
    /// The observed static layer's spread, DN, and correlation length, px.
    pub spread: f64,
    pub sigma_px: f64,
    /// Sensor pixels whose static layer the model samples (through a transmission above
    /// 1e-4), and those of them a hole interior showed (the others are filled).
    pub observed: usize,
    pub sampled: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The pull is 0 up to the warning's share (the separated layer takes it out there), then
    /// the share itself: a shrink by `r / (1 + r)` of the truth is `r` of what is measured.
    #[test]
    fn still_pull_is_the_share_above_the_warning() {
        assert_eq!(still_pull([100.0, 0.5]), 0.0);
        assert_eq!(still_pull([100.0, 100.0 * STILL_SHARE_WARN]), 0.0);
        assert!((still_pull([100.0, 5.6]) - 0.056).abs() < 1e-15);
        assert_eq!(still_pull([0.0, 0.0]), 0.0);
        assert!(still_pull([0.0, 1.0]) > STILL_UNTRUSTED);
        // a true motion d measured as d G_M / (G_M + G_S): the pull times the measured value
        // makes up the difference
        let (gm, gs, d) = (3.0, 0.6, 2.0);
        let measured = d * gm / (gm + gs);
        assert!((measured * (1.0 + still_pull([gm, gs])) - d).abs() < 1e-12);
    }

    #[test]
    fn nearest_pixel_rounds_as_f64_round_does() {
        let (w, h) = (7usize, 5usize);
        let plain = |p: [f64; 2]| {
            let (x, y) = (p[0].round(), p[1].round());
            (x >= 0.0 && y >= 0.0 && x < w as f64 && y < h as f64)
                .then(|| y as usize * w + x as usize)
        };
        let values = [
            -1.0,
            -0.5,
            -0.49,
            -0.0,
            0.0,
            0.3,
            0.5,
            0.51,
            1.5,
            2.49,
            3.5,
            4.5,
            4.51,
            5.5,
            6.49,
            6.5,
            7.0,
            f64::NAN,
        ];
        for &x in &values {
            for &y in &values {
                assert_eq!(nearest_pixel([x, y], w, h), plain([x, y]), "({x}, {y})");
            }
        }
    }

    #[test]
    fn fill_fills_ring_by_ring_from_known_neighbours() {
        // a 6x4 frame: two known pixels, the rest within except the last column
        let (w, h) = (6usize, 4usize);
        let mut v = vec![0.0f32; w * h];
        let mut known = vec![false; w * h];
        (v[0], known[0]) = (4.0, true);
        (v[w + 1], known[w + 1]) = (8.0, true);
        let within: Vec<bool> = (0..w * h).map(|k| k % w != w - 1).collect();
        fill(&mut v, &mut known, &within, w, h, 2, -1.0);
        // ring 1: the neighbours of the known pixels, from them alone
        assert_eq!(v[1], 6.0); // (4 + 8) / 2
        assert_eq!(v[2], 8.0);
        assert_eq!(v[2 * w + 2], 8.0);
        // ring 2: from ring 1 and the known pixels; (0, 3) sees (0, 2) and (1, 2) of ring 1
        assert_eq!(v[3 * w], (v[2 * w] + v[2 * w + 1]) / 2.0);
        assert!(known[3 * w]);
        // beyond two rings: the fallback; outside `within`: untouched
        assert_eq!(v[4], -1.0);
        assert!(!known[4]);
        assert_eq!(v[w - 1], 0.0);
    }
}
