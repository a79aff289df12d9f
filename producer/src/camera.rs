//! Live frames from a V4L2 camera (`v4l` crate, mmap streaming).
//!
//! Opening always queries the capabilities: `Device::with_path("/dev/null")` succeeds and
//! only `VIDIOC_QUERYCAP` tells that it is no camera. The device must offer video capture
//! and streaming; the current pixel format is kept if it is GREY, Y10, Y12 or Y16, otherwise
//! those are requested in that order (same size). Buffers are converted by
//! [`convert_buffer`], a pure function that honours `bytesused` and the line stride.
//!
//! Phase tagging of camera frames happens in the publisher:
//! `phase = (index + phase_offset) mod phases`, `cycle = (index + phase_offset) / phases`,
//! where `index` counts exposures from the first frame, including frames the driver lost
//! (its buffer sequence numbers have gaps; see [`crate::source::Frame::skipped`]).

use crate::source::{Frame, FrameError, FrameSource, MAX_PIXELS, Read, now_ns};
use std::path::{Path, PathBuf};
use std::time::Duration;
use v4l::buffer::Type;
use v4l::capability::Flags as CapFlags;
use v4l::io::mmap::Stream;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;
use v4l::{Device, FourCC};

/// Accepted pixel formats, in order of preference when the current one is not accepted.
pub const FORMATS: [[u8; 4]; 4] = [*b"GREY", *b"Y16 ", *b"Y12 ", *b"Y10 "];

/// mmap buffers queued in the driver.
const BUFFERS: u32 = 4;
/// Poll timeout of one dequeue; the caller gets [`Read::Pending`] and can check for shutdown.
const POLL_TIMEOUT: Duration = Duration::from_millis(500);

/// Why a camera buffer cannot be turned into a frame.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConvertError {
    #[error("unsupported pixel format {0:?} (need GREY, Y10, Y12 or Y16)")]
    Format(String),
    #[error("empty or too large frame size {width}x{height}")]
    Size { width: u32, height: u32 },
    #[error("bytesperline {bytesperline} is below the {min} bytes of a {width}-pixel row")]
    Stride {
        bytesperline: u32,
        min: u64,
        width: u32,
    },
    #[error("buffer holds {len} bytes, a {width}x{height} frame needs {need}")]
    Short {
        len: usize,
        need: u64,
        width: u32,
        height: u32,
    },
}

/// Camera failures; each names the device.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("cannot open camera {device}: {cause}")]
    Open {
        device: PathBuf,
        cause: std::io::Error,
    },
    #[error("{device} is not a V4L2 video device (VIDIOC_QUERYCAP failed: {cause})")]
    NotV4l2 {
        device: PathBuf,
        cause: std::io::Error,
    },
    #[error("camera {device} ({card}) lacks {missing} (has {caps})")]
    MissingCapability {
        device: PathBuf,
        card: String,
        missing: String,
        caps: String,
    },
    #[error("camera {device}: no accepted pixel format (GREY, Y10, Y12, Y16); {detail}")]
    Format { device: PathBuf, detail: String },
    #[error("camera {device}: streaming failed: {cause}")]
    Stream {
        device: PathBuf,
        cause: std::io::Error,
    },
    /// One buffer could not be converted (a bad frame, not fatal).
    #[error("camera {device}, buffer #{sequence}: {cause}")]
    Convert {
        device: PathBuf,
        sequence: u32,
        cause: ConvertError,
    },
}

impl CameraError {
    /// Only a bad buffer lets the stream go on.
    pub fn is_fatal(&self) -> bool {
        !matches!(self, CameraError::Convert { .. })
    }
}

/// A camera failure as a frame-source failure: same message, same fatality (the source
/// abstraction knows nothing of V4L2).
impl From<CameraError> for FrameError {
    fn from(e: CameraError) -> Self {
        FrameError::Device {
            reason: e.to_string(),
            fatal: e.is_fatal(),
        }
    }
}

fn fourcc_name(f: &[u8; 4]) -> String {
    String::from_utf8_lossy(f).trim_end().to_string()
}

/// Converts one V4L2 buffer to `width * height` pixels in `out` (row padding removed) and
/// returns the bit depth.
///
/// - `GREY`: 8-bit, one byte per pixel -> depth 8;
/// - `Y10 `, `Y12 `, `Y16 `: little-endian 16-bit containers -> depth 10, 12, 16; values
///   are masked to the depth (the padding bits are zero by the V4L2 spec).
///
/// `bytesperline` 0 means tightly packed. `data` is the used part of the buffer
/// (`bytesused`); it must hold `bytesperline * (height - 1)` plus one unpadded row.
pub fn convert_buffer(
    fourcc: [u8; 4],
    width: u32,
    height: u32,
    bytesperline: u32,
    data: &[u8],
    out: &mut Vec<u16>,
) -> Result<u32, ConvertError> {
    let (bpp, depth): (u64, u32) = match &fourcc {
        b"GREY" => (1, 8),
        b"Y10 " => (2, 10),
        b"Y12 " => (2, 12),
        b"Y16 " => (2, 16),
        other => return Err(ConvertError::Format(fourcc_name(other))),
    };
    let n = u64::from(width) * u64::from(height);
    if n == 0 || n > MAX_PIXELS {
        return Err(ConvertError::Size { width, height });
    }
    let row = u64::from(width) * bpp;
    let stride = if bytesperline == 0 {
        row
    } else {
        u64::from(bytesperline)
    };
    if stride < row {
        return Err(ConvertError::Stride {
            bytesperline,
            min: row,
            width,
        });
    }
    let need = stride * u64::from(height - 1) + row;
    if (data.len() as u64) < need {
        return Err(ConvertError::Short {
            len: data.len(),
            need,
            width,
            height,
        });
    }
    let (row, stride) = (row as usize, stride as usize);
    out.clear();
    out.reserve(n as usize);
    let mask: u16 = if depth == 16 {
        u16::MAX
    } else {
        (1u16 << depth) - 1
    };
    for y in 0..height as usize {
        let line = &data[y * stride..y * stride + row];
        if bpp == 1 {
            out.extend(line.iter().map(|&b| u16::from(b)));
        } else {
            out.extend(
                line.chunks_exact(2)
                    .map(|c| u16::from_le_bytes([c[0], c[1]]) & mask),
            );
        }
    }
    Ok(depth)
}

/// A streaming V4L2 capture device.
pub struct CameraSource {
    device: PathBuf,
    // `stream` borrows nothing from `dev` (it holds the device handle), but is declared
    // first so it is dropped (STREAMOFF, unmap) before the device is closed.
    stream: Stream<'static>,
    _dev: Device,
    fourcc: [u8; 4],
    width: u32,
    height: u32,
    bytesperline: u32,
    last_sequence: Option<u32>,
    card: String,
}

impl std::fmt::Debug for CameraSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraSource")
            .field("device", &self.device)
            .field("card", &self.card)
            .field("format", &fourcc_name(&self.fourcc))
            .field("size", &(self.width, self.height))
            .finish()
    }
}

impl CameraSource {
    /// Opens `device`, checks it is a streaming capture device, negotiates a grey format and
    /// maps the buffers. Never panics on non-camera paths.
    pub fn open(device: &Path) -> Result<Self, CameraError> {
        let path = device.to_path_buf();
        let dev = Device::with_path(device).map_err(|cause| CameraError::Open {
            device: path.clone(),
            cause,
        })?;
        let caps = dev.query_caps().map_err(|cause| CameraError::NotV4l2 {
            device: path.clone(),
            cause,
        })?;
        let mut missing = Vec::new();
        if !caps.capabilities.contains(CapFlags::VIDEO_CAPTURE) {
            missing.push("VIDEO_CAPTURE");
        }
        if !caps.capabilities.contains(CapFlags::STREAMING) {
            missing.push("STREAMING");
        }
        if !missing.is_empty() {
            return Err(CameraError::MissingCapability {
                device: path,
                card: caps.card,
                missing: missing.join(" + "),
                caps: caps.capabilities.to_string(),
            });
        }
        let fmt_err = |detail: String| CameraError::Format {
            device: path.clone(),
            detail,
        };
        let mut fmt = dev
            .format()
            .map_err(|e| fmt_err(format!("VIDIOC_G_FMT failed: {e}")))?;
        if !FORMATS.contains(&fmt.fourcc.repr) {
            let mut tried = Vec::new();
            let mut chosen = None;
            for f in FORMATS {
                let want = v4l::Format::new(fmt.width, fmt.height, FourCC::new(&f));
                match dev.set_format(&want) {
                    Ok(got) if FORMATS.contains(&got.fourcc.repr) => {
                        chosen = Some(got);
                        break;
                    }
                    Ok(got) => tried.push(format!(
                        "{} -> {}",
                        fourcc_name(&f),
                        fourcc_name(&got.fourcc.repr)
                    )),
                    Err(e) => tried.push(format!("{}: {e}", fourcc_name(&f))),
                }
            }
            fmt = chosen.ok_or_else(|| {
                fmt_err(format!(
                    "current {}, tried {}",
                    fourcc_name(&fmt.fourcc.repr),
                    tried.join(", ")
                ))
            })?;
        }
        if u64::from(fmt.width) * u64::from(fmt.height) == 0
            || u64::from(fmt.width) * u64::from(fmt.height) > MAX_PIXELS
        {
            return Err(fmt_err(format!("frame size {}x{}", fmt.width, fmt.height)));
        }
        let mut stream =
            Stream::with_buffers(&dev, Type::VideoCapture, BUFFERS).map_err(|cause| {
                CameraError::Stream {
                    device: path.clone(),
                    cause,
                }
            })?;
        stream.set_timeout(POLL_TIMEOUT);
        Ok(Self {
            device: path,
            stream,
            _dev: dev,
            fourcc: fmt.fourcc.repr,
            width: fmt.width,
            height: fmt.height,
            bytesperline: fmt.stride,
            last_sequence: None,
            card: caps.card,
        })
    }
}

impl FrameSource for CameraSource {
    fn read_into(&mut self, frame: &mut Frame) -> Result<Read, FrameError> {
        let (data, meta) = match CaptureStream::next(&mut self.stream) {
            Ok(v) => v,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => return Ok(Read::Pending),
            Err(cause) => {
                return Err(CameraError::Stream {
                    device: self.device.clone(),
                    cause,
                }
                .into());
            }
        };
        let used = (meta.bytesused as usize).min(data.len());
        let sequence = meta.sequence;
        frame.timestamp_ns = capture_time_ns(meta.timestamp);
        frame.skipped = match self.last_sequence {
            Some(last) => skipped_between(last, sequence).unwrap_or_else(|| {
                tracing::warn!(
                    "{}: the buffer sequence went back from {last} to {sequence} (a driver \
                     restart?): how many frames were lost there is not known, and the strobe \
                     phases may have slipped",
                    self.device.display()
                );
                0
            }),
            None => 0,
        };
        self.last_sequence = Some(sequence);
        frame.name = format!("{} #{sequence}", self.device.display());
        frame.location = None;
        let depth = convert_buffer(
            self.fourcc,
            self.width,
            self.height,
            self.bytesperline,
            &data[..used],
            &mut frame.pixels,
        )
        .map_err(|cause| CameraError::Convert {
            device: self.device.clone(),
            sequence,
            cause,
        })?;
        frame.width = self.width;
        frame.height = self.height;
        frame.bit_depth = depth;
        Ok(Read::Frame)
    }

    fn rewind(&mut self) -> Result<(), FrameError> {
        Err(FrameError::NotRewindable {
            what: format!("camera {}", self.device.display()),
        })
    }

    fn is_live(&self) -> bool {
        true
    }

    fn size_hint(&self) -> Option<(u32, u32)> {
        Some((self.width, self.height))
    }

    fn describe(&self) -> String {
        format!(
            "camera {} ({}, {} {}x{})",
            self.device.display(),
            self.card,
            fourcc_name(&self.fourcc),
            self.width,
            self.height
        )
    }
}
/// The frames the camera lost between buffers numbered `last` and `sequence` (V4L2's u32
/// sequence, which wraps around); None when the number went back or repeated (a driver
/// that restarted its count), where the loss is not known. A step of more than 2^31 is a
/// step back: that many frames are weeks of a fast camera.
fn skipped_between(last: u32, sequence: u32) -> Option<u64> {
    let step = sequence.wrapping_sub(last);
    (step != 0 && step <= u32::MAX / 2).then(|| u64::from(step - 1))
}

/// The capture time of a V4L2 buffer on the wall clock of the other timestamps (ns since
/// the Unix epoch). Drivers stamp buffers on CLOCK_MONOTONIC (UVC and most others, flag
/// `V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC`), so the stamp's age on that clock is taken from now.
fn capture_time_ns(ts: v4l::Timestamp) -> u64 {
    let mono = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    let mono_ns = mono.tv_sec as i128 * 1_000_000_000 + mono.tv_nsec as i128;
    let stamp_ns = ts.sec as i128 * 1_000_000_000 + ts.usec as i128 * 1_000;
    wall_time_of(stamp_ns, mono_ns, now_ns())
}

/// A monotonic-clock stamp `stamp_ns` as wall time, given both clocks now; `wall_now_ns`
/// itself when the stamp is missing (0), in the future, or older than 10 s (a driver that
/// stamps on another clock): then the dequeue time is the best capture time there is.
fn wall_time_of(stamp_ns: i128, mono_now_ns: i128, wall_now_ns: u64) -> u64 {
    let age = mono_now_ns - stamp_ns;
    if stamp_ns <= 0 || !(0..=10_000_000_000).contains(&age) {
        return wall_now_ns;
    }
    wall_now_ns.saturating_sub(age as u64)
}

#[cfg(test)]
mod tests {
    use super::{skipped_between, wall_time_of};

    #[test]
    fn lost_frames_follow_the_sequence_across_its_wrap_but_not_back() {
        assert_eq!(skipped_between(7, 8), Some(0));
        assert_eq!(skipped_between(7, 10), Some(2));
        // u32 wraps around: MAX, 0 is the next buffer; MAX - 1, 1 lost two
        assert_eq!(skipped_between(u32::MAX, 0), Some(0));
        assert_eq!(skipped_between(u32::MAX - 1, 1), Some(2));
        // a count that restarted or repeated: not 4e9 lost frames (which shifted every
        // later frame's phase), unknown
        assert_eq!(skipped_between(1000, 0), None);
        assert_eq!(skipped_between(1000, 999), None);
        assert_eq!(skipped_between(1000, 1000), None);
    }

    #[test]
    fn a_monotonic_stamp_becomes_wall_time_by_its_age() {
        let wall = 1_700_000_000_000_000_000u64;
        // stamped 3 ms ago on the monotonic clock
        assert_eq!(
            wall_time_of(5_000_000_000, 5_003_000_000, wall),
            wall - 3_000_000
        );
        // missing, in the future, or on another clock: the dequeue time
        assert_eq!(wall_time_of(0, 5_000_000_000, wall), wall);
        assert_eq!(wall_time_of(6_000_000_000, 5_000_000_000, wall), wall);
        assert_eq!(wall_time_of(1_000, 50_000_000_000, wall), wall);
    }
}
