//! The coarse stage: a box pyramid of the masked region and its outline, a Gauss-Newton
//! rigid fit level by level, and the exhaustive search that restarts a failed warm start.

use super::Pose;
use crate::image::Image;
use crate::roi::RoiLayout;

/// One coarse pyramid level: box average over `f x f` pixels.
#[derive(Clone)]
pub(super) struct Level {
    pub(super) f: usize,
    pub(super) w: usize,
    pub(super) h: usize,
    pub(super) frame: Vec<f32>,
    /// Template points: full-resolution position, reference value, gradient per full px.
    pub(super) pts: Vec<[f32; 5]>,
}

impl Level {
    /// Bilinear sample of this level's frame at a full-resolution point.
    #[inline]
    pub(super) fn sample(&self, x: f64, y: f64) -> Option<f32> {
        let half = (self.f as f64 - 1.0) / 2.0;
        let u = (x - half) / self.f as f64;
        let v = (y - half) / self.f as f64;
        if u < 0.0 || v < 0.0 || u >= (self.w - 1) as f64 || v >= (self.h - 1) as f64 {
            return None;
        }
        let (ui, vi) = (u as usize, v as usize);
        let (fu, fv) = ((u - ui as f64) as f32, (v - vi as f64) as f32);
        let i = vi * self.w + ui;
        let top = self.frame[i] * (1.0 - fu) + self.frame[i + 1] * fu;
        let bot = self.frame[i + self.w] * (1.0 - fu) + self.frame[i + self.w + 1] * fu;
        Some(top * (1.0 - fv) + bot * fv)
    }
}

/// Coarse levels f = 2, 4, ... down to about 48 px on the long side, template = the mask
/// (or the ROIs' bounding box) dilated so that the moving part's outline is included.
pub(super) fn build_levels(refimg: &Image, layout: &RoiLayout, mask: Option<&Image>) -> Vec<Level> {
    let (w, h) = (refimg.width, refimg.height);
    let inside = |x: usize, y: usize| -> bool {
        match mask {
            Some(m) => m.at(x, y) > 0.0,
            None => layout
                .rois
                .iter()
                .any(|r| x >= r.x && x < r.x + r.w && y >= r.y && y < r.y + r.h),
        }
    };
    let mut levels = Vec::new();
    // Start at 4x: the fine stage converges from a 4x estimate (~0.1 px), and the 2x level
    // cost a fifth of the frame time. Tiny frames start at 2x.
    let mut f = if w / 4 >= 24 && h / 4 >= 24 { 4 } else { 2 };
    while w / f >= 12 && h / f >= 12 {
        let (lw, lh) = (w / f, h / f);
        let mut img = vec![0.0f32; lw * lh];
        let mut ins = vec![false; lw * lh];
        box_down(&refimg.data, w, f, lw, lh, &mut img);
        for j in 0..lh {
            for i in 0..lw {
                let (cx, cy) = (i * f + f / 2, j * f + f / 2);
                ins[j * lw + i] = inside(cx.min(w - 1), cy.min(h - 1));
            }
        }
        // dilate by 2 coarse pixels to include the outline
        let mut dil = ins.clone();
        for j in 0..lh {
            for i in 0..lw {
                if ins[j * lw + i] {
                    for dj in -2i64..=2 {
                        for di in -2i64..=2 {
                            let (a, b) = (i as i64 + di, j as i64 + dj);
                            if a >= 0 && b >= 0 && (a as usize) < lw && (b as usize) < lh {
                                dil[b as usize * lw + a as usize] = true;
                            }
                        }
                    }
                }
            }
        }
        let mut pts = Vec::new();
        let half = (f as f32 - 1.0) / 2.0;
        for j in 1..lh - 1 {
            for i in 1..lw - 1 {
                if !dil[j * lw + i] {
                    continue;
                }
                let k = j * lw + i;
                let gx = (img[k + 1] - img[k - 1]) / (2.0 * f as f32);
                let gy = (img[k + lw] - img[k - lw]) / (2.0 * f as f32);
                pts.push([
                    i as f32 * f as f32 + half,
                    j as f32 * f as f32 + half,
                    img[k],
                    gx,
                    gy,
                ]);
            }
        }
        levels.push(Level {
            f,
            w: lw,
            h: lh,
            frame: vec![0.0; lw * lh],
            pts,
        });
        if w.max(h) / f <= 48 {
            break;
        }
        f *= 2;
    }
    levels
}

pub(super) fn box_down(src: &[f32], w: usize, f: usize, lw: usize, lh: usize, out: &mut [f32]) {
    let inv = 1.0 / (f * f) as f32;
    for j in 0..lh {
        for i in 0..lw {
            let mut s = 0.0f32;
            for y in j * f..j * f + f {
                for v in &src[y * w + i * f..y * w + i * f + f] {
                    s += v;
                }
            }
            out[j * lw + i] = s * inv;
        }
    }
}

/// Each level from the one below it (levels double their factor), the first from the frame.
pub(super) fn build_frame_levels(frame: &Image, levels: &mut [Level]) {
    for k in 0..levels.len() {
        let (below, rest) = levels.split_at_mut(k);
        let l = &mut rest[0];
        match below.last() {
            Some(p) => box_down(&p.frame, p.w, 2, l.w, l.h, &mut l.frame),
            None => box_down(&frame.data, frame.width, l.f, l.w, l.h, &mut l.frame),
        }
    }
}

/// Gauss-Newton rigid fit at each coarse level from the coarsest, starting at `start`.
pub(super) fn coarse_refine(
    levels: &[Level],
    o: [f64; 2],
    start: Pose,
    count: usize,
) -> Option<Pose> {
    let mut pose = start;
    for l in levels[..count].iter().rev() {
        pose = gauss_newton(l, o, pose, 12)?;
    }
    Some(pose)
}

pub(super) fn gauss_newton(l: &Level, o: [f64; 2], mut pose: Pose, iters: usize) -> Option<Pose> {
    use nalgebra::{Matrix3, Vector3};
    for _ in 0..iters {
        let (s, c) = pose.angle.sin_cos();
        let mut hm = Matrix3::<f64>::zeros();
        let mut b = Vector3::<f64>::zeros();
        let mut used = 0usize;
        for p in &l.pts {
            let (ux, uy) = (p[0] as f64 - o[0], p[1] as f64 - o[1]);
            let x = c * ux + s * uy + o[0] + pose.t[0];
            let y = -s * ux + c * uy + o[1] + pose.t[1];
            let Some(v) = l.sample(x, y) else { continue };
            used += 1;
            let r = (v - p[2]) as f64;
            // frame gradient ~ R * reference gradient
            let (g0, g1) = (p[3] as f64, p[4] as f64);
            let (fx, fy) = (c * g0 + s * g1, -s * g0 + c * g1);
            let da = [-s * ux + c * uy, -c * ux - s * uy];
            let j = Vector3::new(fx * da[0] + fy * da[1], fx, fy);
            hm += j * j.transpose();
            b += j * r;
        }
        if used < 16 {
            return None;
        }
        let delta = hm.cholesky()?.solve(&(-b));
        pose.angle += delta[0];
        pose.t[0] += delta[1];
        pose.t[1] += delta[2];
        if !pose.angle.is_finite() {
            return None;
        }
        if delta[1].abs() + delta[2].abs() + delta[0].abs() * 200.0 < 0.005 * l.f as f64 {
            break;
        }
    }
    Some(pose)
}

/// Exhaustive search at the coarsest level: angles within +/-max_angle in steps of about
/// one coarse pixel at the template's radius, translations over a range that covers a
/// rotation about a pivot up to 1.5 frame sizes away; the pose of least mean squared
/// difference is returned.
pub(super) fn coarse_search(
    levels: &[Level],
    o: [f64; 2],
    max_angle: f64,
    size: usize,
) -> Option<Pose> {
    let l = levels.last()?;
    let radius = l
        .pts
        .iter()
        .map(|p| ((p[0] as f64 - o[0]).powi(2) + (p[1] as f64 - o[1]).powi(2)).sqrt())
        .fold(1.0, f64::max);
    let da = l.f as f64 / radius;
    let na = (max_angle / da).ceil() as i64;
    let trange = (max_angle * 1.5 * size as f64 + 0.05 * size as f64) / l.f as f64;
    let nt = trange.ceil() as i64;
    let mut best = (f64::INFINITY, Pose::default());
    for ia in -na..=na {
        let a = ia as f64 * da;
        let (s, c) = a.sin_cos();
        for iy in -nt..=nt {
            for ix in -nt..=nt {
                let t = [ix as f64 * l.f as f64, iy as f64 * l.f as f64];
                let (mut ssd, mut n) = (0.0f64, 0usize);
                for p in &l.pts {
                    let (ux, uy) = (p[0] as f64 - o[0], p[1] as f64 - o[1]);
                    let x = c * ux + s * uy + o[0] + t[0];
                    let y = -s * ux + c * uy + o[1] + t[1];
                    if let Some(v) = l.sample(x, y) {
                        let r = (v - p[2]) as f64;
                        ssd += r * r;
                        n += 1;
                    }
                }
                // require most of the template to overlap the frame
                if n * 4 >= l.pts.len() * 3 {
                    let m = ssd / n as f64;
                    if m < best.0 {
                        best = (m, Pose { angle: a, t });
                    }
                }
            }
        }
    }
    best.0.is_finite().then_some(best.1)
}

#[cfg(test)]
mod tests {
    use super::super::scene::Blobs;
    use super::*;

    #[test]
    fn box_down_averages_each_block() {
        let (w, h) = (8, 4);
        let src: Vec<f32> = (0..w * h).map(|i| i as f32).collect();
        let mut out = vec![0.0; 4 * 2];
        box_down(&src, w, 2, 4, 2, &mut out);
        // block (0,0): pixels 0, 1, 8, 9
        assert_eq!(out[0], (0.0 + 1.0 + 8.0 + 9.0) / 4.0);
        assert_eq!(out[5], (18.0 + 19.0 + 26.0 + 27.0) / 4.0);
    }

    /// The exhaustive search finds a pose far from the identity (4 degrees and tens of
    /// pixels), and the pyramid's Gauss-Newton takes it to a fraction of a pixel.
    #[test]
    fn search_then_refine_finds_a_large_rigid_motion() {
        let (w, h) = (256, 192);
        let o = [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0];
        let scene = Blobs::new(w, h, 500, 11);
        let reference = scene.render(w, h, o, Pose::default());
        let layout = RoiLayout::rectangle(
            w,
            h,
            crate::roi::Roi {
                x: 8,
                y: 8,
                w: w - 16,
                h: h - 16,
            },
            32,
        )
        .unwrap();
        let mut levels = build_levels(&reference, &layout, None);
        assert!(levels.len() >= 2, "at least two levels for a 256-px frame");
        let truth = Pose {
            angle: f64::to_radians(4.0),
            t: [13.0, -9.0],
        };
        build_frame_levels(&scene.render(w, h, o, truth), &mut levels);
        let found = coarse_search(&levels, o, f64::to_radians(6.0), w).expect("a pose");
        let refined = coarse_refine(&levels, o, found, levels.len()).expect("refined");
        let dt = (refined.t[0] - truth.t[0]).hypot(refined.t[1] - truth.t[1]);
        assert!(dt < 0.5, "translation off by {dt} px: {refined:?}");
        assert!((refined.angle - truth.angle).abs().to_degrees() < 0.05);
    }
}
