//! The server's health.

use axum::Json;
use axum::extract::State;
use polab_api::Health;

use super::responses::Failed;
use crate::AppState;

/// The server's version and store.
#[utoipa::path(get, path = "/api/health", responses((status = 200, body = Health), Failed))]
pub(super) async fn health(State(state): State<AppState>) -> Json<Health> {
    Json(Health {
        status: "ok".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        database: state.store.dialect().name().into(),
    })
}
