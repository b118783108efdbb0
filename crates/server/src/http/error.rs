//! Every failure of a request as a status and a JSON body (`{"error": "..."}`), by kind.

use axum::Json;
use axum::extract::rejection::{JsonRejection, PathRejection, QueryRejection};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use polab_api::ErrorBody;

use crate::StoreError;

/// What an internal error carries: its cause, for the log.
type Source = Box<dyn std::error::Error + Send + Sync>;

/// A failed request, by kind. Each kind but `Internal` tells the client what went wrong; an
/// internal error is logged with its source and answered with a plain message, so that no
/// database text reaches a client.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// 400: the request could not be read (an unparsable path, query or JSON body).
    #[error("{0}")]
    BadRequest(String),
    /// 401: no token, or one the server does not know, where one is needed.
    #[error("{0}")]
    Unauthorized(String),
    /// 403: the token's role may not do this.
    #[error("{0}")]
    Forbidden(String),
    /// 404: no such thing.
    #[error("{0}")]
    NotFound(String),
    /// 409: the caller no longer holds the job's lease, or what it asks conflicts with jobs
    /// that run.
    #[error("{0}")]
    Conflict(String),
    /// 413: the body is larger than the server accepts.
    #[error("{0}")]
    PayloadTooLarge(String),
    /// 415: the body is not JSON.
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// 422: the request reads but is not valid.
    #[error("{0}")]
    Invalid(String),
    /// 503: what the server relies on (the artifact store) failed: worth retrying.
    #[error("{0}")]
    Unavailable(String),
    /// 500: the server failed.
    #[error("internal error")]
    Internal(#[source] Source),
}

impl ApiError {
    /// An internal error caused by `source`.
    pub fn internal(source: impl Into<Source>) -> Self {
        Self::Internal(source.into())
    }

    /// The status it is answered with.
    pub fn status(&self) -> StatusCode {
        match self {
            Self::BadRequest(_) => StatusCode::BAD_REQUEST,
            Self::Unauthorized(_) => StatusCode::UNAUTHORIZED,
            Self::Forbidden(_) => StatusCode::FORBIDDEN,
            Self::NotFound(_) => StatusCode::NOT_FOUND,
            Self::Conflict(_) => StatusCode::CONFLICT,
            Self::PayloadTooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            Self::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            Self::Invalid(_) => StatusCode::UNPROCESSABLE_ENTITY,
            Self::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            Self::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// An extractor's rejection as the kind its status names; one that says the server failed
    /// is internal.
    fn rejected(status: StatusCode, message: String) -> Self {
        match status {
            StatusCode::PAYLOAD_TOO_LARGE => Self::PayloadTooLarge(message),
            StatusCode::UNSUPPORTED_MEDIA_TYPE => Self::UnsupportedMediaType(message),
            StatusCode::UNPROCESSABLE_ENTITY => Self::Invalid(message),
            s if s.is_server_error() => Self::internal(message),
            _ => Self::BadRequest(message),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if let Self::Internal(source) = &self {
            tracing::error!(error = %source, "request failed");
        }
        (
            self.status(),
            Json(ErrorBody {
                error: self.to_string(),
            }),
        )
            .into_response()
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound(m) => Self::NotFound(m),
            StoreError::Fenced(m) | StoreError::Busy(m) => Self::Conflict(m),
            StoreError::Invalid(m) => Self::Invalid(m),
            e @ (StoreError::Database(_) | StoreError::Migrate(_) | StoreError::Corrupt(_)) => {
                Self::internal(e)
            }
        }
    }
}

macro_rules! from_rejection {
    ($($rejection:ty),*) => {$(
        impl From<$rejection> for ApiError {
            fn from(r: $rejection) -> Self {
                Self::rejected(r.status(), r.body_text())
            }
        }
    )*};
}

from_rejection!(JsonRejection, PathRejection, QueryRejection);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_internal_error_answers_without_its_source() {
        let e = ApiError::from(StoreError::Corrupt("column `secret` of row 7".into()));
        assert_eq!(e.status(), StatusCode::INTERNAL_SERVER_ERROR);
        assert_eq!(e.to_string(), "internal error");
        let source = std::error::Error::source(&e).map(ToString::to_string);
        assert_eq!(
            source.as_deref(),
            Some("corrupt record: column `secret` of row 7")
        );
    }

    #[test]
    fn rejections_keep_their_status_as_a_kind() {
        for status in [
            StatusCode::BAD_REQUEST,
            StatusCode::PAYLOAD_TOO_LARGE,
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            StatusCode::UNPROCESSABLE_ENTITY,
            StatusCode::INTERNAL_SERVER_ERROR,
        ] {
            assert_eq!(ApiError::rejected(status, "m".into()).status(), status);
        }
    }
}
