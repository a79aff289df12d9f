//! Whether the recording repeats every `--phases` frames: a check of the strobe's phase count.
//!
//! The harmonics group N consecutive frames into a cycle. Given the wrong N (the strobe set to
//! 16 phases, the run told 15), every cycle holds a slipped mix of phases: the frames are
//! measured right, but the p-p and phase come out wrong with standard errors as small as ever
//! (on the generator's 5 deg sinusoid, 16 phases read as 15: p-p 4.82 deg against 5.00, SE
//! 0.4 mdeg). A strobed recording repeats itself with the strobe's period, so the period is
//! in the angles themselves: the lag at which the series matches itself best.
//!
//! [`PeriodCheck`] holds the angles of the first [`FRAMES`] frames (NaN where a frame was
//! not `ok`) and judges them once, by [`repeats_every`].

use serde::{Deserialize, Serialize};

/// The longest period looked for (the most phases a run accepts).
pub const MAX_PERIOD: usize = 64;

/// Frames held for the check: four cycles of the longest period.
pub const FRAMES: usize = 4 * MAX_PERIOD;

/// A period other than the run's is reported when the series matches itself at that lag
/// this many times better (mean squared difference) than at the run's. Measured on the
/// generator: a 5 deg sinusoid of 16 phases read as 15, a ratio of about 1e5; noise alone
/// or drift alone, about 1.
pub const CLEARLY: f64 = 10.0;

/// The verdict, in `summary.json` (`period_check`) when the angles repeat every
/// `repeats_every` frames, not every `phases`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PeriodMismatch {
    pub phases: usize,
    pub repeats_every: usize,
    /// The mean squared difference of the angles `phases` frames apart over that of the
    /// angles `repeats_every` apart.
    pub ratio: f64,
}

/// The mean squared difference of the finite values of `x` that lie `lag` apart, with the
/// pair count; None with fewer than `lag` pairs (a cycle's worth).
fn msd(x: &[f64], lag: usize) -> Option<f64> {
    let (mut s, mut n) = (0.0f64, 0usize);
    for (a, b) in x.iter().zip(&x[lag.min(x.len())..]) {
        let d = b - a;
        if d.is_finite() {
            s += d * d;
            n += 1;
        }
    }
    (n >= lag && n > 0).then(|| s / n as f64)
}

/// The period of `x` when it is clearly not `phases`: the shortest lag (3..=[`MAX_PERIOD`])
/// whose mean squared difference is within a factor 2 of the smallest, where that is a dip
/// ([`CLEARLY`] times below the lags next to it: a repetition, not a slow drift, whose
/// differences only grow with the lag, nor noise, which is alike at every lag) and the
/// run's own lag is [`CLEARLY`] times worse. None when `phases` fits (or a divisor of it
/// does as well), when nothing repeats, or when too few frames allow a verdict.
pub fn repeats_every(x: &[f64], phases: usize) -> Option<PeriodMismatch> {
    if phases < 3 {
        return None;
    }
    let at_phases = msd(x, phases)?;
    let lags: Vec<Option<f64>> = (0..=MAX_PERIOD + 1)
        .map(|p| if p < 2 { None } else { msd(x, p) })
        .collect();
    let best = (3..=MAX_PERIOD)
        .filter_map(|p| lags[p])
        .fold(f64::INFINITY, f64::min);
    let (p, m) = (3..=MAX_PERIOD)
        .filter_map(|p| lags[p].map(|m| (p, m)))
        .find(|&(_, m)| m <= 2.0 * best)?;
    let dip = [lags[p - 1], lags[p + 1]]
        .iter()
        .flatten()
        .all(|&side| side >= CLEARLY * m);
    // a divisor of the run's period repeats with it (a cycle of the run then holds whole
    // cycles of the motion: a device that moves at twice its drive frequency does so);
    // a multiple does not (the run's cycles are fractions of the motion's: 16 phases read
    // as 8 flipped the phase by 180 deg every cycle, with p-p 0.368 for 0.429 deg): at
    // the run's lag the angles then differ, which `at_phases` sees
    if !dip || phases.is_multiple_of(p) || at_phases < CLEARLY * m {
        return None;
    }
    Some(PeriodMismatch {
        phases,
        repeats_every: p,
        ratio: at_phases / m.max(f64::MIN_POSITIVE),
    })
}

/// The angles of a run's first frames, judged once by [`repeats_every`].
#[derive(Debug)]
pub struct PeriodCheck {
    phases: usize,
    angles: Vec<f64>,
    verdict: Option<Option<PeriodMismatch>>,
}

impl PeriodCheck {
    pub fn new(phases: usize) -> Self {
        Self {
            phases,
            angles: Vec::with_capacity(FRAMES),
            verdict: None,
        }
    }

    /// Frame `frame`'s angle (NaN when it was not measured); judges the series once it
    /// holds [`FRAMES`] frames, and returns the verdict then (only then).
    pub fn push(&mut self, frame: u64, angle_deg: f64) -> Option<PeriodMismatch> {
        let k = usize::try_from(frame).unwrap_or(usize::MAX);
        if self.verdict.is_some() || k >= FRAMES {
            return self.judge_once();
        }
        if self.angles.len() <= k {
            self.angles.resize(k + 1, f64::NAN);
        }
        self.angles[k] = angle_deg;
        if self.angles.len() >= FRAMES {
            return self.judge_once();
        }
        None
    }

    /// Judges what the series holds, if not judged yet (at the end of a short run); the
    /// verdict when it is a mismatch judged now.
    pub fn judge_once(&mut self) -> Option<PeriodMismatch> {
        if self.verdict.is_some() {
            return None;
        }
        let v = repeats_every(&self.angles, self.phases);
        self.verdict = Some(v);
        self.angles = Vec::new();
        v
    }

    /// The mismatch found, if any (None before the verdict, too).
    pub fn mismatch(&self) -> Option<PeriodMismatch> {
        self.verdict.flatten()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A strobed sinusoid of `period` frames (a 3 % 2nd harmonic, noise of `noise` deg by a
    /// fixed pseudo-random sequence, a slow drift), over `frames` frames.
    fn series(period: usize, frames: usize, pp: f64, noise: f64) -> Vec<f64> {
        let tau = 2.0 * std::f64::consts::PI;
        (0..frames)
            .map(|i| {
                let t = tau * i as f64 / period as f64;
                let wobble = ((i as u64 * 2_654_435_761) % 1000) as f64 / 1000.0 - 0.5;
                pp / 2.0 * (t + 0.5).cos()
                    + 0.03 * pp / 2.0 * (2.0 * t).cos()
                    + noise * wobble
                    + 1e-5 * i as f64
            })
            .collect()
    }

    #[test]
    fn a_wrong_phase_count_is_found_and_the_right_one_passes() {
        let x = series(16, FRAMES, 5.0, 0.001);
        let m = repeats_every(&x, 15).expect("15 phases is wrong");
        assert_eq!(m.repeats_every, 16);
        assert!(m.ratio > 1e3, "{m:?}");
        assert_eq!(repeats_every(&x, 17).map(|m| m.repeats_every), Some(16));
        // the right count and its multiples pass (a cycle of 32 holds two of the motion's)
        for n in [16, 32, 48] {
            assert_eq!(repeats_every(&x, n), None, "{n} phases");
        }
        // a divisor does not: each cycle of the run would be half or a quarter of one
        for n in [8, 4] {
            assert_eq!(
                repeats_every(&x, n).map(|m| m.repeats_every),
                Some(16),
                "{n}"
            );
        }
        // the thesis resonance (0.43 deg p-p), 12 phases read as 13
        let y = series(12, FRAMES, 0.43, 0.0005);
        assert_eq!(repeats_every(&y, 13).map(|m| m.repeats_every), Some(12));
        assert_eq!(repeats_every(&y, 12), None);
    }

    #[test]
    fn noise_or_drift_alone_has_no_period_to_disagree_with() {
        let still = series(16, FRAMES, 0.0, 0.001);
        assert_eq!(repeats_every(&still, 15), None);
        let drift: Vec<f64> = (0..FRAMES).map(|i| 1e-3 * i as f64).collect();
        for n in [15, 16] {
            assert_eq!(repeats_every(&still, n), None);
            assert_eq!(repeats_every(&drift, n), None);
        }
    }

    #[test]
    fn frames_not_measured_and_short_runs() {
        let mut x = series(16, FRAMES, 5.0, 0.001);
        for k in (0..FRAMES).step_by(7) {
            x[k] = f64::NAN;
        }
        assert_eq!(repeats_every(&x, 15).map(|m| m.repeats_every), Some(16));
        // fewer frames than one cycle at the run's period: no verdict
        assert_eq!(repeats_every(&x[..10], 15), None);
        // the check judges once, at FRAMES frames, or at the end
        let mut c = PeriodCheck::new(15);
        let mut found = None;
        for (k, v) in series(16, FRAMES + 10, 5.0, 0.001).into_iter().enumerate() {
            if let Some(m) = c.push(k as u64, v) {
                assert!(found.is_none(), "judged twice");
                found = Some((k, m));
            }
        }
        assert_eq!(
            found.map(|f| (f.0, f.1.repeats_every)),
            Some((FRAMES - 1, 16))
        );
        assert_eq!(c.mismatch().map(|m| m.repeats_every), Some(16));
        let mut short = PeriodCheck::new(15);
        for (k, v) in series(16, 64, 5.0, 0.001).into_iter().enumerate() {
            assert_eq!(short.push(k as u64, v), None);
        }
        assert_eq!(short.judge_once().map(|m| m.repeats_every), Some(16));
        assert_eq!(short.judge_once(), None, "once");
    }
}
