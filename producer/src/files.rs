//! Replay of recordings from files:
//!
//! - a directory of PNG or TIFF frames, one frame per file, in natural file-name order
//!   (`f2.png` before `f10.png`; zero-padded names sort the same either way). Files with
//!   other extensions (`.csv`, `.json`, `.txt`, ...), hidden files (`.name`, such as macOS's
//!   `._name.png`) and subdirectories are ignored; a file with an image extension that does
//!   not decode (or a broken link) is a bad frame. Frames missing from the files' numbering
//!   (`frame_0004.png`, then `frame_0006.png`) are lost frames, as a camera's: the phases
//!   after them stay right ([`numbering_gaps`]). A TIFF file in a directory contributes
//!   every page (Micro-Manager's stacks split over several files).
//! - a multi-page TIFF stack (ImageJ/Fiji style): every page is a frame, read with the
//!   `tiff` crate (the `image` crate only reads the first page), in either byte order.
//!   ImageJ's stacks of more than 4 GiB hold a single directory, whose description says
//!   `images=N`, followed by the N images' raw pixels one after the other ([`ImageJRaw`]):
//!   those pages are read at their offsets; a stack cut short ends with an error that names
//!   the first page the file does not hold.
//! - a single PNG file (one frame) or a single TIFF file (a stack of its pages).
//!
//! Pixels: 8- or 16-bit grayscale, read as they are. `bit_depth` is what the file says: 8
//! for 8-bit files, 16 for 16-bit files. 10/12-bit camera data stored in 16-bit containers
//! are reported as 16 (as ImageJ does); the estimator only needs an upper bound. Other
//! layouts become grey frames by [`shared::grey::to_grey`]: grey with alpha, RGB and RGBA (8 or 16 bit;
//! a frame extracted from a video by `ffmpeg` is RGB by default) and 32-bit floating-point
//! grey (ImageJ's "32-bit" type). Palette, CMYK and signed-integer images are errors.
//!
//! Before decoding, the claimed size is checked against [`MAX_PIXELS`] and against what the
//! file could possibly hold (no codec used here expands more than [`MAX_EXPANSION`]:1), so a
//! corrupt header never makes us allocate unboundedly. 16-bit pixels are decoded straight
//! into the frame's `u16` buffer (viewed as bytes with `bytemuck`); 8-bit pixels go through
//! a reused byte buffer and are widened.

use crate::source::{Frame, FrameError, FrameSource, Location, MAX_PIXELS, Read, now_ns};
use image::ImageDecoder;
use image::codecs::png::PngDecoder;
use shared::grey;
use shared::imagej::{ImageJRaw, layout as imagej_raw};
use std::cmp::Ordering;
use std::fs::File;
use std::io::{BufRead, BufReader, Cursor, Seek};
use std::path::{Path, PathBuf};
use tiff::decoder::{Decoder as TiffDecoder, Limits as TiffLimits};

/// Upper bound of the decompression ratio of the codecs we read (deflate: 1032:1; TIFF LZW
/// with 12-bit codes about 2600:1; PackBits 64:1). A header claiming more pixel bytes than
/// `file length x MAX_EXPANSION` is corrupt.
pub const MAX_EXPANSION: u64 = 4096;

/// Why one image failed, before it is tied to a frame index and location.
#[derive(Debug)]
enum Fault {
    Io(std::io::Error),
    Decode(String),
    Unsupported(String),
    TooLarge { w: u32, h: u32, reason: String },
}

impl Fault {
    fn at(self, index: u64, at: Location) -> FrameError {
        match self {
            Fault::Io(cause) => FrameError::Read { index, at, cause },
            Fault::Decode(reason) => FrameError::Decode { index, at, reason },
            Fault::Unsupported(reason) => FrameError::Unsupported { index, at, reason },
            Fault::TooLarge { w, h, reason } => FrameError::TooLarge {
                index,
                at,
                width: w,
                height: h,
                reason,
            },
        }
    }
}

fn io_fault(e: std::io::Error) -> Fault {
    if e.kind() == std::io::ErrorKind::UnexpectedEof {
        Fault::Decode("file is truncated (unexpected end of file)".into())
    } else {
        Fault::Io(e)
    }
}

fn image_fault(e: image::ImageError) -> Fault {
    match e {
        image::ImageError::IoError(e) => io_fault(e),
        image::ImageError::Unsupported(u) => Fault::Unsupported(u.to_string()),
        other => Fault::Decode(other.to_string()),
    }
}

fn tiff_fault(e: tiff::TiffError) -> Fault {
    match e {
        tiff::TiffError::IoError(e) => io_fault(e),
        tiff::TiffError::UnsupportedError(u) => Fault::Unsupported(u.to_string()),
        other => Fault::Decode(other.to_string()),
    }
}

/// Rejects sizes that are empty, above [`MAX_PIXELS`], or more than the file can hold.
fn check_size(w: u32, h: u32, bytes_per_pixel: u64, file_len: u64) -> Result<usize, Fault> {
    let n = u64::from(w) * u64::from(h);
    if n == 0 {
        return Err(Fault::Decode(format!("empty image ({w}x{h})")));
    }
    if n > MAX_PIXELS {
        return Err(Fault::TooLarge {
            w,
            h,
            reason: format!("more than {MAX_PIXELS} pixels"),
        });
    }
    if n * bytes_per_pixel > file_len.saturating_mul(MAX_EXPANSION) {
        return Err(Fault::TooLarge {
            w,
            h,
            reason: format!("a {file_len}-byte file cannot hold that many pixels (corrupt header)"),
        });
    }
    Ok(n as usize)
}

fn set_size(frame: &mut Frame, w: u32, h: u32, depth: u32) {
    frame.width = w;
    frame.height = h;
    frame.bit_depth = depth;
    frame.skipped = 0;
}

fn widen(bytes: &[u8], out: &mut Vec<u16>) {
    out.clear();
    out.extend(bytes.iter().map(|&b| u16::from(b)));
}

/// Decodes a PNG into `frame`.
fn decode_png<R: BufRead + Seek>(
    r: R,
    file_len: u64,
    frame: &mut Frame,
    scratch: &mut Vec<u8>,
) -> Result<(), Fault> {
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(MAX_PIXELS * 2 + (1 << 20));
    let dec = PngDecoder::with_limits(r, limits).map_err(image_fault)?;
    let (w, h) = dec.dimensions();
    use image::ColorType as C;
    let (channels, depth): (u32, u32) = match dec.color_type() {
        C::L8 => (1, 8),
        C::L16 => (1, 16),
        C::La8 => (2, 8),
        C::La16 => (2, 16),
        C::Rgb8 => (3, 8),
        C::Rgb16 => (3, 16),
        C::Rgba8 => (4, 8),
        C::Rgba16 => (4, 16),
        other => {
            return Err(Fault::Unsupported(format!(
                "PNG color type {other:?}, need grey, grey with alpha, RGB or RGBA of 8 or 16 bits"
            )));
        }
    };
    let n = check_size(w, h, u64::from(channels * depth / 8), file_len)?;
    if channels > 1 {
        scratch.resize(dec.total_bytes() as usize, 0);
        dec.read_image(&mut scratch[..]).map_err(image_fault)?;
        let samples =
            if depth == 16 {
                grey::Samples::U16(bytemuck::try_cast_slice(&scratch[..]).map_err(|e| {
                    Fault::Decode(format!("16-bit samples not aligned in memory: {e}"))
                })?)
            } else {
                grey::Samples::U8(&scratch[..])
            };
        grey::to_grey(samples, channels as usize, &mut frame.pixels).map_err(Fault::Unsupported)?;
    } else if depth == 16 {
        frame.pixels.resize(n, 0);
        dec.read_image(bytemuck::cast_slice_mut(&mut frame.pixels[..]))
            .map_err(image_fault)?;
    } else {
        scratch.resize(n, 0);
        dec.read_image(&mut scratch[..]).map_err(image_fault)?;
        widen(scratch, &mut frame.pixels);
    }
    set_size(frame, w, h, depth);
    Ok(())
}

fn tiff_limits() -> TiffLimits {
    let mut l = TiffLimits::default();
    l.decoding_buffer_size = (MAX_PIXELS * 2) as usize;
    l
}

/// Decodes the current page of a TIFF decoder into `frame`.
fn decode_tiff_page<R: std::io::Read + Seek>(
    dec: &mut TiffDecoder<R>,
    file_len: u64,
    frame: &mut Frame,
    scratch: &mut Vec<u8>,
) -> Result<(), Fault> {
    let (w, h) = dec.dimensions().map_err(tiff_fault)?;
    let (channels, bits) = grey::tiff_layout(dec).map_err(Fault::Unsupported)?;
    let n = check_size(w, h, u64::from(channels * bits / 8), file_len)?;
    let depth = bits.min(16);
    if channels > 1 || bits == 32 {
        let decoded = dec.read_image().map_err(tiff_fault)?;
        let samples = grey::Samples::of_tiff(&decoded).map_err(Fault::Unsupported)?;
        grey::to_grey(samples, channels as usize, &mut frame.pixels).map_err(Fault::Unsupported)?;
        if frame.pixels.len() != n {
            // planar configuration 2 (each channel a plane of its own): read as one plane
            return Err(Fault::Unsupported(format!(
                "TIFF page decodes to {} samples for {n} pixels (colour planes stored apart?)",
                frame.pixels.len()
            )));
        }
    } else if depth == 16 {
        frame.pixels.resize(n, 0);
        dec.read_image_bytes(bytemuck::cast_slice_mut(&mut frame.pixels[..]))
            .map_err(tiff_fault)?;
    } else {
        scratch.resize(n, 0);
        dec.read_image_bytes(&mut scratch[..]).map_err(tiff_fault)?;
        widen(scratch, &mut frame.pixels);
    }
    set_size(frame, w, h, depth);
    Ok(())
}

/// Kind of image file, by extension (case-insensitive).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Png,
    Tiff,
}

/// Whether `path` names a TIFF file (by extension, like the replay sources decide).
pub fn is_tiff(path: &Path) -> bool {
    kind_of(path) == Some(Kind::Tiff)
}

fn kind_of(path: &Path) -> Option<Kind> {
    let ext = path.extension()?.to_str()?.to_ascii_lowercase();
    match ext.as_str() {
        "png" => Some(Kind::Png),
        "tif" | "tiff" => Some(Kind::Tiff),
        _ => None,
    }
}

/// Decodes the first image of an in-memory PNG or TIFF (by magic bytes). Used by tests and
/// tools; the replay sources read files the same way.
pub fn decode_bytes(bytes: &[u8], frame: &mut Frame) -> Result<(), FrameError> {
    let at = Location {
        file: PathBuf::from("<memory>"),
        page: None,
    };
    let len = bytes.len() as u64;
    let mut scratch = Vec::new();
    let r = if bytes.starts_with(b"\x89PNG") {
        decode_png(Cursor::new(bytes), len, frame, &mut scratch)
    } else {
        TiffDecoder::new(Cursor::new(bytes))
            .map_err(tiff_fault)
            .and_then(|d| {
                let mut d = d.with_limits(tiff_limits());
                decode_tiff_page(&mut d, len, frame, &mut scratch)
            })
    };
    r.map_err(|f| f.at(0, at))
}

/// Compares file names in natural order: runs of digits compare by value, everything else
/// byte-wise; ties (`f01` vs `f1`) fall back to plain byte order so the order is total.
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (ab, bb) = (a.as_bytes(), b.as_bytes());
    let (mut i, mut j) = (0, 0);
    while i < ab.len() && j < bb.len() {
        if ab[i].is_ascii_digit() && bb[j].is_ascii_digit() {
            let si = i;
            while i < ab.len() && ab[i].is_ascii_digit() {
                i += 1;
            }
            let sj = j;
            while j < bb.len() && bb[j].is_ascii_digit() {
                j += 1;
            }
            let da = trim_zeros(&ab[si..i]);
            let db = trim_zeros(&bb[sj..j]);
            let ord = da.len().cmp(&db.len()).then_with(|| da.cmp(db));
            if ord != Ordering::Equal {
                return ord;
            }
        } else {
            if ab[i] != bb[j] {
                return ab[i].cmp(&bb[j]);
            }
            i += 1;
            j += 1;
        }
    }
    (ab.len() - i).cmp(&(bb.len() - j)).then_with(|| ab.cmp(bb))
}

fn trim_zeros(d: &[u8]) -> &[u8] {
    let k = d.iter().position(|&c| c != b'0').unwrap_or(d.len());
    &d[k..]
}

/// Frame files of a directory in replay order (see the module docs).
pub fn list_frame_files(dir: &Path) -> Result<Vec<PathBuf>, FrameError> {
    let open_err = |cause| FrameError::OpenRecording {
        path: dir.to_path_buf(),
        cause,
    };
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(open_err)? {
        let path = entry.map_err(open_err)?.path();
        // hidden files are not frames: macOS writes `._name.png` beside every file it
        // copies to a foreign disk (its AppleDouble metadata, which does not decode)
        let hidden = path
            .file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with('.'));
        // an entry named like a frame that is not a readable file (a broken link, a
        // folder) stays in the list and becomes a bad frame that names it: dropped from
        // the list, it would shift the phase of every frame after it
        if kind_of(&path).is_some() && !hidden && !path.is_dir() {
            files.push(path);
        }
    }
    files.sort_by(|a, b| {
        let na = a.file_name().unwrap_or_default().to_string_lossy();
        let nb = b.file_name().unwrap_or_default().to_string_lossy();
        natural_cmp(&na, &nb)
    });
    Ok(files)
}

/// Frames missing from a numbered sequence of file names, per file: `gaps[i]` frames are
/// missing just before `names[i]`. The names must all be `prefix + number + suffix` with
/// the same prefix and suffix (the number: the last run of digits), increasing by a
/// common step (the smallest difference; `frame_0002, frame_0004, ...` has step 2) with
/// every difference a multiple of it. Anything else (timestamps, mixed names) is not a
/// numbered sequence: None, no gaps assumed.
pub fn numbering_gaps(names: &[String]) -> Option<Vec<u64>> {
    fn split(name: &str) -> Option<(&str, u64, &str)> {
        let b = name.as_bytes();
        let end = b.iter().rposition(u8::is_ascii_digit)? + 1;
        let start = b[..end]
            .iter()
            .rposition(|c| !c.is_ascii_digit())
            .map_or(0, |k| k + 1);
        // at most 18 digits: the number fits a u64
        let n = name[start..end]
            .parse()
            .ok()
            .filter(|_| end - start <= 18)?;
        Some((&name[..start], n, &name[end..]))
    }
    let parts: Vec<(&str, u64, &str)> = names.iter().map(|n| split(n)).collect::<Option<_>>()?;
    let (prefix, _, suffix) = *parts.first()?;
    if parts.iter().any(|p| p.0 != prefix || p.2 != suffix) {
        return None;
    }
    let diffs: Vec<u64> = parts
        .windows(2)
        .map(|w| w[1].1.checked_sub(w[0].1).filter(|d| *d > 0))
        .collect::<Option<_>>()?;
    let step = diffs.iter().copied().min().unwrap_or(1);
    if diffs.iter().any(|d| d % step != 0) {
        return None;
    }
    Some(
        std::iter::once(0)
            .chain(diffs.iter().map(|d| d / step - 1))
            .collect(),
    )
}

/// Opens `path` as a recording: a directory of frames, a TIFF stack, or a single PNG.
pub fn open_replay(path: &Path) -> Result<Box<dyn FrameSource + Send>, FrameError> {
    let meta = std::fs::metadata(path).map_err(|cause| FrameError::OpenRecording {
        path: path.to_path_buf(),
        cause,
    })?;
    if meta.is_dir() {
        return Ok(Box::new(DirSource::open(path)?));
    }
    match kind_of(path) {
        Some(Kind::Tiff) => Ok(Box::new(TiffStack::open(path)?)),
        Some(Kind::Png) => Ok(Box::new(DirSource::from_files(
            path.to_path_buf(),
            vec![path.to_path_buf()],
        ))),
        None => Err(FrameError::OpenRecording {
            path: path.to_path_buf(),
            cause: std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "not a directory, .png, .tif or .tiff file",
            ),
        }),
    }
}

/// One frame per file (a directory, or a single PNG).
#[derive(Debug)]
pub struct DirSource {
    root: PathBuf,
    files: Vec<PathBuf>,
    /// The TIFF file being read, page by page.
    stack: Option<TiffStack>,
    /// Frames handed out (pages and files, good or bad): the next frame's index.
    index: u64,
    /// Frames missing from the numbering just before each file ([`numbering_gaps`]).
    gaps: Vec<u64>,
    /// Missing frames not yet handed on (a gap before a bad file goes to the next good one).
    pending: u64,
    next: usize,
    scratch: Vec<u8>,
}

impl DirSource {
    /// Lists the frame files of `dir`; errors if there are none.
    pub fn open(dir: &Path) -> Result<Self, FrameError> {
        let files = list_frame_files(dir)?;
        if files.is_empty() {
            return Err(FrameError::NoFrames {
                path: dir.to_path_buf(),
            });
        }
        Ok(Self::from_files(dir.to_path_buf(), files))
    }

    /// Replays exactly `files`, in this order. Frames missing from their numbering are
    /// reported as skipped ([`Frame::skipped`], so that the phases after a gap stay right)
    /// and named in a warning.
    pub fn from_files(root: PathBuf, files: Vec<PathBuf>) -> Self {
        let names: Vec<String> = files
            .iter()
            .map(|f| {
                f.file_name()
                    .unwrap_or_default()
                    .to_string_lossy()
                    .into_owned()
            })
            .collect();
        let mut gaps = numbering_gaps(&names).unwrap_or_else(|| vec![0; files.len()]);
        // a missing stack of several pages: how many frames it held is unknown
        let stacks = || {
            files
                .iter()
                .any(|f| kind_of(f) == Some(Kind::Tiff) && count_tiff_pages(f).is_ok_and(|n| n > 1))
        };
        if gaps.iter().any(|g| *g > 0) && stacks() {
            eprintln!(
                "mv-producer: warning: {}: the numbering of its TIFF stacks has gaps; how many \
                 frames are missing is not known, so the phases after a gap may be off",
                root.display()
            );
            gaps.iter_mut().for_each(|g| *g = 0);
        }
        for (i, g) in gaps.iter().enumerate().filter(|(_, g)| **g > 0) {
            eprintln!(
                "mv-producer: warning: {}: the numbering jumps from {} to {}: {g} frame{} \
                 missing, left as lost frames (their phase slots empty)",
                root.display(),
                names[i - 1],
                names[i],
                if *g == 1 { "" } else { "s" }
            );
        }
        Self {
            root,
            files,
            stack: None,
            index: 0,
            gaps,
            pending: 0,
            next: 0,
            scratch: Vec::new(),
        }
    }

    /// The files replayed, in order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }
}

fn decode_file(path: &Path, frame: &mut Frame, scratch: &mut Vec<u8>) -> Result<(), Fault> {
    let file = File::open(path).map_err(Fault::Io)?;
    let len = file.metadata().map_err(Fault::Io)?.len();
    let r = BufReader::new(file);
    match kind_of(path) {
        Some(Kind::Png) => decode_png(r, len, frame, scratch),
        _ => {
            let mut dec = TiffDecoder::new(r)
                .map_err(tiff_fault)?
                .with_limits(tiff_limits());
            decode_tiff_page(&mut dec, len, frame, scratch)
        }
    }
}

impl FrameSource for DirSource {
    /// The next frame: the next page of the TIFF file being read, else the next file's
    /// (every page of a TIFF file, as Micro-Manager splits a long acquisition into
    /// `name.ome.tif`, `name_1.ome.tif`, ... stacks; a file of one page is one frame).
    fn read_into(&mut self, frame: &mut Frame) -> Result<Read, FrameError> {
        loop {
            if let Some(stack) = self.stack.as_mut() {
                let index = self.index;
                match stack.read_into(frame) {
                    Ok(Read::End) => self.stack = None,
                    Ok(Read::Frame) => {
                        self.index += 1;
                        frame.skipped = std::mem::take(&mut self.pending);
                        return Ok(Read::Frame);
                    }
                    Ok(Read::Pending) => return Ok(Read::Pending),
                    Err(e) => {
                        self.index += 1;
                        return Err(e.with_index(index));
                    }
                }
                continue;
            }
            let Some(path) = self.files.get(self.next) else {
                return Ok(Read::End);
            };
            self.pending += self.gaps.get(self.next).copied().unwrap_or(0);
            self.next += 1;
            let at = Location {
                file: path.clone(),
                page: None,
            };
            if kind_of(path) == Some(Kind::Tiff) && path.is_file() {
                match TiffStack::open(path) {
                    Ok(stack) => self.stack = Some(stack),
                    Err(e) => {
                        let index = self.index;
                        self.index += 1;
                        return Err(match e {
                            FrameError::OpenRecording { cause, .. } => {
                                Fault::Io(cause).at(index, at)
                            }
                            e => e.with_index(index),
                        });
                    }
                }
                continue;
            }
            let index = self.index;
            self.index += 1;
            frame.timestamp_ns = now_ns();
            frame.name = at.to_string();
            frame.location = Some(at.clone());
            decode_file(path, frame, &mut self.scratch).map_err(|f| f.at(index, at))?;
            frame.skipped = std::mem::take(&mut self.pending);
            return Ok(Read::Frame);
        }
    }

    fn rewind(&mut self) -> Result<(), FrameError> {
        self.next = 0;
        self.index = 0;
        self.stack = None;
        self.pending = 0;
        Ok(())
    }

    fn describe(&self) -> String {
        format!("{} ({} frame files)", self.root.display(), self.files.len())
    }
}

/// Reads page `page` of an [`ImageJRaw`] stack into `frame`.
fn read_imagej_page(
    file: &mut File,
    raw: &ImageJRaw,
    page: u64,
    frame: &mut Frame,
    scratch: &mut Vec<u8>,
) -> Result<(), Fault> {
    let (w, h) = (raw.width, raw.height);
    check_size(w, h, u64::from(raw.bytes_per_pixel), raw.image_bytes())?;
    raw.read_page(file, page, &mut frame.pixels, scratch)
        .map_err(Fault::Io)?;
    set_size(frame, w, h, 8 * raw.bytes_per_pixel);
    Ok(())
}

/// Every page of a multi-page TIFF, in page order.
#[derive(Debug)]
pub struct TiffStack {
    path: PathBuf,
    file_len: u64,
    decoder: Option<TiffDecoder<BufReader<File>>>,
    /// 0-based index of the page the next call reads.
    page: u32,
    done: bool,
    scratch: Vec<u8>,
    /// An ImageJ stack of more than 4 GiB, found when the first page is read: its pages are
    /// read from this file at their offsets (see [`ImageJRaw`]).
    raw: Option<(ImageJRaw, File)>,
}

impl TiffStack {
    /// Checks that the file can be opened; pages are read lazily.
    pub fn open(path: &Path) -> Result<Self, FrameError> {
        let meta = std::fs::metadata(path).map_err(|cause| FrameError::OpenRecording {
            path: path.to_path_buf(),
            cause,
        })?;
        Ok(Self {
            path: path.to_path_buf(),
            file_len: meta.len(),
            decoder: None,
            page: 0,
            done: false,
            scratch: Vec::new(),
            raw: None,
        })
    }

    /// The page after the first of an ImageJ stack of more than 4 GiB.
    fn read_raw_page(&mut self, frame: &mut Frame) -> Result<Read, FrameError> {
        let page = self.page;
        let at = self.at(page);
        let Some((raw, file)) = self.raw.as_mut() else {
            return Ok(Read::End);
        };
        if u64::from(page) >= raw.images {
            self.done = true;
            return Ok(Read::End);
        }
        self.page += 1;
        if u64::from(page) >= raw.pages_held(self.file_len) {
            // a cut stack: nothing after this page can be read either
            self.done = true;
            let reason = format!(
                "the ImageJ stack claims {} images, the file ({} bytes) holds {} of them",
                raw.images,
                self.file_len,
                raw.pages_held(self.file_len)
            );
            return Err(Fault::Decode(reason).at(u64::from(page), at));
        }
        read_imagej_page(file, raw, u64::from(page), frame, &mut self.scratch)
            .map_err(|f| f.at(u64::from(page), at))?;
        Ok(Read::Frame)
    }

    fn at(&self, page: u32) -> Location {
        Location {
            file: self.path.clone(),
            page: Some(page),
        }
    }
}

/// Frames a folder replays: one per PNG file, every page of each TIFF file (see
/// [`DirSource`]).
pub fn count_folder_frames(dir: &Path) -> Result<usize, FrameError> {
    Ok(list_frame_files(dir)?
        .iter()
        .map(|f| match kind_of(f) {
            Some(Kind::Tiff) => count_tiff_pages(f).map_or(1, |n| n.max(1)),
            _ => 1,
        })
        .sum())
}

/// Number of pages of a TIFF file whose directories can be read, without decoding pixels
/// (a stack cut inside its last page still counts that page); of an ImageJ stack of more
/// than 4 GiB ([`ImageJRaw`]), the pages the file holds in full. Used to check that a stack
/// holds at least one cycle and to show progress.
pub fn count_tiff_pages(path: &Path) -> Result<usize, FrameError> {
    let file = File::open(path).map_err(|cause| FrameError::OpenRecording {
        path: path.to_path_buf(),
        cause,
    })?;
    let len = file.metadata().map(|m| m.len()).unwrap_or(0);
    let Ok(mut dec) = TiffDecoder::new(BufReader::new(file)) else {
        return Ok(0);
    };
    if let Some(raw) = imagej_raw(&mut dec) {
        return Ok(raw.pages_held(len).max(1) as usize);
    }
    let mut n = usize::from(!reduced_resolution(&mut dec));
    while dec.more_images() {
        if dec.next_image().is_err() {
            break;
        }
        n += usize::from(!reduced_resolution(&mut dec));
    }
    Ok(n)
}

/// Whether the decoder's current page is a reduced-resolution copy of another
/// (`NewSubfileType` bit 0: a thumbnail or preview some writers put in the chain of
/// pages), which is no frame of the recording.
fn reduced_resolution<R: std::io::Read + Seek>(dec: &mut TiffDecoder<R>) -> bool {
    dec.find_tag_unsigned::<u32>(tiff::tags::Tag::NewSubfileType)
        .ok()
        .flatten()
        .is_some_and(|t| t & 1 != 0)
}

impl FrameSource for TiffStack {
    fn read_into(&mut self, frame: &mut Frame) -> Result<Read, FrameError> {
        if self.done {
            return Ok(Read::End);
        }
        frame.timestamp_ns = now_ns();
        if self.raw.is_some() {
            frame.name = self.at(self.page).to_string();
            frame.location = Some(self.at(self.page));
            return self.read_raw_page(frame);
        }
        let page = self.page;
        let at = self.at(page);
        frame.name = at.to_string();
        frame.location = Some(at);
        // Move to this page. A page whose directory cannot be read ends the stack: the chain
        // of pages is broken there (typically a file cut in its last page).
        let positioned: Result<(), Fault> = match self.decoder.as_mut() {
            None => File::open(&self.path)
                .map_err(Fault::Io)
                .and_then(|f| {
                    self.file_len = f.metadata().map_err(Fault::Io)?.len();
                    TiffDecoder::new(BufReader::new(f)).map_err(tiff_fault)
                })
                .map(|d| self.decoder = Some(d.with_limits(tiff_limits()))),
            Some(dec) if !dec.more_images() => {
                self.done = true;
                return Ok(Read::End);
            }
            Some(dec) => dec.next_image().map_err(tiff_fault),
        };
        if let Err(f) = positioned {
            self.done = true;
            return Err(f.at(u64::from(page), self.at(page)));
        }
        self.page += 1;
        let dec = self.decoder.as_mut().expect("positioned above");
        if reduced_resolution(dec) {
            // a thumbnail or preview beside the full images: not a frame
            return self.read_into(frame);
        }
        if let Some(raw) = (page == 0).then(|| imagej_raw(dec)).flatten() {
            // the other pages are read at their offsets, from a file of their own
            let file = File::open(&self.path).map_err(|e| Fault::Io(e).at(0, self.at(0)))?;
            tracing::info!(
                "{}: an ImageJ stack of {} images in one run of raw pixels (its file holds {})",
                self.path.display(),
                raw.images,
                raw.pages_held(self.file_len)
            );
            self.raw = Some((raw, file));
        }
        let dec = self.decoder.as_mut().expect("positioned above");
        decode_tiff_page(dec, self.file_len, frame, &mut self.scratch)
            .map_err(|f| f.at(u64::from(page), self.at(page)))?;
        Ok(Read::Frame)
    }

    fn rewind(&mut self) -> Result<(), FrameError> {
        self.raw = None;
        self.decoder = None;
        self.page = 0;
        self.done = false;
        Ok(())
    }

    fn describe(&self) -> String {
        format!("TIFF stack {}", self.path.display())
    }
}
