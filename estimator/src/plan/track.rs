//! One ROI's translation between two images by the gradient method, on its own (no plan,
//! no rotation): the accuracy tests' probe of the translation stage.

use super::Mode;
use super::fine::{refine_step, thesis_step};
use super::template::{
    calibrate_bias, make_template, reference_gradients, residual_weights, spline_gradients,
};
use crate::gradient::{PREFILTER, filter_separable};
use crate::image::Image;
use crate::interp::Spline;

/// The translation of one ROI's content between `reference` and `frame` by the gradient
/// method, without rotation: `iterative` resamples until the update is below `tol_px`;
/// `thesis` takes one step at the rounded `start` with the linear bias compensation.
/// Returns the translation and the number of steps, or None (ROI left the frame, no
/// texture, or no convergence within `max_iter`).
pub fn track_translation(
    reference: &Image,
    frame: &Image,
    roi: crate::roi::Roi,
    start: [f64; 2],
    mode: Mode,
    tol_px: f64,
    max_iter: usize,
) -> Option<([f64; 2], usize)> {
    let (w, h) = (reference.width, reference.height);
    let (gx, gy) = match mode {
        Mode::Iterative => residual_weights(reference),
        Mode::Thesis => reference_gradients(reference),
    };
    let (sx, sy) = spline_gradients(&Spline::from_image(reference));
    let pp = filter_separable(&reference.data, w, h, &PREFILTER, &PREFILTER);
    let mut tp = make_template(reference, [&gx, &gy], [&sx, &sy], &pp, &roi);
    tp.a.solve()?;
    match mode {
        Mode::Thesis => {
            tp.bias = calibrate_bias(&tp, &Spline::from_image(reference));
            let framep = Image {
                width: w,
                height: h,
                data: filter_separable(&frame.data, w, h, &PREFILTER, &PREFILTER),
            };
            let t0 = [start[0].round(), start[1].round()];
            let (d, _) = thesis_step(&tp, &framep, t0)?;
            Some(([t0[0] + d[0], t0[1] + d[1]], 1))
        }
        Mode::Iterative => {
            let spline = Spline::from_image(frame);
            let mut t = start;
            for it in 1..=max_iter {
                let (d, _) = refine_step(&tp, &spline, None, 0.0, t)?;
                t[0] += d[0];
                t[1] += d[1];
                if d[0].abs().max(d[1].abs()) < tol_px {
                    return Some((t, it));
                }
            }
            None
        }
    }
}
