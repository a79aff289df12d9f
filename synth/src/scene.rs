//! The analytic optical image of the device at any pose.
//!
//! Plate coordinates are frame-0 pixel coordinates. A sensor point `(x, y)` sees plate point
//! `(u, v) = T^-1(x, y)`, and the optical image there is
//! `substrate(x, y) (1 - P(u, v)) + plate(u, v) P(u, v)`, where `P` is the plate indicator
//! blurred by the Gaussian PSF. `P` is a sum of blurred axis-aligned rectangles in plate
//! coordinates (outline + comb fingers - etch holes), each a product of two 1-D erf
//! differences; the Gaussian is rotation invariant, so this is exact for the rotated plate.
//! Every pixel averages an `n x n` grid of such samples. Nothing is ever resampled from
//! another rendered image.

use std::f64::consts::{SQRT_2, TAU};

use rand::Rng;
use rand::rngs::StdRng;

use super::config::SynthConfig;
use super::rng::{STREAM_GRAIN, STREAM_SPECKS, STREAM_SUBSTRATE, stream};
use super::scenario::Pose;

/// Beyond `Z_MAX` standard deviations the normal CDF is taken as exactly 0 or 1
/// (the error, 1e-9, is far below a DN).
const Z_MAX: f64 = 6.0;
/// Table intervals per unit of z.
const TABLE_PER_UNIT: f64 = 32.0;

/// The standard normal CDF on (-Z_MAX, Z_MAX).
pub(crate) trait Cdf {
    /// True for the `erf` reference: no lookup tables anywhere.
    const EXACT: bool;
    fn phi(&self, z: f64) -> f64;
}

/// The CDF straight from `libm::erf` (reference for tests, and the mask).
pub(crate) struct ExactCdf;

impl Cdf for ExactCdf {
    const EXACT: bool = true;
    #[inline]
    fn phi(&self, z: f64) -> f64 {
        0.5 * (1.0 + libm::erf(z / SQRT_2))
    }
}

/// The CDF as a cubic Hermite table built from `libm::erf` and the exact density: about
/// 5x faster than `erf`, max error about 1e-10, smooth to the first derivative.
pub(crate) struct CdfTable {
    coef: Vec<[f64; 4]>,
}

impl CdfTable {
    pub(crate) fn new() -> CdfTable {
        let n = (2.0 * Z_MAX * TABLE_PER_UNIT) as usize;
        let h = 1.0 / TABLE_PER_UNIT;
        let pdf = |z: f64| (-0.5 * z * z).exp() / (TAU).sqrt();
        let coef = (0..n)
            .map(|i| {
                let z0 = -Z_MAX + i as f64 * h;
                let z1 = z0 + h;
                let (y0, y1) = (ExactCdf.phi(z0), ExactCdf.phi(z1));
                let (m0, m1) = (h * pdf(z0), h * pdf(z1));
                [
                    y0,
                    m0,
                    3.0 * (y1 - y0) - 2.0 * m0 - m1,
                    2.0 * (y0 - y1) + m0 + m1,
                ]
            })
            .collect();
        CdfTable { coef }
    }
}

impl Cdf for CdfTable {
    const EXACT: bool = false;
    #[inline]
    fn phi(&self, z: f64) -> f64 {
        let t = (z + Z_MAX) * TABLE_PER_UNIT;
        let i = (t as usize).min(self.coef.len() - 1);
        let f = t - i as f64;
        let [a, b, c, d] = self.coef[i];
        a + f * (b + f * (c + f * d))
    }
}

/// The blurred 1-D indicator of `[a, b]` at `t`: `Phi((t-a)/s) - Phi((t-b)/s)`.
#[inline]
fn box1<C: Cdf>(cdf: &C, inv_sigma: f64, t: f64, a: f64, b: f64) -> f64 {
    let za = (t - a) * inv_sigma;
    let zb = (t - b) * inv_sigma;
    if za <= -Z_MAX || zb >= Z_MAX {
        return 0.0;
    }
    let pa = if za >= Z_MAX { 1.0 } else { cdf.phi(za) };
    let pb = if zb <= -Z_MAX { 0.0 } else { cdf.phi(zb) };
    pa - pb
}

/// Cubic Hermite table of a smooth function on `[t0, t0 + n h]` from its values and
/// derivatives at the nodes.
struct Hermite {
    t0: f64,
    inv_h: f64,
    coef: Vec<[f64; 4]>,
}

impl Hermite {
    fn new(t0: f64, t1: f64, steps: usize, f: impl Fn(f64) -> (f64, f64)) -> Hermite {
        let h = (t1 - t0) / steps as f64;
        let coef = (0..steps)
            .map(|i| {
                let (y0, d0) = f(t0 + i as f64 * h);
                let (y1, d1) = f(t0 + (i + 1) as f64 * h);
                let (m0, m1) = (h * d0, h * d1);
                [
                    y0,
                    m0,
                    3.0 * (y1 - y0) - 2.0 * m0 - m1,
                    2.0 * (y0 - y1) + m0 + m1,
                ]
            })
            .collect();
        Hermite {
            t0,
            inv_h: 1.0 / h,
            coef,
        }
    }

    /// `t` must lie in the table's range (it is clamped to the last interval).
    #[inline]
    fn eval(&self, t: f64) -> f64 {
        let x = ((t - self.t0) * self.inv_h).max(0.0);
        let i = (x as usize).min(self.coef.len() - 1);
        let f = x - i as f64;
        let [a, b, c, d] = self.coef[i];
        a + f * (b + f * (c + f * d))
    }
}

/// The blurred indicator of `[-half, half]` around the nearest lattice member, as a function
/// of the offset `t` in `[-pitch/2, pitch/2]` (one table lookup instead of two CDFs).
fn member_profile(sigma: f64, half: f64, pitch: f64) -> Hermite {
    let steps = ((pitch / sigma) * TABLE_PER_UNIT).ceil() as usize;
    let pdf = |z: f64| (-0.5 * z * z).exp() / TAU.sqrt();
    Hermite::new(-0.5 * pitch, 0.5 * pitch, steps.max(1), |t| {
        let (za, zb) = ((t + half) / sigma, (t - half) / sigma);
        (
            ExactCdf.phi(za) - ExactCdf.phi(zb),
            (pdf(za) - pdf(zb)) / sigma,
        )
    })
}

/// A regular row of identical rectangles (comb fingers), or a grid (etch holes).
/// Only the nearest member matters: neighbours are at least `Z_MAX` sigma further away
/// for the default sizes (hole gap 7.3 px vs 2 x 3.8 px), so their error is < 1e-8.
struct Lattice {
    /// Centre of member (0, 0).
    first: [f64; 2],
    /// Pitch along u and v.
    pitch: [f64; 2],
    inv_pitch: [f64; 2],
    /// Half size along u and v.
    half: [f64; 2],
    /// Largest member index along u and v.
    last: [f64; 2],
    /// Bounding box of all members, expanded by the blur reach.
    bbox: [f64; 4],
    /// Profile tables along u and v (`None` along an axis with a single member).
    profile: [Option<Hermite>; 2],
}

impl Lattice {
    fn new(
        first: [f64; 2],
        pitch: [f64; 2],
        half: [f64; 2],
        last: [f64; 2],
        sigma: f64,
    ) -> Lattice {
        let reach = Z_MAX * sigma;
        let profile =
            [0, 1].map(|a| (last[a] > 0.0).then(|| member_profile(sigma, half[a], pitch[a])));
        Lattice {
            first,
            pitch,
            inv_pitch: [1.0 / pitch[0], 1.0 / pitch[1]],
            half,
            last,
            bbox: [
                first[0] - half[0] - reach,
                first[1] - half[1] - reach,
                first[0] + last[0] * pitch[0] + half[0] + reach,
                first[1] + last[1] * pitch[1] + half[1] + reach,
            ],
            profile,
        }
    }

    /// Blurred indicator of the nearest member along axis `a` at coordinate `t`.
    #[inline(always)]
    fn axis<C: Cdf>(&self, cdf: &C, inv_sigma: f64, a: usize, t: f64) -> f64 {
        let s = (t - self.first[a]) * self.inv_pitch[a];
        if let Some(p) = &self.profile[a]
            && s >= -0.5
            && s < self.last[a] + 0.5
        {
            let k = (s + 0.5) as usize as f64; // floor, s + 0.5 >= 0
            return p.eval((s - k) * self.pitch[a]);
        }
        let k = (s + 0.5).clamp(0.0, self.last[a] + 0.5) as usize as f64;
        let c = self.first[a] + k.min(self.last[a]) * self.pitch[a];
        box1(cdf, inv_sigma, t, c - self.half[a], c + self.half[a])
    }

    #[inline]
    fn coverage<C: Cdf>(&self, cdf: &C, inv_sigma: f64, u: f64, v: f64) -> f64 {
        if u < self.bbox[0] || u > self.bbox[2] || v < self.bbox[1] || v > self.bbox[3] {
            return 0.0;
        }
        let bu = self.axis(cdf, inv_sigma, 0, u);
        if bu == 0.0 {
            return 0.0;
        }
        bu * self.axis(cdf, inv_sigma, 1, v)
    }

    /// As `coverage`, with the exact CDF everywhere (no profile tables).
    fn coverage_exact(&self, inv_sigma: f64, u: f64, v: f64) -> f64 {
        if u < self.bbox[0] || u > self.bbox[2] || v < self.bbox[1] || v > self.bbox[3] {
            return 0.0;
        }
        let mut out = 1.0;
        for (a, t) in [u, v].into_iter().enumerate() {
            let s = (t - self.first[a]) * self.inv_pitch[a];
            let k = (s + 0.5).clamp(0.0, self.last[a] + 0.5) as usize as f64;
            let c = self.first[a] + k.min(self.last[a]) * self.pitch[a];
            out *= box1(&ExactCdf, inv_sigma, t, c - self.half[a], c + self.half[a]);
        }
        out
    }
}

/// The plate's shape in plate coordinates, pixels.
pub(crate) struct Geometry {
    inv_sigma: f64,
    /// Outline rectangle `[x0, y0, x1, y1]`.
    plate: [f64; 4],
    fingers: Option<Lattice>,
    holes: Option<Lattice>,
    /// Bounding box of everything, expanded by the blur reach.
    bbox: [f64; 4],
}

impl Geometry {
    fn new(cfg: &SynthConfig) -> Geometry {
        let s = &cfg.scene;
        let (w, h) = (f64::from(cfg.width), f64::from(cfg.height));
        let sigma = s.psf_sigma_px();
        let reach = Z_MAX * sigma;
        let plate = [
            s.plate_frac[0] * w,
            s.plate_frac[1] * h,
            s.plate_frac[2] * w,
            s.plate_frac[3] * h,
        ];
        let px = |um: f64| um / s.um_per_px;
        let grow = |b: [f64; 4]| [b[0] - reach, b[1] - reach, b[2] + reach, b[3] + reach];

        let fingers = (s.finger_length_frac > 0.0 && s.finger_pitch_um > 0.0)
            .then(|| {
                let pitch = px(s.finger_pitch_um);
                let half = 0.5 * px(s.finger_width_um);
                let (a, b) = (s.finger_span_frac[0] * w, s.finger_span_frac[1] * w);
                let count = ((b - a - 2.0 * half) / pitch).floor() + 1.0;
                if count < 1.0 {
                    return None;
                }
                let first = a + 0.5 * ((b - a) - (count - 1.0) * pitch);
                let len = s.finger_length_frac * h;
                let v = [plate[3], plate[3] + len];
                Some(Lattice::new(
                    [first, 0.5 * (v[0] + v[1])],
                    [pitch, 1.0],
                    [half, 0.5 * len],
                    [count - 1.0, 0.0],
                    sigma,
                ))
            })
            .flatten();

        let holes = (s.hole_pitch_um > 0.0)
            .then(|| {
                let pitch = px(s.hole_pitch_um);
                let side = px(s.hole_side_um);
                let margin = px(s.hole_margin_um);
                let span = |lo: f64, hi: f64| {
                    let avail = hi - lo - 2.0 * margin;
                    let count = ((avail - side) / pitch).floor() + 1.0;
                    let first = lo + 0.5 * (hi - lo) - 0.5 * (count - 1.0) * pitch;
                    (count, first)
                };
                let (nu, fu) = span(plate[0], plate[2]);
                let (nv, fv) = span(plate[1], plate[3]);
                if nu < 1.0 || nv < 1.0 {
                    return None;
                }
                let half = 0.5 * side;
                Some(Lattice::new(
                    [fu, fv],
                    [pitch, pitch],
                    [half, half],
                    [nu - 1.0, nv - 1.0],
                    sigma,
                ))
            })
            .flatten();

        let mut bbox = grow(plate);
        if let Some(f) = &fingers {
            bbox[3] = bbox[3].max(f.bbox[3]);
        }
        Geometry {
            inv_sigma: 1.0 / sigma,
            plate,
            fingers,
            holes,
            bbox,
        }
    }

    /// Blurred plate indicator at plate point `(u, v)`; `holes = false` gives the outline
    /// (holes filled).
    #[inline]
    pub(crate) fn coverage<C: Cdf>(&self, cdf: &C, u: f64, v: f64, holes: bool) -> f64 {
        if u < self.bbox[0] || u > self.bbox[2] || v < self.bbox[1] || v > self.bbox[3] {
            return 0.0;
        }
        let is = self.inv_sigma;
        let p = &self.plate;
        let mut c = 0.0;
        let bu = box1(cdf, is, u, p[0], p[2]);
        if bu != 0.0 {
            c = bu * box1(cdf, is, v, p[1], p[3]);
        }
        if let Some(f) = &self.fingers {
            c += if C::EXACT {
                f.coverage_exact(is, u, v)
            } else {
                f.coverage(cdf, is, u, v)
            };
        }
        if holes && let Some(h) = &self.holes {
            c -= if C::EXACT {
                h.coverage_exact(is, u, v)
            } else {
                h.coverage(cdf, is, u, v)
            };
        }
        c
    }

    /// Blurred outline (holes filled) at `(u, v)` with the exact CDF; comb fingers only
    /// with `fingers`.
    fn outline_exact(&self, u: f64, v: f64, fingers: bool) -> f64 {
        let is = self.inv_sigma;
        let p = &self.plate;
        let mut c = box1(&ExactCdf, is, u, p[0], p[2]) * box1(&ExactCdf, is, v, p[1], p[3]);
        if fingers && let Some(f) = &self.fingers {
            c += f.coverage_exact(is, u, v);
        }
        c
    }

    /// Whether `(u, v)` lies in the comb's own region: the band of its fingers from the first
    /// to the last, the gaps between them included (false without fingers).
    fn in_comb(&self, u: f64, v: f64) -> bool {
        self.fingers.as_ref().is_some_and(|f| {
            let lo = [f.first[0] - f.half[0], f.first[1] - f.half[1]];
            let hi = [
                f.first[0] + f.last[0] * f.pitch[0] + f.half[0],
                f.first[1] + f.last[1] * f.pitch[1] + f.half[1],
            ];
            (lo[0]..=hi[0]).contains(&u) && (lo[1]..=hi[1]).contains(&v)
        })
    }

    /// Width of a comb finger, pixels (0 without fingers).
    fn finger_width(&self) -> f64 {
        self.fingers.as_ref().map_or(0.0, |f| 2.0 * f.half[0])
    }

    /// Outline rectangle `[x0, y0, x1, y1]` in frame-0 pixels.
    pub(crate) fn plate_rect(&self) -> [f64; 4] {
        self.plate
    }
}

/// One sinusoid of a band-limited texture: `amp * cos(kx x + ky y + phase)`.
#[derive(Debug, Clone, Copy)]
struct Wave {
    kx: f64,
    ky: f64,
    phase: f64,
    amp: f64,
}

fn random_waves(rng: &mut StdRng, n: u32, rms: f64, wavelength_px: [f64; 2]) -> Vec<Wave> {
    if n == 0 || rms == 0.0 {
        return Vec::new();
    }
    let amp = rms * (2.0 / f64::from(n)).sqrt();
    let (lo, hi) = (
        wavelength_px[0].ln(),
        wavelength_px[1].max(wavelength_px[0]).ln(),
    );
    (0..n)
        .map(|_| {
            let lambda = (lo + (hi - lo) * rng.random::<f64>()).exp();
            let dir = TAU * rng.random::<f64>();
            let k = TAU / lambda;
            Wave {
                kx: k * dir.cos(),
                ky: k * dir.sin(),
                phase: TAU * rng.random::<f64>(),
                amp,
            }
        })
        .collect()
}

/// Adds `sum waves(p0 + c * dp)` to `out[c]`, by complex rotation (no trig per pixel).
fn add_waves_along(waves: &[Wave], p0: [f64; 2], dp: [f64; 2], out: &mut [f64]) {
    for w in waves {
        let (mut si, mut co) = (w.kx * p0[0] + w.ky * p0[1] + w.phase).sin_cos();
        let (ds, dc) = (w.kx * dp[0] + w.ky * dp[1]).sin_cos();
        for o in out.iter_mut() {
            *o += w.amp * co;
            (co, si) = (co * dc - si * ds, si * dc + co * ds);
        }
    }
}

/// A small Gaussian dark spot on the plate (moves with it).
#[derive(Debug, Clone, Copy)]
struct Speck {
    u: f64,
    v: f64,
    inv_2s2: f64,
    depth: f64,
    /// Squared distance beyond which the speck is ignored (from a pixel centre).
    reach2: f64,
}

/// Specks are culled per pixel with a `u64` bit set.
pub(crate) const MAX_SPECKS: u32 = 64;

/// The device and optics, ready to render.
pub(crate) struct Scene {
    width: usize,
    height: usize,
    centre: [f64; 2],
    supersample: u32,
    pub(crate) geom: Geometry,
    grain: Vec<Wave>,
    specks: Vec<Speck>,
    /// Substrate brightness per pixel, DN (fixed on the sensor).
    substrate: Vec<f64>,
    plate_dn: f64,
    table: CdfTable,
}

impl Scene {
    pub(crate) fn new(cfg: &SynthConfig) -> Scene {
        let s = &cfg.scene;
        let (width, height) = (cfg.width as usize, cfg.height as usize);
        let centre = [0.5 * (width as f64 - 1.0), 0.5 * (height as f64 - 1.0)];
        let geom = Geometry::new(cfg);
        let um = |v: f64| v / s.um_per_px;
        let wl = [um(s.grain_wavelength_um[0]), um(s.grain_wavelength_um[1])];

        let grain = random_waves(
            &mut stream(cfg.seed, STREAM_GRAIN),
            s.grain_waves,
            s.grain_rms,
            wl,
        );

        let mut substrate = vec![s.substrate_dn; width * height];
        if cfg.substrate_texture {
            let mut rng = stream(cfg.seed, STREAM_SUBSTRATE);
            let mut waves = random_waves(
                &mut rng,
                s.substrate_waves,
                s.substrate_texture_rms,
                [
                    um(s.substrate_wavelength_um[0]),
                    um(s.substrate_wavelength_um[1]),
                ],
            );
            // in focus, through the same optics: the Gaussian PSF's transfer function
            // exp(-sigma^2 k^2 / 2) at each wave's spatial frequency
            let sigma = s.psf_sigma_px();
            for w in &mut waves {
                let k2 = w.kx * w.kx + w.ky * w.ky;
                w.amp *= (-0.5 * sigma * sigma * k2).exp();
            }
            let mut row = vec![0.0; width];
            for (r, out) in substrate.chunks_exact_mut(width).enumerate() {
                row.fill(0.0);
                add_waves_along(&waves, [0.0, r as f64], [1.0, 0.0], &mut row);
                for (o, g) in out.iter_mut().zip(&row) {
                    *o *= 1.0 + g;
                }
            }
        }

        let mut rng = stream(cfg.seed, STREAM_SPECKS);
        let p = geom.plate_rect();
        let (u0, u1) = (p[0].max(0.0) + 4.0, p[2].min(width as f64 - 1.0) - 4.0);
        let (v0, v1) = (p[1].max(0.0) + 4.0, p[3].min(height as f64 - 1.0) - 4.0);
        let mut uniform = |lo: f64, hi: f64| lo + (hi - lo) * rng.random::<f64>();
        let specks = if u1 > u0 && v1 > v0 {
            (0..s.specks.min(MAX_SPECKS))
                .map(|_| {
                    let sigma = uniform(s.speck_sigma_px[0], s.speck_sigma_px[1]);
                    let reach = 5.0 * sigma + 1.0;
                    Speck {
                        u: uniform(u0, u1),
                        v: uniform(v0, v1),
                        inv_2s2: 0.5 / (sigma * sigma),
                        depth: uniform(s.speck_depth[0], s.speck_depth[1]),
                        reach2: reach * reach,
                    }
                })
                .collect()
        } else {
            Vec::new()
        };

        Scene {
            width,
            height,
            centre,
            supersample: cfg.supersample,
            geom,
            grain,
            specks,
            substrate,
            plate_dn: s.plate_dn,
            table: CdfTable::new(),
        }
    }

    pub(crate) fn centre(&self) -> [f64; 2] {
        self.centre
    }

    /// Renders the optical image (DN, before the camera) at `pose`, one row at a time:
    /// `sink(row_index, values)`.
    pub(crate) fn render_rows<F: FnMut(usize, &[f64])>(&self, pose: &Pose, sink: F) {
        self.render_rows_with(&self.table, pose, sink);
    }

    /// As [`Scene::render_rows`] with a chosen CDF (tests compare the table with `erf`).
    pub(crate) fn render_rows_with<C: Cdf, F: FnMut(usize, &[f64])>(
        &self,
        cdf: &C,
        pose: &Pose,
        mut sink: F,
    ) {
        let (w, h) = (self.width, self.height);
        let [cx, cy] = self.centre;
        let (sa, ca) = pose.angle_deg.to_radians().sin_cos();
        let n = self.supersample as usize;
        // Sub-pixel sample offsets, rotated into plate coordinates.
        let offsets: Vec<[f64; 2]> = (0..n * n)
            .map(|k| {
                let ox = ((k % n) as f64 + 0.5) / n as f64 - 0.5;
                let oy = ((k / n) as f64 + 0.5) / n as f64 - 0.5;
                [ca * ox - sa * oy, sa * ox + ca * oy]
            })
            .collect();
        let inv_count = 1.0 / (n * n) as f64;
        let margin = if n > 1 { 0.5 * SQRT_2 } else { 0.0 };
        let b = self.geom.bbox;
        let bbox = [b[0] - margin, b[1] - margin, b[2] + margin, b[3] + margin];

        let mut grain = vec![0.0; w];
        let mut row = vec![0.0; w];
        for r in 0..h {
            // Plate coordinates of this row's pixel centres: p0 + c * (ca, sa).
            let x0 = -cx - pose.tx_px;
            let y0 = r as f64 - cy - pose.ty_px;
            let u0 = cx + ca * x0 - sa * y0;
            let v0 = cy + sa * x0 + ca * y0;
            grain.fill(1.0);
            add_waves_along(&self.grain, [u0, v0], [ca, sa], &mut grain);
            let substrate = &self.substrate[r * w..(r + 1) * w];
            for c in 0..w {
                let u = u0 + c as f64 * ca;
                let v = v0 + c as f64 * sa;
                let sub = substrate[c];
                if u < bbox[0] || u > bbox[2] || v < bbox[1] || v > bbox[3] {
                    row[c] = sub;
                    continue;
                }
                let mut near = 0u64;
                for (k, s) in self.specks.iter().enumerate() {
                    let (du, dv) = (u - s.u, v - s.v);
                    if du * du + dv * dv < s.reach2 {
                        near |= 1 << k;
                    }
                }
                let (mut sum_p, mut sum_lit) = (0.0, 0.0);
                for o in &offsets {
                    let (us, vs) = (u + o[0], v + o[1]);
                    let p = self.geom.coverage(cdf, us, vs, true);
                    if p == 0.0 {
                        continue;
                    }
                    let mut lit = 1.0;
                    let mut bits = near;
                    while bits != 0 {
                        let s = &self.specks[bits.trailing_zeros() as usize];
                        bits &= bits - 1;
                        let (du, dv) = (us - s.u, vs - s.v);
                        lit -= s.depth * (-(du * du + dv * dv) * s.inv_2s2).exp();
                    }
                    sum_p += p;
                    sum_lit += p * lit.max(0.0);
                }
                row[c] = sub * (1.0 - sum_p * inv_count)
                    + self.plate_dn * grain[c] * sum_lit * inv_count;
            }
            sink(r, &row);
        }
    }

    /// 255 over the whole moving part at the reference pose: the plate outline (holes
    /// filled, at >= 50 % coverage) and its comb's region (fingers and the gaps between
    /// them), not eroded. What a mask found from the motion may cover (see `outline_mask`
    /// for the generator's own mask, which leaves the comb out).
    pub(crate) fn moving_region(&self) -> Vec<u8> {
        let (w, h) = (self.width, self.height);
        (0..w * h)
            .map(|i| {
                let (u, v) = ((i % w) as f64, (i / w) as f64);
                let on = self.geom.outline_exact(u, v, false) >= 0.5 || self.geom.in_comb(u, v);
                if on { 255 } else { 0 }
            })
            .collect()
    }

    /// 255 where the plate outline (holes filled) covers the pixel centre at the reference
    /// pose by at least 50 %, eroded by `erode` pixels (square element; the frame border
    /// does not erode). Comb fingers are left out unless they are wide enough to survive the
    /// erosion whole (`width >= 2 erode + 3` px): otherwise they would leave 1-px slivers.
    pub(crate) fn outline_mask(&self, erode: u32) -> Vec<u8> {
        let (w, h) = (self.width, self.height);
        let fingers = self.geom.finger_width() >= f64::from(2 * erode + 3);
        let mut m: Vec<bool> = (0..w * h)
            .map(|i| {
                let (u, v) = ((i % w) as f64, (i / w) as f64);
                self.geom.outline_exact(u, v, fingers) >= 0.5
            })
            .collect();
        let e = erode as usize;
        if e > 0 {
            // Separable min filter: rows, then columns.
            let mut tmp = m.clone();
            for r in 0..h {
                for c in 0..w {
                    let (a, b) = (c.saturating_sub(e), (c + e).min(w - 1));
                    tmp[r * w + c] = m[r * w + a..=r * w + b].iter().all(|&x| x);
                }
            }
            for r in 0..h {
                for c in 0..w {
                    let (a, b) = (r.saturating_sub(e), (r + e).min(h - 1));
                    m[r * w + c] = (a..=b).all(|rr| tmp[rr * w + c]);
                }
            }
        }
        m.into_iter().map(|x| if x { 255 } else { 0 }).collect()
    }
}
