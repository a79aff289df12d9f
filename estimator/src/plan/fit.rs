//! The rotation from the ROI translations: the exact weighted rigid fit with outlier
//! rejection (primary), and the thesis's LSQ/WLSQ and ROI-pairs estimates on the same ROIs.

use super::{FrameEstimate, FrameEstimator, Status};
use crate::pairs::{PairsEstimate, pairs_estimates};
use crate::rigid::{RigidFit, fit_rigid, thesis_lsq};

/// The reason of a frame whose rigid fit leaves an rms residual above the limit.
pub(super) const DISAGREE: &str = "rms residual of the rigid fit above the limit (ROIs disagree)";

impl FrameEstimator {
    /// Rigid fits on the current ROI translations.
    pub(super) fn finish(&mut self, iterations: usize) -> FrameEstimate {
        let s = &self.settings;
        let Some(fit): Option<RigidFit> = fit_rigid(
            &self.centres,
            &self.t,
            &self.weights,
            &self.valid,
            self.o,
            crate::rigid::OutlierRule {
                k: s.outlier_k,
                floor_px: s.outlier_floor_px,
            },
            &mut self.keep,
            &mut self.scratch,
        ) else {
            let mut e = FrameEstimate::failed(Status::Untrusted, "fewer than 3 ROIs measurable");
            e.iterations = iterations;
            return e;
        };
        let full = crate::rigid::leave_one_out_angles(
            &self.centres,
            &self.t,
            &self.weights,
            &self.keep,
            &mut self.leave_out,
        )
        .unwrap_or(fit.angle);
        for v in &mut self.leave_out {
            *v = (*v - full).to_degrees();
        }
        // thesis estimators on the kept ROIs
        let lsq = thesis_subset(&self.centres, &self.t, &self.keep, None, &mut self.wbuf);
        let wlsq = thesis_subset(
            &self.centres,
            &self.t,
            &self.keep,
            Some(&self.weights),
            &mut self.wbuf,
        );
        let pairs = pairs_estimates(&self.centres, &self.t, &self.sigma_f2, &self.keep);
        let mut est = FrameEstimate {
            status: Status::Ok,
            reason: "",
            angle_deg: fit.angle.to_degrees(),
            // the static layer's filled pixels: an uncertainty of the motion's scale
            angle_se_deg: fit.angle_se.hypot(self.scale_se * fit.angle).to_degrees(),
            tx_px: fit.t[0],
            ty_px: fit.t[1],
            t_se_px: fit.t_se.hypot(self.scale_se * fit.t[0].hypot(fit.t[1])),
            rms_px: fit.rms,
            lsq_deg: lsq.map_or(f64::NAN, |v| -v.to_degrees()),
            wlsq_deg: wlsq.map_or(f64::NAN, |v| -v.to_degrees()),
            pairs: pairs.map(|p| PairsEstimate {
                mean: p.0.mean.to_degrees(),
                se: p.0.se.to_degrees(),
                pairs: p.0.pairs,
            }),
            pairs_weighted: pairs.map(|p| PairsEstimate {
                mean: p.1.mean.to_degrees(),
                se: p.1.se.to_degrees(),
                pairs: p.1.pairs,
            }),
            rois_used: fit.used,
            rois_rejected: fit.rejected,
            iterations,
            attempts: 0,
            period_z: f64::INFINITY,
        };
        if fit.rms > s.rms_limit_px {
            est.status = Status::Untrusted;
            est.reason = DISAGREE;
        }
        est
    }
}

/// Thesis LSQ/WLSQ over the kept ROIs: returns theta (thesis sign). A weight 0 removes a ROI
/// from every sum of eq. 4.19-4.21, so the kept subset is the weights-as-mask form; `buf` is
/// the caller's (capacity for every ROI, so no allocation per frame).
fn thesis_subset(
    c: &[[f64; 2]],
    d: &[[f64; 2]],
    keep: &[bool],
    w: Option<&[f64]>,
    buf: &mut Vec<f64>,
) -> Option<f64> {
    buf.clear();
    buf.extend((0..c.len()).map(|i| {
        if keep[i] {
            w.map_or(1.0, |w| w[i])
        } else {
            0.0
        }
    }));
    thesis_lsq(c, d, buf).map(|r| r.theta)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// More ROIs than the old fixed 1,024-entry buffer: the subset fit must still see all of
    /// them (it used to return None above 1,024) and drop the ones not kept.
    #[test]
    fn thesis_subset_takes_any_number_of_rois_and_drops_the_rejected() {
        let n = 1500;
        let a = 1e-3f64; // microvision sign; thesis theta = -a
        let c: Vec<[f64; 2]> = (0..n)
            .map(|i| [(i % 50) as f64 * 10.0, (i / 50) as f64 * 10.0])
            .collect();
        let mut d: Vec<[f64; 2]> = c.iter().map(|p| [a * p[1], -a * p[0]]).collect();
        let mut keep = vec![true; n];
        d[7] = [50.0, -50.0]; // an outlier, not kept
        keep[7] = false;
        let mut buf = Vec::with_capacity(n);
        let theta = thesis_subset(&c, &d, &keep, None, &mut buf).expect("fit over 1500 ROIs");
        assert!((theta + a).abs() < 1e-9, "theta {theta} vs {}", -a);
        let w = vec![2.0; n];
        let theta_w = thesis_subset(&c, &d, &keep, Some(&w), &mut buf).unwrap();
        assert!((theta_w + a).abs() < 1e-9);
        assert!(buf.capacity() >= n);
    }
}
