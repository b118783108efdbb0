//! The live event stream: the store's changes as Server-Sent Events.

use std::convert::Infallible;
use std::time::Duration;

use axum::extract::State;
use axum::http::HeaderMap;
use axum::response::sse::{Event, KeepAlive, Sse};
use futures_util::{Stream, StreamExt, stream};
use tokio::sync::broadcast::error::RecvError;

use super::auth::Caller;
use super::responses::{Failed, Read};
use crate::changes::{Changes, Numbered};
use crate::{ApiError, AppState};

/// Every change of the server as it happens, as Server-Sent Events: `job` (a job changed state:
/// `{"job", "experiment", "state", "execution"}`) and `points` (an execution stored new points:
/// `{"job", "experiment", "execution", "names"}`). A client that reconnects with the
/// `Last-Event-ID` header gets every event after that one; `reset` (`{}`) says that what it
/// missed is gone, or that it connected afresh: it refetches what it shows. A comment comes
/// every 15 s while nothing happens.
#[utoipa::path(get, path = "/api/stream",
    params(("Last-Event-ID" = Option<String>, Header, description = "The id of the last event received")),
    responses((status = 200, content_type = "text/event-stream", body = String,
        description = "Server-Sent Events, until the client goes"), Read, Failed),
    security((), ("token" = [])))]
pub(super) async fn stream(
    State(state): State<AppState>,
    caller: Caller,
    headers: HeaderMap,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    caller.may_read(&state)?;
    let changes = state.store.changes().clone();
    let closing = changes.clone();
    let last_id = headers.get("last-event-id").and_then(|v| v.to_str().ok());
    let subscription = changes.subscribe(last_id);
    let first: Vec<Event> = match subscription.missed {
        Some(missed) => missed.iter().map(|n| event(&changes, n)).collect(),
        None => vec![reset(&changes, subscription.latest)],
    };
    // The stream, and with it the receiver, is dropped when the client goes.
    let live = stream::unfold(
        (subscription.receiver, changes),
        |(mut receiver, changes)| async move {
            let next = match receiver.recv().await {
                Ok(numbered) => event(&changes, &numbered),
                // Fallen too far behind: start over from the newest change.
                Err(RecvError::Lagged(_)) => {
                    let fresh = changes.subscribe(None);
                    receiver = fresh.receiver;
                    reset(&changes, fresh.latest)
                }
                Err(RecvError::Closed) => return None,
            };
            Some((next, (receiver, changes)))
        },
    );
    // A stopping server ends the stream: the client reconnects to the next one.
    let live = live.take_until(Box::pin(async move { closing.closed().await }));
    Ok(
        Sse::new(stream::iter(first).chain(live).map(Ok)).keep_alive(
            KeepAlive::new()
                .interval(Duration::from_secs(15))
                .text("keep-alive"),
        ),
    )
}

fn event(changes: &Changes, numbered: &Numbered) -> Event {
    Event::default()
        .event(numbered.change.kind())
        .id(changes.id(numbered.seq))
        .json_data(&*numbered.change)
        // A change that would not serialise is told as what it means to the client: refetch.
        .unwrap_or_else(|_| reset(changes, numbered.seq))
}

/// Start over: the id is that of the latest change, from which the client goes on.
fn reset(changes: &Changes, latest: u64) -> Event {
    Event::default()
        .event("reset")
        .id(changes.id(latest))
        .data("{}")
}
