//! The moving part found from the recording itself, for a start without a mask: the pixels
//! whose intensity changes across the first frames (the phases of a cycle, or the steps of a
//! calibration series), while the anchors, the substrate and the frame stay still.
//!
//! Method: the per-pixel temporal standard deviation over the frames, averaged over a box of
//! [`BOX`] pixels (a moving textured plate changes everywhere at that scale, its holes and
//! grain included; a static pixel only by its noise), split into "still" and "moving" by
//! Otsu's threshold (the two populations are far apart: noise against motion times texture),
//! eroded by the box's half-width plus [`MARGIN`] so that no ROI reaches past the part's
//! outline, where the smoothing spread the change.
//!
//! That first mask also holds the band the part sweeps over (large in a calibration series:
//! a degree at 700 px from the pivot is 12 px). [`refine`] erodes it by the part's largest
//! displacement in the frames, measured with ROIs on the first mask.

use crate::image::Image;

/// Side of the box that averages the change, px (about two etch-hole pitches).
pub const BOX: usize = 15;
/// Extra erosion beyond the box's half-width, px.
pub const MARGIN: usize = 2;

/// Where the measured motion moves a pixel by more than this, its temporal change decides
/// whether it moves; below, its appearance in frame 0 does ([`extend_slow`]).
pub const DECISIVE_PX: f64 = 1.5;

/// Why no mask could be found.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum AutoMaskError {
    #[error("need at least 2 frames to see what moves, got {0}")]
    TooFewFrames(usize),
    #[error("nothing in the first {0} frames moves more than the noise: give --mask or --rois")]
    NothingMoves(usize),
}

/// The mask (1 = moving, 0 = still) of `w x h` frames from `frames` (row-major, `w` pixels
/// per row, all the same size).
pub fn moving_mask(frames: &[&[u16]], w: usize, h: usize) -> Result<Image, AutoMaskError> {
    let n = frames.len();
    if n < 2 {
        return Err(AutoMaskError::TooFewFrames(n));
    }
    // temporal standard deviation per pixel (two passes in f64 for the few frames used)
    let mut sd = vec![0.0f32; w * h];
    for (k, v) in sd.iter_mut().enumerate() {
        let mean = frames.iter().map(|f| f[k] as f64).sum::<f64>() / n as f64;
        let var = frames
            .iter()
            .map(|f| (f[k] as f64 - mean).powi(2))
            .sum::<f64>()
            / (n - 1) as f64;
        *v = var.sqrt() as f32;
    }
    let smooth = box_mean(&sd, w, h, BOX);
    let Some(t) = otsu(&smooth) else {
        return Err(AutoMaskError::NothingMoves(n));
    };
    // the two classes must be well apart: a mean "moving" change of at least 3x the still
    // class's median. (Its median, not its mean: the still class also takes the moving
    // part's slowest pixels, near the pivot or on smooth plate, whose tail raised the mean:
    // the 320x240 long run at 0.3 um/px, 1.5 px of motion, had its moving class at 2.96x
    // the still class's mean and 3.7x its median, and did not start. A recording where
    // nothing moves has classes of shot noise at two brightnesses: sqrt(2.8) = 1.7x for
    // the generator's plate against its substrate.)
    let (mut hi, mut nhi) = (0.0f64, 0usize);
    let mut still = Vec::with_capacity(smooth.len());
    for &v in &smooth {
        if v > t {
            hi += v as f64;
            nhi += 1;
        } else {
            still.push(v);
        }
    }
    let still_median = if still.is_empty() {
        0.0
    } else {
        let mid = still.len() / 2;
        *still.select_nth_unstable_by(mid, f32::total_cmp).1 as f64
    };
    if nhi == 0 || still.is_empty() || hi / nhi as f64 <= 3.0 * still_median.max(1e-6) {
        return Err(AutoMaskError::NothingMoves(n));
    }
    let moving: Vec<bool> = smooth.iter().map(|&v| v > t).collect();
    let eroded = erode(&moving, w, h, BOX / 2 + MARGIN);
    Ok(Image {
        width: w,
        height: h,
        data: eroded.iter().map(|&m| if m { 1.0 } else { 0.0 }).collect(),
    })
}

/// What [`misses_the_motion`] found: a given mask that covers mostly still pixels while
/// the moving ones lie outside it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MaskMiss {
    /// Of the mask's pixels, the fraction in the moving class of [`moving_mask`].
    pub inside_moving: f64,
    /// Of the moving class, the fraction outside the mask.
    pub moving_outside: f64,
}

/// Whether the given `mask` (non-zero = the moving part) misses what moves in `frames`:
/// at most a fifth of it moves, and at least four fifths of what moves lies outside it
/// (an inverted mask, 255 = still, measured the static substrate and the plate's edges:
/// 22 frames `ok` up to 382 mdeg and 1.4 px off). None where it does not, or where
/// nothing moves more than the noise (a small motion tells nothing).
pub fn misses_the_motion(mask: &Image, frames: &[&[u16]], w: usize, h: usize) -> Option<MaskMiss> {
    let moving = moving_mask(frames, w, h).ok()?;
    let (mut masked, mut both, mut moves) = (0usize, 0usize, 0usize);
    for (m, v) in mask.data.iter().zip(&moving.data) {
        let (m, v) = (*m > 0.0, *v > 0.0);
        masked += m as usize;
        moves += v as usize;
        both += (m && v) as usize;
    }
    if masked == 0 || moves == 0 {
        return None;
    }
    let miss = MaskMiss {
        inside_moving: both as f64 / masked as f64,
        moving_outside: (moves - both) as f64 / moves as f64,
    };
    (miss.inside_moving <= 0.2 && miss.moving_outside >= 0.8).then_some(miss)
}

/// Where a rigid pose (the sine and cosine of its angle, and its translation `t` of the
/// point `o`, px) takes pixel `(x, y)` of frame 0: `Pose::apply` with the trigonometry
/// taken once per pose, for loops over every pixel.
#[inline]
fn moved((s, c): (f64, f64), t: [f64; 2], o: [f64; 2], x: usize, y: usize) -> [f64; 2] {
    let (ux, uy) = (x as f64 - o[0], y as f64 - o[1]);
    [
        c * ux + s * uy + o[0] + t[0],
        -s * ux + c * uy + o[1] + t[1],
    ]
}

/// The motion test's ratio: a pixel moves with the part where the frames, sampled where the
/// measured motion took it, differ from frame 0 by less than this share of what they differ
/// at the pixel itself (box sums of squares over [`BOX`]). Both sums hold the same noise;
/// two noise-only sums over a box and the frames differ by a few percent, so a ratio this far
/// from 1 is the motion's own signature (the plate's texture carried along), not chance.
pub const MOVES_RATIO: f64 = 0.5;

/// Adds the parts whose motion the first mask missed: its threshold on the change splits
/// fast-moving texture from noise, and nearer a pivot the same plate moves less and changes
/// less, so its slower part can fall below that threshold while it still moves by pixels.
/// The measured rigid motion (`poses`, as in [`refine`]) says where each pixel of frame 0
/// would be in each frame; a pixel moves with the part when the frames sampled there match
/// frame 0 clearly better than the frames at the pixel itself do ([`MOVES_RATIO`], sums of
/// squares over a [`BOX`]), and it connects to the part. The added region is eroded, like the
/// first mask, by the box's half-width plus [`MARGIN`].
pub fn extend_by_motion(
    rough: &Image,
    frames: &[&[u16]],
    poses: &[Option<(f64, [f64; 2])>],
    o: [f64; 2],
) -> Image {
    let (w, h) = (rough.width, rough.height);
    let f0 = frames[0];
    let (mut still, mut carried) = (vec![0.0f32; w * h], vec![0.0f32; w * h]);
    for (f, (a, t)) in frames
        .iter()
        .zip(poses)
        .skip(1)
        .filter_map(|(f, p)| p.map(|p| (f, p)))
    {
        let (s, c) = a.sin_cos();
        for y in 0..h {
            for x in 0..w {
                let k = y * w + x;
                let [mx, my] = moved((s, c), t, o, x, y);
                let (fx, fy) = (mx.floor(), my.floor());
                if fx < 0.0 || fy < 0.0 || fx + 1.0 >= w as f64 || fy + 1.0 >= h as f64 {
                    // where the motion leaves the frame the pixel cannot be told: not moving
                    carried[k] += 1e9;
                    continue;
                }
                let (tx, ty) = ((mx - fx) as f32, (my - fy) as f32);
                let b = fy as usize * w + fx as usize;
                let v = |j: usize| f[j] as f32;
                let m = (1.0 - ty) * ((1.0 - tx) * v(b) + tx * v(b + 1))
                    + ty * ((1.0 - tx) * v(b + w) + tx * v(b + w + 1));
                let r = f0[k] as f32;
                carried[k] += (m - r) * (m - r);
                still[k] += (f[k] as f32 - r) * (f[k] as f32 - r);
            }
        }
    }
    let (still, carried) = (box_mean(&still, w, h, BOX), box_mean(&carried, w, h, BOX));
    let part: Vec<bool> = rough.data.iter().map(|&v| v > 0.0).collect();
    let candidate: Vec<bool> = (0..w * h)
        .map(|k| part[k] || (carried[k] as f64) < MOVES_RATIO * still[k] as f64)
        .collect();
    let keep = connected_to(&part, &candidate, w, h);
    let eroded = erode(&keep, w, h, BOX / 2 + MARGIN);
    Image {
        width: w,
        height: h,
        data: (0..w * h)
            .map(|k| if part[k] || eroded[k] { 1.0 } else { 0.0 })
            .collect(),
    }
}

/// The `candidate` pixels 4-connected to `part` (which are candidates themselves).
fn connected_to(part: &[bool], candidate: &[bool], w: usize, h: usize) -> Vec<bool> {
    let mut keep = part.to_vec();
    let mut stack: Vec<usize> = (0..w * h).filter(|&k| part[k]).collect();
    while let Some(k) = stack.pop() {
        let (x, y) = (k % w, k / w);
        let mut visit = |j: usize| {
            if candidate[j] && !keep[j] {
                keep[j] = true;
                stack.push(j);
            }
        };
        if x > 0 {
            visit(k - 1);
        }
        if x + 1 < w {
            visit(k + 1);
        }
        if y > 0 {
            visit(k - w);
        }
        if y + 1 < h {
            visit(k + w);
        }
    }
    keep
}

/// Adds the parts that moved too little to show: near the pivot a small motion changes the
/// pixels less than the noise. The measured rigid motion (`poses`, as in [`refine`]) says
/// where every pixel would have moved; where that is more than [`DECISIVE_PX`], the first
/// mask `rough` has already decided (a pixel outside it there is static). Where it is less,
/// a pixel joins the part when frame 0 looks like the part there (box mean and box standard
/// deviation nearer the part's than the static pixels', in units of each class's spread) and
/// it connects to the part. The added region is eroded by [`MARGIN`] + 2 px.
pub fn extend_slow(
    rough: &Image,
    frame0: &[u16],
    poses: &[Option<(f64, [f64; 2])>],
    o: [f64; 2],
) -> Image {
    let (w, h) = (rough.width, rough.height);
    let reach = |x: usize, y: usize| -> f64 {
        let mut r = 0.0f64;
        for (a, t) in poses.iter().flatten() {
            let (s, c) = a.sin_cos();
            let [mx, my] = moved((s, c), *t, o, x, y);
            r = r.max((mx - x as f64).hypot(my - y as f64));
        }
        r
    };
    let f: Vec<f32> = frame0.iter().map(|&v| v as f32).collect();
    let sq: Vec<f32> = f.iter().map(|v| v * v).collect();
    let (mean, mean2) = (box_mean(&f, w, h, BOX), box_mean(&sq, w, h, BOX));
    let sd: Vec<f32> = mean
        .iter()
        .zip(&mean2)
        .map(|(m, m2)| (m2 - m * m).max(0.0).sqrt())
        .collect();
    let part: Vec<bool> = rough.data.iter().map(|&v| v > 0.0).collect();
    let near: Vec<bool> = near_mask(&part, w, h);
    let decisive: Vec<bool> = (0..w * h)
        .map(|k| reach(k % w, k / w) > DECISIVE_PX)
        .collect();
    // class statistics of (box mean, box sd)
    let stats = |sel: &dyn Fn(usize) -> bool| -> Option<[f64; 4]> {
        let (mut n, mut a, mut b, mut a2, mut b2) = (0.0f64, 0.0, 0.0, 0.0, 0.0);
        for k in (0..w * h).filter(|&k| sel(k)) {
            let (x, y) = (mean[k] as f64, sd[k] as f64);
            n += 1.0;
            a += x;
            b += y;
            a2 += x * x;
            b2 += y * y;
        }
        if n < 100.0 {
            return None;
        }
        let (ma, mb) = (a / n, b / n);
        Some([
            ma,
            mb,
            (a2 / n - ma * ma).max(1e-6).sqrt(),
            (b2 / n - mb * mb).max(1e-6).sqrt(),
        ])
    };
    let (Some(mv), Some(st)) = (
        stats(&|k| part[k]),
        stats(&|k| decisive[k] && !near[k] && !part[k]),
    ) else {
        return rough.clone();
    };
    let dist = |c: &[f64; 4], k: usize| {
        ((mean[k] as f64 - c[0]) / c[2]).powi(2) + ((sd[k] as f64 - c[1]) / c[3]).powi(2)
    };
    let candidate: Vec<bool> = (0..w * h)
        .map(|k| part[k] || (!decisive[k] && dist(&mv, k) < dist(&st, k)))
        .collect();
    // keep what connects to the part (4-neighbour flood fill from it)
    let keep = connected_to(&part, &candidate, w, h);
    // the class boundary of box-averaged features lies near the edge itself (like the
    // threshold of the first mask), so the added region is eroded by the margin only
    let eroded = erode(&keep, w, h, MARGIN + 2);
    Image {
        width: w,
        height: h,
        data: (0..w * h)
            .map(|k| if part[k] || eroded[k] { 1.0 } else { 0.0 })
            .collect(),
    }
}

/// Pixels within [`BOX`] of the part (its dilation).
fn near_mask(part: &[bool], w: usize, h: usize) -> Vec<bool> {
    let inv: Vec<bool> = part.iter().map(|&b| !b).collect();
    erode(&inv, w, h, BOX).iter().map(|&b| !b).collect()
}

/// Drops the band the part swept over: the change seen in the first frames extends past the
/// part's frame-0 outline by at most the part's displacement there, so the first mask
/// `rough` is eroded, pixel by pixel, by the largest displacement of that pixel in the
/// frames (from each frame's rigid pose `poses[k]`: angle in radians and translation of
/// `o`, px; None = not measured), widened by a tenth (the band's width at the nearest outline
/// point differs from the pixel's own displacement by at most the angle times the distance
/// to it) and rounded up; a pixel that some frame moves out of view ([`IN_VIEW_PX`]) is
/// dropped too. The radii are taken from a few erosions ([`refine_radii`]), each
/// pixel from the first at least its own. One erosion by the part's largest displacement,
/// as before, cost the slower part near a pivot its edges: a 5-degree swing 600 px from the
/// pivot moves a pixel there by 52 px and one 100 px from it by 9.
pub fn refine(rough: &Image, poses: &[Option<(f64, [f64; 2])>], o: [f64; 2]) -> Image {
    let (w, h) = (rough.width, rough.height);
    let m: Vec<bool> = rough.data.iter().map(|&v| v > 0.0).collect();
    let mut need = vec![0.0f64; w * h];
    // a point of the part that some frame moves out of view (or within IN_VIEW_PX of the
    // border, where no ROI can sample it) cannot be measured there: not in the mask
    let mut in_view = m.clone();
    let (xmax, ymax) = ((w - 1) as f64 - IN_VIEW_PX, (h - 1) as f64 - IN_VIEW_PX);
    for (a, t) in poses.iter().flatten() {
        let (s, c) = a.sin_cos();
        for y in 0..h {
            for x in 0..w {
                let k = y * w + x;
                if !m[k] {
                    continue;
                }
                let [mx, my] = moved((s, c), *t, o, x, y);
                need[k] = need[k].max((mx - x as f64).hypot(my - y as f64));
                in_view[k] &=
                    (IN_VIEW_PX..=xmax).contains(&mx) && (IN_VIEW_PX..=ymax).contains(&my);
            }
        }
    }
    let largest = need.iter().copied().fold(0.0f64, f64::max);
    let radii = refine_radii((1.1 * largest).ceil() as usize);
    let erosions: Vec<Vec<bool>> = radii.iter().map(|&r| erode(&m, w, h, r)).collect();
    Image {
        width: w,
        height: h,
        data: (0..w * h)
            .map(|k| {
                let r = (1.1 * need[k]).ceil() as usize;
                let j = radii.partition_point(|&q| q < r);
                if in_view[k] && erosions[j][k] {
                    1.0
                } else {
                    0.0
                }
            })
            .collect(),
    }
}

/// How far inside the frame's border every frame must keep a point of the part for
/// [`refine`] to keep it, px (the fine stage's spline reads 2 px around a sample).
pub const IN_VIEW_PX: f64 = 3.0;

/// The erosion radii of [`refine`]: 0, 1, 2, ... up to 8, then steps of about a fifth, up to
/// at least `max` (the last one).
fn refine_radii(max: usize) -> Vec<usize> {
    let mut radii = vec![0usize];
    while *radii.last().unwrap() < max {
        let r = *radii.last().unwrap();
        radii.push((r + 1).max(r + r / 5).min(max.max(r + 1)));
    }
    radii
}

/// Mean over a `b x b` box (clipped at the border) by a summed-area table.
fn box_mean(v: &[f32], w: usize, h: usize, b: usize) -> Vec<f32> {
    let mut sat = vec![0.0f64; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0.0f64;
        for x in 0..w {
            row += v[y * w + x] as f64;
            sat[(y + 1) * (w + 1) + x + 1] = sat[y * (w + 1) + x + 1] + row;
        }
    }
    let r = b / 2;
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
            let s = sat[y1 * (w + 1) + x1] - sat[y0 * (w + 1) + x1] - sat[y1 * (w + 1) + x0]
                + sat[y0 * (w + 1) + x0];
            out[y * w + x] = (s / ((y1 - y0) * (x1 - x0)) as f64) as f32;
        }
    }
    out
}

/// Otsu's threshold over a 256-bin histogram of `v` (None when `v` is constant).
pub(crate) fn otsu(v: &[f32]) -> Option<f32> {
    let (lo, hi) = v
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) {
        return None;
    }
    const BINS: usize = 256;
    let scale = (BINS - 1) as f32 / (hi - lo);
    let mut hist = [0u64; BINS];
    for &x in v {
        hist[((x - lo) * scale) as usize] += 1;
    }
    let total = v.len() as f64;
    let sum_all: f64 = hist
        .iter()
        .enumerate()
        .map(|(i, &c)| i as f64 * c as f64)
        .sum();
    let (mut w0, mut sum0, mut best, mut best_i) = (0.0f64, 0.0f64, -1.0f64, 0usize);
    for (i, &c) in hist.iter().enumerate() {
        w0 += c as f64;
        sum0 += i as f64 * c as f64;
        let w1 = total - w0;
        if w0 == 0.0 || w1 == 0.0 {
            continue;
        }
        let (m0, m1) = (sum0 / w0, (sum_all - sum0) / w1);
        let between = w0 * w1 * (m0 - m1).powi(2);
        if between > best {
            best = between;
            best_i = i;
        }
    }
    Some(lo + (best_i as f32 + 0.5) / scale)
}

/// Erosion by a square of half-width `r` (the frame border does not erode): a pixel stays
/// set when every pixel of the square about it, clipped to the frame, is set. Separable,
/// rows then columns, each a difference of prefix counts (O(1) per pixel whatever `r`; the
/// column counts are built row by row, so both passes read memory in order).
pub(crate) fn erode(m: &[bool], w: usize, h: usize, r: usize) -> Vec<bool> {
    use rayon::prelude::*;
    assert_eq!(m.len(), w * h, "mask of {w}x{h}");
    if m.is_empty() {
        return Vec::new();
    }
    let window = |i: usize, len: usize| (i.saturating_sub(r), (i + r).min(len - 1));
    let mut rows = vec![false; w * h];
    rows.par_chunks_exact_mut(w)
        .zip(m.par_chunks_exact(w))
        .for_each_init(
            || vec![0u32; w + 1],
            |count, (out, src)| {
                for (i, &v) in src.iter().enumerate() {
                    count[i + 1] = count[i] + v as u32;
                }
                for (i, o) in out.iter_mut().enumerate() {
                    let (a, b) = window(i, w);
                    *o = count[b + 1] - count[a] == (b - a + 1) as u32;
                }
            },
        );
    // count[y * w + x]: the set pixels of column x in rows 0..y
    let mut count = vec![0u32; (h + 1) * w];
    for y in 0..h {
        let (done, next) = count.split_at_mut((y + 1) * w);
        let prev = &done[y * w..];
        for ((c, p), &v) in next[..w]
            .iter_mut()
            .zip(prev)
            .zip(&rows[y * w..(y + 1) * w])
        {
            *c = p + v as u32;
        }
    }
    let mut out = vec![false; w * h];
    out.par_chunks_exact_mut(w)
        .enumerate()
        .for_each(|(y, row)| {
            let (a, b) = window(y, h);
            let (top, bottom) = (&count[a * w..(a + 1) * w], &count[(b + 1) * w..(b + 2) * w]);
            for ((o, t), u) in row.iter_mut().zip(top).zip(bottom) {
                *o = u - t == (b - a + 1) as u32;
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn otsu_splits_two_populations() {
        let mut v = vec![1.0f32; 900];
        v.extend(vec![10.0f32; 100]);
        let t = otsu(&v).unwrap();
        assert!(t > 1.0 && t < 10.0, "{t}");
        assert_eq!(otsu(&[3.0; 10]), None);
    }

    #[test]
    fn erosion_shrinks_a_square_by_its_radius() {
        let (w, h) = (20, 20);
        let m: Vec<bool> = (0..w * h)
            .map(|k| (5..15).contains(&(k % w)) && (5..15).contains(&(k / w)))
            .collect();
        let e = erode(&m, w, h, 2);
        let count = e.iter().filter(|&&b| b).count();
        assert_eq!(count, 6 * 6);
        assert!(e[7 * w + 7] && !e[6 * w + 6]);
    }

    /// The prefix-count erosion against the definition, pixel by pixel, on random masks
    /// (dense and sparse, radii 0 to past the frame, a 1-pixel-wide frame too).
    #[test]
    fn erosion_matches_its_definition() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for (w, h) in [(23, 17), (1, 9), (9, 1), (40, 3)] {
            for density in [2u64, 10, 60] {
                let m: Vec<bool> = (0..w * h).map(|_| next() % 64 >= density).collect();
                for r in [0, 1, 2, 5, 30] {
                    let e = erode(&m, w, h, r);
                    for y in 0..h {
                        for x in 0..w {
                            let all = (y.saturating_sub(r)..=(y + r).min(h - 1)).all(|yy| {
                                (x.saturating_sub(r)..=(x + r).min(w - 1)).all(|xx| m[yy * w + xx])
                            });
                            assert_eq!(e[y * w + x], all, "{w}x{h} r {r} at ({x}, {y})");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn a_still_recording_has_no_moving_part() {
        let f: Vec<u16> = (0..64 * 48).map(|k| (k % 97) as u16 * 3).collect();
        let frames = [&f[..], &f[..], &f[..]];
        assert_eq!(
            moving_mask(&frames, 64, 48),
            Err(AutoMaskError::NothingMoves(3))
        );
        assert_eq!(
            moving_mask(&frames[..1], 64, 48),
            Err(AutoMaskError::TooFewFrames(1))
        );
    }

    /// A recording where nothing moves: the generator's sinusoid with a p-p of 0, so the
    /// frames differ by their noise alone, with the plate (720 DN) and the substrate (260)
    /// at their own brightness, shot noise 1.7x apart, pixel gain and dust. No motion.
    #[test]
    fn shot_noise_at_two_brightnesses_is_no_motion() {
        let mut still = synth::Scenario::sinusoid();
        if let synth::Scenario::Sinusoid { wave, .. } = &mut still {
            wave.pp_deg = 0.0;
        }
        let (rec, frames) = super::refine_tests::rendered(still, 16);
        let refs: Vec<&[u16]> = frames.iter().map(|f| &f[..]).collect();
        assert_eq!(
            moving_mask(&refs, rec.width(), rec.height()),
            Err(AutoMaskError::NothingMoves(16))
        );
    }

    /// The 320x240 long run at 0.3 um/px: the plate moves by at most 1.5 px in the first
    /// cycle, over smooth grain, so that the moving class has a tail of slow pixels; the
    /// still class's mean was within 3x of the moving one's and the run did not start.
    #[test]
    fn a_plate_moving_a_pixel_at_high_magnification_is_found() {
        let rec = synth::Recording::new(synth::SynthConfig {
            width: 320,
            height: 240,
            scenario: synth::Scenario::long_run(),
            seed: 218,
            scene: synth::SceneParams {
                um_per_px: 0.3,
                ..synth::SceneParams::default()
            },
            ..synth::SynthConfig::default()
        })
        .unwrap();
        let frames: Vec<Vec<u16>> = (0..16).map(|i| rec.render_frame(i)).collect();
        let refs: Vec<&[u16]> = frames.iter().map(|f| &f[..]).collect();
        let m = moving_mask(&refs, 320, 240).expect("the plate moves");
        let truth = rec.mask();
        let found = m.data.iter().filter(|&&v| v > 0.0).count();
        let inside = m
            .data
            .iter()
            .zip(&truth)
            .filter(|&(&v, &t)| v > 0.0 && t > 0)
            .count();
        // measured: 3025 px, all inside (the pipeline's refinement grows it to 17,168)
        println!("auto mask: {found} px, {inside} inside the true mask");
        assert!(found >= 2000, "{found} px");
        assert!(inside as f64 >= 0.97 * found as f64, "{inside} of {found}");
    }

    /// The generator's mask passes; the same mask inverted (255 = still) misses the
    /// motion; an all-moving mask (the whole frame) does not count as a miss.
    #[test]
    fn an_inverted_mask_misses_the_motion() {
        let (rec, frames) = super::refine_tests::rendered(synth::Scenario::sinusoid(), 16);
        let (w, h) = (rec.width(), rec.height());
        let refs: Vec<&[u16]> = frames.iter().map(|f| &f[..]).collect();
        let image = |on: &dyn Fn(u8) -> bool| Image {
            width: w,
            height: h,
            data: rec
                .mask()
                .iter()
                .map(|&v| if on(v) { 1.0 } else { 0.0 })
                .collect(),
        };
        assert_eq!(misses_the_motion(&image(&|v| v > 0), &refs, w, h), None);
        assert_eq!(misses_the_motion(&image(&|_| true), &refs, w, h), None);
        let miss = misses_the_motion(&image(&|v| v == 0), &refs, w, h).expect("inverted");
        println!("{miss:?}");
        assert!(
            miss.inside_moving < 0.05 && miss.moving_outside > 0.95,
            "{miss:?}"
        );
    }

    /// On the generator's sinusoid (first cycle), the found mask lies inside the moving
    /// plate and covers most of the generator's own mask.
    #[test]
    fn the_moving_plate_is_found_in_a_synthetic_sinusoid() {
        let (rec, frames) = super::refine_tests::rendered(synth::Scenario::sinusoid(), 16);
        let (w, h) = (rec.width(), rec.height());
        let refs: Vec<&[u16]> = frames.iter().map(|f| &f[..]).collect();
        let m = moving_mask(&refs, w, h).unwrap();
        let truth = rec.mask();
        let (mut both, mut found, mut truth_n) = (0usize, 0usize, 0usize);
        for (&mv, &tr) in m.data.iter().zip(&truth) {
            let (a, b) = (mv > 0.0, tr > 0);
            both += (a && b) as usize;
            found += a as usize;
            truth_n += b as usize;
        }
        let inside = both as f64 / found.max(1) as f64;
        let covered = both as f64 / truth_n as f64;
        println!(
            "auto mask: {found} px, {inside:.3} inside the true mask, covers {covered:.3} of it"
        );
        assert!(
            inside >= 0.97,
            "auto mask leaks out of the plate: {inside:.3}"
        );
        assert!(
            covered >= 0.6,
            "auto mask covers only {covered:.3} of the plate"
        );
    }
}

#[cfg(test)]
mod refine_tests {
    use super::*;
    use crate::roi::RoiLayout;

    /// The generator's recording of `scenario` (default settings) and its first `n` frames.
    pub(super) fn rendered(
        scenario: synth::Scenario,
        n: usize,
    ) -> (synth::Recording, Vec<Vec<u16>>) {
        let rec = synth::Recording::new(synth::SynthConfig {
            scenario,
            ..synth::SynthConfig::default()
        })
        .unwrap();
        let frames = (0..n).map(|i| rec.render_frame(i)).collect();
        (rec, frames)
    }

    /// Each frame's pose measured with 64-px ROIs on `mask` (as `process::refine_mask` does),
    /// and the reference point.
    fn poses_on(mask: &Image, refs: &[&[u16]]) -> (crate::process::Poses, [f64; 2]) {
        let layout = RoiLayout::from_mask(mask, 64, std::path::Path::new("m")).unwrap();
        crate::process::poses_on(refs, mask.width, mask.height, mask, layout).unwrap()
    }

    /// On the generator's sinusoid (pivot left of the frame) the first mask misses the
    /// plate's slower half, whose change falls below its threshold, and the frame-0 look
    /// (`extend_slow`) does not reach it (it moves by more than `DECISIVE_PX`); the motion
    /// test adds it back, and nothing off the moving part. The whole chain of
    /// `process::refine_mask`, with and without the motion test. Measured: 0.56 of the
    /// generator's mask covered without it, 0.95 with it (and the comb); off the moving part
    /// 0 and 173 px (0.16 % of the mask: one-pixel slivers along the plate's lower edge,
    /// beside the comb; the guard is 0.5 %).
    #[test]
    fn the_motion_test_finds_the_slower_half_of_the_plate() {
        let (rec, frames) = rendered(synth::Scenario::sinusoid(), 16);
        let (w, h) = (rec.width(), rec.height());
        let refs: Vec<&[u16]> = frames.iter().map(|f| &f[..]).collect();
        let rough = moving_mask(&refs, w, h).unwrap();
        let (poses, o) = poses_on(&rough, &refs);
        let chain = |m: &Image| refine(&extend_slow(m, refs[0], &poses, o), &poses, o);
        let without = chain(&rough);
        let with = chain(&extend_by_motion(&rough, &refs, &poses, o));
        let (plate, region) = (rec.mask(), rec.moving_region());
        let score = |m: &Image| {
            let (mut covered, mut off) = (0usize, 0usize);
            for ((&v, &p), &r) in m.data.iter().zip(&plate).zip(&region) {
                covered += (v > 0.0 && p > 0) as usize;
                off += (v > 0.0 && r == 0) as usize;
            }
            let n = plate.iter().filter(|&&p| p > 0).count();
            (covered as f64 / n as f64, off)
        };
        let ((c0, off0), (c1, off1)) = (score(&without), score(&with));
        println!(
            "covered without the motion test {c0:.3} ({off0} px off the part), with it {c1:.3} ({off1} off)"
        );
        assert!(
            c0 < 0.8,
            "{c0:.3} covered without the motion test: this shows nothing"
        );
        assert!(c1 >= 0.9, "with the motion test {c1:.3} of the plate");
        let found = with.data.iter().filter(|&&v| v > 0.0).count();
        assert!(
            off1 * 200 <= found,
            "{off1} of the mask's {found} px lie off the moving part"
        );
    }

    /// A calibration series sweeps the plate over a band outside its frame-0 outline; the
    /// refined mask drops that band and keeps the plate.
    #[test]
    fn refine_keeps_the_plate_of_frame_0_and_drops_the_swept_band() {
        let (rec, frames) = rendered(synth::Scenario::calibration(), 8);
        let (w, h) = (rec.width(), rec.height());
        let refs: Vec<&[u16]> = frames.iter().map(|f| &f[..]).collect();
        let rough = moving_mask(&refs, w, h).unwrap();
        let (poses, o) = poses_on(&rough, &refs);
        let refined = refine(&rough, &poses, o);
        let truth = rec.mask();
        let score = |m: &Image| {
            let (mut both, mut found) = (0usize, 0usize);
            for (&v, &t) in m.data.iter().zip(&truth) {
                both += (v > 0.0 && t > 0) as usize;
                found += (v > 0.0) as usize;
            }
            (found, both as f64 / found.max(1) as f64)
        };
        let (nr, ir) = score(&rough);
        let (nf, inf) = score(&refined);
        println!("poses {poses:?}");
        println!("rough: {nr} px, {ir:.3} inside; refined: {nf} px, {inf:.3} inside");
        assert!(inf >= 0.93, "refined mask leaks: {inf:.3}");
        assert!(
            nf * 10 >= nr * 6,
            "refined mask lost the plate: {nf} of {nr}"
        );
    }
}
