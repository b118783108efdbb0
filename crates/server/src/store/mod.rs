//! The store: experiments, the job queue, executions, metrics and tokens, on PostgreSQL or on
//! SQLite through one interface.
//!
//! Both databases are reached through sqlx's `Any` driver and the same SQL: the schema keeps to
//! types both read alike (BIGINT, DOUBLE PRECISION, TEXT with JSON in it), placeholders are
//! numbered (`$1`, which SQLite reads too), and the few places where the dialects differ are
//! spelled out by [`Dialect`] beside each other. SQLite takes one connection: it serialises
//! writers anyway, and one connection makes every statement atomic with no busy retries.
//!
//! One file per concern, each an `impl Store`: `experiments` (submission and reads), `queue`
//! (every transition of a job: claim, heartbeat, lease expiry and renewal, finish, cancel),
//! `ingest` (batches of points and events), `queries` (executions, series, events, metric
//! names, settings), `aggregate` (aggregations and summary figures), `tokens`, and `sql` (the
//! statement builder and the dialects).

use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde_json::Value;
use sqlx::AnyPool;

use crate::changes::Changes;
use sqlx::any::AnyPoolOptions;

mod aggregate;
mod artifacts;
mod experiments;
mod ingest;
mod queries;
mod queue;
mod sketch;
mod sql;
mod tokens;

pub use aggregate::GroupFigures;
pub use artifacts::{Located, experiment_prefix};
pub use queue::Expired;
pub use sql::Dialect;
pub(crate) use tokens::ATTEMPT_PREFIX;
pub use tokens::{create_token, hash_token};

/// Why a store operation failed.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database failed.
    #[error("database: {0}")]
    Database(#[from] sqlx::Error),
    /// Migrating the schema failed.
    #[error("migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// No such thing.
    #[error("{0}")]
    NotFound(String),
    /// The caller no longer holds the job's lease (or never did).
    #[error("{0}")]
    Fenced(String),
    /// The request is not valid.
    #[error("{0}")]
    Invalid(String),
    /// The request conflicts with what is running (an experiment with running jobs).
    #[error("{0}")]
    Busy(String),
    /// A stored value could not be read back.
    #[error("corrupt record: {0}")]
    Corrupt(String),
}

type Result<T> = std::result::Result<T, StoreError>;

/// The store, and the changes it tells its listeners of.
#[derive(Debug, Clone)]
pub struct Store {
    pool: AnyPool,
    dialect: Dialect,
    changes: Changes,
}

/// The time now, in Unix milliseconds.
pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

fn millis(d: Duration) -> i64 {
    d.as_millis() as i64
}

/// The text a hyperparameter value is stored and matched as: JSON, with integral numbers
/// written as integers so that `20`, `20.0` and `2e1` match.
pub fn canonical(value: &Value) -> String {
    match value {
        Value::Number(n) => match (n.as_i64(), n.as_f64()) {
            (Some(i), _) => i.to_string(),
            (None, Some(f)) if f.fract() == 0.0 && f.abs() < 9.0e15 => (f as i64).to_string(),
            _ => n.to_string(),
        },
        other => other.to_string(),
    }
}

fn parse<T: FromStr<Err = String>>(text: &str) -> Result<T> {
    text.parse().map_err(StoreError::Corrupt)
}

fn json<T: serde::de::DeserializeOwned>(text: &str) -> Result<T> {
    serde_json::from_str(text).map_err(|e| StoreError::Corrupt(e.to_string()))
}

impl Store {
    /// Connects to `url` (`postgres://...`, `sqlite://PATH` or `sqlite::memory:`), creating a
    /// SQLite file if there is none, and migrates the schema.
    pub async fn connect(url: &str) -> Result<Self> {
        sqlx::any::install_default_drivers();
        let (dialect, url) = if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            (Dialect::Postgres, url.to_owned())
        } else if let Some(rest) = url.strip_prefix("sqlite:") {
            let mode = if rest.contains('?') || rest == ":memory:" {
                ""
            } else {
                "?mode=rwc"
            };
            (Dialect::Sqlite, format!("{url}{mode}"))
        } else {
            return Err(StoreError::Invalid(format!(
                "database URL `{url}` is neither postgres://... nor sqlite://..."
            )));
        };
        let options = AnyPoolOptions::new().acquire_timeout(Duration::from_secs(30));
        let pool = match dialect {
            // PostgreSQL's JIT compiles a query whose estimated cost is high, and a chart's
            // query for the points of unsketched series is estimated at every point of every
            // execution even when it finds none: compiling it took longer than all the rest of
            // the chart. The store's queries are short; none gains from it.
            Dialect::Postgres => options.max_connections(16).after_connect(|conn, _| {
                Box::pin(async move {
                    sqlx::query("SET jit = off").execute(conn).await?;
                    Ok(())
                })
            }),
            // In WAL mode, NORMAL syncs at checkpoints rather than at every commit: a power
            // cut may lose the last commits but never corrupts the file (SQLite's docs), and
            // ingest no longer waits on a sync per batch.
            Dialect::Sqlite => {
                options
                    .max_connections(1)
                    .min_connections(1)
                    .after_connect(|conn, _| {
                        Box::pin(async move {
                            sqlx::query("PRAGMA synchronous = NORMAL")
                                .execute(conn)
                                .await?;
                            Ok(())
                        })
                    })
            }
        }
        .connect(&url)
        .await?;
        let store = Self {
            pool,
            dialect,
            changes: Changes::default(),
        };
        match dialect {
            Dialect::Postgres => sqlx::migrate!("../../migrations/postgres").run(&store.pool),
            Dialect::Sqlite => sqlx::migrate!("../../migrations/sqlite").run(&store.pool),
        }
        .await?;
        let sketched = store.sketch_unsketched().await?;
        if sketched > 0 {
            tracing::info!(
                sketched,
                "sketched the long series stored before sketches were kept"
            );
        }
        Ok(store)
    }

    /// The default embedded store: a SQLite file under the user's data directory.
    pub fn default_url() -> String {
        let dir = dirs::data_dir()
            .unwrap_or_else(std::env::temp_dir)
            .join("polab");
        let _ = std::fs::create_dir_all(&dir);
        format!("sqlite://{}", dir.join("polab.db").display())
    }

    /// The database it runs on.
    pub fn dialect(&self) -> Dialect {
        self.dialect
    }

    /// The changes it makes, as they are made.
    pub fn changes(&self) -> &Changes {
        &self.changes
    }
}
