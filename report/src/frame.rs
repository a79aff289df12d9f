//! Frame 0 as an inline image, and the ROI layout when the run left no `rois.csv`.
//!
//! Frame 0 is read with the producer's own replay sources (`producer::files`), so the
//! report shows exactly the frame the run took as its reference. It is contrast-stretched to
//! 8 bits (0.5 and 99.5 percentiles: a 10-bit camera in a 16-bit container would otherwise
//! show nearly black), box-downscaled to at most [`MAX_WIDTH`] pixels, encoded as PNG and
//! embedded as a `data:` URI, so the page needs no file beside it.
//!
//! Without `rois.csv` the layout is computed again with the estimator library from the
//! settings in `summary.json` (`--rois`, or tiles of `--roi-size` over `--mask`, or over
//! `mask_auto.png` in the results folder, or over the whole frame), and sigma_f from
//! `--background`, exactly as the estimator does it.

use crate::input::{RoiInfo, Summary};
use estimator::image::Image;
use producer::files::open_replay;
use shared::Config;
use std::path::Path;

/// Widest embedded frame, pixels (wider frames are box-downscaled by a whole factor).
pub const MAX_WIDTH: usize = 1200;

/// Frame 0 of the replay: its size and, for display, an 8-bit PNG.
#[derive(Debug, Clone)]
pub struct Frame0 {
    pub width: usize,
    pub height: usize,
    /// Base64 of the PNG (downscaled by `scale`).
    pub png_base64: String,
    pub scale: usize,
    /// Where it was read from ("rec/frames/frame_00000.png").
    pub origin: String,
}

/// Reads frame 0 of the recording `replay` (why not, as text, on failure).
pub fn frame0(replay: &Path) -> Result<Frame0, String> {
    let mut src = open_replay(replay).map_err(|e| e.to_string())?;
    let f = src
        .next_frame()
        .map_err(|e| e.to_string())?
        .ok_or_else(|| format!("{} holds no frame", replay.display()))?;
    let (w, h) = (f.width as usize, f.height as usize);
    let scale = w.div_ceil(MAX_WIDTH).max(1);
    let png = to_png(&f.pixels, w, h, scale)?;
    Ok(Frame0 {
        width: w,
        height: h,
        png_base64: base64(&png),
        scale,
        origin: f.name,
    })
}

/// The values at the `lo` and `hi` quantiles of `px` (by a full 16-bit histogram).
pub fn stretch_limits(px: &[u16], lo: f64, hi: f64) -> (u16, u16) {
    if px.is_empty() {
        return (0, 1);
    }
    let mut hist = vec![0u64; 65536];
    for &v in px {
        hist[v as usize] += 1;
    }
    let n = px.len() as f64;
    let at = |q: f64| {
        let target = (q * n).floor() as u64;
        let mut acc = 0u64;
        for (v, &c) in hist.iter().enumerate() {
            acc += c;
            if acc > target {
                return v as u16;
            }
        }
        u16::MAX
    };
    let (a, b) = (at(lo), at(hi));
    if b > a {
        (a, b)
    } else {
        (a, a.saturating_add(1))
    }
}

/// 8-bit gray PNG of `px` (w x h, row-major), stretched and box-downscaled by `scale`.
pub fn to_png(px: &[u16], w: usize, h: usize, scale: usize) -> Result<Vec<u8>, String> {
    if px.len() < w * h || w == 0 || h == 0 {
        return Err(format!("frame of {w}x{h} holds {} pixels", px.len()));
    }
    let (lo, hi) = stretch_limits(&px[..w * h], 0.005, 0.995);
    let (sw, sh) = (w / scale, h / scale);
    let mut out = vec![0u8; sw * sh];
    let range = (hi - lo) as f64;
    for y in 0..sh {
        for x in 0..sw {
            let mut s = 0.0;
            for yy in 0..scale {
                let row = &px[(y * scale + yy) * w + x * scale..][..scale];
                s += row.iter().map(|&v| v as f64).sum::<f64>();
            }
            let v = (s / (scale * scale) as f64 - lo as f64) / range;
            out[y * sw + x] = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    }
    let img = image::GrayImage::from_raw(sw as u32, sh as u32, out)
        .ok_or_else(|| "frame buffer size mismatch".to_string())?;
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png)
        .map_err(|e| format!("cannot encode frame 0 as PNG: {e}"))?;
    Ok(buf.into_inner())
}

/// Standard base64 (RFC 4648, with padding).
pub fn base64(bytes: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for ch in bytes.chunks(3) {
        let b = [ch[0], *ch.get(1).unwrap_or(&0), *ch.get(2).unwrap_or(&0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for k in 0..4 {
            if k <= ch.len() {
                s.push(A[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

/// The ROI layout recomputed from the settings (no `rois.csv`), for a `width x height`
/// frame; sigma_f from the background when one was given. Returns the ROIs and a line saying
/// where the layout came from.
pub fn layout_from_settings(
    out: &Path,
    summary: &Summary,
    width: usize,
    height: usize,
) -> Result<(Vec<RoiInfo>, String), String> {
    let mut cfg = Config {
        rois: summary.setting_path("rois"),
        mask: summary.setting_path("mask"),
        roi_size: summary
            .setting_u32("roi-size")
            .unwrap_or(Config::default().roi_size),
        ..Config::default()
    };
    let auto = out.join("mask_auto.png");
    if cfg.rois.is_none() && cfg.mask.is_none() && auto.exists() {
        cfg.mask = Some(auto);
    }
    let mask = match &cfg.mask {
        Some(p) => Some(Image::load_sized(p, width, height).map_err(|e| format!("mask: {e}"))?),
        None => None,
    };
    let layout = estimator::process::layout_for(&cfg, width, height, mask.as_ref())
        .map_err(|e| format!("{e:#}"))?;
    let from = match (&cfg.rois, &cfg.mask) {
        (Some(p), _) => format!("the ROI list {}", p.display()),
        (None, Some(p)) => format!("{}-px tiles over the mask {}", cfg.roi_size, p.display()),
        (None, None) => format!("{}-px tiles over the whole frame", cfg.roi_size),
    };
    let sigma_f: Vec<Option<f64>> = match summary.setting_path("background") {
        Some(p) => {
            let (bg, _) = Image::load_sized_counted(&p, width, height)
                .map_err(|e| format!("background: {e}"))?;
            estimator::fpn::roi_variances(&bg, &layout, 1e-8)
                .into_iter()
                .map(|v| Some(v.sqrt()))
                .collect()
        }
        None => vec![None; layout.rois.len()],
    };
    let rois = layout
        .rois
        .iter()
        .zip(sigma_f)
        .enumerate()
        .map(|(i, (r, s))| RoiInfo {
            index: i,
            x: r.x,
            y: r.y,
            w: r.w,
            h: r.h,
            sigma_f: s,
            residual_px: None,
            d_px: None,
            used: None,
        })
        .collect();
    Ok((rois, from))
}

/// The size of the first image of `path` (mask or background), for a run without frames.
pub fn image_size(path: &Path) -> Option<(usize, usize)> {
    Image::load(path).ok().map(|i| (i.width, i.height))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_rfc4648_vectors() {
        for (i, o) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(i.as_bytes()), o, "{i:?}");
        }
        assert_eq!(base64(&[0xff, 0xfe, 0xfd]), "//79");
    }

    #[test]
    fn stretch_ignores_the_extreme_half_percent() {
        // 1000 pixels 100..=1099, plus 2 hot pixels
        let mut px: Vec<u16> = (100..1100).collect();
        px.extend([65535, 65535]);
        let (lo, hi) = stretch_limits(&px, 0.005, 0.995);
        assert!((100..=110).contains(&lo), "{lo}");
        assert!((1085..=1099).contains(&hi), "{hi}");
        assert_eq!(stretch_limits(&[7; 10], 0.005, 0.995), (7, 8));
    }

    #[test]
    fn png_round_trips_and_downscales() {
        let (w, h) = (40, 20);
        let px: Vec<u16> = (0..w * h).map(|i| (i % w) as u16 * 10).collect();
        let png = to_png(&px, w, h, 2).unwrap();
        let img = image::load_from_memory(&png).unwrap().into_luma8();
        assert_eq!((img.width(), img.height()), (20, 10));
        // brightness increases to the right
        assert!(img.get_pixel(0, 5)[0] < img.get_pixel(19, 5)[0]);
        assert!(to_png(&px[..10], w, h, 1).is_err());
    }
}
