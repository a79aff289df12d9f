//! Motion scenarios: the pose of every frame and the analytic truth.
//!
//! The moving part rotates about a pivot (possibly outside the frame) and drifts a little.
//! Every pose is relative to frame 0, which is the reference (angle 0, no shift).

use serde::{Deserialize, Serialize};

/// A rigid in-plane motion, written about the image centre `c = ((W-1)/2, (H-1)/2)`.
///
/// A point moves from `(x, y)` to
/// `x' = cx + cos(a)(x - cx) + sin(a)(y - cy) + tx`,
/// `y' = cy - sin(a)(x - cx) + cos(a)(y - cy) + ty`,
/// with `a = angle_deg` in radians: `a > 0` is counter-clockwise on screen (y points down).
/// `(tx_px, ty_px)` is therefore the translation of the image centre, `T(c) - c`, which is
/// exactly what `truth.csv` records. Any rigid motion (about any pivot) has this form; build
/// one about another pivot with [`Pose::about_pivot`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Rotation, degrees, counter-clockwise on screen.
    pub angle_deg: f64,
    /// Translation of the image centre along x (right), pixels.
    pub tx_px: f64,
    /// Translation of the image centre along y (down), pixels.
    pub ty_px: f64,
}

impl Pose {
    /// The reference pose (no motion).
    pub const IDENTITY: Pose = Pose {
        angle_deg: 0.0,
        tx_px: 0.0,
        ty_px: 0.0,
    };

    /// A pure translation by `(tx, ty)` pixels (for translation-bias tests).
    pub fn translation(tx_px: f64, ty_px: f64) -> Pose {
        Pose {
            angle_deg: 0.0,
            tx_px,
            ty_px,
        }
    }

    /// The motion "rotate by `angle_deg` about `pivot`, then shift by `shift`", re-expressed
    /// about `centre` (the image centre).
    pub fn about_pivot(angle_deg: f64, pivot: [f64; 2], shift: [f64; 2], centre: [f64; 2]) -> Pose {
        let (s, c) = angle_deg.to_radians().sin_cos();
        let (dx, dy) = (centre[0] - pivot[0], centre[1] - pivot[1]);
        let x = pivot[0] + c * dx + s * dy + shift[0];
        let y = pivot[1] - s * dx + c * dy + shift[1];
        Pose {
            angle_deg,
            tx_px: x - centre[0],
            ty_px: y - centre[1],
        }
    }

    /// Where the point `p` of the reference frame lies under this pose.
    pub fn apply(&self, centre: [f64; 2], p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.angle_deg.to_radians().sin_cos();
        let (dx, dy) = (p[0] - centre[0], p[1] - centre[1]);
        [
            centre[0] + c * dx + s * dy + self.tx_px,
            centre[1] - s * dx + c * dy + self.ty_px,
        ]
    }

    /// The reference-frame point that this pose moves onto `q` (inverse of [`Pose::apply`]).
    pub fn invert_point(&self, centre: [f64; 2], q: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.angle_deg.to_radians().sin_cos();
        let (dx, dy) = (q[0] - centre[0] - self.tx_px, q[1] - centre[1] - self.ty_px);
        [centre[0] + c * dx - s * dy, centre[1] + s * dx + c * dy]
    }
}

/// A periodic angle waveform with harmonics 1..3.
///
/// Absolute angle at phase index `n` of `N` per cycle:
/// `sum_k pp_k/2 * cos(k * 2 pi n / N + phi_k)`, with `pp_1 = pp_deg`, `pp_2 = h2_frac * pp_deg`,
/// `pp_3 = h3_frac * pp_deg` and `phi_1 = phase_deg`, `phi_2 = h2_phase_deg`, `phi_3 = h3_phase_deg`.
/// This is the form of thesis eq. A.8: the DFT `X[k] = sum_n x[n] exp(-j 2 pi k n / N)` of one
/// cycle gives `pp_k = 4 |X[k]| / N` (eq. A.6) and `phi_k = arg X[k]` (eq. A.7). Subtracting
/// frame 0's angle (truth is relative to frame 0) only changes `X[0]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Waveform {
    /// Peak-to-peak of the fundamental, degrees (thesis resonance: 0.4291).
    pub pp_deg: f64,
    /// Phase of the fundamental, degrees.
    pub phase_deg: f64,
    /// Peak-to-peak of the 2nd harmonic as a fraction of `pp_deg`.
    pub h2_frac: f64,
    /// Phase of the 2nd harmonic, degrees.
    pub h2_phase_deg: f64,
    /// Peak-to-peak of the 3rd harmonic as a fraction of `pp_deg`.
    pub h3_frac: f64,
    /// Phase of the 3rd harmonic, degrees.
    pub h3_phase_deg: f64,
}

impl Default for Waveform {
    fn default() -> Self {
        Waveform {
            pp_deg: 0.4291,
            phase_deg: 30.0,
            h2_frac: 0.03,
            h2_phase_deg: -60.0,
            h3_frac: 0.0,
            h3_phase_deg: 0.0,
        }
    }
}

impl Waveform {
    /// `(pp_deg, phase_deg)` of harmonics 1..3 when the amplitude is scaled by `scale` and the
    /// waveform is delayed so that the fundamental's phase grows by `shift_deg` (harmonic k's
    /// by `k * shift_deg`). Phases are wrapped to (-180, 180].
    pub fn harmonics(&self, scale: f64, shift_deg: f64) -> [(f64, f64); 3] {
        let pp = self.pp_deg * scale;
        [
            (pp, wrap_deg(self.phase_deg + shift_deg)),
            (
                pp * self.h2_frac,
                wrap_deg(self.h2_phase_deg + 2.0 * shift_deg),
            ),
            (
                pp * self.h3_frac,
                wrap_deg(self.h3_phase_deg + 3.0 * shift_deg),
            ),
        ]
    }

    /// Absolute angle (degrees) at phase index `n` of `phases`.
    pub fn angle_deg(&self, n: u32, phases: u32, scale: f64, shift_deg: f64) -> f64 {
        let theta = std::f64::consts::TAU * f64::from(n) / f64::from(phases);
        self.harmonics(scale, shift_deg)
            .iter()
            .zip(1..)
            .map(|(&(pp, ph), k)| 0.5 * pp * (f64::from(k) * theta + ph.to_radians()).cos())
            .sum()
    }
}

/// Wraps degrees to (-180, 180].
fn wrap_deg(d: f64) -> f64 {
    let w = d.rem_euclid(360.0);
    if w > 180.0 { w - 360.0 } else { w }
}

/// Calibration angles after frame 0 (deliberately irregular order), degrees.
pub const CALIBRATION_ANGLES_DEG: [f64; 10] = [
    0.37, -0.81, 0.05, 0.93, -0.22, -1.0, 0.61, -0.48, 0.78, -0.09,
];

/// What moves, and how. Sizes and counts are parameters; [`Scenario::calibration`] etc.
/// give realistic defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Scenario {
    /// A rotation stage: frame 0 at angle 0, then one frame per listed angle (degrees,
    /// about the pivot). One phase per cycle: frame `i` is cycle `i`, phase 0. The drift is
    /// linear in the frame index, `drift_px` in total over the recording.
    Calibration {
        /// Angles of frames 1.. (frame 0 is always 0).
        angles_deg: Vec<f64>,
        /// Total translation drift over the recording, pixels.
        drift_px: [f64; 2],
    },
    /// Like `Calibration`, over +/-5 degrees.
    LargeAngles {
        /// Angles of frames 1.. (frame 0 is always 0).
        angles_deg: Vec<f64>,
        /// Total translation drift over the recording, pixels.
        drift_px: [f64; 2],
    },
    /// Strobed sinusoidal resonance: `phases` frames per cycle, `cycles` cycles, frame
    /// `i = cycle * phases + phase`; no drift.
    Sinusoid {
        /// Frames (strobe phases) per cycle.
        phases: u32,
        /// Number of cycles.
        cycles: u32,
        /// The angle waveform.
        wave: Waveform,
    },
    /// A long fatigue run: the position drifts smoothly by `drift_px` in total (smoothstep in
    /// time), the resonance phase drifts linearly by `phase_drift_deg` in total (constant
    /// within a cycle), and from cycle `crack_cycle` on the amplitude is scaled by
    /// `1 - crack_drop` (a crack).
    LongRun {
        /// Frames (strobe phases) per cycle.
        phases: u32,
        /// Number of cycles.
        cycles: u32,
        /// The angle waveform of the first cycle.
        wave: Waveform,
        /// Total translation drift over the run, pixels.
        drift_px: [f64; 2],
        /// Total drift of the fundamental's phase over the run, degrees.
        phase_drift_deg: f64,
        /// First cycle with the reduced amplitude.
        crack_cycle: u32,
        /// Fractional amplitude drop at the crack (0.15 = 15 %).
        crack_drop: f64,
    },
}

impl Default for Scenario {
    fn default() -> Self {
        Scenario::sinusoid()
    }
}

/// The motion of one frame in the scenario's own terms (before re-expressing about the centre).
pub(crate) struct FrameMotion {
    pub phase: u32,
    pub cycle: u32,
    /// Absolute angle about the pivot, degrees (frame 0's is subtracted later).
    pub angle_deg: f64,
    /// Translation after the rotation, pixels.
    pub drift: [f64; 2],
}

impl Scenario {
    /// Rotation-stage calibration over +/-1 degree (11 frames).
    pub fn calibration() -> Scenario {
        Scenario::Calibration {
            angles_deg: CALIBRATION_ANGLES_DEG.to_vec(),
            drift_px: [0.05, -0.03],
        }
    }

    /// Rotation-stage steps over +/-5 degrees (11 frames).
    pub fn large_angles() -> Scenario {
        Scenario::LargeAngles {
            angles_deg: CALIBRATION_ANGLES_DEG.iter().map(|a| 5.0 * a).collect(),
            drift_px: [0.05, -0.03],
        }
    }

    /// 16 phases x 4 cycles of the thesis resonance (0.4291 deg p-p).
    pub fn sinusoid() -> Scenario {
        Scenario::Sinusoid {
            phases: 16,
            cycles: 4,
            wave: Waveform::default(),
        }
    }

    /// 200 cycles x 16 phases with drift and a 15 % amplitude drop at cycle 120.
    pub fn long_run() -> Scenario {
        Scenario::LongRun {
            phases: 16,
            cycles: 200,
            wave: Waveform::default(),
            drift_px: [1.8, -0.9],
            phase_drift_deg: 4.0,
            crack_cycle: 120,
            crack_drop: 0.15,
        }
    }

    /// [`Scenario::long_run`] cut to `n` cycles, with its drift rates (the totals scaled by
    /// `n` / 200 cycles).
    pub fn long_run_cycles(n: u32) -> Scenario {
        let mut scenario = Scenario::long_run();
        if let Scenario::LongRun {
            cycles,
            drift_px,
            phase_drift_deg,
            ..
        } = &mut scenario
        {
            let k = f64::from(n) / f64::from(*cycles);
            *cycles = n;
            *drift_px = [drift_px[0] * k, drift_px[1] * k];
            *phase_drift_deg *= k;
        }
        scenario
    }

    /// Frames per cycle.
    pub fn phases(&self) -> u32 {
        match self {
            Scenario::Calibration { .. } | Scenario::LargeAngles { .. } => 1,
            Scenario::Sinusoid { phases, .. } | Scenario::LongRun { phases, .. } => *phases,
        }
    }

    /// Number of frames in the recording.
    pub fn frame_count(&self) -> usize {
        match self {
            Scenario::Calibration { angles_deg, .. } | Scenario::LargeAngles { angles_deg, .. } => {
                1 + angles_deg.len()
            }
            Scenario::Sinusoid { phases, cycles, .. }
            | Scenario::LongRun { phases, cycles, .. } => *phases as usize * *cycles as usize,
        }
    }

    pub(crate) fn validate(&self) -> Result<(), String> {
        match self {
            Scenario::Calibration { .. } | Scenario::LargeAngles { .. } => Ok(()),
            Scenario::Sinusoid { phases, cycles, .. }
            | Scenario::LongRun { phases, cycles, .. } => {
                if *phases == 0 || *cycles == 0 {
                    Err("phases and cycles must be at least 1".into())
                } else if u32::try_from(u64::from(*phases) * u64::from(*cycles)).is_err() {
                    Err("too many frames".into())
                } else {
                    Ok(())
                }
            }
        }
    }

    /// Scale and phase shift of cycle `m` of a long run (1, 0 otherwise).
    fn cycle_scale_shift(&self, m: u32) -> (f64, f64) {
        match self {
            Scenario::LongRun {
                cycles,
                phase_drift_deg,
                crack_cycle,
                crack_drop,
                ..
            } => {
                let scale = if m >= *crack_cycle {
                    1.0 - crack_drop
                } else {
                    1.0
                };
                let shift = if *cycles > 1 {
                    phase_drift_deg * f64::from(m) / f64::from(cycles - 1)
                } else {
                    0.0
                };
                (scale, shift)
            }
            _ => (1.0, 0.0),
        }
    }

    /// The motion of frame `i` (must be `< frame_count()`).
    pub(crate) fn motion(&self, i: usize) -> FrameMotion {
        let n = self.frame_count();
        let tau = if n > 1 {
            i as f64 / (n - 1) as f64
        } else {
            0.0
        };
        match self {
            Scenario::Calibration {
                angles_deg,
                drift_px,
            }
            | Scenario::LargeAngles {
                angles_deg,
                drift_px,
            } => FrameMotion {
                phase: 0,
                cycle: i as u32,
                angle_deg: if i == 0 { 0.0 } else { angles_deg[i - 1] },
                drift: [drift_px[0] * tau, drift_px[1] * tau],
            },
            Scenario::Sinusoid { phases, wave, .. } => {
                let (cycle, phase) = ((i / *phases as usize) as u32, (i % *phases as usize) as u32);
                FrameMotion {
                    phase,
                    cycle,
                    angle_deg: wave.angle_deg(phase, *phases, 1.0, 0.0),
                    drift: [0.0, 0.0],
                }
            }
            Scenario::LongRun {
                phases,
                wave,
                drift_px,
                ..
            } => {
                let (cycle, phase) = ((i / *phases as usize) as u32, (i % *phases as usize) as u32);
                let (scale, shift) = self.cycle_scale_shift(cycle);
                let smooth = tau * tau * (3.0 - 2.0 * tau);
                FrameMotion {
                    phase,
                    cycle,
                    angle_deg: wave.angle_deg(phase, *phases, scale, shift),
                    drift: [drift_px[0] * smooth, drift_px[1] * smooth],
                }
            }
        }
    }

    /// True `(cycle, harmonic, pp_deg, phase_deg)` for every cycle and harmonic 1..3 (empty
    /// for the stage scenarios, which are not periodic).
    pub(crate) fn harmonics(&self) -> Vec<HarmonicTruth> {
        let (cycles, wave) = match self {
            Scenario::Sinusoid { cycles, wave, .. } | Scenario::LongRun { cycles, wave, .. } => {
                (*cycles, wave)
            }
            _ => return Vec::new(),
        };
        let mut rows = Vec::with_capacity(3 * cycles as usize);
        for m in 0..cycles {
            let (scale, shift) = self.cycle_scale_shift(m);
            for (k, (pp, ph)) in (1..).zip(wave.harmonics(scale, shift)) {
                rows.push(HarmonicTruth {
                    cycle: m,
                    harmonic: k,
                    pp_deg: pp,
                    phase_deg: ph,
                });
            }
        }
        rows
    }
}

/// One row of `truth.csv`: the true motion of a frame relative to frame 0.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameTruth {
    /// Frame index (0 = reference).
    pub frame: u32,
    /// Strobe phase index within the cycle.
    pub phase: u32,
    /// Cycle index.
    pub cycle: u32,
    /// Rotation relative to frame 0, degrees, counter-clockwise on screen.
    pub angle_deg: f64,
    /// Translation of the image centre relative to frame 0, x, pixels.
    pub tx_px: f64,
    /// Translation of the image centre relative to frame 0, y (down), pixels.
    pub ty_px: f64,
}

impl FrameTruth {
    /// The frame's rigid motion.
    pub fn pose(&self) -> Pose {
        Pose {
            angle_deg: self.angle_deg,
            tx_px: self.tx_px,
            ty_px: self.ty_px,
        }
    }
}

/// One row of `truth_harmonics.csv`: the analytic harmonic content of one cycle's angle.
///
/// Conventions as in [`Waveform`]: `angle(n) = pp/2 cos(2 pi k n / N + phase)` summed over k.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct HarmonicTruth {
    /// Cycle index.
    pub cycle: u32,
    /// Harmonic number, 1..=3.
    pub harmonic: u32,
    /// Peak-to-peak angle, degrees.
    pub pp_deg: f64,
    /// Phase (arg of the DFT coefficient), degrees in (-180, 180].
    pub phase_deg: f64,
}
