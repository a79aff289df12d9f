//! The pivot of a rotating device, as evidence of which period a pose on a periodic
//! structure lies in, pure.
//!
//! A plate that turns rigidly about a fixed point `q` moves the estimator's reference
//! point `o` by `t = (I - R(angle)) u + d`, with `u = q - o` (the pose convention of
//! [`crate::plan::Pose`]) and `d` the slow drift of the whole device (0 at frame 0, the
//! reference). The translation is then a function of the angle, whatever the drive's
//! waveform, the number of phases or the swing: a frame measured a whole period off (its
//! ROIs locked onto the neighbouring holes, the angle right) lies a lattice vector off that
//! curve. The smooth path ([`crate::cycle::Trajectory`]) needs frames close enough in
//! time to extrapolate; the pivot needs only that the device turns about a point, which
//! the frames themselves show (every frame's translation on one curve, to a fraction of a
//! pixel), or the line is not used.
//!
//! The line is found by consensus ([`consensus`]): each frame with a non-zero angle
//! proposes the pivots that put it, or its pose shifted by a near lattice vector, on the
//! curve with `d = 0`; a proposal scores every frame it explains on the curve (+1), a
//! period off it (1 - [`SLIP_COST`]: slips are the exception) or not at all
//! (-[`UNEXPLAINED_COST`]). The best proposal must beat every proposal that puts some
//! frame half a period elsewhere by [`MARGIN`]. With `d` pinned at 0 (the reference frame
//! lies on the curve by definition), frames that slipped by the same period do not agree
//! with each other on a pivot, while right frames do. Afterwards `u` and `d` are refitted
//! by least squares over the last frames on the curve, so the drift is followed.

use crate::rigid::rotate;

/// A frame is on the curve within this share of the shortest period when the pivot is
/// sought and refitted (0.5 px at the generator's 10-13 px pitches; an angle 5 mdeg off at a
/// pivot 2000 px away moves the curve by 0.17 px).
pub const FIT_SHARE: f64 = 0.05;
/// A frame is judged on the curve within this share of the shortest period, and a period
/// off it within this share of that period ([`crate::cycle::slipped_by`]).
pub const JUDGE_SHARE: f64 = 0.25;
/// What a proposal pays for explaining a frame as a period off the curve (against 1 gained
/// for a frame on it).
pub const SLIP_COST: f64 = 0.5;
/// What a proposal pays for a frame it does not explain at all: a device that turns about
/// a point leaves none, except a frame measured wrong.
pub const UNEXPLAINED_COST: f64 = 2.0;
/// The largest share of the frames a pivot may leave unexplained.
pub const MAX_UNEXPLAINED: f64 = 0.1;
/// Proposals put each frame on the curve or a period off it, up to this many shortest
/// periods.
pub const PROPOSAL_REACH: f64 = 2.5;
/// How far the best proposal's score must lead every proposal that puts some frame half a
/// period elsewhere.
pub const MARGIN: f64 = 2.0;
/// Fewest frames on the curve for a pivot.
pub const MIN_ON_CURVE: usize = 3;
/// Frames on the curve that the refit keeps (the newest).
pub const WINDOW: usize = 64;
/// After this many frames in a row that the curve does not explain (neither on it nor a
/// period off), the pivot is dropped for the run: the device does not turn about it.
pub const MAX_MISSES: usize = 8;
/// Before a pivot is found, it is sought again after every this many frames.
pub const SEEK_EVERY: usize = 4;
/// A frame is judged only at an angle up to this many times the largest the fit saw (the
/// curve's error grows with the angle: the pivot from frames at up to a fifth of the
/// angle, each 0.1 px off, misses by about 0.5 px there, against the judging tolerance of
/// a quarter period; slips come at the swing's end, beyond the right frames).
pub const EXTRAPOLATE: f64 = 5.0;

/// Where the curve puts the reference point at `angle` (radians): `(I - R) u + d`.
pub fn predict(u: [f64; 2], d: [f64; 2], angle: f64) -> [f64; 2] {
    let r = rotate(angle, u);
    [u[0] - r[0] + d[0], u[1] - r[1] + d[1]]
}

/// How far translation `t` at `angle` lies from the curve of pivot `u` and drift `d`.
fn off_curve(u: [f64; 2], d: [f64; 2], angle: f64, t: [f64; 2]) -> [f64; 2] {
    let q = predict(u, d, angle);
    [t[0] - q[0], t[1] - q[1]]
}

/// The shift that an offset `r` from the curve at `angle` is: zero within `tol` of it, a
/// lattice vector turned by the angle within `tol` of that ([`crate::cycle::slipped_by`]),
/// or None.
fn shift_of(r: [f64; 2], angle: f64, lattice: &[[f64; 2]], tol: f64) -> Option<[f64; 2]> {
    if r[0].hypot(r[1]) < tol {
        Some([0.0; 2])
    } else {
        crate::cycle::slipped_by(r, angle, lattice, tol)
    }
}

/// The pivot (relative to the reference point) that puts translation `t` on the curve at
/// `angle` with no drift; None at a zero angle.
pub fn pivot_of(angle: f64, t: [f64; 2]) -> Option<[f64; 2]> {
    // (I - R) = [[1 - c, -s], [s, 1 - c]] for rotate's R = [[c, s], [-s, c]]
    let (s, c) = angle.sin_cos();
    let a = 1.0 - c;
    let det = a * a + s * s;
    if det < 1e-18 {
        return None;
    }
    Some([(a * t[0] + s * t[1]) / det, (-s * t[0] + a * t[1]) / det])
}

/// A pivot found from the frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pivot {
    /// The pivot relative to the reference point, px.
    pub u: [f64; 2],
    /// The drift, px.
    pub d: [f64; 2],
    /// The largest |angle| among the frames on the curve, radians.
    pub span: f64,
    /// The rms distance of those frames from the curve, px.
    pub rms: f64,
    /// How many frames it was fitted to.
    pub fitted: usize,
}

impl Pivot {
    /// Whether a frame at `angle` may be judged against the curve ([`EXTRAPOLATE`]; the
    /// lattice's shortest period `short` finite).
    fn judges(&self, angle: f64, short: f64) -> bool {
        short.is_finite() && angle.abs() <= EXTRAPOLATE * self.span.max(1e-9)
    }
}

/// How a curve explains a frame: on it (a zero shift), a period off it (the shift, a
/// lattice vector turned by the frame's angle), or not at all (None); within `tol` px.
fn explain(
    u: [f64; 2],
    angle: f64,
    t: [f64; 2],
    lattice: &[[f64; 2]],
    tol: f64,
) -> Option<[f64; 2]> {
    shift_of(off_curve(u, [0.0; 2], angle, t), angle, lattice, tol)
}

fn shortest(lattice: &[[f64; 2]]) -> f64 {
    crate::cycle::shortest_period(lattice)
}

/// A proposal's score: +1 per frame on its curve, 1 - [`SLIP_COST`] per frame a period off
/// it, -[`UNEXPLAINED_COST`] per frame it does not explain.
fn score(explained: &[Option<[f64; 2]>]) -> f64 {
    explained
        .iter()
        .map(|e| match e {
            Some(s) if s == &[0.0; 2] => 1.0,
            Some(_) => 1.0 - SLIP_COST,
            None => -UNEXPLAINED_COST,
        })
        .sum()
}

/// The consensus pivot of `points` (angle in radians, translation in px; frame 0's drift, 0)
/// over the lattice of the structure's periods, or None where no proposal leads clearly
/// (see the module's text), it leaves more than [`MAX_UNEXPLAINED`] of the frames
/// unexplained, or fewer than [`MIN_ON_CURVE`] frames with a non-zero angle pin it.
pub fn consensus(points: &[(f64, [f64; 2])], lattice: &[[f64; 2]]) -> Option<Pivot> {
    let short = shortest(lattice);
    if !short.is_finite() {
        return None;
    }
    let tol = FIT_SHARE * short;
    let explain_all = |u: [f64; 2]| -> Vec<Option<[f64; 2]>> {
        points
            .iter()
            .map(|(a, t)| explain(u, *a, *t, lattice, tol))
            .collect()
    };
    // proposals: each frame, on the curve or a near period off it
    let near: Vec<[f64; 2]> = std::iter::once([0.0; 2])
        .chain(
            lattice
                .iter()
                .filter(|l| l[0].hypot(l[1]) <= PROPOSAL_REACH * short)
                .copied(),
        )
        .collect();
    let mut proposals: Vec<(f64, [f64; 2])> = Vec::new();
    for (a, t) in points {
        for l in &near {
            let q = rotate(*a, *l);
            if let Some(u) = pivot_of(*a, [t[0] - q[0], t[1] - q[1]]) {
                proposals.push((score(&explain_all(u)), u));
            }
        }
    }
    let best = *proposals.iter().max_by(|a, b| a.0.total_cmp(&b.0))?;
    // a different hypothesis: one that puts some frame half a period elsewhere
    let differs = |u: [f64; 2]| {
        points.iter().any(|(a, _)| {
            let (p, q) = (predict(u, [0.0; 2], *a), predict(best.1, [0.0; 2], *a));
            (p[0] - q[0]).hypot(p[1] - q[1]) > 0.5 * short
        })
    };
    let rival = proposals
        .iter()
        .filter(|p| differs(p.1))
        .map(|p| p.0)
        .fold(f64::NEG_INFINITY, f64::max);
    if best.0 - rival < MARGIN {
        return None;
    }
    // the refit over every frame it explains, each shifted onto its curve
    let how = explain_all(best.1);
    let unexplained = how.iter().filter(|e| e.is_none()).count();
    if unexplained as f64 > MAX_UNEXPLAINED * points.len() as f64 {
        return None;
    }
    let on: Vec<(f64, [f64; 2])> = points
        .iter()
        .zip(&how)
        .filter_map(|((a, t), e)| e.map(|s| (*a, [t[0] - s[0], t[1] - s[1]])))
        .collect();
    let fit = refit(&on, Some([0.0; 2]))?;
    (fit.rms < 0.5 * tol).then_some(fit)
}

/// Least squares of `u` (and `d`, unless `d` is given) over frames on the curve; None when
/// the angles do not determine it (fewer than [`MIN_ON_CURVE`] with a non-zero angle, or a
/// singular system).
pub fn refit(points: &[(f64, [f64; 2])], d: Option<[f64; 2]>) -> Option<Pivot> {
    let turning = points.iter().filter(|(a, _)| a.abs() > 1e-9).count();
    if turning < MIN_ON_CURVE {
        return None;
    }
    // rows of (I - R): x: [1 - c, -s], y: [s, 1 - c]; with d free, +[1, 0] / [0, 1]
    // (fixed-size normal equations: no allocation in the per-frame path)
    let d0 = d.unwrap_or([0.0; 2]);
    let mut ata = nalgebra::Matrix4::<f64>::zeros();
    let mut atb = nalgebra::Vector4::<f64>::zeros();
    for (a, t) in points {
        let (s, c) = a.sin_cos();
        let rows: [([f64; 4], f64); 2] = [
            ([1.0 - c, -s, 1.0, 0.0], t[0] - d0[0]),
            ([s, 1.0 - c, 0.0, 1.0], t[1] - d0[1]),
        ];
        for (row, b) in rows {
            for i in 0..4 {
                atb[i] += row[i] * b;
                for j in 0..4 {
                    ata[(i, j)] += row[i] * row[j];
                }
            }
        }
    }
    let x = if d.is_some() {
        let m = ata.fixed_view::<2, 2>(0, 0).into_owned();
        let v = m.lu().solve(&atb.fixed_rows::<2>(0).into_owned())?;
        nalgebra::Vector4::new(v[0], v[1], 0.0, 0.0)
    } else {
        ata.lu().solve(&atb)?
    };
    let u = [x[0], x[1]];
    let d = d.unwrap_or_else(|| [x[2], x[3]]);
    let ss: f64 = points
        .iter()
        .map(|(a, t)| {
            let p = predict(u, d, *a);
            (t[0] - p[0]).powi(2) + (t[1] - p[1]).powi(2)
        })
        .sum();
    Some(Pivot {
        u,
        d,
        span: points.iter().map(|(a, _)| a.abs()).fold(0.0, f64::max),
        rms: (ss / points.len() as f64).sqrt(),
        fitted: points.len(),
    })
}

/// The shift by which a frame at `angle` and translation `t` lies off the pivot's curve:
/// zero on it, a lattice vector (turned by the angle) a period off, within
/// [`JUDGE_SHARE`] of the shortest period; None where the curve does not explain it.
pub fn shift_off(p: &Pivot, angle: f64, t: [f64; 2], lattice: &[[f64; 2]]) -> Option<[f64; 2]> {
    let tol = JUDGE_SHARE * shortest(lattice);
    shift_of(off_curve(p.u, p.d, angle, t), angle, lattice, tol)
}

/// What the curve says of a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PivotVerdict {
    /// On the curve.
    On,
    /// A period off the curve: the translation a period back, on it.
    Slipped([f64; 2]),
    /// Not judged (no pivot yet, an angle beyond what it was fitted over, or a frame the
    /// curve does not explain).
    NotJudged,
    /// A period off the curve, and so every frame for as long as a slip lasts at most
    /// (`seek_from / 2` frames in a row): the device itself moved (a knock by about a
    /// period), or the curve was wrong. The pivot is dropped for the rest of the run.
    Moved,
}

/// The pivot of a run, followed from frame to frame.
#[derive(Debug, Clone, Default)]
pub struct PivotLine {
    pivot: Option<Pivot>,
    /// The run's first frames, offered before a pivot was found (angle, translation).
    pending: Vec<(f64, [f64; 2])>,
    /// The last frames on the curve, for the refit (the newest last).
    window: Vec<(f64, [f64; 2])>,
    misses: usize,
    /// Frames in a row a period off the curve (judged or placed), since the last on it.
    slips: usize,
    /// The pivot was dropped ([`MAX_MISSES`], [`PivotVerdict::Moved`]): not sought again.
    dropped: bool,
    /// Pending frames a consensus is sought from at most.
    seek_from: usize,
    /// The last frame [`PivotLine::seed`] offered.
    seeded: Option<u64>,
}

impl PivotLine {
    /// A line that seeks its pivot from up to `seek_from` frames (one or a few cycles).
    pub fn new(seek_from: usize) -> Self {
        Self {
            seek_from: seek_from.max(MIN_ON_CURVE + 1),
            ..Self::default()
        }
    }

    /// The pivot, once found.
    pub fn pivot(&self) -> Option<&Pivot> {
        self.pivot.as_ref()
    }

    /// Whether a frame a period off the curve may be measured again at the pose on it: while
    /// the frames in a row off it are at most a quarter of `seek_from` (half a cycle of a
    /// strobed run; a slip at the swing's end lasts a few phases, a knock of the device every
    /// frame after it).
    pub fn may_place(&self) -> bool {
        self.pivot.is_some() && self.slips <= self.seek_from / 4
    }

    /// Whether a frame lies on the curve (within [`JUDGE_SHARE`] of a period), without
    /// judging it.
    pub fn on_curve(&self, angle: f64, t: [f64; 2], lattice: &[[f64; 2]]) -> bool {
        self.pivot
            .is_some_and(|p| shift_off(&p, angle, t, lattice) == Some([0.0; 2]))
    }

    /// Frames whose poses are known before they are judged (a learning cycle, frames up to
    /// sequence number `through`): the pivot is sought from them at once, and those frames
    /// are not offered again when they are judged.
    pub fn seed(&mut self, points: &[(f64, [f64; 2])], through: u64, lattice: &[[f64; 2]]) {
        self.pending.extend_from_slice(points);
        self.seeded = Some(through);
        self.seek(lattice);
    }

    fn seek(&mut self, lattice: &[[f64; 2]]) {
        if let Some(p) = consensus(&self.pending, lattice) {
            let tol = FIT_SHARE * shortest(lattice);
            // the frames it explains, on its curve
            self.window = self
                .pending
                .iter()
                .filter_map(|(a, t)| {
                    explain(p.u, *a, *t, lattice, tol).map(|s| (*a, [t[0] - s[0], t[1] - s[1]]))
                })
                .collect();
            self.pivot = Some(p);
            self.misses = 0;
        }
    }

    /// Judges frame `seq`, measured `ok` at `angle` (radians) and translation `t`, against the
    /// curve, and follows the curve with it where it lies on it. Before a pivot is found
    /// the frame is collected, and the pivot sought.
    pub fn judge(
        &mut self,
        seq: u64,
        angle: f64,
        t: [f64; 2],
        lattice: &[[f64; 2]],
    ) -> PivotVerdict {
        let short = shortest(lattice);
        let Some(p) = self.pivot else {
            // sought from the run's first frames only (drift 0), every [`SEEK_EVERY`] of them
            if !self.dropped
                && self.pending.len() < self.seek_from
                && self.seeded.is_none_or(|s| seq > s)
            {
                self.pending.push((angle, t));
                if self.pending.len().is_multiple_of(SEEK_EVERY) {
                    self.seek(lattice);
                }
            }
            return PivotVerdict::NotJudged;
        };
        if !p.judges(angle, short) {
            return PivotVerdict::NotJudged;
        }
        let tol = JUDGE_SHARE * short;
        let shift = shift_of(off_curve(p.u, p.d, angle, t), angle, lattice, tol);
        if shift == Some([0.0; 2]) {
            (self.misses, self.slips) = (0, 0);
            if self.window.len() == WINDOW {
                self.window.remove(0);
            }
            self.window.push((angle, t));
            // the window spans the pivot's angles: both refitted; otherwise the drift only
            let wide = self.window.iter().map(|(a, _)| a.abs()).fold(0.0, f64::max) >= 0.5 * p.span;
            let fit = if wide {
                refit(&self.window, None)
            } else {
                refit(&self.window, Some(p.d))
            };
            if let Some(mut f) = fit.filter(|f| f.rms < FIT_SHARE * short) {
                f.span = f.span.max(p.span);
                self.pivot = Some(f);
            }
            return PivotVerdict::On;
        }
        if let Some(l) = shift {
            self.misses = 0;
            self.slips += 1;
            if self.slips >= self.seek_from / 2 {
                self.drop_pivot();
                return PivotVerdict::Moved;
            }
            return PivotVerdict::Slipped([t[0] - l[0], t[1] - l[1]]);
        }
        self.misses += 1;
        if self.misses >= MAX_MISSES {
            self.drop_pivot();
        }
        PivotVerdict::NotJudged
    }

    /// Not sought again: the run's first frames did not show a lasting one.
    fn drop_pivot(&mut self) {
        self.pivot = None;
        self.dropped = true;
    }

    /// Where the curve puts a frame that its own image, or a check against other frames,
    /// cannot place: on the curve (`Some(None)`, within [`FIT_SHARE`]), a period off it
    /// (`Some(Some(back))`), or not placed.
    /// The frame does not change the curve, only the count of frames in a row off it.
    pub fn place(
        &mut self,
        angle: f64,
        t: [f64; 2],
        lattice: &[[f64; 2]],
    ) -> Option<Option<[f64; 2]>> {
        let p = self.pivot?;
        let short = shortest(lattice);
        if !p.judges(angle, short) {
            return None;
        }
        let r = off_curve(p.u, p.d, angle, t);
        // on it within the fit's own tolerance: every pose a period away lies at least
        // (1 - FIT_SHARE) of a period off
        if r[0].hypot(r[1]) < FIT_SHARE * short {
            self.slips = 0;
            return Some(None);
        }
        let back = crate::cycle::slipped_by(r, angle, lattice, JUDGE_SHARE * short)
            .map(|l| [t[0] - l[0], t[1] - l[1]])?;
        self.slips += 1;
        Some(Some(back))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PITCH: f64 = 12.0;

    fn lattice() -> Vec<[f64; 2]> {
        let mut l = Vec::new();
        for i in -2i32..=2 {
            for j in -2i32..=2 {
                if (i, j) != (0, 0) {
                    l.push([i as f64 * PITCH, j as f64 * PITCH]);
                }
            }
        }
        l
    }

    /// A pivot 1500 px left of the reference point, a 16-phase sinusoid of 0.8 deg p-p.
    fn cycle(phases: usize, amp_deg: f64) -> Vec<(f64, [f64; 2])> {
        let u = [-1500.0, 300.0];
        (0..phases)
            .map(|k| {
                let ph = std::f64::consts::TAU * k as f64 / phases as f64;
                let a = (amp_deg * (ph + 0.5).sin() - amp_deg * 0.5f64.sin()).to_radians();
                (a, predict(u, [0.0; 2], a))
            })
            .collect()
    }

    #[test]
    fn the_curve_passes_through_the_pivot_s_own_motion() {
        let u = [-800.0, 250.0];
        for a in [-0.08, -0.01, 0.003, 0.05] {
            let t = predict(u, [0.0; 2], a);
            let q = pivot_of(a, t).unwrap();
            assert!(
                (q[0] - u[0]).abs() < 1e-6 && (q[1] - u[1]).abs() < 1e-6,
                "{q:?}"
            );
            // the pivot itself does not move: R (u) + t = u with the pose's convention
            let r = rotate(a, u);
            assert!((r[0] + t[0] - u[0]).abs() < 1e-9 && (r[1] + t[1] - u[1]).abs() < 1e-9);
        }
        assert!(pivot_of(0.0, [0.0; 2]).is_none());
    }

    #[test]
    fn slips_at_the_swing_s_end_do_not_outvote_the_right_frames() {
        // half the frames, those furthest out, a period off (8 phases, as a probe found)
        let mut pts = cycle(8, 0.4);
        let truth = pts.clone();
        let far: Vec<usize> = {
            let mut idx: Vec<usize> = (0..8).collect();
            idx.sort_by(|a, b| pts[*b].1[1].abs().total_cmp(&pts[*a].1[1].abs()));
            idx[..4].to_vec()
        };
        // the plate's lattice turns with it
        for &i in &far {
            let l = rotate(pts[i].0, [0.0, PITCH]);
            pts[i].1 = [pts[i].1[0] - l[0], pts[i].1[1] - l[1]];
        }
        let p = consensus(&pts, &lattice()).expect("a pivot");
        assert!(
            (p.u[0] + 1500.0).abs() < 1.0 && (p.u[1] - 300.0).abs() < 1.0,
            "{p:?}"
        );
        let mut line = PivotLine::new(16);
        line.seed(&pts, 7, &lattice());
        for (i, (a, t)) in pts.iter().enumerate() {
            let v = line.judge(i as u64, *a, *t, &lattice());
            if far.contains(&i) {
                let PivotVerdict::Slipped(back) = v else {
                    panic!("frame {i}: {v:?}");
                };
                assert!((back[0] - truth[i].1[0]).hypot(back[1] - truth[i].1[1]) < 1e-9);
            } else {
                assert_eq!(v, PivotVerdict::On, "frame {i}");
            }
        }
    }

    #[test]
    fn frames_slipped_by_different_periods_are_explained_by_the_right_pivot() {
        // 12 phases: only the frames near zero motion right, the others off by one of
        // three lattice vectors (as on a probe's seed 8133, 1-1.4 pitches off)
        let truth = cycle(12, 0.45);
        let slips = [[0.0, -PITCH], [-PITCH, PITCH], [-PITCH, -PITCH]];
        let pts: Vec<(f64, [f64; 2])> = truth
            .iter()
            .enumerate()
            .map(|(k, &(a, t))| {
                if t[0].hypot(t[1]) < 0.2 * PITCH {
                    (a, t)
                } else {
                    let l = rotate(a, slips[k % 3]);
                    (a, [t[0] + l[0], t[1] + l[1]])
                }
            })
            .collect();
        let right = pts.iter().zip(&truth).filter(|(p, t)| p.1 == t.1).count();
        assert!((2..6).contains(&right), "{right} right frames");
        let p = consensus(&pts, &lattice()).expect("a pivot");
        assert!(
            (p.u[0] + 1500.0).abs() < 1.0 && (p.u[1] - 300.0).abs() < 1.0,
            "{p:?}"
        );
        for ((a, t), (_, tt)) in pts.iter().zip(&truth) {
            let s = shift_off(&p, *a, *t, &lattice()).expect("explained");
            assert!((t[0] - s[0] - tt[0]).hypot(t[1] - s[1] - tt[1]) < 1e-6);
        }
    }

    #[test]
    fn a_knock_by_a_period_drops_the_pivot_within_a_cycle() {
        let mut line = PivotLine::new(16);
        line.seed(&cycle(16, 0.4), 15, &lattice());
        assert!(line.may_place());
        // every frame after the knock a period off: placed for up to a quarter of
        // seek_from, then only judged, then the pivot is dropped for good
        let mut verdicts = Vec::new();
        for k in 0..16u64 {
            let (a, t) = cycle(16, 0.4)[k as usize];
            let l = rotate(a, [PITCH, 0.0]);
            verdicts.push((
                line.judge(16 + k, a, [t[0] + l[0], t[1] + l[1]], &lattice()),
                line.may_place(),
            ));
        }
        let moved = verdicts
            .iter()
            .position(|v| v.0 == PivotVerdict::Moved)
            .expect("dropped");
        assert_eq!(moved, 7, "{verdicts:?}");
        assert!(
            verdicts[..4]
                .iter()
                .all(|v| matches!(v.0, PivotVerdict::Slipped(_)) && v.1)
        );
        assert!(verdicts[4..7].iter().all(|v| !v.1));
        assert!(line.pivot().is_none());
        assert!(verdicts[8..].iter().all(|v| v.0 == PivotVerdict::NotJudged));
    }

    #[test]
    fn no_pivot_where_the_device_translates_or_the_frames_disagree() {
        // a shuttle: translations of many px, the angle noise only
        let pts: Vec<(f64, [f64; 2])> = (0..16)
            .map(|k| {
                let ph = std::f64::consts::TAU * k as f64 / 16.0;
                let noise = 1e-5 * ((k * 7919) % 13) as f64 - 6e-5;
                (noise, [15.0 * ph.sin(), 0.0])
            })
            .collect();
        assert!(consensus(&pts, &lattice()).is_none());
        // too few frames
        assert!(consensus(&cycle(16, 0.4)[..3], &lattice()).is_none());
    }

    #[test]
    fn drift_is_followed_and_a_device_that_stops_turning_about_it_drops_it() {
        let mut line = PivotLine::new(16);
        line.seed(&cycle(16, 0.4), 15, &lattice());
        assert!(line.pivot().is_some());
        let u = line.pivot().unwrap().u;
        // 0.01 px of drift per frame (1.6 px over 10 cycles): never judged off
        for k in 0..160 {
            let (a, t0) = cycle(16, 0.4)[k % 16];
            let drift = 0.01 * (k + 16) as f64;
            let t = [t0[0] + drift, t0[1] - 0.5 * drift];
            assert_eq!(
                line.judge(16 + k as u64, a, t, &lattice()),
                PivotVerdict::On,
                "frame {k}"
            );
        }
        assert!((line.pivot().unwrap().u[0] - u[0]).abs() < 5.0);
        // a period off: placed back; a frame the curve cannot place: not judged, and the
        // pivot is dropped after MAX_MISSES of them
        let (a, t0) = cycle(16, 0.4)[4];
        let d = line.pivot().unwrap().d;
        let t = [t0[0] + d[0], t0[1] + d[1] + PITCH];
        assert!(matches!(
            line.judge(200, a, t, &lattice()),
            PivotVerdict::Slipped(_)
        ));
        assert_eq!(
            line.place(a, t, &lattice()).unwrap().map(|b| b[1].round()),
            Some((t[1] - PITCH).round())
        );
        for _ in 0..MAX_MISSES {
            assert_eq!(
                line.judge(201, a, [t[0] + 5.0, t[1] + 5.5], &lattice()),
                PivotVerdict::NotJudged
            );
        }
        assert!(line.pivot().is_none());
    }
}
