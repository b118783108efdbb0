//! Charts of aggregated series: one line per group with its band, smoothed if asked, the cost
//! limit as a dashed line; drawn as SVG by plotters, as a standalone pgfplots figure, or
//! written as CSV.

use std::sync::OnceLock;

use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::prelude::*;
use polab_api::{Band, Chart, GroupSeries, XAxis, group_label};

use super::latex;

/// One group's line, ready to draw.
#[derive(Debug, Clone, PartialEq)]
pub struct Line {
    /// The legend entry.
    pub label: String,
    /// x of each point.
    pub x: Vec<f64>,
    /// The (smoothed) mean.
    pub y: Vec<f64>,
    /// The band's lower edge (the mean itself without a band).
    pub lo: Vec<f64>,
    /// The band's upper edge.
    pub hi: Vec<f64>,
    /// Executions behind each point.
    pub n: Vec<u64>,
}

/// A chart ready to render in any format.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    /// The caption, if any.
    pub title: Option<String>,
    /// The x axis' label.
    pub x_label: String,
    /// The y axis' label: the metric.
    pub y_label: String,
    /// Whether the lines have bands.
    pub band: Band,
    /// Logarithmic axes.
    pub log_x: bool,
    /// Logarithmic y axis.
    pub log_y: bool,
    /// The lines, one per group.
    pub lines: Vec<Line>,
    /// Horizontal dashed lines: the cost limits of the charted executions.
    pub limits: Vec<f64>,
}

/// The exponential moving average of `values` with weight `w` on the past (0: unchanged).
pub fn smooth(values: &[f64], w: f64) -> Vec<f64> {
    let mut state = None;
    values
        .iter()
        .map(|&v| {
            let s = state.map_or(v, |s: f64| w * s + (1.0 - w) * v);
            state = Some(s);
            s
        })
        .collect()
}

fn x_label(x: XAxis) -> &'static str {
    match x {
        XAxis::Step => "environment steps",
        XAxis::Index => "epoch",
        XAxis::WallTime => "wall time (s)",
        XAxis::Episode => "episode",
    }
}

impl Figure {
    /// The figure of `groups` as `chart` asks; `limits` are drawn as dashed lines.
    pub fn new(chart: &Chart, groups: &[GroupSeries], limits: Vec<f64>) -> Self {
        let style = &chart.style;
        let lines = groups
            .iter()
            .map(|g| {
                let (lo, hi): (Vec<f64>, Vec<f64>) = match style.band {
                    Band::Std => g
                        .mean
                        .iter()
                        .zip(&g.std)
                        .map(|(m, s)| (m - s, m + s))
                        .unzip(),
                    Band::MinMax => (g.min.clone(), g.max.clone()),
                    Band::None => (g.mean.clone(), g.mean.clone()),
                };
                let (y, lo, hi) = (
                    smooth(&g.mean, style.smooth),
                    smooth(&lo, style.smooth),
                    smooth(&hi, style.smooth),
                );
                // A log axis has no place for x <= 0 or y <= 0.
                let kept: Vec<usize> = (0..g.x.len())
                    .filter(|&k| (!style.log_x || g.x[k] > 0.0) && (!style.log_y || y[k] > 0.0))
                    .collect();
                let at = |v: &[f64]| kept.iter().map(|&k| v[k]).collect::<Vec<_>>();
                let mut line = Line {
                    label: group_label(&g.key),
                    x: at(&g.x),
                    y: at(&y),
                    lo: at(&lo),
                    hi: at(&hi),
                    n: kept.iter().map(|&k| g.count[k]).collect(),
                };
                if style.log_y {
                    // The band's lower edge may cross zero: it stops at the line.
                    for (lo, y) in line.lo.iter_mut().zip(&line.y) {
                        if *lo <= 0.0 {
                            *lo = *y;
                        }
                    }
                }
                line
            })
            .filter(|l| !l.x.is_empty())
            .collect();
        Self {
            title: style.title.clone(),
            x_label: x_label(chart.aggregation.x).to_owned(),
            y_label: chart.aggregation.metric.clone(),
            band: style.band,
            log_x: style.log_x,
            log_y: style.log_y,
            lines,
            limits: limits
                .into_iter()
                .filter(|d| !style.log_y || *d > 0.0)
                .collect(),
        }
    }

    /// The x range and the y range of everything drawn; a unit range around a single value.
    fn bounds(&self) -> ((f64, f64), (f64, f64)) {
        let span = |values: &mut dyn Iterator<Item = f64>| {
            let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                (lo.min(v), hi.max(v))
            });
            match (lo.is_finite(), lo < hi) {
                (false, _) => (0.0, 1.0),
                (true, true) => (lo, hi),
                (true, false) => (lo - 0.5 * lo.abs().max(1.0), hi + 0.5 * hi.abs().max(1.0)),
            }
        };
        let x = span(&mut self.lines.iter().flat_map(|l| l.x.iter().copied()));
        let y = span(
            &mut self
                .lines
                .iter()
                .flat_map(|l| l.lo.iter().chain(&l.hi).copied())
                .chain(self.limits.iter().copied()),
        );
        (x, y)
    }

    /// The chart as an SVG document.
    pub fn svg(&self) -> Result<String, String> {
        register_font()?;
        let ((x0, x1), (y0, y1)) = self.bounds();
        let pad = if self.log_y { 0.0 } else { (y1 - y0) * 0.05 };
        let (y0, y1) = (y0 - pad, y1 + pad);
        let legend = self.legend();
        let mut svg = String::new();
        {
            let size = (WIDTH, PLOT_HEIGHT + legend.height());
            let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
            root.fill(&WHITE)
                .map_err(|e| format!("drawing the chart: {e}"))?;
            let (plot, below) = root.split_vertically(PLOT_HEIGHT);
            legend
                .draw(&below)
                .map_err(|e| format!("drawing the legend: {e}"))?;
            let root = plot;
            match (self.log_x, self.log_y) {
                (false, false) => self.draw(&root, x0..x1, y0..y1),
                (true, false) => self.draw(&root, (x0..x1).log_scale(), y0..y1),
                (false, true) => self.draw(&root, x0..x1, (y0..y1).log_scale()),
                (true, true) => self.draw(&root, (x0..x1).log_scale(), (y0..y1).log_scale()),
            }
            .map_err(|e| format!("drawing the chart: {e}"))?;
            root.present()
                .map_err(|e| format!("drawing the chart: {e}"))?;
        }
        Ok(svg)
    }

    fn draw<X, Y>(
        &self,
        root: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
        x: X,
        y: Y,
    ) -> Result<(), DrawingAreaErrorKind<<SVGBackend<'static> as DrawingBackend>::ErrorType>>
    where
        X: AsRangedCoord<Value = f64>,
        Y: AsRangedCoord<Value = f64>,
        X::CoordDescType: ValueFormatter<f64>,
        Y::CoordDescType: ValueFormatter<f64>,
    {
        let mut builder = ChartBuilder::on(root);
        builder
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(64);
        if let Some(title) = &self.title {
            builder.caption(title, ("sans-serif", 20));
        }
        let mut chart = builder.build_cartesian_2d(x, y)?;
        chart
            .configure_mesh()
            .x_desc(&self.x_label)
            .y_desc(&self.y_label)
            .x_label_formatter(&tick)
            .y_label_formatter(&tick)
            .label_style(("sans-serif", 14))
            .axis_desc_style(("sans-serif", 15))
            .bold_line_style(RGBColor(225, 225, 225))
            .light_line_style(WHITE)
            .draw()?;
        for (k, line) in self.lines.iter().enumerate() {
            let color = palette(k);
            if self.band != Band::None {
                let outline: Vec<(f64, f64)> = line
                    .x
                    .iter()
                    .copied()
                    .zip(line.hi.iter().copied())
                    .chain(line.x.iter().copied().zip(line.lo.iter().copied()).rev())
                    .collect();
                chart.draw_series(std::iter::once(Polygon::new(
                    outline,
                    color.mix(0.2).filled(),
                )))?;
            }
            chart.draw_series(LineSeries::new(
                line.x.iter().copied().zip(line.y.iter().copied()),
                color.stroke_width(2),
            ))?;
        }
        let ((x0, x1), _) = self.bounds();
        for &d in &self.limits {
            chart.draw_series(DashedLineSeries::new(
                [(x0, d), (x1, d)],
                6,
                4,
                BLACK.stroke_width(1),
            ))?;
        }
        Ok(())
    }

    /// The legend: each line's label, then each cost limit's.
    fn legend(&self) -> Legend {
        let lines = self
            .lines
            .iter()
            .enumerate()
            .map(|(k, line)| (line.label.clone(), palette(k), false));
        let limits = self
            .limits
            .iter()
            .map(|d| (format!("cost limit {}", latex::number(*d)), BLACK, true));
        Legend {
            entries: lines.chain(limits).collect(),
        }
    }

    /// The chart as a standalone pgfplots figure with its data inline.
    pub fn tex(&self) -> String {
        let mut preamble = String::from("\\pgfplotsset{compat=1.18}\n");
        for k in 0..self.lines.len() {
            let RGBColor(r, g, b) = palette(k);
            preamble.push_str(&format!("\\definecolor{{line{k}}}{{RGB}}{{{r},{g},{b}}}\n"));
        }
        let mut options = vec![
            "width=12cm".to_owned(),
            "height=7cm".to_owned(),
            format!("xlabel={{{}}}", latex::escape(&self.x_label)),
            format!("ylabel={{{}}}", latex::escape(&self.y_label)),
            "grid=major".to_owned(),
            "legend pos=outer north east".to_owned(),
            "legend cell align=left".to_owned(),
        ];
        if let Some(title) = &self.title {
            options.push(format!("title={{{}}}", latex::escape(title)));
        }
        if self.log_x {
            options.push("xmode=log".to_owned());
        }
        if self.log_y {
            options.push("ymode=log".to_owned());
        }
        let coordinates = |x: &[f64], y: &mut dyn Iterator<Item = f64>| {
            x.iter()
                .zip(y)
                .map(|(x, y)| format!("({},{})", latex::number(*x), latex::number(y)))
                .collect::<Vec<_>>()
                .join(" ")
        };
        let mut body = format!(
            "\\begin{{tikzpicture}}\n\\begin{{axis}}[{}]\n",
            options.join(", ")
        );
        for (k, line) in self.lines.iter().enumerate() {
            if self.band != Band::None {
                let xs: Vec<f64> = line.x.iter().chain(line.x.iter().rev()).copied().collect();
                let edge = coordinates(
                    &xs,
                    &mut line.hi.iter().chain(line.lo.iter().rev()).copied(),
                );
                body.push_str(&format!(
                    "\\addplot[draw=none, fill=line{k}, fill opacity=0.2, forget plot] coordinates {{{edge}}} -- cycle;\n"
                ));
            }
            let mean = coordinates(&line.x, &mut line.y.iter().copied());
            body.push_str(&format!(
                "\\addplot[color=line{k}, thick, no markers] coordinates {{{mean}}};\n\\addlegendentry{{{}}}\n",
                latex::escape(&line.label)
            ));
        }
        let ((x0, x1), _) = self.bounds();
        for &d in &self.limits {
            let ends = coordinates(&[x0, x1], &mut [d, d].into_iter());
            body.push_str(&format!(
                "\\addplot[dashed, black, no markers] coordinates {{{ends}}};\n\\addlegendentry{{cost limit {}}}\n",
                latex::number(d)
            ));
        }
        body.push_str("\\end{axis}\n\\end{tikzpicture}\n");
        latex::standalone(&["pgfplots"], &preamble, &body)
    }

    /// The drawn data as CSV: one row per group and x.
    pub fn csv(&self) -> Result<String, String> {
        let mut out = csv::Writer::from_writer(Vec::new());
        let band = self.band.as_str();
        let header = [
            "group",
            &self.x_label,
            &self.y_label,
            &format!("{band}_lo"),
            &format!("{band}_hi"),
            "executions",
        ];
        let fail = |e: csv::Error| format!("writing CSV: {e}");
        out.write_record(header).map_err(fail)?;
        for line in &self.lines {
            for k in 0..line.x.len() {
                out.write_record([
                    line.label.clone(),
                    latex::number(line.x[k]),
                    latex::number(line.y[k]),
                    latex::number(line.lo[k]),
                    latex::number(line.hi[k]),
                    line.n[k].to_string(),
                ])
                .map_err(fail)?;
            }
        }
        let bytes = out.into_inner().map_err(|e| format!("writing CSV: {e}"))?;
        String::from_utf8(bytes).map_err(|e| e.to_string())
    }
}

/// An axis tick's label: at most four decimals, no trailing zeros (1000, not 1000.0).
/// The SVG's width, and the height of its plot; the legend goes below the plot, so that it
/// never covers a line, in as many columns as its longest label leaves room for.
const WIDTH: u32 = 800;
const PLOT_HEIGHT: u32 = 480;
const LEGEND_ROW: u32 = 22;
const LEGEND_FONT: u32 = 14;

/// The entries of a chart's legend: label, colour, dashed.
struct Legend {
    entries: Vec<(String, RGBColor, bool)>,
}

impl Legend {
    /// A column's width: the longest label at about 0.6 em a character, after its sample line.
    fn column_width(&self) -> u32 {
        let longest = self
            .entries
            .iter()
            .map(|(label, ..)| label.chars().count() as u32)
            .max()
            .unwrap_or(0);
        (longest * LEGEND_FONT * 6 / 10 + 48).min(WIDTH - 24)
    }

    fn columns(&self) -> u32 {
        ((WIDTH - 24) / self.column_width()).max(1)
    }

    fn height(&self) -> u32 {
        match self.entries.len() as u32 {
            0 => 0,
            n => n.div_ceil(self.columns()) * LEGEND_ROW + 12,
        }
    }

    fn draw(
        &self,
        area: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    ) -> Result<(), DrawingAreaErrorKind<<SVGBackend<'static> as DrawingBackend>::ErrorType>> {
        let (width, columns) = (self.column_width() as i32, self.columns() as i32);
        for (k, (label, color, dashed)) in self.entries.iter().enumerate() {
            let (column, row) = (k as i32 % columns, k as i32 / columns);
            let (x, y) = (12 + column * width, 4 + row * LEGEND_ROW as i32);
            let mid = y + LEGEND_ROW as i32 / 2;
            if *dashed {
                area.draw(&PathElement::new([(x, mid), (x + 8, mid)], color))?;
                area.draw(&PathElement::new([(x + 14, mid), (x + 24, mid)], color))?;
            } else {
                area.draw(&PathElement::new(
                    [(x, mid), (x + 24, mid)],
                    color.stroke_width(2),
                ))?;
            }
            area.draw(&Text::new(
                label.as_str(),
                (x + 32, mid - LEGEND_FONT as i32 / 2 - 1),
                ("sans-serif", LEGEND_FONT),
            ))?;
        }
        Ok(())
    }
}

fn tick(v: &f64) -> String {
    let rounded = (v * 1e4).round() / 1e4;
    if rounded.abs() >= 1e6 {
        format!("{rounded:e}")
    } else {
        format!("{}", rounded + 0.0)
    }
}

/// The k-th line's colour (Tableau 10, as matplotlib's default cycle).
fn palette(k: usize) -> RGBColor {
    const COLOURS: [(u8, u8, u8); 10] = [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ];
    let (r, g, b) = COLOURS[k % COLOURS.len()];
    RGBColor(r, g, b)
}

/// Plotters measures text with a font it is given: DejaVu Sans (assets/, its licence beside
/// it), embedded so that the server needs no fonts installed.
fn register_font() -> Result<(), String> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            plotters::style::register_font(
                "sans-serif",
                FontStyle::Normal,
                include_bytes!("../../assets/DejaVuSans.ttf"),
            )
            .map_err(|_| "the embedded font does not load".to_owned())
        })
        .clone()
}

#[cfg(test)]
mod tests {
    use super::*;
    use polab_api::{Aggregation, ChartStyle};
    use serde_json::{Value, json};

    fn group(key: Value, x: &[f64], mean: &[f64]) -> GroupSeries {
        GroupSeries {
            key: key.as_object().cloned().unwrap_or_default(),
            executions: 2,
            x: x.to_vec(),
            mean: mean.to_vec(),
            std: vec![1.0; x.len()],
            min: mean.iter().map(|m| m - 2.0).collect(),
            max: mean.iter().map(|m| m + 3.0).collect(),
            count: vec![2; x.len()],
        }
    }

    fn chart(style: ChartStyle) -> Chart {
        Chart {
            aggregation: Aggregation {
                metric: "test/cost".into(),
                ..Default::default()
            },
            style,
        }
    }

    #[test]
    fn ticks_are_short() {
        assert_eq!(
            [
                tick(&1000.0),
                tick(&0.25),
                tick(&-0.0),
                tick(&(1.0 / 3.0)),
                tick(&2.5e7)
            ],
            ["1000", "0.25", "0", "0.3333", "2.5e7"]
        );
    }

    #[test]
    fn smoothing_is_an_exponential_moving_average() {
        assert_eq!(smooth(&[0.0, 10.0, 10.0], 0.0), [0.0, 10.0, 10.0]);
        let s = smooth(&[0.0, 10.0, 10.0], 0.5);
        assert_eq!(s, [0.0, 5.0, 7.5]);
    }

    #[test]
    fn bands_follow_the_style_and_log_axes_drop_what_they_cannot_show() {
        let groups = [group(
            json!({"agent.cost_limit": 5}),
            &[0.0, 1.0, 2.0],
            &[-1.0, 4.0, 8.0],
        )];
        let std = Figure::new(&chart(ChartStyle::default()), &groups, vec![5.0]);
        assert_eq!(std.lines[0].label, "agent.cost_limit=5");
        assert_eq!(
            (std.lines[0].lo.clone(), std.lines[0].hi.clone()),
            (vec![-2.0, 3.0, 7.0], vec![0.0, 5.0, 9.0])
        );
        let minmax = Figure::new(
            &chart(ChartStyle {
                band: Band::MinMax,
                ..Default::default()
            }),
            &groups,
            vec![],
        );
        assert_eq!(minmax.lines[0].lo, [-3.0, 2.0, 6.0]);
        assert_eq!(minmax.lines[0].hi, [2.0, 7.0, 11.0]);
        let log = Figure::new(
            &chart(ChartStyle {
                log_x: true,
                log_y: true,
                ..Default::default()
            }),
            &groups,
            vec![0.0, 5.0],
        );
        assert_eq!(log.lines[0].x, [1.0, 2.0], "x = 0 and y = -1 left out");
        assert_eq!(log.lines[0].lo, [3.0, 7.0]);
        assert_eq!(log.limits, [5.0]);
        assert!(log.svg().expect("draws").contains("<svg"));
    }

    #[test]
    fn every_format_carries_the_lines_the_limit_and_escaped_labels() {
        let groups = [
            group(
                json!({"agent.cost_limit": 5, "tag": "a_b%"}),
                &[0.0, 1000.0],
                &[1.0, 2.0],
            ),
            group(
                json!({"agent.cost_limit": 10, "tag": "c"}),
                &[0.0, 1000.0],
                &[3.0, 4.0],
            ),
        ];
        let style = ChartStyle {
            smooth: 0.5,
            title: Some("Canon & co".into()),
            ..Default::default()
        };
        let figure = Figure::new(&chart(style), &groups, vec![5.0, 10.0]);
        let svg = figure.svg().expect("draws");
        assert!(
            svg.starts_with("<svg")
                && svg.contains("cost limit 5")
                && svg.contains("Canon &amp; co")
        );
        assert!(svg.contains("agent.cost_limit=10, tag=c") && svg.contains("cost limit 10"));
        let tex = figure.tex();
        assert!(tex.starts_with("\\documentclass{standalone}"));
        assert!(tex.contains("tag=a\\_b\\%") && tex.contains("title={Canon \\& co}"));
        assert!(
            tex.contains("(0,1) (1000,1.5)"),
            "smoothed means inline: {tex}"
        );
        assert_eq!(tex.matches("-- cycle;").count(), 2);
        let csv = figure.csv().expect("writes");
        let rows: Vec<&str> = csv.lines().collect();
        assert_eq!(
            rows[0],
            "group,environment steps,test/cost,std_lo,std_hi,executions"
        );
        assert_eq!(rows.len(), 5);
        assert_eq!(rows[1], "\"agent.cost_limit=5, tag=a_b%\",0,1,0,2,2");
    }
}
