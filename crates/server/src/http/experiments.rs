//! Experiments: submitted, listed, read with their jobs, cancelled.

use axum::Json;
use axum::extract::State;
use polab_api::{Experiment, ExperimentId, ExperimentSpec, Job, Role};

use super::auth::Caller;
use super::extract::{Answer, Body, Id};
use super::responses::{Authenticated, ById, Failed, JsonBody, Read};
use crate::AppState;

/// Submits an experiment: its grid and seeds expand into queued jobs, each configuration
/// checked first (nothing is stored unless all are valid).
#[utoipa::path(post, path = "/api/experiments", request_body = ExperimentSpec,
    responses((status = 200, body = Experiment), JsonBody, Authenticated, Failed),
    security(("token" = [])))]
pub(super) async fn create_experiment(
    State(state): State<AppState>,
    caller: Caller,
    Body(spec): Body<ExperimentSpec>,
) -> Answer<Experiment> {
    caller.require(Role::Submitter)?;
    let resolve = state.resolve.clone();
    Ok(Json(state.store.create_experiment(&spec, &*resolve).await?))
}

/// Every experiment with its job counts.
#[utoipa::path(get, path = "/api/experiments",
    responses((status = 200, body = Vec<Experiment>), Read, Failed), security((), ("token" = [])))]
pub(super) async fn list_experiments(
    State(state): State<AppState>,
    caller: Caller,
) -> Answer<Vec<Experiment>> {
    caller.may_read(&state)?;
    Ok(Json(state.store.experiments().await?))
}

/// One experiment with its job counts.
#[utoipa::path(get, path = "/api/experiments/{id}", params(("id" = i64, Path)),
    responses((status = 200, body = Experiment), ById, Read, Failed), security((), ("token" = [])))]
pub(super) async fn get_experiment(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<ExperimentId>,
) -> Answer<Experiment> {
    caller.may_read(&state)?;
    Ok(Json(state.store.experiment(id).await?))
}

/// The jobs of an experiment.
#[utoipa::path(get, path = "/api/experiments/{id}/jobs", params(("id" = i64, Path)),
    responses((status = 200, body = Vec<Job>), ById, Read, Failed), security((), ("token" = [])))]
pub(super) async fn experiment_jobs(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<ExperimentId>,
) -> Answer<Vec<Job>> {
    caller.may_read(&state)?;
    Ok(Json(state.store.jobs(id).await?))
}

/// Cancels an experiment: queued jobs at once, running ones at their next heartbeat.
#[utoipa::path(post, path = "/api/experiments/{id}/cancel", params(("id" = i64, Path)),
    responses((status = 200, body = Experiment), ById, Authenticated, Failed),
    security(("token" = [])))]
pub(super) async fn cancel_experiment(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<ExperimentId>,
) -> Answer<Experiment> {
    caller.require(Role::Submitter)?;
    Ok(Json(state.store.cancel_experiment(id).await?))
}
