//! The REST routes, their OpenAPI description (generated from the same handlers, so the two
//! cannot drift apart), authentication and request limits.

use axum::extract::{DefaultBodyLimit, FromRequest, FromRequestParts, Query, State};
use axum::http::request::Parts;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::{Json, Router};
use polab_api::{
    Aggregation, Batch, BatchResponse, COST_LIMIT_PATH, Chart, ClaimRequest, ClaimResponse,
    ErrorBody, Execution, ExecutionDetail, ExecutionFilter, Experiment, ExperimentSpec, Finish,
    Format, GroupSeries, Health, Heartbeat, HeartbeatResponse, Job, NewToken, Page, Role, RunEvent,
    Series, SummaryTable, TableRequest, TokenRequest,
};
use serde::Deserialize;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::trace::TraceLayer;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{IntoParams, Modify, OpenApi};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::chart::Figure;
use crate::{ApiError, AppState, hash_token, table};

/// A JSON body whose rejections are JSON errors.
#[derive(FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
struct Body<T>(T);

/// A path parameter whose rejections are JSON errors.
#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(ApiError))]
struct Id<T>(T);

/// The role of the request's token, if it has one.
struct Caller(Option<Role>);

impl FromRequestParts<AppState> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        let Some(value) = parts.headers.get(header::AUTHORIZATION) else {
            return Ok(Self(None));
        };
        let token = value
            .to_str()
            .ok()
            .and_then(|v| v.strip_prefix("Bearer "))
            .ok_or_else(|| {
                ApiError::new(
                    StatusCode::UNAUTHORIZED,
                    "the Authorization header must read `Bearer TOKEN`",
                )
            })?;
        match state.store.token_role(&hash_token(token.trim())).await? {
            Some(role) => Ok(Self(Some(role))),
            None => Err(ApiError::new(StatusCode::UNAUTHORIZED, "unknown API token")),
        }
    }
}

impl Caller {
    fn require(&self, needed: Role) -> Result<(), ApiError> {
        match self.0 {
            Some(role) if role.allows(needed) => Ok(()),
            Some(role) => Err(ApiError::new(
                StatusCode::FORBIDDEN,
                format!(
                    "a {} token may not do this: it needs a {} token",
                    role.as_str(),
                    needed.as_str()
                ),
            )),
            None => Err(ApiError::new(
                StatusCode::UNAUTHORIZED,
                format!(
                    "this request needs an API token of role {}",
                    needed.as_str()
                ),
            )),
        }
    }

    fn may_read(&self, state: &AppState) -> Result<(), ApiError> {
        if state.settings.protect_reads && self.0.is_none() {
            return Err(ApiError::new(
                StatusCode::UNAUTHORIZED,
                "this server's reads need an API token",
            ));
        }
        Ok(())
    }
}

type Answer<T> = Result<Json<T>, ApiError>;

/// The server's version and store.
#[utoipa::path(get, path = "/api/health", responses((status = 200, body = Health)))]
async fn health(State(state): State<AppState>) -> Json<Health> {
    Json(Health {
        status: "ok".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        database: state.store.dialect().name().into(),
    })
}

/// Submits an experiment: its grid and seeds expand into queued jobs, each configuration
/// checked first (nothing is stored unless all are valid).
#[utoipa::path(post, path = "/api/experiments", request_body = ExperimentSpec,
    responses((status = 200, body = Experiment), (status = 422, body = ErrorBody)),
    security(("token" = [])))]
async fn create_experiment(
    State(state): State<AppState>,
    caller: Caller,
    Body(spec): Body<ExperimentSpec>,
) -> Answer<Experiment> {
    caller.require(Role::Submitter)?;
    let resolve = state.resolve.clone();
    Ok(Json(state.store.create_experiment(&spec, &*resolve).await?))
}

/// Every experiment with its job counts.
#[utoipa::path(get, path = "/api/experiments", responses((status = 200, body = Vec<Experiment>)))]
async fn list_experiments(
    State(state): State<AppState>,
    caller: Caller,
) -> Answer<Vec<Experiment>> {
    caller.may_read(&state)?;
    Ok(Json(state.store.experiments().await?))
}

/// One experiment with its job counts.
#[utoipa::path(get, path = "/api/experiments/{id}", params(("id" = i64, Path)),
    responses((status = 200, body = Experiment), (status = 404, body = ErrorBody)))]
async fn get_experiment(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<i64>,
) -> Answer<Experiment> {
    caller.may_read(&state)?;
    Ok(Json(state.store.experiment(id).await?))
}

/// The jobs of an experiment.
#[utoipa::path(get, path = "/api/experiments/{id}/jobs", params(("id" = i64, Path)),
    responses((status = 200, body = Vec<Job>), (status = 404, body = ErrorBody)))]
async fn experiment_jobs(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<i64>,
) -> Answer<Vec<Job>> {
    caller.may_read(&state)?;
    Ok(Json(state.store.jobs(id).await?))
}

/// Cancels an experiment: queued jobs at once, running ones at their next heartbeat.
#[utoipa::path(post, path = "/api/experiments/{id}/cancel", params(("id" = i64, Path)),
    responses((status = 200, body = Experiment), (status = 404, body = ErrorBody)),
    security(("token" = [])))]
async fn cancel_experiment(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<i64>,
) -> Answer<Experiment> {
    caller.require(Role::Submitter)?;
    Ok(Json(state.store.cancel_experiment(id).await?))
}

/// Leases the next job this worker may run: highest priority first, then oldest; jobs pinned to
/// another image or version are left to their workers.
#[utoipa::path(post, path = "/api/jobs/claim", request_body = ClaimRequest,
    responses((status = 200, body = ClaimResponse)), security(("token" = [])))]
async fn claim(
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
    responses((status = 200, body = HeartbeatResponse), (status = 409, body = ErrorBody)),
    security(("token" = [])))]
async fn heartbeat(
    State(state): State<AppState>,
    caller: Caller,
    Id(job): Id<i64>,
    Body(beat): Body<Heartbeat>,
) -> Answer<HeartbeatResponse> {
    caller.require(Role::Worker)?;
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
    responses((status = 200, body = BatchResponse), (status = 409, body = ErrorBody),
        (status = 422, body = ErrorBody)),
    security(("token" = [])))]
async fn upload(
    State(state): State<AppState>,
    caller: Caller,
    Id(job): Id<i64>,
    Body(batch): Body<Batch>,
) -> Answer<BatchResponse> {
    caller.require(Role::Worker)?;
    let stored = state.store.ingest(job, &batch).await?;
    Ok(Json(BatchResponse { stored }))
}

/// Ends an attempt: succeeded, failed, released back to the queue, or cancelled.
#[utoipa::path(post, path = "/api/jobs/{id}/finish", params(("id" = i64, Path)),
    request_body = Finish,
    responses((status = 200, body = Job), (status = 409, body = ErrorBody)),
    security(("token" = [])))]
async fn finish(
    State(state): State<AppState>,
    caller: Caller,
    Id(job): Id<i64>,
    Body(finish): Body<Finish>,
) -> Answer<Job> {
    caller.require(Role::Worker)?;
    Ok(Json(state.store.finish(job, &finish).await?))
}

/// The query of the executions list (documentation only: it is parsed as pairs, so that any
/// `param.PATH` is accepted).
#[derive(Deserialize, IntoParams)]
#[allow(dead_code)]
struct ExecutionQuery {
    /// Only this execution.
    id: Option<i64>,
    /// Only this experiment's.
    experiment: Option<i64>,
    /// Only this environment id.
    env: Option<String>,
    /// Only this encoder kind.
    encoder: Option<String>,
    /// Only this state.
    state: Option<String>,
    /// Only executions of experiments with this tag.
    tag: Option<String>,
    /// Sort key, `-` in front for descending: id, started_at, ended_at, env, encoder, seed,
    /// state, attempt.
    sort: Option<String>,
    /// Page size, at most 1000.
    limit: Option<u64>,
    /// Results to skip.
    offset: Option<u64>,
}

/// Executions, filtered (any hyperparameter as `param.PATH=VALUE`), sorted and paged.
#[utoipa::path(get, path = "/api/executions", params(ExecutionQuery),
    responses((status = 200, body = Page<Execution>), (status = 422, body = ErrorBody)))]
async fn list_executions(
    State(state): State<AppState>,
    caller: Caller,
    query: Pairs,
) -> Answer<Page<Execution>> {
    let pairs = read_query(&state, &caller, query)?;
    let filter = ExecutionFilter::from_query(&pairs).map_err(unprocessable)?;
    Ok(Json(state.store.executions(&filter).await?))
}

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
async fn aggregate(
    State(state): State<AppState>,
    caller: Caller,
    query: Pairs,
) -> Answer<Vec<GroupSeries>> {
    let pairs = read_query(&state, &caller, query)?;
    let (aggregation, filter) = Aggregation::from_query(&pairs).map_err(unprocessable)?;
    Ok(Json(state.store.aggregate(&filter, &aggregation).await?))
}

type Pairs = Result<Query<Vec<(String, String)>>, axum::extract::rejection::QueryRejection>;

/// A read's query pairs, once the caller may read.
fn read_query(
    state: &AppState,
    caller: &Caller,
    query: Pairs,
) -> Result<Vec<(String, String)>, ApiError> {
    caller.may_read(state)?;
    Ok(query?.0)
}

fn unprocessable(message: impl Into<String>) -> ApiError {
    ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, message)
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
async fn chart(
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
async fn summary_table(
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
async fn metrics(
    State(state): State<AppState>,
    caller: Caller,
    query: Pairs,
) -> Answer<Vec<String>> {
    let pairs = read_query(&state, &caller, query)?;
    let filter = ExecutionFilter::from_query(&pairs).map_err(unprocessable)?;
    Ok(Json(state.store.metric_names(&filter).await?))
}

/// One execution with its resolved configuration and its series.
#[utoipa::path(get, path = "/api/executions/{id}", params(("id" = i64, Path)),
    responses((status = 200, body = ExecutionDetail), (status = 404, body = ErrorBody)))]
async fn get_execution(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<i64>,
) -> Answer<ExecutionDetail> {
    caller.may_read(&state)?;
    Ok(Json(state.store.execution(id).await?))
}

#[derive(Deserialize, IntoParams)]
struct SeriesQuery {
    /// The series, such as `test/return`.
    name: String,
}

/// One metric series of an execution, in full.
#[utoipa::path(get, path = "/api/executions/{id}/series", params(("id" = i64, Path), SeriesQuery),
    responses((status = 200, body = Series), (status = 404, body = ErrorBody)))]
async fn execution_series(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<i64>,
    query: Result<Query<SeriesQuery>, axum::extract::rejection::QueryRejection>,
) -> Answer<Series> {
    caller.may_read(&state)?;
    let Query(query) = query?;
    Ok(Json(state.store.series(id, &query.name).await?))
}

/// The run events of an execution: start, checkpoints, end.
#[utoipa::path(get, path = "/api/executions/{id}/events", params(("id" = i64, Path)),
    responses((status = 200, body = Vec<RunEvent>), (status = 404, body = ErrorBody)))]
async fn execution_events(
    State(state): State<AppState>,
    caller: Caller,
    Id(id): Id<i64>,
) -> Answer<Vec<RunEvent>> {
    caller.may_read(&state)?;
    Ok(Json(state.store.events(id).await?))
}

/// Creates an API token (admin only). Its secret is in this answer and nowhere else.
#[utoipa::path(post, path = "/api/tokens", request_body = TokenRequest,
    responses((status = 200, body = NewToken), (status = 403, body = ErrorBody)),
    security(("token" = [])))]
async fn create_token(
    State(state): State<AppState>,
    caller: Caller,
    Body(request): Body<TokenRequest>,
) -> Answer<NewToken> {
    caller.require(Role::Admin)?;
    Ok(Json(
        crate::create_token(&state.store, request.role, &request.name).await?,
    ))
}

struct BearerToken;

impl Modify for BearerToken {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        if let Some(components) = openapi.components.as_mut() {
            components.add_security_scheme(
                "token",
                SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
            );
        }
    }
}

#[derive(OpenApi)]
#[openapi(
    info(title = "polab", description = "The experiment platform of polab: experiments, the job queue, workers' leases and metrics."),
    modifiers(&BearerToken)
)]
struct ApiDoc;

fn api_router() -> OpenApiRouter<AppState> {
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(health))
        .routes(routes!(create_experiment, list_experiments))
        .routes(routes!(get_experiment))
        .routes(routes!(experiment_jobs))
        .routes(routes!(cancel_experiment))
        .routes(routes!(claim))
        .routes(routes!(heartbeat))
        .routes(routes!(upload))
        .routes(routes!(finish))
        .routes(routes!(list_executions))
        .routes(routes!(aggregate))
        .routes(routes!(chart))
        .routes(routes!(summary_table))
        .routes(routes!(metrics))
        .routes(routes!(get_execution))
        .routes(routes!(execution_series))
        .routes(routes!(execution_events))
        .routes(routes!(create_token))
}

/// The OpenAPI document of every route.
pub fn openapi() -> utoipa::openapi::OpenApi {
    api_router().split_for_parts().1
}

async fn not_found() -> ApiError {
    ApiError::new(StatusCode::NOT_FOUND, "no such route")
}

fn panicked(_: Box<dyn std::any::Any + Send + 'static>) -> Response {
    ApiError::new(
        StatusCode::INTERNAL_SERVER_ERROR,
        "the server failed on this request",
    )
    .into_response()
}

/// The web pages (web/), embedded: plain files with no build step.
fn page(media_type: &'static str, body: &'static str) -> axum::routing::MethodRouter<AppState> {
    axum::routing::get(move || std::future::ready(([(header::CONTENT_TYPE, media_type)], body)))
}

/// The application: the web pages, the API, its OpenAPI document at `/api/openapi.json`, and
/// JSON errors for everything else.
pub fn router(state: AppState) -> Router {
    let max_body = state.settings.max_body_bytes;
    let (router, doc) = api_router().split_for_parts();
    router
        .route(
            "/",
            page(
                "text/html; charset=utf-8",
                include_str!("../../../web/index.html"),
            ),
        )
        .route(
            "/app.js",
            page(
                "text/javascript; charset=utf-8",
                include_str!("../../../web/app.js"),
            ),
        )
        .route(
            "/style.css",
            page(
                "text/css; charset=utf-8",
                include_str!("../../../web/style.css"),
            ),
        )
        .route(
            "/api/openapi.json",
            axum::routing::get(move || std::future::ready(Json(doc.clone()))),
        )
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(max_body))
        .layer(CatchPanicLayer::custom(panicked))
        .layer(TraceLayer::new_for_http())
        .with_state(state)
}
