//! Results over the filtered executions: aggregates, charts, summary tables, metric names.

use axum::Json;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use polab_api::{
    AggregateQuery, Aggregation, COST_LIMIT_PATH, Chart, ChartQuery, ExecutionFilter,
    ExecutionQuery, Format, GroupSeries, SummaryTable, TableQuery, TableRequest, metrics,
};

use super::auth::Caller;
use super::extract::{Answer, Pairs, read_query, unprocessable};
use super::responses::{Empty, Failed, Queried, Read};
use crate::results::chart::Figure;
use crate::results::table;
use crate::{ApiError, AppState};

/// A metric aggregated over the filtered executions (any filter of `/api/executions`), per
/// group of settings and per x: mean, sample std, min, max and count, computed in the store.
#[utoipa::path(get, path = "/api/aggregate", params(AggregateQuery, ExecutionQuery),
    responses((status = 200, body = Vec<GroupSeries>), Queried, Read, Failed), security((), ("token" = [])))]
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

/// A chart of a metric over the filtered executions, one line per group with its band
/// (downsampled to 500 buckets unless `buckets` says otherwise); charts of a cost show the
/// executions' cost limits as dashed lines.
#[utoipa::path(get, path = "/api/chart", params(ChartQuery, AggregateQuery, ExecutionQuery),
    responses((status = 200, content((String = "image/svg+xml"), (String = "application/x-tex"),
        (String = "text/csv"))), Empty, Queried, Read, Failed),
    security((), ("token" = [])))]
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
        return Err(ApiError::NotFound(format!(
            "no point of `{}` in the filtered executions (yet)",
            chart.aggregation.metric
        )));
    }
    let limits = if metrics::is_cost(&chart.aggregation.metric) {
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
    .map_err(ApiError::internal)?;
    Ok(rendered(format, body))
}

/// Final figures per group of the filtered executions, seeds collapsed (mean ± std): test
/// return and cost, training return and cost, R, Z and wall time, optionally relative to a
/// baseline group.
#[utoipa::path(get, path = "/api/table", params(TableQuery, ExecutionQuery),
    responses((status = 200, content((SummaryTable = "application/json"),
        (String = "application/x-tex"), (String = "text/csv"))), Queried, Read, Failed),
    security((), ("token" = [])))]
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
        Format::Csv => rendered(format, table::csv(&summary).map_err(ApiError::internal)?),
        _ => Json(summary).into_response(),
    })
}

/// The metric names that the filtered executions hold.
#[utoipa::path(get, path = "/api/metrics", params(ExecutionQuery),
    responses((status = 200, body = Vec<String>), Queried, Read, Failed), security((), ("token" = [])))]
pub(super) async fn metrics(
    State(state): State<AppState>,
    caller: Caller,
    query: Pairs,
) -> Answer<Vec<String>> {
    let pairs = read_query(&state, &caller, query)?;
    let filter = ExecutionFilter::from_query(&pairs).map_err(unprocessable)?;
    Ok(Json(state.store.metric_names(&filter).await?))
}
