//! The frame's brightness against the reference's. A strobe LED's pulse energy varies from
//! pulse to pulse and drifts as the LED warms up and ages, over a fatigue test of days; the
//! gradient method compares values directly. Measured before this correction on the
//! generator's recordings (`synth --camera strobe_jitter=...`): frames 5 % brighter or
//! darker than the reference left every frame of a 16-phase sinusoid `untrusted` (the
//! learning frames' change along the plate's path taken for content that stays still), and
//! 10 % the rest `ambiguous` (every period hypothesis fitting badly); 2-3 % did no harm.
//!
//! After a frame is measured, the ratio of its values' mean to the model's (the reference's
//! plate and static layer) at the measured pose, over a subsample of the kept ROIs' pixels,
//! is its relative brightness. Where that differs from 1 by more than [`GAIN_TOL`] and 4 of
//! its standard errors, the frame is converted again divided by it and measured again from
//! the same start; the correction carries over to the next frame (a slow drift then costs a
//! second pass only each time it has moved by the tolerance again).

/// Sums of the samples: the model's values `m` and the frame's `f`.
#[derive(Debug, Clone, Copy, Default)]
pub struct Fit {
    n: f64,
    sm: f64,
    sf: f64,
    smm: f64,
    smf: f64,
    sff: f64,
}

/// A frame's brightness relative to the model's, and its standard error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Brightness {
    pub gain: f64,
    pub gain_se: f64,
    /// The correlation of the frame's values with the model's (near 1 at the right pose).
    pub corr: f64,
}

impl Fit {
    /// Adds one sample: the model's value `m` and the frame's `f`.
    #[inline]
    pub fn add(&mut self, m: f64, f: f64) {
        self.n += 1.0;
        self.sm += m;
        self.sf += f;
        self.smm += m * m;
        self.smf += m * f;
        self.sff += f * f;
    }

    /// The gain, the ratio of the frame's mean to the model's; None with fewer than 16
    /// samples or a model without level. A pure gain is what a strobe's pulse energy
    /// changes. (A least-squares line with an offset as well traded the offset against the
    /// gain: steady frames' fitted gains spread over +/-1 %. The ratio of means has no such
    /// partner, and the noise on both sides does not bias it as it shrinks a slope.)
    pub fn solve(&self) -> Option<Brightness> {
        if self.n < 16.0 || self.sm <= 0.0 {
            return None;
        }
        let n = self.n;
        let gain = self.sf / self.sm;
        // the residual f - gain m, and the ratio's standard error
        let res =
            ((self.sff - 2.0 * gain * self.smf + gain * gain * self.smm) / (n - 1.0)).max(0.0);
        let gain_se = res.sqrt() / (n.sqrt() * self.sm / n);
        let (mm, mf) = (self.sm / n, self.sf / n);
        let (vm, vf) = (self.smm / n - mm * mm, self.sff / n - mf * mf);
        let corr = if vm > 0.0 && vf > 0.0 {
            (self.smf / n - mm * mf) / (vm * vf).sqrt()
        } else {
            0.0
        };
        Some(Brightness {
            gain,
            gain_se,
            corr,
        })
    }
}

/// Below this relative change a frame is measured as converted: on the generator's
/// recordings with a steady strobe the ratio spreads by up to +/-0.6 % (the static layer's
/// texture under the moving holes, vignetting, pixel gain), and changes of 2-3 % were
/// measured to do no harm to the estimates. A correction from a steady frame's spread
/// carries over to the next frames and did harm: 0.6 % on the first frame of a 500x380
/// sinusoid hid the static layer from its separation (the plate's class then changed along
/// the path as much as the substrate's).
pub const GAIN_TOL: f64 = 1e-2;

/// Whether `b` differs from 1 by more than [`GAIN_TOL`] and 4 of its standard errors.
pub fn significant(b: &Brightness) -> bool {
    let d = (b.gain - 1.0).abs();
    d > GAIN_TOL && d > 4.0 * b.gain_se
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pseudo-random noise in [-2, 2).
    fn noise(state: &mut u64) -> f64 {
        *state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*state >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 4.0
    }

    #[test]
    fn the_ratio_recovers_a_gain_within_its_standard_error() {
        let mut f = Fit::default();
        let mut state = 12345u64;
        for k in 0..2000 {
            let m = 200.0 + 500.0 * ((k * 37 % 101) as f64 / 100.0);
            f.add(m, 0.93 * m + noise(&mut state));
        }
        let b = f.solve().expect("enough samples");
        assert!((b.gain - 0.93).abs() < 4.0 * b.gain_se, "{b:?}");
        assert!(b.gain_se < 1e-4 && b.corr > 0.99, "{b:?}");
        assert!(significant(&b));
    }

    #[test]
    fn a_steady_frame_is_left_alone() {
        let mut f = Fit::default();
        let mut state = 777u64;
        for k in 0..500 {
            let m = 100.0 + (k % 50) as f64 * 10.0;
            // 0.3 % brighter: within the tolerance
            f.add(m, 1.003 * m + noise(&mut state));
        }
        let b = f.solve().expect("enough samples");
        assert!((b.gain - 1.003).abs() < 4.0 * b.gain_se, "{b:?}");
        assert!(!significant(&b));
        // too few samples, or a model without level, tell nothing
        let mut few = Fit::default();
        for _ in 0..10 {
            few.add(5.0, 6.0);
        }
        assert!(few.solve().is_none());
        let mut dark = Fit::default();
        for _ in 0..100 {
            dark.add(0.0, 1.0);
        }
        assert!(dark.solve().is_none());
    }

    /// A gain the noise cannot tell from 1 is not significant, however far it lies.
    #[test]
    fn a_noisy_ratio_is_not_significant() {
        let b = Brightness {
            gain: 1.02,
            gain_se: 0.01,
            corr: 0.5,
        };
        assert!(!significant(&b));
    }
}
