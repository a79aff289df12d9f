//! Gray images as `f32` planes, and loading of the auxiliary images (mask, background).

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

    /// Reads the first page of a gray 8- or 16-bit PNG or TIFF (colour images are
    /// converted to luma).
    pub fn load(path: &Path) -> Result<Self, ImageError> {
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
        let img = Self::load(path)?;
        if img.width != width || img.height != height {
            return Err(ImageError::Size {
                path: path.to_path_buf(),
                got_w: img.width,
                got_h: img.height,
                want_w: width,
                want_h: height,
            });
        }
        Ok(img)
    }

    pub fn mean(&self) -> f64 {
        self.data.iter().map(|&v| v as f64).sum::<f64>() / self.data.len().max(1) as f64
    }
}
