//! The latest frame for the page: box-averaged down to at most [`MAX_WIDTH`] x
//! [`MAX_HEIGHT`], stretched to 8 bits between its 0.5 % and 99.5 % quantiles (the
//! synthetic and real frames use a fraction of their bit depth, and a dust speck or a
//! saturated pixel must not set the contrast), and encoded as PNG on request.

use shared::wire::FrameHeader;

/// Largest width of the downsampled frame, pixels.
pub const MAX_WIDTH: usize = 800;
/// Largest height of the downsampled frame, pixels.
pub const MAX_HEIGHT: usize = 600;
/// Bins of the histogram the contrast stretch is taken from.
const HIST_BINS: usize = 1024;

/// An 8-bit gray copy of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame8 {
    pub sequence: u64,
    /// Size of the original frame.
    pub full_width: u32,
    pub full_height: u32,
    /// Original pixels per pixel of this copy, along each axis.
    pub scale: u32,
    pub width: u32,
    pub height: u32,
    /// Row-major, `width * height`.
    pub pixels: Vec<u8>,
}

/// Why a frame could not be copied (the loop skips it and logs once).
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum FrameError {
    #[error("frame {sequence}: empty ({width}x{height})")]
    Empty {
        sequence: u64,
        width: u32,
        height: u32,
    },
    #[error("frame {sequence}: {len} pixels in the payload, its header says {stride}x{height}")]
    Short {
        sequence: u64,
        len: usize,
        stride: u32,
        height: u32,
    },
}

/// Box-averages the pixels of `h` by the smallest integer factor that fits the frame in
/// [`MAX_WIDTH`] x [`MAX_HEIGHT`] and stretches it to 8 bits.
pub fn downsample(h: &FrameHeader, px: &[u16]) -> Result<Frame8, FrameError> {
    let (w, hh, stride) = (h.width as usize, h.height as usize, h.stride as usize);
    if w == 0 || hh == 0 {
        return Err(FrameError::Empty {
            sequence: h.sequence,
            width: h.width,
            height: h.height,
        });
    }
    if stride < w || px.len() < stride * hh {
        return Err(FrameError::Short {
            sequence: h.sequence,
            len: px.len(),
            stride: h.stride,
            height: h.height,
        });
    }
    let f = w.div_ceil(MAX_WIDTH).max(hh.div_ceil(MAX_HEIGHT)).max(1);
    let (ow, oh) = (w / f, hh / f);
    let (ow, oh) = (ow.max(1), oh.max(1));
    let mut avg = vec![0u32; ow * oh];
    for (oy, row) in avg.chunks_mut(ow).enumerate() {
        for y in oy * f..((oy + 1) * f).min(hh) {
            let line = &px[y * stride..y * stride + w];
            for (ox, v) in row.iter_mut().enumerate() {
                let x0 = ox * f;
                *v += line[x0..(x0 + f).min(w)]
                    .iter()
                    .map(|&p| u32::from(p))
                    .sum::<u32>();
            }
        }
    }
    // every output pixel averages f x f pixels (the ragged right and bottom edge beyond
    // ow * f, oh * f is left out), so the sums share one divisor
    let n = (f * f) as u32;
    let vals: Vec<u32> = avg.iter().map(|&s| s / n).collect();
    let (lo, hi) = stretch_range(&vals, h.bit_depth);
    let span = (hi - lo).max(1) as f64;
    let pixels = vals
        .iter()
        .map(|&v| ((v.clamp(lo, hi) - lo) as f64 * 255.0 / span).round() as u8)
        .collect();
    Ok(Frame8 {
        sequence: h.sequence,
        full_width: h.width,
        full_height: h.height,
        scale: f as u32,
        width: ow as u32,
        height: oh as u32,
        pixels,
    })
}

/// The 0.5 % and 99.5 % quantiles of `vals` (values below `2^bit_depth`), from a histogram.
fn stretch_range(vals: &[u32], bit_depth: u32) -> (u32, u32) {
    let top = 1u64 << bit_depth.clamp(1, 16);
    let bin = |v: u32| ((u64::from(v) * HIST_BINS as u64 / top) as usize).min(HIST_BINS - 1);
    let mut hist = vec![0usize; HIST_BINS];
    for &v in vals {
        hist[bin(v)] += 1;
    }
    let cut = vals.len() / 200;
    let edge = |b: usize| (b as u64 * top / HIST_BINS as u64) as u32;
    let (mut acc, mut lo) = (0, 0);
    for (b, &c) in hist.iter().enumerate() {
        acc += c;
        if acc > cut {
            lo = b;
            break;
        }
    }
    let (mut acc, mut hi) = (0, HIST_BINS - 1);
    for (b, &c) in hist.iter().enumerate().rev() {
        acc += c;
        if acc > cut {
            hi = b;
            break;
        }
    }
    (edge(lo), edge(hi + 1).saturating_sub(1).max(edge(lo)))
}

impl Frame8 {
    /// The PNG file of this frame (8-bit gray).
    pub fn png(&self) -> Result<Vec<u8>, image::ImageError> {
        use image::ImageEncoder;
        let mut out = Vec::new();
        image::codecs::png::PngEncoder::new(&mut out).write_image(
            &self.pixels,
            self.width,
            self.height,
            image::ExtendedColorType::L8,
        )?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(w: u32, h: u32, stride: u32, bits: u32) -> FrameHeader {
        FrameHeader {
            width: w,
            height: h,
            stride,
            bit_depth: bits,
            sequence: 7,
            ..Default::default()
        }
    }

    #[test]
    fn small_frame_keeps_its_size_and_spans_0_to_255() {
        // a horizontal ramp of 10-bit values: the stretch maps its ends to 0 and 255
        let (w, h) = (64u32, 8u32);
        let px: Vec<u16> = (0..h)
            .flat_map(|_| (0..w).map(|x| 100 + 10 * x as u16))
            .collect();
        let f = downsample(&header(w, h, w, 10), &px).unwrap();
        assert_eq!((f.width, f.height, f.scale), (64, 8, 1));
        assert_eq!(f.pixels[0], 0);
        assert_eq!(f.pixels[63], 255);
        // monotone along the ramp
        assert!(f.pixels[..64].windows(2).all(|p| p[0] <= p[1]));
    }

    #[test]
    fn large_frame_is_box_averaged_by_an_integer_factor() {
        // 1600 x 900 with stride 1610: factor 2 (1600/800), 800 x 450
        let (w, h, stride) = (1600u32, 900u32, 1610u32);
        let mut px = vec![0u16; (stride * h) as usize];
        for y in 0..h as usize {
            for x in 0..w as usize {
                // a 2x2 checkerboard averages to exactly 500
                px[y * stride as usize + x] = if (x + y) % 2 == 0 { 0 } else { 1000 };
            }
            // the padding beyond the width must not leak in
            for x in w as usize..stride as usize {
                px[y * stride as usize + x] = u16::MAX;
            }
        }
        let f = downsample(&header(w, h, stride, 16), &px).unwrap();
        assert_eq!((f.width, f.height, f.scale), (800, 450, 2));
        assert_eq!((f.full_width, f.full_height, f.sequence), (1600, 900, 7));
        // a flat image: every pixel equal
        assert!(f.pixels.iter().all(|&p| p == f.pixels[0]), "not flat");
    }

    #[test]
    fn a_hot_pixel_does_not_set_the_contrast() {
        let (w, h) = (100u32, 100u32);
        let mut px: Vec<u16> = (0..w * h).map(|i| 200 + (i % 100) as u16).collect();
        px[5] = 1023;
        let f = downsample(&header(w, h, w, 10), &px).unwrap();
        // the ramp, not the hot pixel, spans the output
        let mid = f.pixels[50] as i32;
        assert!((100..=155).contains(&mid), "middle of the ramp at {mid}");
        assert_eq!(f.pixels[5], 255);
    }

    #[test]
    fn short_or_empty_payload_is_an_error() {
        let e = downsample(&header(10, 10, 10, 8), &[0u16; 50]).unwrap_err();
        assert!(matches!(e, FrameError::Short { len: 50, .. }), "{e}");
        let e = downsample(&header(0, 10, 0, 8), &[]).unwrap_err();
        assert!(matches!(e, FrameError::Empty { .. }), "{e}");
    }

    #[test]
    fn png_round_trips() {
        let px: Vec<u16> = (0..48u16).map(|v| v * 4).collect();
        let f = downsample(&header(8, 6, 8, 8), &px).unwrap();
        let png = f.png().unwrap();
        let back = image::load_from_memory(&png).unwrap().to_luma8();
        assert_eq!(back.dimensions(), (8, 6));
        assert_eq!(back.as_raw(), &f.pixels);
    }
}
