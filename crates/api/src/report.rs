//! What the results service draws and tabulates: a chart's style and format, and the summary
//! table of groups of executions.

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use utoipa::ToSchema;

use crate::{Aggregation, ExecutionFilter};

/// The band drawn around each group's mean.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Band {
    /// Mean ± one sample standard deviation over the group's executions.
    #[default]
    Std,
    /// From the smallest to the largest value of any execution.
    MinMax,
    /// No band.
    None,
}

text_enum!(Band { Std => "std", MinMax => "minmax", None => "none" });

/// What a chart or table is rendered as.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// JSON (tables only).
    Json,
    /// SVG (charts only).
    Svg,
    /// LaTeX: a standalone pgfplots figure, or a booktabs table.
    Tex,
    /// CSV of the same data.
    Csv,
}

text_enum!(Format { Json => "json", Svg => "svg", Tex => "tex", Csv => "csv" });

impl Format {
    /// The media type of an answer in this format.
    pub fn media_type(self) -> &'static str {
        match self {
            Self::Json => "application/json",
            Self::Svg => "image/svg+xml",
            Self::Tex => "application/x-tex; charset=utf-8",
            Self::Csv => "text/csv; charset=utf-8",
        }
    }
}

/// How a chart draws its groups.
#[derive(Debug, Clone, PartialEq)]
pub struct ChartStyle {
    /// The band around each group's mean.
    pub band: Band,
    /// Weight of the exponential moving average drawn instead of the raw mean, in [0, 1);
    /// 0 draws the mean as it is.
    pub smooth: f64,
    /// A logarithmic x axis (points at x <= 0 are left out).
    pub log_x: bool,
    /// A logarithmic y axis (points at y <= 0 are left out).
    pub log_y: bool,
    /// The caption; none when absent.
    pub title: Option<String>,
}

impl Default for ChartStyle {
    fn default() -> Self {
        Self {
            band: Band::Std,
            smooth: 0.0,
            log_x: false,
            log_y: false,
            title: None,
        }
    }
}

/// A chart: the aggregation it draws and how.
#[derive(Debug, Clone, PartialEq)]
pub struct Chart {
    /// The series, grouping and downsampling.
    pub aggregation: Aggregation,
    /// How it is drawn.
    pub style: ChartStyle,
}

/// Buckets of a chart that does not say: about one per horizontal pixel of the SVG.
pub const CHART_BUCKETS: u64 = 500;

fn flag(k: &str, v: &str) -> Result<bool, String> {
    match v {
        "true" | "1" | "on" => Ok(true),
        "false" | "0" | "off" | "" => Ok(false),
        _ => Err(format!("query parameter `{k}` must be true or false")),
    }
}

impl Chart {
    /// The chart as query pairs (beside the filter's).
    pub fn to_query(&self) -> Vec<(String, String)> {
        let mut q = self.aggregation.to_query();
        q.push(("band".into(), self.style.band.as_str().into()));
        if self.style.smooth > 0.0 {
            q.push(("smooth".into(), self.style.smooth.to_string()));
        }
        if self.style.log_x {
            q.push(("log_x".into(), "true".into()));
        }
        if self.style.log_y {
            q.push(("log_y".into(), "true".into()));
        }
        if let Some(title) = &self.style.title {
            q.push(("title".into(), title.clone()));
        }
        q
    }

    /// Splits query pairs into a chart and the filter of its executions; downsampled to
    /// [`CHART_BUCKETS`] unless `buckets` says otherwise.
    pub fn from_query(pairs: &[(String, String)]) -> Result<(Self, ExecutionFilter), String> {
        let mut style = ChartStyle::default();
        let mut rest = Vec::new();
        for (k, v) in pairs {
            match k.as_str() {
                "band" => style.band = v.parse()?,
                "smooth" => {
                    style.smooth = v
                        .parse::<f64>()
                        .ok()
                        .filter(|w| (0.0..1.0).contains(w))
                        .ok_or("query parameter `smooth` must be a number in [0, 1)")?;
                }
                "log_x" => style.log_x = flag(k, v)?,
                "log_y" => style.log_y = flag(k, v)?,
                "title" => style.title = Some(v.clone()).filter(|t| !t.is_empty()),
                _ => rest.push((k.clone(), v.clone())),
            }
        }
        let (mut aggregation, filter) = Aggregation::from_query(&rest)?;
        aggregation.buckets.get_or_insert(CHART_BUCKETS);
        Ok((Self { aggregation, style }, filter))
    }
}

/// A summary table: which groups, and which group the others are measured against.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TableRequest {
    /// Dotted setting paths to group by; `None`: every varying setting but the seed.
    pub group_by: Option<Vec<String>>,
    /// The baseline group's values of some group-by paths (`baseline.PATH=VALUE`); empty: no
    /// relative figures.
    pub baseline: Vec<(String, Value)>,
}

/// Parses a query value as JSON, or else takes it as a string (`gru` for `"gru"`).
pub(crate) fn query_value(v: &str) -> Value {
    serde_json::from_str(v).unwrap_or(Value::String(v.to_owned()))
}

impl TableRequest {
    /// The request as query pairs (beside the filter's).
    pub fn to_query(&self) -> Vec<(String, String)> {
        let mut q = Vec::new();
        if let Some(paths) = &self.group_by {
            q.push(("group_by".to_owned(), paths.join(",")));
        }
        for (path, value) in &self.baseline {
            q.push((format!("baseline.{path}"), value.to_string()));
        }
        q
    }

    /// Splits query pairs into a table request and the filter of its executions.
    pub fn from_query(pairs: &[(String, String)]) -> Result<(Self, ExecutionFilter), String> {
        let mut request = Self::default();
        let mut rest = Vec::new();
        for (k, v) in pairs {
            if k == "group_by" {
                request.group_by = Some(crate::split_paths(v));
            } else if let Some(path) = k.strip_prefix("baseline.").filter(|p| !p.is_empty()) {
                request.baseline.push((path.to_owned(), query_value(v)));
            } else {
                rest.push((k.clone(), v.clone()));
            }
        }
        Ok((request, ExecutionFilter::from_query(&rest)?))
    }
}

/// How a group of executions is named in legends and tables: its settings as `path=value`,
/// the variant by its name alone, an unset value (the unconstrained cost limit) as `none`, and
/// "all" for a single group of everything.
pub fn group_label(key: &Map<String, Value>) -> String {
    if key.is_empty() {
        return "all".to_owned();
    }
    key.iter()
        .map(|(path, value)| match value {
            Value::String(s) if path == crate::VARIANT_PATH => s.clone(),
            Value::String(s) => format!("{path}={s}"),
            Value::Null => format!("{path}=none"),
            other => format!("{path}={other}"),
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// A mean and its spread (a std, a standard error) with one precision, as a reader compares
/// them: the spread rounded to two significant digits and the mean to the same decimal place
/// (`86.0` and `7.1`, `0.050` and `0.071`, `1234` and `56`). Without a spread (0, or not a
/// number) the mean keeps four significant digits.
pub fn mean_and_spread(mean: f64, spread: f64) -> (String, String) {
    let places = |magnitude: i32| (-magnitude).max(0) as usize;
    if !(spread.is_finite() && spread > 0.0 && mean.is_finite()) {
        let magnitude = if mean == 0.0 || !mean.is_finite() {
            0
        } else {
            mean.abs().log10().floor() as i32
        };
        let decimals = places(magnitude - 3);
        return (format!("{mean:.decimals$}"), format!("{:.decimals$}", 0.0));
    }
    // The place of the spread's second significant digit, and both rounded to it.
    let place = spread.log10().floor() as i32 - 1;
    let unit = 10f64.powi(place);
    let round = |v: f64| (v / unit).round() * unit;
    let decimals = places(place);
    (
        format!("{:.decimals$}", round(mean)),
        format!("{:.decimals$}", round(spread)),
    )
}

/// A column of a summary table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Column {
    /// What it summarises, such as `test/return`.
    pub key: String,
    /// Its heading.
    pub label: String,
}

/// A group's figure in one column, over its executions.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Cell {
    /// Mean over the executions that have the figure; none if none has.
    pub mean: Option<f64>,
    /// Sample standard deviation (n - 1); 0 where n = 1.
    pub std: Option<f64>,
    /// Executions that have the figure.
    pub n: u64,
    /// The mean relative to the baseline group's, in percent: `100 (mean - base) / |base|`.
    pub relative: Option<f64>,
}

/// One group of a summary table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Row {
    /// The group's values of the group-by paths.
    #[schema(value_type = Object)]
    pub key: Map<String, Value>,
    /// Executions in the group.
    pub executions: u64,
    /// Whether this is the baseline group.
    pub baseline: bool,
    /// One cell per column.
    pub cells: Vec<Cell>,
}

/// Final figures per group of executions, seeds collapsed: mean ± std over the seeds, as the
/// thesis's tables 7.1 and 7.2.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SummaryTable {
    /// The paths the rows are grouped by.
    pub group_by: Vec<String>,
    /// The columns.
    pub columns: Vec<Column>,
    /// The groups, ordered by key.
    pub rows: Vec<Row>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_group_is_named_by_its_settings_its_variant_alone_and_none_for_unset() {
        let key: Map<String, Value> = serde_json::from_value(serde_json::json!({
            "agent.cost_limit": null, "env": "POCanon16-v0", "seq": 4, "variant": "SA(4)",
        }))
        .expect("a key");
        assert_eq!(
            group_label(&key),
            "agent.cost_limit=none, env=POCanon16-v0, seq=4, SA(4)"
        );
        assert_eq!(group_label(&Map::new()), "all");
    }

    #[test]
    fn a_mean_and_its_spread_share_one_precision() {
        let pair = |m: f64, s: f64| {
            let (m, s) = mean_and_spread(m, s);
            format!("{m} ± {s}")
        };
        assert_eq!(pair(86.0, 7.071), "86.0 ± 7.1");
        assert_eq!(pair(0.05, 0.07071), "0.050 ± 0.071");
        assert_eq!(pair(6.01, 0.7823), "6.01 ± 0.78");
        assert_eq!(pair(1234.4, 56.2), "1234 ± 56");
        assert_eq!(pair(-12345.0, 1234.0), "-12300 ± 1200");
        assert_eq!(pair(1.23456, 0.0), "1.235 ± 0.000");
        assert_eq!(pair(250.0, f64::NAN), "250.0 ± 0.0");
        assert_eq!(pair(0.0, 0.0), "0.000 ± 0.000");
    }

    #[test]
    fn charts_and_tables_round_trip_through_the_query() {
        let chart = Chart {
            aggregation: Aggregation {
                metric: "test/cost".into(),
                group_by: Some(vec!["agent.cost_limit".into()]),
                buckets: Some(100),
                ..Default::default()
            },
            style: ChartStyle {
                band: Band::MinMax,
                smooth: 0.6,
                log_y: true,
                title: Some("Canon".into()),
                ..Default::default()
            },
        };
        let mut q = chart.to_query();
        q.push(("env".into(), "POCanon16-v0".into()));
        let (back, filter) = Chart::from_query(&q).expect("parses");
        assert_eq!(back, chart);
        assert_eq!(filter.env.as_deref(), Some("POCanon16-v0"));
        let bare = [("metric".to_owned(), "alpha".to_owned())];
        let (bare, _) = Chart::from_query(&bare).expect("parses");
        assert_eq!(bare.aggregation.buckets, Some(CHART_BUCKETS));
        for bad in [
            ("smooth", "1"),
            ("smooth", "-0.1"),
            ("band", "wide"),
            ("log_y", "maybe"),
        ] {
            let q = [
                ("metric".to_owned(), "alpha".to_owned()),
                (bad.0.to_owned(), bad.1.to_owned()),
            ];
            assert!(Chart::from_query(&q).is_err(), "{bad:?} refused");
        }

        let table = TableRequest {
            group_by: Some(vec!["agent.encoder.kind".into()]),
            baseline: vec![("agent.encoder.kind".into(), Value::from("mlp"))],
        };
        let (back, _) = TableRequest::from_query(&table.to_query()).expect("parses");
        assert_eq!(back, table);
        let bare = [("baseline.agent.encoder.kind".to_owned(), "mlp".to_owned())];
        assert_eq!(
            TableRequest::from_query(&bare).expect("parses").0.baseline,
            table.baseline
        );
    }
}
