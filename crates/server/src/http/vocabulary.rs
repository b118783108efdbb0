//! The API's words for clients to list: states, sort keys, metrics.

use axum::Json;
use polab_api::Vocabulary;

use super::responses::Failed;

/// The job and execution states, the keys executions sort by and the metrics polab's runner
/// records. Open to every caller: it names no data.
#[utoipa::path(get, path = "/api/vocabulary", responses((status = 200, body = Vocabulary), Failed))]
pub(super) async fn vocabulary() -> Json<Vocabulary> {
    Json(Vocabulary::CURRENT)
}
