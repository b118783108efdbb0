//! Executions: the filtered list, one execution, its series and its events.

use axum::Json;
use axum::extract::{Query, State};
use polab_api::{
    Execution, ExecutionDetail, ExecutionFilter, ExecutionId, ExecutionQuery, Page, RunEvent,
    Series,
};
use serde::Deserialize;
use utoipa::IntoParams;

use super::auth::Caller;
use super::extract::{Answer, Id, Pairs, read_query, unprocessable};
use super::responses::{ById, Failed, Queried, Read};
use crate::AppState;

/// Executions, filtered (any hyperparameter as `param.PATH=VALUE`), sorted and paged.
#[utoipa::path(get, path = "/api/executions", params(ExecutionQuery),
    responses((status = 200, body = Page<Execution>), Queried, Read, Failed),
    security((), ("token" = [])))]
pub(super) async fn list_executions(
    State(state): State<AppState>,
    caller: Caller,
    query: Pairs,
) -> Answer<Page<Execution>> {
    let pairs = read_query(&state, &caller, query)?;
    let filter = ExecutionFilter::from_query(&pairs).map_err(unprocessable)?;
    Ok(Json(state.store.executions(&filter).await?))
}

/// One execution with its resolved configuration and its series.
#[utoipa::path(get, path = "/api/executions/{id}", params(("id" = i64, Path)),
    responses((status = 200, body = ExecutionDetail), ById, Read, Failed), security((), ("token" = [])))]
pub(super) async fn get_execution(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<ExecutionId>,
) -> Answer<ExecutionDetail> {
    caller.may_read(&state)?;
    Ok(Json(state.store.execution(id).await?))
}

#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(super) struct SeriesQuery {
    /// The series, such as `test/return`.
    name: String,
}

/// One metric series of an execution, in full.
#[utoipa::path(get, path = "/api/executions/{id}/series", params(("id" = i64, Path), SeriesQuery),
    responses((status = 200, body = Series), ById, Queried, Read, Failed), security((), ("token" = [])))]
pub(super) async fn execution_series(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<ExecutionId>,
    query: Result<Query<SeriesQuery>, axum::extract::rejection::QueryRejection>,
) -> Answer<Series> {
    caller.may_read(&state)?;
    let Query(query) = query?;
    Ok(Json(state.store.series(id, &query.name).await?))
}

/// The run events of an execution: start, checkpoints, end.
#[utoipa::path(get, path = "/api/executions/{id}/events", params(("id" = i64, Path)),
    responses((status = 200, body = Vec<RunEvent>), ById, Read, Failed), security((), ("token" = [])))]
pub(super) async fn execution_events(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<ExecutionId>,
) -> Answer<Vec<RunEvent>> {
    caller.may_read(&state)?;
    Ok(Json(state.store.events(id).await?))
}
