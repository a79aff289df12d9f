//! SVG plots of a run (plotters, SVG backend: text needs no font files).
//!
//! - `angle_vs_phase.svg`: phases > 1: the mean angle over cycles per phase with error bars
//!   (standard error of the mean over cycles; with one cycle, the frame's own SE) and the
//!   first few cycles as thin traces, like the thesis's Fig. 3-3. phases = 1: angle vs frame
//!   with the per-frame SE as error bars.
//! - `pp_per_cycle.svg`: peak-to-peak amplitude of harmonic 1 per cycle with error bars.
//!
//! Error bars are drawn as plain path elements, so no extra plotters feature is needed.
//!
//! The input is [`PlotData`], which the writer fills while the run goes on; this module
//! depends on nothing else of the crate.

use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;

/// Data kept in memory for the plots, bounded for long runs.
#[derive(Debug, Default)]
pub(crate) struct PlotData {
    pub phases: u32,
    /// Per phase: mean over cycles (Welford) and the sum of squared per-frame SEs.
    pub per_phase: Vec<PhaseAcc>,
    /// Per-cycle traces (angle, se) by phase, for the first [`PlotData::MAX_TRACES`] cycles.
    pub traces: BTreeMap<u64, Vec<(u32, f64, f64)>>,
    /// phases = 1: (frame, angle, se) up to [`PlotData::MAX_POINTS`].
    pub points: Vec<(u64, f64, f64)>,
    /// (cycle, p-p of harmonic 1, its SE) up to [`PlotData::MAX_POINTS`].
    pub pp: Vec<(u64, f64, f64)>,
}

#[derive(Debug, Default, Clone, Copy)]
pub(crate) struct PhaseAcc {
    pub n: u64,
    pub mean: f64,
    pub m2: f64,
    pub se2_sum: f64,
}

impl PhaseAcc {
    fn add(&mut self, x: f64, se: f64) {
        self.n += 1;
        let d = x - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d * (x - self.mean);
        if se.is_finite() {
            self.se2_sum += se * se;
        }
    }

    /// Standard error of the mean over cycles; with one cycle, the frame's own SE.
    pub fn se(&self) -> f64 {
        match self.n {
            0 => f64::NAN,
            1 => self.se2_sum.sqrt(),
            n => (self.m2 / (n - 1) as f64 / n as f64).sqrt(),
        }
    }
}

impl PlotData {
    pub const MAX_TRACES: usize = 12;
    pub const MAX_POINTS: usize = 200_000;

    /// Empty plot data for a run of `phases` phases (one accumulator per phase).
    pub fn new(phases: u32) -> Self {
        Self {
            phases,
            per_phase: vec![PhaseAcc::default(); phases.max(1) as usize],
            ..Default::default()
        }
    }

    /// Adds an ok frame's angle and SE (a non-finite angle is skipped).
    pub fn add_frame(&mut self, seq: u64, phase: u32, cycle: u64, angle: f64, se: f64) {
        if !angle.is_finite() {
            return;
        }
        if self.phases <= 1 {
            if self.points.len() < Self::MAX_POINTS {
                self.points.push((seq, angle, se));
            }
            return;
        }
        if let Some(acc) = self.per_phase.get_mut(phase as usize) {
            acc.add(angle, se);
        }
        if self.traces.len() < Self::MAX_TRACES || self.traces.contains_key(&cycle) {
            self.traces
                .entry(cycle)
                .or_default()
                .push((phase, angle, se));
        }
    }

    /// Adds a cycle's p-p of harmonic 1 and its SE (a non-finite p-p is skipped).
    pub fn add_pp(&mut self, cycle: u64, pp: f64, se: f64) {
        if pp.is_finite() && self.pp.len() < Self::MAX_POINTS {
            self.pp.push((cycle, pp, se));
        }
    }
}

type PlotResult = Result<(), Box<dyn std::error::Error>>;

const SIZE: (u32, u32) = (900, 600);

/// (x, y, se) points; NaN SEs draw no bar.
fn y_range(pts: &[(f64, f64, f64)]) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for &(_, y, se) in pts {
        let e = if se.is_finite() { se } else { 0.0 };
        lo = lo.min(y - e);
        hi = hi.max(y + e);
    }
    if !lo.is_finite() || !hi.is_finite() {
        return (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(1e-6);
    (lo - pad, hi + pad)
}

fn x_range(pts: &[(f64, f64, f64)], fallback: (f64, f64)) -> (f64, f64) {
    let lo = pts.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
    let hi = pts.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
    if !lo.is_finite() {
        return fallback;
    }
    let pad = ((hi - lo) * 0.03).max(0.5);
    (lo - pad, hi + pad)
}

/// Draws `pts` as markers with error bars (and a line through them if `line`).
fn draw_with_errors<DB: DrawingBackend>(
    chart: &mut ChartContext<'_, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    pts: &[(f64, f64, f64)],
    color: RGBColor,
    cap: f64,
    line: bool,
    label: &str,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let bars = pts
        .iter()
        .filter(|p| p.2.is_finite())
        .flat_map(|&(x, y, e)| {
            [
                PathElement::new(vec![(x, y - e), (x, y + e)], color),
                PathElement::new(vec![(x - cap, y - e), (x + cap, y - e)], color),
                PathElement::new(vec![(x - cap, y + e), (x + cap, y + e)], color),
            ]
        });
    chart.draw_series(bars)?;
    if line {
        chart.draw_series(LineSeries::new(pts.iter().map(|p| (p.0, p.1)), color))?;
    }
    chart
        .draw_series(
            pts.iter()
                .map(|p| Circle::new((p.0, p.1), 3, color.filled())),
        )?
        .label(label)
        .legend(move |(x, y)| Circle::new((x + 10, y), 3, color.filled()));
    Ok(())
}

fn no_data_note<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    root.draw(&Text::new(
        "no data",
        (SIZE.0 as i32 / 2 - 30, SIZE.1 as i32 / 2),
        ("sans-serif", 24).into_font().color(&RED),
    ))
}

const TRACE_COLORS: [RGBColor; 6] = [
    RGBColor(160, 160, 220),
    RGBColor(220, 160, 160),
    RGBColor(160, 200, 160),
    RGBColor(200, 180, 120),
    RGBColor(170, 140, 200),
    RGBColor(120, 190, 200),
];

pub(crate) fn angle_plot(path: &Path, d: &PlotData) -> PlotResult {
    let root = SVGBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let periodic = d.phases > 1;
    let mean: Vec<(f64, f64, f64)> = if periodic {
        d.per_phase
            .iter()
            .enumerate()
            .filter(|(_, a)| a.n > 0)
            .map(|(p, a)| (p as f64, a.mean, a.se()))
            .collect()
    } else {
        d.points
            .iter()
            .map(|&(f, a, se)| (f as f64, a, se))
            .collect()
    };
    let mut all = mean.clone();
    if periodic {
        for t in d.traces.values() {
            all.extend(t.iter().map(|&(p, a, _)| (p as f64, a, f64::NAN)));
        }
    }
    let (x0, x1) = if periodic {
        (-0.5, d.phases as f64 - 0.5)
    } else {
        x_range(&all, (0.0, 1.0))
    };
    let (y0, y1) = y_range(&all);
    let caption = if periodic {
        format!("Rotation angle vs strobe phase ({} phases)", d.phases)
    } else {
        "Rotation angle vs frame".to_string()
    };
    let mut chart = ChartBuilder::on(&root)
        .caption(caption, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(90)
        .build_cartesian_2d(x0..x1, y0..y1)?;
    chart
        .configure_mesh()
        .x_desc(if periodic { "phase" } else { "frame" })
        .y_desc("angle (deg)")
        .y_label_formatter(&|v| format!("{v:.4}"))
        .draw()?;
    if mean.is_empty() {
        no_data_note(&root)?;
        root.present()?;
        return Ok(());
    }
    if periodic {
        for (i, t) in d.traces.values().enumerate() {
            let color = TRACE_COLORS[i % TRACE_COLORS.len()];
            let mut t = t.clone();
            t.sort_by_key(|p| p.0);
            let s = chart.draw_series(LineSeries::new(
                t.iter().map(|&(p, a, _)| (p as f64, a)),
                color,
            ))?;
            if i == 0 {
                s.label(format!("single cycles (first {})", d.traces.len()))
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
            }
        }
    }
    let cap = (x1 - x0) * 0.006;
    let label = if periodic {
        "mean over cycles, +/- SE"
    } else {
        "angle +/- SE"
    };
    draw_with_errors(&mut chart, &mean, BLUE, cap, periodic, label)?;
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

pub(crate) fn pp_plot(path: &Path, d: &PlotData) -> PlotResult {
    let root = SVGBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let pts: Vec<(f64, f64, f64)> = d.pp.iter().map(|&(c, p, e)| (c as f64, p, e)).collect();
    let (x0, x1) = x_range(&pts, (0.0, 1.0));
    let (y0, y1) = y_range(&pts);
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Peak-to-peak amplitude of harmonic 1 per cycle",
            ("sans-serif", 22),
        )
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(90)
        .build_cartesian_2d(x0..x1, y0..y1)?;
    chart
        .configure_mesh()
        .x_desc("cycle")
        .y_desc("p-p angle (deg)")
        .y_label_formatter(&|v| format!("{v:.4}"))
        .draw()?;
    if pts.is_empty() {
        no_data_note(&root)?;
        root.present()?;
        return Ok(());
    }
    let cap = (x1 - x0) * 0.004;
    draw_with_errors(&mut chart, &pts, BLUE, cap, false, "p-p +/- SE")?;
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}
