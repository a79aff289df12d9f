//! File replay: PNG and TIFF decoding, ordering, bad frames, truncated stacks, size limits.

use image::{ImageBuffer, Luma};
use producer::files::{self, natural_cmp};
use producer::{Frame, FrameError, FrameSource};
use proptest::prelude::*;
use std::path::{Path, PathBuf};

fn ramp16(w: u32, h: u32, seed: u16) -> Vec<u16> {
    (0..w * h)
        .map(|i| (i as u16).wrapping_mul(257).wrapping_add(seed))
        .collect()
}

fn write_png16(path: &Path, w: u32, h: u32, px: &[u16]) {
    ImageBuffer::<Luma<u16>, _>::from_raw(w, h, px.to_vec())
        .unwrap()
        .save(path)
        .unwrap();
}

fn write_png8(path: &Path, w: u32, h: u32, px: &[u8]) {
    ImageBuffer::<Luma<u8>, _>::from_raw(w, h, px.to_vec())
        .unwrap()
        .save(path)
        .unwrap();
}

fn write_tiff16_stack(path: &Path, w: u32, h: u32, pages: &[Vec<u16>]) {
    let f = std::fs::File::create(path).unwrap();
    let mut enc = tiff::encoder::TiffEncoder::new(f).unwrap();
    for p in pages {
        enc.write_image::<tiff::encoder::colortype::Gray16>(w, h, p)
            .unwrap();
    }
}

/// Reads a source to its end: Ok frames and Err messages, in order.
fn drain(src: &mut dyn FrameSource) -> Vec<Result<Frame, FrameError>> {
    let mut out = Vec::new();
    for _ in 0..1000 {
        match src.next_frame() {
            Ok(Some(f)) => out.push(Ok(f)),
            Ok(None) => return out,
            Err(e) => {
                assert!(!e.is_fatal(), "{e}");
                out.push(Err(e));
            }
        }
    }
    panic!("source did not end");
}

#[test]
fn decodes_8_and_16_bit_pngs_in_a_directory() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (5, 3);
    let px16 = ramp16(w, h, 1000);
    let px8: Vec<u8> = (0..(w * h) as u8).map(|v| v * 13).collect();
    write_png16(&dir.path().join("a_000.png"), w, h, &px16);
    write_png8(&dir.path().join("a_001.png"), w, h, &px8);

    let mut src = files::open_replay(dir.path()).unwrap();
    let frames = drain(&mut *src);
    assert_eq!(frames.len(), 2);
    let f0 = frames[0].as_ref().unwrap();
    assert_eq!((f0.width, f0.height, f0.bit_depth), (w, h, 16));
    assert_eq!(f0.pixels, px16);
    assert!(f0.name.ends_with("a_000.png"), "{}", f0.name);
    let at = f0
        .location
        .as_ref()
        .expect("a file frame knows its location");
    assert_eq!(
        (at.file.as_path(), at.page),
        (dir.path().join("a_000.png").as_path(), None)
    );
    assert_eq!(at.to_string(), f0.name);
    let f1 = frames[1].as_ref().unwrap();
    assert_eq!((f1.width, f1.height, f1.bit_depth), (w, h, 8));
    assert_eq!(
        f1.pixels,
        px8.iter().map(|&v| u16::from(v)).collect::<Vec<_>>()
    );
}

#[test]
fn single_png_file_is_one_frame() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("one.png");
    let px = ramp16(4, 4, 7);
    write_png16(&p, 4, 4, &px);
    let mut src = files::open_replay(&p).unwrap();
    let frames = drain(&mut *src);
    assert_eq!(frames.len(), 1);
    assert_eq!(frames[0].as_ref().unwrap().pixels, px);
}

#[test]
fn reads_every_page_of_a_16_bit_tiff_stack() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("stack.tif");
    let (w, h) = (7, 4);
    let pages: Vec<Vec<u16>> = (0..3).map(|k| ramp16(w, h, 100 * k)).collect();
    write_tiff16_stack(&p, w, h, &pages);

    let mut src = files::open_replay(&p).unwrap();
    let frames = drain(&mut *src);
    assert_eq!(frames.len(), 3);
    for (k, f) in frames.iter().enumerate() {
        let f = f.as_ref().unwrap();
        assert_eq!((f.width, f.height, f.bit_depth), (w, h, 16));
        assert_eq!(f.pixels, pages[k], "page {k}");
        assert!(f.name.ends_with(&format!("page {k}")), "{}", f.name);
        let at = f.location.as_ref().expect("a page knows its location");
        assert_eq!((at.file.as_path(), at.page), (p.as_path(), Some(k as u32)));
    }
    // rewind replays the same pages
    src.rewind().unwrap();
    assert_eq!(drain(&mut *src).len(), 3);
}

#[test]
fn tiff_files_in_a_directory_and_8_bit_tiff() {
    let dir = tempfile::tempdir().unwrap();
    let f = std::fs::File::create(dir.path().join("x1.tiff")).unwrap();
    let mut enc = tiff::encoder::TiffEncoder::new(f).unwrap();
    enc.write_image::<tiff::encoder::colortype::Gray8>(3, 2, &[1, 2, 3, 4, 5, 255])
        .unwrap();
    let mut src = files::open_replay(dir.path()).unwrap();
    let frames = drain(&mut *src);
    let f = frames[0].as_ref().unwrap();
    assert_eq!(f.bit_depth, 8);
    assert_eq!(f.pixels, vec![1, 2, 3, 4, 5, 255]);
}

#[test]
fn natural_file_name_order_and_ignored_extensions() {
    let dir = tempfile::tempdir().unwrap();
    let px = ramp16(2, 2, 0);
    for name in [
        "f10.png", "f2.png", "f1.png", "f02b.png", "F3.PNG", "f9.tif",
    ] {
        if name.ends_with(".tif") {
            write_tiff16_stack(&dir.path().join(name), 2, 2, std::slice::from_ref(&px));
        } else {
            write_png16(&dir.path().join(name), 2, 2, &px);
        }
    }
    for name in ["notes.txt", "meta.json", "truth.csv", "f0.png.bak"] {
        std::fs::write(dir.path().join(name), b"not an image").unwrap();
    }
    std::fs::create_dir(dir.path().join("sub.png")).unwrap();
    let names: Vec<String> = files::list_frame_files(dir.path())
        .unwrap()
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        [
            "F3.PNG", "f1.png", "f2.png", "f02b.png", "f9.tif", "f10.png"
        ]
    );
    // every listed file decodes: the ignored ones are really ignored
    let mut src = files::open_replay(dir.path()).unwrap();
    assert!(drain(&mut *src).iter().all(|r| r.is_ok()));
}

#[test]
fn natural_cmp_basics() {
    use std::cmp::Ordering::*;
    assert_eq!(natural_cmp("a2", "a10"), Less);
    assert_eq!(natural_cmp("a010", "a9"), Greater);
    assert_eq!(natural_cmp("a01", "a1"), Less); // tie on value, byte order decides
    assert_eq!(natural_cmp("frame_0001", "frame_0002"), Less);
    assert_eq!(natural_cmp("x", "x"), Equal);
    assert_eq!(natural_cmp("x", "x1"), Less);
}

#[test]
fn corrupt_and_truncated_files_are_bad_frames_and_replay_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let px = ramp16(16, 16, 3);
    write_png16(&dir.path().join("f0.png"), 16, 16, &px);
    // f1: truncated PNG
    let good = dir.path().join("f2.png");
    write_png16(&good, 16, 16, &px);
    let bytes = std::fs::read(&good).unwrap();
    std::fs::write(dir.path().join("f1.png"), &bytes[..bytes.len() / 2]).unwrap();
    // f3: garbage with a TIFF extension
    std::fs::write(dir.path().join("f3.tif"), b"this is no tiff").unwrap();
    // f4: 32-bit unsigned integer TIFF (unsupported)
    tiff::encoder::TiffEncoder::new(std::fs::File::create(dir.path().join("f4.tif")).unwrap())
        .unwrap()
        .write_image::<tiff::encoder::colortype::Gray32>(2, 2, &[0u32; 4])
        .unwrap();
    write_png16(&dir.path().join("f5.png"), 16, 16, &px);

    let mut src = files::open_replay(dir.path()).unwrap();
    let items = drain(&mut *src);
    assert_eq!(items.len(), 6);
    assert!(items[0].is_ok());
    let e1 = items[1].as_ref().unwrap_err().to_string();
    assert!(e1.contains("frame 1") && e1.contains("f1.png"), "{e1}");
    assert!(items[2].is_ok(), "the frame after a bad one still arrives");
    let e3 = items[3].as_ref().unwrap_err().to_string();
    assert!(e3.contains("frame 3") && e3.contains("f3.tif"), "{e3}");
    let e4 = items[4].as_ref().unwrap_err();
    assert!(matches!(e4, FrameError::Unsupported { .. }), "{e4}");
    assert_eq!(items[5].as_ref().unwrap().pixels, px);
}

#[test]
fn tiff_stack_with_a_cut_last_page() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("cut.tif");
    let (w, h) = (32, 32);
    let pages: Vec<Vec<u16>> = (0..3).map(|k| ramp16(w, h, k)).collect();
    write_tiff16_stack(&p, w, h, &pages);
    let bytes = std::fs::read(&p).unwrap();
    // cut in the middle of the last page's pixels (each page is 2 KiB of pixels)
    std::fs::write(&p, &bytes[..bytes.len() - 1500]).unwrap();

    let mut src = files::open_replay(&p).unwrap();
    let items = drain(&mut *src);
    assert_eq!(items.len(), 3, "two good pages and one error");
    assert_eq!(items[0].as_ref().unwrap().pixels, pages[0]);
    assert_eq!(items[1].as_ref().unwrap().pixels, pages[1]);
    let e = items[2].as_ref().unwrap_err().to_string();
    assert!(e.contains("cut.tif") && e.contains("page 2"), "{e}");
}

#[test]
fn imagej_stacks_of_one_directory_and_raw_pages_are_read_page_by_page() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (7, 3);
    let pages: Vec<Vec<u16>> = (0..5).map(|k| ramp16(w, h, 11 * k)).collect();
    for big in [false, true] {
        let p = dir.path().join(if big { "ij-mm.tif" } else { "ij-ii.tif" });
        std::fs::write(&p, shared::imagej::encode(w, h, &pages, big)).unwrap();
        assert_eq!(files::count_tiff_pages(&p).unwrap(), 5);
        let mut src = files::open_replay(&p).unwrap();
        for pass in 0..2 {
            let items = drain(&mut *src);
            assert_eq!(items.len(), 5, "big-endian {big}, pass {pass}");
            for (k, item) in items.iter().enumerate() {
                let f = item.as_ref().unwrap();
                assert_eq!((f.width, f.height, f.bit_depth), (w, h, 16));
                assert_eq!(f.pixels, pages[k], "big-endian {big}, page {k}");
                assert!(f.name.contains(&format!("page {k}")), "{}", f.name);
            }
            src.rewind().unwrap();
        }
    }
}

/// A raw ImageJ stack cut inside a page: the pages before are frames, the cut page is an
/// error that says how many pages the file holds, and the stack ends there.
#[test]
fn a_cut_imagej_raw_stack_ends_with_an_error_naming_the_page() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (8, 4);
    let pages: Vec<Vec<u16>> = (0..6).map(|k| ramp16(w, h, k)).collect();
    let mut bytes = shared::imagej::encode(w, h, &pages, true);
    bytes.truncate(bytes.len() - 2 * 64 - 10); // inside page 3 (64 bytes a page)
    let p = dir.path().join("cut-ij.tif");
    std::fs::write(&p, &bytes).unwrap();
    assert_eq!(files::count_tiff_pages(&p).unwrap(), 3);
    let mut src = files::open_replay(&p).unwrap();
    let items = drain(&mut *src);
    assert_eq!(items.len(), 4, "three pages and one error");
    for (k, item) in items[..3].iter().enumerate() {
        assert_eq!(item.as_ref().unwrap().pixels, pages[k]);
    }
    let e = items[3].as_ref().unwrap_err().to_string();
    assert!(
        e.contains("cut-ij.tif") && e.contains("page 3") && e.contains("claims 6 images"),
        "{e}"
    );
}

/// A little-endian TIFF with one IFD whose header claims `w x h` 16-bit pixels.
fn tiff_header_claiming(w: u32, h: u32) -> Vec<u8> {
    let mut b = Vec::new();
    b.extend_from_slice(b"II*\0");
    b.extend_from_slice(&8u32.to_le_bytes());
    let entries: [(u16, u16, u32, u32); 8] = [
        (256, 4, 1, w),         // ImageWidth
        (257, 4, 1, h),         // ImageLength
        (258, 3, 1, 16),        // BitsPerSample
        (259, 3, 1, 1),         // Compression none
        (262, 3, 1, 1),         // BlackIsZero
        (273, 4, 1, 200),       // StripOffsets
        (278, 4, 1, h),         // RowsPerStrip
        (279, 4, 1, w * h * 2), // StripByteCounts
    ];
    b.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    for (tag, ty, count, value) in entries {
        b.extend_from_slice(&tag.to_le_bytes());
        b.extend_from_slice(&ty.to_le_bytes());
        b.extend_from_slice(&count.to_le_bytes());
        if ty == 3 {
            b.extend_from_slice(&(value as u16).to_le_bytes());
            b.extend_from_slice(&[0, 0]);
        } else {
            b.extend_from_slice(&value.to_le_bytes());
        }
    }
    b.extend_from_slice(&0u32.to_le_bytes());
    b.resize(256, 0);
    b
}

#[test]
fn a_header_claiming_a_huge_image_is_rejected_before_allocating() {
    // 8000 x 8000 x 2 bytes = 128 MB claimed by a 256-byte file
    let mut frame = Frame::default();
    let e = files::decode_bytes(&tiff_header_claiming(8000, 8000), &mut frame).unwrap_err();
    assert!(matches!(e, FrameError::TooLarge { .. }), "{e}");
    assert!(frame.pixels.capacity() < 1 << 20);
    // above MAX_PIXELS
    let e = files::decode_bytes(&tiff_header_claiming(60000, 60000), &mut frame).unwrap_err();
    assert!(matches!(e, FrameError::TooLarge { .. }), "{e}");
    // and on disk, the message names the file
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("huge.tif");
    std::fs::write(&p, tiff_header_claiming(8000, 8000)).unwrap();
    let mut src = files::open_replay(&p).unwrap();
    let e = src.next_frame().unwrap_err().to_string();
    assert!(e.contains("huge.tif") && e.contains("8000x8000"), "{e}");
}

#[test]
fn missing_and_empty_recordings_are_fatal_errors() {
    let dir = tempfile::tempdir().unwrap();
    let e = files::open_replay(&dir.path().join("nope")).unwrap_err();
    assert!(e.is_fatal() && e.to_string().contains("nope"), "{e}");
    std::fs::write(dir.path().join("readme.txt"), "x").unwrap();
    let e = files::open_replay(dir.path()).unwrap_err();
    assert!(matches!(e, FrameError::NoFrames { .. }), "{e}");
}

fn valid_png() -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let p: PathBuf = dir.path().join("v.png");
    write_png16(&p, 9, 5, &ramp16(9, 5, 11));
    std::fs::read(p).unwrap()
}

fn valid_tiff() -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("v.tif");
    write_tiff16_stack(&p, 9, 5, &[ramp16(9, 5, 1), ramp16(9, 5, 2)]);
    std::fs::read(p).unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn decoder_never_panics_on_arbitrary_bytes(
        prefix in prop_oneof![Just(b"\x89PNG\r\n\x1a\n".to_vec()), Just(b"II*\0".to_vec()), Just(b"MM\0*".to_vec()), Just(vec![])],
        tail in proptest::collection::vec(any::<u8>(), 0..512),
    ) {
        let mut bytes = prefix;
        bytes.extend_from_slice(&tail);
        let mut frame = Frame::default();
        let _ = files::decode_bytes(&bytes, &mut frame);
    }

    #[test]
    fn decoder_never_panics_on_damaged_images(
        tiff in any::<bool>(),
        cut in any::<prop::sample::Index>(),
        flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..8),
    ) {
        let mut bytes = if tiff { valid_tiff() } else { valid_png() };
        for (i, v) in flips {
            let i = i.index(bytes.len());
            bytes[i] = v;
        }
        bytes.truncate(cut.index(bytes.len() + 1));
        let mut frame = Frame::default();
        if let Ok(()) = files::decode_bytes(&bytes, &mut frame) {
            prop_assert_eq!(frame.pixels.len(), (frame.width * frame.height) as usize);
        }
        // the stack reader too, through a file
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join(if tiff { "d.tif" } else { "d.png" });
        std::fs::write(&p, &bytes).unwrap();
        if let Ok(mut src) = files::open_replay(&p) {
            for _ in 0..10 {
                match src.next_frame() {
                    Ok(None) => break,
                    Ok(Some(f)) => prop_assert_eq!(f.pixels.len(), (f.width * f.height) as usize),
                    Err(e) => prop_assert!(!e.to_string().is_empty()),
                }
            }
        }
    }
}

#[test]
fn numbering_gaps_of_file_names() {
    let names = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let g = |v: &[&str]| files::numbering_gaps(&names(v));
    assert_eq!(
        g(&["f_0001.png", "f_0002.png", "f_0003.png"]),
        Some(vec![0, 0, 0])
    );
    assert_eq!(
        g(&["f_0001.png", "f_0002.png", "f_0005.png"]),
        Some(vec![0, 0, 2])
    );
    // a common step of 2: every other frame saved is no gap; a step of 4 then is one
    assert_eq!(
        g(&["a2.png", "a4.png", "a6.png", "a10.png"]),
        Some(vec![0, 0, 0, 1])
    );
    // no zero padding, and digits in the prefix
    assert_eq!(
        g(&["pos1_t9.tif", "pos1_t10.tif", "pos1_t12.tif"]),
        Some(vec![0, 0, 1])
    );
    // irregular numbers (timestamps): not a numbered sequence
    assert_eq!(g(&["t1000.png", "t1033.png", "t1067.png"]), None);
    // different prefixes or suffixes, or a name without digits: none either
    assert_eq!(g(&["a1.png", "b2.png"]), None);
    assert_eq!(g(&["a1.png", "a2b.png"]), None);
    assert_eq!(g(&["a1.png", "x.png"]), None);
    assert_eq!(g(&["only7.png"]), Some(vec![0]));
    assert_eq!(g(&[]), None);
}

/// A frame missing from the numbering is a lost frame (the next one's `skipped`), a broken
/// link named like a frame is a bad frame that names it, and hidden files (macOS's
/// `._name` AppleDouble files) are no frames.
#[test]
fn missing_numbers_broken_links_and_hidden_files() {
    let dir = tempfile::tempdir().unwrap();
    let px = ramp16(4, 4, 1);
    for i in [0, 1, 2, 4, 5] {
        write_png16(&dir.path().join(format!("frame_{i:03}.png")), 4, 4, &px);
        std::fs::write(
            dir.path().join(format!("._frame_{i:03}.png")),
            b"AppleDouble",
        )
        .unwrap();
    }
    std::fs::write(dir.path().join(".DS_Store"), b"x").unwrap();
    #[cfg(unix)]
    std::os::unix::fs::symlink(
        dir.path().join("nowhere.png"),
        dir.path().join("frame_006.png"),
    )
    .unwrap();
    write_png16(&dir.path().join("frame_007.png"), 4, 4, &px);
    let names: Vec<String> = files::list_frame_files(dir.path())
        .unwrap()
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    let mut want = vec![
        "frame_000.png",
        "frame_001.png",
        "frame_002.png",
        "frame_004.png",
    ];
    want.push("frame_005.png");
    #[cfg(unix)]
    want.push("frame_006.png");
    want.push("frame_007.png");
    assert_eq!(names, want);
    let mut src = files::open_replay(dir.path()).unwrap();
    let mut frame = Frame::default();
    let mut got = Vec::new();
    loop {
        match src.read_into(&mut frame) {
            Ok(producer::Read::Frame) => got.push(Ok(frame.skipped)),
            Ok(producer::Read::End) => break,
            Ok(producer::Read::Pending) => continue,
            Err(e) => got.push(Err(e.to_string())),
        }
    }
    assert_eq!(got[..3], [Ok(0), Ok(0), Ok(0)]);
    assert_eq!(got[3], Ok(1), "frame_004 follows a missing frame_003");
    assert_eq!(got[4], Ok(0));
    #[cfg(unix)]
    {
        let e = got[5].clone().unwrap_err();
        assert!(e.contains("frame_006.png"), "{e}");
        assert_eq!(got[6], Ok(0));
    }
}

/// A folder of multi-page TIFF files (Micro-Manager splits a long acquisition into
/// `name.ome.tif`, `name_1.ome.tif`, ...): every page of every file, in order, numbered
/// across the files; a bad page in the middle is a bad frame with its global index, and
/// the pages and files after it go on. It used to read the first page of each file.
#[test]
fn a_folder_of_tiff_stacks_replays_every_page() {
    let dir = tempfile::tempdir().unwrap();
    let page = |k: u16| ramp16(4, 3, k);
    write_tiff16_stack(
        &dir.path().join("acq_MMStack_Pos0.ome.tif"),
        4,
        3,
        &[page(0), page(1), page(2)],
    );
    write_tiff16_stack(
        &dir.path().join("acq_MMStack_Pos0_1.ome.tif"),
        4,
        3,
        &[page(3), page(4)],
    );
    write_png16(&dir.path().join("acq_MMStack_Pos0_2.png"), 4, 3, &page(5));
    std::fs::write(dir.path().join("acq_MMStack_Pos0_3.ome.tif"), b"not a tiff").unwrap();
    write_tiff16_stack(
        &dir.path().join("acq_MMStack_Pos0_4.ome.tif"),
        4,
        3,
        &[page(7)],
    );
    assert_eq!(files::count_folder_frames(dir.path()).unwrap(), 8);
    let mut src = files::open_replay(dir.path()).unwrap();
    let frames = drain(&mut *src);
    assert_eq!(frames.len(), 8);
    for (k, f) in frames.iter().enumerate() {
        match f {
            Ok(f) => assert_eq!(f.pixels, page(k as u16), "frame {k} ({})", f.name),
            Err(e) => {
                assert_eq!(k, 6, "{e}");
                let e = e.to_string();
                assert!(
                    e.starts_with("frame 6 (") && e.contains("Pos0_3.ome.tif"),
                    "{e}"
                );
            }
        }
    }
    assert!(frames[1].as_ref().unwrap().name.contains("page 1"));
}

/// A reduced-resolution page in the chain (`NewSubfileType` 1: a thumbnail some writers
/// add) is no frame: it would come out `invalid` (another size) and shift every later
/// phase by one.
#[test]
fn thumbnail_pages_of_a_stack_are_no_frames() {
    use tiff::encoder::{TiffEncoder, colortype::Gray16};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("with_thumbs.tif");
    let mut enc = TiffEncoder::new(std::fs::File::create(&path).unwrap()).unwrap();
    let full = |k: u16| ramp16(8, 6, k);
    for k in 0..3u16 {
        enc.write_image::<Gray16>(8, 6, &full(k)).unwrap();
        let mut thumb = enc.new_image::<Gray16>(2, 2).unwrap();
        thumb
            .encoder()
            .write_tag(tiff::tags::Tag::NewSubfileType, 1u32)
            .unwrap();
        thumb.write_data(&[9, 9, 9, 9]).unwrap();
    }
    drop(enc);
    assert_eq!(files::count_tiff_pages(&path).unwrap(), 3);
    let mut src = files::open_replay(&path).unwrap();
    let frames = drain(&mut *src);
    assert_eq!(frames.len(), 3);
    for (k, f) in frames.iter().enumerate() {
        assert_eq!(f.as_ref().unwrap().pixels, full(k as u16), "frame {k}");
    }
}

/// Encodes one image with the `image` crate (PNG by magic bytes on decode).
fn png_bytes<P: image::Pixel<Subpixel = S> + image::PixelWithColorType, S: bytemuck::Pod>(
    w: u32,
    h: u32,
    samples: Vec<S>,
) -> Vec<u8>
where
    [S]: image::EncodableLayout,
{
    let img = ImageBuffer::<P, _>::from_raw(w, h, samples).unwrap();
    let mut bytes = std::io::Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png).unwrap();
    bytes.into_inner()
}

fn decoded(bytes: &[u8]) -> Result<Frame, FrameError> {
    let mut f = Frame::default();
    files::decode_bytes(bytes, &mut f).map(|()| f)
}

/// Frames saved as colour (a video's frames extracted by ffmpeg are RGB) or with an alpha
/// channel are read as grey: a grey pixel keeps its value exactly, a coloured one becomes
/// its Rec. 601 luma; the bit depth is the file's.
#[test]
fn colour_and_alpha_pngs_are_read_as_grey() {
    use image::{LumaA, Rgb, Rgba};
    let grey16 = [0u16, 1000, 65535, 77];
    let rgb16: Vec<u16> = grey16.iter().flat_map(|&v| [v, v, v]).collect();
    let f = decoded(&png_bytes::<Rgb<u16>, u16>(2, 2, rgb16)).unwrap();
    assert_eq!((f.pixels.as_slice(), f.bit_depth), (&grey16[..], 16));
    let la16: Vec<u16> = grey16.iter().flat_map(|&v| [v, 123]).collect();
    let f = decoded(&png_bytes::<LumaA<u16>, u16>(2, 2, la16)).unwrap();
    assert_eq!(f.pixels, grey16);
    // 8-bit RGBA, one pixel coloured: 0.299 x 200 + 0.587 x 100 + 0.114 x 50 = 124.2
    let rgba8 = vec![9, 9, 9, 255, 200, 100, 50, 255, 0, 0, 0, 0];
    let f = decoded(&png_bytes::<Rgba<u8>, u8>(3, 1, rgba8)).unwrap();
    assert_eq!((f.pixels.as_slice(), f.bit_depth), (&[9u16, 124, 0][..], 8));
}

/// TIFF pages in RGB and 32-bit floating point (ImageJ's "32-bit"): floats holding counts
/// are rounded, floats in 0..=1 are scaled to 16 bits, and a value no frame can hold is an
/// error that names it.
#[test]
fn colour_and_floating_point_tiff_pages_are_read_as_grey() {
    use tiff::encoder::{TiffEncoder, colortype};
    type Encoder<'a> = TiffEncoder<&'a mut std::io::Cursor<Vec<u8>>>;
    let tiff = |write: &dyn Fn(&mut Encoder)| {
        let mut c = std::io::Cursor::new(Vec::new());
        write(&mut TiffEncoder::new(&mut c).unwrap());
        c.into_inner()
    };
    let rgb = tiff(&|e| {
        e.write_image::<colortype::RGB16>(2, 1, &[500, 500, 500, 1000, 0, 0])
            .unwrap()
    });
    let f = decoded(&rgb).unwrap();
    assert_eq!((f.pixels.as_slice(), f.bit_depth), (&[500u16, 299][..], 16));
    let counts = tiff(&|e| {
        e.write_image::<colortype::Gray32Float>(3, 1, &[0.0, 512.4, 1023.0])
            .unwrap()
    });
    assert_eq!(decoded(&counts).unwrap().pixels, vec![0, 512, 1023]);
    let unit = tiff(&|e| {
        e.write_image::<colortype::Gray32Float>(3, 1, &[0.0, 0.5, 1.0])
            .unwrap()
    });
    assert_eq!(decoded(&unit).unwrap().pixels, vec![0, 32768, 65535]);
    let negative = tiff(&|e| {
        e.write_image::<colortype::Gray32Float>(3, 1, &[10.0, -3.5, 2.0])
            .unwrap()
    });
    let err = decoded(&negative).unwrap_err().to_string();
    assert!(err.contains("pixel 1 is -3.5"), "{err}");
}
