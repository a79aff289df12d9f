//! Periodic structure: a perforated plate's etch-hole grid and its comb repeat, so a pose
//! shifted by one period can fit a frame almost as well as the true one, and the
//! coarse-to-fine fit can lock onto a neighbouring period without any residual telling.
//!
//! At plan time [`find_periods`] measures the reference's self-similarity over the ROIs at
//! every integer shift within a radius and keeps the shifts where the ROIs look alike (local
//! minima of the mean squared difference well below its median): the candidate periods. Per
//! frame, [`Hypotheses::check`] compares the converged pose with the pose shifted by each
//! period, at full resolution over every ROI, through the frame's spline. Each hypothesis's
//! sum of squared residuals is taken after one linear (Gauss-Newton) translation step, so a
//! period known to a fraction of a pixel still scores as well as it can. What tells the
//! periods apart is the non-periodic content: grain, specks, defects, the outline.
//!
//! Decision, with `var_r` the residual variance per pixel at the estimate (noise of both
//! images, `2 sigma^2`), `n` the pixels compared and `D` the excess squared residual of a
//! period hypothesis over the estimate. With `d` the difference between the two periods'
//! content, `E[D] = sum d^2` and `Var[D] = 4 var_r sum d^2 + 3 n var_r^2`: the second term is
//! the noise of D when the periods are alike (d = 0; the frame's noise enters the two sums at
//! different pixels). So `z = D / sqrt(4 var_r D + 3 n var_r^2)`. D < 0 beyond that noise (a
//! neighbouring period fits better): the fit locked onto the wrong period and restarts
//! there. z below [`AMBIGUITY_Z`]: the periods cannot be told apart, the frame is
//! `ambiguous`.

use super::template::Template;
use crate::image::Image;
use crate::interp::{LANES, Spline, lane};
use crate::rigid::rotate;
use rayon::prelude::*;

/// Separation (in noise standard deviations) below which two periods are not told apart.
/// 5 sigma: with a handful of candidate periods per frame and frames by the million, a
/// false `ok` from noise alone stays below one in a million frames.
pub const AMBIGUITY_Z: f64 = 5.0;

/// Most candidate periods kept (the strongest self-similarities).
const MAX_PERIODS: usize = 8;

/// A shift is a candidate period when its mean squared difference is below this fraction
/// of the median over all shifts.
const ALIKE: f64 = 0.35;

/// Every STRIDE-th ROI row (whole rows: a sixteenth of the pixels, read as contiguous
/// lines) enters the per-frame check: the periods' separation z grows as the square root
/// of the pixels compared, and on the project's recordings it is 50-100 at every second
/// pixel, so a sixteenth of them (z 17.6 or more) keeps a wide margin over [`AMBIGUITY_Z`] at
/// an eighth of the cost. A frame found ambiguous so is checked again on every row
/// ([`Frame::stride`] 1), which has 4x the z: a plate with little non-periodic content
/// (the generator's wide periodic plate at 800x600, seed 5: 3 of 11 frames) is told apart
/// there.
pub(super) const STRIDE: usize = 16;

/// With more than [`DENSE_MAX`] shifts to score (a plate that moved far), a first pass
/// takes every SPARSE-th row: z falls by half, and the hypotheses that pass it are scored
/// again on every row.
pub(super) const SPARSE: usize = 64;
pub(super) const DENSE_MAX: usize = 64;

/// The period check compares hypotheses on the residual low-passed along each ROI row by
/// this binomial 9-tap filter (`[1, 2, 1] / 4` four times; sigma 1.4 px). What tells the
/// periods apart is the plate's own non-periodic content, its grain, at wavelengths of
/// 13-67 px, which the filter keeps; what stays still on the sensor and is white, the pixel
/// gain, favours a pose that puts the ROIs within a pixel of their places in the reference,
/// and the filter takes out 80 % of its power, as of the shot noise's. On a plate with a
/// third of the grain moving about one hole pitch (13.3 px), the unfiltered residual made
/// the pose one pitch nearer zero motion fit better by 5-16 sigma (4 of 16 frames a pitch
/// off, or `ambiguous`); filtered, every frame is right, and a plate with only periodic
/// content stays `ambiguous` (z -2.1..-0.3).
const LOWPASS: [f32; 9] = [
    1.0 / 256.0,
    8.0 / 256.0,
    28.0 / 256.0,
    56.0 / 256.0,
    70.0 / 256.0,
    56.0 / 256.0,
    28.0 / 256.0,
    8.0 / 256.0,
    1.0 / 256.0,
];

/// [`LOWPASS`]'s half width: the first and last this many pixels of a row have no output.
const LOWPASS_HALF: usize = 4;

/// How much more the sum of squares of low-passed white noise varies than that of as many
/// independent values of the same variance: the sum over lags of its squared
/// autocorrelation, `C(32, 16) / C(16, 8)^2` for [`LOWPASS`]. The z of [`check`] is divided
/// by its square root, so that 5 sigma means what it did.
const LOWPASS_VAR_GAIN: f64 = 601_080_390.0 / (12_870.0 * 12_870.0);

/// Residuals a row is low-passed by at a time ([`RowLowpass`]).
const LOWPASS_CHUNK: usize = 256;

/// Shifts closer than this to zero are the peak of the autocorrelation itself, not a period.
const MIN_PERIOD_PX: f64 = 4.0;

/// At most this many ROI pixels enter the self-similarity (an even subsample of the stride-2
/// grid beyond it): a mean over 16,384 differences is known to about 1 %, far finer than
/// the contrast of a period's minimum, and the plan's cost stays at that of a 640x480
/// frame whatever the frame size.
const MAX_POINTS: usize = 16_384;

/// Shifts longer than this, px, are scored on every [`FAR_EVERY`]-th of those points: the
/// long periods (a common multiple of two pitches) are few and their minima deep, and the
/// annulus out to a 64-px radius holds 6x the shifts of this disc.
const NEAR_PX: i64 = 24;
const FAR_EVERY: usize = 4;

/// The ROI points of [`find_periods`]' self-similarity (x, y, value), with their pixel
/// indices and bounding box: a shift that keeps the box inside the frame needs no test per
/// point.
struct Points {
    pts: Vec<(i64, i64, f32)>,
    idx: Vec<(usize, f32)>,
    lo: [i64; 2],
    hi: [i64; 2],
}

impl Points {
    fn new(pts: Vec<(i64, i64, f32)>, w: i64) -> Self {
        let idx = pts
            .iter()
            .map(|&(x, y, v)| ((y * w + x) as usize, v))
            .collect();
        let (mut lo, mut hi) = ([i64::MAX; 2], [i64::MIN; 2]);
        for &(x, y, _) in &pts {
            lo = [lo[0].min(x), lo[1].min(y)];
            hi = [hi[0].max(x), hi[1].max(y)];
        }
        Self { pts, idx, lo, hi }
    }

    /// The mean squared difference between the points' values and the image (`w` x `h`)
    /// at the points shifted by `d`, over those that stay inside; None when fewer than half
    /// do. Four partial sums (the additions' latency, not the loads, bound one sum).
    fn mean_square_diff(&self, data: &[f32], w: i64, h: i64, d: [i64; 2]) -> Option<f64> {
        let n_all = self.pts.len();
        let inside = self.lo[0] + d[0] >= 0
            && self.lo[1] + d[1] >= 0
            && self.hi[0] + d[0] < w
            && self.hi[1] + d[1] < h;
        if inside && n_all > 0 {
            let off = d[1] * w + d[0];
            let at = |&(k, v): &(usize, f32)| {
                let e = (data[(k as i64 + off) as usize] - v) as f64;
                e * e
            };
            let mut acc = [0.0f64; 4];
            let mut quads = self.idx.chunks_exact(4);
            for q in &mut quads {
                for (a, p) in acc.iter_mut().zip(q) {
                    *a += at(p);
                }
            }
            let rest: f64 = quads.remainder().iter().map(at).sum();
            let sum = (acc[0] + acc[1]) + (acc[2] + acc[3]) + rest;
            return Some(sum / n_all as f64);
        }
        let (mut acc, mut n) = (0.0f64, 0usize);
        for &(x, y, v) in &self.pts {
            let (u, q) = (x + d[0], y + d[1]);
            if u >= 0 && q >= 0 && u < w && q < h {
                let e = (data[(q * w + u) as usize] - v) as f64;
                acc += e * e;
                n += 1;
            }
        }
        (n > 0 && n * 2 >= n_all).then(|| acc / n as f64)
    }
}

/// The candidate periods of a reference (shifts of the content, px, reference axes).
pub(super) fn find_periods(refimg: &Image, templates: &[Template], radius: usize) -> Vec<[f64; 2]> {
    let (w, h) = (refimg.width as i64, refimg.height as i64);
    let r = radius as i64;
    let side = (2 * r + 1) as usize;
    // ROI pixels on a stride-2 grid (a quarter of them: plenty for a mean)
    let mut pts: Vec<(i64, i64, f32)> = Vec::new();
    for tp in templates {
        for (k, p) in tp.px.iter().enumerate() {
            if p[0] % 2 == 0 && p[1] % 2 == 0 {
                pts.push((p[0] as i64, p[1] as i64, tp.refv[k]));
            }
        }
    }
    if pts.is_empty() {
        return Vec::new();
    }
    let every = pts.len().div_ceil(MAX_POINTS);
    if every > 1 {
        pts = pts.into_iter().step_by(every).collect();
    }
    let far: Vec<(i64, i64, f32)> = pts.iter().copied().step_by(FAR_EVERY).collect();
    let (near_set, far_set) = (Points::new(pts, w), Points::new(far, w));
    let mut s = vec![f64::NAN; side * side];
    // one row of shifts per task (each shift's sum in the same order on any thread)
    s.par_chunks_mut(side).enumerate().for_each(|(j, row)| {
        let dy = j as i64 - r;
        for dx in -r..=r {
            let set = if dx * dx + dy * dy > NEAR_PX * NEAR_PX {
                &far_set
            } else {
                &near_set
            };
            if let Some(m) = set.mean_square_diff(&refimg.data, w, h, [dx, dy]) {
                row[(dx + r) as usize] = m;
            }
        }
    });
    let mut finite: Vec<f64> = s.iter().copied().filter(|v| v.is_finite()).collect();
    if finite.is_empty() {
        return Vec::new();
    }
    finite.sort_by(f64::total_cmp);
    let median = finite[finite.len() / 2];
    let at = |i: i64, j: i64| -> f64 {
        if i < 0 || j < 0 || i >= side as i64 || j >= side as i64 {
            f64::NAN
        } else {
            s[j as usize * side + i as usize]
        }
    };
    let mut found: Vec<(f64, [f64; 2])> = Vec::new();
    for j in 1..side as i64 - 1 {
        for i in 1..side as i64 - 1 {
            let v = at(i, j);
            let (dx, dy) = ((i - r) as f64, (j - r) as f64);
            if !v.is_finite() || v > ALIKE * median || dx.hypot(dy) < MIN_PERIOD_PX {
                continue;
            }
            let mut minimum = true;
            for (a, b) in [
                (-1, -1),
                (0, -1),
                (1, -1),
                (-1, 0),
                (1, 0),
                (-1, 1),
                (0, 1),
                (1, 1),
            ] {
                let u = at(i + a, j + b);
                if u.is_finite() && u < v {
                    minimum = false;
                }
            }
            if !minimum {
                continue;
            }
            // sub-pixel position: a parabola through the neighbours on each axis
            let sub = |m: f64, c: f64, p: f64| {
                let den = m - 2.0 * c + p;
                if den > 0.0 && m.is_finite() && p.is_finite() {
                    (0.5 * (m - p) / den).clamp(-0.5, 0.5)
                } else {
                    0.0
                }
            };
            let ox = sub(at(i - 1, j), v, at(i + 1, j));
            let oy = sub(at(i, j - 1), v, at(i, j + 1));
            found.push((v, [dx + ox, dy + oy]));
        }
    }
    found.sort_by(|a, b| a.0.total_cmp(&b.0));
    basis_first(found.into_iter().map(|(_, d)| d).collect())
}

/// The candidates (strongest first) cut to [`MAX_PERIODS`], after the lattice's basis: the
/// shortest and the shortest independent of it (see [`lattice`]), whatever their rank. A
/// larger search radius finds many multiples of a grid's periods, which could otherwise
/// crowd the primitive ones out of the strongest few.
fn basis_first(mut found: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
    let norm = |p: &[f64; 2]| p[0].hypot(p[1]);
    let shortest = |v: &[[f64; 2]], keep: &dyn Fn(&[f64; 2]) -> bool| {
        (0..v.len())
            .filter(|&i| keep(&v[i]))
            .min_by(|&a, &b| norm(&v[a]).total_cmp(&norm(&v[b])))
    };
    let mut out = Vec::with_capacity(MAX_PERIODS);
    if let Some(i) = shortest(&found, &|_| true) {
        let p1 = found.remove(i);
        out.push(p1);
        if let Some(j) = shortest(&found, &|p| independent(&p1, p)) {
            let p2 = found.remove(j);
            out.push(p2);
            if let Some(q) = refine_basis(p1, p2, &found) {
                out.copy_from_slice(&q);
            }
        }
    }
    out.extend(
        found
            .into_iter()
            .take(MAX_PERIODS.saturating_sub(out.len())),
    );
    out
}

/// The basis `p1`, `p2` fitted by least squares to itself and every candidate that lies
/// within a quarter of the shorter period of a lattice point `i p1 + j p2`: each period is
/// known to a few hundredths of a pixel from its own minimum (a parabola through the
/// neighbours), and a slip of 8 pitches multiplies that error by 8. On the wide plate at
/// 1024x768 (seed 8) the row period came out 13.39 px against 13.33 from its multiples (40.0
/// and 53.39 px), so the lattice point 8 pitches off missed the true pose by 0.45 px and
/// frames came back `ok` 104 px off. None when the candidates do not pin both directions.
fn refine_basis(p1: [f64; 2], p2: [f64; 2], rest: &[[f64; 2]]) -> Option<[[f64; 2]; 2]> {
    let det = p1[0] * p2[1] - p1[1] * p2[0];
    let tol = 0.25 * p1[0].hypot(p1[1]).min(p2[0].hypot(p2[1]));
    // normal equations of c = i p1 + j p2 over (i, j): [sii sij; sij sjj] [p1; p2] = [si; sj]
    let (mut sii, mut sij, mut sjj) = (0.0, 0.0, 0.0);
    let (mut si, mut sj) = ([0.0f64; 2], [0.0f64; 2]);
    for c in [p1, p2].iter().chain(rest) {
        // lattice coordinates of c
        let i = ((c[0] * p2[1] - c[1] * p2[0]) / det).round();
        let j = ((p1[0] * c[1] - p1[1] * c[0]) / det).round();
        let fit = [i * p1[0] + j * p2[0], i * p1[1] + j * p2[1]];
        if (i == 0.0 && j == 0.0) || (c[0] - fit[0]).hypot(c[1] - fit[1]) > tol {
            continue;
        }
        sii += i * i;
        sij += i * j;
        sjj += j * j;
        for k in 0..2 {
            si[k] += i * c[k];
            sj[k] += j * c[k];
        }
    }
    let d = sii * sjj - sij * sij;
    if d.partial_cmp(&1e-9) != Some(std::cmp::Ordering::Greater) {
        return None;
    }
    Some([
        [
            (sjj * si[0] - sij * sj[0]) / d,
            (sjj * si[1] - sij * sj[1]) / d,
        ],
        [
            (sii * sj[0] - sij * si[0]) / d,
            (sii * sj[1] - sij * si[1]) / d,
        ],
    ])
}

/// Whether `p` is not along `p1` (more than about 17 degrees from it).
fn independent(p1: &[f64; 2], p: &[f64; 2]) -> bool {
    (p1[0] * p[1] - p1[1] * p[0]).abs() > 0.3 * p1[0].hypot(p1[1]) * p[0].hypot(p[1])
}

/// The outcome of the period check of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Verdict {
    /// Every candidate period fits clearly worse than the estimate (smallest z given).
    Distinct(f64),
    /// A candidate fits about as well: the smallest z.
    Ambiguous(f64),
    /// The candidate shift (frame axes, px) fits better: restart from the estimate + it.
    Better([f64; 2]),
}

/// One ROI's sums over the rows compared: the squared residuals, the weighted residuals
/// `b = sum g r` and the weights' moments `A = sum g g^T`, and the pixel count; for
/// [`whiteness`], the sums that regress the residual `r` on the plate's values `m` (a
/// gain and an offset) and correlate neighbours `r`, `r-` along the rows.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct RoiFit {
    ss: f64,
    b: [f64; 2],
    a: [f64; 3],
    n: usize,
    /// sum r, sum m, sum m^2, sum r m
    reg: [f64; 4],
    /// over neighbour pairs: sum r r-, sum (r m- + m r-), sum (r + r-), sum m m-,
    /// sum (m + m-), the pair count
    lag: [f64; 6],
}
impl RoiFit {
    /// One pixel: residual `r`, plate value `m`, weight `g`; `last` is the row's previous
    /// pixel (`None` at a row's start).
    #[inline]
    fn push(&mut self, r: f64, m: f64, g: [f64; 2], last: &mut Option<(f64, f64)>) {
        self.reg[0] += r;
        self.reg[1] += m;
        self.reg[2] += m * m;
        self.reg[3] += r * m;
        if let Some((lr, lm)) = *last {
            self.lag[0] += r * lr;
            self.lag[1] += r * lm + m * lr;
            self.lag[2] += r + lr;
            self.lag[3] += m * lm;
            self.lag[4] += m + lm;
            self.lag[5] += 1.0;
        }
        *last = Some((r, m));
        self.ss += r * r;
        self.b[0] += g[0] * r;
        self.b[1] += g[1] * r;
        self.a[0] += g[0] * g[0];
        self.a[1] += g[0] * g[1];
        self.a[2] += g[1] * g[1];
        self.n += 1;
    }

    fn add(&mut self, o: &RoiFit) {
        self.ss += o.ss;
        for (a, b) in self.reg.iter_mut().zip(&o.reg) {
            *a += b;
        }
        for (a, b) in self.lag.iter_mut().zip(&o.lag) {
            *a += b;
        }
        self.b = [self.b[0] + o.b[0], self.b[1] + o.b[1]];
        self.a = [self.a[0] + o.a[0], self.a[1] + o.a[1], self.a[2] + o.a[2]];
        self.n += o.n;
    }

    /// The squared residuals after the least-squares translation step over these sums
    /// (the drop is `b^T A^-1 b`); None without pixels.
    fn after_step(&self) -> Option<f64> {
        let [axx, axy, ayy] = self.a;
        let det = axx * ayy - axy * axy;
        if self.n == 0 || det <= 0.0 {
            return None;
        }
        let [bx, by] = self.b;
        let drop = (ayy * bx * bx - 2.0 * axy * bx * by + axx * by * by) / det;
        Some((self.ss - drop).max(0.0))
    }
}

/// ROI `tp`'s sums over every `stride`-th row at translation `t` and rotation `angle`;
/// None when it leaves the frame.
fn roi_fit(
    tp: &Template,
    spline: &Spline,
    statics: Option<&Spline>,
    (s, c): (f64, f64),
    t: [f64; 2],
    stride: usize,
) -> Option<RoiFit> {
    let at = |q| tp.point(t, (s, c), q);
    let mut f = RoiFit::default();
    // every stride-th row of the ROI, whole: contiguous lines of points
    for row in (0..tp.offs.len() / tp.cols).step_by(stride) {
        let k0 = row * tp.cols;
        let (p0, p1) = (at(tp.offs[k0]), at(tp.offs[k0 + tp.cols - 1]));
        if !spline.inside(p0[0], p0[1]) || !spline.inside(p1[0], p1[1]) {
            return None;
        }
        let mut last: Option<(f64, f64)> = None;
        tp.residuals_line(spline, statics, row, p0, [c, -s], |k, r| {
            let g = [tp.gx[k] as f64, tp.gy[k] as f64];
            f.push(r as f64, tp.refv[k] as f64, g, &mut last);
        });
    }
    Some(f)
}

/// The sums that [`RoiFit::after_step`] takes (the squared and weighted residuals, the
/// weights' moments and the pixel count) over the residual low-passed along the rows
/// ([`LOWPASS`]), without the whiteness sums: what [`check`] scores each hypothesis by.
/// Lane by lane, each row's sums in f32 (at most a few hundred terms) and the rows in f64,
/// as the fine stage sums them; a third of the check's time went to the per-pixel sums of
/// the whiteness it did not use.
#[multiversion::multiversion(targets("x86_64+avx2+fma"))]
fn roi_step_fit(
    tp: &Template,
    spline: &Spline,
    statics: Option<&Spline>,
    (s, c): (f64, f64),
    t: [f64; 2],
    stride: usize,
) -> Option<RoiFit> {
    let at = |q| tp.point(t, (s, c), q);
    let mut f = RoiFit::default();
    for row in (0..tp.offs.len() / tp.cols).step_by(stride) {
        let k0 = row * tp.cols;
        let (p0, p1) = (at(tp.offs[k0]), at(tp.offs[k0 + tp.cols - 1]));
        if !spline.inside(p0[0], p0[1]) || !spline.inside(p1[0], p1[1]) {
            return None;
        }
        let mut lp = RowLowpass::new(&tp.gx[k0..k0 + tp.cols], &tp.gy[k0..k0 + tp.cols]);
        tp.residual_blocks(spline, statics, row, p0, [c, -s], |_, m, r| lp.push(&r, m));
        let [ss, bx, by, axx, axy, ayy] = lp.finish();
        f.ss += ss;
        f.b = [f.b[0] + bx, f.b[1] + by];
        f.a = [f.a[0] + axx, f.a[1] + axy, f.a[2] + ayy];
        f.n += tp.cols.saturating_sub(2 * LOWPASS_HALF);
    }
    Some(f)
}

/// One ROI row's residuals, given in order, low-passed by [`LOWPASS`] a chunk at a time,
/// and the sums of [`roi_step_fit`] over the filtered values (the row's pixels but its
/// first and last [`LOWPASS_HALF`]): `r r`, `gx r`, `gy r`, `gx gx`, `gx gy`, `gy gy`, in
/// f32 lanes (a row holds at most a few hundred terms).
struct RowLowpass<'a> {
    gx: &'a [f32],
    gy: &'a [f32],
    /// Residuals not yet filtered: `buf[..len]`, the first at row pixel `start` (room for
    /// a chunk, the filter's reach and two blocks of lanes, which the last outputs read).
    buf: [f32; LOWPASS_CHUNK + 2 * LOWPASS_HALF + 2 * LANES],
    len: usize,
    start: usize,
    acc: [[f32; LANES]; 6],
}

impl<'a> RowLowpass<'a> {
    fn new(gx: &'a [f32], gy: &'a [f32]) -> Self {
        Self {
            gx,
            gy,
            buf: [0.0; LOWPASS_CHUNK + 2 * LOWPASS_HALF + 2 * LANES],
            len: 0,
            start: 0,
            acc: [[0.0; LANES]; 6],
        }
    }

    /// The next `m` residuals, `r[..m]` (a whole block is stored, in one vector store; what
    /// lies beyond `m` is overwritten by the next block).
    #[inline]
    fn push(&mut self, r: &[f32; LANES], m: usize) {
        self.buf[self.len..self.len + LANES].copy_from_slice(r);
        self.len += m;
        if self.len >= LOWPASS_CHUNK + 2 * LOWPASS_HALF {
            self.flush();
        }
    }

    /// Filters what the buffer holds and keeps the last `2 LOWPASS_HALF` residuals, which
    /// the next outputs need.
    fn flush(&mut self) {
        let outputs = self.len.saturating_sub(2 * LOWPASS_HALF);
        let mut j = 0;
        while j < outputs {
            let m = (outputs - j).min(LANES);
            // the filter's taps across the lanes (the buffer reaches LANES beyond the last
            // output; lanes from m on are set to 0)
            let mut v = [0.0f32; LANES];
            for (i, h) in LOWPASS.iter().enumerate() {
                let src = &self.buf[j + i..j + i + LANES];
                for l in 0..LANES {
                    v[l] += h * src[l];
                }
            }
            v[m..].iter_mut().for_each(|x| *x = 0.0);
            // the filtered value at buffer index j + i + LOWPASS_HALF
            let k = self.start + j + LOWPASS_HALF;
            let (gx, gy) = (lane(&self.gx[k..k + m]), lane(&self.gy[k..k + m]));
            for l in 0..LANES {
                self.acc[0][l] += v[l] * v[l];
                self.acc[1][l] += gx[l] * v[l];
                self.acc[2][l] += gy[l] * v[l];
                self.acc[3][l] += gx[l] * gx[l];
                self.acc[4][l] += gx[l] * gy[l];
                self.acc[5][l] += gy[l] * gy[l];
            }
            j += m;
        }
        if outputs > 0 {
            self.buf.copy_within(outputs..self.len, 0);
            self.start += outputs;
            self.len -= outputs;
        }
    }

    fn finish(mut self) -> [f64; 6] {
        self.flush();
        self.acc.map(|a| a.iter().map(|v| *v as f64).sum::<f64>())
    }
}

/// Most hypotheses one check scores (the lattice of [`lattice`] is cut to the nearest).
pub(super) const MAX_HYPOTHESES: usize = 1024;

/// The shifts to test against an estimate that may have slipped by up to `reach` px: every
/// combination `i p1 + j p2` of the two shortest independent candidate periods within
/// `reach` (at least the candidates themselves), nearest first, into `out` (cleared; at
/// most [`MAX_HYPOTHESES`], the reach shrunk to fit). The coarse stage can land several periods off when the plate
/// moved far since the warm start (the generator's wide periodic plate at 800x600: 5 hole
/// pitches along the rows and 1 across, 68 px), where the nearest periods are as wrong as
/// the estimate and only the true lattice point fits.
pub(super) fn lattice(periods: &[[f64; 2]], reach: f64, out: &mut Vec<[f64; 2]>) {
    let floor = periods.iter().map(|p| p[0].hypot(p[1])).fold(0.0, f64::max);
    lattice_from(periods, reach.max(floor), out);
}

/// The shifts of the check on a confirmed same-phase start, which lies within a fraction of
/// a pixel of a pose that passed the full check a cycle ago and cannot have slipped (see
/// `RECHECK_EVERY`): the candidates themselves and the lattice's nearest points, out to the
/// sum of the basis's lengths (`+-p1`, `+-p2`, `+-p1 +- p2`: the slips a start that went wrong
/// would make first). [`lattice`] reaches the longest candidate: with the holes' and the
/// fingers' common period (53 px) that is about 45 shifts on the generator's plate, against
/// 17 here, and the recheck cost twice a frame's fine stage.
pub(super) fn recheck_lattice(periods: &[[f64; 2]], out: &mut Vec<[f64; 2]>) {
    let norm = |p: &[f64; 2]| p[0].hypot(p[1]);
    let Some(p1) = periods
        .iter()
        .copied()
        .min_by(|a, b| norm(a).total_cmp(&norm(b)))
    else {
        out.clear();
        return;
    };
    let p2 = periods
        .iter()
        .filter(|p| independent(&p1, p))
        .map(norm)
        .fold(f64::INFINITY, f64::min);
    // a comb alone (one direction): +-p1, +-2 p1
    let reach = norm(&p1) + if p2.is_finite() { p2 } else { norm(&p1) };
    lattice_from(periods, reach, out);
}

/// The longest shift of [`recheck_lattice`], px (0 without periods): how far beyond the ROIs'
/// rows a recheck samples the frame.
pub(super) fn recheck_reach(periods: &[[f64; 2]]) -> f64 {
    let mut shifts = Vec::new();
    recheck_lattice(periods, &mut shifts);
    shifts.iter().map(|d| d[0].hypot(d[1])).fold(0.0, f64::max)
}

/// [`lattice`] out to `reach` exactly (the candidates beyond it appended).
fn lattice_from(periods: &[[f64; 2]], reach: f64, out: &mut Vec<[f64; 2]>) {
    out.clear();
    let norm = |p: &[f64; 2]| p[0].hypot(p[1]);
    let Some(p1) = periods
        .iter()
        .copied()
        .min_by(|a, b| norm(a).total_cmp(&norm(b)))
    else {
        return;
    };
    // the shortest one not along p1 (a comb alone has one direction)
    let p2 = periods
        .iter()
        .copied()
        .filter(|p| independent(&p1, p))
        .min_by(|a, b| norm(a).total_cmp(&norm(b)));
    // about pi reach^2 / cell lattice points (2 reach / |p1| along a comb): the nearest fit
    let cell = p2.map(|p| (p1[0] * p[1] - p1[1] * p[0]).abs());
    let room = 0.8 * (MAX_HYPOTHESES - periods.len()) as f64;
    let reach = match cell {
        Some(a) => reach.min((room * a / std::f64::consts::PI).sqrt()),
        None => reach.min(0.5 * room * norm(&p1)),
    };
    // |i| <= reach |p2| / cell and |j| <= reach |p1| / cell for every point within reach
    // (a skewed basis needs more steps along each than its own length suggests)
    let (n1, n2) = match (p2, cell) {
        (Some(q), Some(a)) if a > 0.0 => (
            (reach * norm(&q) / a).ceil() as i64 + 1,
            (reach * norm(&p1) / a).ceil() as i64 + 1,
        ),
        _ => ((reach / norm(&p1)).ceil() as i64 + 1, 0),
    };
    let q2 = p2.unwrap_or([0.0; 2]);
    // shell by shell (max(|i|, |j|) = r), so that a cut at the cap drops the farthest
    for r in 1..=n1.max(n2) {
        for i in -r.min(n1)..=r.min(n1) {
            for j in -r.min(n2)..=r.min(n2) {
                if i.abs().max(j.abs()) != r {
                    continue;
                }
                let d = [
                    i as f64 * p1[0] + j as f64 * q2[0],
                    i as f64 * p1[1] + j as f64 * q2[1],
                ];
                if norm(&d) <= reach + 1e-9 && out.len() < MAX_HYPOTHESES {
                    out.push(d);
                }
            }
        }
    }
    // the candidates themselves, where the lattice does not hold them (a period that is
    // not a lattice point: two structures of different pitch)
    for p in periods {
        if !out.iter().any(|d| (d[0] - p[0]).hypot(d[1] - p[1]) < 0.5) && out.len() < MAX_HYPOTHESES
        {
            out.push(*p);
        }
    }
    // unstable (in place, no allocation), ties broken by the components: a fixed order
    out.sort_unstable_by(|a, b| {
        norm(a)
            .total_cmp(&norm(b))
            .then(a[0].total_cmp(&b[0]))
            .then(a[1].total_cmp(&b[1]))
    });
}

/// How much of the residual at an estimate is structure rather than noise: the residual
/// variance per pixel and the correlation of neighbouring residuals along the rows, over
/// every [`STRIDE`]-th row of the `valid` ROIs. Noise in both images is white (measured
/// -0.01..0.18 at the right pose on the generator's recordings, the resampling correlates
/// it a little); a pose on the wrong structure leaves the mismatch of two textures, smooth
/// at the scale of the point-spread function (0.48-0.67, with 2-5x the variance). A
/// noise-free recording leaves only model error, structured too: this is a reason to
/// look again, not a verdict.
pub(super) fn whiteness(
    templates: &[Template],
    spline: &Spline,
    statics: Option<&Spline>,
    angle: f64,
    t: &[[f64; 2]],
    valid: &[bool],
) -> Option<(f64, f64)> {
    let sc = angle.sin_cos();
    // in the ROIs' order, so that the sums are the same on any thread count
    let mut w = RoiFit::default();
    for ((tp, ti), v) in templates.iter().zip(t).zip(valid) {
        if let Some(f) = v
            .then(|| roi_fit(tp, spline, statics, sc, *ti, STRIDE))
            .flatten()
        {
            w.add(&f);
        }
    }
    w.structure()
}

impl RoiFit {
    /// The residual after a gain and an offset against the plate's values are taken out
    /// (a brighter or dimmer strobe is not a mismatch): its variance per pixel and its
    /// neighbours' covariance per pair. None without pixels.
    fn structure(&self) -> Option<(f64, f64)> {
        let n = self.n as f64;
        let [sr, sm, smm, srm] = self.reg;
        let det = n * smm - sm * sm;
        if self.n < 3 || det <= 0.0 || self.lag[5] < 1.0 {
            return None;
        }
        let a = (n * srm - sm * sr) / det;
        let b = (sr - a * sm) / n;
        let ss =
            self.ss - 2.0 * a * srm - 2.0 * b * sr + a * a * smm + 2.0 * a * b * sm + b * b * n;
        let [rr, rm, r1, mm, m1, np] = self.lag;
        let lag = rr - a * rm - b * r1 + a * a * mm + a * b * m1 + b * b * np;
        Some((ss.max(0.0) / n, lag / np))
    }
}

/// The rows compared and the frame the check runs on.
pub(super) struct Frame<'a> {
    pub(super) templates: &'a [Template],
    pub(super) spline: &'a Spline,
    pub(super) statics: Option<&'a Spline>,
    /// Every `stride`-th ROI row enters.
    pub(super) stride: usize,
}

/// Checks the converged per-ROI translations `t` (rotation `angle`, `valid` ROIs) against
/// every shift in `shifts` (reference axes). Each hypothesis is compared with the estimate
/// over the ROIs that lie inside the frame at both (a plate that moved far has ROIs out of
/// view at one pose or the other; at least half the estimate's pixels must remain, or the
/// hypothesis is not scored). `roi_fits` is scratch of one per ROI; `z` receives each
/// shift's z (infinite where not scored), of at least `shifts.len()`; it is left as it
/// was when the estimate itself has no pixels to compare (`Distinct(inf)`).
#[allow(clippy::too_many_arguments)]
pub(super) fn check(
    fr: &Frame<'_>,
    shifts: &[[f64; 2]],
    angle: f64,
    t: &[[f64; 2]],
    valid: &[bool],
    roi_fits: &mut [Option<RoiFit>],
    z: &mut [f64],
) -> Verdict {
    let sc = angle.sin_cos();
    let Frame {
        templates,
        spline,
        statics,
        stride,
    } = *fr;
    roi_fits
        .par_iter_mut()
        .zip(templates.par_iter().zip(t.par_iter().zip(valid.par_iter())))
        .for_each(|(f, (tp, (ti, v)))| {
            *f = if *v {
                roi_step_fit(tp, spline, statics, sc, *ti, stride)
            } else {
                None
            }
        });
    let roi_fits = &*roi_fits;
    let mut whole = RoiFit::default();
    roi_fits.iter().flatten().for_each(|f| whole.add(f));
    if whole.after_step().is_none() {
        return Verdict::Distinct(f64::INFINITY);
    }
    // one hypothesis per shift, independent of each other: in parallel; the verdict is
    // then taken in the shifts' order
    let z = &mut z[..shifts.len()];
    z.par_iter_mut().zip(shifts).for_each(|(zj, p)| {
        // a period of the content in reference axes moves with the plate's rotation
        let d = rotate(angle, *p);
        let (mut hyp, mut est) = (RoiFit::default(), RoiFit::default());
        for (i, tp) in templates.iter().enumerate() {
            let Some(e) = &roi_fits[i] else { continue };
            let ti = [t[i][0] + d[0], t[i][1] + d[1]];
            if let Some(h) = roi_step_fit(tp, spline, statics, sc, ti, stride) {
                hyp.add(&h);
                est.add(e);
            }
        }
        *zj = match (hyp.after_step(), est.after_step()) {
            (Some(sj), Some(s0)) if est.n * 2 >= whole.n => {
                let var_r = (s0 / est.n as f64).max(1e-12);
                let excess = sj - s0;
                let var = 4.0 * var_r * excess.abs() + 3.0 * est.n as f64 * var_r * var_r;
                excess / (var * LOWPASS_VAR_GAIN).sqrt()
            }
            _ => f64::INFINITY,
        };
    });
    let mut worst_z = f64::INFINITY;
    let mut better: Option<(f64, [f64; 2])> = None;
    for (&zj, p) in z.iter().zip(shifts) {
        if zj < -AMBIGUITY_Z {
            if better.is_none_or(|(b, _)| zj < b) {
                better = Some((zj, rotate(angle, *p)));
            }
            continue;
        }
        worst_z = worst_z.min(zj);
    }
    if let Some((_, d)) = better {
        return Verdict::Better(d);
    }
    if worst_z < AMBIGUITY_Z {
        Verdict::Ambiguous(worst_z)
    } else {
        Verdict::Distinct(worst_z)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_self_similarity_is_the_mean_over_the_points_that_stay_inside() {
        let (w, h) = (40i64, 30i64);
        let data: Vec<f32> = (0..w * h)
            .map(|k| ((k * 7919) % 113) as f32 * 0.37 - 11.0)
            .collect();
        let pts: Vec<(i64, i64, f32)> = (0..23)
            .map(|i| (8 + (i * 5) % 23, 6 + (i * 3) % 17, (i as f32) * 1.5 - 4.0))
            .collect();
        let set = Points::new(pts.clone(), w);
        for d in [
            [0, 0],
            [3, -2],
            [-8, -6],
            [10, 6],
            [-9, 0],
            [20, 0],
            [0, -13],
            [31, 7],
        ] {
            let (mut acc, mut n) = (0.0f64, 0usize);
            for &(x, y, v) in &pts {
                let (u, q) = (x + d[0], y + d[1]);
                if u >= 0 && q >= 0 && u < w && q < h {
                    acc += ((data[(q * w + u) as usize] - v) as f64).powi(2);
                    n += 1;
                }
            }
            let want = (n * 2 >= pts.len()).then(|| acc / n as f64);
            let got = set.mean_square_diff(&data, w, h, d);
            match (got, want) {
                (Some(g), Some(e)) => assert!((g - e).abs() <= 1e-12 * e, "{d:?}: {g} vs {e}"),
                (g, e) => assert_eq!(g, e, "{d:?}"),
            }
        }
        // both paths occur above: [3, -2] keeps the box inside, [31, 7] does not
        let inside = |d: [i64; 2]| {
            set.lo[0] + d[0] >= 0
                && set.lo[1] + d[1] >= 0
                && set.hi[0] + d[0] < w
                && set.hi[1] + d[1] < h
        };
        assert!(inside([3, -2]) && !inside([31, 7]));
    }

    fn has(out: &[[f64; 2]], p: [f64; 2]) -> bool {
        out.iter().any(|d| (d[0] - p[0]).hypot(d[1] - p[1]) < 1e-9)
    }

    /// Many strong multiples of one period must not crowd the other direction's period out
    /// of the candidates: the basis comes first, then the strongest of the rest.
    #[test]
    fn basis_first_keeps_the_shortest_independent_pair_whatever_its_rank() {
        let mut found: Vec<[f64; 2]> = (1..=5)
            .flat_map(|k| [[0.0, 13.3 * k as f64], [0.0, -13.3 * k as f64]])
            .collect();
        found.push([53.3, 0.1]);
        found.push([-53.3, -0.1]);
        let out = basis_first(found);
        let near = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]) < 1e-9;
        assert_eq!(out.len(), MAX_PERIODS);
        assert!(near(out[0], [0.0, 13.3]), "{out:?}");
        assert!(near(out[1], [53.3, 0.1]), "{out:?}");
        // then by strength: the next strongest multiples
        assert_eq!(out[2], [0.0, -13.3]);
        let mut lat = Vec::new();
        lattice(&out, 60.0, &mut lat);
        assert!(has(&lat, [53.3, 13.4]), "{lat:?}");
        // without the reorder the strongest eight are all along y: no row direction
        let none: Vec<[f64; 2]> = (1..=4)
            .flat_map(|k| [[0.0, 13.3 * k as f64], [0.0, -13.3 * k as f64]])
            .collect();
        assert_eq!(basis_first(none.clone()).len(), none.len());
        assert!(basis_first(Vec::new()).is_empty());
    }

    /// A period's own minimum is known to a few hundredths of a pixel; its multiples pin it
    /// down (seed 8 at 1024x768: 13.39 px from its own minimum, 13.33 from 40.0 and 53.4).
    #[test]
    fn the_basis_is_fitted_to_the_multiples_of_its_periods() {
        let (px, py) = (13.3333, 13.3333);
        let found = vec![
            [0.0, py + 0.02],
            [-(px + 0.06), 0.004],
            [3.0 * px, 0.01],
            [-3.0 * px, -0.01],
            [4.0 * px + 0.01, 0.0],
            [0.0, -2.0 * py],
            [2.0 * px, 3.0 * py],
            // not on the lattice (another structure): left out of the fit
            [17.8, 0.0],
        ];
        let out = basis_first(found);
        assert!((out[0][1] - py).abs() < 0.01, "{out:?}");
        assert!((out[1][0] + px).abs() < 0.01, "{out:?}");
        // 8 pitches along the rows within 0.1 px (0.48 px from the period's own minimum)
        assert!((8.0 * out[1][0] + 8.0 * px).abs() < 0.1, "{out:?}");
        // the basis alone: fitted to itself
        let q = refine_basis([0.0, 13.3], [13.4, 0.1], &[]).expect("full rank");
        assert!((q[0][1] - 13.3).abs() < 1e-12 && (q[1][0] - 13.4).abs() < 1e-12);
    }

    /// The lattice of a hole grid within a reach: every combination of the two shortest
    /// independent periods out to the reach, nearest first, never the zero shift.
    #[test]
    fn lattice_holds_every_combination_within_the_reach_nearest_first() {
        let (p1, p2) = ([13.3, 0.4], [-0.3, 13.1]);
        let candidates = [p1, p2, [p1[0] + p2[0], p1[1] + p2[1]], [-p1[0], -p1[1]]];
        let mut out = Vec::with_capacity(MAX_HYPOTHESES);
        lattice(&candidates, 70.0, &mut out);
        // (5, 1) pitches: the slip seen on the wide periodic plate at 800x600
        let far = [5.0 * p1[0] + p2[0], 5.0 * p1[1] + p2[1]];
        assert!(has(&out, far), "{far:?} missing");
        assert!(has(&out, [-2.0 * p2[0], -2.0 * p2[1]]));
        assert!(!has(&out, [0.0, 0.0]));
        let norms: Vec<f64> = out.iter().map(|d| d[0].hypot(d[1])).collect();
        assert!(norms.windows(2).all(|w| w[0] <= w[1]), "not nearest first");
        assert!(norms.iter().all(|n| *n <= 70.0 + 1e-9));
        // about pi r^2 / cell points
        let expected = std::f64::consts::PI * 70.0 * 70.0 / (13.3 * 13.1);
        assert!(
            (out.len() as f64 - expected).abs() < 0.15 * expected,
            "{}",
            out.len()
        );
        // a skewed basis (17 deg apart): a point 79 px away takes 20 steps of each 13-px
        // period, more than the reach over their length
        let (h1, h2) = ([13.0, 0.0], [12.4, 3.9]);
        lattice(&[h1, h2], 120.0, &mut out);
        let skew = [20.0 * (h1[0] - h2[0]), 20.0 * (h1[1] - h2[1])];
        assert!(skew[0].hypot(skew[1]) < 120.0);
        assert!(has(&out, skew), "{skew:?} missing on the skewed grid");
        // a reach below the candidates' own still holds them
        lattice(&candidates, 0.0, &mut out);
        for c in candidates {
            assert!(has(&out, c), "{c:?} missing at reach 0");
        }
    }

    /// The recheck of a confirmed start: the basis's nearest ring and every candidate, far
    /// fewer shifts than the full lattice out to the longest candidate.
    #[test]
    fn the_recheck_holds_the_nearest_ring_and_the_candidates() {
        let (p1, p2) = ([13.3, 0.4], [-0.3, 13.1]);
        let far = [4.0 * p1[0], 4.0 * p1[1]];
        let candidates = [p1, p2, far];
        let mut out = Vec::with_capacity(MAX_HYPOTHESES);
        recheck_lattice(&candidates, &mut out);
        for i in -1i32..=1 {
            for j in -1i32..=1 {
                if (i, j) != (0, 0) {
                    let d = [
                        i as f64 * p1[0] + j as f64 * p2[0],
                        i as f64 * p1[1] + j as f64 * p2[1],
                    ];
                    assert!(has(&out, d), "{d:?} missing");
                }
            }
        }
        assert!(has(&out, far), "the long candidate missing");
        assert!(
            !has(&out, [-far[0], -far[1]]),
            "beyond the ring: not a candidate"
        );
        let mut full = Vec::with_capacity(MAX_HYPOTHESES);
        lattice(&candidates, 0.0, &mut full);
        assert!(
            out.len() * 2 < full.len(),
            "{} vs {}",
            out.len(),
            full.len()
        );
        // a comb (one direction): +-p1 and +-2 p1
        recheck_lattice(&[[9.0, 0.0]], &mut out);
        assert_eq!(out.len(), 4, "{out:?}");
        recheck_lattice(&[], &mut out);
        assert!(out.is_empty());
    }

    /// The residual's structure after a gain and an offset: a residual that is the plate
    /// scaled and shifted has none; white noise has variance but no neighbour covariance;
    /// a smooth mismatch has covariance near its variance.
    #[test]
    fn structure_takes_out_gain_and_offset_and_sees_smooth_mismatch() {
        let fit = |m: &dyn Fn(usize) -> f64, r: &dyn Fn(usize) -> f64| {
            let mut f = RoiFit::default();
            let mut last: Option<(f64, f64)> = None;
            for k in 0..4000 {
                f.push(r(k), m(k), [0.0; 2], &mut last);
            }
            f.structure().unwrap()
        };
        let plate = |k: usize| 500.0 + 200.0 * ((k as f64) * 0.7).sin();
        // splitmix64 as white noise in [-0.5, 0.5)
        let white = |k: usize| {
            let mut z = (k as u64)
                .wrapping_add(1)
                .wrapping_mul(0x9E37_79B9_7F4A_7C15);
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            (z >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let (v, l) = fit(&plate, &|k| 0.03 * plate(k) - 7.0);
        assert!(v < 1e-6 && l.abs() < 1e-6, "gain and offset: {v} {l}");
        let (v, l) = fit(&plate, &|k| 10.0 * white(k));
        assert!(
            (v - 100.0 / 12.0).abs() < 1.0 && l.abs() < 0.1 * v,
            "white: {v} {l}"
        );
        let (v, l) = fit(&plate, &|k| 10.0 * ((k as f64) * 0.05).sin());
        assert!(l > 0.95 * v && v > 40.0, "smooth: {v} {l}");
    }

    /// A comb alone repeats along one direction; a huge reach is cut to the nearest
    /// MAX_HYPOTHESES; no periods, no shifts.
    #[test]
    fn lattice_of_a_comb_and_its_limits() {
        let mut out = Vec::with_capacity(MAX_HYPOTHESES);
        lattice(&[[9.0, 0.0], [-9.0, 0.0]], 40.0, &mut out);
        assert_eq!(out.len(), 8, "{out:?}");
        assert!(out.iter().all(|d| d[1] == 0.0));
        lattice(&[[9.0, 0.0], [0.0, 9.0]], 1e6, &mut out);
        assert!(out.len() <= MAX_HYPOTHESES && out.len() > MAX_HYPOTHESES / 2);
        lattice(&[], 50.0, &mut out);
        assert!(out.is_empty());
    }

    /// The check's lane-by-lane sums over the low-passed residual are the scalar ones (to
    /// f32 rounding per row), for rows shorter and longer than a chunk of the filter, and
    /// leave the frame where those do.
    #[test]
    fn step_fit_sums_are_the_full_fits() {
        use super::super::Pose;
        use super::super::scene::Blobs;
        use super::super::template::{make_template, reference_gradients, spline_gradients};
        use crate::gradient::{PREFILTER, filter_separable};
        use crate::roi::Roi;
        let (w, h) = (320, 160);
        let o = [159.5, 79.5];
        let scene = Blobs::new(w, h, 400, 9);
        let reference = scene.render(w, h, o, Pose::default());
        let pose = Pose {
            angle: f64::to_radians(1.3),
            t: [2.7, -1.6],
        };
        let frame = scene.render(w, h, o, pose);
        let (gx, gy) = reference_gradients(&reference);
        let (sx, sy) = spline_gradients(&Spline::from_image(&reference));
        let pp = filter_separable(&reference.data, w, h, &PREFILTER, &PREFILTER);
        let spline = Spline::from_image(&frame);
        let sc = pose.angle.sin_cos();
        // the scalar sums: each row's residuals filtered, then summed in f64
        let scalar = |tp: &Template, t: [f64; 2], stride: usize| {
            let mut f = RoiFit::default();
            for row in (0..tp.offs.len() / tp.cols).step_by(stride) {
                let k0 = row * tp.cols;
                let p0 = tp.point(t, sc, tp.offs[k0]);
                let mut r = vec![0.0f64; tp.cols];
                tp.residuals_line(&spline, None, row, p0, [sc.1, -sc.0], |k, v| {
                    r[k - k0] = v as f64
                });
                for j in LOWPASS_HALF..tp.cols - LOWPASS_HALF {
                    let v: f64 = (0..LOWPASS.len())
                        .map(|i| LOWPASS[i] as f64 * r[j + i - LOWPASS_HALF])
                        .sum();
                    let g = [tp.gx[k0 + j] as f64, tp.gy[k0 + j] as f64];
                    let mut last = None;
                    f.push(v, 0.0, g, &mut last);
                }
            }
            f
        };
        for roi in [
            Roi {
                x: 60,
                y: 40,
                w: 61,
                h: 50,
            },
            // rows longer than a chunk of the filter (LOWPASS_CHUNK)
            Roi {
                x: 10,
                y: 50,
                w: 290,
                h: 20,
            },
        ] {
            let tp = make_template(&reference, [&gx, &gy], [&sx, &sy], &pp, &roi);
            for stride in [1, 3, STRIDE] {
                for t in [[2.0, -1.0], [1.0, 4.0]] {
                    let full = scalar(&tp, t, stride);
                    let fast = roi_step_fit(&tp, &spline, None, sc, t, stride).unwrap();
                    assert_eq!(fast.n, full.n);
                    let close = |a: f64, b: f64| (a - b).abs() <= 1e-5 * b.abs().max(1.0);
                    assert!(close(fast.ss, full.ss), "{} vs {}", fast.ss, full.ss);
                    for k in 0..2 {
                        assert!(close(fast.b[k], full.b[k]), "{:?} {:?}", fast.b, full.b);
                    }
                    // (the cross moment to the scale of the others: it cancels)
                    let scale = full.a[0].max(full.a[2]);
                    for k in 0..3 {
                        let ok = (fast.a[k] - full.a[k]).abs() <= 1e-5 * scale;
                        assert!(ok, "{:?} {:?}", fast.a, full.a);
                    }
                    let (x, y) = (fast.after_step().unwrap(), full.after_step().unwrap());
                    assert!(close(x, y), "{x} vs {y}");
                }
            }
        }
        let tp = make_template(
            &reference,
            [&gx, &gy],
            [&sx, &sy],
            &pp,
            &Roi {
                x: 60,
                y: 40,
                w: 61,
                h: 50,
            },
        );
        let out = [300.0, 0.0];
        assert!(roi_fit(&tp, &spline, None, sc, out, 1).is_none());
        assert!(roi_step_fit(&tp, &spline, None, sc, out, 1).is_none());
    }
}
