//! The extractors of requests, whose rejections are JSON errors, and the query pairs of reads.

use axum::Json;
use axum::extract::{FromRequest, FromRequestParts, Query};

use super::auth::Caller;
use crate::{ApiError, AppState};

/// A JSON body whose rejections are JSON errors.
#[derive(FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
pub(super) struct Body<T>(pub(super) T);

/// A path parameter whose rejections are JSON errors.
#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(ApiError))]
pub(super) struct Id<T>(pub(super) T);

pub(super) type Answer<T> = Result<Json<T>, ApiError>;

pub(super) type Pairs =
    Result<Query<Vec<(String, String)>>, axum::extract::rejection::QueryRejection>;

/// A read's query pairs, once the caller may read.
pub(super) fn read_query(
    state: &AppState,
    caller: &Caller,
    query: Pairs,
) -> Result<Vec<(String, String)>, ApiError> {
    caller.may_read(state)?;
    Ok(query?.0)
}

pub(super) fn unprocessable(message: impl Into<String>) -> ApiError {
    ApiError::Invalid(message.into())
}
