//! A second chance for a frame whose ROIs disagree because groups of them locked onto
//! different periods of a repeating structure.
//!
//! On a plate whose hole rows and comb run past both sides of the frame, moved tens of pixels
//! since the warm start, the coarse stage can land between periods: the ROIs on the hole rows
//! then converge one hole pitch off, those on the comb one finger pitch off another way, and
//! the rigid fit fails (`untrusted`, [`super::fit::DISAGREE`]). Each group is rigid within a
//! fraction of a pixel. So: the largest group one rigid motion explains
//! ([`crate::rigid::consensus`], at least half of the converged ROIs), its own period check
//! (the group alone may sit a whole period off), and the fine stage again with every ROI
//! started from the group's corrected pose. Its answer stands only where it is `ok`, and it
//! is then checked for periods like any other.

use super::{FrameEstimate, FrameEstimator, Pose, Status, fit::DISAGREE, periods};

/// ROIs within this of one rigid motion agree on it: converged ROIs agree within a few
/// hundredths of a pixel, and a period of the content is at least 4 px.
const AGREE_PX: f64 = 0.5;

impl FrameEstimator {
    /// [`FrameEstimator::fine`] from `pose`, and where its ROIs disagree, the second chance
    /// of the module's description.
    pub(super) fn fine_by_consensus(&mut self, pose: Pose) -> FrameEstimate {
        let est = self.fine(pose);
        if est.status != Status::Untrusted || est.reason != DISAGREE {
            return est;
        }
        let Some(group) = self.group_pose() else {
            return est;
        };
        let mut again = self.fine(group);
        again.iterations += est.iterations;
        if again.status == Status::Ok {
            again
        } else {
            est
        }
    }

    /// The pose of the largest rigid group of the converged ROIs (at least half of them, and
    /// 3), moved by the period its own check prefers; None where there is no such group or
    /// its check finds another period about as good.
    fn group_pose(&mut self) -> Option<Pose> {
        let converged = self.valid.iter().filter(|v| **v).count();
        // pairs at least a ROI apart: their angle is known to a few millidegrees
        let sep = self.layout.rois.first().map_or(16.0, |r| r.w as f64);
        let agree = crate::rigid::consensus(
            &self.centres,
            &self.t,
            &self.valid,
            AGREE_PX,
            sep,
            &mut self.members,
        );
        if agree < 3 || 2 * agree < converged {
            return None;
        }
        let fit = crate::rigid::fit_rigid_subset(
            &self.centres,
            &self.t,
            &self.weights,
            &self.members,
            self.o,
        )?;
        let group = Pose {
            angle: fit.angle,
            t: fit.t,
        };
        if self.periods.is_empty() {
            return Some(group);
        }
        // as far as the group may have slipped: twice its move from the frame's start, or
        // as far as any frame of the run moved (see `settle_period`)
        let moved = self.moved_from_start(group);
        periods::lattice(
            &self.periods,
            (2.0 * moved).max(self.max_move),
            &mut self.shifts,
        );
        let verdict = self.period_verdict(group.angle, true);
        match verdict {
            periods::Verdict::Distinct(_) => Some(group),
            periods::Verdict::Better(d) => Some(Pose {
                angle: group.angle,
                t: [group.t[0] + d[0], group.t[1] + d[1]],
            }),
            periods::Verdict::Ambiguous(_) => None,
        }
    }
}
