//! SVG plots of a run (plotters, SVG backend: text needs no font files).
//!
//! - `angle_vs_phase.svg`: phases > 1: the mean angle over cycles per phase with error bars
//!   (standard error of the mean over cycles; with one cycle, the frame's own SE) and the
//!   first few cycles as thin traces, like the thesis's Fig. 3-3. phases = 1: angle vs frame
//!   with the per-frame SE as error bars.
//! - `pp_per_cycle.svg`: peak-to-peak amplitude of harmonic 1 per cycle with error bars, in
//!   millidegrees about the run's mean p-p (the title gives the mean in degrees): the changes
//!   that matter are a few mdeg on about 0.4 deg, which 4-decimal degree labels hide. Change
//!   alarms are vertical lines at their cycles.
//!
//! Both keep the legend in a strip right of the plotting area, where it cannot cover data,
//! and put their ticks of cycles, phases and frames on whole numbers only.
//!
//! Error bars are drawn as plain path elements, so no extra plotters feature is needed.
//!
//! The input is [`PlotData`], which the writer fills while the run goes on; this module
//! depends on nothing else of the crate.

use crate::alarms::{Alarm, Quantity};
use plotters::coord::Shift;
use plotters::coord::ranged1d::Ranged;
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
    /// Change alarms: (cycle, a p-p alarm of harmonic 1), up to [`PlotData::MAX_POINTS`].
    pub alarms: Vec<(u64, bool)>,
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

    /// Adds a change alarm.
    pub fn add_alarm(&mut self, a: &Alarm) {
        if self.alarms.len() < Self::MAX_POINTS {
            let pp1 = a.quantity == Quantity::Pp && a.harmonic == 1;
            self.alarms.push((a.cycle, pp1));
        }
    }
}

type PlotResult = Result<(), Box<dyn std::error::Error>>;

const SIZE: (u32, u32) = (1000, 600);
/// Width of the legend strip right of the plotting area.
const LEGEND_W: u32 = 230;
/// Margin around the plotting area, pixels.
const MARGIN: u32 = 15;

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

/// Ticks on whole numbers within `[lo, hi]`: a step of 1, 2 or 5 times a power of ten, the
/// smallest that gives at most `max` ticks (cycles, phases and frames have no halves).
pub(crate) fn integer_ticks(lo: f64, hi: f64, max: usize) -> Vec<f64> {
    let (first, last) = (lo.ceil(), hi.floor());
    if !(first.is_finite() && last.is_finite()) || last < first {
        return Vec::new();
    }
    let span = last - first;
    let mut step = 1.0;
    'search: for scale in [1.0, 10.0, 100.0, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8] {
        for m in [1.0, 2.0, 5.0] {
            step = m * scale;
            if span / step + 1.0 <= max as f64 {
                break 'search;
            }
        }
    }
    let mut ticks = Vec::new();
    let mut t = (first / step).ceil() * step;
    while t <= last {
        ticks.push(t + 0.0); // + 0.0: no "-0" label for ceil(-0.5)
        t += step;
    }
    ticks
}

/// An f64 axis whose ticks are whole numbers only ([`integer_ticks`]): plotters' own f64
/// axis puts ticks at half cycles on short runs.
struct WholeAxis {
    range: std::ops::Range<f64>,
    ticks: Vec<f64>,
}

impl WholeAxis {
    fn new(lo: f64, hi: f64, max_ticks: usize) -> Self {
        Self {
            range: lo..hi,
            ticks: integer_ticks(lo, hi, max_ticks),
        }
    }
}

impl Ranged for WholeAxis {
    type FormatOption = plotters::coord::ranged1d::DefaultFormatting;
    type ValueType = f64;

    fn map(&self, v: &f64, limit: (i32, i32)) -> i32 {
        let span = self.range.end - self.range.start;
        let f = if span > 0.0 {
            (v - self.range.start) / span
        } else {
            0.5
        };
        limit.0 + (f * f64::from(limit.1 - limit.0)).round() as i32
    }

    fn key_points<Hint: plotters::coord::ranged1d::KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        // whole numbers only: no light (in-between) grid lines either
        if hint.weight().allow_light_points() {
            Vec::new()
        } else {
            self.ticks.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.range.clone()
    }
}

/// Decimals for labels of ticks about `(hi - lo) / 10` apart.
fn decimals(lo: f64, hi: f64) -> usize {
    let step = (hi - lo).abs() / 10.0;
    if !(step.is_finite() && step > 0.0) {
        return 3;
    }
    (-step.log10().floor()).clamp(0.0, 9.0) as usize
}

/// How an entry of the legend is drawn.
#[derive(Clone, Copy)]
enum Mark {
    Dot(RGBColor),
    Line(RGBColor),
    /// A vertical line (alarms).
    Bar(RGBColor),
}

/// Draws the legend `entries` into `area` (the strip right of the chart), from the height of
/// the plotting area's top.
fn draw_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    entries: &[(String, Mark)],
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    if entries.is_empty() {
        return Ok(());
    }
    let row = 24;
    let top = MARGIN as i32 + 8;
    let h = row * entries.len() as i32 + 8;
    let w = LEGEND_W as i32 - 12;
    area.draw(&Rectangle::new([(2, top - 8), (w, top - 8 + h)], BLACK))?;
    for (i, (label, mark)) in entries.iter().enumerate() {
        let y = top + row * i as i32 + 8;
        match *mark {
            Mark::Dot(c) => area.draw(&Circle::new((22, y), 4, c.filled()))?,
            Mark::Line(c) => {
                area.draw(&PathElement::new(vec![(10, y), (34, y)], c.stroke_width(2)))?
            }
            Mark::Bar(c) => area.draw(&PathElement::new(
                vec![(22, y - 8), (22, y + 8)],
                c.stroke_width(2),
            ))?,
        }
        area.draw(&Text::new(
            label.clone(),
            (42, y - 8),
            ("sans-serif", 15).into_font(),
        ))?;
    }
    Ok(())
}

/// Draws `pts` as markers with error bars (and a line through them if `line`).
fn draw_with_errors<DB: DrawingBackend, CT: CoordTranslate<From = (f64, f64)>>(
    chart: &mut ChartContext<'_, DB, CT>,
    pts: &[(f64, f64, f64)],
    color: RGBColor,
    cap: f64,
    line: bool,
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
    chart.draw_series(
        pts.iter()
            .map(|p| Circle::new((p.0, p.1), 3, color.filled())),
    )?;
    Ok(())
}

fn no_data_note<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    root.draw(&Text::new(
        "no data",
        (SIZE.0 as i32 / 2 - 30, SIZE.1 as i32 / 2),
        ("sans-serif", 24).into_font().color(&RED),
    ))
}

/// Faint in-between grid lines: they guide the eye without hatching the plot.
const LIGHT_GRID: RGBColor = RGBColor(238, 238, 238);

const TRACE_COLORS: [RGBColor; 6] = [
    RGBColor(160, 160, 220),
    RGBColor(220, 160, 160),
    RGBColor(160, 200, 160),
    RGBColor(200, 180, 120),
    RGBColor(170, 140, 200),
    RGBColor(120, 190, 200),
];

/// A drawing area and the error of its backend.
type Area<DB> = DrawingArea<DB, Shift>;
type AreaResult<T, DB> = Result<T, DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// The drawing areas of a plot: the chart's (under the title) and the legend strip.
fn layout<DB: DrawingBackend>(
    root: &Area<DB>,
    title: &str,
) -> AreaResult<(Area<DB>, Area<DB>), DB> {
    root.fill(&WHITE)?;
    let body = root.titled(title, ("sans-serif", 22))?;
    Ok(body.split_horizontally(SIZE.0 - LEGEND_W))
}

pub(crate) fn angle_plot(path: &Path, d: &PlotData) -> PlotResult {
    let root = SVGBackend::new(path, SIZE).into_drawing_area();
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
    let (area, legend_area) = layout(&root, &caption)?;
    let mut chart = ChartBuilder::on(&area)
        .margin(MARGIN)
        .x_label_area_size(45)
        .y_label_area_size(90)
        .build_cartesian_2d(WholeAxis::new(x0, x1, 17), y0..y1)?;
    let yd = decimals(y0, y1);
    chart
        .configure_mesh()
        .x_desc(if periodic { "phase" } else { "frame" })
        .y_desc("angle (deg)")
        .light_line_style(LIGHT_GRID)
        .x_label_formatter(&|v| format!("{}", v.round() as i64))
        .y_label_formatter(&|v| format!("{v:.yd$}"))
        .draw()?;
    if mean.is_empty() {
        no_data_note(&root)?;
        root.present()?;
        return Ok(());
    }
    let mut legend = Vec::new();
    if periodic {
        for (i, t) in d.traces.values().enumerate() {
            let color = TRACE_COLORS[i % TRACE_COLORS.len()];
            let mut t = t.clone();
            t.sort_by_key(|p| p.0);
            chart.draw_series(LineSeries::new(
                t.iter().map(|&(p, a, _)| (p as f64, a)),
                color,
            ))?;
        }
        if !d.traces.is_empty() {
            legend.push((
                format!("single cycles (first {})", d.traces.len()),
                Mark::Line(TRACE_COLORS[0]),
            ));
        }
    }
    let cap = (x1 - x0) * 0.006;
    draw_with_errors(&mut chart, &mean, BLUE, cap, periodic)?;
    let label = if periodic {
        "mean over cycles +/- SE"
    } else {
        "angle +/- SE"
    };
    legend.push((label.to_string(), Mark::Dot(BLUE)));
    draw_legend(&legend_area, &legend)?;
    root.present()?;
    Ok(())
}

/// Mean of the p-p values of `d`, degrees (NaN without any).
fn pp_mean(d: &PlotData) -> f64 {
    d.pp.iter().map(|p| p.1).sum::<f64>() / d.pp.len() as f64
}

pub(crate) fn pp_plot(path: &Path, d: &PlotData) -> PlotResult {
    let root = SVGBackend::new(path, SIZE).into_drawing_area();
    let mean = pp_mean(d);
    // millidegrees about the mean: the changes that matter are a few mdeg
    let pts: Vec<(f64, f64, f64)> =
        d.pp.iter()
            .map(|&(c, p, e)| (c as f64, (p - mean) * 1e3, e * 1e3))
            .collect();
    let (x0, x1) = x_range(&pts, (0.0, 1.0));
    let (y0, y1) = y_range(&pts);
    let title = if pts.is_empty() {
        "Peak-to-peak amplitude of harmonic 1 per cycle".to_string()
    } else {
        format!("Peak-to-peak amplitude of harmonic 1 per cycle, about its mean {mean:.6} deg")
    };
    let (area, legend_area) = layout(&root, &title)?;
    let mut chart = ChartBuilder::on(&area)
        .margin(MARGIN)
        .x_label_area_size(45)
        .y_label_area_size(90)
        .build_cartesian_2d(WholeAxis::new(x0, x1, 12), y0..y1)?;
    let yd = decimals(y0, y1);
    chart
        .configure_mesh()
        .x_desc("cycle")
        .light_line_style(LIGHT_GRID)
        .y_desc("p-p minus its mean (mdeg)")
        .x_label_formatter(&|v| format!("{}", v.round() as i64))
        .y_label_formatter(&|v| format!("{v:.yd$}"))
        .draw()?;
    if pts.is_empty() {
        no_data_note(&root)?;
        root.present()?;
        return Ok(());
    }
    let mut legend = Vec::new();
    let alarm_pp = RGBColor(220, 30, 30);
    let alarm_other = RGBColor(240, 160, 40);
    for (pp1, color, label) in [
        (true, alarm_pp, "p-p alarm"),
        (false, alarm_other, "phase or harmonic > 1 alarm"),
    ] {
        let cycles: Vec<f64> = d
            .alarms
            .iter()
            .filter(|a| a.1 == pp1)
            .map(|a| a.0 as f64)
            .collect();
        if cycles.is_empty() {
            continue;
        }
        chart.draw_series(
            cycles
                .iter()
                .map(|&c| PathElement::new(vec![(c, y0), (c, y1)], color.stroke_width(2))),
        )?;
        legend.push((label.to_string(), Mark::Bar(color)));
    }
    let cap = (x1 - x0) * 0.004;
    draw_with_errors(&mut chart, &pts, BLUE, cap, false)?;
    legend.insert(0, ("p-p +/- SE".to_string(), Mark::Dot(BLUE)));
    draw_legend(&legend_area, &legend)?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_whole_numbers_within_the_range() {
        assert_eq!(integer_ticks(-0.5, 3.5, 12), vec![0.0, 1.0, 2.0, 3.0]);
        assert!(
            integer_ticks(-0.5, 3.5, 12)[0].is_sign_positive(),
            "no -0 tick"
        );
        assert_eq!(integer_ticks(-0.5, 15.5, 17).len(), 16);
        let t = integer_ticks(-8.5, 307.5, 12);
        assert_eq!(t, vec![0.0, 50.0, 100.0, 150.0, 200.0, 250.0, 300.0]);
        let t = integer_ticks(0.5, 0.9, 12);
        assert!(t.is_empty(), "{t:?}");
        for (lo, hi) in [(-0.5, 4.5), (2.5, 61.5), (-3.0, 1234.0)] {
            let t = integer_ticks(lo, hi, 12);
            assert!(!t.is_empty() && t.len() <= 12, "{lo}..{hi}: {t:?}");
            assert!(t.iter().all(|v| v.fract() == 0.0 && *v >= lo && *v <= hi));
        }
    }
}
