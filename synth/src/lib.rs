//! Synthetic strobed-microscope recordings with known truth.
//!
//! A perforated MEMS shuttle plate with comb fingers rotates about a pivot (possibly outside
//! the frame) over a darker substrate, and is imaged through a microscope (Gaussian PSF of
//! NA 0.4 at 550 nm) onto a 10-bit camera with fixed-pattern and temporal noise. Every frame
//! is rendered analytically from the scene at the inverse-mapped coordinates (products of
//! erf differences, see `scene.rs`), never by resampling another image, so sub-pixel motion
//! is exact and estimator bias can be measured against the truth.
//!
//! Conventions (the public contract): pixel (row r, col c) is centred at `x = c, y = r`,
//! x right, y down; angles are counter-clockwise on screen; frame 0 is the reference
//! (angle 0, no shift); the truth is each frame's rotation and the translation of the image
//! centre `((W-1)/2, (H-1)/2)` relative to frame 0 (see [`Pose`]).
//!
//! Layout: `config.rs` (parameters), `scenario.rs` (poses and analytic truth), `scene.rs`
//! (optical image), `camera.rs` (fixed-pattern noise, shot/read noise, 10 bits),
//! `write.rs` (PNG / TIFF / CSV / JSON output), `rng.rs` (seeded streams).
//!
//! ```no_run
//! use synth::{Format, Recording, Scenario, SynthConfig};
//! let cfg = SynthConfig { scenario: Scenario::calibration(), ..SynthConfig::default() };
//! let rec = Recording::new(cfg).unwrap();
//! let frame0: Vec<u16> = rec.render_frame(0);
//! rec.write("out/calibration".as_ref(), Format::Both).unwrap();
//! ```

mod camera;
mod config;
mod rng;
mod scenario;
mod scene;
mod write;

#[cfg(test)]
mod tests;

use std::path::PathBuf;

use rand::Rng;
use rand::rngs::StdRng;
use rand_distr::StandardNormal;

pub use camera::MAX_DN;
pub use config::{CameraParams, SceneParams, SynthConfig};
pub use scenario::{CALIBRATION_ANGLES_DEG, FrameTruth, HarmonicTruth, Pose, Scenario, Waveform};
pub use write::Format;

use camera::Camera;
use rng::{STREAM_BACKGROUND, STREAM_FRAME0, STREAM_STROBE0, stream};
use scene::Scene;

/// Why a recording could not be made or written. Rendering itself cannot fail.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// A parameter is out of range.
    #[error("invalid synthetic recording config: {0}")]
    InvalidConfig(String),
    /// Creating a folder or file failed.
    #[error("cannot write {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Encoding a PNG failed.
    #[error("cannot write image {path}: {source}")]
    Image {
        path: PathBuf,
        source: ::image::ImageError,
    },
    /// Encoding the TIFF stack failed.
    #[error("cannot write TIFF stack {path}: {source}")]
    Tiff {
        path: PathBuf,
        source: tiff::TiffError,
    },
    /// Writing a CSV file failed.
    #[error("cannot write CSV {path}: {source}")]
    Csv { path: PathBuf, source: csv::Error },
    /// Writing `scene.json` failed.
    #[error("cannot write JSON {path}: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
}

/// A synthetic recording: renders any frame on demand (frames are never all held in memory).
pub struct Recording {
    cfg: SynthConfig,
    scene: Scene,
    camera: Camera,
    pivot: [f64; 2],
}

impl Recording {
    /// Builds the scene and camera (texture, specks, gain map) from `cfg`.
    pub fn new(cfg: SynthConfig) -> Result<Recording, SynthError> {
        cfg.validate().map_err(SynthError::InvalidConfig)?;
        let scene = Scene::new(&cfg);
        let camera = Camera::new(&cfg);
        let pf = cfg.scene.pivot_frac;
        let pivot = [pf[0] * f64::from(cfg.width), pf[1] * f64::from(cfg.height)];
        Ok(Recording {
            cfg,
            scene,
            camera,
            pivot,
        })
    }

    /// The configuration this recording was built from.
    pub fn config(&self) -> &SynthConfig {
        &self.cfg
    }

    /// Frame width, pixels.
    pub fn width(&self) -> usize {
        self.cfg.width as usize
    }

    /// Frame height, pixels.
    pub fn height(&self) -> usize {
        self.cfg.height as usize
    }

    /// The reference point of the truth translation: `((W-1)/2, (H-1)/2)`.
    pub fn centre(&self) -> [f64; 2] {
        self.scene.centre()
    }

    /// The pivot of the scenario's rotation, pixels (may lie outside the frame).
    pub fn pivot(&self) -> [f64; 2] {
        self.pivot
    }

    /// The plate outline rectangle `[x0, y0, x1, y1]` in frame 0, pixels (without fingers).
    pub fn plate_rect(&self) -> [f64; 4] {
        self.scene.geom.plate_rect()
    }

    /// PSF Gaussian sigma, pixels.
    pub fn psf_sigma_px(&self) -> f64 {
        self.cfg.scene.psf_sigma_px()
    }

    /// Number of frames.
    pub fn frame_count(&self) -> usize {
        self.cfg.scenario.frame_count()
    }

    /// The truth of frame `i` (motion relative to frame 0).
    ///
    /// # Panics
    /// If `i >= frame_count()`.
    pub fn truth(&self, i: usize) -> FrameTruth {
        assert!(
            i < self.frame_count(),
            "frame {i} of {}",
            self.frame_count()
        );
        let sc = &self.cfg.scenario;
        let (m, m0) = (sc.motion(i), sc.motion(0));
        // Frame 0's drift is 0 in every scenario, so the relative motion is the rotation by
        // the angle difference about the pivot followed by the drift.
        let pose = Pose::about_pivot(
            m.angle_deg - m0.angle_deg,
            self.pivot,
            [m.drift[0] - m0.drift[0], m.drift[1] - m0.drift[1]],
            self.centre(),
        );
        FrameTruth {
            frame: i as u32,
            phase: m.phase,
            cycle: m.cycle,
            angle_deg: pose.angle_deg,
            tx_px: pose.tx_px,
            ty_px: pose.ty_px,
        }
    }

    /// The rigid motion of frame `i` relative to frame 0.
    ///
    /// # Panics
    /// If `i >= frame_count()`.
    pub fn pose(&self, i: usize) -> Pose {
        self.truth(i).pose()
    }

    /// The truth of every frame (the rows of `truth.csv`).
    pub fn truth_rows(&self) -> Vec<FrameTruth> {
        (0..self.frame_count()).map(|i| self.truth(i)).collect()
    }

    /// True p-p and phase of angle harmonics 1..3 per cycle, from the analytic model (the
    /// rows of `truth_harmonics.csv`; empty for the non-periodic stage scenarios).
    pub fn truth_harmonics(&self) -> Vec<HarmonicTruth> {
        self.cfg.scenario.harmonics()
    }

    /// Renders frame `i` as the camera records it (noise and FPN as configured).
    ///
    /// # Panics
    /// If `i >= frame_count()`.
    pub fn render_frame(&self, i: usize) -> Vec<u16> {
        let mut out = vec![0; self.width() * self.height()];
        self.render_frame_into(i, &mut out);
        out
    }

    /// As [`Recording::render_frame`], into `out` (row-major, `width * height`).
    ///
    /// # Panics
    /// If `i >= frame_count()` or `out` has the wrong length.
    pub fn render_frame_into(&self, i: usize, out: &mut [u16]) {
        let pose = self.pose(i);
        let mut rng = self
            .cfg
            .noise
            .then(|| stream(self.cfg.seed, STREAM_FRAME0 + i as u64));
        self.expose(&pose, self.light(i), rng.as_mut(), out);
    }

    /// Frame `i`'s light relative to a steady strobe's: the pulse's jitter and the drift of
    /// `camera.strobe_jitter` and `camera.strobe_drift` (exactly 1 when both are 0).
    pub fn light(&self, i: usize) -> f64 {
        let cam = &self.cfg.camera;
        let n = self.frame_count().max(2) as f64;
        let drift = 1.0 + cam.strobe_drift * i as f64 / (n - 1.0);
        let jitter = if cam.strobe_jitter != 0.0 {
            let z: f64 = stream(self.cfg.seed, STREAM_STROBE0 + i as u64).sample(StandardNormal);
            1.0 + cam.strobe_jitter * z
        } else {
            1.0
        };
        drift * jitter
    }

    /// Renders the scene at an arbitrary `pose` without temporal noise (FPN as configured).
    pub fn render_scene_at(&self, pose: &Pose) -> Vec<u16> {
        let mut out = vec![0; self.width() * self.height()];
        self.expose(pose, 1.0, None, &mut out);
        out
    }

    /// The optical image at `pose` in DN, before the camera: no FPN, no noise, no
    /// quantisation (for bias tests of sub-DN effects). `out` is row-major `width * height`.
    ///
    /// # Panics
    /// If `out` has the wrong length.
    pub fn render_optical_into(&self, pose: &Pose, out: &mut [f32]) {
        let w = self.width();
        assert_eq!(out.len(), w * self.height(), "output buffer length");
        self.scene.render_rows(pose, |r, row| {
            for (o, &v) in out[r * w..(r + 1) * w].iter_mut().zip(row) {
                *o = v as f32;
            }
        });
    }

    fn expose(&self, pose: &Pose, light: f64, mut rng: Option<&mut StdRng>, out: &mut [u16]) {
        let w = self.width();
        assert_eq!(out.len(), w * self.height(), "output buffer length");
        self.scene.render_rows(pose, |r, row| {
            self.camera.expose_row(
                r,
                row,
                light,
                rng.as_deref_mut(),
                &mut out[r * w..(r + 1) * w],
            );
        });
    }

    /// The mirror background: a uniform bright scene through the same optics (same
    /// vignetting, gain, dust) with its own noise (when `noise` is on).
    pub fn background(&self) -> Vec<u16> {
        self.background_exposure(0)
    }

    /// Exposure `k` of the mirror background: the same optics and fixed-pattern noise as
    /// [`Recording::background`] (which is exposure 0), its own shot and read noise. Averaging
    /// many exposures is how a user gets a background whose own noise does not matter.
    pub fn background_exposure(&self, k: u32) -> Vec<u16> {
        let w = self.width();
        let mut out = vec![0; w * self.height()];
        let row = vec![self.cfg.camera.mirror_dn; w];
        let id = if k == 0 {
            STREAM_BACKGROUND
        } else {
            (STREAM_BACKGROUND << 16) + u64::from(k)
        };
        let mut rng = self.cfg.noise.then(|| stream(self.cfg.seed, id));
        for (r, o) in out.chunks_exact_mut(w).enumerate() {
            self.camera.expose_row(r, &row, 1.0, rng.as_mut(), o);
        }
        out
    }

    /// 255 where the plate is in frame 0 (its outline, holes included, at >= 50 % coverage,
    /// eroded by `scene.mask_erode_px`), 0 elsewhere. Comb fingers are included only when
    /// they are wide enough to survive the erosion whole (not with the defaults).
    pub fn mask(&self) -> Vec<u8> {
        self.scene.outline_mask(self.cfg.scene.mask_erode_px)
    }

    /// 255 over the whole moving part in frame 0: the plate (holes included) and the region
    /// of its comb (fingers and the gaps between them), not eroded; 0 elsewhere. The test
    /// of a mask found from the motion, which takes the comb in.
    pub fn moving_region(&self) -> Vec<u8> {
        self.scene.moving_region()
    }

    /// All frames in order with their truth, rendered one at a time.
    pub fn frames(&self) -> impl Iterator<Item = (FrameTruth, Vec<u16>)> + '_ {
        (0..self.frame_count()).map(|i| (self.truth(i), self.render_frame(i)))
    }
}
