//! Change alarms on the per-cycle harmonics: a pure detector, no IO, so that the sink and any
//! other process that receives the harmonics (a live view, a report over `harmonics.csv`) run
//! the same code and raise the same alarms.
//!
//! # What is watched
//! For every harmonic k whose amplitude stands clearly out of the noise during the baseline
//! (median `pp / pp_se` at least [`Settings::min_snr`]), two series: the p-p of harmonic k and
//! its phase, one value per completed cycle, each with the SE the estimator reported. A crack
//! shows as a step: the p-p drops, the phase shifts.
//!
//! # Model
//! Slow drift is normal in a long run (the resonance phase drifts with temperature, the
//! position drifts, and with it the small position-dependent bias of the p-p), so the
//! baseline is not a constant but a *local linear trend*: a straight line fitted by least
//! squares to the last `baseline_cycles` accepted cycles of the series (the first
//! `baseline_cycles` complete cycles before monitoring starts). Each new cycle is compared with
//! the trend's prediction for it, in units of its noise:
//!
//! `z = (x - prediction) / sigma`, `sigma = max(reported SE, scatter of the baseline about
//! its trend)`. The reported SE here is the cycle's noise SE (`pp_noise_se_deg`, propagated
//! from the frames), not the whole one the ROI jackknife widens: what the recording errs
//! alike in every cycle does not hide a step between cycles.
//!
//! The `max` guards against SEs that are too small (an SE that misses a noise source, e.g.
//! fixed-pattern noise that moves with the drift): the series' own cycle-to-cycle scatter
//! about the trend is then the honest noise level, so a too-small SE cannot flood the run
//! with alarms; an SE that is too large only makes the detector slower, never noisier.
//!
//! The z values feed a two-sided CUSUM (Page 1954; the exact form is under *Thresholds*),
//! alarm when one side exceeds `h`. While a side is above 0 a change is suspected and the
//! baseline is frozen (the suspect cycles wait in `pending`), so a step cannot pull the
//! baseline along before it is detected; once both sides are back at 0 the cycles join the
//! baseline, and a suspicion that lasts [`Settings::max_pending`] cycles without an alarm is
//! a change slower than any step worth the name (drift): its oldest cycle then joins the
//! baseline too, so the baseline follows it.
//!
//! At an alarm the change point is the pending cycle that maximises the likelihood of one
//! step (the `tau` maximising `(sum_{i >= tau} r_i)^2 / n_post` over the standardised
//! residuals `r`), the step's size is the mean residual from there on, and the detector
//! re-arms at once: the cycles from the change point on start a new *segment* of the baseline
//! with its own level and the trend's common slope, so the drift keeps being followed across
//! the step, and the uncertainty of the new level (few cycles at first) enters the
//! allowance for the baseline's error. One alarm per change.
//!
//! # Thresholds, from a false-alarm argument
//! In control, `z = (x - baseline) / sigma` is close to N(0, 1) (with `sigma` the larger of
//! the two noise estimates, at most that), plus the baseline's own error `e`, which is common
//! to all cycles of a suspicion, so the CUSUM cannot average it away. Its standard deviation
//! comes from the trend fit (`sd(e)^2 = sigma_w^2 (1/n + (t - t_mean)^2 / Sxx)`, about
//! `0.3 sigma` one cycle past a 50-cycle window, more right after a change, when the new
//! level rests on few cycles). So the CUSUM is `S+ = max(0, S+ + min(z - k', m))` (and
//! `S-` alike) with:
//! - `k' = k + 3 sd(e) / sigma`, `k = 1.5`: `k` is the reference that detects a step of
//!   `2k = 3 sigma` fastest (Page's design rule; smaller steps hide in the drift the baseline
//!   must follow anyway), and the allowance of 3 standard deviations of the baseline's error
//!   means that unless the baseline is off by more than that (0.3 % of the time), the
//!   in-control increments have a mean of at most `-k` and the bound below applies;
//! - `m = 3.5 < h`: one cycle adds at most `m`, so a single outlying cycle (one bad frame)
//!   never raises an alarm on its own; a step needs at least two cycles;
//! - `h = 5`: by Siegmund's approximation of the in-control average run length of a
//!   one-sided CUSUM, `ARL0 = (exp(2 k b) - 2 k b - 1) / (2 k^2)` with `b = h + 1.166`,
//!   about 2.4e7 cycles per side (clipping and the allowance only lower the statistic, so this
//!   is a lower bound for Gaussian noise). With both sides of the p-p and the phase of two
//!   harmonics (8 one-sided tests): one false alarm in about 3e6 cycles, a 1e-4 chance over
//!   a 300-cycle run. If `sigma` is underestimated by 20 % (the scatter of 50 cycles is
//!   uncertain by about 10 %) the same thresholds act like `k = 1.2, h = 4`: ARL0 still about
//!   8e4 cycles per side.
//!
//! A step of `d` sigma is found after about `(h + 1.166) / (d - k')` cycles, and at the
//! second cycle of the new level at the earliest. Simulated (unit tests below, noise at the
//! SE, the long run's phase drift): no false alarm in 4.9e5 cycles; a 1 % p-p drop (5.5 SE)
//! raised at the 2nd cycle after the drop in 214 of 300 runs, the 3rd in 77, the 4th in 6,
//! the 5th in 3. A short baseline (`baseline_cycles` near 3) has a large `sd(e)`, so the
//! detector is slower there, never noisier.

use serde::{Deserialize, Serialize};
use shared::wire::{HarmonicsMsg, MAX_HARMONICS, harmonics_kind};
use std::collections::VecDeque;

/// The watched quantity of a harmonic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Quantity {
    /// Peak-to-peak amplitude, degrees.
    Pp,
    /// Phase, degrees.
    Phase,
}

impl Quantity {
    /// The word of the `quantity` column of `events.csv`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Pp => "pp",
            Self::Phase => "phase",
        }
    }
}

/// Which way a quantity stepped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    Up,
    Down,
}

impl Direction {
    /// The word of the `direction` column of `events.csv`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Up => "up",
            Self::Down => "down",
        }
    }
}

/// One change alarm (a row of `events.csv`, an entry of `summary.json`'s `alarms`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Alarm {
    /// The cycle whose result raised the alarm (the step began a few cycles before at most).
    pub cycle: u64,
    pub quantity: Quantity,
    /// Harmonic number, 1 = fundamental.
    pub harmonic: u32,
    pub direction: Direction,
    /// The step, in the quantity's unit (degrees for both p-p and phase), signed: the new
    /// level is about `baseline + size`.
    pub size: f64,
    /// The step in units of the per-cycle noise (`max(SE, scatter)`), signed like `size`.
    pub z: f64,
    /// The baseline's value for the alarm's cycle (degrees; a phase in (-180, 180]).
    pub baseline: f64,
}

/// One harmonic of one cycle as the detector reads it (degrees).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    pub pp_deg: f64,
    pub pp_se_deg: f64,
    pub phase_deg: f64,
    pub phase_se_deg: f64,
}

/// The detector's knobs. [`Settings::new`] gives the values argued for in the module docs;
/// only the baseline length is meant to be chosen by a user (`--baseline-cycles`).
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    /// Cycles in the baseline: the first ones before monitoring starts, then the length of
    /// the trend window (at least 3).
    pub baseline_cycles: usize,
    /// CUSUM reference value, in noise units (half the step detected fastest).
    pub k: f64,
    /// CUSUM decision threshold, in noise units.
    pub h: f64,
    /// Most that one cycle adds to a CUSUM, in noise units (below `h`, so that one outlying
    /// cycle never raises an alarm on its own).
    pub max_increment: f64,
    /// Standard deviations of the baseline's own error added to `k` (see the module docs).
    pub baseline_allowance: f64,
    /// A harmonic is watched only if its median `pp / pp_se` over the baseline reaches this:
    /// below it the p-p is biased by the noise (Rice) and the phase is not Gaussian.
    pub min_snr: f64,
    /// A cycle's phase is used only if that cycle's `pp / pp_se` reaches this (a phase of a
    /// vanishing amplitude is noise over +/-180 degrees).
    pub phase_min_snr: f64,
    /// Longest a suspicion may freeze the baseline without an alarm (cycles).
    pub max_pending: usize,
    /// Smallest noise level, degrees: keeps z finite on noise-free input.
    pub sigma_floor: f64,
}

impl Settings {
    /// The defaults of the module docs with a baseline of `baseline_cycles` (raised to 3).
    pub fn new(baseline_cycles: u32) -> Self {
        Self {
            baseline_cycles: (baseline_cycles as usize).max(3),
            k: 1.5,
            h: 5.0,
            max_increment: 3.5,
            baseline_allowance: 3.0,
            min_snr: 10.0,
            phase_min_snr: 3.0,
            max_pending: 16,
            sigma_floor: 1e-9,
        }
    }
}

impl Default for Settings {
    /// [`Settings::new`] with the configuration's default baseline of 50 cycles.
    fn default() -> Self {
        Self::new(50)
    }
}

/// Wraps degrees to (-180, 180].
fn wrap180(d: f64) -> f64 {
    let w = d.rem_euclid(360.0);
    if w > 180.0 { w - 360.0 } else { w }
}

/// A cycle's value in a series.
#[derive(Debug, Clone, Copy)]
struct Point {
    cycle: u64,
    /// The value; a phase is unwrapped against the baseline, so it may leave (-180, 180].
    x: f64,
    se: f64,
    /// Baseline segment (a new one starts at each change).
    segment: u32,
}

/// A cycle that waits while a change is suspected, with its noise level.
#[derive(Debug, Clone, Copy)]
struct Pending {
    point: Point,
    sigma: f64,
}

/// The local linear trend of a baseline window: one level per segment, a common slope.
#[derive(Debug, Clone, Copy)]
struct Fit {
    /// Mean cycle and value of the last segment, and its size.
    t_last: f64,
    x_last: f64,
    n_last: f64,
    slope: f64,
    /// Sum of squared cycle deviations within the segments (0: no slope was fitted).
    sxx: f64,
    /// Scatter of the window about the trend, degrees (0 without degrees of freedom).
    scatter: f64,
    /// Noise level of the window's points: max(scatter, median SE).
    sigma_window: f64,
}

impl Fit {
    fn of(window: &VecDeque<Point>) -> Option<Self> {
        let last_seg = window.back()?.segment;
        // Segment means (the window is in cycle order, so a segment is one run of points).
        let mut segs: Vec<(u32, f64, f64, f64)> = Vec::new(); // (id, n, sum t, sum x)
        for p in window {
            match segs.last_mut() {
                Some(s) if s.0 == p.segment => {
                    s.1 += 1.0;
                    s.2 += p.cycle as f64;
                    s.3 += p.x;
                }
                _ => segs.push((p.segment, 1.0, p.cycle as f64, p.x)),
            }
        }
        let mean = |id: u32| {
            let s = segs.iter().find(|s| s.0 == id).expect("segment of a point");
            (s.2 / s.1, s.3 / s.1, s.1)
        };
        let (mut sxx, mut sxy) = (0.0, 0.0);
        for p in window {
            let (tm, xm, _) = mean(p.segment);
            let dt = p.cycle as f64 - tm;
            sxx += dt * dt;
            sxy += dt * (p.x - xm);
        }
        let fitted_slope = sxx > 0.0;
        let slope = if fitted_slope { sxy / sxx } else { 0.0 };
        let mut rss = 0.0;
        for p in window {
            let (tm, xm, _) = mean(p.segment);
            let r = p.x - xm - slope * (p.cycle as f64 - tm);
            rss += r * r;
        }
        let dof = window.len() as f64 - segs.len() as f64 - f64::from(u8::from(fitted_slope));
        let scatter = if dof >= 1.0 { (rss / dof).sqrt() } else { 0.0 };
        let mut ses: Vec<f64> = window.iter().map(|p| p.se).collect();
        ses.sort_by(f64::total_cmp);
        let median_se = ses[ses.len() / 2];
        let (t_last, x_last, n_last) = mean(last_seg);
        Some(Self {
            t_last,
            x_last,
            n_last,
            slope,
            sxx,
            scatter,
            sigma_window: scatter.max(median_se),
        })
    }

    /// The trend's value at `cycle` (last segment).
    fn predict(&self, cycle: u64) -> f64 {
        self.x_last + self.slope * (cycle as f64 - self.t_last)
    }

    /// Variance of [`Fit::predict`] from the window's noise.
    fn var(&self, cycle: u64) -> f64 {
        let dt = cycle as f64 - self.t_last;
        let lever = if self.sxx > 0.0 {
            dt * dt / self.sxx
        } else {
            0.0
        };
        self.sigma_window * self.sigma_window * (1.0 / self.n_last + lever)
    }
}

/// The CUSUM detector of one series (the p-p or the phase of one harmonic).
#[derive(Debug, Clone)]
struct Series {
    quantity: Quantity,
    harmonic: u32,
    /// Accepted cycles, oldest first, at most `baseline_cycles`.
    window: VecDeque<Point>,
    /// The baseline is complete: new cycles are tested.
    monitoring: bool,
    segment: u32,
    s_hi: f64,
    s_lo: f64,
    /// Cycles since the CUSUM left 0, oldest first (the baseline is frozen meanwhile).
    pending: VecDeque<Pending>,
}

impl Series {
    fn new(quantity: Quantity, harmonic: u32) -> Self {
        Self {
            quantity,
            harmonic,
            window: VecDeque::new(),
            monitoring: false,
            segment: 0,
            s_hi: 0.0,
            s_lo: 0.0,
            pending: VecDeque::new(),
        }
    }

    fn accept(&mut self, p: Point, st: &Settings) {
        self.window.push_back(p);
        while self.window.len() > st.baseline_cycles {
            self.window.pop_front();
        }
    }

    /// Adds the value `x +/- se` of `cycle`; an alarm if it completes a change.
    fn push(&mut self, cycle: u64, x: f64, se: f64, st: &Settings) -> Option<Alarm> {
        if !x.is_finite() {
            return None;
        }
        let se = if se.is_finite() && se > 0.0 { se } else { 0.0 };
        if !self.monitoring {
            // Learning the baseline: a phase is unwrapped against the previous cycle.
            let x = match (self.quantity, self.window.back()) {
                (Quantity::Phase, Some(prev)) => prev.x + wrap180(x - prev.x),
                _ => x,
            };
            let p = Point {
                cycle,
                x,
                se,
                segment: self.segment,
            };
            self.accept(p, st);
            self.monitoring = self.window.len() >= st.baseline_cycles;
            return None;
        }
        let fit = Fit::of(&self.window)?;
        let pred = fit.predict(cycle);
        let x = match self.quantity {
            Quantity::Phase => pred + wrap180(x - pred),
            Quantity::Pp => x,
        };
        let sigma = se.max(fit.scatter).max(st.sigma_floor);
        let z = (x - pred) / sigma;
        // The baseline's own error is common to every cycle of a suspicion (the CUSUM
        // cannot average it away): allow for 3 of its standard deviations.
        let k = st.k + st.baseline_allowance * fit.var(cycle).sqrt() / sigma;
        let point = Point {
            cycle,
            x,
            se,
            segment: self.segment,
        };
        self.pending.push_back(Pending { point, sigma });
        // One cycle adds at most `max_increment` (< h): a single outlier never alarms.
        self.s_hi = (self.s_hi + (z - k).min(st.max_increment)).max(0.0);
        self.s_lo = (self.s_lo + (-z - k).min(st.max_increment)).max(0.0);
        if self.s_hi > st.h || self.s_lo > st.h {
            let direction = if self.s_hi >= self.s_lo {
                Direction::Up
            } else {
                Direction::Down
            };
            return Some(self.alarm(&fit, cycle, direction, st));
        }
        if self.s_hi == 0.0 && self.s_lo == 0.0 {
            // Suspicion over: the waiting cycles were in control after all.
            while let Some(q) = self.pending.pop_front() {
                self.accept(q.point, st);
            }
        } else if self.pending.len() > st.max_pending {
            // Too slow for a step: let the baseline follow.
            if let Some(q) = self.pending.pop_front() {
                self.accept(q.point, st);
            }
        }
        None
    }

    /// Raises the alarm of a change found at `cycle` going `direction`, and re-arms.
    fn alarm(&mut self, fit: &Fit, cycle: u64, direction: Direction, st: &Settings) -> Alarm {
        let sign = match direction {
            Direction::Up => 1.0,
            Direction::Down => -1.0,
        };
        // Change point: maximum likelihood of one step among the pending cycles.
        let r: Vec<f64> = self
            .pending
            .iter()
            .map(|q| (q.point.x - fit.predict(q.point.cycle)) / q.sigma)
            .collect();
        let mut best = (f64::NEG_INFINITY, r.len() - 1);
        let mut tail = 0.0;
        for i in (0..r.len()).rev() {
            tail += r[i];
            let n = (r.len() - i) as f64;
            let score = if tail * sign > 0.0 {
                tail * tail / n
            } else {
                f64::NEG_INFINITY
            };
            if score > best.0 {
                best = (score, i);
            }
        }
        let onset = best.1;
        let post: Vec<Pending> = self.pending.iter().skip(onset).copied().collect();
        let n = post.len() as f64;
        let size = post
            .iter()
            .map(|q| q.point.x - fit.predict(q.point.cycle))
            .sum::<f64>()
            / n;
        let sigma = (post.iter().map(|q| q.sigma * q.sigma).sum::<f64>() / n).sqrt();
        let baseline = fit.predict(cycle);
        let alarm = Alarm {
            cycle,
            quantity: self.quantity,
            harmonic: self.harmonic,
            direction,
            size,
            z: size / sigma,
            baseline: match self.quantity {
                Quantity::Phase => wrap180(baseline),
                Quantity::Pp => baseline,
            },
        };
        // Re-arm: the cycles before the change point belong to the old level, the rest
        // start a new segment.
        let pending: Vec<Pending> = self.pending.drain(..).collect();
        for q in &pending[..onset] {
            self.accept(q.point, st);
        }
        self.segment += 1;
        for q in &pending[onset..] {
            let p = Point {
                segment: self.segment,
                ..q.point
            };
            self.accept(p, st);
        }
        self.s_hi = 0.0;
        self.s_lo = 0.0;
        alarm
    }

    /// The baseline's value for `cycle`, once monitoring (a phase wrapped to (-180, 180]).
    fn baseline(&self, cycle: u64) -> Option<f64> {
        if !self.monitoring {
            return None;
        }
        let v = Fit::of(&self.window)?.predict(cycle);
        Some(match self.quantity {
            Quantity::Phase => wrap180(v),
            Quantity::Pp => v,
        })
    }
}

/// Whether a harmonic is watched.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Watch {
    /// Still in the baseline: the decision comes at its end.
    Undecided,
    Yes,
    /// Its amplitude is not significant: neither series is tested.
    No,
}

#[derive(Debug, Clone)]
struct HarmonicState {
    pp: Series,
    phase: Series,
    watch: Watch,
    /// `pp / pp_se` of the baseline cycles, for the decision.
    snr: Vec<f64>,
}

/// The change detector of one run: feed it every completed cycle's harmonics in cycle
/// order ([`Detector::push`] or [`Detector::push_msg`]); it returns the alarms they raise.
#[derive(Debug, Clone)]
pub struct Detector {
    settings: Settings,
    harmonics: Vec<HarmonicState>,
    last_cycle: Option<u64>,
}

impl Detector {
    pub fn new(settings: Settings) -> Self {
        Self {
            settings,
            harmonics: Vec::new(),
            last_cycle: None,
        }
    }

    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    /// Adds the harmonics of `cycle` (index 0 = harmonic 1). Non-finite values are skipped;
    /// a cycle at or before one already seen is ignored (results come in cycle order).
    pub fn push(&mut self, cycle: u64, harmonics: &[Measurement]) -> Vec<Alarm> {
        if self.last_cycle.is_some_and(|c| cycle <= c) {
            return Vec::new();
        }
        self.last_cycle = Some(cycle);
        let st = &self.settings;
        while self.harmonics.len() < harmonics.len() {
            let k = self.harmonics.len() as u32 + 1;
            self.harmonics.push(HarmonicState {
                pp: Series::new(Quantity::Pp, k),
                phase: Series::new(Quantity::Phase, k),
                watch: Watch::Undecided,
                snr: Vec::new(),
            });
        }
        let mut alarms = Vec::new();
        for (h, m) in self.harmonics.iter_mut().zip(harmonics) {
            if h.watch == Watch::No || !(m.pp_deg.is_finite() && m.pp_se_deg.is_finite()) {
                continue;
            }
            let snr = m.pp_deg / m.pp_se_deg.max(st.sigma_floor);
            if let Some(a) = h.pp.push(cycle, m.pp_deg, m.pp_se_deg, st) {
                alarms.push(a);
            }
            if h.watch == Watch::Undecided {
                h.snr.push(snr);
                if h.pp.monitoring {
                    h.snr.sort_by(f64::total_cmp);
                    let median = h.snr[h.snr.len() / 2];
                    h.watch = if median >= st.min_snr {
                        Watch::Yes
                    } else {
                        Watch::No
                    };
                    h.snr = Vec::new();
                }
            }
            if snr >= st.phase_min_snr
                && let Some(a) = h.phase.push(cycle, m.phase_deg, m.phase_se_deg, st)
            {
                alarms.push(a);
            }
        }
        alarms
    }

    /// Adds a harmonics message: a CYCLE result is pushed, anything else is ignored.
    pub fn push_msg(&mut self, m: &HarmonicsMsg) -> Vec<Alarm> {
        if m.kind != harmonics_kind::CYCLE {
            return Vec::new();
        }
        let n = (m.count as usize).min(MAX_HARMONICS);
        // a step between cycles is measured against what varies from cycle to cycle: an
        // error the recording makes alike in every cycle (the jackknife's part of the whole
        // SE) does not hide it
        let noise = |n: f64, whole: f64| if n.is_finite() { n } else { whole };
        let hs: Vec<Measurement> = (0..n)
            .map(|k| Measurement {
                pp_deg: m.pp_deg[k],
                pp_se_deg: noise(m.pp_noise_se_deg[k], m.pp_se_deg[k]),
                phase_deg: m.phase_deg[k],
                phase_se_deg: noise(m.phase_noise_se_deg[k], m.phase_se_deg[k]),
            })
            .collect();
        self.push(m.cycle, &hs)
    }

    /// The baseline of `quantity` of `harmonic` for `cycle` (what a display draws), when
    /// that series is watched and past its baseline.
    pub fn baseline(&self, harmonic: u32, quantity: Quantity, cycle: u64) -> Option<f64> {
        let h = self.harmonics.get((harmonic as usize).checked_sub(1)?)?;
        if h.watch != Watch::Yes {
            return None;
        }
        match quantity {
            Quantity::Pp => h.pp.baseline(cycle),
            Quantity::Phase => h.phase.baseline(cycle),
        }
    }

    /// Whether `harmonic` is watched: `Some(true)` / `Some(false)` once its baseline is
    /// complete, `None` before.
    pub fn watched(&self, harmonic: u32) -> Option<bool> {
        let h = self.harmonics.get((harmonic as usize).checked_sub(1)?)?;
        match h.watch {
            Watch::Undecided => None,
            Watch::Yes => Some(true),
            Watch::No => Some(false),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Seeded normal deviates (splitmix64 and Box-Muller): no dependency, same on every run.
    struct Normal(u64);

    impl Normal {
        fn uniform(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            ((z >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }
        fn next(&mut self) -> f64 {
            let (u, v) = (self.uniform(), self.uniform());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        }
    }

    /// The long run's harmonic 1 as the pipeline measures it at 320x240: 0.4291 deg p-p
    /// with a per-cycle SE of 0.78 mdeg, phase 30 deg with SE 0.116 deg.
    const PP: f64 = 0.4291;
    const PP_SE: f64 = 0.78e-3;
    const PHASE_SE: f64 = 0.116;

    /// A synthetic run: `truth(cycle) = (pp, phase)` of harmonic 1, measured with Gaussian
    /// noise of sd `noise` x the true SE, reported with SE `se_scale` x the true SE; harmonic
    /// 2 at 3 % of the p-p, harmonic 3 pure noise (zero amplitude).
    fn run(
        cycles: u64,
        seed: u64,
        noise: f64,
        se_scale: f64,
        truth: impl Fn(u64) -> (f64, f64),
    ) -> (Vec<Alarm>, Detector) {
        let mut rng = Normal(seed);
        let mut d = Detector::new(Settings::new(50));
        let mut alarms = Vec::new();
        for c in 0..cycles {
            let (pp, ph) = truth(c);
            let h2_pp = 0.03 * pp;
            let h3 = (PP_SE * rng.next(), PP_SE * rng.next());
            let m = [
                Measurement {
                    pp_deg: pp + noise * PP_SE * rng.next(),
                    pp_se_deg: se_scale * PP_SE,
                    phase_deg: wrap180(ph + noise * PHASE_SE * rng.next()),
                    phase_se_deg: se_scale * PHASE_SE,
                },
                Measurement {
                    pp_deg: h2_pp + noise * PP_SE * rng.next(),
                    pp_se_deg: se_scale * PP_SE,
                    phase_deg: wrap180(2.0 * ph - 60.0 + noise * 3.8 * rng.next()),
                    phase_se_deg: se_scale * 3.8,
                },
                Measurement {
                    pp_deg: h3.0.hypot(h3.1),
                    pp_se_deg: se_scale * PP_SE,
                    phase_deg: h3.1.atan2(h3.0).to_degrees(),
                    phase_se_deg: se_scale * (PP_SE / h3.0.hypot(h3.1)).to_degrees(),
                },
            ];
            alarms.extend(d.push(c, &m));
        }
        (alarms, d)
    }

    /// The generator's long run: the phase drifts linearly by `drift` degrees over 300
    /// cycles; from `crack` on the amplitude is scaled by `1 - drop`.
    fn long_run(crack: u64, drop: f64, drift: f64) -> impl Fn(u64) -> (f64, f64) {
        move |c| {
            let scale = if c >= crack { 1.0 - drop } else { 1.0 };
            (PP * scale, 30.0 + drift * c as f64 / 299.0)
        }
    }

    #[test]
    fn a_7_percent_drop_raises_one_pp_alarm_within_3_cycles() {
        for seed in 0..10 {
            let (alarms, d) = run(300, seed, 1.0, 1.0, long_run(180, 0.07, 4.0));
            assert_eq!(alarms.len(), 1, "seed {seed}: {alarms:?}");
            let a = &alarms[0];
            assert_eq!((a.quantity, a.harmonic), (Quantity::Pp, 1), "{a:?}");
            assert_eq!(a.direction, Direction::Down);
            assert!((180..=183).contains(&a.cycle), "{a:?}");
            let step = -0.07 * PP;
            // the size is the mean of the few cycles after the change: within 3 SE of 1 cycle
            assert!((a.size - step).abs() < 3.0 * PP_SE, "{a:?}");
            // in units of max(SE, scatter): the scatter of the noise (sd = SE) is about SE
            let ratio = a.z / (step / PP_SE);
            assert!((0.75..=1.05).contains(&ratio), "{a:?}");
            assert!((a.baseline - PP).abs() < 3.0 * PP_SE, "{a:?}");
            // re-armed on the new level
            let b = d.baseline(1, Quantity::Pp, 299).unwrap();
            assert!(
                (b - 0.93 * PP).abs() < 2.0 * PP_SE,
                "baseline after the drop {b}"
            );
        }
    }

    #[test]
    fn a_1_percent_drop_is_found_within_5_cycles() {
        for seed in 0..20 {
            let (alarms, _) = run(300, seed, 1.0, 1.0, long_run(180, 0.01, 4.0));
            assert_eq!(alarms.len(), 1, "seed {seed}: {alarms:?}");
            let a = &alarms[0];
            assert_eq!((a.quantity, a.direction), (Quantity::Pp, Direction::Down));
            assert!((180..=185).contains(&a.cycle), "seed {seed}: {a:?}");
        }
    }

    #[test]
    fn linear_phase_drift_without_a_step_raises_nothing() {
        // the long run's 4 degrees, ten times that, and a drift through +/-180
        for (drift, start) in [(4.0, 30.0), (40.0, 30.0), (20.0, 170.0)] {
            for seed in 0..10 {
                let (alarms, d) = run(300, seed, 1.0, 1.0, |c| {
                    (PP, start + drift * c as f64 / 299.0)
                });
                assert!(alarms.is_empty(), "drift {drift}, seed {seed}: {alarms:?}");
                let b = d.baseline(1, Quantity::Phase, 299).unwrap();
                let want = wrap180(start + drift);
                assert!(
                    wrap180(b - want).abs() < 0.2,
                    "phase baseline {b}, truth {want}"
                );
            }
        }
    }

    #[test]
    fn slow_wander_of_the_pp_is_followed() {
        // the position-linked p-p bias: a few mdeg over tens of cycles
        for seed in 0..10 {
            let (alarms, _) = run(300, seed, 1.0, 1.0, |c| {
                let t = c as f64 / 299.0;
                let wander = 2e-3 * (std::f64::consts::TAU * c as f64 / 150.0).sin();
                (PP - 2e-3 * t * t * (3.0 - 2.0 * t) + wander, 30.0)
            });
            assert!(alarms.is_empty(), "seed {seed}: {alarms:?}");
        }
    }

    #[test]
    fn noise_alone_raises_nothing_over_300_cycles() {
        let mut watched = 0;
        for seed in 0..40 {
            let (alarms, d) = run(300, 1000 + seed, 1.0, 1.0, |_| (PP, 30.0));
            assert!(alarms.is_empty(), "seed {seed}: {alarms:?}");
            assert_eq!(d.watched(1), Some(true));
            // harmonic 3 has no amplitude: its p-p and phase are noise, not watched
            assert_eq!(d.watched(3), Some(false));
            watched += usize::from(d.watched(2) == Some(true));
        }
        assert_eq!(watched, 40, "harmonic 2 (16 SE) is watched");
    }

    #[test]
    fn too_small_ses_do_not_flood_alarms() {
        // reported SEs 1000 times too small: the baseline's scatter sets the noise level
        for seed in 0..20 {
            let (alarms, _) = run(300, 2000 + seed, 1.0, 1e-3, |c| {
                (PP, 30.0 + 4.0 * c as f64 / 299.0)
            });
            assert!(alarms.is_empty(), "seed {seed}: {alarms:?}");
        }
        // ...and a step still shows, once
        let (alarms, _) = run(300, 7, 1.0, 1e-3, long_run(180, 0.07, 4.0));
        assert_eq!(alarms.len(), 1, "{alarms:?}");
        assert!((180..=183).contains(&alarms[0].cycle), "{alarms:?}");
        assert!((alarms[0].z + 0.07 * PP / PP_SE).abs() < 8.0, "{alarms:?}");
    }

    #[test]
    fn a_phase_step_raises_a_phase_alarm_up() {
        let (alarms, _) = run(300, 3, 1.0, 1.0, |c| {
            (
                PP,
                30.0 + 4.0 * c as f64 / 299.0 + if c >= 150 { 1.0 } else { 0.0 },
            )
        });
        let phase: Vec<_> = alarms
            .iter()
            .filter(|a| a.quantity == Quantity::Phase && a.harmonic == 1)
            .collect();
        assert_eq!(phase.len(), 1, "{alarms:?}");
        let a = phase[0];
        assert_eq!(a.direction, Direction::Up);
        assert!((150..=153).contains(&a.cycle), "{a:?}");
        assert!((a.size - 1.0).abs() < 3.0 * PHASE_SE, "{a:?}");
        let base = 30.0 + 4.0 * a.cycle as f64 / 299.0;
        assert!((a.baseline - base).abs() < 3.0 * PHASE_SE, "{a:?}");
        // harmonic 2's phase moves by 2 degrees with it: a phase alarm there is right too,
        // but no p-p alarm
        assert!(
            alarms.iter().all(|a| a.quantity == Quantity::Phase),
            "{alarms:?}"
        );
    }

    #[test]
    fn one_bad_cycle_is_not_a_change() {
        for seed in 0..10 {
            let (alarms, _) = run(300, seed, 1.0, 1.0, |c| {
                (if c == 120 { PP - 0.05 } else { PP }, 30.0)
            });
            assert!(alarms.is_empty(), "seed {seed}: {alarms:?}");
        }
    }

    #[test]
    fn each_change_raises_one_alarm() {
        let (alarms, _) = run(400, 5, 1.0, 1.0, |c| {
            let pp = match c {
                0..100 => PP,
                100..200 => 0.95 * PP,
                _ => 0.95 * 0.98 * PP,
            };
            (pp, 30.0 + 4.0 * c as f64 / 299.0)
        });
        let cycles: Vec<u64> = alarms.iter().map(|a| a.cycle).collect();
        assert_eq!(alarms.len(), 2, "{alarms:?}");
        assert!((100..=103).contains(&cycles[0]), "{alarms:?}");
        assert!((200..=203).contains(&cycles[1]), "{alarms:?}");
        assert!(alarms.iter().all(|a| a.direction == Direction::Down));
        assert!((alarms[1].size + 0.02 * 0.95 * PP).abs() < 3.0 * PP_SE);
    }

    /// A cycle message carries the whole SE (widened by the ROI jackknife for errors alike in
    /// every cycle) and the noise SE; a step is measured against the noise SE. The same
    /// messages without the noise SE fall back to the whole one, under which the step hides.
    #[test]
    fn a_step_is_measured_against_the_noise_se_not_the_whole_one() {
        let msg = |c: u64, with_noise: bool| {
            // a small scatter (0.3 noise SE), then a drop of 6 noise SE (0.6 whole SE)
            let u = ((c * 7919) % 101) as f64 / 50.5 - 1.0;
            let mut m = HarmonicsMsg {
                kind: harmonics_kind::CYCLE,
                cycle: c,
                count: 1,
                ..Default::default()
            };
            m.pp_deg[0] = if c < 40 { 0.4 } else { 0.4 - 6e-4 } + 0.3e-4 * u;
            m.pp_se_deg[0] = 1e-3;
            m.phase_deg[0] = 30.0 + 0.01 * u;
            m.phase_se_deg[0] = 0.05;
            if with_noise {
                m.pp_noise_se_deg[0] = 1e-4;
                m.phase_noise_se_deg[0] = 0.02;
            }
            m
        };
        for with_noise in [true, false] {
            let mut d = Detector::new(Settings::new(20));
            let alarms: Vec<Alarm> = (0..60)
                .flat_map(|c| d.push_msg(&msg(c, with_noise)))
                .collect();
            if with_noise {
                assert_eq!(alarms.len(), 1, "{alarms:?}");
                assert!((40..=42).contains(&alarms[0].cycle), "{alarms:?}");
                assert_eq!(alarms[0].direction, Direction::Down);
            } else {
                assert!(alarms.is_empty(), "{alarms:?}");
            }
        }
    }

    #[test]
    fn nothing_during_the_baseline_and_bad_input_is_skipped() {
        let mut d = Detector::new(Settings::new(3));
        let m = |pp: f64| Measurement {
            pp_deg: pp,
            pp_se_deg: 1e-3,
            phase_deg: 10.0,
            phase_se_deg: 0.1,
        };
        assert!(d.push(0, &[m(0.4)]).is_empty());
        assert!(d.push(1, &[m(f64::NAN)]).is_empty());
        assert!(d.push(1, &[m(0.4)]).is_empty(), "repeated cycle ignored");
        assert!(d.push(2, &[m(0.4)]).is_empty());
        assert_eq!(d.watched(1), None, "two valid cycles of three");
        assert!(d.push(3, &[m(0.4001)]).is_empty());
        assert_eq!(d.watched(1), Some(true));
        // noise-free input: the floor keeps z finite, and a real step still alarms
        let mut a = Vec::new();
        for c in 4..10 {
            a.extend(d.push(c, &[m(0.3)]));
        }
        assert_eq!(a.len(), 1, "{a:?}");
        assert!(a[0].z.is_finite() && a[0].size < 0.0, "{a:?}");
        // the window result of a message is not a cycle
        let w = HarmonicsMsg {
            kind: harmonics_kind::WINDOW,
            cycle: 50,
            count: 1,
            ..Default::default()
        };
        assert!(d.push_msg(&w).is_empty());
        assert_eq!(d.last_cycle, Some(9));
    }

    #[test]
    fn false_alarms_are_rare_and_small_drops_are_found_fast() {
        // The false-alarm argument of the module docs, checked by simulation: noise at the
        // SE with the long run's phase drift (through +/-180 degrees in the long runs).
        let drift = |c: u64| (PP, 30.0 + 4.0 * c as f64 / 299.0);
        let mut false_alarms = Vec::new();
        for seed in 0..300 {
            false_alarms.extend(run(300, 10_000 + seed, 1.0, 1.0, drift).0);
        }
        for seed in 0..20 {
            false_alarms.extend(run(20_000, 50_000 + seed, 1.0, 1.0, drift).0);
        }
        assert!(false_alarms.is_empty(), "{false_alarms:?}");
        // A 1 % drop (5.5 SE) at cycle 180: every run finds it within 5 cycles, none before.
        let mut delays = [0usize; 6];
        for seed in 0..300 {
            let (alarms, _) = run(300, 20_000 + seed, 1.0, 1.0, long_run(180, 0.01, 4.0));
            let first = alarms
                .iter()
                .find(|a| (a.harmonic, a.quantity) == (1, Quantity::Pp))
                .unwrap_or_else(|| panic!("seed {seed}: no p-p alarm {alarms:?}"));
            assert!(alarms[0].cycle >= 180, "seed {seed}: {alarms:?}");
            let d = first.cycle - 180;
            assert!(d <= 5, "seed {seed}: {first:?}");
            delays[d as usize] += 1;
        }
        eprintln!("1 % drop: runs by alarm delay 0..=5 cycles: {delays:?}");
    }
}
