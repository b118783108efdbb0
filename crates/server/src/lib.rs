//! polab's experiment server: experiments expanded into a job queue, leases for workers,
//! idempotent metric ingest and queries, over a REST API (thesis 7.3), on PostgreSQL or on
//! the embedded SQLite store.
//!
//! ```no_run
//! # async fn run() -> Result<(), Box<dyn std::error::Error>> {
//! use polab_server::{AppState, Settings, Store, artifacts::Artifacts};
//! let store = Store::connect("sqlite::memory:").await?;
//! let artifacts = Artifacts::open("memory://").await?;
//! let resolve = std::sync::Arc::new(Ok::<_, String>);
//! let state = AppState::new(store, artifacts, Settings::default(), resolve);
//! let listener = tokio::net::TcpListener::bind("127.0.0.1:8080").await?;
//! polab_server::serve(listener, state, std::future::pending()).await?;
//! # Ok(()) }
//! ```

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use serde_json::Value;

use crate::artifacts::Artifacts;

pub mod artifacts;
pub mod changes;
mod http;
pub mod results;
pub mod store;
#[cfg(feature = "testing")]
pub mod testing;

pub use http::{ApiError, openapi, router};
pub use store::{Dialect, Store, StoreError, create_token, hash_token};

/// Why a job's training configuration is invalid, as the check that refused it says.
#[derive(Debug, thiserror::Error)]
#[error(transparent)]
pub struct InvalidConfig(Box<dyn std::error::Error + Send + Sync>);

/// Turns a job's training configuration into its resolved form (every default filled in), or
/// says why it is invalid. The server has no learner of its own: `polab serve` passes the
/// agents' check. Any function from a configuration to a result is one, whatever its error.
pub trait Resolve: Send + Sync {
    /// The resolved configuration, or why `config` is invalid.
    fn resolve(&self, config: Value) -> Result<Value, InvalidConfig>;
}

impl<F, E> Resolve for F
where
    F: Fn(Value) -> Result<Value, E> + Send + Sync,
    E: Into<Box<dyn std::error::Error + Send + Sync>>,
{
    fn resolve(&self, config: Value) -> Result<Value, InvalidConfig> {
        self(config).map_err(|e| InvalidConfig(e.into()))
    }
}

/// The configuration check a server runs on every submitted job.
pub type Resolver = Arc<dyn Resolve>;

/// The server's settings.
#[derive(Debug, Clone)]
pub struct Settings {
    /// How long a lease lasts without a heartbeat.
    pub lease: Duration,
    /// Whether reads need a token too.
    pub protect_reads: bool,
    /// The largest request body accepted (artifacts stream in, unbounded).
    pub max_body_bytes: usize,
    /// Artifacts of each kind kept per job: the newest, by step (the final policy among them).
    pub keep_artifacts: usize,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            lease: Duration::from_secs(60),
            protect_reads: false,
            max_body_bytes: 8 << 20,
            keep_artifacts: 3,
        }
    }
}

/// What every request handler shares.
#[derive(Clone)]
pub struct AppState {
    store: Store,
    artifacts: Artifacts,
    settings: Arc<Settings>,
    resolve: Resolver,
}

impl AppState {
    /// The state of a server over `store`, keeping artifacts in `artifacts`.
    pub fn new(store: Store, artifacts: Artifacts, settings: Settings, resolve: Resolver) -> Self {
        Self {
            store,
            artifacts,
            settings: Arc::new(settings),
            resolve,
        }
    }

    /// The store.
    pub fn store(&self) -> &Store {
        &self.store
    }
}

/// Serves the API on `listener` until `shutdown` completes, expiring leases meanwhile.
pub async fn serve(
    listener: tokio::net::TcpListener,
    state: AppState,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let renewed = state
        .store
        .renew_all_leases(state.settings.lease)
        .await
        .map_err(std::io::Error::other)?;
    if renewed > 0 {
        tracing::info!(
            renewed,
            "renewed the leases of running jobs after a restart"
        );
    }
    let reaper_store = state.store.clone();
    let period =
        (state.settings.lease / 4).clamp(Duration::from_millis(100), Duration::from_secs(5));
    let reaper = tokio::spawn(async move {
        let mut tick = tokio::time::interval(period);
        loop {
            tick.tick().await;
            match reaper_store.expire_leases().await {
                Ok(e) if e.requeued + e.failed > 0 => {
                    tracing::warn!(requeued = e.requeued, failed = e.failed, "leases expired");
                }
                Ok(_) => {}
                Err(e) => tracing::error!(error = %e, "expiring leases failed"),
            }
        }
    });
    let changes = state.store.changes().clone();
    // Open event streams would hold a graceful shutdown up for as long as their clients
    // listen: they end once it begins.
    let shutdown = async move {
        shutdown.await;
        changes.close();
    };
    let served = axum::serve(listener, router(state))
        .with_graceful_shutdown(shutdown)
        .await;
    reaper.abort();
    served
}
