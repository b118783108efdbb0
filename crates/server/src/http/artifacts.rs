//! Artifacts over HTTP: a worker streams a checkpoint or a policy in (fenced by its attempt,
//! checked against the hash it names), lists its job's to resume from, and anyone who may read
//! downloads them; an experiment's deletion takes its artifacts along.

use axum::Json;
use axum::body::Body as RawBody;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Query, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use polab_api::{
    Artifact, ArtifactId, ArtifactQuery, ArtifactUpload, ExecutionId, ExperimentId, JobId,
    PolicyQuery, Role, SHA256_HEADER,
};

use super::auth::Caller;
use super::extract::{Answer, Id, unprocessable};
use super::responses::{Authenticated, ById, Failed, Leased, Queried, Read, Stored};
use crate::artifacts::ArtifactsError;
use crate::store::{Located, experiment_prefix};
use crate::{ApiError, AppState};

fn unavailable(e: ArtifactsError) -> ApiError {
    match e {
        ArtifactsError::Body(m) => ApiError::BadRequest(m),
        e => ApiError::Unavailable(e.to_string()),
    }
}

/// Stores a checkpoint or a policy of a running attempt, streamed: the body is the artifact's
/// bytes, and it is kept only if their SHA-256 is the one named. The job's older artifacts of
/// the kind past the newest few are pruned. 409 when the attempt no longer holds the job.
#[utoipa::path(post, path = "/api/jobs/{id}/artifacts", params(("id" = i64, Path), ArtifactUpload),
    request_body(content = Vec<u8>, content_type = "application/octet-stream"),
    responses((status = 201, body = Artifact), ById, Queried, Authenticated, Leased, Stored,
        Failed),
    security(("token" = [])))]
pub(super) async fn upload_artifact(
    State(state): State<AppState>,
    caller: Caller,
    Id(job): Id<JobId>,
    query: Result<Query<ArtifactUpload>, QueryRejection>,
    body: RawBody,
) -> Result<(StatusCode, Json<Artifact>), ApiError> {
    let Query(upload) = query?;
    caller.may_report(job, upload.attempt)?;
    let named = &upload.sha256;
    if named.len() != 64 || !named.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(unprocessable("sha256 must be 64 hexadecimal digits"));
    }
    let key = state.store.artifact_key(job, &upload).await?;
    let artifacts = &state.artifacts;
    let stored = artifacts
        .put(&key, body.into_data_stream())
        .await
        .map_err(unavailable)?;
    if !stored.sha256.eq_ignore_ascii_case(named) {
        let _ = artifacts.delete(&key).await;
        return Err(unprocessable(format!(
            "the body's SHA-256 is {}, not {named}: {} bytes arrived, and nothing was stored",
            stored.sha256, stored.size
        )));
    }
    let upload = ArtifactUpload {
        sha256: stored.sha256,
        ..upload
    };
    let keep = state.settings.keep_artifacts;
    match state
        .store
        .record_artifact(job, &upload, &key, stored.size, keep)
        .await
    {
        Ok((artifact, pruned)) => {
            for key in pruned {
                if let Err(e) = artifacts.delete(&key).await {
                    tracing::warn!(%key, error = %e, "could not delete a pruned artifact");
                }
            }
            Ok((StatusCode::CREATED, Json(artifact)))
        }
        Err(e) => {
            // The lease ran out while the body streamed in: the object belongs to nobody.
            let _ = artifacts.delete(&key).await;
            Err(e.into())
        }
    }
}

/// A job's artifacts, newest step first: a worker resumes from the first whole checkpoint.
#[utoipa::path(get, path = "/api/jobs/{id}/artifacts", params(("id" = i64, Path), ArtifactQuery),
    responses((status = 200, body = Vec<Artifact>), ById, Queried, Read, Failed),
    security((), ("token" = [])))]
pub(super) async fn job_artifacts(
    State(state): State<AppState>,
    caller: Caller,
    Id(job): Id<JobId>,
    query: Result<Query<ArtifactQuery>, QueryRejection>,
) -> Answer<Vec<Artifact>> {
    caller.may_read(&state)?;
    let Query(query) = query?;
    Ok(Json(state.store.job_artifacts(job, query.kind).await?))
}

/// The artifacts of an execution's run (its job's, earlier attempts' included), newest first.
#[utoipa::path(get, path = "/api/executions/{id}/artifacts", params(("id" = i64, Path)),
    responses((status = 200, body = Vec<Artifact>), ById, Read, Failed),
    security((), ("token" = [])))]
pub(super) async fn execution_artifacts(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<ExecutionId>,
) -> Answer<Vec<Artifact>> {
    caller.may_read(&state)?;
    Ok(Json(state.store.execution_artifacts(id).await?))
}

/// The artifact's bytes, streamed from the store, with their SHA-256 in a header.
async fn download(state: &AppState, located: Located) -> Result<Response, ApiError> {
    let stream = state
        .artifacts
        .get(&located.key)
        .await
        .map_err(unavailable)?;
    let a = &located.artifact;
    let name = format!("polab-job{}-{}-{}.tar", a.job_id, a.kind.as_str(), a.step);
    Ok((
        [
            (header::CONTENT_TYPE, "application/x-tar".to_owned()),
            (header::CONTENT_LENGTH, a.size.to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{name}\""),
            ),
            (
                header::HeaderName::from_static(SHA256_HEADER),
                a.sha256.clone(),
            ),
        ],
        RawBody::from_stream(stream),
    )
        .into_response())
}

/// Downloads an artifact (a tar).
#[utoipa::path(get, path = "/api/artifacts/{id}", params(("id" = i64, Path)),
    responses((status = 200, description = "The artifact's bytes (a tar)",
        content_type = "application/x-tar", body = Vec<u8>), ById, Read, Stored, Failed),
    security((), ("token" = [])))]
pub(super) async fn get_artifact(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<ArtifactId>,
) -> Result<Response, ApiError> {
    caller.may_read(&state)?;
    let located = state.store.artifact(id).await?;
    download(&state, located).await
}

/// Downloads an execution's policy (a tar of `config.json` and `actor.bpk`, what `polab eval`
/// runs): the latest, the final one once the run has ended, or the one checkpointed at `step`.
#[utoipa::path(get, path = "/api/executions/{id}/policy", params(("id" = i64, Path), PolicyQuery),
    responses((status = 200, description = "The policy (a tar)",
        content_type = "application/x-tar", body = Vec<u8>), ById, Queried, Read, Stored, Failed),
    security((), ("token" = [])))]
pub(super) async fn execution_policy(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<ExecutionId>,
    query: Result<Query<PolicyQuery>, QueryRejection>,
) -> Result<Response, ApiError> {
    caller.may_read(&state)?;
    let Query(query) = query?;
    let located = state.store.policy(id, query.step).await?;
    download(&state, located).await
}

/// Deletes an experiment: its jobs, executions, metrics, events and artifacts. 409 while a job
/// of it runs (cancel it first).
#[utoipa::path(delete, path = "/api/experiments/{id}", params(("id" = i64, Path)),
    responses((status = 204, description = "Deleted"), ById, Authenticated, Leased, Stored,
        Failed),
    security(("token" = [])))]
pub(super) async fn delete_experiment(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<ExperimentId>,
) -> Result<StatusCode, ApiError> {
    caller.require(Role::Admin)?;
    state.store.deletable(id).await?;
    // The objects first: a deletion that fails there leaves the experiment whole, to delete
    // again; the records go last.
    state
        .artifacts
        .delete_prefix(&experiment_prefix(id))
        .await
        .map_err(unavailable)?;
    state.store.delete_experiment(id).await?;
    Ok(StatusCode::NO_CONTENT)
}
