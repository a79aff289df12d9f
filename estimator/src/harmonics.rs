//! Harmonics of one cycle of N phase angles: X[k] = sum_n x[n] exp(-2 pi i k n / N) with
//! rustfft, peak-to-peak A[k] = 4 |X[k]| / N (eq. A.6), phase P[k] = arg X[k] (eq. A.7),
//! and the standard error of A[k] propagated from the per-phase standard errors
//! (eq. A.13-A.15). The phase's standard error follows the same first-order propagation:
//! sigma_P^2 = (sigma_Re^2 sin^2 P + sigma_Im^2 cos^2 P) / |X|^2.

use rustfft::{Fft, FftPlanner, num_complex::Complex64};
use std::sync::Arc;

/// One harmonic of a cycle. Angles in the unit of the input; phase in radians.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Harmonic {
    pub k: usize,
    pub pp: f64,
    pub pp_se: f64,
    pub phase: f64,
    pub phase_se: f64,
    /// The standard errors propagated from the phases' (A.13-A.15): what varies from cycle
    /// to cycle. `pp_se` and `phase_se` may be wider ([`crate::cycle::widen_by_jackknife`]).
    pub pp_noise_se: f64,
    pub phase_noise_se: f64,
}

/// Harmonics that can be reported for N phases: k < N/2, at most `max` (1..3 by default).
pub fn reportable(n: usize, max: usize) -> usize {
    if n < 3 { 0 } else { ((n - 1) / 2).min(max) }
}

/// A planned DFT of length N; [`HarmonicsPlan::analyze`] allocates nothing.
pub struct HarmonicsPlan {
    n: usize,
    fft: Arc<dyn Fft<f64>>,
    buf: Vec<Complex64>,
    scratch: Vec<Complex64>,
}

impl HarmonicsPlan {
    pub fn new(n: usize) -> Self {
        let fft = FftPlanner::new().plan_fft_forward(n);
        let scratch = vec![Complex64::default(); fft.get_inplace_scratch_len()];
        Self {
            n,
            fft,
            buf: vec![Complex64::default(); n],
            scratch,
        }
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Fills `out[j]` with harmonic j+1 of `x` (length N), using standard errors `se`.
    /// Returns the mean of x (X[0] / N).
    pub fn analyze(&mut self, x: &[f64], se: &[f64], out: &mut [Harmonic]) -> f64 {
        assert_eq!(x.len(), self.n);
        assert_eq!(se.len(), self.n);
        for (b, &v) in self.buf.iter_mut().zip(x) {
            *b = Complex64::new(v, 0.0);
        }
        self.fft
            .process_with_scratch(&mut self.buf, &mut self.scratch);
        let nf = self.n as f64;
        for (j, h) in out.iter_mut().enumerate() {
            let k = j + 1;
            let xk = self.buf[k % self.n];
            let mag = xk.norm();
            let phase = xk.im.atan2(xk.re);
            let (mut vre, mut vim) = (0.0, 0.0);
            for (n, s) in se.iter().enumerate() {
                let arg = 2.0 * std::f64::consts::PI * (k * n) as f64 / nf;
                let (sn, cs) = arg.sin_cos();
                vre += s * s * cs * cs; // A.14
                vim += s * s * sn * sn; // A.15
            }
            let (sp, cp) = phase.sin_cos();
            let pp_se = 4.0 / nf * (vre * cp * cp + vim * sp * sp).sqrt(); // A.13
            let phase_se = if mag > 0.0 {
                (vre * sp * sp + vim * cp * cp).sqrt() / mag
            } else {
                f64::INFINITY
            };
            *h = Harmonic {
                k,
                pp: 4.0 * mag / nf, // A.6
                pp_se,
                phase,
                phase_se,
                pp_noise_se: pp_se,
                phase_noise_se: phase_se,
            };
        }
        self.buf[0].re / nf
    }
}

/// The delete-one jackknife's standard errors of harmonic `k`'s p-p and phase (radians)
/// for a cycle of `n` phases whose DFT coefficient is `xk` (the cycle's X[k]).
/// `replicates` yields, per left-out unit (a ROI), the change of each phase's angle when
/// that unit is left out (`n` values; see [`crate::rigid::leave_one_out_angles`]); units
/// with no change in any phase (not used) are not counted. Returns (p-p SE, phase SE, units
/// counted), or None with fewer than 2 units.
///
/// Unlike the propagation of A.13-A.15, which takes the phases' errors as independent, the
/// replicates keep what a ROI contributes alike to every phase of the cycle: a ROI whose
/// errors scale with the angle (a static pattern it sees, a flaw in its template) moves
/// the p-p, not just one phase, and a constant offset of a ROI moves only the mean.
pub fn jackknife<'a>(
    xk: Complex64,
    k: usize,
    n: usize,
    replicates: impl Iterator<Item = &'a [f64]>,
) -> Option<(f64, f64, usize)> {
    let nf = n as f64;
    let (mag, ph) = (xk.norm(), xk.im.atan2(xk.re));
    let (mut m, mut s_pp, mut s_pp2, mut s_ph, mut s_ph2) = (0usize, 0.0, 0.0, 0.0, 0.0);
    for d in replicates {
        if d.iter().all(|&v| v == 0.0) {
            continue;
        }
        let mut delta = Complex64::new(0.0, 0.0);
        for (j, &v) in d.iter().enumerate() {
            let arg = 2.0 * std::f64::consts::PI * (k * j) as f64 / nf;
            let (sn, cs) = arg.sin_cos();
            delta += Complex64::new(v * cs, -v * sn);
        }
        let y = xk + delta;
        // changes against the full cycle's values: small numbers, no cancellation
        let dpp = 4.0 * (y.norm() - mag) / nf;
        let mut dph = y.im.atan2(y.re) - ph;
        if dph > std::f64::consts::PI {
            dph -= 2.0 * std::f64::consts::PI;
        } else if dph < -std::f64::consts::PI {
            dph += 2.0 * std::f64::consts::PI;
        }
        m += 1;
        s_pp += dpp;
        s_pp2 += dpp * dpp;
        s_ph += dph;
        s_ph2 += dph * dph;
    }
    if m < 2 {
        return None;
    }
    let mf = m as f64;
    let var = |s: f64, s2: f64| ((mf - 1.0) / mf * (s2 - s * s / mf)).max(0.0);
    Some((var(s_pp, s_pp2).sqrt(), var(s_ph, s_ph2).sqrt(), m))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive_dft(x: &[f64], k: usize) -> (f64, f64) {
        let n = x.len() as f64;
        let (mut re, mut im) = (0.0, 0.0);
        for (i, v) in x.iter().enumerate() {
            let a = 2.0 * std::f64::consts::PI * (k * i) as f64 / n;
            re += v * a.cos();
            im -= v * a.sin();
        }
        (re, im)
    }

    #[test]
    fn agrees_with_a_naive_dft() {
        for n in [8usize, 12, 16] {
            let x: Vec<f64> = (0..n)
                .map(|i| 0.2 * ((i * 37 % 11) as f64 - 5.0) + 0.05 * (i as f64))
                .collect();
            let se = vec![0.001; n];
            let mut plan = HarmonicsPlan::new(n);
            let mut out = vec![Harmonic::default(); 3];
            plan.analyze(&x, &se, &mut out);
            for h in &out {
                let (re, im) = naive_dft(&x, h.k);
                let mag = (re * re + im * im).sqrt();
                assert!((h.pp - 4.0 * mag / n as f64).abs() < 1e-12);
                assert!((h.phase - im.atan2(re)).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn a_pure_sinusoid_gives_its_pp_and_phase() {
        let n = 16;
        let (pp, ph) = (0.4291f64, 0.7f64);
        let x: Vec<f64> = (0..n)
            .map(|i| pp / 2.0 * (2.0 * std::f64::consts::PI * i as f64 / n as f64 + ph).cos() + 0.1)
            .collect();
        let mut plan = HarmonicsPlan::new(n);
        let mut out = vec![Harmonic::default(); 3];
        let mean = plan.analyze(&x, &vec![0.0; n], &mut out);
        assert!((out[0].pp - pp).abs() < 1e-12);
        assert!((out[0].phase - ph).abs() < 1e-12);
        assert!(out[1].pp < 1e-12);
        assert!((mean - 0.1).abs() < 1e-12);
    }

    /// Aliasing, the limit no standard error covers: of N samples per cycle, harmonic 1 also
    /// receives harmonic N-1 (as its conjugate) and N+1. With 3 phases a 2nd harmonic of 3 %
    /// lands on the fundamental (the process log warns below 7 phases); with 16 it does not.
    #[test]
    fn few_phases_alias_the_second_harmonic_onto_the_first() {
        let tau = 2.0 * std::f64::consts::PI;
        let (pp1, pp2, ph1, ph2) = (0.4291f64, 0.0129f64, 0.52f64, -1.05f64);
        for n in [3usize, 16] {
            let x: Vec<f64> = (0..n)
                .map(|i| {
                    let t = tau * i as f64 / n as f64;
                    pp1 / 2.0 * (t + ph1).cos() + pp2 / 2.0 * (2.0 * t + ph2).cos()
                })
                .collect();
            let mut plan = HarmonicsPlan::new(n);
            let mut out = vec![Harmonic::default(); 1];
            plan.analyze(&x, &vec![0.0; n], &mut out);
            // at N = 3 the 2nd harmonic is the 1st's conjugate: X[1] gets pp2 at phase -ph2
            let alias = |pp: f64, ph: f64| [pp * ph.cos(), pp * ph.sin()];
            let (a, b) = (alias(pp1, ph1), alias(pp2, -ph2));
            let want = if n == 3 {
                (a[0] + b[0]).hypot(a[1] + b[1])
            } else {
                pp1
            };
            assert!(
                (out[0].pp - want).abs() < 1e-12,
                "{n} phases: {} vs {want}",
                out[0].pp
            );
        }
    }

    #[test]
    fn equal_errors_propagate_to_the_closed_form() {
        // with equal sigma, A.14/A.15 give N sigma^2 / 2 each, so sigma_A = 4/N sqrt(N/2) sigma
        let n = 16;
        let x: Vec<f64> = (0..n).map(|i| (i as f64 * 0.9).sin()).collect();
        let mut plan = HarmonicsPlan::new(n);
        let mut out = vec![Harmonic::default(); 3];
        plan.analyze(&x, &vec![0.002; n], &mut out);
        let want = 4.0 / n as f64 * (n as f64 / 2.0).sqrt() * 0.002;
        for h in &out {
            assert!((h.pp_se - want).abs() < 1e-12, "{} vs {want}", h.pp_se);
        }
    }

    #[test]
    fn propagated_error_matches_monte_carlo() {
        let n = 16;
        let sigma = 0.001;
        let clean: Vec<f64> = (0..n)
            .map(|i| 0.2 * (2.0 * std::f64::consts::PI * i as f64 / n as f64 + 0.3).cos())
            .collect();
        let mut plan = HarmonicsPlan::new(n);
        let mut out = vec![Harmonic::default(); 1];
        let mut state = 99u64;
        let mut pps = Vec::new();
        let mut phs = Vec::new();
        let mut x = vec![0.0; n];
        for _ in 0..2000 {
            for (xi, c) in x.iter_mut().zip(&clean) {
                let mut u = || {
                    state = state
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
                };
                let g = (-2.0 * u().ln()).sqrt() * (2.0 * std::f64::consts::PI * u()).cos();
                *xi = c + sigma * g;
            }
            plan.analyze(&x, &vec![sigma; n], &mut out);
            pps.push(out[0].pp);
            phs.push(out[0].phase);
        }
        let sd = |v: &[f64]| {
            let m = v.iter().sum::<f64>() / v.len() as f64;
            (v.iter().map(|a| (a - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
        };
        assert!(
            (sd(&pps) / out[0].pp_se - 1.0).abs() < 0.1,
            "{} vs {}",
            sd(&pps),
            out[0].pp_se
        );
        assert!((sd(&phs) / out[0].phase_se - 1.0).abs() < 0.1);
    }

    /// A cycle measured by m ROIs, each with its own error that scales with the angle (the
    /// same in every phase) plus independent noise; the frame angle is their mean. Over many
    /// draws the jackknife's p-p SE must match the actual spread, where the propagation from
    /// the per-phase SEs (the ROIs' scatter in each frame, taken as independent across
    /// phases) covers about a third of it.
    #[test]
    fn jackknife_covers_errors_a_roi_makes_in_every_phase() {
        let (n, m) = (16usize, 20usize);
        let clean: Vec<f64> = (0..n)
            .map(|i| 0.2 * (2.0 * std::f64::consts::PI * i as f64 / n as f64 + 0.3).cos())
            .collect();
        let mut state = 7u64;
        let mut gauss = move || {
            let mut u = || {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
            };
            (-2.0 * u().ln()).sqrt() * (2.0 * std::f64::consts::PI * u()).cos()
        };
        let mut plan = HarmonicsPlan::new(n);
        let mut out = vec![Harmonic::default(); 1];
        let (mut errs, mut jk, mut prop) = (Vec::new(), Vec::new(), Vec::new());
        let mut a = vec![vec![0.0; n]; m];
        for _ in 0..1000 {
            for roi in a.iter_mut() {
                let scale = 0.01 * gauss();
                for (j, v) in roi.iter_mut().enumerate() {
                    *v = clean[j] * (1.0 + scale) + 0.0005 * gauss();
                }
            }
            let x: Vec<f64> = (0..n)
                .map(|j| a.iter().map(|r| r[j]).sum::<f64>() / m as f64)
                .collect();
            let se: Vec<f64> = (0..n)
                .map(|j| {
                    let v = a.iter().map(|r| (r[j] - x[j]).powi(2)).sum::<f64>() / (m - 1) as f64;
                    (v / m as f64).sqrt()
                })
                .collect();
            plan.analyze(&x, &se, &mut out);
            let xk = Complex64::from_polar(out[0].pp * n as f64 / 4.0, out[0].phase);
            let reps: Vec<Vec<f64>> = a
                .iter()
                .map(|r| {
                    (0..n)
                        .map(|j| (x[j] * m as f64 - r[j]) / (m - 1) as f64 - x[j])
                        .collect()
                })
                .collect();
            let (pp_se, _, used) = jackknife(xk, 1, n, reps.iter().map(|r| &r[..])).unwrap();
            assert_eq!(used, m);
            errs.push(out[0].pp - 0.4);
            jk.push(pp_se);
            prop.push(out[0].pp_se);
        }
        let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let (jk, prop) = (mean(&jk), mean(&prop));
        assert!(
            (jk / rms - 1.0).abs() < 0.15,
            "jackknife {jk} vs actual {rms}"
        );
        assert!(prop / rms < 0.5, "propagated {prop} vs actual {rms}");
    }

    #[test]
    fn reportable_harmonics() {
        assert_eq!(reportable(1, 3), 0);
        assert_eq!(reportable(2, 3), 0);
        assert_eq!(reportable(3, 3), 1);
        assert_eq!(reportable(4, 3), 1);
        assert_eq!(reportable(8, 3), 3);
        assert_eq!(reportable(16, 3), 3);
    }
}
