//! The HTTP layer: the router, its OpenAPI description (generated from the same handlers, so
//! the two cannot drift apart) and request limits; errors, authentication and the extractors
//! beside it; one file of handlers per resource.

use axum::extract::DefaultBodyLimit;
use axum::http::{StatusCode, header};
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

mod auth;
mod error;
mod executions;
mod experiments;
mod extract;
mod health;
mod jobs;
mod responses;
mod results;
mod tokens;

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
        .routes(routes!(experiments::get_experiment))
        .routes(routes!(experiments::experiment_jobs))
        .routes(routes!(experiments::cancel_experiment))
        .routes(routes!(jobs::claim))
        .routes(routes!(jobs::heartbeat))
        .routes(routes!(jobs::upload))
        .routes(routes!(jobs::finish))
        .routes(routes!(executions::list_executions))
        .routes(routes!(results::aggregate))
        .routes(routes!(results::chart))
        .routes(routes!(results::summary_table))
        .routes(routes!(results::metrics))
        .routes(routes!(executions::get_execution))
        .routes(routes!(executions::execution_series))
        .routes(routes!(executions::execution_events))
        .routes(routes!(tokens::create_token))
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
