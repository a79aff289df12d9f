//! The numbers behind the report's figures, pure (no files): the calibration regression
//! (Fig. 3-10), the ROI-pair deviations and their 1/d envelope (Fig. 3-8/3-9), and the
//! bounded downsampling that keeps a days-long run's report small.
//!
//! Downsampling is done while the CSVs stream past, so memory does not grow with the run:
//! [`StrideSample`] keeps every k-th item (k doubling as needed) for tables and overlaid
//! traces; [`Binned`] folds a per-cycle series into at most `cap` bins that keep each bin's
//! mean and the full extent of its points' error bars, so no excursion is hidden by the
//! downsampling.

use estimator::pairs::pair_angle;
use estimator::rigid::fit_rigid_subset;

/// Running mean and variance (Welford).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Welford {
    pub n: u64,
    pub mean: f64,
    m2: f64,
}

impl Welford {
    pub fn add(&mut self, x: f64) {
        self.n += 1;
        let d = x - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d * (x - self.mean);
    }

    /// Sample standard deviation (NaN below 2 values).
    pub fn sd(&self) -> f64 {
        if self.n < 2 {
            f64::NAN
        } else {
            (self.m2 / (self.n - 1) as f64).sqrt()
        }
    }

    /// Standard error of the mean (NaN below 2 values).
    pub fn se_of_mean(&self) -> f64 {
        self.sd() / (self.n as f64).sqrt()
    }
}

/// Ordinary least squares `y = slope x + intercept` with the textbook standard errors
/// (residual variance with n - 2 degrees of freedom).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Regression {
    pub n: usize,
    pub slope: f64,
    pub slope_se: f64,
    pub intercept: f64,
    pub intercept_se: f64,
    /// rms of the regression residuals, in the unit of y.
    pub resid_rms: f64,
}

/// The regression of `y` on `x`; None with fewer than 3 points (no standard error) or when
/// all x are equal.
pub fn regression(x: &[f64], y: &[f64]) -> Option<Regression> {
    let n = x.len().min(y.len());
    if n < 3 {
        return None;
    }
    let nf = n as f64;
    let mx = x[..n].iter().sum::<f64>() / nf;
    let my = y[..n].iter().sum::<f64>() / nf;
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for i in 0..n {
        sxx += (x[i] - mx) * (x[i] - mx);
        sxy += (x[i] - mx) * (y[i] - my);
    }
    if sxx <= 0.0 || !sxx.is_finite() {
        return None;
    }
    let slope = sxy / sxx;
    let intercept = my - slope * mx;
    let ssr: f64 = (0..n)
        .map(|i| (y[i] - intercept - slope * x[i]).powi(2))
        .sum();
    let s2 = ssr / (nf - 2.0);
    Some(Regression {
        n,
        slope,
        slope_se: (s2 / sxx).sqrt(),
        intercept,
        intercept_se: (s2 * (1.0 / nf + mx * mx / sxx)).sqrt(),
        resid_rms: (ssr / nf).sqrt(),
    })
}

/// Every `stride`-th item by key (keys increasing, e.g. cycle numbers), the stride doubling
/// whenever more than `cap` items are kept; the last item pushed is kept as well.
#[derive(Debug, Clone)]
pub struct StrideSample<T> {
    stride: u64,
    cap: usize,
    items: Vec<(u64, T)>,
    last: Option<(u64, T)>,
    pushed: u64,
}

impl<T: Clone> StrideSample<T> {
    pub fn new(cap: usize) -> Self {
        Self {
            stride: 1,
            cap: cap.max(1),
            items: Vec::new(),
            last: None,
            pushed: 0,
        }
    }

    pub fn push(&mut self, key: u64, item: T) {
        self.pushed += 1;
        if key.is_multiple_of(self.stride) {
            self.items.push((key, item.clone()));
            while self.items.len() > self.cap {
                self.stride *= 2;
                let s = self.stride;
                self.items.retain(|(k, _)| k.is_multiple_of(s));
            }
        }
        self.last = Some((key, item));
    }

    /// Keys kept are the multiples of this.
    pub fn stride(&self) -> u64 {
        self.stride
    }

    /// How many items were pushed in all.
    pub fn pushed(&self) -> u64 {
        self.pushed
    }

    /// The kept items in key order, with the last item pushed at the end if it was not kept.
    pub fn items(&self) -> Vec<(u64, T)> {
        let mut v = self.items.clone();
        if let Some(l) = &self.last
            && v.last().map(|x| x.0) != Some(l.0)
        {
            v.push(l.clone());
        }
        v
    }

    /// The last item pushed.
    pub fn last(&self) -> Option<&(u64, T)> {
        self.last.as_ref()
    }
}

/// One bin of a [`Binned`] series: the points with keys `first..=last`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bin {
    pub first: u64,
    pub last: u64,
    pub n: u64,
    pub sum: f64,
    /// Smallest `y - e` and largest `y + e` of the bin's points (their error bars' extent).
    pub lo: f64,
    pub hi: f64,
}

impl Bin {
    pub fn mean(&self) -> f64 {
        self.sum / self.n as f64
    }

    /// Middle of the bin's keys.
    pub fn centre(&self) -> f64 {
        (self.first as f64 + self.last as f64) / 2.0
    }

    fn merge(&mut self, o: &Bin) {
        self.last = o.last;
        self.n += o.n;
        self.sum += o.sum;
        self.lo = self.lo.min(o.lo);
        self.hi = self.hi.max(o.hi);
    }
}

/// A per-key series (y with error e) folded into bins `width` keys wide, `width` doubling so
/// that keys up to the largest one seen need at most `cap` bins. With `width` 1 every bin is
/// one point and its band is exactly `y +/- e`.
#[derive(Debug, Clone)]
pub struct Binned {
    width: u64,
    cap: u64,
    bins: Vec<Bin>,
}

impl Binned {
    pub fn new(cap: usize) -> Self {
        Self {
            width: 1,
            cap: cap.max(2) as u64,
            bins: Vec::new(),
        }
    }

    /// Adds a point; keys must not decrease. A non-finite `y` is ignored; a non-finite `e`
    /// counts as 0 for the band.
    pub fn push(&mut self, key: u64, y: f64, e: f64) {
        if !y.is_finite() {
            return;
        }
        let e = if e.is_finite() { e.abs() } else { 0.0 };
        while key / self.width >= self.cap {
            self.width *= 2;
            let w = self.width;
            let mut merged: Vec<Bin> = Vec::with_capacity(self.bins.len() / 2 + 1);
            for b in self.bins.drain(..) {
                match merged.last_mut() {
                    Some(m) if m.first / w == b.first / w => m.merge(&b),
                    _ => merged.push(b),
                }
            }
            self.bins = merged;
        }
        let p = Bin {
            first: key,
            last: key,
            n: 1,
            sum: y,
            lo: y - e,
            hi: y + e,
        };
        match self.bins.last_mut() {
            Some(b) if b.first / self.width == key / self.width => b.merge(&p),
            _ => self.bins.push(p),
        }
    }

    /// Keys per bin.
    pub fn width(&self) -> u64 {
        self.width
    }

    pub fn bins(&self) -> &[Bin] {
        &self.bins
    }
}

/// `x` moved by whole turns to within 180 degrees of `reference` (phase unwrapping).
pub fn unwrap_deg(reference: f64, x: f64) -> f64 {
    if !reference.is_finite() || !x.is_finite() {
        return x;
    }
    x + 360.0 * ((reference - x) / 360.0).round()
}

/// Millidegrees per radian.
pub const MDEG_PER_RAD: f64 = 180_000.0 / std::f64::consts::PI;

/// Half-width of the expected spread of a pair estimate at inter-ROI distance `d` (px),
/// millidegrees: `k sigma_t sqrt(2) / d` (thesis eq. 3.12 with equal per-ROI translation
/// noise sigma_t per component: the pair angle is the difference of two ROIs' perpendicular
/// errors over d).
pub fn envelope_mdeg(k: f64, sigma_t_px: f64, d_px: f64) -> f64 {
    k * sigma_t_px * std::f64::consts::SQRT_2 / d_px * MDEG_PER_RAD
}

/// One ROI pair of Fig. 3-8.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pair {
    pub i: usize,
    pub j: usize,
    /// Inter-ROI distance in frame 0, px.
    pub d_px: f64,
    /// The pair's angle (eq. 3.6, microvision sign) minus the frame's rigid angle, mdeg.
    pub dev_mdeg: f64,
}

/// One distance bin of Fig. 3-9.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairBin {
    pub d_mean_px: f64,
    pub pairs: usize,
    /// rms of the pair deviations in the bin, mdeg.
    pub rms_mdeg: f64,
    /// rms of the expected 1-sigma spread `sigma_t sqrt(2) / d` over the bin's pairs, mdeg.
    pub expected_mdeg: f64,
}

/// The ROI-pair estimates of one frame against inter-ROI distance (Fig. 3-8/3-9).
#[derive(Debug, Clone, PartialEq)]
pub struct PairsAnalysis {
    /// The frame's rigid angle from the same translations (exact rigid fit, equal
    /// weights), radians.
    pub angle_rad: f64,
    /// Per-component translation noise from the fit residuals: `sum |e|^2 / (2N - 3)`.
    pub sigma_t_px: f64,
    pub rois_used: usize,
    pub pairs: Vec<Pair>,
    /// The envelope factor used for `within`.
    pub k: f64,
    /// Pairs with `|dev| <= envelope_mdeg(k, sigma_t, d)`.
    pub within: usize,
    pub bins: Vec<PairBin>,
}

/// Pairs per bin of Fig. 3-9 (as in the thesis).
pub const PAIRS_PER_BIN: usize = 30;

/// The pair analysis of ROI centres `c` (frame 0) moved by `d`, over the ROIs with
/// `used[i]`; None with fewer than 3 such ROIs.
pub fn pairs_analysis(
    c: &[[f64; 2]],
    d: &[[f64; 2]],
    used: &[bool],
    k: f64,
) -> Option<PairsAnalysis> {
    let n = c.len().min(d.len()).min(used.len());
    let (c, d, used) = (&c[..n], &d[..n], &used[..n]);
    let m = used.iter().filter(|&&u| u).count();
    if m < 3 {
        return None;
    }
    let (sx, sy) = c
        .iter()
        .zip(used)
        .filter(|(_, u)| **u)
        .fold((0.0, 0.0), |(a, b), (p, _)| (a + p[0], b + p[1]));
    let o = [sx / m as f64, sy / m as f64];
    let fit = fit_rigid_subset(c, d, &vec![1.0; n], used, o)?;
    let sigma_t = (fit.rms * fit.rms * m as f64 / (2 * m - 3) as f64).sqrt();
    let mut pairs = Vec::with_capacity(m * (m - 1) / 2);
    for i in 0..n {
        if !used[i] {
            continue;
        }
        for j in i + 1..n {
            if !used[j] {
                continue;
            }
            let v = [c[j][0] - c[i][0], c[j][1] - c[i][1]];
            let w = [v[0] + d[j][0] - d[i][0], v[1] + d[j][1] - d[i][1]];
            let theta = -pair_angle(v, w); // eq. 3.6 is in the thesis's sign
            pairs.push(Pair {
                i,
                j,
                d_px: v[0].hypot(v[1]),
                dev_mdeg: (theta - fit.angle) * MDEG_PER_RAD,
            });
        }
    }
    let within = pairs
        .iter()
        .filter(|p| p.dev_mdeg.abs() <= envelope_mdeg(k, sigma_t, p.d_px))
        .count();
    let mut by_d = pairs.clone();
    by_d.sort_by(|a, b| a.d_px.total_cmp(&b.d_px));
    let mut bins = Vec::new();
    let mut chunks: Vec<&[Pair]> = by_d.chunks(PAIRS_PER_BIN).collect();
    // a short last bin would give a noisy rms: fold it into the one before
    if chunks.len() >= 2 && chunks[chunks.len() - 1].len() < PAIRS_PER_BIN / 2 {
        let last = chunks.pop().map(<[Pair]>::len).unwrap_or(0);
        let prev = chunks.pop().unwrap_or(&[]);
        let start = by_d.len() - last - prev.len();
        chunks.push(&by_d[start..]);
    }
    for ch in chunks {
        let nf = ch.len() as f64;
        let rms = (ch.iter().map(|p| p.dev_mdeg.powi(2)).sum::<f64>() / nf).sqrt();
        let expected = (ch
            .iter()
            .map(|p| envelope_mdeg(1.0, sigma_t, p.d_px).powi(2))
            .sum::<f64>()
            / nf)
            .sqrt();
        bins.push(PairBin {
            d_mean_px: ch.iter().map(|p| p.d_px).sum::<f64>() / nf,
            pairs: ch.len(),
            rms_mdeg: rms,
            expected_mdeg: expected,
        });
    }
    Some(PairsAnalysis {
        angle_rad: fit.angle,
        sigma_t_px: sigma_t,
        rois_used: m,
        pairs,
        k,
        within,
        bins,
    })
}

/// A histogram of `values` with `bins` equal bins over their range: (lower edge, bin width,
/// counts). None when there is no finite value.
pub fn histogram(values: &[f64], bins: usize) -> Option<(f64, f64, Vec<usize>)> {
    let finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    let lo = finite.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = finite.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !lo.is_finite() {
        return None;
    }
    let bins = bins.max(1);
    let width = if hi > lo {
        (hi - lo) / bins as f64
    } else {
        // all equal: one visible bin around the value
        lo.abs().max(1e-12) * 0.1
    };
    let mut counts = vec![0usize; bins];
    for v in finite {
        let k = (((v - lo) / width) as usize).min(bins - 1);
        counts[k] += 1;
    }
    Some((lo, width, counts))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn regression_matches_the_closed_form() {
        // y = 2x + 1 + r with r = (e, -2e, e): r is orthogonal to 1 and to x, so the fit is
        // exactly slope 2, intercept 1; SSR = 6 e^2, s^2 = SSR / (n - 2) = 6 e^2, Sxx = 2:
        // SE(slope) = sqrt(s^2 / Sxx) = e sqrt(3), SE(intercept) = s sqrt(1/n) = e sqrt(2).
        let e = 0.01;
        let x = [-1.0, 0.0, 1.0];
        let y = [-1.0 + e, 1.0 - 2.0 * e, 3.0 + e];
        let r = regression(&x, &y).unwrap();
        assert!((r.slope - 2.0).abs() < 1e-12, "{r:?}");
        assert!((r.intercept - 1.0).abs() < 1e-12, "{r:?}");
        assert!((r.slope_se - e * 3f64.sqrt()).abs() < 1e-12, "{r:?}");
        assert!((r.intercept_se - e * 2f64.sqrt()).abs() < 1e-12, "{r:?}");
        assert!((r.resid_rms - e * 2f64.sqrt()).abs() < 1e-12, "{r:?}");
        assert_eq!(r.n, 3);
    }

    #[test]
    fn regression_intercept_se_with_offset_x() {
        // x not centred: SE(intercept) = s sqrt(1/n + mean(x)^2 / Sxx); shifting x by 10
        // leaves the slope and its SE, changes the intercept by -10 slope
        let e = 0.01;
        let x = [9.0, 10.0, 11.0];
        let y = [-1.0 + e, 1.0 - 2.0 * e, 3.0 + e];
        let r = regression(&x, &y).unwrap();
        assert!((r.slope - 2.0).abs() < 1e-9);
        assert!((r.intercept - (1.0 - 20.0)).abs() < 1e-9);
        let s = e * 6f64.sqrt();
        let want = s * (1.0 / 3.0 + 100.0 / 2.0f64).sqrt();
        assert!((r.intercept_se - want).abs() < 1e-9, "{r:?} vs {want}");
    }

    #[test]
    fn regression_refuses_degenerate_input() {
        assert!(regression(&[1.0, 2.0], &[1.0, 2.0]).is_none());
        assert!(regression(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0]).is_none());
    }

    #[test]
    fn stride_sample_is_bounded_and_keeps_multiples_and_the_last() {
        let mut s = StrideSample::new(10);
        for k in 0..1000u64 {
            s.push(k, k * 2);
        }
        let items = s.items();
        // 1000 keys into <= 10: stride 128 keeps 0, 128, ..., 896 (8 items) + the last
        assert_eq!(s.stride(), 128);
        assert_eq!(items.len(), 9);
        assert!(items[..8].iter().all(|(k, v)| k % 128 == 0 && *v == k * 2));
        assert_eq!(items[8], (999, 1998));
        assert_eq!(s.pushed(), 1000);
        // few items: all kept, none twice
        let mut t = StrideSample::new(10);
        for k in 0..5u64 {
            t.push(k, ());
        }
        assert_eq!(t.items().len(), 5);
    }

    #[test]
    fn binned_keeps_means_extents_and_counts() {
        let mut b = Binned::new(100);
        for k in 0..10_000u64 {
            b.push(k, k as f64, 0.5);
        }
        // 10000 keys into < 100 bins: width 128 (10000 / 64 = 156 would be too many)
        assert_eq!(b.width(), 128);
        assert!(b.bins().len() <= 100);
        assert_eq!(b.bins().iter().map(|x| x.n).sum::<u64>(), 10_000);
        for bin in b.bins() {
            assert_eq!(bin.first % 128, 0, "{bin:?}");
            assert!((bin.mean() - bin.centre()).abs() < 1e-9, "{bin:?}");
            assert!((bin.lo - (bin.first as f64 - 0.5)).abs() < 1e-12);
            assert!((bin.hi - (bin.last as f64 + 0.5)).abs() < 1e-12);
        }
        // a short series keeps one point per bin, the band being exactly y +/- e
        let mut s = Binned::new(100);
        s.push(0, 1.0, 0.1);
        s.push(1, 2.0, f64::NAN);
        s.push(2, f64::NAN, 0.1);
        assert_eq!(s.width(), 1);
        assert_eq!(s.bins().len(), 2);
        assert_eq!((s.bins()[0].lo, s.bins()[0].hi), (0.9, 1.1));
        assert_eq!((s.bins()[1].lo, s.bins()[1].hi), (2.0, 2.0));
    }

    #[test]
    fn binning_never_hides_an_excursion() {
        let mut b = Binned::new(10);
        for k in 0..1000u64 {
            let y = if k == 617 { 50.0 } else { 0.0 };
            b.push(k, y, 0.1);
        }
        let max = b.bins().iter().map(|x| x.hi).fold(f64::MIN, f64::max);
        assert!((max - 50.1).abs() < 1e-12);
    }

    #[test]
    fn unwrap_moves_by_whole_turns() {
        assert_eq!(unwrap_deg(170.0, -175.0), 185.0);
        assert_eq!(unwrap_deg(-170.0, 175.0), -185.0);
        assert_eq!(unwrap_deg(10.0, 20.0), 20.0);
        assert_eq!(unwrap_deg(720.0, 5.0), 725.0);
    }

    #[test]
    fn envelope_closed_form() {
        // 2 x 0.01 px x sqrt(2) / 100 px = 2.828e-4 rad = 16.2 mdeg
        let e = envelope_mdeg(2.0, 0.01, 100.0);
        assert!(
            (e - 2.0 * 0.01 * 2f64.sqrt() / 100.0 * 180_000.0 / std::f64::consts::PI).abs() < 1e-12
        );
        assert!((e - 16.2057).abs() < 1e-3, "{e}");
        // 1/d: twice the distance, half the envelope
        assert!((envelope_mdeg(2.0, 0.01, 200.0) - e / 2.0).abs() < 1e-12);
    }

    /// Deterministic standard normal numbers (LCG + Box-Muller), for the tests.
    fn normals(seed: u64, n: usize) -> Vec<f64> {
        let mut s = seed;
        let mut u = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        (0..n)
            .map(|_| {
                let (a, b) = (u(), u());
                (-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()
            })
            .collect()
    }

    fn grid() -> Vec<[f64; 2]> {
        let mut c = Vec::new();
        for j in 0..5 {
            for i in 0..8 {
                c.push([60.0 + 64.0 * i as f64, 50.0 + 64.0 * j as f64]);
            }
        }
        c
    }

    /// Translations of the centres `c` under a rotation `a` (rad) about `o` and a shift.
    fn rigid(c: &[[f64; 2]], a: f64, o: [f64; 2], t: [f64; 2]) -> Vec<[f64; 2]> {
        c.iter()
            .map(|p| {
                let r = estimator::rigid::rotate(a, [p[0] - o[0], p[1] - o[1]]);
                [r[0] + o[0] + t[0] - p[0], r[1] + o[1] + t[1] - p[1]]
            })
            .collect()
    }

    #[test]
    fn pairs_of_an_exact_rigid_motion_agree_with_it() {
        let c = grid();
        let a = 0.3f64.to_radians();
        let d = rigid(&c, a, [300.0, 200.0], [0.7, -0.4]);
        let used = vec![true; c.len()];
        let p = pairs_analysis(&c, &d, &used, 2.0).unwrap();
        assert!((p.angle_rad - a).abs() < 1e-12);
        assert_eq!(p.pairs.len(), 40 * 39 / 2);
        let worst = p.pairs.iter().map(|q| q.dev_mdeg.abs()).fold(0.0, f64::max);
        assert!(worst < 1e-6, "noise-free pairs deviate by {worst} mdeg");
        assert!(p.sigma_t_px < 1e-9);
    }

    #[test]
    fn pairs_noise_follows_the_one_over_d_envelope() {
        let c = grid();
        let a = -0.5f64.to_radians();
        let mut d = rigid(&c, a, [250.0, 180.0], [0.2, 0.1]);
        let sigma = 0.01;
        let z = normals(7, 2 * c.len());
        for (i, v) in d.iter_mut().enumerate() {
            v[0] += sigma * z[2 * i];
            v[1] += sigma * z[2 * i + 1];
        }
        // one rejected ROI is left out of the pairs
        let mut used = vec![true; c.len()];
        used[3] = false;
        d[3] = [5.0, 5.0];
        let p = pairs_analysis(&c, &d, &used, 2.0).unwrap();
        assert_eq!(p.rois_used, 39);
        assert_eq!(p.pairs.len(), 39 * 38 / 2);
        assert!(p.pairs.iter().all(|q| q.i != 3 && q.j != 3));
        // sigma_t from the residuals within 25 % of the noise put in (78 values)
        assert!(
            (p.sigma_t_px / sigma - 1.0).abs() < 0.25,
            "sigma_t {} vs {sigma}",
            p.sigma_t_px
        );
        // about 95 % of the pairs inside +/- 2 sigma (pairs share ROIs, so allow some)
        let frac = p.within as f64 / p.pairs.len() as f64;
        assert!((0.88..=0.995).contains(&frac), "{frac}");
        // the binned rms follows the expected 1/d spread within a factor 1.6
        assert!(p.bins.len() >= 10);
        for b in &p.bins {
            let r = b.rms_mdeg / b.expected_mdeg;
            assert!((0.6..1.6).contains(&r), "bin {b:?}: ratio {r}");
            assert!(b.pairs >= PAIRS_PER_BIN / 2);
        }
        assert_eq!(p.bins.iter().map(|b| b.pairs).sum::<usize>(), p.pairs.len());
        // the close pairs scatter more than the far ones
        let near = p.bins.first().unwrap().rms_mdeg;
        let far = p.bins.last().unwrap().rms_mdeg;
        assert!(near > 2.0 * far, "near {near} far {far}");
    }

    #[test]
    fn pairs_need_three_rois() {
        let c = [[10.0, 10.0], [50.0, 10.0], [10.0, 50.0]];
        let d = [[0.0; 2]; 3];
        assert!(pairs_analysis(&c, &d, &[true, true, false], 2.0).is_none());
        assert!(pairs_analysis(&c, &d, &[true; 3], 2.0).is_some());
    }

    #[test]
    fn histogram_counts_everything_once() {
        let v = [0.0, 0.1, 0.2, 0.9, 1.0, f64::NAN];
        let (lo, w, counts) = histogram(&v, 5).unwrap();
        assert_eq!(lo, 0.0);
        assert!((w - 0.2).abs() < 1e-12);
        assert_eq!(counts.iter().sum::<usize>(), 5);
        assert_eq!(counts[4], 2); // 0.9 and the maximum 1.0
        assert!(histogram(&[f64::NAN], 3).is_none());
        assert_eq!(
            histogram(&[2.0, 2.0], 3).unwrap().2.iter().sum::<usize>(),
            2
        );
    }
}
