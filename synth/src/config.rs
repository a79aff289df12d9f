//! Parameters of a synthetic recording; every field is written to `scene.json`.

use serde::{Deserialize, Serialize};

use super::scenario::Scenario;

/// Everything that defines a synthetic recording. Same config (incl. `seed`) = same frames.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SynthConfig {
    /// Frame width, pixels.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// The motion.
    pub scenario: Scenario,
    /// Seed of every random choice (scene texture, specks, dust, gain map, noise).
    pub seed: u64,
    /// Temporal noise (photon shot noise and read noise) in frames and background.
    pub noise: bool,
    /// Fixed-pattern noise of the optics and sensor (vignetting, gain non-uniformity, dust).
    pub fpn: bool,
    /// Faint texture of the substrate (fixed on the sensor); off gives a uniform substrate.
    pub substrate_texture: bool,
    /// Supersampling grid per pixel side (3 = 3x3 samples); 1..=8.
    pub supersample: u32,
    /// The device and optics.
    pub scene: SceneParams,
    /// The camera.
    pub camera: CameraParams,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            width: 640,
            height: 480,
            scenario: Scenario::default(),
            seed: 1,
            noise: true,
            fpn: true,
            substrate_texture: true,
            supersample: 3,
            scene: SceneParams::default(),
            camera: CameraParams::default(),
        }
    }
}

/// The device (a perforated shuttle plate with comb fingers over a darker substrate) and the
/// optics. Layout is given as fractions of the frame so small test frames keep the same
/// picture; feature sizes are physical (um) so they scale with `um_per_px`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneParams {
    /// Object-side pixel pitch, um per pixel (thesis: 9 um pixels behind a 20x objective).
    pub um_per_px: f64,
    /// Illumination wavelength, um (green LED).
    pub wavelength_um: f64,
    /// Objective numerical aperture. The PSF is the Gaussian approximation of the Airy
    /// pattern, sigma = 0.21 * wavelength / NA.
    pub numerical_aperture: f64,
    /// Plate outline in frame 0: `[x0, y0, x1, y1]` as fractions of `(W, H)`. The plate may
    /// leave the frame (the long shuttle runs off the left edge towards its pivot).
    pub plate_frac: [f64; 4],
    /// Pivot as fractions of `(W, H)`; may lie outside the frame.
    pub pivot_frac: [f64; 2],
    /// Comb fingers along the plate's bottom edge: finger width, um.
    pub finger_width_um: f64,
    /// Finger pitch, um.
    pub finger_pitch_um: f64,
    /// Finger length as a fraction of H (0 = no fingers).
    pub finger_length_frac: f64,
    /// Horizontal span of the fingers, fractions of W.
    pub finger_span_frac: [f64; 2],
    /// Etch-hole grid pitch, um (0 = no holes).
    pub hole_pitch_um: f64,
    /// Etch-hole side, um.
    pub hole_side_um: f64,
    /// Minimum distance from a hole to the plate outline, um.
    pub hole_margin_um: f64,
    /// Substrate brightness, DN (before vignetting and gain).
    pub substrate_dn: f64,
    /// Plate brightness, DN.
    pub plate_dn: f64,
    /// RMS contrast of the plate's band-limited grain (sinusoids in plate coordinates).
    pub grain_rms: f64,
    /// Number of grain sinusoids.
    pub grain_waves: u32,
    /// Shortest and longest grain wavelength, um.
    pub grain_wavelength_um: [f64; 2],
    /// RMS contrast of the substrate texture (fixed on the sensor), before the PSF.
    pub substrate_texture_rms: f64,
    /// Number of substrate-texture sinusoids.
    pub substrate_waves: u32,
    /// Shortest and longest substrate-texture wavelength, um. The substrate lies about 2 um
    /// below the plate, inside the depth of field: its texture is in focus, seen through the
    /// PSF like the plate (each wave attenuated by the PSF's transfer function).
    pub substrate_wavelength_um: [f64; 2],
    /// Number of small dark specks on the plate (they move with it).
    pub specks: u32,
    /// Range of speck Gaussian sigma, pixels.
    pub speck_sigma_px: [f64; 2],
    /// Range of speck depth (fractional darkening at the centre).
    pub speck_depth: [f64; 2],
    /// Erosion of `mask.png` from the 50 % outline, pixels.
    pub mask_erode_px: u32,
}

impl Default for SceneParams {
    fn default() -> Self {
        SceneParams {
            um_per_px: 0.45,
            wavelength_um: 0.55,
            numerical_aperture: 0.4,
            plate_frac: [-0.08, 0.2, 0.9, 0.56],
            pivot_frac: [-0.15, 0.38],
            finger_width_um: 2.0,
            finger_pitch_um: 8.0,
            finger_length_frac: 0.16,
            finger_span_frac: [0.3, 0.85],
            hole_pitch_um: 6.0,
            hole_side_um: 2.7,
            hole_margin_um: 3.0,
            substrate_dn: 260.0,
            plate_dn: 720.0,
            grain_rms: 0.015,
            grain_waves: 6,
            grain_wavelength_um: [6.0, 30.0],
            // in focus, at the scale of the holes, with the plate grain's contrast in DN
            // (see `with_in_focus_substrate`)
            substrate_texture_rms: 0.015 * 720.0 / 260.0,
            substrate_waves: 24,
            substrate_wavelength_um: [2.0, 12.0],
            specks: 6,
            speck_sigma_px: [0.9, 1.8],
            speck_depth: [0.15, 0.45],
            mask_erode_px: 2,
        }
    }
}

impl SceneParams {
    /// PSF Gaussian sigma in pixels (about 0.64 px with the defaults).
    pub fn psf_sigma_px(&self) -> f64 {
        0.21 * self.wavelength_um / self.numerical_aperture / self.um_per_px
    }
}

/// The camera: 10-bit values in `u16`, fixed-pattern noise and temporal noise.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraParams {
    /// Electrons at 1023 DN (sets the photon shot noise).
    pub full_well_e: f64,
    /// Read noise, DN RMS.
    pub read_noise_dn: f64,
    /// Relative radial falloff at the frame corners (quadratic in radius).
    pub vignetting: f64,
    /// Per-pixel gain non-uniformity, relative RMS (Gaussian, fixed seed).
    pub prnu: f64,
    /// Number of soft dark dust blobs on the optics (fixed on the sensor).
    pub dust_spots: u32,
    /// Range of dust blob diameters, pixels.
    pub dust_size_px: [f64; 2],
    /// Range of dust depth (fractional darkening at the centre).
    pub dust_depth: [f64; 2],
    /// Brightness of the mirror background scene, DN.
    pub mirror_dn: f64,
    /// The strobe's pulse-to-pulse energy jitter: each frame's light is scaled by 1 + this
    /// times a standard normal draw (relative RMS; 0, the default: a steady strobe). The
    /// mirror exposure is unaffected.
    #[serde(default)]
    pub strobe_jitter: f64,
    /// The strobe's drift over the recording (an LED warming up or ageing): frame `i` of
    /// `n` gets 1 + this x i / (n - 1) of the first frame's light (0, the default: none).
    #[serde(default)]
    pub strobe_drift: f64,
}

impl Default for CameraParams {
    fn default() -> Self {
        CameraParams {
            full_well_e: 10_000.0,
            read_noise_dn: 1.0,
            vignetting: 0.05,
            prnu: 0.01,
            dust_spots: 4,
            dust_size_px: [3.0, 15.0],
            dust_depth: [0.04, 0.15],
            mirror_dn: 900.0,
            strobe_jitter: 0.0,
            strobe_drift: 0.0,
        }
    }
}

impl SceneParams {
    /// The substrate as a real surface-micromachined device shows it through the etch holes
    /// (the default): about 2 um below the plate, inside the depth of field of an NA 0.4
    /// objective, so in focus; structure at the scale of the holes (wavelengths 2-12 um; the
    /// holes are 2.7 um at a 6 um pitch); a contrast in DN like that of the plate's own grain.
    pub fn with_in_focus_substrate(self) -> Self {
        SceneParams {
            substrate_waves: 24,
            substrate_wavelength_um: [2.0, 12.0],
            substrate_texture_rms: self.grain_rms * self.plate_dn / self.substrate_dn,
            ..self
        }
    }

    /// The generator's earlier substrate: a faint (3 %), low-frequency texture (12-60 um),
    /// as if far out of focus. Kept to compare against.
    pub fn with_faint_substrate(self) -> Self {
        SceneParams {
            substrate_waves: 5,
            substrate_wavelength_um: [12.0, 60.0],
            substrate_texture_rms: 0.03,
            ..self
        }
    }
}

impl SynthConfig {
    /// A periodic plate running out of view: the etch-hole rows and the comb run past both
    /// sides of the frame (no left or right outline), the pivot lies outside the frame to
    /// the left, and the plate steps over +/-5 degrees (35-60 px at the frame centre,
    /// several hole pitches). Only the non-periodic content (grain, specks) and the top
    /// and bottom outlines tell one period from the next.
    pub fn wide_periodic() -> Self {
        let d = SceneParams::default();
        SynthConfig {
            scenario: Scenario::large_angles(),
            scene: SceneParams {
                plate_frac: [-0.3, 0.22, 1.3, 0.6],
                pivot_frac: [-0.55, 0.41],
                finger_span_frac: [-0.2, 1.2],
                ..d
            },
            ..SynthConfig::default()
        }
    }

    /// [`SynthConfig::wide_periodic`] with nothing that tells the periods apart along the
    /// rows: no grain, no specks, no fingers, a uniform substrate and no fixed-pattern
    /// noise. A pose one hole pitch to the side fits every frame as well as the truth: an
    /// estimator must say `ambiguous`, never `ok`.
    pub fn periodic_only() -> Self {
        let w = Self::wide_periodic();
        SynthConfig {
            fpn: false,
            substrate_texture: false,
            scene: SceneParams {
                grain_rms: 0.0,
                specks: 0,
                finger_length_frac: 0.0,
                ..w.scene
            },
            ..w
        }
    }

    pub(crate) fn validate(&self) -> Result<(), String> {
        let s = &self.scene;
        if self.width < 8 || self.height < 8 {
            return Err(format!(
                "frame {}x{} is too small (min 8x8)",
                self.width, self.height
            ));
        }
        if !(1..=8).contains(&self.supersample) {
            return Err(format!("supersample {} not in 1..=8", self.supersample));
        }
        let positive = [
            ("um_per_px", s.um_per_px),
            ("wavelength_um", s.wavelength_um),
            ("numerical_aperture", s.numerical_aperture),
            ("camera.full_well_e", self.camera.full_well_e),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} must be positive, got {v}"));
            }
        }
        let [x0, y0, x1, y1] = s.plate_frac;
        if !(x1 > x0 && y1 > y0) {
            return Err("plate_frac must have x1 > x0 and y1 > y0".into());
        }
        if s.hole_pitch_um > 0.0 && s.hole_side_um >= s.hole_pitch_um {
            return Err("hole_side_um must be smaller than hole_pitch_um".into());
        }
        if s.finger_length_frac > 0.0 && s.finger_width_um >= s.finger_pitch_um {
            return Err("finger_width_um must be smaller than finger_pitch_um".into());
        }
        self.scenario.validate()
    }
}
