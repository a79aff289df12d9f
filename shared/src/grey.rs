//! Grey pixels from the image layouts that are not plain 8- or 16-bit grey: grey with
//! alpha, RGB and RGBA of 8 or 16 bits, and 32-bit floating-point grey. The producer reads
//! frames, and the estimator a mirror stack, through the same conversion.

use tiff::decoder::{Decoder, DecodingResult};

/// The samples of an image that is not plain 8- or 16-bit grey, as decoded.
#[derive(Clone, Copy)]
pub enum Samples<'a> {
    /// 8-bit samples
    U8(&'a [u8]),
    /// 16-bit samples
    U16(&'a [u16]),
    /// 32-bit floating-point samples
    F32(&'a [f32]),
}

/// Grey pixels from `channels` interleaved samples per pixel (1 grey, 2 grey and alpha, 3
/// RGB, 4 RGBA). Alpha is dropped. A pixel whose red, green and blue are equal (a grey
/// image saved as colour) keeps that value exactly; any other pixel becomes its Rec. 601
/// luma, `0.299 R + 0.587 G + 0.114 B`, rounded. 32-bit floating-point grey is taken as
/// counts: rounded as it is where the image holds a value above 1, scaled by 65535 where
/// every value lies in 0..=1 (a normalised image); a value outside 0..=65535, or not a
/// number, is an error that names it and its pixel.
pub fn to_grey(samples: Samples, channels: usize, out: &mut Vec<u16>) -> Result<(), String> {
    fn luma<T: Copy + Into<f64> + PartialEq>(p: &[T]) -> u16 {
        if p.len() < 3 || (p[0] == p[1] && p[1] == p[2]) {
            let v: f64 = p[0].into();
            return v as u16;
        }
        let (r, g, b): (f64, f64, f64) = (p[0].into(), p[1].into(), p[2].into());
        (0.299 * r + 0.587 * g + 0.114 * b).round() as u16
    }
    out.clear();
    match samples {
        Samples::U8(v) => out.extend(v.chunks_exact(channels).map(luma)),
        Samples::U16(v) => out.extend(v.chunks_exact(channels).map(luma)),
        Samples::F32(v) => {
            if channels != 1 {
                return Err("floating-point samples with more than one channel".into());
            }
            if let Some((i, x)) = v
                .iter()
                .enumerate()
                .find(|(_, x)| !(0.0..=65535.0).contains(*x))
            {
                return Err(format!(
                    "32-bit floating-point pixel {i} is {x}, need 0 to 65535 (or 0 to 1)"
                ));
            }
            let scale = if v.iter().all(|&x| x <= 1.0) {
                65535.0
            } else {
                1.0
            };
            out.extend(v.iter().map(|&x| (x * scale).round() as u16));
        }
    }
    Ok(())
}

impl<'a> Samples<'a> {
    /// The samples of a decoded TIFF page.
    pub fn of_tiff(d: &'a DecodingResult) -> Result<Self, String> {
        match d {
            DecodingResult::U8(v) => Ok(Samples::U8(v)),
            DecodingResult::U16(v) => Ok(Samples::U16(v)),
            DecodingResult::F32(v) => Ok(Samples::F32(v)),
            _ => Err("TIFF samples of an unexpected type".into()),
        }
    }
}

/// Channels per pixel and bits per sample of the current TIFF page, where [`to_grey`] (or
/// a plain grey read) can take it; otherwise the reason.
pub fn tiff_layout<R: std::io::Read + std::io::Seek>(
    dec: &mut Decoder<R>,
) -> Result<(u32, u32), String> {
    use tiff::ColorType as C;
    let color = dec.colortype().map_err(|e| e.to_string())?;
    // 1 unsigned integers (the default), 3 IEEE floating point
    let format = dec
        .find_tag_unsigned::<u16>(tiff::tags::Tag::SampleFormat)
        .ok()
        .flatten()
        .unwrap_or(1);
    match (color, format) {
        (C::Gray(b @ (8 | 16)), 1) => Ok((1, u32::from(b))),
        (C::Gray(32), 3) => Ok((1, 32)),
        (C::GrayA(b @ (8 | 16)), 1) => Ok((2, u32::from(b))),
        (C::RGB(b @ (8 | 16)), 1) => Ok((3, u32::from(b))),
        (C::RGBA(b @ (8 | 16)), 1) => Ok((4, u32::from(b))),
        (other, 1) => Err(format!(
            "TIFF color type {other:?}, need grey, grey with alpha, RGB or RGBA of 8 or 16 \
             bits, or 32-bit floating-point grey"
        )),
        (other, format) => Err(format!(
            "TIFF color type {other:?} with sample format {format} (need unsigned integers, \
             or 32-bit floating-point grey)"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Grey stays exact whatever the layout; colour becomes luma; alpha is dropped.
    #[test]
    fn grey_is_exact_and_colour_is_luma() {
        let mut out = Vec::new();
        to_grey(Samples::U8(&[7, 7, 7, 200, 100, 50]), 3, &mut out).unwrap();
        assert_eq!(out, [7, 124]);
        to_grey(Samples::U16(&[60000, 1, 5, 2]), 2, &mut out).unwrap();
        assert_eq!(out, [60000, 5]);
        to_grey(Samples::F32(&[0.25, 1.0]), 1, &mut out).unwrap();
        assert_eq!(out, [16384, 65535]);
        to_grey(Samples::F32(&[0.25, 2.0]), 1, &mut out).unwrap();
        assert_eq!(out, [0, 2]);
        assert!(to_grey(Samples::F32(&[f32::NAN]), 1, &mut out).is_err());
        assert!(to_grey(Samples::F32(&[70000.0]), 1, &mut out).is_err());
    }
}
