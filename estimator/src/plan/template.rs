//! Per-ROI data fixed at plan time: the reference's values and gradient weights, the
//! Newton matrix of the iterative mode, and the thesis's linear bias compensation.

use crate::gradient::{DERIVATIVE, GradSums, PREFILTER, filter_separable, filter_separable_into};
use crate::image::Image;
use crate::interp::{LANES, Spline, lane, sample_blocks, sample_lines};

/// Per-ROI data fixed at plan time.
#[derive(Clone)]
pub(super) struct Template {
    pub(super) centre: [f64; 2],
    /// Pixel offsets from the centre, row by row over the ROI's rectangle.
    pub(super) offs: Vec<[f32; 2]>,
    /// Pixels per row of the rectangle (`offs.len()` is a multiple of it).
    pub(super) cols: usize,
    /// The reference's values; once the static layer is separated
    /// ([`super::layers`]), the moving plate's own appearance (the reference less the
    /// static layer it shows there).
    pub(super) refv: Vec<f32>,
    /// How much of the static layer each pixel shows (the plate's transmission: 1 in an
    /// etch hole, 0 on the plate), empty while no static layer is separated.
    pub(super) hole: Vec<f32>,
    /// Per ROI row: whether any pixel of it shows the static layer.
    pub(super) hole_rows: Vec<bool>,
    pub(super) gx: Vec<f32>,
    pub(super) gy: Vec<f32>,
    /// Prefiltered reference (thesis mode).
    pub(super) refp: Vec<f32>,
    /// Integer pixel positions of the ROI (thesis mode).
    pub(super) px: Vec<[u32; 2]>,
    pub(super) a: GradSums,
    /// Thesis linear bias compensation: true = bias * one-step estimate.
    pub(super) bias: [[f64; 2]; 2],
    /// Iterative mode's Newton matrix: the inverse of sum g s^T (g: the residual weights,
    /// s: the spline gradient, i.e. the Jacobian of the resampled patch). The step
    /// -newton * b keeps the fixed point sum g r = 0 of the weights g while converging like
    /// Gauss-Newton on the resampling model.
    pub(super) newton: [[f64; 2]; 2],
}

impl Template {
    /// Where the ROI's pixel at offset `q` lands in the frame when the ROI centre moves by
    /// `t` and the ROI turns by the angle whose sine and cosine are `(s, c)`.
    #[inline]
    pub(super) fn point(&self, t: [f64; 2], (s, c): (f64, f64), q: [f32; 2]) -> [f64; 2] {
        let (qx, qy) = (q[0] as f64, q[1] as f64);
        [
            self.centre[0] + t[0] + c * qx + s * qy,
            self.centre[1] + t[1] - s * qx + c * qy,
        ]
    }
}

impl Template {
    /// The residuals of ROI row `row` against the frame's spline, the row's first point at
    /// `p0` and the next ones `dir` apart: `f(k, r)` for each pixel index `k` of the row,
    /// with `r = frame - refv` or, with a static layer, `r = frame - hole * static - refv`
    /// (the two-layer model: the plate moves with the pose, the static layer does not).
    #[inline]
    pub(super) fn residuals_line(
        &self,
        frame: &Spline,
        statics: Option<&Spline>,
        row: usize,
        p0: [f64; 2],
        dir: [f64; 2],
        mut f: impl FnMut(usize, f32),
    ) {
        let k0 = row * self.cols;
        let refv = &self.refv[k0..k0 + self.cols];
        match statics {
            Some(st) if self.hole_rows.get(row).copied().unwrap_or(false) => {
                let hole = &self.hole[k0..k0 + self.cols];
                sample_lines([frame, st], p0, dir, self.cols, |j, [v, s]| {
                    f(k0 + j, v - hole[j] * s - refv[j])
                });
            }
            _ => frame.sample_line(p0, dir, self.cols, |j, v| f(k0 + j, v - refv[j])),
        }
    }
}

impl Template {
    /// [`Template::residuals_line`] by blocks of [`LANES`] points: `f(k0, m, r)` for the
    /// row's pixel indices `k0..k0 + m`, `r[j]` the residual at `k0 + j` (0 from `m` on).
    #[inline]
    pub(super) fn residual_blocks(
        &self,
        frame: &Spline,
        statics: Option<&Spline>,
        row: usize,
        p0: [f64; 2],
        dir: [f64; 2],
        mut f: impl FnMut(usize, usize, [f32; LANES]),
    ) {
        let k0 = row * self.cols;
        let refv = &self.refv[k0..k0 + self.cols];
        let lane = |v: &[f32], j0: usize, m: usize| lane(&v[j0..j0 + m]);
        match statics {
            Some(st) if self.hole_rows.get(row).copied().unwrap_or(false) => {
                let hole = &self.hole[k0..k0 + self.cols];
                sample_blocks([frame, st], p0, dir, self.cols, |j0, m, [v, s]| {
                    let (h, a) = (lane(hole, j0, m), lane(refv, j0, m));
                    // (element loops, not `array::from_fn`, which was not always inlined)
                    let mut r = [0.0f32; LANES];
                    for j in 0..LANES {
                        r[j] = v[j] - h[j] * s[j] - a[j];
                    }
                    f(k0 + j0, m, r);
                });
            }
            _ => sample_blocks([frame], p0, dir, self.cols, |j0, m, [v]| {
                let a = lane(refv, j0, m);
                let mut r = [0.0f32; LANES];
                for j in 0..LANES {
                    r[j] = v[j] - a[j];
                }
                f(k0 + j0, m, r);
            }),
        }
    }
}

/// The reference's gradient planes used to weight the residuals: the Farid-Simoncelli pair
/// in both modes. (The exact gradient of the spline interpolant was measured as the weight
/// too: it converges faster but weights the near-Nyquist content, where interpolation is
/// least accurate, and tripled the calibration error; it now only shapes the Newton step,
/// see [`spline_gradients`].)
pub(super) fn reference_gradients(refimg: &Image) -> (Vec<f32>, Vec<f32>) {
    let (w, h) = (refimg.width, refimg.height);
    (
        filter_separable(&refimg.data, w, h, &DERIVATIVE, &PREFILTER),
        filter_separable(&refimg.data, w, h, &PREFILTER, &DERIVATIVE),
    )
}

/// The iterative mode's residual weights: the Farid-Simoncelli gradient (as in
/// [`reference_gradients`]) of the reference smoothed twice more with PREFILTER along both
/// axes (K^2). Since K is symmetric, `sum g r = 0` with these weights is `sum grad(R) (K^2 *
/// r) = 0`: the residual is low-passed before it counts, so its near-Nyquist part, where
/// the cubic B-spline's interpolation error depends on the sub-pixel position (pixel
/// locking), hardly counts. Smoothing the frames themselves does the same for a plain plate
/// but breaks the two-layer model at the hole edges (K * (H S) is not (K * H)(K * S)); here
/// the residual `frame - hole * static - plate` stays exact.
///
/// Measured on the noise-free +/-1 deg calibration with a uniform substrate: 0.1855 mdeg with
/// the plain weights, 0.0955 with K, 0.0615 with K^2 (frames smoothed with K instead: 0.0508,
/// but 0.59 instead of 0.39 over the in-focus substrate). On the noisy 16-phase sinusoid over
/// eight seeds the p-p error's mean goes from +0.42 to +0.09 mdeg (rms 0.61 to 0.49); one
/// ROI's translation spread from 1.17 / 1.40 to 1.39 / 1.38 times the Cramer-Rao bound.
pub(super) fn residual_weights(refimg: &Image) -> (Vec<f32>, Vec<f32>) {
    let (w, h) = (refimg.width, refimg.height);
    let mut tmp = vec![0.0f32; w * h];
    let mut smooth = refimg.clone();
    for _ in 0..2 {
        let src = smooth.data.clone();
        // the 2-pixel border keeps its values
        filter_separable_into(
            &src,
            w,
            h,
            &PREFILTER,
            &PREFILTER,
            &mut tmp,
            &mut smooth.data,
        );
    }
    reference_gradients(&smooth)
}

/// The exact gradient of the reference's B-spline interpolant at every pixel: the Jacobian
/// of the resampled frame with respect to the ROI's translation, near convergence.
pub(super) fn spline_gradients(spline: &Spline) -> (Vec<f32>, Vec<f32>) {
    let (w, h) = (spline.width, spline.height);
    let (mut gx, mut gy) = (vec![0.0; w * h], vec![0.0; w * h]);
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            let g = spline.gradient_at_pixel(x, y);
            gx[y * w + x] = g[0];
            gy[y * w + x] = g[1];
        }
    }
    (gx, gy)
}

/// Builds the template of one ROI from a (flat-fielded) reference and its filtered planes.
pub(super) fn make_template(
    refimg: &Image,
    [gx, gy]: [&[f32]; 2],
    [sx, sy]: [&[f32]; 2],
    pp: &[f32],
    r: &crate::roi::Roi,
) -> Template {
    let w = refimg.width;
    let c = r.centre();
    let mut t = Template {
        centre: c,
        offs: Vec::new(),
        cols: r.w,
        refv: Vec::new(),
        hole: Vec::new(),
        hole_rows: Vec::new(),
        gx: Vec::new(),
        gy: Vec::new(),
        refp: Vec::new(),
        px: Vec::new(),
        a: GradSums::default(),
        bias: [[1.0, 0.0], [0.0, 1.0]],
        newton: [[0.0; 2]; 2],
    };
    let mut m = [[0.0f64; 2]; 2];
    for y in r.y..r.y + r.h {
        for x in r.x..r.x + r.w {
            let k = y * w + x;
            t.offs
                .push([(x as f64 - c[0]) as f32, (y as f64 - c[1]) as f32]);
            t.refv.push(refimg.data[k]);
            t.gx.push(gx[k]);
            t.gy.push(gy[k]);
            t.refp.push(pp[k]);
            t.px.push([x as u32, y as u32]);
            let (a, b) = (gx[k] as f64, gy[k] as f64);
            t.a.sxx += a * a;
            t.a.sxy += a * b;
            t.a.syy += b * b;
            t.a.n += 1.0;
            let (u, v) = (sx[k] as f64, sy[k] as f64);
            m[0][0] += a * u;
            m[0][1] += a * v;
            m[1][0] += b * u;
            m[1][1] += b * v;
        }
    }
    let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
    if det.abs() > 1e-12 * (m[0][0].abs() + m[1][1].abs()).powi(2) {
        t.newton = [
            [m[1][1] / det, -m[0][1] / det],
            [-m[1][0] / det, m[0][0] / det],
        ];
    }
    t
}

/// The thesis's linear bias compensation for one ROI: the reference resampled at known
/// shifts s1 = (0.5, 0), s2 = (0, 0.5) gives one-step estimates e1, e2; the compensation
/// M = [s1 s2] [e1 e2]^-1 maps a one-step estimate to the true shift. A ROI at the frame's
/// border (3 px from it, which the layout allows) cannot be resampled half a pixel outwards:
/// it is calibrated on the shift of -0.5 px along that axis (it used to keep no
/// compensation at all).
pub(super) fn calibrate_bias(tp: &Template, ref_spline: &Spline) -> [[f64; 2]; 2] {
    let identity = [[1.0, 0.0], [0.0, 1.0]];
    let (x0, y0) = (tp.px[0][0] as i64, tp.px[0][1] as i64);
    let (x1, y1) = (
        tp.px.last().unwrap()[0] as i64,
        tp.px.last().unwrap()[1] as i64,
    );
    let (ww, wh) = ((x1 - x0 + 5) as usize, (y1 - y0 + 5) as usize);
    // the one-step estimate of the content moved by +s: F(x) = Ref(x - s), prefiltered on
    // the ROI window; None where the window leaves the spline
    let one_step = |s: [f64; 2]| -> Option<[f64; 2]> {
        let mut win = vec![0.0f32; ww * wh];
        for j in 0..wh {
            for i in 0..ww {
                let x = (x0 - 2 + i as i64) as f64 - s[0];
                let y = (y0 - 2 + j as i64) as f64 - s[1];
                if !ref_spline.inside(x, y) {
                    return None;
                }
                win[j * ww + i] = ref_spline.sample(x, y);
            }
        }
        let p = filter_separable(&win, ww, wh, &PREFILTER, &PREFILTER);
        let (mut bx, mut by) = (0.0, 0.0);
        for k in 0..tp.px.len() {
            let i = (tp.px[k][0] as i64 - x0 + 2) as usize;
            let j = (tp.px[k][1] as i64 - y0 + 2) as usize;
            let r = (p[j * ww + i] - tp.refp[k]) as f64;
            bx += tp.gx[k] as f64 * r;
            by += tp.gy[k] as f64 * r;
        }
        GradSums {
            sxt: bx,
            syt: by,
            ..tp.a
        }
        .solve()
    };
    let mut est = [[0.0; 2]; 2];
    let mut shift = [0.0; 2];
    for col in 0..2 {
        let axis = |v: f64| if col == 0 { [v, 0.0] } else { [0.0, v] };
        let Some((s, d)) = [0.5, -0.5]
            .into_iter()
            .find_map(|v| one_step(axis(v)).map(|d| (v, d)))
        else {
            return identity;
        };
        shift[col] = s;
        est[0][col] = d[0];
        est[1][col] = d[1];
    }
    // M = S E^-1 with S = diag(shift)
    let det = est[0][0] * est[1][1] - est[0][1] * est[1][0];
    if det.abs() < 1e-12 {
        return identity;
    }
    let (kx, ky) = (shift[0] / det, shift[1] / det);
    [
        [kx * est[1][1], -kx * est[0][1]],
        [-ky * est[1][0], ky * est[0][0]],
    ]
}

#[cfg(test)]
mod tests {
    use super::super::Pose;
    use super::super::fine::thesis_step;
    use super::super::scene::Blobs;
    use super::*;
    use crate::roi::Roi;

    fn template_of(reference: &Image, roi: Roi) -> (Template, Spline) {
        let (w, h) = (reference.width, reference.height);
        let (gx, gy) = reference_gradients(reference);
        let spline = Spline::from_image(reference);
        let (sx, sy) = spline_gradients(&spline);
        let pp = filter_separable(&reference.data, w, h, &PREFILTER, &PREFILTER);
        (
            make_template(reference, [&gx, &gy], [&sx, &sy], &pp, &roi),
            spline,
        )
    }

    #[test]
    fn template_sums_cover_the_roi_and_the_newton_matrix_inverts_g_s() {
        let (w, h) = (128, 128);
        let reference = Blobs::new(w, h, 200, 2).render(w, h, [63.5, 63.5], Pose::default());
        let roi = Roi {
            x: 32,
            y: 40,
            w: 48,
            h: 32,
        };
        let (tp, _) = template_of(&reference, roi);
        assert_eq!(tp.a.n, (48 * 32) as f64);
        assert_eq!(tp.offs.len(), 48 * 32);
        assert_eq!(tp.centre, roi.centre());
        // newton = (sum g s^T)^-1: check newton * m = I with m rebuilt from the planes
        let (gx, gy) = reference_gradients(&reference);
        let (sx, sy) = spline_gradients(&Spline::from_image(&reference));
        let mut m = [[0.0f64; 2]; 2];
        for p in &tp.px {
            let k = p[1] as usize * w + p[0] as usize;
            let (a, b, u, v) = (gx[k] as f64, gy[k] as f64, sx[k] as f64, sy[k] as f64);
            m[0][0] += a * u;
            m[0][1] += a * v;
            m[1][0] += b * u;
            m[1][1] += b * v;
        }
        for (i, row) in tp.newton.iter().enumerate() {
            for (j, (m0, m1)) in m[0].iter().zip(&m[1]).enumerate() {
                let v = row[0] * m0 + row[1] * m1;
                assert!(
                    (v - (i == j) as u8 as f64).abs() < 1e-6,
                    "N M [{i}][{j}] = {v}"
                );
            }
        }
    }

    /// The thesis compensation of a 48-px ROI at (`x`, `y`) of a 128x128 scene, applied to
    /// the one-step estimates of exactly the `shifts` it was calibrated on, gives them back.
    fn compensation_returns_its_calibration_shifts(x: usize, y: usize, shifts: [[f64; 2]; 2]) {
        let (w, h) = (128, 128);
        let o = [63.5, 63.5];
        let scene = Blobs::new(w, h, 200, 9);
        let reference = scene.render(w, h, o, Pose::default());
        let roi = Roi { x, y, w: 48, h: 48 };
        let (mut tp, spline) = template_of(&reference, roi);
        tp.bias = calibrate_bias(&tp, &spline);
        assert_ne!(tp.bias, [[1.0, 0.0], [0.0, 1.0]], "a calibration was made");
        for s in shifts {
            // the calibration's own frame: the reference's spline resampled at -s, at every
            // pixel the spline reaches (the prefilter at a ROI's edge reads 2 px out)
            let mut f = Image::zeros(w, h);
            for y in 0..h {
                for x in 0..w {
                    let (u, v) = (x as f64 - s[0], y as f64 - s[1]);
                    if spline.inside(u, v) {
                        f.data[y * w + x] = spline.sample(u, v);
                    }
                }
            }
            let fp = Image {
                width: w,
                height: h,
                data: filter_separable(&f.data, w, h, &PREFILTER, &PREFILTER),
            };
            let (d, _) = thesis_step(&tp, &fp, [0.0, 0.0]).unwrap();
            assert!(
                (d[0] - s[0]).abs() < 1e-3 && (d[1] - s[1]).abs() < 1e-3,
                "{d:?} vs {s:?}"
            );
        }
    }

    /// The thesis compensation is calibrated on half-pixel shifts: applied to the one-step
    /// estimate of exactly such a shift, it gives the shift back.
    #[test]
    fn bias_compensation_returns_the_calibration_shifts() {
        compensation_returns_its_calibration_shifts(40, 40, [[0.5, 0.0], [0.0, 0.5]]);
    }

    /// A ROI 3 px from the frame's top-left corner (as close as the layout allows) cannot
    /// be resampled half a pixel outwards: it is calibrated on -0.5 px, and its compensation
    /// gives those shifts back (it used to keep the identity, no compensation).
    #[test]
    fn a_roi_at_the_border_is_calibrated_on_the_shift_that_stays_inside() {
        compensation_returns_its_calibration_shifts(3, 3, [[-0.5, 0.0], [0.0, -0.5]]);
    }
}
