//! Camera: buffer conversion on synthetic recorded buffers, and clear errors without a camera.

use producer::camera::{CameraError, CameraSource, ConvertError, convert_buffer};
use proptest::prelude::*;
use std::path::Path;

/// A 16-bit little-endian buffer of `rows` with `pad` bytes after each row.
fn le16_buffer(rows: &[Vec<u16>], pad: usize) -> Vec<u8> {
    let mut b = Vec::new();
    for r in rows {
        for v in r {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend(std::iter::repeat_n(0xEE, pad));
    }
    b
}

#[test]
fn grey_tight_and_padded() {
    let mut out = Vec::new();
    let data = [1u8, 2, 3, 4, 5, 6];
    assert_eq!(convert_buffer(*b"GREY", 3, 2, 3, &data, &mut out), Ok(8));
    assert_eq!(out, vec![1, 2, 3, 4, 5, 6]);
    // bytesperline 0 = tightly packed
    assert_eq!(convert_buffer(*b"GREY", 3, 2, 0, &data, &mut out), Ok(8));
    assert_eq!(out, vec![1, 2, 3, 4, 5, 6]);
    // stride 5: two padding bytes per row; the last row need not be padded
    let padded = [1u8, 2, 3, 99, 99, 4, 5, 6];
    assert_eq!(convert_buffer(*b"GREY", 3, 2, 5, &padded, &mut out), Ok(8));
    assert_eq!(out, vec![1, 2, 3, 4, 5, 6]);
    // a buffer longer than the image (bytesused < buffer length is handled by the caller,
    // extra bytes here are ignored)
    let mut long = padded.to_vec();
    long.extend_from_slice(&[7; 100]);
    assert_eq!(convert_buffer(*b"GREY", 3, 2, 5, &long, &mut out), Ok(8));
    assert_eq!(out, vec![1, 2, 3, 4, 5, 6]);
}

#[test]
fn y10_y12_y16_little_endian_containers() {
    let rows = vec![
        vec![0x0001u16, 0x03FF, 0x0200],
        vec![0x0100, 0x0000, 0x0155],
    ];
    let mut out = Vec::new();
    let tight = le16_buffer(&rows, 0);
    assert_eq!(convert_buffer(*b"Y10 ", 3, 2, 6, &tight, &mut out), Ok(10));
    assert_eq!(out, rows.concat());
    // padded stride 10 (4 padding bytes per row)
    let padded = le16_buffer(&rows, 4);
    assert_eq!(
        convert_buffer(*b"Y12 ", 3, 2, 10, &padded, &mut out),
        Ok(12)
    );
    assert_eq!(out, rows.concat());
    let full = vec![vec![0xFFFFu16, 0x8000, 0x1234]];
    assert_eq!(
        convert_buffer(*b"Y16 ", 3, 1, 0, &le16_buffer(&full, 0), &mut out),
        Ok(16)
    );
    assert_eq!(out, full.concat());
    // out-of-range bits in a Y10 container are masked off
    let dirty = vec![vec![0xFC01u16]];
    assert_eq!(
        convert_buffer(*b"Y10 ", 1, 1, 0, &le16_buffer(&dirty, 0), &mut out),
        Ok(10)
    );
    assert_eq!(out, vec![0x0001]);
    // an odd stride works for 16-bit too
    let mut odd = Vec::new();
    odd.extend_from_slice(&[0x34, 0x12, 0xAA]);
    odd.extend_from_slice(&[0x78, 0x56]);
    assert_eq!(convert_buffer(*b"Y16 ", 1, 2, 3, &odd, &mut out), Ok(16));
    assert_eq!(out, vec![0x1234, 0x5678]);
}

#[test]
fn short_buffers_and_bad_layouts_are_errors() {
    let mut out = Vec::new();
    assert!(matches!(
        convert_buffer(*b"GREY", 4, 4, 4, &[0; 15], &mut out),
        Err(ConvertError::Short { need: 16, .. })
    ));
    // padded rows: need 3 * 8 + 4
    assert!(matches!(
        convert_buffer(*b"GREY", 4, 4, 8, &[0; 27], &mut out),
        Err(ConvertError::Short { need: 28, .. })
    ));
    assert!(matches!(
        convert_buffer(*b"Y16 ", 4, 1, 0, &[0; 7], &mut out),
        Err(ConvertError::Short { need: 8, .. })
    ));
    assert!(matches!(
        convert_buffer(*b"Y12 ", 4, 2, 6, &[0; 100], &mut out),
        Err(ConvertError::Stride { .. })
    ));
    assert!(matches!(
        convert_buffer(*b"YUYV", 2, 2, 0, &[0; 100], &mut out),
        Err(ConvertError::Format(f)) if f == "YUYV"
    ));
    assert!(matches!(
        convert_buffer(*b"GREY", 0, 2, 0, &[0; 100], &mut out),
        Err(ConvertError::Size { .. })
    ));
    assert!(matches!(
        convert_buffer(*b"GREY", 100_000, 100_000, 0, &[0; 100], &mut out),
        Err(ConvertError::Size { .. })
    ));
    let msg = convert_buffer(*b"GREY", 4, 4, 4, &[0; 15], &mut out)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("15") && msg.contains("16"), "{msg}");
}

#[test]
fn a_missing_device_is_a_clear_error() {
    let e = CameraSource::open(Path::new("/dev/video-does-not-exist")).unwrap_err();
    assert!(matches!(e, CameraError::Open { .. }), "{e}");
    assert!(e.to_string().contains("/dev/video-does-not-exist"), "{e}");
    assert!(e.is_fatal());
}

#[test]
fn dev_null_is_not_a_camera() {
    // with_path succeeds on /dev/null; only VIDIOC_QUERYCAP fails
    let e = CameraSource::open(Path::new("/dev/null")).unwrap_err();
    assert!(matches!(e, CameraError::NotV4l2 { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("/dev/null") && msg.contains("not a V4L2"),
        "{msg}"
    );
}

proptest! {
    #[test]
    fn convert_buffer_never_panics(
        fourcc in prop_oneof![Just(*b"GREY"), Just(*b"Y10 "), Just(*b"Y12 "), Just(*b"Y16 "), any::<[u8; 4]>()],
        width in prop_oneof![0u32..64, any::<u32>()],
        height in prop_oneof![0u32..64, any::<u32>()],
        bytesperline in prop_oneof![0u32..256, any::<u32>()],
        data in proptest::collection::vec(any::<u8>(), 0..4096),
    ) {
        let mut out = Vec::new();
        if let Ok(depth) = convert_buffer(fourcc, width, height, bytesperline, &data, &mut out) {
            prop_assert_eq!(out.len() as u64, u64::from(width) * u64::from(height));
            prop_assert!(out.iter().all(|&v| u32::from(v) < (1u32 << depth)));
        }
    }
}
