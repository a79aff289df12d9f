//! Per-cycle bookkeeping of a periodic recording, as a pure state machine: frames arrive
//! with their (cycle, phase) and their angle (or none, when not measured); when the last
//! phase of a cycle arrives the cycle closes, and a cycle whose N phases were all measured
//! gives its harmonics (per-cycle DFT with propagated errors, [`crate::harmonics`]).
//!
//! The harmonics' standard errors are the larger of two estimates: the propagation of the
//! per-phase standard errors (A.13-A.15, which takes the phases' errors as independent), and,
//! with at least [`JACKKNIFE_MIN_ROIS`] ROIs, the delete-one-ROI jackknife of the cycle
//! ([`harmonics::jackknife`]), which keeps the errors a ROI makes alike in every phase (a
//! static pattern it sees, a flaw in its template): those move the p-p of every cycle the
//! same way and are invisible to the propagation. Neither sees an error that all ROIs share.
//!
//! Policy: a cycle closes at its last phase (N - 1). A frame of another cycle than the open
//! one starts that cycle afresh, so a cycle with a lost or unmeasured phase gives no
//! harmonics (its row in rotation.csv still says why), and never mixes phases of two cycles.

use crate::harmonics::{self, Harmonic, HarmonicsPlan};
use rustfft::num_complex::Complex64;

/// Fewest ROIs for the jackknife's standard errors (with fewer its own scatter is too large
/// to lean on).
pub const JACKKNIFE_MIN_ROIS: usize = 8;

/// What a closed cycle gives.
#[derive(Debug, Clone, PartialEq)]
pub struct ClosedCycle<'a> {
    pub cycle: u64,
    /// The harmonics 1..=k and the mean angle, when every phase was measured and N >= 3.
    pub harmonics: Option<(&'a [Harmonic], f64)>,
}

/// The open cycle's angles and the harmonic plan.
pub struct CycleTracker {
    phases: usize,
    cycle: u64,
    angles: Vec<f64>,
    ses: Vec<f64>,
    measured: Vec<bool>,
    /// ROIs of the leave-one-out replicates (0 until a frame brings them).
    rois: usize,
    /// Per ROI, per phase: the change of the phase's angle with that ROI left out.
    leave_out: Vec<f64>,
    /// Harmonics reported per cycle (0 when N < 3).
    reportable: usize,
    plan: Option<HarmonicsPlan>,
    out: Vec<Harmonic>,
    closed: u64,
    /// The relative scale uncertainty each p-p SE includes ([`widen_by_scale`]).
    scale_se: f64,
}

impl CycleTracker {
    /// A tracker for `phases` phases per cycle, reporting up to `harmonics` harmonics.
    pub fn new(phases: usize, harmonics: usize) -> Self {
        let phases = phases.max(1);
        let reportable = harmonics::reportable(phases, harmonics);
        Self {
            phases,
            cycle: 0,
            angles: vec![f64::NAN; phases],
            ses: vec![f64::NAN; phases],
            measured: vec![false; phases],
            rois: 0,
            leave_out: Vec::new(),
            reportable,
            plan: (reportable > 0).then(|| HarmonicsPlan::new(phases)),
            out: vec![Harmonic::default(); reportable],
            closed: 0,
            scale_se: 0.0,
        }
    }

    /// Sets the relative scale uncertainty every cycle's p-p SE includes
    /// ([`widen_by_scale`]; 0 by default).
    pub fn set_scale_se(&mut self, scale_se: f64) {
        self.scale_se = scale_se;
    }

    /// Harmonics each complete cycle reports (0 when N < 3).
    pub fn reportable(&self) -> usize {
        self.reportable
    }

    /// Cycles closed so far (complete or not).
    pub fn closed(&self) -> u64 {
        self.closed
    }

    /// Takes one frame's result: `measured` = (angle, standard error, and per ROI the change
    /// of the angle with that ROI left out, empty if not known), degrees, or None.
    /// Returns the cycle this frame closed, if it was the last phase.
    pub fn push(
        &mut self,
        cycle: u64,
        phase: usize,
        measured: Option<(f64, f64, &[f64])>,
    ) -> Option<ClosedCycle<'_>> {
        let phase = phase % self.phases;
        if cycle != self.cycle {
            self.cycle = cycle;
            self.measured.iter_mut().for_each(|m| *m = false);
        }
        match measured {
            Some((a, se, leave_out)) => {
                self.angles[phase] = a;
                self.ses[phase] = se;
                self.measured[phase] = true;
                if !leave_out.is_empty() && leave_out.len() != self.rois {
                    self.rois = leave_out.len();
                    self.leave_out = vec![0.0; self.rois * self.phases];
                }
                for i in 0..self.rois {
                    self.leave_out[i * self.phases + phase] =
                        leave_out.get(i).copied().unwrap_or(0.0);
                }
            }
            None => self.measured[phase] = false,
        }
        if phase + 1 != self.phases {
            return None;
        }
        self.closed += 1;
        let complete = self.measured.iter().all(|&m| m);
        let harmonics = match (&mut self.plan, complete) {
            (Some(plan), true) => {
                let mean = plan.analyze(&self.angles, &self.ses, &mut self.out);
                widen_by_jackknife(&mut self.out, self.phases, &self.leave_out);
                widen_by_scale(&mut self.out, self.scale_se);
                Some((&self.out[..], mean))
            }
            _ => None,
        };
        Some(ClosedCycle { cycle, harmonics })
    }
}

/// Adds a relative uncertainty of the motion's scale (common to every frame, see
/// [`crate::plan::FrameEstimator::scale_se`]) to each harmonic's p-p SE: `hypot(pp_se,
/// scale_se * pp)`. The phase does not depend on the scale.
pub fn widen_by_scale(out: &mut [Harmonic], scale_se: f64) {
    for h in out.iter_mut() {
        h.pp_se = h.pp_se.hypot(scale_se * h.pp);
    }
}

/// Raises each harmonic's standard errors to the delete-one-ROI jackknife's where that is
/// larger (see the module's description), with at least [`JACKKNIFE_MIN_ROIS`] ROIs.
/// `leave_out` holds, ROI after ROI, each phase's change of angle with that ROI left out
/// (`phases` values per ROI; empty: nothing to do).
pub fn widen_by_jackknife(out: &mut [Harmonic], phases: usize, leave_out: &[f64]) {
    if phases == 0 || leave_out.len() < JACKKNIFE_MIN_ROIS * phases {
        return;
    }
    for h in out.iter_mut() {
        let xk = Complex64::from_polar(h.pp * phases as f64 / 4.0, h.phase);
        let reps = leave_out.chunks_exact(phases);
        if let Some((pp_se, phase_se, used)) = harmonics::jackknife(xk, h.k, phases, reps)
            && used >= JACKKNIFE_MIN_ROIS
        {
            h.pp_se = h.pp_se.max(pp_se);
            h.phase_se = h.phase_se.max(phase_se);
        }
    }
}

/// Whether the translation `t` of a frame moved from `prev` (the same phase of the previous
/// cycle) by about one of `periods` (content shifts in reference axes, rotated by `angle`,
/// radians): within a quarter period of it. In a periodic recording the same phase of
/// consecutive cycles sits at nearly the same pose, so such a jump means one of the two
/// estimates slipped by a period.
pub fn jumped_a_period(t: [f64; 2], prev: [f64; 2], angle: f64, periods: &[[f64; 2]]) -> bool {
    let d = [t[0] - prev[0], t[1] - prev[1]];
    periods.iter().any(|p| {
        let q = crate::rigid::rotate(angle, *p);
        let len = q[0].hypot(q[1]);
        (d[0] - q[0]).hypot(d[1] - q[1]) < 0.25 * len
    })
}

/// The smooth path of a strobed recording's poses from frame to frame: a resonating device
/// moves smoothly with the drive's phase, so a frame's translation follows from the last
/// three `ok` frames before it by quadratic (Lagrange) extrapolation, to within what that
/// extrapolation missed on the frames before. A pose a whole period off that path slipped by
/// a period, even where the same phase of the previous cycle slipped alike (a plate with weak
/// grain of its own beside strong static content: the image's own evidence, pulled towards
/// the reference, favours the pose one period nearer zero motion at every swing's end).
///
/// Which of the two slipped, the frame or the path, the path alone cannot tell: it is
/// trusted while it is *anchored*, that is, joined without a break to the reference (frame
/// 0, whose pose is exact), or, after a break, once three of its points agree with the poses
/// of their phases on an anchored path. An anchored path that a frame leaves by a period
/// takes the frame back by that period ([`PathVerdict::Slipped`]); a path that is not
/// anchored can only say that the two disagree ([`PathVerdict::CannotTell`]).
#[derive(Debug, Clone)]
pub struct Trajectory {
    /// The last path points: sequence number, phase, translation (the newest last), at most 3.
    last: Vec<(u64, usize, [f64; 2])>,
    /// What the extrapolation missed on the last frames, px, each over the size of its
    /// extrapolation's error term ([`lagrange`]), at most 3 (the newest last).
    missed: Vec<f64>,
    anchored: bool,
    /// Per phase: its last translation on an anchored path.
    anchor: Vec<Option<[f64; 2]>>,
}

/// Where [`Trajectory::place`] puts a frame that its image cannot place.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Placement {
    /// On a path smooth enough to tell every pose shifted by a period from it: the frame's
    /// own pose, which the path vouches for.
    Vouched,
    /// On the path, but the path is not smooth enough to vouch for it.
    OnPath,
    /// A period off the path: the translation on the path.
    Back([f64; 2]),
    /// Not placed (no anchored path, or one too rough to tell).
    Unplaced,
}

/// What [`Trajectory::check`] says of a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PathVerdict {
    /// On the path, or not judged.
    Pass,
    /// One period off an anchored path: the translation on the path.
    Slipped([f64; 2]),
    /// One period off a path that is not anchored.
    CannotTell,
}

/// The extrapolation's expected miss (the largest of the last ones, scaled to this frame's
/// distance from its points) must be within this share of the shortest period for
/// [`Trajectory::check`] to judge a frame. A right frame is then taken for a slipped one only
/// where the extrapolation misses by three quarters of a period (3.75 times the expected
/// miss), a slipped one caught where it misses by less than a quarter.
pub const TRAJECTORY_MARGIN: f64 = 0.2;

/// How much more than a pure sinusoid's the path's third derivative may be before the
/// extrapolation has missed anything: room for a second harmonic of half the first's
/// amplitude (whose third derivative is 8 times its amplitude's share), or a sinusoid
/// sampled at half as many phases as the run says.
pub const FIRST_MISS_FACTOR: f64 = 4.0;

/// [`TRAJECTORY_MARGIN`] for [`Placement::Vouched`]: half of it, so that the path vouches
/// for a frame its image cannot place only where its extrapolation would have to miss by
/// ten times its expected miss to put a frame a period off on the path.
pub const VOUCH_MARGIN: f64 = 0.1;

/// The longest gap, in frames, between the path's points (frames that were not `ok`); a
/// longer one breaks the path.
const TRAJECTORY_GAP: u64 = 4;

/// The quadratic through the three points at `x`, per axis, and the size of its error term
/// there, `|(x - x0)(x - x1)(x - x2)|` (the factor of the third derivative).
fn lagrange(pts: &[(u64, usize, [f64; 2]); 3], x: u64) -> ([f64; 2], f64) {
    let xs = pts.map(|p| p.0 as f64);
    let x = x as f64;
    let mut y = [0.0; 2];
    for (i, p) in pts.iter().enumerate() {
        let l: f64 = (0..3)
            .filter(|&j| j != i)
            .map(|j| (x - xs[j]) / (xs[i] - xs[j]))
            .product();
        y[0] += l * p.2[0];
        y[1] += l * p.2[1];
    }
    (y, xs.iter().map(|xi| (x - xi).abs()).product())
}

impl Trajectory {
    /// A path for `phases` strobe phases, anchored at the run's start.
    pub fn new(phases: usize) -> Self {
        Self {
            last: Vec::with_capacity(3),
            missed: Vec::with_capacity(3),
            anchored: true,
            anchor: vec![None; phases.max(1)],
        }
    }

    /// Judges frame `seq` of `phase` (an `ok` one: translation `t`, angle `angle` in radians)
    /// against the path of the frames before it, where the extrapolation's expected miss is
    /// within [`TRAJECTORY_MARGIN`] of the shortest of `periods` (the lattice: candidate
    /// periods and their combinations): within a quarter of that shortest period of a
    /// lattice shift off it ([`slipped_by`]) is [`PathVerdict::Slipped`] on an anchored path
    /// (which then goes on through the translation on it) and [`PathVerdict::CannotTell`] on
    /// another (which then breaks).
    pub fn check(
        &mut self,
        seq: u64,
        phase: usize,
        t: [f64; 2],
        angle: f64,
        periods: &[[f64; 2]],
    ) -> PathVerdict {
        if self.breaks_at(seq) {
            self.break_off();
        }
        let phase = phase % self.anchor.len();
        let shortest = shortest_period(periods);
        let predicted = <&[_; 3]>::try_from(&self.last[..])
            .ok()
            .map(|pts| lagrange(pts, seq));
        let per_w = self.expected_miss();
        let expected = |w: f64| per_w * w;
        let judged = predicted.filter(|(_, w)| expected(*w) <= TRAJECTORY_MARGIN * shortest);
        let slip = judged.and_then(|(p, _)| {
            slipped_by([t[0] - p[0], t[1] - p[1]], angle, periods, 0.25 * shortest)
        });
        let verdict = match slip {
            // the lattice shift the frame slipped by, taken back
            Some(q) if self.anchored => PathVerdict::Slipped([t[0] - q[0], t[1] - q[1]]),
            Some(_) => PathVerdict::CannotTell,
            None => PathVerdict::Pass,
        };
        let on_path = match verdict {
            PathVerdict::CannotTell => {
                self.break_off();
                return verdict;
            }
            PathVerdict::Pass => {
                if let Some((p, w)) = predicted {
                    let miss = (t[0] - p[0]).hypot(t[1] - p[1]);
                    // a miss of a quarter period not judged: the path may have slipped here
                    if judged.is_none() && miss > 0.25 * shortest {
                        self.anchored = false;
                    }
                    push_keep(&mut self.missed, miss / w, 3);
                }
                t
            }
            PathVerdict::Slipped(back) => back,
        };
        push_keep(&mut self.last, (seq, phase, on_path), 3);
        if !self.anchored && self.last.len() == 3 {
            // anchored again where the path agrees with the anchored poses of its phases
            self.anchored = self.last.iter().all(|(_, ph, x)| {
                self.anchor[*ph].is_some_and(|a| (a[0] - x[0]).hypot(a[1] - x[1]) < 0.25 * shortest)
            });
        }
        if self.anchored {
            self.anchor[phase] = Some(on_path);
        }
        verdict
    }

    /// Whether frame `seq` cannot continue the path: not after its last point, or more than
    /// [`TRAJECTORY_GAP`] frames after it.
    fn breaks_at(&self, seq: u64) -> bool {
        self.last
            .last()
            .is_some_and(|(s, _, _)| seq <= *s || seq - *s > TRAJECTORY_GAP)
    }

    /// The expected miss per unit of the extrapolation's error term: the largest of the
    /// last misses, or, before the extrapolation has missed anything (the run's first
    /// frames, or after a break), [`Trajectory::first_miss`]; NaN (nothing to judge by)
    /// without either.
    fn expected_miss(&self) -> f64 {
        if self.missed.is_empty() {
            self.first_miss()
        } else {
            self.missed.iter().fold(f64::NAN, |m, v| v.max(m))
        }
    }

    /// The expected miss per unit of the extrapolation's error term before any miss was
    /// measured: the error term's factor is a third of the path's third derivative, and a
    /// sinusoid at the drive's frequency, `2 pi / phases` radians per frame, has a third
    /// derivative that large times its first; [`FIRST_MISS_FACTOR`] times that, with the
    /// first derivative the steepest slope between the path's points. NaN without 3 points.
    fn first_miss(&self) -> f64 {
        if self.last.len() < 3 {
            return f64::NAN;
        }
        let h = std::f64::consts::TAU / self.anchor.len() as f64;
        let slope = self
            .last
            .windows(2)
            .map(|p| {
                let (a, b) = (p[0], p[1]);
                (b.2[0] - a.2[0]).hypot(b.2[1] - a.2[1]) / (b.0 - a.0) as f64
            })
            .fold(0.0, f64::max);
        FIRST_MISS_FACTOR * h * h * slope / 6.0
    }

    /// Where the path places frame `seq` of `phase` (translation `t`) that its own image
    /// cannot place: the period check found a pose shifted by whole periods to fit about as
    /// well. Only an anchored path places anything, and only where its extrapolation's
    /// expected miss (measured, or [`Trajectory::first_miss`] before any) is small against the
    /// shortest of `periods`: within [`VOUCH_MARGIN`] of it and `t` within a quarter of that
    /// period of the extrapolation, so that every pose shifted by a period lies at least
    /// three quarters of one off it, [`Placement::Vouched`]; within [`TRAJECTORY_MARGIN`],
    /// [`Placement::OnPath`] there, or [`Placement::Back`] where `t` lies a lattice shift off
    /// it. Each of those three continues the path through the placed translation, as
    /// [`Trajectory::check`] does; [`Placement::Unplaced`] leaves the path as it was (the
    /// frame is a gap in it, as one that is not `ok`).
    pub fn place(
        &mut self,
        seq: u64,
        phase: usize,
        t: [f64; 2],
        angle: f64,
        periods: &[[f64; 2]],
    ) -> Placement {
        if !self.anchored || self.breaks_at(seq) {
            return Placement::Unplaced;
        }
        let Ok(pts) = <&[_; 3]>::try_from(&self.last[..]) else {
            return Placement::Unplaced;
        };
        let (p, w) = lagrange(pts, seq);
        let shortest = shortest_period(periods);
        let expected = self.expected_miss() * w;
        let miss = (t[0] - p[0]).hypot(t[1] - p[1]);
        // (NaN, no miss to go by: not judged)
        let judged = expected <= TRAJECTORY_MARGIN * shortest;
        let placed = if !judged {
            return Placement::Unplaced;
        } else if miss < 0.25 * shortest {
            push_keep(&mut self.missed, miss / w, 3);
            if expected <= VOUCH_MARGIN * shortest {
                Placement::Vouched
            } else {
                Placement::OnPath
            }
        } else if let Some(q) =
            slipped_by([t[0] - p[0], t[1] - p[1]], angle, periods, 0.25 * shortest)
        {
            Placement::Back([t[0] - q[0], t[1] - q[1]])
        } else {
            return Placement::Unplaced;
        };
        let at = match placed {
            Placement::Back(b) => b,
            _ => t,
        };
        push_keep(&mut self.last, (seq, phase, at), 3);
        let phases = self.anchor.len();
        self.anchor[phase % phases] = Some(at);
        placed
    }

    /// Continues the path through frame `seq` of `phase` at `t`, taken as right (a pose of
    /// the learning cycle placed by [`unwrap_cycle`]): the path is anchored from there on.
    pub fn seed(&mut self, seq: u64, phase: usize, t: [f64; 2]) {
        if self.breaks_at(seq) {
            self.last.clear();
            self.missed.clear();
        }
        if let Ok(pts) = <&[_; 3]>::try_from(&self.last[..]) {
            let (p, w) = lagrange(pts, seq);
            push_keep(&mut self.missed, (t[0] - p[0]).hypot(t[1] - p[1]) / w, 3);
        }
        push_keep(&mut self.last, (seq, phase, t), 3);
        let phases = self.anchor.len();
        self.anchor[phase % phases] = Some(t);
        self.anchored = true;
    }

    /// Breaks the path (a gap of more than [`TRAJECTORY_GAP`] frames, or a disagreement it
    /// cannot resolve): it is anchored again as [`Trajectory`] says.
    fn break_off(&mut self) {
        self.last.clear();
        self.missed.clear();
        self.anchored = false;
    }
}

/// The largest second difference (per frame squared, px) that [`unwrap_cycle`] accepts in
/// the path it makes, as a share of the shortest period (a sinusoid of 13.5 px p-p at 16
/// phases: 1.0 px); beside gaps a slip adds less, and [`unwrap_cycle`] asks for less there.
pub const UNWRAP_ROUGHNESS: f64 = 0.15;

/// The learning cycle's path, unwrapped: a strobed recording's frames of its first cycle,
/// `pts` (each its frame's offset from the reference, translation and angle in radians; the
/// reference first, at offset 0 and zero translation; offsets below `phases`, in order,
/// steps of at most [`TRAJECTORY_GAP`] frames, the cycle's end included), may each have
/// slipped by a shift
/// of `lattice` (within `reach` px). The shifts that make the cycle smoothest, closed on
/// itself (the cycle's next frame is the reference again): those that minimise the sum of
/// the squared second differences, by dynamic programming over each frame's candidate
/// shifts (none, or a lattice shift turned by its angle). None where even the smoothest
/// has a second difference above [`UNWRAP_ROUGHNESS`] of the shortest period, or above a
/// third of what a slip by that period adds where it adds least (beside gaps) (a path too
/// fast to tell a slip from its own curvature), or where `pts` is not as said. Any other
/// choice of shifts than the one returned then has a second difference well above the
/// largest of the returned path's, the reference's being fixed: the smooth cycle is
/// unique.
pub fn unwrap_cycle(
    pts: &[(u64, [f64; 2], f64)],
    phases: usize,
    lattice: &[[f64; 2]],
    reach: f64,
) -> Option<Vec<[f64; 2]>> {
    let shortest = shortest_period(lattice);
    let m = pts.len();
    let gaps_ok = pts
        .windows(2)
        .all(|w| w[1].0 > w[0].0 && w[1].0 - w[0].0 <= TRAJECTORY_GAP)
        && pts
            .last()
            .is_some_and(|l| (phases as u64) > l.0 && phases as u64 - l.0 <= TRAJECTORY_GAP);
    if m < 4 || pts[0].0 != 0 || !gaps_ok || !shortest.is_finite() {
        return None;
    }
    let cands: Vec<Vec<[f64; 2]>> = pts
        .iter()
        .enumerate()
        .map(|(i, &(_, _, a))| {
            let mut c = vec![[0.0, 0.0]];
            if i > 0 {
                c.extend(
                    lattice
                        .iter()
                        .filter(|p| p[0].hypot(p[1]) <= reach)
                        .map(|p| crate::rigid::rotate(a, *p)),
                );
            }
            c
        })
        .collect();
    let x = |j: usize| {
        if j < m {
            pts[j].0 as f64
        } else {
            (pts[j - m].0 + phases as u64) as f64
        }
    };
    let u = |j: usize, q: [f64; 2]| {
        let t = pts[j % m].1;
        [t[0] - q[0], t[1] - q[1]]
    };
    // twice the second divided difference at j (the second difference on a unit grid):
    // the weights of its three points (the middle one's taken away)
    let weights = |j: usize| {
        let (x0, x1, x2) = (x(j - 2), x(j - 1), x(j));
        let k = 2.0 / (x2 - x0);
        [
            k / (x1 - x0),
            k * (1.0 / (x2 - x1) + 1.0 / (x1 - x0)),
            k / (x2 - x1),
        ]
    };
    let d2 = |j: usize, a: [f64; 2], b: [f64; 2], c: [f64; 2]| {
        let [w0, w1, w2] = weights(j);
        let (ua, ub, uc) = (u(j - 2, a), u(j - 1, b), u(j, c));
        [
            w0 * ua[0] - w1 * ub[0] + w2 * uc[0],
            w0 * ua[1] - w1 * ub[1] + w2 * uc[1],
        ]
    };
    let sq = |v: [f64; 2]| v[0] * v[0] + v[1] * v[1];
    let mut best: Option<(f64, Vec<usize>)> = None;
    for q1 in 0..cands[1].len() {
        // states (shift index of frame j - 1, of frame j), their cost and back pointers
        let mut back: Vec<Vec<usize>> = Vec::with_capacity(m);
        // frame 0's only shift (none), frame 1's q1
        let mut cost_ab = vec![f64::INFINITY; cands[1].len()];
        cost_ab[q1] = 0.0;
        for j in 2..m {
            let (na, nb, nc) = (cands[j - 2].len(), cands[j - 1].len(), cands[j].len());
            let mut next = vec![f64::INFINITY; nb * nc];
            let mut bp = vec![0usize; nb * nc];
            for a in 0..na {
                for b in 0..nb {
                    let c0 = cost_ab[a * nb + b];
                    if !c0.is_finite() {
                        continue;
                    }
                    for c in 0..nc {
                        let v = c0 + sq(d2(j, cands[j - 2][a], cands[j - 1][b], cands[j][c]));
                        if v < next[b * nc + c] {
                            next[b * nc + c] = v;
                            bp[b * nc + c] = a;
                        }
                    }
                }
            }
            back.push(bp);
            cost_ab = next;
        }
        // the cycle closed: the reference (shift 0) and frame 1 (shift q1) come again
        let (nb, nc) = (cands[m - 2].len(), cands[m - 1].len());
        for b in 0..nb {
            for c in 0..nc {
                let c0 = cost_ab[b * nc + c];
                if !c0.is_finite() {
                    continue;
                }
                let (qb, qc) = (cands[m - 2][b], cands[m - 1][c]);
                let v = c0
                    + sq(d2(m, qb, qc, [0.0, 0.0]))
                    + sq(d2(m + 1, qc, [0.0, 0.0], cands[1][q1]));
                if best.as_ref().is_none_or(|(bv, _)| v < *bv) {
                    let mut idx = vec![0usize; m];
                    idx[1] = q1;
                    (idx[m - 2], idx[m - 1]) = (b, c);
                    for j in (2..m).rev() {
                        idx[j - 2] = back[j - 2][idx[j - 1] * cands[j].len() + idx[j]];
                    }
                    best = Some((v, idx));
                }
            }
        }
    }
    let (_, idx) = best?;
    let q: Vec<[f64; 2]> = idx.iter().enumerate().map(|(j, &i)| cands[j][i]).collect();
    let rough = (2..m + 2)
        .map(|j| {
            let s = |k: usize| if k < m { q[k] } else { q[k - m] };
            sq(d2(j, s(j - 2), s(j - 1), s(j))).sqrt()
        })
        .fold(0.0, f64::max);
    // what a slip by the shortest period at one frame adds to the second differences it
    // enters (the largest of them), at the frame where that is least (beside gaps): the
    // path's own roughness must stay under a third of it, so that a slip is never smoother
    let signal = (1..m)
        .map(|i| {
            (2..m + 2)
                .flat_map(|j| (0..3).map(move |r| (j, r)))
                .filter(|&(j, r)| (j - 2 + r) % m == i)
                .map(|(j, r)| weights(j)[r])
                .fold(0.0, f64::max)
        })
        .fold(f64::INFINITY, f64::min)
        * shortest;
    (rough <= UNWRAP_ROUGHNESS * shortest && 3.0 * rough < signal).then_some(q)
}

/// The shift of the lattice `periods` (content shifts in reference axes: the candidate
/// periods and their combinations, e.g. `plan::period_lattice`), rotated by `angle`
/// (radians), that lies within `tol` px of `d`, the nearest where several do; None where
/// none does (shifts shorter than `2 tol` are not taken).
pub fn slipped_by(d: [f64; 2], angle: f64, periods: &[[f64; 2]], tol: f64) -> Option<[f64; 2]> {
    periods
        .iter()
        .filter(|p| p[0].hypot(p[1]) > 2.0 * tol)
        .map(|p| crate::rigid::rotate(angle, *p))
        .map(|q| (q, (d[0] - q[0]).hypot(d[1] - q[1])))
        .filter(|(_, e)| *e < tol)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(q, _)| q)
}

/// The length of the shortest of `periods` (content shifts, px), infinite without one.
pub fn shortest_period(periods: &[[f64; 2]]) -> f64 {
    periods
        .iter()
        .map(|p| p[0].hypot(p[1]))
        .fold(f64::INFINITY, f64::min)
}

/// Appends `v` to `buf`, keeping its last `n` values.
fn push_keep<T>(buf: &mut Vec<T>, v: T, n: usize) {
    if buf.len() == n {
        buf.remove(0);
    }
    buf.push(v);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A relative scale uncertainty adds to the p-p SE in quadrature, in proportion to the
    /// p-p, and leaves the phase alone; a frame's SE without it gives the SE back.
    #[test]
    fn scale_uncertainty_widens_the_pp_only() {
        let mut hs = vec![Harmonic {
            pp: 0.4,
            pp_se: 3e-4,
            phase: 0.5,
            phase_se: 0.01,
            ..Harmonic::default()
        }];
        widen_by_scale(&mut hs, 0.0025);
        assert!((hs[0].pp_se - (3e-4f64).hypot(0.0025 * 0.4)).abs() < 1e-15);
        assert_eq!((hs[0].phase, hs[0].phase_se), (0.5, 0.01));
        let (se, angle, scale) = (0.0012f64, -0.3f64, 0.0025f64);
        let total = se.hypot(scale * angle);
        let back = crate::plan::without_scale_se(total, angle, scale);
        assert!((back - se).abs() < 1e-15, "{back} vs {se}");
        // never below 0 (an SE that was not widened)
        assert_eq!(crate::plan::without_scale_se(1e-4, 1.0, 0.01), 0.0);
    }

    /// A sinusoid's path sampled 16 times a cycle (12 px of swing, the 13.3 px periods of
    /// the generator's holes): the frames at the swing's end one period nearer zero are
    /// caught and put back on the path, every right one passes; a frame left out is bridged.
    #[test]
    fn a_frame_a_period_off_the_smooth_path_is_caught() {
        let periods = [[13.3, 0.0], [0.0, 13.3], [-13.3, 0.0], [0.0, -13.3]];
        let truth = |k: u64| {
            let x = 2.0 * std::f64::consts::PI * k as f64 / 16.0;
            [0.2 * x.cos(), 6.0 - 6.0 * x.cos()]
        };
        let slip = |t: [f64; 2]| [t[0], t[1] - 13.3];
        let mut path = Trajectory::new(16);
        let mut caught = Vec::new();
        for k in 0..48u64 {
            let slipped = (5..=10).contains(&(k % 16));
            let t = if slipped { slip(truth(k)) } else { truth(k) };
            match path.check(k, (k % 16) as usize, t, 0.0, &periods) {
                PathVerdict::Slipped(back) => {
                    caught.push(k);
                    let want = truth(k);
                    assert!(
                        (back[0] - want[0]).hypot(back[1] - want[1]) < 1e-9,
                        "{k}: {back:?}"
                    );
                }
                v => assert!(!slipped && v == PathVerdict::Pass, "frame {k}: {v:?}"),
            }
        }
        let want: Vec<u64> = (0..48).filter(|k| (5..=10).contains(&(k % 16))).collect();
        assert_eq!(caught, want);
        // a frame left out (not `ok`) before a slipped one: judged from the three before
        let mut gap = Trajectory::new(16);
        for k in 0..24u64 {
            let t = if k == 21 { slip(truth(k)) } else { truth(k) };
            if k == 20 {
                continue;
            }
            let v = gap.check(k, (k % 16) as usize, t, 0.0, &periods);
            assert_eq!(v != PathVerdict::Pass, k == 21, "frame {k}: {v:?}");
        }
        // a long gap breaks the path: a slip after it only disagrees with the new path until
        // that path agrees with the anchored poses of its phases again
        let mut broken = Trajectory::new(16);
        for k in 0..16u64 {
            broken.check(k, k as usize, truth(k), 0.0, &periods);
        }
        for k in 24..28u64 {
            assert_eq!(
                broken.check(k, (k % 16) as usize, truth(k), 0.0, &periods),
                PathVerdict::Pass
            );
        }
        // phases 8-11 agreed with the first cycle's: anchored again
        assert!(matches!(
            broken.check(28, 12, slip(truth(28)), 0.0, &periods),
            PathVerdict::Slipped(_)
        ));
        // a slip by a combination of periods (4 along the rows, -3 across), given the
        // lattice: caught and taken back by it
        let lattice: Vec<[f64; 2]> = (-5..=5)
            .flat_map(|i| (-5..=5).map(move |j| [6.5 * i as f64, 6.5 * j as f64]))
            .filter(|p| p != &[0.0, 0.0])
            .collect();
        let mut far = Trajectory::new(16);
        for k in 0..16u64 {
            let mut t = truth(k);
            if k == 14 {
                t = [t[0] + 26.0, t[1] - 19.5];
            }
            let v = far.check(k, k as usize, t, 0.0, &lattice);
            match v {
                PathVerdict::Slipped(back) => {
                    assert_eq!(k, 14);
                    let want = truth(k);
                    assert!((back[0] - want[0]).hypot(back[1] - want[1]) < 1e-9);
                }
                _ => assert!(k != 14 && v == PathVerdict::Pass, "frame {k}: {v:?}"),
            }
        }
        // a path that swings too fast for its extrapolation is not judged
        let mut fast = Trajectory::new(8);
        for k in 0..32u64 {
            let x = 2.0 * std::f64::consts::PI * k as f64 / 8.0;
            let t = [0.0, 40.0 * x.sin() - if k % 8 == 2 { 13.3 } else { 0.0 }];
            assert_eq!(
                fast.check(k, (k % 8) as usize, t, 0.0, &periods),
                PathVerdict::Pass,
                "frame {k}"
            );
        }
    }

    /// A slip in the run's first frames, before the extrapolation has missed anything (the
    /// 650 / 350 DN plate with weak grain, seed 3001: frames 3-9 of the first cycle `ok` and
    /// one diagonal period, 18.9 px, off): judged from what a sinusoid at the drive's
    /// frequency through the first three points would miss, caught and taken back; a path
    /// that swings too fast for that (40 px at 8 phases) is still not judged.
    #[test]
    fn a_slip_in_the_first_frames_is_caught() {
        let periods = [[13.3, 0.0], [0.0, 13.3], [-13.3, 0.0], [0.0, -13.3]];
        let lattice = crate::plan::period_lattice(&periods, 40.0);
        let truth = |k: u64| {
            let x = std::f64::consts::TAU * k as f64 / 16.0;
            [-0.2 * x.sin(), 6.75 - 6.75 * x.cos()]
        };
        let mut path = Trajectory::new(16);
        for k in 0..16u64 {
            let t = truth(k);
            let slipped = (3..=9).contains(&k);
            let seen = if slipped {
                [t[0] - 13.3, t[1] - 13.3]
            } else {
                t
            };
            match path.check(k, k as usize, seen, 0.0, &lattice) {
                PathVerdict::Slipped(back) => {
                    assert!(slipped, "frame {k} taken for a slip");
                    assert!(
                        (back[0] - t[0]).hypot(back[1] - t[1]) < 1e-9,
                        "{k}: {back:?}"
                    );
                }
                v => assert!(!slipped && v == PathVerdict::Pass, "frame {k}: {v:?}"),
            }
        }
        let mut fast = Trajectory::new(8);
        for k in 0..4u64 {
            let x = std::f64::consts::TAU * k as f64 / 8.0;
            let t = [0.0, 40.0 * x.sin() - if k == 3 { 13.3 } else { 0.0 }];
            assert_eq!(
                fast.check(k, k as usize, t, 0.0, &periods),
                PathVerdict::Pass
            );
        }
    }

    /// The learning cycle of the 650 / 350 DN plate with weak grain (seed 3004): frames 2
    /// and 3 not measured, 4-9 one period nearer zero motion (one of them diagonally): the
    /// unwrapped cycle takes each slip back and nothing else; the same cycle swinging too
    /// fast for its sampling (60 px p-p at 8 phases) is not unwrapped.
    #[test]
    fn the_learning_cycle_is_unwrapped_to_its_smooth_path() {
        let periods = [[13.3, 0.0], [0.0, 13.3], [-13.3, 0.0], [0.0, -13.3]];
        let lattice = crate::plan::period_lattice(&periods, 40.0);
        let truth = |k: u64, n: f64, a: f64| {
            let x = std::f64::consts::TAU * k as f64 / n;
            [-0.2 * x.sin(), a - a * x.cos()]
        };
        let slip = |k: u64| match k {
            4..=9 if k == 6 => [-13.3, -13.3],
            4..=9 => [0.0, -13.3],
            _ => [0.0, 0.0],
        };
        let pts: Vec<(u64, [f64; 2], f64)> = (0..16u64)
            .filter(|k| !(2..=3).contains(k))
            .map(|k| {
                let (t, q) = (truth(k, 16.0, 6.75), slip(k));
                (k, [t[0] + q[0], t[1] + q[1]], 0.0)
            })
            .collect();
        let q = unwrap_cycle(&pts, 16, &lattice, 30.0).expect("a smooth cycle");
        for (&(k, _, _), q) in pts.iter().zip(&q) {
            let want = slip(k);
            assert!(
                (q[0] - want[0]).hypot(q[1] - want[1]) < 1e-9,
                "frame {k}: {q:?}"
            );
        }
        // nothing slipped: nothing taken back
        let right: Vec<_> = (0..16u64).map(|k| (k, truth(k, 16.0, 6.75), 0.0)).collect();
        let q = unwrap_cycle(&right, 16, &lattice, 30.0).unwrap();
        assert!(q.iter().all(|q| q == &[0.0, 0.0]));
        let fast: Vec<_> = (0..8u64).map(|k| (k, truth(k, 8.0, 30.0), 0.0)).collect();
        assert_eq!(unwrap_cycle(&fast, 8, &lattice, 30.0), None);
        // a curved path (24 px p-p: second differences up to 1.85 px) is unwrapped from
        // every frame, but not where a frame sits between two gaps of 3, where a slip by a
        // period would add only 3 px
        let curved: Vec<_> = (0..16u64).map(|k| (k, truth(k, 16.0, 12.0), 0.0)).collect();
        assert!(unwrap_cycle(&curved, 16, &lattice, 30.0).is_some());
        let sparse: Vec<_> = curved
            .iter()
            .filter(|p| ![2, 3, 5, 6].contains(&p.0))
            .copied()
            .collect();
        assert_eq!(unwrap_cycle(&sparse, 16, &lattice, 30.0), None);
        // not from the reference, or 4 frames in a row missing: not unwrapped
        assert_eq!(unwrap_cycle(&right[1..], 16, &lattice, 30.0), None);
        let gap: Vec<_> = right
            .iter()
            .filter(|p| !(3..=6).contains(&p.0))
            .copied()
            .collect();
        assert_eq!(unwrap_cycle(&gap, 16, &lattice, 30.0), None);
    }

    /// A frame whose image cannot tell the periods apart: the anchored path vouches for it
    /// where it lies on the path (and it joins the path), never where it lies a period off,
    /// nor where the path is too rough to tell, nor before the path has a miss to go by.
    #[test]
    fn the_smooth_path_vouches_only_for_a_frame_on_it() {
        let periods = [[13.3, 0.0], [0.0, 13.3], [-13.3, 0.0], [0.0, -13.3]];
        let truth = |k: u64| {
            let x = std::f64::consts::TAU * k as f64 / 16.0;
            [0.2 * x.cos(), 6.0 - 6.0 * x.cos()]
        };
        let mut path = Trajectory::new(16);
        // frames 0-2 make the path: nothing to place a frame by before them
        for k in 0..3u64 {
            assert_eq!(
                path.clone().place(k, k as usize, truth(k), 0.0, &periods),
                Placement::Unplaced
            );
            path.check(k, k as usize, truth(k), 0.0, &periods);
        }
        path.check(3, 3, truth(3), 0.0, &periods);
        for k in 4..40u64 {
            let t = truth(k);
            let off = [t[0], t[1] - 13.3];
            assert!(matches!(
                path.clone().place(k, (k % 16) as usize, off, 0.0, &periods),
                Placement::Back(b) if (b[0] - t[0]).hypot(b[1] - t[1]) < 1e-9
            ));
            // a third of a period off the path: not placed either
            let between = [t[0] + 4.5, t[1]];
            assert_eq!(
                path.clone()
                    .place(k, (k % 16) as usize, between, 0.0, &periods),
                Placement::Unplaced
            );
            if k % 3 == 0 {
                let p = path.place(k, (k % 16) as usize, t, 0.0, &periods);
                assert_eq!(p, Placement::Vouched, "{k}");
            } else {
                assert_eq!(
                    path.check(k, (k % 16) as usize, t, 0.0, &periods),
                    PathVerdict::Pass
                );
            }
        }
        // the frames vouched for are on the path: a slip after them is still caught
        let t = truth(40);
        assert!(matches!(
            path.check(40, 8, [t[0], t[1] - 13.3], 0.0, &periods),
            PathVerdict::Slipped(_)
        ));
        // a path not anchored (after a long gap, a period off the anchored poses of its
        // phases) vouches for nothing, not even a frame on it
        let mut broken = path.clone();
        let shifted = |k: u64| [truth(k)[0] + 13.3, truth(k)[1]];
        for k in 50..54u64 {
            broken.check(k, (k % 16) as usize, shifted(k), 0.0, &periods);
        }
        assert_eq!(
            broken.place(54, 6, shifted(54), 0.0, &periods),
            Placement::Unplaced
        );
        // a path whose extrapolation misses by more than a tenth of a period: too rough
        let mut rough = Trajectory::new(8);
        for k in 0..16u64 {
            let x = std::f64::consts::TAU * k as f64 / 8.0;
            rough.check(k, (k % 8) as usize, [0.0, 12.0 * x.sin()], 0.0, &periods);
        }
        let x = std::f64::consts::TAU * 16.0 / 8.0;
        assert!(!matches!(
            rough.place(16, 0, [0.0, 12.0 * x.sin()], 0.0, &periods),
            Placement::Vouched
        ));
    }

    #[test]
    fn a_jump_of_one_period_is_told_from_drift() {
        let periods = [[13.3, 0.0], [0.0, 13.3], [-13.3, 0.0], [0.0, -13.3]];
        assert!(jumped_a_period([13.1, 0.2], [0.0, 0.0], 0.0, &periods));
        assert!(jumped_a_period([0.3, -13.0], [0.0, 0.0], 0.0, &periods));
        // drift of a fraction of a pixel, or half a period: no
        assert!(!jumped_a_period([0.4, -0.2], [0.0, 0.0], 0.0, &periods));
        assert!(!jumped_a_period([6.6, 0.0], [0.0, 0.0], 0.0, &periods));
        // the period turns with the plate
        let a = 10f64.to_radians();
        let q = crate::rigid::rotate(a, [13.3, 0.0]);
        assert!(jumped_a_period(q, [0.0, 0.0], a, &periods));
        assert!(!jumped_a_period([1.0, 1.0], [1.0, 1.0], 0.0, &[]));
    }

    fn sine(n: usize, pp: f64, phase: f64) -> Vec<f64> {
        (0..n)
            .map(|k| 0.5 * pp * (std::f64::consts::TAU * k as f64 / n as f64 + phase).cos())
            .collect()
    }

    #[test]
    fn a_complete_cycle_gives_its_harmonics_at_the_last_phase() {
        let n = 8;
        let mut t = CycleTracker::new(n, 3);
        assert_eq!(t.reportable(), 3);
        let a = sine(n, 0.4, 0.3);
        for (k, &v) in a.iter().enumerate().take(n - 1) {
            assert!(t.push(5, k, Some((v, 1e-3, &[]))).is_none());
        }
        let c = t
            .push(5, n - 1, Some((a[n - 1], 1e-3, &[])))
            .expect("closes");
        assert_eq!(c.cycle, 5);
        let (h, mean) = c.harmonics.expect("complete");
        assert!((h[0].pp - 0.4).abs() < 1e-12, "pp {}", h[0].pp);
        assert!((h[0].phase - 0.3).abs() < 1e-12, "phase {}", h[0].phase);
        assert!(mean.abs() < 1e-12);
        assert_eq!(t.closed(), 1);
    }

    /// ROIs that each err alike in every phase (here: each one's leave-out change scales
    /// with the angle) widen the reported SEs; the noise SEs stay the propagated ones.
    #[test]
    fn the_jackknife_widens_the_whole_se_and_keeps_the_noise_se() {
        let (n, rois) = (8, 12);
        let a = sine(n, 0.4, 0.3);
        let mut t = CycleTracker::new(n, 1);
        let mut closed = None;
        for (k, &v) in a.iter().enumerate() {
            // ROI i left out moves the angle by (i - 5.5) * 1e-3 of itself
            let loo: Vec<f64> = (0..rois).map(|i| (i as f64 - 5.5) * 1e-3 * v).collect();
            closed = t
                .push(0, k, Some((v, 1e-6, &loo)))
                .map(|c| c.harmonics.expect("complete").0[0]);
        }
        let h = closed.expect("closes");
        assert!(h.pp_noise_se < 1e-5, "{h:?}");
        // jackknife: sqrt((m-1)/m sum d_i^2) with d_i = (i - 5.5) 1e-3 pp
        let want = (11.0 / 12.0
            * (0..rois)
                .map(|i| ((i as f64 - 5.5) * 1e-3 * 0.4).powi(2))
                .sum::<f64>())
        .sqrt();
        assert!(
            (h.pp_se - want).abs() < 0.02 * want,
            "{} vs {want}",
            h.pp_se
        );
        assert!(h.phase_noise_se <= h.phase_se);
    }

    #[test]
    fn an_unmeasured_phase_closes_the_cycle_without_harmonics() {
        let n = 4;
        let mut t = CycleTracker::new(n, 3);
        t.push(0, 0, Some((0.1, 1e-3, &[])));
        t.push(0, 1, None);
        t.push(0, 2, Some((0.1, 1e-3, &[])));
        let c = t.push(0, 3, Some((0.1, 1e-3, &[]))).unwrap();
        assert_eq!(c.harmonics, None);
        // the next cycle is complete again: the gap does not carry over
        for k in 0..3 {
            t.push(1, k, Some((0.0, 1e-3, &[])));
        }
        assert!(
            t.push(1, 3, Some((0.0, 1e-3, &[])))
                .unwrap()
                .harmonics
                .is_some()
        );
    }

    #[test]
    fn phases_of_two_cycles_never_mix() {
        // cycle 2 loses its last phase; cycle 3 starts: cycle 2's phases must not count
        let n = 3;
        let mut t = CycleTracker::new(n, 3);
        t.push(2, 0, Some((1.0, 1e-3, &[])));
        t.push(2, 1, Some((1.0, 1e-3, &[])));
        let c = t
            .push(3, 2, Some((1.0, 1e-3, &[])))
            .expect("phase 2 closes cycle 3");
        assert_eq!((c.cycle, c.harmonics), (3, None));
        assert_eq!(t.closed(), 1);
    }

    #[test]
    fn fewer_than_three_phases_close_cycles_without_harmonics() {
        let mut t = CycleTracker::new(1, 3);
        assert_eq!(t.reportable(), 0);
        let c = t.push(0, 0, Some((0.2, 1e-3, &[]))).unwrap();
        assert_eq!(c.harmonics, None);
    }
}
