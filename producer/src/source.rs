//! The frame-source abstraction shared by file replay and the camera, and its error type.
//!
//! Error policy: an error that concerns one frame (a file that does not decode, a truncated
//! page, a camera buffer that is too short) is returned for that frame and the source goes
//! on with the next one on the following call; [`FrameError::is_fatal`] tells the few errors
//! after which the source cannot go on (recording missing, camera gone).

pub use shared::wire::now_ns;
use std::fmt;
use std::path::PathBuf;

/// Largest frame accepted, in pixels (64 Mpixel, 128 MiB of u16): a header claiming more is
/// rejected before anything is allocated.
pub const MAX_PIXELS: u64 = 64 * 1024 * 1024;

/// One decoded frame: `width x height` pixels, row-major without padding (stride = width).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// Significant bits: 8 for 8-bit files, 16 for 16-bit files (10/12-bit camera data in
    /// 16-bit containers are reported as 16, as ImageJ does), 10/12/16 for V4L2 Y10/Y12/Y16.
    pub bit_depth: u32,
    /// `width * height` values below `2^bit_depth`. The buffer is reused from frame to frame.
    pub pixels: Vec<u16>,
    /// Where the frame came from: the file, or `file, page N`, or `device #sequence`.
    pub name: String,
    /// Where in a replayed recording the frame is; `None` for a camera frame. The publisher
    /// writes its [`Display`](fmt::Display) (= `name`) into a good frame's header text.
    pub location: Option<Location>,
    /// Acquisition (camera) or read (replay) time, nanoseconds since the Unix epoch.
    pub timestamp_ns: u64,
    /// Frames the source lost just before this one (camera driver sequence gaps); the
    /// publisher advances its sequence by this many so phases stay right.
    pub skipped: u64,
}

/// What one [`FrameSource::read_into`] call produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Read {
    /// The frame buffer holds the next frame.
    Frame,
    /// The recording is over.
    End,
    /// No frame arrived yet (camera poll timeout); call again.
    Pending,
}

/// Where in a recording a frame is: the file and, for a multi-page TIFF, the 0-based page.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Location {
    pub file: PathBuf,
    pub page: Option<u32>,
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.page {
            Some(p) => write!(f, "{}, page {p}", self.file.display()),
            None => write!(f, "{}", self.file.display()),
        }
    }
}

/// Failures of a frame source. `index` is the 0-based frame index within the recording.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// The recording (file or directory) cannot be opened or listed. Fatal.
    #[error("cannot open recording {path}: {cause}")]
    OpenRecording {
        path: PathBuf,
        cause: std::io::Error,
    },
    /// The recording holds no frame file. Fatal.
    #[error("recording {path} holds no PNG or TIFF frames")]
    NoFrames { path: PathBuf },
    /// The frame's file could not be read.
    #[error("frame {index} ({at}): cannot read: {cause}")]
    Read {
        index: u64,
        at: Location,
        cause: std::io::Error,
    },
    /// The frame's data are corrupt or truncated.
    #[error("frame {index} ({at}): cannot decode: {reason}")]
    Decode {
        index: u64,
        at: Location,
        reason: String,
    },
    /// The frame is a valid image in a layout that cannot become a grey frame (see `files`).
    #[error("frame {index} ({at}): unsupported image: {reason}")]
    Unsupported {
        index: u64,
        at: Location,
        reason: String,
    },
    /// The header claims a size that is too large or that the file cannot hold.
    #[error("frame {index} ({at}): {width}x{height} pixels rejected: {reason}")]
    TooLarge {
        index: u64,
        at: Location,
        width: u32,
        height: u32,
        reason: String,
    },
    /// A failure of a device source (a camera): the message of the device module's own error
    /// type, which converts itself into this variant; `fatal` unless it concerns one buffer.
    #[error("{reason}")]
    Device { reason: String, fatal: bool },
    /// `--loop` on a source that cannot restart. Fatal.
    #[error("{what} cannot be replayed in a loop")]
    NotRewindable { what: String },
}

impl FrameError {
    /// The same error for the frame at `index` of the recording (a source that reads
    /// another, such as a folder of TIFF stacks, numbers the frames across its files).
    pub fn with_index(mut self, i: u64) -> Self {
        match &mut self {
            FrameError::Read { index, .. }
            | FrameError::Decode { index, .. }
            | FrameError::Unsupported { index, .. }
            | FrameError::TooLarge { index, .. } => *index = i,
            _ => {}
        }
        self
    }

    /// True when the source cannot deliver any further frame after this error.
    pub fn is_fatal(&self) -> bool {
        match self {
            FrameError::OpenRecording { .. }
            | FrameError::NoFrames { .. }
            | FrameError::NotRewindable { .. } => true,
            FrameError::Device { fatal, .. } => *fatal,
            FrameError::Read { .. }
            | FrameError::Decode { .. }
            | FrameError::Unsupported { .. }
            | FrameError::TooLarge { .. } => false,
        }
    }
}

/// A source of frames in input order: a replayed recording or a live camera.
pub trait FrameSource: std::fmt::Debug {
    /// Reads the next frame into `frame`, reusing its pixel buffer. An `Err` concerns one
    /// frame unless [`FrameError::is_fatal`]; the next call continues with the next frame.
    fn read_into(&mut self, frame: &mut Frame) -> Result<Read, FrameError>;

    /// Starts the recording again from its first frame (`--loop`).
    fn rewind(&mut self) -> Result<(), FrameError>;

    /// A live source (camera) paces itself and may drop frames; a replay does neither.
    fn is_live(&self) -> bool {
        false
    }

    /// Frame size known before the first frame (camera format), if any.
    fn size_hint(&self) -> Option<(u32, u32)> {
        None
    }

    /// What is being read, for log lines.
    fn describe(&self) -> String;

    /// Convenience: the next frame in a new buffer, `Ok(None)` at the end.
    fn next_frame(&mut self) -> Result<Option<Frame>, FrameError> {
        let mut frame = Frame::default();
        loop {
            match self.read_into(&mut frame)? {
                Read::Frame => return Ok(Some(frame)),
                Read::End => return Ok(None),
                Read::Pending => continue,
            }
        }
    }
}
