//! Gray images as `f32` planes, and loading of the auxiliary images (mask, background).

use shared::grey::{Samples, tiff_layout as layout_of, to_grey};
use std::path::{Path, PathBuf};

/// A gray image, row-major, `width * height` samples, pixel (row r, col c) at x = c, y = r.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("cannot read image {path}: {reason}")]
    Read { path: PathBuf, reason: String },
    #[error("image {path} is {got_w}x{got_h}, expected {want_w}x{want_h} (the frame size)")]
    Size {
        path: PathBuf,
        got_w: usize,
        got_h: usize,
        want_w: usize,
        want_h: usize,
    },
}

impl Image {
    pub fn zeros(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0.0; width * height],
        }
    }

    /// Copies `width x height` pixels out of a `[u16]` buffer with `stride` pixels per row.
    pub fn from_u16(width: usize, height: usize, stride: usize, px: &[u16]) -> Self {
        let mut img = Self::zeros(width, height);
        img.copy_from_u16(stride, px);
        img
    }

    /// Overwrites this image with a `[u16]` buffer of the same size (no allocation).
    pub fn copy_from_u16(&mut self, stride: usize, px: &[u16]) {
        for (r, row) in self.data.chunks_exact_mut(self.width).enumerate() {
            let src = &px[r * stride..r * stride + self.width];
            for (d, &s) in row.iter_mut().zip(src) {
                *d = s as f32;
            }
        }
    }

    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// Reads a gray 8- or 16-bit PNG or TIFF (colour images are converted to luma). A
    /// multi-page TIFF (e.g. a stack of mirror exposures saved by ImageJ/Fiji) is averaged
    /// over its pages, which is how a background's own shot noise is made negligible.
    pub fn load(path: &Path) -> Result<Self, ImageError> {
        Self::load_counted(path).map(|(img, _)| img)
    }

    /// [`Image::load`], also returning how many exposures were averaged (TIFF pages; 1 for
    /// a single image).
    pub fn load_counted(path: &Path) -> Result<(Self, usize), ImageError> {
        let is_tiff = path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| e.eq_ignore_ascii_case("tif") || e.eq_ignore_ascii_case("tiff"));
        if is_tiff {
            return Self::load_tiff_mean(path);
        }
        Ok((Self::load_first_page(path)?, 1))
    }

    /// The mean of every page of a gray TIFF (all pages must have the first page's size).
    fn load_tiff_mean(path: &Path) -> Result<(Self, usize), ImageError> {
        use tiff::decoder::{Decoder, DecodingResult};
        let err = |reason: String| ImageError::Read {
            path: path.to_path_buf(),
            reason,
        };
        let file = std::fs::File::open(path).map_err(|e| err(e.to_string()))?;
        let file_len = file.metadata().map_err(|e| err(e.to_string()))?.len();
        let mut dec =
            Decoder::new(std::io::BufReader::new(file)).map_err(|e| err(e.to_string()))?;
        let (w, h) = dec.dimensions().map_err(|e| err(e.to_string()))?;
        let (w, h) = (w as usize, h as usize);
        let mut sum = vec![0.0f64; w * h];
        let mut pages = 0usize;
        let mut grey = Vec::new();
        if let Some(raw) = shared::imagej::layout(&mut dec) {
            // one directory, then every page's raw pixels (an ImageJ stack of more than 4 GiB)
            let held = raw.pages_held(file_len);
            let mut file = std::fs::File::open(path).map_err(|e| err(e.to_string()))?;
            let (mut px, mut scratch) = (Vec::new(), Vec::new());
            let scale = if raw.bytes_per_pixel == 1 { 257.0 } else { 1.0 };
            for page in 0..raw.images {
                if page >= held {
                    return Err(err(format!(
                        "page {page}: the ImageJ stack claims {} images, the file ({file_len} \
                         bytes) holds {held} of them",
                        raw.images
                    )));
                }
                raw.read_page(&mut file, page, &mut px, &mut scratch)
                    .map_err(|e| err(format!("page {page}: {e}")))?;
                for (s, &v) in sum.iter_mut().zip(&px) {
                    *s += f64::from(v) * scale;
                }
            }
            return Ok((
                Self::averaged(w, h, &sum, raw.images as usize),
                raw.images as usize,
            ));
        }
        loop {
            let dims = dec.dimensions().map_err(|e| err(e.to_string()))?;
            if (dims.0 as usize, dims.1 as usize) != (w, h) {
                return Err(err(format!(
                    "page {pages} is {}x{}, page 0 is {w}x{h}",
                    dims.0, dims.1
                )));
            }
            let (channels, _) =
                layout_of(&mut dec).map_err(|e| err(format!("page {pages}: {e}")))?;
            let page = dec
                .read_image()
                .map_err(|e| err(format!("page {pages}: {e}")))?;
            let add = |v: &mut [f64], vals: &mut dyn Iterator<Item = f64>| {
                let mut n = 0;
                for (s, x) in v.iter_mut().zip(vals) {
                    *s += x;
                    n += 1;
                }
                n
            };
            let n = match (&page, channels) {
                (DecodingResult::U8(d), 1) => {
                    add(&mut sum, &mut d.iter().map(|&x| x as f64 * 257.0))
                }
                (DecodingResult::U16(d), 1) => add(&mut sum, &mut d.iter().map(|&x| x as f64)),
                // colour, alpha, floating point: grey as the producer reads frames
                _ => {
                    Samples::of_tiff(&page)
                        .and_then(|s| to_grey(s, channels as usize, &mut grey))
                        .map_err(|e| err(format!("page {pages}: {e}")))?;
                    let scale = if matches!(page, DecodingResult::U8(_)) {
                        257.0
                    } else {
                        1.0
                    };
                    add(&mut sum, &mut grey.iter().map(|&x| x as f64 * scale))
                }
            };
            if n != w * h {
                return Err(err(format!(
                    "page {pages}: not a single-channel gray image"
                )));
            }
            pages += 1;
            if !dec.more_images() {
                break;
            }
            dec.next_image()
                .map_err(|e| err(format!("page {pages}: {e}")))?;
        }
        Ok((Self::averaged(w, h, &sum, pages), pages))
    }

    /// The image of `sum / pages`.
    fn averaged(width: usize, height: usize, sum: &[f64], pages: usize) -> Self {
        Self {
            width,
            height,
            data: sum.iter().map(|&v| (v / pages as f64) as f32).collect(),
        }
    }

    fn load_first_page(path: &Path) -> Result<Self, ImageError> {
        let img = image::open(path).map_err(|e| ImageError::Read {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        let g = img.into_luma16();
        let (w, h) = (g.width() as usize, g.height() as usize);
        let scale = 1.0f32; // values as stored (an 8-bit file is scaled by `image` to 16 bit)
        Ok(Self {
            width: w,
            height: h,
            data: g.into_raw().into_iter().map(|v| v as f32 * scale).collect(),
        })
    }

    /// [`Image::load`] and a check that the size is `width x height`.
    pub fn load_sized(path: &Path, width: usize, height: usize) -> Result<Self, ImageError> {
        Self::load_sized_counted(path, width, height).map(|(img, _)| img)
    }

    /// [`Image::load_counted`] and a check that the size is `width x height`.
    pub fn load_sized_counted(
        path: &Path,
        width: usize,
        height: usize,
    ) -> Result<(Self, usize), ImageError> {
        let (img, n) = Self::load_counted(path)?;
        if img.width != width || img.height != height {
            return Err(ImageError::Size {
                path: path.to_path_buf(),
                got_w: img.width,
                got_h: img.height,
                want_w: width,
                want_h: height,
            });
        }
        Ok((img, n))
    }

    pub fn mean(&self) -> f64 {
        self.data.iter().map(|&v| v as f64).sum::<f64>() / self.data.len().max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tiff_stack_loads_as_the_mean_of_its_pages() {
        use tiff::encoder::{TiffEncoder, colortype};
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bg.tif");
        {
            let f = std::fs::File::create(&path).unwrap();
            let mut enc = TiffEncoder::new(f).unwrap();
            for k in 0..4u16 {
                let px: Vec<u16> = (0..12u16).map(|i| 100 * i + k).collect();
                enc.write_image::<colortype::Gray16>(4, 3, &px).unwrap();
            }
        }
        let img = Image::load(&path).unwrap();
        assert_eq!((img.width, img.height), (4, 3));
        for i in 0..12 {
            assert!((img.data[i] - (100.0 * i as f32 + 1.5)).abs() < 1e-4);
        }
        std::fs::write(&path, b"not a tiff").unwrap();
        let e = Image::load(&path).unwrap_err().to_string();
        assert!(e.contains("bg.tif"), "{e}");
    }

    /// A mirror stack saved as 32-bit floating point (ImageJ's "32-bit") or as RGB loads as
    /// the frames do (`shared::grey`): floats as counts, grey RGB exactly.
    #[test]
    fn floating_point_and_rgb_mirror_stacks_load_as_grey() {
        use tiff::encoder::{TiffEncoder, colortype};
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bg.tif");
        {
            let mut enc = TiffEncoder::new(std::fs::File::create(&path).unwrap()).unwrap();
            for k in 0..2 {
                let px: Vec<f32> = (0..12).map(|i| 100.0 * i as f32 + k as f32).collect();
                enc.write_image::<colortype::Gray32Float>(4, 3, &px)
                    .unwrap();
            }
            let px: Vec<u16> = (0..36).map(|i| 100 * (i / 3) + 2).collect();
            enc.write_image::<colortype::RGB16>(4, 3, &px).unwrap();
        }
        let (img, n) = Image::load_counted(&path).unwrap();
        assert_eq!((img.width, img.height, n), (4, 3, 3));
        for i in 0..12 {
            assert!((img.data[i] - (100.0 * i as f32 + 1.0)).abs() < 1e-4, "{i}");
        }
    }

    /// ImageJ's layout for stacks of more than 4 GiB (one directory, then the raw pages):
    /// every page enters the mean, in either byte order, and a cut stack is an error that
    /// names the page the file does not hold.
    #[test]
    fn an_imagej_stack_of_raw_pages_loads_as_the_mean_of_its_pages() {
        let dir = tempfile::tempdir().unwrap();
        let pages: Vec<Vec<u16>> = (0..4u16)
            .map(|k| (0..12u16).map(|i| 100 * i + 2 * k).collect())
            .collect();
        for big in [false, true] {
            let path = dir.path().join("mirror.tif");
            std::fs::write(&path, shared::imagej::encode(4, 3, &pages, big)).unwrap();
            let (img, n) = Image::load_counted(&path).unwrap();
            assert_eq!((img.width, img.height, n), (4, 3, 4), "big-endian {big}");
            for i in 0..12 {
                assert!((img.data[i] - (100.0 * i as f32 + 3.0)).abs() < 1e-4);
            }
        }
        let path = dir.path().join("cut.tif");
        let mut bytes = shared::imagej::encode(4, 3, &pages, true);
        bytes.truncate(bytes.len() - 30); // inside page 2 (24 bytes a page)
        std::fs::write(&path, &bytes).unwrap();
        let e = Image::load(&path).unwrap_err().to_string();
        assert!(
            e.contains("cut.tif") && e.contains("page 2") && e.contains("claims 4 images"),
            "{e}"
        );
    }
}
