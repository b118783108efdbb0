//! The HTTP layer: the router, its OpenAPI description (generated from the same handlers, so
//! the two cannot drift apart) and request limits; errors, authentication and the extractors
//! beside it; one file of handlers per resource.

use axum::extract::DefaultBodyLimit;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::{Json, Router};
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::trace::TraceLayer;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use polab_api::ErrorBody;

use crate::AppState;

mod artifacts;
mod auth;
mod error;
mod executions;
mod experiments;
mod extract;
mod health;
mod jobs;
mod responses;
mod results;
mod stream;
mod tokens;
mod vocabulary;

pub use error::ApiError;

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
    components(schemas(ErrorBody)),
    modifiers(&BearerToken)
)]
struct ApiDoc;

fn api_router() -> OpenApiRouter<AppState> {
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(health::health))
        .routes(routes!(
            experiments::create_experiment,
            experiments::list_experiments
        ))
        .routes(routes!(
            experiments::get_experiment,
            artifacts::delete_experiment
        ))
        .routes(routes!(experiments::experiment_jobs))
        .routes(routes!(experiments::cancel_experiment))
        .routes(routes!(jobs::claim))
        .routes(routes!(jobs::heartbeat))
        .routes(routes!(jobs::upload))
        .routes(routes!(jobs::finish))
        .routes(routes!(
            artifacts::upload_artifact,
            artifacts::job_artifacts
        ))
        .routes(routes!(artifacts::get_artifact))
        .routes(routes!(artifacts::execution_artifacts))
        .routes(routes!(artifacts::execution_policy))
        .routes(routes!(jobs::start_run))
        .routes(routes!(executions::list_executions))
        .routes(routes!(results::aggregate))
        .routes(routes!(results::chart))
        .routes(routes!(results::summary_table))
        .routes(routes!(results::metrics))
        .routes(routes!(executions::get_execution))
        .routes(routes!(executions::execution_series))
        .routes(routes!(executions::execution_events))
        .routes(routes!(tokens::create_token))
        .routes(routes!(vocabulary::vocabulary))
        .routes(routes!(stream::stream))
}

/// The OpenAPI document of every route.
pub fn openapi() -> utoipa::openapi::OpenApi {
    api_router().split_for_parts().1
}

async fn not_found() -> ApiError {
    ApiError::NotFound("no such route".into())
}

fn panicked(payload: Box<dyn std::any::Any + Send + 'static>) -> Response {
    let message = payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_default();
    ApiError::internal(format!("a handler panicked: {message}")).into_response()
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
                include_str!("../../../../web/index.html"),
            ),
        )
        .route(
            "/app.js",
            page(
                "text/javascript; charset=utf-8",
                include_str!("../../../../web/app.js"),
            ),
        )
        .route(
            "/style.css",
            page(
                "text/css; charset=utf-8",
                include_str!("../../../../web/style.css"),
            ),
        )
        // uPlot, vendored: the page's charts (web/vendor/LICENSE-uPlot).
        .route(
            "/vendor/uPlot.iife.min.js",
            page(
                "text/javascript; charset=utf-8",
                include_str!("../../../../web/vendor/uPlot.iife.min.js"),
            ),
        )
        .route(
            "/vendor/uPlot.min.css",
            page(
                "text/css; charset=utf-8",
                include_str!("../../../../web/vendor/uPlot.min.css"),
            ),
        )
        .route(
            "/api/openapi.json",
            axum::routing::get(move || std::future::ready(Json(doc.clone()))),
        )
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(max_body))
        .layer(CatchPanicLayer::custom(panicked))
        // An internal error logs itself with its source (ApiError); the trace would log it again
        // without one.
        .layer(TraceLayer::new_for_http().on_failure(()))
        .with_state(state)
}
