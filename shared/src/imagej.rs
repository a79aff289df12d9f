//! ImageJ's TIFF stacks of more than 4 GiB, read by the producer (frames) and the estimator
//! (a mirror stack given as `--background`).
//!
//! A 32-bit TIFF cannot point past 4 GiB, so ImageJ writes such a stack as one directory
//! (with the first image), whose `ImageDescription` starts with `ImageJ=` and says
//! `images=N`, followed by the N images' uncompressed pixels one after the other, in the
//! file's byte order (ImageJ's own reader opens them so; `tifffile` writes the same with
//! `imagej=True, truncate=True`). A TIFF reader that follows directories sees one image.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use tiff::decoder::Decoder;

/// The layout of such a stack (see the module's description).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageJRaw {
    /// Images the description claims.
    pub images: u64,
    /// Byte offset of the first image's pixels.
    pub first: u64,
    pub width: u32,
    pub height: u32,
    /// 1 or 2 bytes per pixel.
    pub bytes_per_pixel: u32,
    /// Whether the pixels are big-endian ("MM" files; ImageJ's default byte order).
    pub big_endian: bool,
}

impl ImageJRaw {
    /// Bytes of one image.
    pub fn image_bytes(&self) -> u64 {
        u64::from(self.width) * u64::from(self.height) * u64::from(self.bytes_per_pixel)
    }

    /// Pages the file holds in full.
    pub fn pages_held(&self, file_len: u64) -> u64 {
        (file_len.saturating_sub(self.first) / self.image_bytes()).min(self.images)
    }

    /// Reads page `page` into `out` (its values as stored: 0-255 for 8-bit pages), through
    /// `scratch` for 8-bit pages. The caller checks that the file holds the page
    /// ([`ImageJRaw::pages_held`]) and that the size is sane.
    pub fn read_page(
        &self,
        file: &mut File,
        page: u64,
        out: &mut Vec<u16>,
        scratch: &mut Vec<u8>,
    ) -> std::io::Result<()> {
        let n = (u64::from(self.width) * u64::from(self.height)) as usize;
        file.seek(SeekFrom::Start(self.first + page * self.image_bytes()))?;
        if self.bytes_per_pixel == 2 {
            out.resize(n, 0);
            file.read_exact(bytemuck::cast_slice_mut(&mut out[..]))?;
            if self.big_endian != cfg!(target_endian = "big") {
                for v in out.iter_mut() {
                    *v = v.swap_bytes();
                }
            }
        } else {
            scratch.resize(n, 0);
            file.read_exact(&mut scratch[..])?;
            out.clear();
            out.extend(scratch.iter().map(|&b| u16::from(b)));
        }
        Ok(())
    }
}

/// `images=N` of an ImageJ description, when it is one.
fn images(description: &str) -> Option<u64> {
    if !description.starts_with("ImageJ=") {
        return None;
    }
    description
        .lines()
        .find_map(|l| l.strip_prefix("images="))
        .and_then(|n| n.trim().parse().ok())
}

/// The [`ImageJRaw`] layout of the decoder's file, positioned on its first (and only)
/// directory; None for every other TIFF (several directories, no ImageJ description, one
/// image, compressed, or strips that are not one run of bytes).
pub fn layout<R: Read + Seek>(dec: &mut Decoder<R>) -> Option<ImageJRaw> {
    if dec.more_images() {
        return None;
    }
    let description = dec
        .get_tag_ascii_string(tiff::tags::Tag::ImageDescription)
        .ok()?;
    let images = images(&description).filter(|&n| n > 1)?;
    let compression = dec
        .find_tag_unsigned::<u16>(tiff::tags::Tag::Compression)
        .ok()?
        .unwrap_or(1);
    let bytes_per_pixel = match dec.colortype().ok()? {
        tiff::ColorType::Gray(8) => 1,
        tiff::ColorType::Gray(16) => 2,
        _ => return None,
    };
    let (width, height) = dec.dimensions().ok()?;
    let offsets = dec.get_tag_u64_vec(tiff::tags::Tag::StripOffsets).ok()?;
    let counts = dec.get_tag_u64_vec(tiff::tags::Tag::StripByteCounts).ok()?;
    let raw = ImageJRaw {
        images,
        first: *offsets.first()?,
        width,
        height,
        bytes_per_pixel,
        big_endian: dec.byte_order() == tiff::tags::ByteOrder::BigEndian,
    };
    // one run of bytes: each strip starts where the one before ended, and they hold one image
    let contiguous = offsets.len() == counts.len()
        && offsets
            .windows(2)
            .zip(&counts)
            .all(|(o, c)| o[1] == o[0] + c);
    (compression == 1 && contiguous && counts.iter().sum::<u64>() == raw.image_bytes())
        .then_some(raw)
}

/// The bytes of a 16-bit stack of `pages` (each `w * h` pixels) in this layout, big-endian
/// (as ImageJ writes by default) or little-endian: for tests, without writing 4 GiB.
pub fn encode(w: u32, h: u32, pages: &[Vec<u16>], big: bool) -> Vec<u8> {
    let u16b = |v: u16| {
        if big {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    let u32b = |v: u32| {
        if big {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    let desc = format!(
        "ImageJ=1.54f\nimages={n}\nslices={n}\nunit=micron\nloop=false\n\0",
        n = pages.len()
    );
    let entries = 10u32;
    let desc_at = 8 + 2 + 12 * entries + 4;
    let data_at = (desc_at + desc.len() as u32 + 1) & !1;
    let mut b = Vec::new();
    b.extend_from_slice(if big { b"MM\0*" } else { b"II*\0" });
    b.extend_from_slice(&u32b(8));
    b.extend_from_slice(&u16b(entries as u16));
    // (tag, type: 3 SHORT / 4 LONG / 2 ASCII, count, value or offset)
    let tags: [(u16, u16, u32, u32); 10] = [
        (256, 4, 1, w),
        (257, 4, 1, h),
        (258, 3, 1, 16),
        (259, 3, 1, 1),
        (262, 3, 1, 1),
        (270, 2, desc.len() as u32, desc_at),
        (273, 4, 1, data_at),
        (277, 3, 1, 1),
        (278, 4, 1, h),
        (279, 4, 1, w * h * 2),
    ];
    for (tag, ty, count, value) in tags {
        b.extend_from_slice(&u16b(tag));
        b.extend_from_slice(&u16b(ty));
        b.extend_from_slice(&u32b(count));
        if ty == 3 {
            // a SHORT sits in the first two bytes of the value field
            b.extend_from_slice(&u16b(value as u16));
            b.extend_from_slice(&[0, 0]);
        } else {
            b.extend_from_slice(&u32b(value));
        }
    }
    b.extend_from_slice(&u32b(0));
    b.extend_from_slice(desc.as_bytes());
    b.resize(data_at as usize, 0);
    for page in pages {
        for &v in page {
            b.extend_from_slice(&u16b(v));
        }
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_description_names_the_images() {
        assert_eq!(
            images("ImageJ=1.54f\nimages=1365\nslices=1365\n"),
            Some(1365)
        );
        assert_eq!(images("ImageJ=1.54f\nslices=3\n"), None);
        assert_eq!(images("images=3\n"), None, "not ImageJ's");
    }
}
