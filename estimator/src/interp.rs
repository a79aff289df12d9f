//! Cubic B-spline interpolation (Unser 1999): a prefilter turns samples into spline
//! coefficients once per frame; sampling then costs 16 multiply-adds.
//!
//! Why a B-spline and not cubic convolution (Keys): the B-spline interpolant of a smooth,
//! well-sampled image has a much smaller, nearly shift-invariant error, which is what the
//! fixed point of the iterative gradient method depends on. On a rigid noise-free scene it
//! leaves well below 0.1 millidegree (see the tests in `plan`).

use crate::image::Image;
use rayon::prelude::*;
use wide::f32x4;

const POLE: f64 = -0.267_949_192_431_122_7; // sqrt(3) - 2

/// Lines per strip (block) of the recursive prefilter: a strip of a 1024-row frame
/// (256 KiB) stays in the core's cache through the pass's three sweeps.
const STRIP: usize = 64;

/// The recursive prefilter (causal, then anticausal, mirror boundaries) down each column of
/// a `w`-wide, `h`-tall block, row by row (contiguous, vectorisable: the columns are the
/// lanes), with the causal start from a truncated sum over the first 24 rows.
#[multiversion::multiversion(targets("x86_64+avx2+fma"))]
fn prefilter_columns(block: &mut [f32], w: usize, h: usize) {
    if h < 2 {
        return;
    }
    let z = POLE as f32;
    let lambda = ((1.0 - POLE) * (1.0 - 1.0 / POLE)) as f32;
    let mut acc = [0.0f32; STRIP];
    let acc = &mut acc[..w];
    let mut zn = 1.0f32;
    for k in 0..h.min(24) {
        for (a, &v) in acc.iter_mut().zip(&block[k * w..(k + 1) * w]) {
            *a += zn * v;
        }
        zn *= z;
    }
    for (c, a) in block[..w].iter_mut().zip(acc.iter()) {
        *c = a * lambda;
    }
    for y in 1..h {
        let (prev, cur) = block[(y - 1) * w..(y + 1) * w].split_at_mut(w);
        for (c, p) in cur.iter_mut().zip(prev.iter()) {
            *c = *c * lambda + z * *p;
        }
    }
    let k = z / (z * z - 1.0);
    {
        let (prev, last) = block[(h - 2) * w..h * w].split_at_mut(w);
        for (c, p) in last.iter_mut().zip(prev.iter()) {
            *c = k * (*c + z * *p);
        }
    }
    for y in (0..h - 1).rev() {
        let (cur, next) = block[y * w..(y + 2) * w].split_at_mut(w);
        for (c, n) in cur.iter_mut().zip(next.iter()) {
            *c = z * (*n - *c);
        }
    }
}

/// `dst[c * rows + r] = src[r * cols + c]`: the `rows x cols` row-major block `src`
/// transposed, by 4x4 blocks of vectors (a scalar copy with strided writes was most of
/// the horizontal pass's time); the edges that do not fill a 4x4 block one by one.
#[multiversion::multiversion(targets("x86_64+avx2+fma"))]
fn transpose(src: &[f32], cols: usize, rows: usize, dst: &mut [f32]) {
    debug_assert!(src.len() == rows * cols && dst.len() == rows * cols);
    let (r4, c4) = (rows / 4 * 4, cols / 4 * 4);
    let load = |v: &[f32], at: usize| {
        let a: [f32; 4] = v[at..at + 4].try_into().expect("4 lanes");
        f32x4::from(a)
    };
    for r in (0..r4).step_by(4) {
        for c in (0..c4).step_by(4) {
            let t = f32x4::transpose([
                load(src, r * cols + c),
                load(src, (r + 1) * cols + c),
                load(src, (r + 2) * cols + c),
                load(src, (r + 3) * cols + c),
            ]);
            for (q, v) in t.iter().enumerate() {
                dst[(c + q) * rows + r..(c + q) * rows + r + 4].copy_from_slice(&v.to_array());
            }
        }
        for c in c4..cols {
            for q in 0..4 {
                dst[c * rows + r + q] = src[(r + q) * cols + c];
            }
        }
    }
    for r in r4..rows {
        for c in 0..cols {
            dst[c * rows + r] = src[r * cols + c];
        }
    }
}

/// Rows beyond a partial fit's range that its vertical pass runs over, so that the
/// recursive filter's start at a cut (a mirror boundary where the image goes on) has died
/// out inside the range: the pole's 0.268^16 = 7e-10 of the values there.
const CUT_ROWS: usize = 16;

/// Spline coefficients of an image; reuse one `Spline` per frame size (no allocation).
#[derive(Debug, Clone)]
pub struct Spline {
    pub width: usize,
    pub height: usize,
    /// The rows whose coefficients are valid, `lo..hi` (all of them after a full fit).
    rows: (usize, usize),
    coef: Vec<f32>,
    /// The vertical pass's output, strip after strip (`STRIP` columns each, the last one
    /// narrower), each strip contiguous.
    strips: Vec<f32>,
    /// Blocks of `STRIP` rows transposed (column-major) for the horizontal pass.
    tiles: Vec<f32>,
}

impl Spline {
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            rows: (0, height),
            coef: vec![0.0; width * height],
            strips: vec![0.0; width * height],
            tiles: vec![0.0; width * height],
        }
    }

    /// Computes the coefficients of `img` (same size as this spline).
    ///
    /// Both passes run across many lines at once, so that the recursive filter's chain of
    /// dependent steps runs in SIMD lanes: the vertical pass on strips of `STRIP` columns
    /// copied from the image (each strip stays in cache through its three sweeps), the
    /// horizontal pass on blocks of `STRIP` rows gathered from the strips and transposed.
    /// (The filter is separable, so the order of the axes does not matter.) Strips and
    /// blocks are independent and run in parallel; their size is fixed, so the result does
    /// not depend on the thread count.
    pub fn fit(&mut self, img: &Image) {
        assert_eq!((img.width, img.height), (self.width, self.height));
        let w = self.width;
        let src = &img.data;
        self.fit_with(|y, x0, dst| dst.copy_from_slice(&src[y * w + x0..y * w + x0 + dst.len()]));
    }

    /// [`Spline::fit`] of an image given by rows: `fill(y, x0, dst)` writes the pixels
    /// `x0..x0 + dst.len()` of row `y` (e.g. straight from a camera's u16 buffer).
    pub fn fit_with<F: Fn(usize, usize, &mut [f32]) + Sync>(&mut self, fill: F) {
        self.fit_rows_with(fill, None);
    }

    /// [`Spline::fit`] over the rows `lo..hi` only (widened to whole blocks of `STRIP`
    /// rows): where the samples of a frame will be taken (the ROIs near a known pose), at a
    /// fraction of the cost. Samples outside those rows are not [`Spline::inside`]. The
    /// coefficients there differ from a full fit's by the filter's start at the cut, less
    /// than 1e-9 of the values (see `CUT_ROWS`).
    pub fn fit_rows(&mut self, img: &Image, lo: usize, hi: usize) {
        assert_eq!((img.width, img.height), (self.width, self.height));
        let w = self.width;
        let src = &img.data;
        self.fit_rows_with(
            |y, x0, dst| dst.copy_from_slice(&src[y * w + x0..y * w + x0 + dst.len()]),
            Some((lo, hi)),
        );
    }

    /// Whether the last fit covered only some rows ([`Spline::fit_rows`]).
    pub fn is_partial(&self) -> bool {
        self.rows != (0, self.height)
    }

    /// [`Spline::fit_with`], over the rows `rows` only when given (see [`Spline::fit_rows`]).
    pub fn fit_rows_with<F: Fn(usize, usize, &mut [f32]) + Sync>(
        &mut self,
        fill: F,
        rows: Option<(usize, usize)>,
    ) {
        let (w, h) = (self.width, self.height);
        if w == 0 || h == 0 {
            return;
        }
        // whole blocks of the horizontal pass; the vertical pass CUT_ROWS beyond
        let (lo, hi) = match rows {
            Some((lo, hi)) => (
                (lo.min(h) / STRIP) * STRIP,
                hi.min(h).div_ceil(STRIP).saturating_mul(STRIP).min(h),
            ),
            None => (0, h),
        };
        let (lo, hi) = if lo < hi { (lo, hi) } else { (0, h) };
        let (va, vb) = (lo.saturating_sub(CUT_ROWS), (hi + CUT_ROWS).min(h));
        self.rows = (lo, hi);
        self.strips.resize(w * h, 0.0);
        self.tiles.resize(w * h, 0.0);
        self.strips
            .par_chunks_mut(STRIP * h)
            .enumerate()
            .for_each(|(i, block)| {
                let (x0, sw) = (i * STRIP, block.len() / h);
                let part = &mut block[va * sw..vb * sw];
                for (y, dst) in part.chunks_exact_mut(sw).enumerate() {
                    fill(va + y, x0, dst);
                }
                prefilter_columns(part, sw, vb - va);
            });
        let strips = &self.strips;
        self.coef
            .par_chunks_mut(STRIP * w)
            .zip(self.tiles.par_chunks_mut(STRIP * w))
            .enumerate()
            .filter(|(b, _)| b * STRIP >= lo && b * STRIP < hi)
            .for_each(|(b, (rows, tile))| {
                let (y0, nr) = (b * STRIP, rows.len() / w);
                // tile[x * nr + r] = row y0 + r, column x
                for (i, strip) in strips.chunks(STRIP * h).enumerate() {
                    let sw = strip.len() / h;
                    transpose(
                        &strip[y0 * sw..(y0 + nr) * sw],
                        sw,
                        nr,
                        &mut tile[i * STRIP * nr..(i * STRIP + sw) * nr],
                    );
                }
                prefilter_columns(tile, nr, w);
                transpose(tile, nr, w, rows);
            });
    }

    /// A copy of the coefficients alone (for sampling; fitting it again reallocates).
    pub fn detached(&self) -> Self {
        Self {
            width: self.width,
            height: self.height,
            rows: self.rows,
            coef: self.coef.clone(),
            strips: Vec::new(),
            tiles: Vec::new(),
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

    /// True when (x, y) can be sampled without touching the border (one pixel margin) or
    /// the rows a partial fit left out.
    #[inline]
    pub fn inside(&self, x: f64, y: f64) -> bool {
        x >= 1.0
            && y >= (self.rows.0 + 1) as f64
            && x < (self.width - 2) as f64
            && y < self.rows.1 as f64 - 2.0
    }

    /// Samples `n` points on a line, (x0 + k dx, y0 + k dy) for k in 0..n, calling
    /// `f(k, value)` for each; the caller guarantees [`Spline::inside`] at both ends (then
    /// every point between is inside too). The same interpolant as [`Spline::sample`], with
    /// the row lookups of one point done through fixed-size slices.
    #[inline]
    pub fn sample_line(&self, p0: [f64; 2], d: [f64; 2], n: usize, mut f: impl FnMut(usize, f32)) {
        sample_lines([self], p0, d, n, |k, [v]| f(k, v));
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

/// Points per block of [`sample_blocks`].
pub const LANES: usize = 8;

/// [`Spline::sample_line`] on `N` splines of the same size at once: the positions and weights
/// are computed once, `f(k, values)` gets the `N` values at point `k`.
#[inline]
pub fn sample_lines<const N: usize>(
    splines: [&Spline; N],
    p0: [f64; 2],
    d: [f64; 2],
    n: usize,
    mut f: impl FnMut(usize, [f32; N]),
) {
    sample_blocks(splines, p0, d, n, |k0, m, v| {
        #[allow(clippy::needless_range_loop)] // j indexes the lanes of every spline's values
        for j in 0..m {
            f(k0 + j, std::array::from_fn(|i| v[i][j]));
        }
    });
}

/// The values of `v` (at most [`LANES`] of them) as a block's lanes, 0 from `v.len()` on. A
/// full block is a fixed-size copy (a copy of a run-time length is a call to `memcpy`).
#[inline(always)]
pub fn lane(v: &[f32]) -> [f32; LANES] {
    match <[f32; LANES]>::try_from(v) {
        Ok(a) => a,
        Err(_) => {
            let mut a = [0.0f32; LANES];
            a[..v.len()].copy_from_slice(v);
            a
        }
    }
}

/// [`sample_lines`] by blocks of [`LANES`] points, for callers that go on lane by lane:
/// `f(k0, m, values)` gets points `k0..k0 + m` (m <= LANES), `values[i][j]` spline `i`'s at
/// point `k0 + j`; lanes from `m` on are 0.
#[inline]
pub fn sample_blocks<const N: usize>(
    splines: [&Spline; N],
    [x0, y0]: [f64; 2],
    [dx, dy]: [f64; 2],
    n: usize,
    mut f: impl FnMut(usize, usize, [[f32; LANES]; N]),
) {
    // Per block: positions and weights lane by lane, then per point its 4 rows of taps as
    // 4-wide vectors, combined down the columns with the y weights and then across with the
    // x weights.
    const B: usize = LANES;
    let w = splines[0].width;
    debug_assert!(splines.iter().all(|s| s.width == w));
    let mut k0 = 0;
    while k0 < n {
        let m = B.min(n - k0);
        let mut base = [0usize; B];
        let (mut fx, mut fy) = ([0.0f32; B], [0.0f32; B]);
        // every lane (the ones from m on repeat the last point): a fixed trip count, and a
        // conversion to i32 (one instruction; to usize it takes a sequence)
        for j in 0..B {
            let k = (k0 + j.min(m - 1)) as f64;
            let (x, y) = (x0 + dx * k, y0 + dy * k);
            // x, y >= 1 (see `inside`): truncation is the floor
            let (xi, yi) = (x as i32, y as i32);
            fx[j] = (x - xi as f64) as f32;
            fy[j] = (y - yi as f64) as f32;
            base[j] = (yi - 1) as usize * w + (xi - 1) as usize;
        }
        let (wx, wy) = (weights_lanes(&fx), weights_lanes(&fy));
        let mut out = [[0.0f32; B]; N];
        for (s, v) in splines.iter().zip(out.iter_mut()) {
            // 4 points at a time: each point's 4 rows of taps combined down the columns
            // (4-wide vectors), the 4 points' column sums transposed into lanes, then
            // combined across with the x weights
            for g in (0..m).step_by(4) {
                // (a closure called four times, not `array::from_fn`: that one was not
                // inlined, a call per point, 18 % of a 1534x1024 run's profile)
                let col = |q: usize| {
                    let j = (g + q).min(m - 1);
                    let taps = &s.coef[base[j]..base[j] + 3 * w + 4];
                    let row = |r: usize| {
                        let a: [f32; 4] = taps[r * w..r * w + 4].try_into().expect("4 taps");
                        f32x4::from(a)
                    };
                    row(0) * f32x4::splat(wy[0][j])
                        + row(1) * f32x4::splat(wy[1][j])
                        + row(2) * f32x4::splat(wy[2][j])
                        + row(3) * f32x4::splat(wy[3][j])
                };
                let cols: [f32x4; 4] = [col(0), col(1), col(2), col(3)];
                let t = f32x4::transpose(cols);
                let lanes = |c: usize| {
                    let a: [f32; 4] = wx[c][g..g + 4].try_into().expect("4 lanes");
                    f32x4::from(a)
                };
                let sum = t[0] * lanes(0) + t[1] * lanes(1) + t[2] * lanes(2) + t[3] * lanes(3);
                v[g..g + 4].copy_from_slice(&sum.to_array());
            }
            // lanes from m on are 0 (the clamped repeats of the last point are dropped)
            if m < B {
                v[m..].iter_mut().for_each(|x| *x = 0.0);
            }
        }
        f(k0, m, out);
        k0 += m;
    }
}

/// [`weights`] of B fractions at once, one array per tap (vectorisable).
#[inline(always)]
fn weights_lanes<const B: usize>(t: &[f32; B]) -> [[f32; B]; 4] {
    let mut w = [[0.0f32; B]; 4];
    for j in 0..B {
        let [a, b, c, d] = weights(t[j]);
        w[0][j] = a;
        w[1][j] = b;
        w[2][j] = c;
        w[3][j] = d;
    }
    w
}

#[inline(always)]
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

    /// The block transpose is the plain one, edges included (sizes that do not fill 4x4
    /// blocks, a single row or column).
    #[test]
    fn transpose_matches_its_definition() {
        for (rows, cols) in [(64, 64), (64, 62), (7, 13), (1, 5), (5, 1), (4, 4), (3, 3)] {
            let src: Vec<f32> = (0..rows * cols).map(|k| k as f32 * 0.5 - 3.0).collect();
            let mut dst = vec![f32::NAN; rows * cols];
            transpose(&src, cols, rows, &mut dst);
            for r in 0..rows {
                for c in 0..cols {
                    assert_eq!(
                        dst[c * rows + r],
                        src[r * cols + c],
                        "{rows}x{cols} at {r},{c}"
                    );
                }
            }
        }
    }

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
    fn a_line_samples_as_the_points_do() {
        let img = smooth(40, 30);
        let s = Spline::from_image(&img);
        let (p0, d) = ([3.3, 20.7], [0.998, -0.0523]);
        let mut got = Vec::new();
        s.sample_line(p0, d, 30, |k, v| got.push((k, v)));
        assert_eq!(got.len(), 30);
        for (k, v) in got {
            let e = s.sample(p0[0] + d[0] * k as f64, p0[1] + d[1] * k as f64);
            assert!((v - e).abs() < 1e-4, "{k}: {v} vs {e}");
        }
    }

    /// A fit over some rows samples as the full fit there, and refuses the rows beyond.
    #[test]
    fn a_fit_over_some_rows_samples_as_the_full_fit_there() {
        let img = smooth(300, 400);
        let full = Spline::from_image(&img);
        let mut part = Spline::new(300, 400);
        part.fit_rows(&img, 150, 200);
        assert!(part.is_partial() && !full.is_partial());
        // widened to whole 64-row blocks: 128..256
        assert!(part.inside(50.0, 129.5) && part.inside(50.0, 253.5));
        assert!(!part.inside(50.0, 127.5) && !part.inside(50.0, 254.5));
        for k in 0..400 {
            let (x, y) = (
                3.0 + (k as f64 * 0.731) % 290.0,
                130.0 + (k as f64 * 0.377) % 120.0,
            );
            let (a, b) = (part.sample(x, y), full.sample(x, y));
            assert!((a - b).abs() < 1e-4, "({x}, {y}): {a} vs {b}");
        }
        // a full fit again covers every row
        part.fit(&img);
        assert!(!part.is_partial() && part.inside(50.0, 10.0));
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
