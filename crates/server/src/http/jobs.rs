//! The queue as workers see it: claim a job, renew its lease, upload batches, finish.

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use polab_api::{
    Batch, BatchResponse, ClaimRequest, ClaimResponse, Finish, Heartbeat, HeartbeatResponse, Job,
    JobId, Role, RunRequest, RunStarted,
};

use super::auth::Caller;
use super::extract::{Answer, Body, Id};
use super::responses::{Authenticated, ById, Failed, JsonBody, Leased};
use crate::{ApiError, AppState};

/// Leases the next job this worker may run: highest priority first, then oldest; jobs pinned to
/// another image or version are left to their workers.
#[utoipa::path(post, path = "/api/jobs/claim", request_body = ClaimRequest,
    responses((status = 200, body = ClaimResponse), JsonBody, Authenticated, Failed),
    security(("token" = [])))]
pub(super) async fn claim(
    State(state): State<AppState>,
    caller: Caller,
    Body(request): Body<ClaimRequest>,
) -> Answer<ClaimResponse> {
    caller.require(Role::Worker)?;
    let claim = state.store.claim(&request, state.settings.lease).await?;
    Ok(Json(ClaimResponse { claim }))
}

/// Renews a lease; the answer says whether the job was cancelled. 409 when the attempt no
/// longer holds the job.
#[utoipa::path(post, path = "/api/jobs/{id}/heartbeat", params(("id" = i64, Path)),
    request_body = Heartbeat,
    responses((status = 200, body = HeartbeatResponse), ById, JsonBody, Authenticated, Leased,
        Failed),
    security(("token" = [])))]
pub(super) async fn heartbeat(
    State(state): State<AppState>,
    caller: Caller,
    Id(job): Id<JobId>,
    Body(beat): Body<Heartbeat>,
) -> Answer<HeartbeatResponse> {
    caller.may_report(job, beat.attempt)?;
    let lease = state.settings.lease;
    let cancel = state.store.heartbeat(job, beat.attempt, lease).await?;
    Ok(Json(HeartbeatResponse {
        cancel,
        lease_seconds: lease.as_secs_f64(),
    }))
}

/// Stores a batch of metrics and events, once however often it is sent. 409 when the attempt
/// no longer holds the job.
#[utoipa::path(post, path = "/api/jobs/{id}/batches", params(("id" = i64, Path)),
    request_body = Batch,
    responses((status = 200, body = BatchResponse), ById, JsonBody, Authenticated, Leased,
        Failed),
    security(("token" = [])))]
pub(super) async fn upload(
    State(state): State<AppState>,
    caller: Caller,
    Id(job): Id<JobId>,
    Body(batch): Body<Batch>,
) -> Answer<BatchResponse> {
    caller.may_report(job, batch.attempt)?;
    let stored = state.store.ingest(job, &batch).await?;
    Ok(Json(BatchResponse { stored }))
}

/// Ends an attempt: succeeded, failed, released back to the queue (not a run started outside
/// it), or cancelled.
#[utoipa::path(post, path = "/api/jobs/{id}/finish", params(("id" = i64, Path)),
    request_body = Finish,
    responses((status = 200, body = Job), ById, JsonBody, Authenticated, Leased, Failed),
    security(("token" = [])))]
pub(super) async fn finish(
    State(state): State<AppState>,
    caller: Caller,
    Id(job): Id<JobId>,
    Body(finish): Body<Finish>,
) -> Answer<Job> {
    caller.may_report(job, finish.attempt)?;
    Ok(Json(state.store.finish(job, &finish).await?))
}

/// Starts a run outside the queue, for a script that reports its own metrics (polab's Python
/// package): an experiment of one job, leased at once to the caller, with a token for that
/// attempt alone. The run renews its lease, uploads its batches and ends itself as a worker
/// would; a run whose lease runs out fails.
#[utoipa::path(post, path = "/api/runs", request_body = RunRequest,
    responses((status = 201, body = RunStarted), JsonBody, Authenticated, Failed),
    security(("token" = [])))]
pub(super) async fn start_run(
    State(state): State<AppState>,
    caller: Caller,
    Body(request): Body<RunRequest>,
) -> Result<(StatusCode, Json<RunStarted>), ApiError> {
    caller.require(Role::Submitter)?;
    let started = state
        .store
        .start_run(&request, state.settings.lease)
        .await?;
    Ok((StatusCode::CREATED, Json(started)))
}
