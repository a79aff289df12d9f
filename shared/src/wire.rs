//! Shared-memory message types. Every type here is `#[repr(C)]`, holds no pointer, `Vec`
//! or `String`, and is sent by iceoryx2 without serialisation.
//!
//! Text (a bad frame's reason) travels as a fixed, NUL-padded UTF-8 byte array; use
//! [`set_text`] and [`text`] to write and read it.

use iceoryx2::prelude::ZeroCopySend;

/// Version of this wire format. A receiver refuses messages of another version.
pub const FORMAT_VERSION: u32 = 5;

/// Length of the fixed text field carried by messages (bytes, UTF-8, NUL padded).
pub const TEXT_LEN: usize = 160;

/// The text of an end-of-stream [`EstimateMsg`] when the run was interrupted by a signal
/// (an empty text means a complete run; any other text names a failure upstream).
pub const INTERRUPTED: &str = "interrupted";

/// Maximum number of harmonics carried by one [`HarmonicsMsg`].
pub const MAX_HARMONICS: usize = 8;

/// Frame flags.
pub mod flags {
    /// The last message of a stream: no pixels follow; the sequence is the frame count.
    pub const END_OF_STREAM: u32 = 1 << 0;
    /// The frame could not be read or is invalid; `text` says why, the slice is empty.
    pub const BAD_FRAME: u32 = 1 << 1;
    /// Frames before this one were dropped (live camera, drop-oldest); `dropped` counts them.
    pub const GAP: u32 = 1 << 2;
}

/// Now, nanoseconds since the Unix epoch: the clock of [`FrameHeader::timestamp_ns`] and
/// [`EstimateMsg::capture_ns`], shared by every process (0 if the clock is before 1970).
pub fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// Header of one frame. The pixels follow as the sample's `[u16]` payload, row-major,
/// `stride` pixels per row, values in `0..2^bit_depth`.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("MvFrameHeader")]
#[repr(C)]
pub struct FrameHeader {
    pub format_version: u32,
    /// Bit set of [`flags`].
    pub flags: u32,
    /// Identifies one run of a pipeline; every process of the run uses the same id.
    pub run_id: u64,
    /// 0-based frame index in input order (rows of `rotation.csv` are keyed by it).
    pub sequence: u64,
    /// Strobe cycle of this frame (sequence / phases for replay).
    pub cycle: u64,
    /// Strobe phase `0..phases`.
    pub phase: u32,
    /// Phases per drive cycle (1 = a non-periodic recording).
    pub phases: u32,
    pub width: u32,
    pub height: u32,
    /// Pixels per row in the payload (>= width).
    pub stride: u32,
    /// Significant bits of each pixel (8, 10, 12, 14 or 16).
    pub bit_depth: u32,
    /// Capture time, nanoseconds since the Unix epoch: the V4L2 buffer's timestamp for a
    /// camera, the time the frame was due for paced replay (`fps`), the time it was read
    /// for unpaced replay.
    pub timestamp_ns: u64,
    /// Frames lost before this one (with [`flags::GAP`]).
    pub dropped: u64,
    /// Why a frame is bad (with [`flags::BAD_FRAME`]): names the file and the reason.
    pub text: [u8; TEXT_LEN],
}

impl Default for FrameHeader {
    fn default() -> Self {
        Self {
            format_version: FORMAT_VERSION,
            flags: 0,
            run_id: 0,
            sequence: 0,
            cycle: 0,
            phase: 0,
            phases: 1,
            width: 0,
            height: 0,
            stride: 0,
            bit_depth: 16,
            timestamp_ns: 0,
            dropped: 0,
            text: [0; TEXT_LEN],
        }
    }
}

impl FrameHeader {
    pub fn is_end(&self) -> bool {
        self.flags & flags::END_OF_STREAM != 0
    }
    pub fn is_bad(&self) -> bool {
        self.flags & flags::BAD_FRAME != 0
    }
    /// Number of payload pixels this header describes.
    pub fn pixel_count(&self) -> usize {
        if self.is_end() || self.is_bad() {
            0
        } else {
            self.stride as usize * self.height as usize
        }
    }
}

/// Status of one frame's estimate. The numeric codes are part of the wire format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Status {
    /// Measured and trusted.
    Ok = 0,
    /// The producer could not read the frame (see text).
    BadFrame = 1,
    /// The frame does not match the run (size, bit depth) or is blank/saturated.
    Invalid = 2,
    /// The coarse stage or the fine iteration did not converge.
    NotConverged = 3,
    /// Too few ROIs left after outlier rejection, or residuals too large to trust.
    Untrusted = 4,
    /// The frame was lost in transport (counted gap).
    Dropped = 5,
    /// The structure is periodic and the estimate could be off by a whole period (another
    /// period fits the frame about as well, or the pose jumped by one period against the
    /// same phase of the previous cycle); the reason says which. Never `ok`.
    Ambiguous = 6,
}

impl Status {
    pub fn from_code(code: u32) -> Self {
        match code {
            0 => Self::Ok,
            1 => Self::BadFrame,
            2 => Self::Invalid,
            3 => Self::NotConverged,
            5 => Self::Dropped,
            6 => Self::Ambiguous,
            _ => Self::Untrusted,
        }
    }
    /// The word written in the `status` column of `rotation.csv`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Ok => "ok",
            Self::BadFrame => "bad_frame",
            Self::Invalid => "invalid",
            Self::NotConverged => "not_converged",
            Self::Untrusted => "untrusted",
            Self::Dropped => "dropped",
            Self::Ambiguous => "ambiguous",
        }
    }
}

/// Kind of an [`EstimateMsg`].
pub mod estimate_kind {
    /// The estimate of one frame.
    pub const FRAME: u32 = 0;
    /// The last message: `sequence` holds the number of frames seen.
    pub const END_OF_STREAM: u32 = 1;
}

/// Rotation estimate of one frame relative to frame 0. Angles in degrees (counter-clockwise
/// on screen is positive), translations in pixels of the reference point.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("MvEstimateMsg")]
#[repr(C)]
pub struct EstimateMsg {
    pub format_version: u32,
    /// One of [`estimate_kind`].
    pub kind: u32,
    pub run_id: u64,
    pub sequence: u64,
    pub cycle: u64,
    pub phase: u32,
    pub phases: u32,
    /// [`Status`] code.
    pub status: u32,
    /// ROIs used in the fit / rejected as outliers.
    pub rois_used: u32,
    pub rois_rejected: u32,
    /// Fine-stage iterations.
    pub iterations: u32,
    /// Primary estimate (exact weighted rigid fit), NaN when the status is not ok.
    pub angle_deg: f64,
    pub angle_se_deg: f64,
    pub tx_px: f64,
    pub ty_px: f64,
    pub rms_px: f64,
    /// Thesis estimators on the same ROI translations.
    pub angle_lsq_deg: f64,
    pub angle_wlsq_deg: f64,
    pub angle_pairs_deg: f64,
    pub angle_pairs_se_deg: f64,
    pub angle_pairs_w_deg: f64,
    pub angle_pairs_w_se_deg: f64,
    /// Estimator time for this frame, microseconds.
    pub compute_us: f64,
    /// Frames the estimator lost before this one (counted gap).
    pub dropped_before: u64,
    /// Of those, the ones the source itself lost (a camera's sequence gap, a file missing
    /// from a replayed folder's numbering: [`FrameHeader::dropped`]); the rest were lost
    /// in transport.
    pub lost_at_source: u64,
    /// The frame's capture time ([`FrameHeader::timestamp_ns`]), ns since the Unix epoch;
    /// 0 = unknown. The sink's `latency_ms` is measured from it.
    pub capture_ns: u64,
    pub text: [u8; TEXT_LEN],
}

impl Default for EstimateMsg {
    fn default() -> Self {
        Self {
            format_version: FORMAT_VERSION,
            kind: estimate_kind::FRAME,
            run_id: 0,
            sequence: 0,
            cycle: 0,
            phase: 0,
            phases: 1,
            status: Status::Ok as u32,
            rois_used: 0,
            rois_rejected: 0,
            iterations: 0,
            angle_deg: f64::NAN,
            angle_se_deg: f64::NAN,
            tx_px: f64::NAN,
            ty_px: f64::NAN,
            rms_px: f64::NAN,
            angle_lsq_deg: f64::NAN,
            angle_wlsq_deg: f64::NAN,
            angle_pairs_deg: f64::NAN,
            angle_pairs_se_deg: f64::NAN,
            angle_pairs_w_deg: f64::NAN,
            angle_pairs_w_se_deg: f64::NAN,
            compute_us: 0.0,
            dropped_before: 0,
            lost_at_source: 0,
            capture_ns: 0,
            text: [0; TEXT_LEN],
        }
    }
}

/// Kind of a [`HarmonicsMsg`].
pub mod harmonics_kind {
    /// The harmonics of one completed cycle.
    pub const CYCLE: u32 = 0;
    /// The running estimate over the last `window_cycles` cycles.
    pub const WINDOW: u32 = 1;
}

/// Harmonics of one cycle (or of the running window): peak-to-peak amplitude and phase per
/// harmonic k = 1..=count, with their standard errors: the whole one (`pp_se_deg`,
/// `phase_se_deg`: propagated, widened by the ROI jackknife and, the p-p, by the static
/// layer's scale uncertainty `scale_se`, see `estimator::cycle`) and
/// the part that varies from cycle to cycle (`*_noise_se_deg`: propagated from the frames'
/// SEs), which is what a change between cycles is measured against.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("MvHarmonicsMsg")]
#[repr(C)]
pub struct HarmonicsMsg {
    pub format_version: u32,
    /// One of [`harmonics_kind`].
    pub kind: u32,
    pub run_id: u64,
    pub cycle: u64,
    /// Cycles that went into this result (1 for a cycle, up to W for the window).
    pub window_cycles: u32,
    pub phases: u32,
    /// Number of valid harmonics in the arrays (index 0 is harmonic 1).
    pub count: u32,
    pub _reserved: u32,
    pub pp_deg: [f64; MAX_HARMONICS],
    pub pp_se_deg: [f64; MAX_HARMONICS],
    pub phase_deg: [f64; MAX_HARMONICS],
    pub phase_se_deg: [f64; MAX_HARMONICS],
    pub pp_noise_se_deg: [f64; MAX_HARMONICS],
    pub phase_noise_se_deg: [f64; MAX_HARMONICS],
    /// Mean angle over the cycle (DC term), degrees.
    pub mean_deg: f64,
    /// The static layer's relative uncertainty of the motion's scale that `pp_se_deg`
    /// includes (`estimator::plan::FrameEstimator::scale_se`; 0 without a learnt layer).
    pub scale_se: f64,
}

impl Default for HarmonicsMsg {
    fn default() -> Self {
        Self {
            format_version: FORMAT_VERSION,
            kind: harmonics_kind::CYCLE,
            run_id: 0,
            cycle: 0,
            window_cycles: 1,
            phases: 1,
            count: 0,
            _reserved: 0,
            pp_deg: [f64::NAN; MAX_HARMONICS],
            pp_se_deg: [f64::NAN; MAX_HARMONICS],
            phase_deg: [f64::NAN; MAX_HARMONICS],
            phase_se_deg: [f64::NAN; MAX_HARMONICS],
            pp_noise_se_deg: [f64::NAN; MAX_HARMONICS],
            phase_noise_se_deg: [f64::NAN; MAX_HARMONICS],
            mean_deg: f64::NAN,
            scale_se: 0.0,
        }
    }
}

/// Most ROIs a [`RoiStateMsg`] carries (a layout with more sends the first ones).
pub const MAX_ROI_STATE: usize = 1024;

/// One ROI in a [`RoiStateMsg`]: its square in frame 0 and its latest fit.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
pub struct RoiState {
    pub x: u32,
    pub y: u32,
    pub w: u32,
    pub h: u32,
    /// sigma_f of the ROI in the background image (1 without background), DN.
    pub sigma_f: f32,
    /// Residual of the ROI's translation about the frame's rigid fit, px (NaN = not
    /// measured in that frame).
    pub residual_px: f32,
    /// Translation of the ROI's centre in that frame, px (NaN = not measured).
    pub dx_px: f32,
    pub dy_px: f32,
    /// 1 = used by the rigid fit, 0 = rejected or not measured.
    pub used: u32,
    pub _reserved: u32,
}

/// The ROI layout with each ROI's latest residual: sent by the estimator once after frame 0
/// and then at most a few times per second, for displays (live view, report). Lossy on
/// purpose (safe overflow): a slow display never slows the pipeline.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("MvRoiStateMsg")]
#[repr(C)]
pub struct RoiStateMsg {
    pub format_version: u32,
    /// ROIs in `rois` (<= [`MAX_ROI_STATE`]).
    pub count: u32,
    pub run_id: u64,
    /// The frame the residuals are from.
    pub sequence: u64,
    pub width: u32,
    pub height: u32,
    /// That frame's rigid fit: angle (degrees) and translation of the reference point (px);
    /// NaN when the frame was not measured.
    pub angle_deg: f64,
    pub tx_px: f64,
    pub ty_px: f64,
    pub rois: [RoiState; MAX_ROI_STATE],
}

impl Default for RoiStateMsg {
    fn default() -> Self {
        Self {
            format_version: FORMAT_VERSION,
            count: 0,
            run_id: 0,
            sequence: 0,
            width: 0,
            height: 0,
            angle_deg: f64::NAN,
            tx_px: f64::NAN,
            ty_px: f64::NAN,
            rois: [RoiState::default(); MAX_ROI_STATE],
        }
    }
}

/// Roles of the processes of a pipeline, as carried by [`HeartbeatMsg::role`].
pub mod role {
    pub const PRODUCER: u32 = 0;
    pub const ESTIMATOR: u32 = 1;
    pub const SINK: u32 = 2;
    /// The live view (`mv-view`), when the run has one.
    pub const VIEW: u32 = 3;
    /// Number of roles (array size for per-role bookkeeping).
    pub const COUNT: usize = 4;
    /// The process name of a role.
    pub fn name(role: u32) -> &'static str {
        match role {
            PRODUCER => "mv-producer",
            ESTIMATOR => "mv-estimator",
            SINK => "mv-sink",
            VIEW => "mv-view",
            _ => "unknown process",
        }
    }
}

/// "This process's loop is still turning": sent by every process of a pipeline from each of
/// its loops, waits included, at most every [`crate::services::HEARTBEAT_EVERY`]. A process
/// that stops beating while it runs is stuck (stopped, deadlocked, spinning in one frame).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("MvHeartbeatMsg")]
#[repr(C)]
pub struct HeartbeatMsg {
    pub format_version: u32,
    /// One of [`role`].
    pub role: u32,
    pub run_id: u64,
    /// Beats sent so far by this process.
    pub beats: u64,
}

/// Writes `s` into a fixed text field, truncated at a character boundary, NUL padded.
pub fn set_text(field: &mut [u8; TEXT_LEN], s: &str) {
    field.fill(0);
    let mut end = s.len().min(TEXT_LEN);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    field[..end].copy_from_slice(&s.as_bytes()[..end]);
}

/// Reads a fixed text field written by [`set_text`].
pub fn text(field: &[u8; TEXT_LEN]) -> String {
    let end = field.iter().position(|&b| b == 0).unwrap_or(TEXT_LEN);
    String::from_utf8_lossy(&field[..end]).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_round_trips_and_truncates_at_char_boundary() {
        let mut f = [0u8; TEXT_LEN];
        set_text(&mut f, "frame 3: truncated PNG");
        assert_eq!(text(&f), "frame 3: truncated PNG");
        let long = "é".repeat(200); // 2 bytes each
        set_text(&mut f, &long);
        let back = text(&f);
        assert_eq!(back.len(), TEXT_LEN); // 160 is even: 80 whole characters
        assert!(back.chars().all(|c| c == 'é'));
    }

    #[test]
    fn status_codes_round_trip() {
        for s in [
            Status::Ok,
            Status::BadFrame,
            Status::Invalid,
            Status::NotConverged,
            Status::Untrusted,
            Status::Dropped,
            Status::Ambiguous,
        ] {
            assert_eq!(Status::from_code(s as u32), s);
        }
    }

    #[test]
    fn pixel_count_is_zero_for_control_messages() {
        let mut h = FrameHeader {
            width: 4,
            height: 3,
            stride: 5,
            ..Default::default()
        };
        assert_eq!(h.pixel_count(), 15);
        h.flags = flags::END_OF_STREAM;
        assert_eq!(h.pixel_count(), 0);
    }
}
