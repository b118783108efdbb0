//! Who is calling: the role of the request's bearer token, and what that role may do.

use axum::extract::FromRequestParts;
use axum::http::header;
use axum::http::request::Parts;
use polab_api::{JobId, Role};

use crate::store::ATTEMPT_PREFIX;
use crate::{ApiError, AppState, hash_token};

/// Who the request's bearer token speaks for: nobody, a role, or one attempt at a job (the
/// program a worker started for it, or a run started outside the queue).
pub(super) enum Caller {
    Anonymous,
    Role(Role),
    Attempt { job: JobId, attempt: u32 },
}

impl FromRequestParts<AppState> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        let Some(value) = parts.headers.get(header::AUTHORIZATION) else {
            return Ok(Self::Anonymous);
        };
        let token = value
            .to_str()
            .ok()
            .and_then(|v| v.strip_prefix("Bearer "))
            .map(str::trim)
            .ok_or_else(|| {
                ApiError::Unauthorized("the Authorization header must read `Bearer TOKEN`".into())
            })?;
        if token.starts_with(ATTEMPT_PREFIX) {
            return match state.store.token_attempt(&hash_token(token)).await? {
                Some((job, attempt)) => Ok(Self::Attempt { job, attempt }),
                None => Err(ApiError::Unauthorized(
                    "this attempt's token is no longer valid: the attempt has ended".into(),
                )),
            };
        }
        match state.store.token_role(&hash_token(token)).await? {
            Some(role) => Ok(Self::Role(role)),
            None => Err(ApiError::Unauthorized("unknown API token".into())),
        }
    }
}

impl Caller {
    pub(super) fn require(&self, needed: Role) -> Result<(), ApiError> {
        match self {
            Self::Role(role) if role.allows(needed) => Ok(()),
            Self::Role(role) => Err(ApiError::Forbidden(format!(
                "a {} token may not do this: it needs a {} token",
                role.as_str(),
                needed.as_str()
            ))),
            Self::Attempt { .. } => Err(ApiError::Forbidden(format!(
                "an attempt's token may only report its own attempt: this needs a {} token",
                needed.as_str()
            ))),
            Self::Anonymous => Err(ApiError::Unauthorized(format!(
                "this request needs an API token of role {}",
                needed.as_str()
            ))),
        }
    }

    /// May report on `attempt` of `job` (renew its lease, upload its batches, end it): a
    /// worker, or that attempt's own token.
    pub(super) fn may_report(&self, job: JobId, attempt: u32) -> Result<(), ApiError> {
        match self {
            Self::Attempt { job: j, attempt: a } if (*j, *a) == (job, attempt) => Ok(()),
            Self::Attempt { job: j, attempt: a } => Err(ApiError::Forbidden(format!(
                "this token is attempt {a} of job {j}'s: it may not report attempt {attempt} of \
                 job {job}"
            ))),
            _ => self.require(Role::Worker),
        }
    }

    pub(super) fn may_read(&self, state: &AppState) -> Result<(), ApiError> {
        if state.settings.protect_reads && matches!(self, Self::Anonymous) {
            return Err(ApiError::Unauthorized(
                "this server's reads need an API token".into(),
            ));
        }
        Ok(())
    }
}
