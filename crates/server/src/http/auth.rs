//! Who is calling: the role of the request's bearer token, and what that role may do.

use axum::extract::FromRequestParts;
use axum::http::header;
use axum::http::request::Parts;
use polab_api::Role;

use crate::{ApiError, AppState, hash_token};

/// The role of the request's token, if it has one.
pub(super) struct Caller(Option<Role>);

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
                ApiError::Unauthorized("the Authorization header must read `Bearer TOKEN`".into())
            })?;
        match state.store.token_role(&hash_token(token.trim())).await? {
            Some(role) => Ok(Self(Some(role))),
            None => Err(ApiError::Unauthorized("unknown API token".into())),
        }
    }
}

impl Caller {
    pub(super) fn require(&self, needed: Role) -> Result<(), ApiError> {
        match self.0 {
            Some(role) if role.allows(needed) => Ok(()),
            Some(role) => Err(ApiError::Forbidden(format!(
                "a {} token may not do this: it needs a {} token",
                role.as_str(),
                needed.as_str()
            ))),
            None => Err(ApiError::Unauthorized(format!(
                "this request needs an API token of role {}",
                needed.as_str()
            ))),
        }
    }

    pub(super) fn may_read(&self, state: &AppState) -> Result<(), ApiError> {
        if state.settings.protect_reads && self.0.is_none() {
            return Err(ApiError::Unauthorized(
                "this server's reads need an API token".into(),
            ));
        }
        Ok(())
    }
}
