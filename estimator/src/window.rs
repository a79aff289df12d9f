//! Running estimate over the last W cycles: per phase and per ROI, the sum of the frames'
//! gradient sums ([`GradSums`], re-linearised so that a sum solves to the mean translation)
//! is kept up to date by adding the new frame and subtracting the one that left the window.
//! No earlier frame is re-read, and the cost per frame is O(ROIs), independent of W.
//!
//! Slots are keyed by cycle index (slot = cycle mod W): a frame the camera dropped leaves its
//! cycle's slot empty instead of shifting that phase's ring against the others, and a frame
//! older than W cycles behind the newest is evicted even when its phase got no newer frame.

use crate::gradient::GradSums;
use crate::harmonics::{Harmonic, HarmonicsPlan};
use crate::rigid::fit_rigid;

struct PhaseRing {
    /// W slots of per-ROI sums, allocated once; `present[slot]` = holds a measured frame,
    /// of cycle `cycle[slot]`.
    slots: Vec<Vec<GradSums>>,
    present: Vec<bool>,
    cycle: Vec<u64>,
    total: Vec<GradSums>,
    /// Per ROI: number of filled slots in which the ROI was valid.
    count: Vec<u32>,
    filled: usize,
    valid_slots: Vec<Vec<bool>>,
}

impl PhaseRing {
    /// Empties `slot` (no-op when it holds nothing).
    fn evict(&mut self, slot: usize) {
        if !self.present[slot] {
            return;
        }
        self.present[slot] = false;
        for (i, s) in self.slots[slot].iter().enumerate() {
            if self.valid_slots[slot][i] {
                self.total[i] -= *s;
                self.count[i] -= 1;
            }
        }
        self.filled -= 1;
    }
}

/// Per-phase running sums over a window of W cycles.
pub struct Window {
    w: usize,
    /// Newest cycle pushed.
    latest: u64,
    rings: Vec<PhaseRing>,
    // scratch for the per-phase solve
    d: Vec<[f64; 2]>,
    valid: Vec<bool>,
    keep: Vec<bool>,
    scratch: Vec<f64>,
    angles: Vec<f64>,
    ses: Vec<f64>,
    /// ROI after ROI, each phase's change of angle with that ROI left out (the jackknife
    /// replicates of [`crate::cycle::widen_by_jackknife`]), and one phase's scratch.
    leave_out: Vec<f64>,
    loo: Vec<f64>,
    plan: Option<HarmonicsPlan>,
    /// The relative scale uncertainty each p-p SE includes
    /// ([`crate::cycle::widen_by_scale`]).
    scale_se: f64,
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
            cycle: vec![0; cycles],
            total: vec![GradSums::default(); rois],
            count: vec![0; rois],
            filled: 0,
            valid_slots: vec![vec![false; rois]; cycles],
        };
        Self {
            w: cycles,
            latest: 0,
            rings: (0..phases).map(|_| ring()).collect(),
            d: vec![[0.0; 2]; rois],
            valid: vec![false; rois],
            keep: Vec::with_capacity(rois),
            scratch: Vec::with_capacity(rois),
            angles: vec![0.0; phases],
            ses: vec![0.0; phases],
            leave_out: vec![0.0; rois * phases],
            loo: vec![0.0; rois],
            plan: (phases >= 3).then(|| HarmonicsPlan::new(phases)),
            scale_se: 0.0,
        }
    }

    /// Sets the relative scale uncertainty every p-p SE includes (0 by default).
    pub fn set_scale_se(&mut self, scale_se: f64) {
        self.scale_se = scale_se;
    }

    /// Adds the sums of the frame of `cycle` at `phase` (None = the frame could not be
    /// measured: its slot is empty), replacing whatever the slot held (the same phase W
    /// cycles ago, or older).
    pub fn push(&mut self, cycle: u64, phase: usize, sums: Option<(&[GradSums], &[bool])>) {
        self.latest = self.latest.max(cycle);
        let slot = (cycle % self.w as u64) as usize;
        let ring = &mut self.rings[phase];
        ring.evict(slot);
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
            ring.cycle[slot] = cycle;
            ring.filled += 1;
        }
    }

    /// Drops every frame more than W - 1 cycles older than the newest cycle pushed.
    fn evict_stale(&mut self) {
        let w = self.w as u64;
        let latest = self.latest;
        for ring in &mut self.rings {
            for slot in 0..ring.present.len() {
                if ring.present[slot] && ring.cycle[slot] + w <= latest {
                    ring.evict(slot);
                }
            }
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
        self.evict_stale();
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
                    let full = crate::rigid::leave_one_out_angles(
                        centres,
                        &d,
                        weights,
                        &self.keep,
                        &mut self.loo,
                    )
                    .unwrap_or(fit.angle);
                    for (i, v) in self.loo.iter().enumerate() {
                        self.leave_out[i * phases + p] = (v - full).to_degrees();
                    }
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
            Some(plan) if harmonics > 0 => {
                let mean = plan.analyze(&self.angles, &self.ses, &mut hs);
                crate::cycle::widen_by_jackknife(&mut hs, phases, &self.leave_out);
                crate::cycle::widen_by_scale(&mut hs, self.scale_se);
                mean
            }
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
        for (c, v) in vals.into_iter().enumerate() {
            w.push(c as u64, 0, Some((&[sums_for([v, -v])], &[true])));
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
            0,
            Some((
                &[sums_for([1.0, 0.0]), sums_for([2.0, 0.0])],
                &[true, false],
            )),
        );
        w.push(1, 0, None);
        let mut out = [[0.0; 2]; 2];
        let mut valid = [false; 2];
        w.phase_translations(0, &mut out, &mut valid);
        assert!(valid[0] && !valid[1]);
        w.push(2, 0, None); // pushes out the only measured frame
        w.phase_translations(0, &mut out, &mut valid);
        assert!(!valid[0]);
    }

    /// A frame lost in transport never arrives: the ring of its phase must not shift, so
    /// each phase's window still spans the same W cycles as the others.
    #[test]
    fn a_lost_frame_does_not_shift_its_phase_against_the_others() {
        let (phases, w) = (2, 3);
        let mut win = Window::new(phases, 1, w);
        for cycle in 0..6u64 {
            for phase in 0..phases {
                if cycle == 2 && phase == 1 {
                    continue; // lost: never pushed
                }
                // value = cycle, so the window mean tells which cycles it holds
                let v = cycle as f64;
                win.push(cycle, phase, Some((&[sums_for([v, 0.0])], &[true])));
            }
        }
        win.evict_stale();
        let mut out = [[0.0; 2]];
        let mut valid = [false];
        for phase in 0..phases {
            win.phase_translations(phase, &mut out, &mut valid);
            // cycles 3, 4, 5 for both phases: mean 4 (a shifted ring would hold 2..5)
            assert!(
                valid[0] && (out[0][0] - 4.0).abs() < 1e-9,
                "phase {phase}: {out:?}"
            );
            assert_eq!(win.filled(phase), 3);
        }
    }

    /// Frames older than W cycles are evicted even if their phase got no newer frame.
    #[test]
    fn frames_older_than_the_window_leave_it() {
        let mut win = Window::new(1, 1, 2);
        win.push(0, 0, Some((&[sums_for([1.0, 0.0])], &[true])));
        win.push(5, 0, Some((&[sums_for([3.0, 0.0])], &[true])));
        win.evict_stale();
        assert_eq!(win.filled(0), 1);
        let (mut out, mut valid) = ([[0.0; 2]], [false]);
        win.phase_translations(0, &mut out, &mut valid);
        assert!((out[0][0] - 3.0).abs() < 1e-9);
    }
}
