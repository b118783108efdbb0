//! Results over the filtered executions: aggregates, charts, summary tables, metric names.

use axum::Json;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use polab_api::{
    Aggregation, COST_LIMIT_PATH, Chart, ErrorBody, ExecutionFilter, Format, GroupSeries,
    SummaryTable, TableRequest,
};
use serde::Deserialize;
use utoipa::IntoParams;

use super::auth::Caller;
use super::executions::ExecutionQuery;
use super::extract::{Answer, Pairs, read_query, unprocessable};
use crate::results::chart::Figure;
use crate::results::table;
use crate::{ApiError, AppState};

/// The query of an aggregation (documentation only: it is parsed as pairs, with the
/// executions list's filters beside it).
#[derive(Deserialize, IntoParams)]
#[allow(dead_code)]
struct AggregateQuery {
    /// The metric series, such as `test/return`.
    metric: String,
    /// x axis: step, index, wall_time or episode.
    x: Option<String>,
    /// Comma-separated setting paths to group by; absent: every varying setting but the seed.
    group_by: Option<String>,
    /// Downsample to at most this many buckets of x.
    buckets: Option<u64>,
}

/// A metric aggregated over the filtered executions (any filter of `/api/executions`), per
/// group of settings and per x: mean, sample std, min, max and count, computed in the store.
#[utoipa::path(get, path = "/api/aggregate", params(AggregateQuery, ExecutionQuery),
    responses((status = 200, body = Vec<GroupSeries>), (status = 422, body = ErrorBody)))]
pub(super) async fn aggregate(
    State(state): State<AppState>,
    caller: Caller,
    query: Pairs,
) -> Answer<Vec<GroupSeries>> {
    let pairs = read_query(&state, &caller, query)?;
    let (aggregation, filter) = Aggregation::from_query(&pairs).map_err(unprocessable)?;
    Ok(Json(state.store.aggregate(&filter, &aggregation).await?))
}

/// Takes `format` out of the query: one of `allowed`, the first when absent.
fn take_format(pairs: &mut Vec<(String, String)>, allowed: &[Format]) -> Result<Format, ApiError> {
    let Some(k) = pairs.iter().position(|(k, _)| k == "format") else {
        return Ok(allowed[0]);
    };
    let format: Format = pairs.remove(k).1.parse().map_err(unprocessable)?;
    if !allowed.contains(&format) {
        let names: Vec<&str> = allowed.iter().map(|f| f.as_str()).collect();
        return Err(unprocessable(format!(
            "this comes as {}, not {}",
            names.join(", "),
            format.as_str()
        )));
    }
    Ok(format)
}

fn rendered(format: Format, body: String) -> Response {
    ([(header::CONTENT_TYPE, format.media_type())], body).into_response()
}

/// The query of a chart beside its aggregation's and filter's (documentation only).
#[derive(Deserialize, IntoParams)]
#[allow(dead_code)]
struct ChartQuery {
    /// svg (default), tex (a standalone pgfplots figure) or csv.
    format: Option<String>,
    /// The band around each mean: std (default), minmax or none.
    band: Option<String>,
    /// Exponential moving average weight in [0, 1); 0 (default) draws the mean as it is.
    smooth: Option<f64>,
    /// Logarithmic x axis.
    log_x: Option<bool>,
    /// Logarithmic y axis.
    log_y: Option<bool>,
    /// The caption.
    title: Option<String>,
}

/// A chart of a metric over the filtered executions, one line per group with its band
/// (downsampled to 500 buckets unless `buckets` says otherwise); charts of a cost show the
/// executions' cost limits as dashed lines.
#[utoipa::path(get, path = "/api/chart", params(ChartQuery, AggregateQuery, ExecutionQuery),
    responses((status = 200, content_type = "image/svg+xml", body = String),
        (status = 404, body = ErrorBody), (status = 422, body = ErrorBody)))]
pub(super) async fn chart(
    State(state): State<AppState>,
    caller: Caller,
    query: Pairs,
) -> Result<Response, ApiError> {
    let mut pairs = read_query(&state, &caller, query)?;
    let format = take_format(&mut pairs, &[Format::Svg, Format::Tex, Format::Csv])?;
    let (chart, filter) = Chart::from_query(&pairs).map_err(unprocessable)?;
    let groups = state.store.aggregate(&filter, &chart.aggregation).await?;
    if groups.is_empty() {
        return Err(ApiError::new(
            StatusCode::NOT_FOUND,
            format!(
                "no point of `{}` in the filtered executions (yet)",
                chart.aggregation.metric
            ),
        ));
    }
    let limits = if chart.aggregation.metric.rsplit('/').next() == Some("cost") {
        let values = state.store.setting_values(&filter, COST_LIMIT_PATH).await?;
        values
            .iter()
            .filter_map(serde_json::Value::as_f64)
            .collect()
    } else {
        Vec::new()
    };
    let figure = Figure::new(&chart, &groups, limits);
    let body = match format {
        Format::Tex => Ok(figure.tex()),
        Format::Csv => figure.csv(),
        _ => figure.svg(),
    }
    .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e))?;
    Ok(rendered(format, body))
}

/// The query of a summary table beside its filter's (documentation only).
#[derive(Deserialize, IntoParams)]
#[allow(dead_code)]
struct TableQuery {
    /// json (default), tex (a standalone booktabs table) or csv.
    format: Option<String>,
    /// Comma-separated setting paths to group by; absent: every varying setting but the seed.
    group_by: Option<String>,
    /// `baseline.PATH=VALUE`: the group the others are measured against, in percent.
    #[param(rename = "baseline.PATH")]
    baseline: Option<String>,
}

/// Final figures per group of the filtered executions, seeds collapsed (mean ± std): test
/// return and cost, training return and cost, R, Z and wall time, optionally relative to a
/// baseline group.
#[utoipa::path(get, path = "/api/table", params(TableQuery, ExecutionQuery),
    responses((status = 200, body = SummaryTable), (status = 422, body = ErrorBody)))]
pub(super) async fn summary_table(
    State(state): State<AppState>,
    caller: Caller,
    query: Pairs,
) -> Result<Response, ApiError> {
    let mut pairs = read_query(&state, &caller, query)?;
    let format = take_format(&mut pairs, &[Format::Json, Format::Tex, Format::Csv])?;
    let (request, filter) = TableRequest::from_query(&pairs).map_err(unprocessable)?;
    let group_by = match &request.group_by {
        Some(paths) => paths.clone(),
        None => state.store.varying_settings(&filter).await?,
    };
    let groups = state
        .store
        .summaries(&filter, &group_by, &table::LAST, &table::MEAN)
        .await?;
    let summary = table::summary_table(&request, group_by, groups).map_err(unprocessable)?;
    Ok(match format {
        Format::Tex => rendered(format, table::tex(&summary)),
        Format::Csv => rendered(
            format,
            table::csv(&summary)
                .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e))?,
        ),
        _ => Json(summary).into_response(),
    })
}

/// The metric names that the filtered executions hold.
#[utoipa::path(get, path = "/api/metrics", params(ExecutionQuery),
    responses((status = 200, body = Vec<String>), (status = 422, body = ErrorBody)))]
pub(super) async fn metrics(
    State(state): State<AppState>,
    caller: Caller,
    query: Pairs,
) -> Answer<Vec<String>> {
    let pairs = read_query(&state, &caller, query)?;
    let filter = ExecutionFilter::from_query(&pairs).map_err(unprocessable)?;
    Ok(Json(state.store.metric_names(&filter).await?))
}
