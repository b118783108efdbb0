//! The query parameters of the read operations as the OpenAPI document states them: names,
//! types and bounds. The server reads its queries as pairs (so that any `param.PATH` or
//! `baseline.PATH` is accepted), and the parsers beside the types they fill enforce what these
//! state: [`ExecutionFilter::from_query`](crate::ExecutionFilter::from_query),
//! [`Aggregation::from_query`](crate::Aggregation::from_query),
//! [`Chart::from_query`](crate::Chart::from_query) and
//! [`TableRequest::from_query`](crate::TableRequest::from_query). No value of these types is
//! ever built: they exist for the document.

use utoipa::IntoParams;

use crate::{ExecutionState, XAxis};

/// The filters, sort and page of the executions list (and of every read over executions).
#[derive(IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ExecutionQuery {
    /// Only this execution.
    #[param(minimum = 0)]
    pub id: Option<i64>,
    /// Only this experiment's.
    #[param(minimum = 0)]
    pub experiment: Option<i64>,
    /// Only this environment id.
    pub env: Option<String>,
    /// Only this encoder kind.
    pub encoder: Option<String>,
    /// Only this state.
    #[param(inline)]
    pub state: Option<ExecutionState>,
    /// Only executions of experiments with this tag.
    pub tag: Option<String>,
    /// Sort key: one of `SORT_KEYS`, or `metric.SPEC` for a figure of the results (executions
    /// without it last); `-` in front for descending; `-id` when absent. A SPEC is `NAME` (the
    /// series' last value), `max(NAME)`, `min(NAME)`, `mean(NAME)` or `mean(NAME,K)` (the mean of
    /// its last K points). Executions also filter by their results: a pair whose text is
    /// `metric.SPEC OP NUMBER`, OP one of `<`, `<=`, `>`, `>=`, `=`, `!=` (such as
    /// `metric.final/test/return>100`).
    #[param(pattern = "^-?(id|started_at|ended_at|env|encoder|seed|state|attempt|metric\\..+)$")]
    pub sort: Option<String>,
    /// Figures of the results (SPECs, as for `sort`) to list beside each execution, in its
    /// `metrics`.
    #[param(inline)]
    pub column: Option<Vec<SpecText>>,
    /// Page size; 100 when absent.
    #[param(minimum = 0, maximum = 1000)]
    pub limit: Option<u64>,
    /// Results to skip.
    #[param(minimum = 0)]
    pub offset: Option<u64>,
}

/// A figure of the results as a query writes it (see `sort`): a string, never empty.
pub struct SpecText;

impl utoipa::PartialSchema for SpecText {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        utoipa::openapi::schema::ObjectBuilder::new()
            .schema_type(utoipa::openapi::schema::Type::String)
            .min_length(Some(1))
            .build()
            .into()
    }
}

impl utoipa::ToSchema for SpecText {}

/// An aggregation's series, x axis, groups and buckets (beside the executions' filters).
#[derive(IntoParams)]
#[into_params(parameter_in = Query)]
pub struct AggregateQuery {
    /// The metric series, such as `test/return`.
    #[param(min_length = 1)]
    pub metric: String,
    /// The x axis; `step` when absent.
    #[param(inline)]
    pub x: Option<XAxis>,
    /// Comma-separated setting paths to group by; empty: one group of all; absent: every
    /// varying setting but the seed.
    pub group_by: Option<String>,
    /// Downsample to at most this many buckets of x (charts: 500 when absent).
    #[param(minimum = 1, maximum = 1000000)]
    pub buckets: Option<u64>,
}

/// A chart's format and style (beside its aggregation's and the executions' filters).
#[derive(IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ChartQuery {
    /// svg (default), tex (a standalone pgfplots figure) or csv.
    #[param(pattern = "^(svg|tex|csv)$")]
    pub format: Option<String>,
    /// The band around each mean: std (default), minmax or none.
    #[param(pattern = "^(std|minmax|none)$")]
    pub band: Option<String>,
    /// Exponential moving average weight in [0, 1); 0 (default) draws the mean as it is.
    #[param(minimum = 0, exclusive_maximum = 1)]
    pub smooth: Option<f64>,
    /// Logarithmic x axis.
    pub log_x: Option<bool>,
    /// Logarithmic y axis.
    pub log_y: Option<bool>,
    /// The caption.
    pub title: Option<String>,
}

/// A summary table's format and groups (beside the executions' filters; a baseline group is
/// named as `baseline.PATH=VALUE` pairs).
#[derive(IntoParams)]
#[into_params(parameter_in = Query)]
pub struct TableQuery {
    /// json (default), tex (a standalone booktabs table) or csv.
    #[param(pattern = "^(json|tex|csv)$")]
    pub format: Option<String>,
    /// Comma-separated setting paths to group by; absent: every varying setting but the seed.
    pub group_by: Option<String>,
}
