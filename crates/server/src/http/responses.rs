//! The error answers that the OpenAPI document lists, grouped by what an operation reads: each
//! handler names the groups that apply to it beside its success (`responses((status = 200,
//! ...), ById, JsonBody, ...)`), so that one status means one thing across the document. Every
//! error answer carries an [`ErrorBody`].

use std::collections::BTreeMap;

use axum::http::StatusCode;
use polab_api::ErrorBody;
use utoipa::openapi::{ContentBuilder, Ref, RefOr, Response, ResponseBuilder};
use utoipa::{IntoResponses, ToSchema};

/// What an error status means, wherever it is answered.
fn meaning(status: StatusCode) -> &'static str {
    match status {
        StatusCode::BAD_REQUEST => {
            "Malformed: an id or query value that does not parse, or a body that is not JSON."
        }
        StatusCode::UNAUTHORIZED => {
            "No API token where one is needed, or a malformed or unknown one."
        }
        StatusCode::FORBIDDEN => "The token's role may not do this.",
        StatusCode::NOT_FOUND => "No such resource, or nothing to draw.",
        StatusCode::CONFLICT => {
            "The attempt no longer holds the job (its lease ran out, or it ended), or the \
             request conflicts with jobs that run."
        }
        StatusCode::PAYLOAD_TOO_LARGE => "The body is larger than the server accepts.",
        StatusCode::UNSUPPORTED_MEDIA_TYPE => "The body is not sent as `application/json`.",
        StatusCode::UNPROCESSABLE_ENTITY => {
            "Well formed but invalid: a value out of its bounds, an unknown name, or a training \
             configuration that the agents refuse."
        }
        StatusCode::SERVICE_UNAVAILABLE => {
            "The artifact store failed or cannot be reached: worth retrying."
        }
        _ => "The server failed on this request.",
    }
}

/// The error answers of these statuses.
fn errors(statuses: &[StatusCode]) -> BTreeMap<String, RefOr<Response>> {
    statuses
        .iter()
        .map(|&status| {
            let content = ContentBuilder::new()
                .schema(Some(Ref::from_schema_name(ErrorBody::name())))
                .build();
            let response = ResponseBuilder::new()
                .description(meaning(status))
                .content("application/json", content)
                .build();
            (status.as_str().to_owned(), response.into())
        })
        .collect()
}

macro_rules! error_groups {
    ($($(#[$doc:meta])* $name:ident => [$($status:ident),*];)*) => {$(
        $(#[$doc])*
        pub(super) struct $name;

        impl IntoResponses for $name {
            fn responses() -> BTreeMap<String, RefOr<Response>> {
                errors(&[$(StatusCode::$status),*])
            }
        }
    )*};
}

error_groups! {
    /// Any operation: the server failed.
    Failed => [INTERNAL_SERVER_ERROR];
    /// An id in the path: it must parse as a 64-bit integer, and name something.
    ById => [BAD_REQUEST, NOT_FOUND];
    /// A JSON body: it must be declared and parse as JSON, fit the size limit, and hold valid
    /// values.
    JsonBody => [BAD_REQUEST, PAYLOAD_TOO_LARGE, UNSUPPORTED_MEDIA_TYPE, UNPROCESSABLE_ENTITY];
    /// A query: it must parse, and hold known names and valid values.
    Queried => [BAD_REQUEST, UNPROCESSABLE_ENTITY];
    /// An operation that needs a token of some role.
    Authenticated => [UNAUTHORIZED, FORBIDDEN];
    /// A read: a token is needed when the server protects reads, and one that is sent must be
    /// known.
    Read => [UNAUTHORIZED];
    /// A worker's call about its job: the attempt must still hold it.
    Leased => [CONFLICT];
    /// A chart: some execution must hold a point of its metric.
    Empty => [NOT_FOUND];
    /// Reads or writes the artifact store.
    Stored => [SERVICE_UNAVAILABLE];
}
