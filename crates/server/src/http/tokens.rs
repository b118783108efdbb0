//! API tokens.

use axum::Json;
use axum::extract::State;
use polab_api::{NewToken, Role, TokenRequest};

use super::auth::Caller;
use super::extract::{Answer, Body};
use super::responses::{Authenticated, Failed, JsonBody};
use crate::AppState;

/// Creates an API token (admin only). Its secret is in this answer and nowhere else.
#[utoipa::path(post, path = "/api/tokens", request_body = TokenRequest,
    responses((status = 200, body = NewToken), JsonBody, Authenticated, Failed),
    security(("token" = [])))]
pub(super) async fn create_token(
    State(state): State<AppState>,
    caller: Caller,
    Body(request): Body<TokenRequest>,
) -> Answer<NewToken> {
    caller.require(Role::Admin)?;
    Ok(Json(
        crate::create_token(&state.store, request.role, &request.name).await?,
    ))
}
