//! Running estimate over the last W cycles: per phase and per ROI, the sum of the frames'
//! gradient sums ([`GradSums`], re-linearised so that a sum solves to the mean translation)
//! is kept up to date by adding the new frame and subtracting the one that left the window.
//! No earlier frame is re-read, and the cost per frame is O(ROIs), independent of W.

use crate::gradient::GradSums;
use crate::harmonics::{Harmonic, HarmonicsPlan};
use crate::rigid::fit_rigid;

struct PhaseRing {
    /// W slots of per-ROI sums, allocated once; `present[slot]` = holds a measured frame.
    slots: Vec<Vec<GradSums>>,
    present: Vec<bool>,
    next: usize,
    total: Vec<GradSums>,
    /// Per ROI: number of filled slots in which the ROI was valid.
    count: Vec<u32>,
    filled: usize,
    valid_slots: Vec<Vec<bool>>,
}

/// Per-phase running sums over a window of W cycles.
pub struct Window {
    w: usize,
    rings: Vec<PhaseRing>,
    // scratch for the per-phase solve
    d: Vec<[f64; 2]>,
    valid: Vec<bool>,
    keep: Vec<bool>,
    scratch: Vec<f64>,
    angles: Vec<f64>,
    ses: Vec<f64>,
    plan: Option<HarmonicsPlan>,
}

/// The window's result: per-phase angles (degrees) and the harmonics.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowResult {
    pub cycles: usize,
    pub angles_deg: Vec<f64>,
    pub angle_se_deg: Vec<f64>,
    pub harmonics: Vec<Harmonic>,
    pub mean_deg: f64,
}

impl Window {
    pub fn new(phases: usize, rois: usize, cycles: usize) -> Self {
        let ring = || PhaseRing {
            slots: vec![vec![GradSums::default(); rois]; cycles],
            present: vec![false; cycles],
            next: 0,
            total: vec![GradSums::default(); rois],
            count: vec![0; rois],
            filled: 0,
            valid_slots: vec![vec![false; rois]; cycles],
        };
        Self {
            w: cycles,
            rings: (0..phases).map(|_| ring()).collect(),
            d: vec![[0.0; 2]; rois],
            valid: vec![false; rois],
            keep: Vec::with_capacity(rois),
            scratch: Vec::with_capacity(rois),
            angles: vec![0.0; phases],
            ses: vec![0.0; phases],
            plan: (phases >= 3).then(|| HarmonicsPlan::new(phases)),
        }
    }

    /// Adds the sums of a frame at `phase` (None = the frame could not be measured: its slot
    /// is empty), replacing the frame of the same phase W cycles ago.
    pub fn push(&mut self, phase: usize, sums: Option<(&[GradSums], &[bool])>) {
        let ring = &mut self.rings[phase];
        let slot = ring.next;
        ring.next = (ring.next + 1) % self.w;
        if ring.present[slot] {
            ring.present[slot] = false;
            for (i, s) in ring.slots[slot].iter().enumerate() {
                if ring.valid_slots[slot][i] {
                    ring.total[i] -= *s;
                    ring.count[i] -= 1;
                }
            }
            ring.filled -= 1;
        }
        if let Some((sums, valid)) = sums {
            for i in 0..sums.len() {
                ring.valid_slots[slot][i] = valid[i];
                if valid[i] {
                    ring.total[i] += sums[i];
                    ring.count[i] += 1;
                }
            }
            ring.slots[slot].copy_from_slice(sums);
            ring.present[slot] = true;
            ring.filled += 1;
        }
    }

    /// Number of frames currently held for `phase`.
    pub fn filled(&self, phase: usize) -> usize {
        self.rings[phase].filled
    }

    /// The mean per-ROI translations of `phase` over the window (ROIs valid in every held
    /// frame), written into `out`/`valid`.
    pub fn phase_translations(&self, phase: usize, out: &mut [[f64; 2]], valid: &mut [bool]) {
        let ring = &self.rings[phase];
        for i in 0..out.len() {
            valid[i] = false;
            if ring.filled > 0
                && ring.count[i] as usize == ring.filled
                && let Some(d) = ring.total[i].solve()
            {
                out[i] = d;
                valid[i] = true;
            }
        }
    }

    /// Rotation per phase from the window's translations and the harmonics of that cycle
    /// shape. None until every phase holds at least one frame.
    pub fn result(
        &mut self,
        centres: &[[f64; 2]],
        weights: &[f64],
        o: [f64; 2],
        harmonics: usize,
    ) -> Option<WindowResult> {
        let phases = self.rings.len();
        if (0..phases).any(|p| self.rings[p].filled == 0) {
            return None;
        }
        let mut d = std::mem::take(&mut self.d);
        let mut valid = std::mem::take(&mut self.valid);
        let mut ok = true;
        for p in 0..phases {
            self.phase_translations(p, &mut d, &mut valid);
            match fit_rigid(
                centres,
                &d,
                weights,
                &valid,
                o,
                crate::rigid::OutlierRule {
                    k: 5.0,
                    floor_px: 0.03,
                },
                &mut self.keep,
                &mut self.scratch,
            ) {
                Some(fit) => {
                    // mean of n frames: its SE shrinks as sqrt(n) only if frames are independent;
                    // the fit's residual SE already reflects the averaged translations.
                    self.angles[p] = fit.angle.to_degrees();
                    self.ses[p] = fit.angle_se.to_degrees();
                }
                None => ok = false,
            }
        }
        self.d = d;
        self.valid = valid;
        if !ok {
            return None;
        }
        let cycles = (0..phases).map(|p| self.rings[p].filled).min().unwrap_or(0);
        let mut hs = vec![Harmonic::default(); harmonics];
        let mean = match &mut self.plan {
            Some(plan) if harmonics > 0 => plan.analyze(&self.angles, &self.ses, &mut hs),
            _ => self.angles.iter().sum::<f64>() / phases as f64,
        };
        Some(WindowResult {
            cycles,
            angles_deg: self.angles.clone(),
            angle_se_deg: self.ses.clone(),
            harmonics: hs,
            mean_deg: mean,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sums_for(d: [f64; 2]) -> GradSums {
        let (sxx, sxy, syy) = (5.0, 1.0, 4.0);
        // solve() returns d: sxt = -(A d)
        GradSums {
            sxx,
            sxy,
            syy,
            sxt: -(sxx * d[0] + sxy * d[1]),
            syt: -(sxy * d[0] + syy * d[1]),
            n: 1.0,
        }
    }

    #[test]
    fn window_holds_the_mean_of_the_last_w_frames() {
        let mut w = Window::new(2, 1, 3);
        let vals = [1.0, 2.0, 3.0, 10.0];
        for v in vals {
            w.push(0, Some((&[sums_for([v, -v])], &[true])));
        }
        let mut out = [[0.0; 2]];
        let mut valid = [false];
        w.phase_translations(0, &mut out, &mut valid);
        // last three: 2, 3, 10 -> mean 5
        assert!(valid[0]);
        assert!((out[0][0] - 5.0).abs() < 1e-9 && (out[0][1] + 5.0).abs() < 1e-9);
        assert_eq!(w.filled(0), 3);
        assert_eq!(w.filled(1), 0);
    }

    #[test]
    fn an_unmeasured_frame_leaves_an_empty_slot() {
        let mut w = Window::new(1, 2, 2);
        w.push(
            0,
            Some((
                &[sums_for([1.0, 0.0]), sums_for([2.0, 0.0])],
                &[true, false],
            )),
        );
        w.push(0, None);
        let mut out = [[0.0; 2]; 2];
        let mut valid = [false; 2];
        w.phase_translations(0, &mut out, &mut valid);
        assert!(valid[0] && !valid[1]);
        w.push(0, None); // pushes out the only measured frame
        w.phase_translations(0, &mut out, &mut valid);
        assert!(!valid[0]);
    }
}
