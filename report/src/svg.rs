//! A small hand-built SVG chart: linear axes with "nice" ticks, lines, markers, error bars,
//! bands, marker lines, a title and a legend above the plot area (never over the data).
//!
//! Hand-built rather than plotters because the charts are inlined into one HTML page: the
//! page's CSS sets the fonts, every element gets a class instead of inline font attributes,
//! ids are unique per chart (clip paths), and no `xmlns` URL or other address is written.

use std::fmt::Write as _;

/// Escapes `&`, `<`, `>`, `"` and `'` for HTML text and attribute values.
pub fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for ch in s.chars() {
        match ch {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

/// Ticks for `lo..=hi`: multiples of a step of 1, 2 or 5 x 10^k, at most `max_n` of them;
/// with `integer` the step is at least 1 (cycle and frame axes never get half ticks).
/// Returns the ticks and the step.
pub fn nice_ticks(lo: f64, hi: f64, max_n: usize, integer: bool) -> (Vec<f64>, f64) {
    let (lo, hi) = (lo.min(hi), lo.max(hi));
    if !(lo.is_finite() && hi.is_finite()) {
        return (Vec::new(), 1.0);
    }
    let span = hi - lo;
    if span <= 0.0 {
        return (vec![lo], 1.0);
    }
    let raw = span / (max_n.max(2) - 1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let mut step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw * (1.0 - 1e-12))
        .unwrap_or(10.0 * mag);
    if integer && step < 1.0 {
        step = 1.0;
    }
    let first = (lo / step - 1e-9).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    let ticks = (first..=last)
        .map(|k| {
            let v = k as f64 * step;
            if v.abs() < step * 1e-9 { 0.0 } else { v }
        })
        .collect();
    (ticks, step)
}

/// Decimals that show a tick step without rounding it away.
pub fn decimals_for(step: f64) -> usize {
    if step >= 1.0 || !step.is_finite() || step <= 0.0 {
        0
    } else {
        (-step.log10() - 1e-9).ceil() as usize
    }
}

/// A tick's label: fixed decimals enough for `step`, or scientific notation for steps below
/// 1e-4 (a label of ten digits would run into the axis title).
pub fn tick_label(v: f64, step: f64) -> String {
    if step < 1e-4 {
        if v == 0.0 {
            "0".into()
        } else {
            format!("{v:.1e}")
        }
    } else {
        let d = decimals_for(step);
        format!("{v:.d$}")
    }
}

/// `lo..hi` widened by `frac` of its span on both sides; a zero span becomes a small one.
pub fn padded(lo: f64, hi: f64, frac: f64) -> (f64, f64) {
    if !(lo.is_finite() && hi.is_finite()) {
        return (-1.0, 1.0);
    }
    let span = hi - lo;
    if span <= 0.0 {
        let h = (lo.abs() * 0.05).max(1e-9);
        return (lo - h, hi + h);
    }
    (lo - frac * span, hi + frac * span)
}

/// The extent of finite values, or None.
pub fn extent(values: impl IntoIterator<Item = f64>) -> Option<(f64, f64)> {
    let mut r: Option<(f64, f64)> = None;
    for v in values.into_iter().filter(|v| v.is_finite()) {
        r = Some(match r {
            None => (v, v),
            Some((a, b)) => (a.min(v), b.max(v)),
        });
    }
    r
}

/// Series colours (colour-blind safe, after Okabe and Ito).
pub const BLUE: &str = "#0072b2";
pub const ORANGE: &str = "#e69f00";
pub const GREEN: &str = "#009e73";
pub const RED: &str = "#d55e00";
pub const PURPLE: &str = "#cc79a7";
pub const SKY: &str = "#56b4e9";
pub const GREY: &str = "#888888";

/// How a legend entry is drawn.
#[derive(Debug, Clone, Copy)]
pub enum Swatch {
    Line,
    Dashed,
    Dot,
    Band,
}

/// One chart under construction. Coordinates are data units; `finish` returns the SVG.
pub struct Chart {
    id: String,
    w: f64,
    h: f64,
    ml: f64,
    mr: f64,
    mt: f64,
    mb: f64,
    x: (f64, f64),
    y: (f64, f64),
    xlabel: String,
    ylabel: String,
    x_integer: bool,
    title: String,
    data: String,
    legend: Vec<(String, &'static str, Swatch)>,
}

impl Chart {
    /// A `w x h` chart (SVG user units; the page scales it to its column) with data ranges
    /// `x` and `y`. `id` must be unique in the page.
    pub fn new(id: &str, (w, h): (f64, f64), x: (f64, f64), y: (f64, f64)) -> Self {
        Self {
            id: id.to_string(),
            w,
            h,
            ml: 78.0,
            mr: 20.0,
            mt: 46.0,
            mb: 48.0,
            x,
            y,
            xlabel: String::new(),
            ylabel: String::new(),
            x_integer: false,
            title: String::new(),
            data: String::new(),
            legend: Vec::new(),
        }
    }

    pub fn labels(mut self, x: &str, y: &str) -> Self {
        self.xlabel = x.to_string();
        self.ylabel = y.to_string();
        self
    }

    pub fn title(mut self, t: &str) -> Self {
        self.title = t.to_string();
        self
    }

    /// Integer ticks only on the x axis (cycles, frames, phases).
    pub fn integer_x(mut self) -> Self {
        self.x_integer = true;
        self
    }

    fn px(&self, x: f64) -> f64 {
        let (a, b) = self.x;
        self.ml + (x - a) / (b - a) * (self.w - self.ml - self.mr)
    }

    fn py(&self, y: f64) -> f64 {
        let (a, b) = self.y;
        self.h - self.mb - (y - a) / (b - a) * (self.h - self.mt - self.mb)
    }

    pub fn legend(&mut self, label: &str, color: &'static str, s: Swatch) {
        self.legend.push((label.to_string(), color, s));
    }

    /// A polyline through the finite points (a gap where a point is not finite).
    pub fn line(&mut self, pts: &[(f64, f64)], color: &str, width: f64, dash: bool) {
        let mut seg: Vec<String> = Vec::new();
        let dash = if dash {
            " stroke-dasharray=\"5 4\""
        } else {
            ""
        };
        let flush = |seg: &mut Vec<String>, out: &mut String| {
            if seg.len() >= 2 {
                let _ = writeln!(
                    out,
                    "<polyline fill=\"none\" stroke=\"{color}\" stroke-width=\"{width}\"{dash} points=\"{}\"/>",
                    seg.join(" ")
                );
            }
            seg.clear();
        };
        let mut out = String::new();
        for &(x, y) in pts {
            if x.is_finite() && y.is_finite() {
                seg.push(format!("{:.1},{:.1}", self.px(x), self.py(y)));
            } else {
                flush(&mut seg, &mut out);
            }
        }
        flush(&mut seg, &mut out);
        self.data.push_str(&out);
    }

    /// Filled circles of radius `r` (px) at the finite points.
    pub fn markers(&mut self, pts: &[(f64, f64)], r: f64, color: &str) {
        for &(x, y) in pts {
            if x.is_finite() && y.is_finite() {
                let _ = writeln!(
                    self.data,
                    "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"{r}\" fill=\"{color}\"/>",
                    self.px(x),
                    self.py(y)
                );
            }
        }
    }

    /// Vertical error bars `y +/- e` with caps (none where `e` is not finite).
    pub fn error_bars(&mut self, pts: &[(f64, f64, f64)], color: &str, width: f64) {
        let mut d = String::new();
        for &(x, y, e) in pts {
            if !(x.is_finite() && y.is_finite() && e.is_finite()) {
                continue;
            }
            let (cx, y0, y1) = (self.px(x), self.py(y - e), self.py(y + e));
            let _ = write!(
                d,
                "M{cx:.1} {y0:.1}V{y1:.1}M{:.1} {y0:.1}h6M{:.1} {y1:.1}h6",
                cx - 3.0,
                cx - 3.0
            );
        }
        if !d.is_empty() {
            let _ = writeln!(
                self.data,
                "<path fill=\"none\" stroke=\"{color}\" stroke-width=\"{width}\" d=\"{d}\"/>"
            );
        }
    }

    /// A shaded band between `lo` and `hi` along x (points `(x, lo, hi)`, x increasing);
    /// a non-finite point splits the band.
    pub fn band(&mut self, pts: &[(f64, f64, f64)], color: &str, opacity: f64) {
        let mut run: Vec<(f64, f64, f64)> = Vec::new();
        let mut out = String::new();
        let emit = |run: &mut Vec<(f64, f64, f64)>, out: &mut String, me: &Chart| {
            if run.is_empty() {
                return;
            }
            // a single point gets a band one marker wide, so it stays visible
            let pts: Vec<(f64, f64, f64)> = if run.len() == 1 {
                let (x, lo, hi) = run[0];
                let dx = (me.x.1 - me.x.0) * 0.004;
                vec![(x - dx, lo, hi), (x + dx, lo, hi)]
            } else {
                run.clone()
            };
            let mut p: Vec<String> = pts
                .iter()
                .map(|&(x, _, hi)| format!("{:.1},{:.1}", me.px(x), me.py(hi)))
                .collect();
            p.extend(
                pts.iter()
                    .rev()
                    .map(|&(x, lo, _)| format!("{:.1},{:.1}", me.px(x), me.py(lo))),
            );
            let _ = writeln!(
                out,
                "<polygon fill=\"{color}\" fill-opacity=\"{opacity}\" stroke=\"none\" points=\"{}\"/>",
                p.join(" ")
            );
            run.clear();
        };
        for &(x, lo, hi) in pts {
            if x.is_finite() && lo.is_finite() && hi.is_finite() {
                run.push((x, lo, hi));
            } else {
                emit(&mut run, &mut out, self);
            }
        }
        emit(&mut run, &mut out, self);
        self.data.push_str(&out);
    }

    /// A filled rectangle between data corners `(x0, y0)` and `(x1, y1)` (histogram bars).
    pub fn rect(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), color: &str, opacity: f64) {
        let (a, b) = (self.px(x0.min(x1)), self.px(x0.max(x1)));
        let (c, d) = (self.py(y0.max(y1)), self.py(y0.min(y1)));
        let _ = writeln!(
            self.data,
            "<rect x=\"{a:.1}\" y=\"{c:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"{color}\" fill-opacity=\"{opacity}\" stroke=\"{color}\"/>",
            b - a,
            d - c
        );
    }

    /// A vertical marker line at `x` over the plot height, with an optional label at its top.
    pub fn vline(&mut self, x: f64, color: &str, label: Option<&str>) {
        if !x.is_finite() {
            return;
        }
        let (cx, top, bottom) = (self.px(x), self.mt, self.h - self.mb);
        let _ = writeln!(
            self.data,
            "<line x1=\"{cx:.1}\" y1=\"{top:.1}\" x2=\"{cx:.1}\" y2=\"{bottom:.1}\" stroke=\"{color}\" stroke-width=\"1.5\" stroke-dasharray=\"4 3\"/>"
        );
        if let Some(l) = label {
            let _ = writeln!(
                self.data,
                "<text class=\"mark\" x=\"{:.1}\" y=\"{:.1}\" fill=\"{color}\">{}</text>",
                cx + 3.0,
                top + 12.0,
                esc(l)
            );
        }
    }

    /// A horizontal reference line at `y`.
    pub fn hline(&mut self, y: f64, color: &str, dash: bool) {
        if !y.is_finite() {
            return;
        }
        let (x0, x1) = (self.x.0, self.x.1);
        self.line(&[(x0, y), (x1, y)], color, 1.0, dash);
    }

    /// Text in data coordinates (e.g. "no data"), centred.
    pub fn note(&mut self, x: f64, y: f64, text: &str) {
        let _ = writeln!(
            self.data,
            "<text class=\"note\" x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text>",
            self.px(x),
            self.py(y),
            esc(text)
        );
    }

    /// The finished SVG element.
    pub fn finish(self) -> String {
        let (w, h) = (self.w, self.h);
        let (l, r, t, b) = (self.ml, w - self.mr, self.mt, h - self.mb);
        let mut s = String::new();
        let _ = writeln!(
            s,
            "<svg class=\"chart\" id=\"{id}\" viewBox=\"0 0 {w} {h}\" width=\"{w}\" height=\"{h}\" role=\"img\">",
            id = esc(&self.id)
        );
        let _ = writeln!(
            s,
            "<defs><clipPath id=\"{id}-clip\"><rect x=\"{l}\" y=\"{t}\" width=\"{:.1}\" height=\"{:.1}\"/></clipPath></defs>",
            r - l,
            b - t,
            id = esc(&self.id)
        );
        let _ = writeln!(
            s,
            "<rect x=\"{l}\" y=\"{t}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"#fff\" stroke=\"#444\"/>",
            r - l,
            b - t
        );
        // grid and ticks
        let (xt, xstep) = nice_ticks(self.x.0, self.x.1, 11, self.x_integer);
        let (yt, ystep) = nice_ticks(self.y.0, self.y.1, 8, false);
        for v in xt {
            let x = self.px(v);
            let _ = writeln!(
                s,
                "<line class=\"grid\" x1=\"{x:.1}\" y1=\"{t}\" x2=\"{x:.1}\" y2=\"{b}\"/><text class=\"tick\" x=\"{x:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text>",
                b + 16.0,
                tick_label(v, xstep)
            );
        }
        for v in yt {
            let y = self.py(v);
            let _ = writeln!(
                s,
                "<line class=\"grid\" x1=\"{l}\" y1=\"{y:.1}\" x2=\"{r}\" y2=\"{y:.1}\"/><text class=\"tick\" x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>",
                l - 6.0,
                y + 4.0,
                tick_label(v, ystep)
            );
        }
        let _ = writeln!(
            s,
            "<g clip-path=\"url(#{}-clip)\">\n{}</g>",
            esc(&self.id),
            self.data
        );
        let _ = writeln!(
            s,
            "<text class=\"axis\" x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text>",
            (l + r) / 2.0,
            h - 10.0,
            esc(&self.xlabel)
        );
        let _ = writeln!(
            s,
            "<text class=\"axis\" transform=\"translate(16 {:.1}) rotate(-90)\" text-anchor=\"middle\">{}</text>",
            (t + b) / 2.0,
            esc(&self.ylabel)
        );
        if !self.title.is_empty() {
            let _ = writeln!(
                s,
                "<text class=\"title\" x=\"{l}\" y=\"16\">{}</text>",
                esc(&self.title)
            );
        }
        // legend in the top margin, left to right (estimated text widths: 6.6 px per char)
        let mut x = l;
        let y = t - 10.0;
        for (label, color, sw) in &self.legend {
            let mark = match sw {
                Swatch::Line => format!(
                    "<line x1=\"{x:.1}\" y1=\"{y:.1}\" x2=\"{:.1}\" y2=\"{y:.1}\" stroke=\"{color}\" stroke-width=\"2\"/>",
                    x + 22.0
                ),
                Swatch::Dashed => format!(
                    "<line x1=\"{x:.1}\" y1=\"{y:.1}\" x2=\"{:.1}\" y2=\"{y:.1}\" stroke=\"{color}\" stroke-width=\"1.5\" stroke-dasharray=\"4 3\"/>",
                    x + 22.0
                ),
                Swatch::Dot => format!(
                    "<circle cx=\"{:.1}\" cy=\"{y:.1}\" r=\"3.5\" fill=\"{color}\"/>",
                    x + 11.0
                ),
                Swatch::Band => format!(
                    "<rect x=\"{x:.1}\" y=\"{:.1}\" width=\"22\" height=\"10\" fill=\"{color}\" fill-opacity=\"0.3\"/>",
                    y - 5.0
                ),
            };
            let _ = writeln!(
                s,
                "{mark}<text class=\"legend\" x=\"{:.1}\" y=\"{:.1}\">{}</text>",
                x + 27.0,
                y + 4.0,
                esc(label)
            );
            x += 27.0 + 6.6 * label.chars().count() as f64 + 18.0;
        }
        s.push_str("</svg>\n");
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integer_axes_never_get_half_ticks() {
        for (lo, hi) in [
            (-0.5, 3.5),
            (-0.5, 0.5),
            (0.0, 1.0),
            (-0.4, 299.4),
            (3.0, 7.0),
        ] {
            let (t, step) = nice_ticks(lo, hi, 11, true);
            assert!(step >= 1.0, "{lo}..{hi}: step {step}");
            assert!(!t.is_empty(), "{lo}..{hi}");
            assert!(t.iter().all(|v| v.fract() == 0.0), "{lo}..{hi}: {t:?}");
            assert!(t.len() <= 11);
        }
        // without the flag a short axis does get fractional ticks
        let (t, _) = nice_ticks(-0.5, 3.5, 11, false);
        assert!(t.iter().any(|v| v.fract() != 0.0), "{t:?}");
    }

    #[test]
    fn ticks_are_nice_bounded_and_inside() {
        let (t, step) = nice_ticks(-0.0123, 0.0456, 8, false);
        assert_eq!(step, 0.01);
        assert_eq!(t.len(), 6); // -0.01 .. 0.04
        assert!(t.iter().all(|v| (-0.0123..=0.0456).contains(v)));
        assert_eq!(decimals_for(step), 2);
        assert_eq!(decimals_for(0.2), 1);
        assert_eq!(decimals_for(0.05), 2);
        assert_eq!(decimals_for(0.001), 3);
        assert_eq!(decimals_for(5.0), 0);
        let (t, _) = nice_ticks(-1.0, 1.0, 5, false);
        assert_eq!(t, vec![-1.0, -0.5, 0.0, 0.5, 1.0]);
    }

    #[test]
    fn tick_labels_stay_short() {
        assert_eq!(tick_label(0.25, 0.05), "0.25");
        assert_eq!(tick_label(3.0, 1.0), "3");
        assert_eq!(tick_label(2e-9, 1e-9), "2.0e-9");
        assert_eq!(tick_label(0.0, 1e-9), "0");
    }

    #[test]
    fn escaping() {
        assert_eq!(
            esc("a<b & \"c\" 'd'>"),
            "a&lt;b &amp; &quot;c&quot; &#39;d&#39;&gt;"
        );
    }

    #[test]
    fn a_chart_has_unique_clip_ids_and_no_addresses() {
        let mut c = Chart::new("fig-x", (600.0, 300.0), (0.0, 10.0), (-1.0, 1.0))
            .labels("cycle", "p-p (mdeg)")
            .title("t <1>")
            .integer_x();
        c.line(
            &[(0.0, 0.0), (1.0, f64::NAN), (2.0, 0.5), (3.0, 0.2)],
            BLUE,
            1.5,
            false,
        );
        c.band(&[(0.0, -0.1, 0.1), (1.0, -0.2, 0.2)], BLUE, 0.3);
        c.error_bars(&[(2.0, 0.5, 0.1)], BLUE, 1.0);
        c.vline(5.0, RED, Some("alarm"));
        c.legend("p-p", BLUE, Swatch::Line);
        let s = c.finish();
        assert!(s.contains("id=\"fig-x-clip\"") && s.contains("url(#fig-x-clip)"));
        assert!(!s.contains("http") && !s.contains("xmlns"));
        assert!(s.contains("t &lt;1&gt;"));
        // the NaN point splits the line; the lone first point draws no polyline
        assert_eq!(s.matches("<polyline").count(), 1, "{s}");
    }
}
