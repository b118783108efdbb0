//! The store: experiments, the job queue, executions, metrics and tokens, on PostgreSQL or on
//! SQLite through one interface.
//!
//! Both databases are reached through sqlx's `Any` driver and the same SQL: the schema keeps to
//! types both read alike (BIGINT, DOUBLE PRECISION, TEXT with JSON in it), placeholders are
//! numbered (`$1`, which SQLite reads too), and the few places where the dialects differ are
//! spelled out by [`Dialect`] beside each other. SQLite takes one connection: it serialises
//! writers anyway, and one connection makes every statement atomic with no busy retries.

use std::collections::BTreeMap;
use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use polab_api::{
    Batch, Claim, ClaimRequest, ENCODER_PATH, ENV_PATH, Execution, ExecutionDetail,
    ExecutionFilter, ExecutionState, Experiment, ExperimentSpec, Finish, JobCounts, JobSpec,
    JobState, Outcome, Page, Role, RunEvent, Series, SeriesInfo, flatten,
};
use serde_json::{Map, Value};
use sqlx::any::{AnyArguments, AnyPoolOptions, AnyRow};
use sqlx::query::Query;
use sqlx::{Any, AnyPool, Row};

/// Which database a store runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dialect {
    /// PostgreSQL: the shared store for many machines.
    Postgres,
    /// SQLite: the embedded default.
    Sqlite,
}

impl Dialect {
    /// The name of the database.
    pub fn name(self) -> &'static str {
        match self {
            Self::Postgres => "postgres",
            Self::Sqlite => "sqlite",
        }
    }

    /// The placeholder of the `n`th value (from 1) in a built statement. SQLite reads `$N`
    /// too, but finds each numbered or named value by a linear scan, which makes a multi-row
    /// INSERT quadratic in its values; its anonymous `?` is bound in order at no cost.
    fn placeholder(self, n: usize) -> String {
        match self {
            Self::Postgres => format!("${n}"),
            Self::Sqlite => "?".to_owned(),
        }
    }

    /// The largest multiple of `width` at or below `x` (x >= 0): PostgreSQL rounds a cast to an
    /// integer, SQLite truncates it.
    fn bucket(self, x: &str, width: &str) -> String {
        match self {
            Self::Postgres => format!("FLOOR({x} / {width}) * {width}"),
            Self::Sqlite => format!("CAST({x} / {width} AS BIGINT) * {width}"),
        }
    }

    /// The row lock of a claim: PostgreSQL's claimers skip each other's rows; SQLite's single
    /// connection runs one claim at a time.
    fn claim_lock(self) -> &'static str {
        match self {
            Self::Postgres => "FOR UPDATE SKIP LOCKED",
            Self::Sqlite => "",
        }
    }
}

/// A group of executions and each one's summary figures, by name (see [`Store::summaries`]).
#[derive(Debug, Clone, PartialEq)]
pub struct GroupFigures {
    /// The group's values of the group-by paths.
    pub key: Map<String, Value>,
    /// Each execution's figures.
    pub runs: Vec<BTreeMap<String, f64>>,
}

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
    /// A stored value could not be read back.
    #[error("corrupt record: {0}")]
    Corrupt(String),
}

type Result<T> = std::result::Result<T, StoreError>;

/// The store.
#[derive(Debug, Clone)]
pub struct Store {
    pool: AnyPool,
    dialect: Dialect,
}

/// Rows per multi-row INSERT: under both databases' limits on bound values.
const ROWS_PER_INSERT: usize = 1000;

/// Positions per row of `point_blocks` (also spelled out in its migration).
const BLOCK: i64 = 16;

/// A downsampled aggregation reads blocks instead of points once each bucket holds this many
/// blocks of an execution on average: a block then lands in the bucket where it starts, so a
/// point sits at most one block, a quarter of a bucket or less, from its own bucket.
const BLOCKS_PER_BUCKET: i64 = 4;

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

/// A value bound to a numbered placeholder.
#[derive(Debug, Clone)]
enum Arg {
    Int(i64),
    Real(f64),
    Text(String),
    NoText,
}

impl From<i64> for Arg {
    fn from(v: i64) -> Self {
        Self::Int(v)
    }
}
impl From<f64> for Arg {
    fn from(v: f64) -> Self {
        Self::Real(v)
    }
}
impl From<&str> for Arg {
    fn from(v: &str) -> Self {
        Self::Text(v.to_owned())
    }
}
impl From<String> for Arg {
    fn from(v: String) -> Self {
        Self::Text(v)
    }
}
impl From<Option<String>> for Arg {
    fn from(v: Option<String>) -> Self {
        v.map_or(Self::NoText, Self::Text)
    }
}

/// A statement built piece by piece, with each database's placeholders (sqlx's own builder
/// writes `?` for `Any`, which PostgreSQL refuses).
#[derive(Debug)]
struct Sql {
    dialect: Dialect,
    text: String,
    args: Vec<Arg>,
}

impl Sql {
    fn new(dialect: Dialect, text: &str) -> Self {
        Self {
            dialect,
            text: text.to_owned(),
            args: Vec::new(),
        }
    }

    fn push(&mut self, text: &str) -> &mut Self {
        self.text.push_str(text);
        self
    }

    fn bind(&mut self, arg: impl Into<Arg>) -> &mut Self {
        self.args.push(arg.into());
        self.text
            .push_str(&self.dialect.placeholder(self.args.len()));
        self
    }

    /// `(v1, v2, ...)` of one row.
    fn row(&mut self, args: impl IntoIterator<Item = Arg>) -> &mut Self {
        self.push("(");
        for (k, arg) in args.into_iter().enumerate() {
            if k > 0 {
                self.push(", ");
            }
            self.bind(arg);
        }
        self.push(")")
    }

    fn query(&self) -> Query<'_, Any, AnyArguments<'_>> {
        self.args
            .iter()
            .fold(sqlx::query(&self.text), |q, arg| match arg {
                Arg::Int(v) => q.bind(*v),
                Arg::Real(v) => q.bind(*v),
                Arg::Text(v) => q.bind(v.as_str()),
                Arg::NoText => q.bind(None::<String>),
            })
    }
}

/// Multi-row INSERTs of `rows` under `head` (`INSERT INTO t (a, b) VALUES `), `tail` after each.
async fn insert_rows(
    dialect: Dialect,
    conn: &mut sqlx::AnyConnection,
    head: &str,
    tail: &str,
    rows: Vec<Vec<Arg>>,
) -> Result<u64> {
    let mut stored = 0;
    let mut rows = rows.into_iter().peekable();
    while rows.peek().is_some() {
        let mut sql = Sql::new(dialect, head);
        for (k, row) in rows.by_ref().take(ROWS_PER_INSERT).enumerate() {
            if k > 0 {
                sql.push(", ");
            }
            sql.row(row);
        }
        sql.push(tail);
        stored += sql.query().execute(&mut *conn).await?.rows_affected();
    }
    Ok(stored)
}

fn parse<T: FromStr<Err = String>>(text: &str) -> Result<T> {
    text.parse().map_err(StoreError::Corrupt)
}

/// The order of groups: by their values path by path, numbers by value (5 before 10), null
/// first.
fn key_order(a: &Map<String, Value>, b: &Map<String, Value>) -> std::cmp::Ordering {
    let rank = |v: &Value| match v {
        Value::Null => (0, None, String::new()),
        Value::Number(n) => (1, n.as_f64(), String::new()),
        Value::String(s) => (2, None, s.clone()),
        other => (3, None, other.to_string()),
    };
    a.values()
        .zip(b.values())
        .fold(std::cmp::Ordering::Equal, |order, (x, y)| {
            order.then_with(|| {
                let ((kx, nx, sx), (ky, ny, sy)) = (rank(x), rank(y));
                kx.cmp(&ky)
                    .then(nx.unwrap_or(0.0).total_cmp(&ny.unwrap_or(0.0)))
                    .then(sx.cmp(&sy))
            })
        })
}

/// A group's key from its JSON array of values (see `grouped_selection`).
fn group_key(group_by: &[String], grp: &str) -> Result<Map<String, Value>> {
    let values: Vec<Value> = json(grp)?;
    Ok(group_by.iter().cloned().zip(values).collect())
}

fn json<T: serde::de::DeserializeOwned>(text: &str) -> Result<T> {
    serde_json::from_str(text).map_err(|e| StoreError::Corrupt(e.to_string()))
}

const EXECUTION_COLUMNS: &str = "e.id, e.job_id, e.experiment_id, e.attempt, e.state, e.worker, \
     e.version, e.image, e.env, e.encoder, e.seed, j.params, e.started_at, e.ended_at, e.error";

const JOB_COLUMNS: &str = "id, experiment_id, state, attempt, params, env, encoder, seed, error";

fn job(row: &AnyRow) -> Result<polab_api::Job> {
    Ok(polab_api::Job {
        id: row.try_get("id")?,
        experiment_id: row.try_get("experiment_id")?,
        state: parse(&row.try_get::<String, _>("state")?)?,
        attempt: row.try_get::<i64, _>("attempt")? as u32,
        params: json::<Map<String, Value>>(&row.try_get::<String, _>("params")?)?,
        env: row.try_get("env")?,
        encoder: row.try_get("encoder")?,
        seed: row.try_get::<i64, _>("seed")? as u64,
        error: row.try_get("error")?,
    })
}

fn execution(row: &AnyRow) -> Result<Execution> {
    Ok(Execution {
        id: row.try_get("id")?,
        job_id: row.try_get("job_id")?,
        experiment_id: row.try_get("experiment_id")?,
        attempt: row.try_get::<i64, _>("attempt")? as u32,
        state: parse(&row.try_get::<String, _>("state")?)?,
        worker: row.try_get("worker")?,
        version: row.try_get("version")?,
        image: row.try_get("image")?,
        env: row.try_get("env")?,
        encoder: row.try_get("encoder")?,
        seed: row.try_get::<i64, _>("seed")? as u64,
        params: json(&row.try_get::<String, _>("params")?)?,
        started_at: row.try_get("started_at")?,
        ended_at: row.try_get("ended_at")?,
        error: row.try_get("error")?,
    })
}

/// What the queue did to expired leases.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Expired {
    /// Jobs queued again.
    pub requeued: u64,
    /// Jobs that failed for good.
    pub failed: u64,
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
            Dialect::Postgres => options.max_connections(16),
            // In WAL mode, NORMAL syncs at checkpoints rather than at every commit: a power
            // cut may lose the last commits but never corrupts the file (SQLite's docs), and
            // ingest runs several times faster.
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
        let store = Self { pool, dialect };
        match dialect {
            Dialect::Postgres => sqlx::migrate!("../../migrations/postgres").run(&store.pool),
            Dialect::Sqlite => sqlx::migrate!("../../migrations/sqlite").run(&store.pool),
        }
        .await?;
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

    /// Stores an experiment and its jobs, all or nothing. `resolve` turns each job's
    /// configuration into its resolved form (defaults filled in) or says why it is invalid.
    pub async fn create_experiment(
        &self,
        spec: &ExperimentSpec,
        resolve: &(dyn Fn(Value) -> std::result::Result<Value, String> + Send + Sync),
    ) -> Result<Experiment> {
        let jobs: Vec<JobSpec> = spec.expand().map_err(StoreError::Invalid)?;
        let mut resolved = Vec::with_capacity(jobs.len());
        for (k, job) in jobs.into_iter().enumerate() {
            let config = resolve(job.config).map_err(|e| {
                let point: Vec<String> = job
                    .params
                    .iter()
                    .map(|(p, v)| format!("{p} = {v}"))
                    .collect();
                StoreError::Invalid(format!("job {} ({}): {e}", k + 1, point.join(", ")))
            })?;
            let text = |path: &str| {
                flatten(&config)
                    .into_iter()
                    .find(|(p, _)| p == path)
                    .and_then(|(_, v)| v.as_str().map(str::to_owned))
                    .ok_or_else(|| {
                        StoreError::Invalid(format!("the resolved configuration lacks `{path}`"))
                    })
            };
            resolved.push((
                text(ENV_PATH)?,
                text(ENCODER_PATH)?,
                job.params,
                job.seed,
                config,
            ));
        }
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        let spec_text =
            serde_json::to_string(spec).map_err(|e| StoreError::Invalid(e.to_string()))?;
        let id: i64 = sqlx::query(
            "INSERT INTO experiments (name, spec, created_at) VALUES ($1, $2, $3) RETURNING id",
        )
        .bind(&spec.name)
        .bind(&spec_text)
        .bind(now)
        .fetch_one(&mut *tx)
        .await?
        .try_get("id")?;
        let mut tags = spec.tags.clone();
        tags.sort();
        tags.dedup();
        insert_rows(
            self.dialect,
            &mut tx,
            "INSERT INTO experiment_tags (experiment_id, tag) VALUES ",
            "",
            tags.into_iter()
                .map(|t| vec![Arg::Int(id), Arg::Text(t)])
                .collect(),
        )
        .await?;
        for (env, encoder, params, seed, config) in resolved {
            let job: i64 = sqlx::query(
                "INSERT INTO jobs (experiment_id, state, priority, max_attempts, pin_image, \
                 pin_version, env, encoder, seed, params, config, created_at, updated_at) \
                 VALUES ($1, 'queued', $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $11) RETURNING id",
            )
            .bind(id)
            .bind(spec.priority)
            .bind(i64::from(spec.max_attempts))
            .bind(spec.image.clone())
            .bind(spec.version.clone())
            .bind(env)
            .bind(encoder)
            .bind(seed as i64)
            .bind(Value::Object(params).to_string())
            .bind(config.to_string())
            .bind(now)
            .fetch_one(&mut *tx)
            .await?
            .try_get("id")?;
            insert_rows(
                self.dialect,
                &mut tx,
                "INSERT INTO job_params (job_id, path, value) VALUES ",
                "",
                flatten(&config)
                    .into_iter()
                    .map(|(path, value)| {
                        vec![Arg::Int(job), Arg::Text(path), Arg::Text(canonical(&value))]
                    })
                    .collect(),
            )
            .await?;
        }
        tx.commit().await?;
        self.experiment(id).await
    }

    async fn job_counts(&self, experiment: Option<i64>) -> Result<Vec<(i64, JobCounts)>> {
        let mut sql = Sql::new(
            self.dialect,
            "SELECT experiment_id, state, COUNT(*) AS n FROM jobs",
        );
        if let Some(id) = experiment {
            sql.push(" WHERE experiment_id = ").bind(id);
        }
        sql.push(" GROUP BY experiment_id, state ORDER BY experiment_id");
        let mut counts: Vec<(i64, JobCounts)> = Vec::new();
        for row in sql.query().fetch_all(&self.pool).await? {
            let id: i64 = row.try_get("experiment_id")?;
            let state: JobState = parse(&row.try_get::<String, _>("state")?)?;
            let n = row.try_get::<i64, _>("n")? as u64;
            match counts.last_mut() {
                Some((last, c)) if *last == id => c.add(state, n),
                _ => {
                    let mut c = JobCounts::default();
                    c.add(state, n);
                    counts.push((id, c));
                }
            }
        }
        Ok(counts)
    }

    async fn experiment_rows(&self, id: Option<i64>) -> Result<Vec<Experiment>> {
        let mut sql = Sql::new(self.dialect, "SELECT id, spec, created_at FROM experiments");
        if let Some(id) = id {
            sql.push(" WHERE id = ").bind(id);
        }
        sql.push(" ORDER BY id");
        let counts = self.job_counts(id).await?;
        sql.query()
            .fetch_all(&self.pool)
            .await?
            .iter()
            .map(|row| {
                let id: i64 = row.try_get("id")?;
                let spec: ExperimentSpec = json(&row.try_get::<String, _>("spec")?)?;
                Ok(Experiment {
                    id,
                    name: spec.name.clone(),
                    tags: spec.tags.clone(),
                    created_at: row.try_get("created_at")?,
                    jobs: counts
                        .iter()
                        .find(|(e, _)| *e == id)
                        .map(|(_, c)| *c)
                        .unwrap_or_default(),
                    spec,
                })
            })
            .collect()
    }

    /// Every experiment, oldest first, with its job counts.
    pub async fn experiments(&self) -> Result<Vec<Experiment>> {
        self.experiment_rows(None).await
    }

    /// One experiment.
    pub async fn experiment(&self, id: i64) -> Result<Experiment> {
        self.experiment_rows(Some(id))
            .await?
            .pop()
            .ok_or_else(|| StoreError::NotFound(format!("no experiment {id}")))
    }

    /// The jobs of an experiment, in order.
    pub async fn jobs(&self, experiment: i64) -> Result<Vec<polab_api::Job>> {
        self.experiment(experiment).await?;
        sqlx::query(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE experiment_id = $1 ORDER BY id"
        ))
        .bind(experiment)
        .fetch_all(&self.pool)
        .await?
        .iter()
        .map(job)
        .collect()
    }

    /// One job.
    pub async fn job(&self, id: i64) -> Result<polab_api::Job> {
        let row = sqlx::query(&format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("no job {id}")))?;
        job(&row)
    }

    /// Cancels an experiment: queued jobs at once, running ones at their next heartbeat.
    pub async fn cancel_experiment(&self, id: i64) -> Result<Experiment> {
        self.experiment(id).await?;
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        sqlx::query(
            "UPDATE jobs SET state = 'cancelled', updated_at = $2 \
             WHERE experiment_id = $1 AND state = 'queued'",
        )
        .bind(id)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        sqlx::query(
            "UPDATE jobs SET cancel_requested = 1, updated_at = $2 \
             WHERE experiment_id = $1 AND state = 'running'",
        )
        .bind(id)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        self.experiment(id).await
    }

    /// Requeues the jobs whose lease ran out (or fails them, after `max_attempts` expiries),
    /// marking their executions lost.
    pub async fn expire_leases(&self) -> Result<Expired> {
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        let rows = sqlx::query(
            "UPDATE jobs SET \
               state = CASE WHEN cancel_requested = 1 THEN 'cancelled' \
                            WHEN expired + 1 >= max_attempts THEN 'failed' ELSE 'queued' END, \
               error = CASE WHEN expired + 1 >= max_attempts AND cancel_requested = 0 \
                            THEN 'the lease expired ' || CAST(expired + 1 AS TEXT) || ' times' \
                            ELSE error END, \
               expired = expired + 1, worker = NULL, lease_until = NULL, updated_at = $1 \
             WHERE state = 'running' AND lease_until < $1 \
             RETURNING id, attempt, state",
        )
        .bind(now)
        .fetch_all(&mut *tx)
        .await?;
        let mut expired = Expired::default();
        for row in &rows {
            let state: JobState = parse(&row.try_get::<String, _>("state")?)?;
            match state {
                JobState::Failed => expired.failed += 1,
                _ => expired.requeued += 1,
            }
            sqlx::query(
                "UPDATE executions SET state = 'lost', ended_at = $3, \
                 error = 'the worker stopped renewing its lease' \
                 WHERE job_id = $1 AND attempt = $2 AND state = 'running'",
            )
            .bind(row.try_get::<i64, _>("id")?)
            .bind(row.try_get::<i64, _>("attempt")?)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(expired)
    }

    /// Renews every running lease, from now: a restarted server gives its workers a full lease
    /// to find it again rather than counting its own downtime against them.
    pub async fn renew_all_leases(&self, lease: Duration) -> Result<u64> {
        let until = now_ms() + millis(lease);
        Ok(sqlx::query(
            "UPDATE jobs SET lease_until = $1 WHERE state = 'running' AND lease_until < $1",
        )
        .bind(until)
        .execute(&self.pool)
        .await?
        .rows_affected())
    }

    /// Leases the next job the worker may run (highest priority, then oldest), or none.
    pub async fn claim(&self, request: &ClaimRequest, lease: Duration) -> Result<Option<Claim>> {
        if request.worker.trim().is_empty() {
            return Err(StoreError::Invalid("a worker needs a name".into()));
        }
        self.expire_leases().await?;
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        let claim_sql = format!(
            "UPDATE jobs SET state = 'running', attempt = attempt + 1, worker = $1, \
               lease_until = $2, updated_at = $3 \
             WHERE id = (SELECT id FROM jobs WHERE state = 'queued' \
                 AND (pin_image IS NULL OR pin_image = $4) \
                 AND (pin_version IS NULL OR pin_version = $5) \
                 ORDER BY priority DESC, id LIMIT 1 {}) \
             RETURNING id, experiment_id, attempt, env, encoder, seed, config",
            self.dialect.claim_lock()
        );
        let Some(row) = sqlx::query(&claim_sql)
            .bind(&request.worker)
            .bind(now + millis(lease))
            .bind(now)
            .bind(request.image.clone())
            .bind(&request.version)
            .fetch_optional(&mut *tx)
            .await?
        else {
            return Ok(None);
        };
        let job_id: i64 = row.try_get("id")?;
        let attempt: i64 = row.try_get("attempt")?;
        let execution_id: i64 = sqlx::query(
            "INSERT INTO executions (job_id, experiment_id, attempt, state, worker, version, \
             image, env, encoder, seed, started_at) \
             VALUES ($1, $2, $3, 'running', $4, $5, $6, $7, $8, $9, $10) RETURNING id",
        )
        .bind(job_id)
        .bind(row.try_get::<i64, _>("experiment_id")?)
        .bind(attempt)
        .bind(&request.worker)
        .bind(&request.version)
        .bind(request.image.clone())
        .bind(row.try_get::<String, _>("env")?)
        .bind(row.try_get::<String, _>("encoder")?)
        .bind(row.try_get::<i64, _>("seed")?)
        .bind(now)
        .fetch_one(&mut *tx)
        .await?
        .try_get("id")?;
        tx.commit().await?;
        Ok(Some(Claim {
            job_id,
            attempt: attempt as u32,
            execution_id,
            config: json(&row.try_get::<String, _>("config")?)?,
            lease_seconds: lease.as_secs_f64(),
        }))
    }

    fn fenced(job: i64, attempt: u32) -> StoreError {
        StoreError::Fenced(format!(
            "job {job} is not running under attempt {attempt}: the lease expired, the job \
             ended, or another attempt holds it"
        ))
    }

    /// Renews the lease of `attempt`; says whether the job was cancelled.
    pub async fn heartbeat(&self, job: i64, attempt: u32, lease: Duration) -> Result<bool> {
        let now = now_ms();
        let row = sqlx::query(
            "UPDATE jobs SET lease_until = $3 \
             WHERE id = $1 AND attempt = $2 AND state = 'running' AND lease_until >= $4 \
             RETURNING cancel_requested",
        )
        .bind(job)
        .bind(i64::from(attempt))
        .bind(now + millis(lease))
        .bind(now)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| Self::fenced(job, attempt))?;
        Ok(row.try_get::<i64, _>("cancel_requested")? != 0)
    }

    /// The execution of the attempt that holds a live lease on the job.
    async fn leased_execution(
        conn: &mut sqlx::AnyConnection,
        job: i64,
        attempt: u32,
    ) -> Result<i64> {
        sqlx::query(
            "SELECT e.id FROM jobs j JOIN executions e ON e.job_id = j.id AND e.attempt = j.attempt \
             WHERE j.id = $1 AND j.attempt = $2 AND j.state = 'running' AND j.lease_until >= $3",
        )
        .bind(job)
        .bind(i64::from(attempt))
        .bind(now_ms())
        .fetch_optional(&mut *conn)
        .await?
        .ok_or_else(|| Self::fenced(job, attempt))?
        .try_get("id")
        .map_err(StoreError::from)
    }

    /// Stores a batch of metrics and events once; `false` when it had been stored before.
    pub async fn ingest(&self, job: i64, batch: &Batch) -> Result<bool> {
        if let Some(p) = batch
            .points
            .iter()
            .find(|p| !p.value.is_finite() || !p.wall_time.is_finite())
        {
            return Err(StoreError::Invalid(format!(
                "point `{}` #{} is not finite (value {}, wall_time {})",
                p.name, p.idx, p.value, p.wall_time
            )));
        }
        if let Some(p) = batch.points.iter().find(|p| p.name.is_empty()) {
            return Err(StoreError::Invalid(format!("point #{} has no name", p.idx)));
        }
        if let Some(p) = batch.points.iter().find(|p| p.idx < 0) {
            return Err(StoreError::Invalid(format!(
                "point `{}` #{}: positions start at 0",
                p.name, p.idx
            )));
        }
        if batch.seq < 0 {
            return Err(StoreError::Invalid("batch numbers start at 0".into()));
        }
        let mut tx = self.pool.begin().await?;
        let execution = Self::leased_execution(&mut tx, job, batch.attempt).await?;
        let fresh = sqlx::query(
            "INSERT INTO batches (execution_id, seq) VALUES ($1, $2) ON CONFLICT DO NOTHING",
        )
        .bind(execution)
        .bind(batch.seq)
        .execute(&mut *tx)
        .await?
        .rows_affected()
            == 1;
        if !fresh {
            return Ok(false);
        }
        // A point already held (re-sent in another batch) keeps its first value.
        insert_rows(
            self.dialect,
            &mut tx,
            "INSERT INTO points (execution_id, name, idx, step, wall_time, value) VALUES ",
            " ON CONFLICT DO NOTHING",
            batch
                .points
                .iter()
                .map(|p| {
                    vec![
                        Arg::Int(execution),
                        Arg::Text(p.name.clone()),
                        Arg::Int(p.idx),
                        Arg::Int(p.step),
                        Arg::Real(p.wall_time),
                        Arg::Real(p.value),
                    ]
                })
                .collect(),
        )
        .await?;
        // The blocks this batch touched, rebuilt from the points now held (so that a point sent
        // again counts once).
        let mut spans: BTreeMap<&str, (i64, i64)> = BTreeMap::new();
        for p in &batch.points {
            let span = spans.entry(&p.name).or_insert((p.idx, p.idx));
            *span = (span.0.min(p.idx), span.1.max(p.idx));
        }
        for (name, (first, last)) in spans {
            sqlx::query(&format!(
                "INSERT INTO point_blocks \
                 (execution_id, name, block, n, total, lo, hi, idx, step, wall_time) \
                 SELECT execution_id, name, idx / {BLOCK}, COUNT(*), SUM(value), MIN(value), \
                 MAX(value), MIN(idx), MIN(step), MIN(wall_time) FROM points \
                 WHERE execution_id = $1 AND name = $2 AND idx >= $3 AND idx < $4 \
                 GROUP BY execution_id, name, idx / {BLOCK} \
                 ON CONFLICT (execution_id, name, block) DO UPDATE SET n = excluded.n, \
                 total = excluded.total, lo = excluded.lo, hi = excluded.hi, idx = excluded.idx, \
                 step = excluded.step, wall_time = excluded.wall_time"
            ))
            .bind(execution)
            .bind(name)
            .bind(first / BLOCK * BLOCK)
            .bind((last / BLOCK + 1) * BLOCK)
            .execute(&mut *tx)
            .await?;
        }
        insert_rows(
            self.dialect,
            &mut tx,
            "INSERT INTO events (execution_id, seq, pos, body) VALUES ",
            "",
            batch
                .events
                .iter()
                .enumerate()
                .map(|(k, e)| {
                    vec![
                        Arg::Int(execution),
                        Arg::Int(batch.seq),
                        Arg::Int(k as i64),
                        Arg::Text(e.to_string()),
                    ]
                })
                .collect(),
        )
        .await?;
        tx.commit().await?;
        Ok(true)
    }

    /// Ends an attempt.
    pub async fn finish(&self, job: i64, finish: &Finish) -> Result<polab_api::Job> {
        let (job_state, execution_state) = match finish.outcome {
            Outcome::Succeeded => (JobState::Succeeded, ExecutionState::Succeeded),
            Outcome::Failed => (JobState::Failed, ExecutionState::Failed),
            Outcome::Released => (JobState::Queued, ExecutionState::Released),
            Outcome::Cancelled => (JobState::Cancelled, ExecutionState::Cancelled),
        };
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        let execution = Self::leased_execution(&mut tx, job, finish.attempt).await?;
        sqlx::query(
            "UPDATE jobs SET state = $2, error = $3, worker = NULL, lease_until = NULL, \
             updated_at = $4 WHERE id = $1",
        )
        .bind(job)
        .bind(job_state.as_str())
        .bind(finish.error.clone())
        .bind(now)
        .execute(&mut *tx)
        .await?;
        sqlx::query("UPDATE executions SET state = $2, error = $3, ended_at = $4 WHERE id = $1")
            .bind(execution)
            .bind(execution_state.as_str())
            .bind(finish.error.clone())
            .bind(now)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        self.job(job).await
    }

    /// Appends the WHERE clause of a filter over executions `e`.
    fn push_conditions(conditions: &mut Sql, filter: &ExecutionFilter) {
        conditions.push(" WHERE 1 = 1");
        if let Some(id) = filter.id {
            conditions.push(" AND e.id = ").bind(id);
        }
        if let Some(id) = filter.experiment {
            conditions.push(" AND e.experiment_id = ").bind(id);
        }
        if let Some(env) = &filter.env {
            conditions.push(" AND e.env = ").bind(env.as_str());
        }
        if let Some(encoder) = &filter.encoder {
            conditions.push(" AND e.encoder = ").bind(encoder.as_str());
        }
        if let Some(state) = filter.state {
            conditions.push(" AND e.state = ").bind(state.as_str());
        }
        if let Some(tag) = &filter.tag {
            conditions
                .push(" AND EXISTS (SELECT 1 FROM experiment_tags t WHERE t.experiment_id = e.experiment_id AND t.tag = ")
                .bind(tag.as_str())
                .push(")");
        }
        for (path, value) in &filter.params {
            conditions
                .push(" AND EXISTS (SELECT 1 FROM job_params p WHERE p.job_id = e.job_id AND p.path = ")
                .bind(path.as_str())
                .push(" AND p.value = ")
                .bind(canonical(value))
                .push(")");
        }
    }

    /// Executions matching a filter, sorted and paged.
    pub async fn executions(&self, filter: &ExecutionFilter) -> Result<Page<Execution>> {
        let sort = filter.sort.as_deref().unwrap_or("-id");
        let (column, descending) = match sort.strip_prefix('-') {
            Some(column) => (column, true),
            None => (sort, false),
        };
        if ![
            "id",
            "started_at",
            "ended_at",
            "env",
            "encoder",
            "seed",
            "state",
            "attempt",
        ]
        .contains(&column)
        {
            return Err(StoreError::Invalid(format!("cannot sort by `{column}`")));
        }
        let limit = filter.limit.unwrap_or(100);
        if limit > 1000 {
            return Err(StoreError::Invalid("`limit` may be at most 1000".into()));
        }
        let direction = if descending { "DESC" } else { "ASC" };
        let mut count = Sql::new(self.dialect, "SELECT COUNT(*) AS n FROM executions e");
        Self::push_conditions(&mut count, filter);
        let total = count
            .query()
            .fetch_one(&self.pool)
            .await?
            .try_get::<i64, _>("n")? as u64;
        let mut select = Sql::new(
            self.dialect,
            &format!("SELECT {EXECUTION_COLUMNS} FROM executions e JOIN jobs j ON j.id = e.job_id"),
        );
        Self::push_conditions(&mut select, filter);
        select.push(&format!(
            " ORDER BY e.{column} {direction}, e.id {direction} LIMIT "
        ));
        select
            .bind(limit as i64)
            .push(" OFFSET ")
            .bind(filter.offset.unwrap_or(0) as i64);
        let items = select
            .query()
            .fetch_all(&self.pool)
            .await?
            .iter()
            .map(execution)
            .collect::<Result<_>>()?;
        Ok(Page { total, items })
    }

    /// The settings that vary among the filtered executions, the seed aside: the default
    /// grouping, which collapses seeds.
    pub async fn varying_settings(&self, filter: &ExecutionFilter) -> Result<Vec<String>> {
        let mut sql = Sql::new(
            self.dialect,
            "SELECT p.path FROM job_params p WHERE p.job_id IN (SELECT e.job_id FROM executions e",
        );
        Self::push_conditions(&mut sql, filter);
        sql.push(") GROUP BY p.path HAVING COUNT(DISTINCT p.value) > 1 ORDER BY p.path");
        let mut paths = Vec::new();
        for row in sql.query().fetch_all(&self.pool).await? {
            let path: String = row.try_get("path")?;
            if path != polab_api::SEED_PATH {
                paths.push(path);
            }
        }
        Ok(paths)
    }

    /// A metric aggregated over the filtered executions, per group and x, in the database:
    /// each execution's points are averaged per x (or per bucket of x), then mean, sample
    /// std, min, max and count are taken over the group's executions.
    pub async fn aggregate(
        &self,
        filter: &ExecutionFilter,
        aggregation: &polab_api::Aggregation,
    ) -> Result<Vec<polab_api::GroupSeries>> {
        use polab_api::XAxis;
        let group_by = match &aggregation.group_by {
            Some(paths) => paths.clone(),
            None => self.varying_settings(filter).await?,
        };
        let mut sql = self.grouped_selection(filter, &group_by);
        let use_blocks = match aggregation.buckets {
            None => false,
            Some(0) => return Err(StoreError::Invalid("`buckets` must be at least 1".into())),
            Some(buckets) => {
                let (blocks, runs) = self.block_count(filter, &aggregation.metric).await?;
                blocks >= runs * buckets as i64 * BLOCKS_PER_BUCKET
            }
        };
        // `raw`: one row per point, or per block of points, with its x, count, sum and extremes.
        if use_blocks {
            let x = match aggregation.x {
                XAxis::Step => "b.step",
                XAxis::Index => "b.idx",
                XAxis::WallTime => "b.wall_time",
                XAxis::Episode => {
                    "CAST(SUM(b.n) OVER (PARTITION BY b.execution_id ORDER BY b.block) - b.n AS BIGINT)"
                }
            };
            sql.push(", raw AS (SELECT sel.grp AS grp, b.execution_id AS eid, ")
                .push(x)
                .push(
                    " AS x, b.n AS n, b.total AS total, b.lo AS lo, b.hi AS hi \
                       FROM point_blocks b JOIN sel ON b.execution_id = sel.eid WHERE b.name = ",
                );
        } else {
            let x = match aggregation.x {
                XAxis::Step => "p.step",
                XAxis::Index => "p.idx",
                XAxis::WallTime => "p.wall_time",
                XAxis::Episode => {
                    "ROW_NUMBER() OVER (PARTITION BY p.execution_id ORDER BY p.idx) - 1"
                }
            };
            sql.push(", raw AS (SELECT sel.grp AS grp, p.execution_id AS eid, ")
                .push(x)
                .push(
                    " AS x, 1 AS n, p.value AS total, p.value AS lo, p.value AS hi \
                       FROM points p JOIN sel ON p.execution_id = sel.eid WHERE p.name = ",
                );
        }
        sql.bind(aggregation.metric.as_str()).push(")");
        let x = match aggregation.buckets {
            None => "x".to_owned(),
            Some(buckets) => {
                // Equal buckets over [0, max x]; a hair wider than max / buckets so that the
                // largest x falls in the last bucket, not one past it.
                let width = format!(
                    "(SELECT CASE WHEN MAX(x) > 0 \
                     THEN CAST(MAX(x) AS DOUBLE PRECISION) * 1.000001 / {buckets} ELSE 1.0 END FROM raw)"
                );
                self.dialect.bucket("x", &width)
            }
        };
        sql.push(&format!(
            ", per_run AS (SELECT grp, eid, {x} AS bx, MIN(x) AS x0, SUM(total) / SUM(n) AS mean, \
             MIN(lo) AS lo, MAX(hi) AS hi FROM raw GROUP BY grp, eid, bx) \
             SELECT grp, CAST(MIN(x0) AS DOUBLE PRECISION) AS x, AVG(mean) AS mean, \
             SUM(mean * mean) AS sq, MIN(lo) AS lo, MAX(hi) AS hi, COUNT(*) AS n \
             FROM per_run GROUP BY grp, bx ORDER BY grp, bx"
        ));
        let mut groups: Vec<polab_api::GroupSeries> = Vec::new();
        let mut last_key = None;
        for row in sql.query().fetch_all(&self.pool).await? {
            let grp: String = row.try_get("grp")?;
            if last_key.as_ref() != Some(&grp) {
                groups.push(polab_api::GroupSeries {
                    key: group_key(&group_by, &grp)?,
                    ..Default::default()
                });
                last_key = Some(grp);
            }
            let g = groups
                .last_mut()
                .ok_or_else(|| StoreError::Corrupt("no group".into()))?;
            let n = row.try_get::<i64, _>("n")? as u64;
            let mean: f64 = row.try_get("mean")?;
            let sq: f64 = row.try_get("sq")?;
            let var = if n > 1 {
                ((sq - n as f64 * mean * mean) / (n - 1) as f64).max(0.0)
            } else {
                0.0
            };
            g.x.push(row.try_get("x")?);
            g.mean.push(mean);
            g.std.push(var.sqrt());
            g.min.push(row.try_get("lo")?);
            g.max.push(row.try_get("hi")?);
            g.count.push(n);
            g.executions = g.executions.max(n);
        }
        groups.sort_by(|a, b| key_order(&a.key, &b.key));
        Ok(groups)
    }

    /// `WITH sel AS (...)`: the filtered executions (`eid`) with their group's key (`grp`), a
    /// JSON array of their canonical values of the `group_by` paths.
    fn grouped_selection(&self, filter: &ExecutionFilter, group_by: &[String]) -> Sql {
        let mut sql = Sql::new(self.dialect, "WITH sel AS (SELECT e.id AS eid, ");
        if group_by.is_empty() {
            sql.push("'[]'");
        } else {
            sql.push("'[' || ");
            for (k, path) in group_by.iter().enumerate() {
                if k > 0 {
                    sql.push(" || ',' || ");
                }
                sql.push("COALESCE((SELECT jp.value FROM job_params jp WHERE jp.job_id = e.job_id AND jp.path = ")
                    .bind(path.as_str())
                    .push("), 'null')");
            }
            sql.push(" || ']'");
        }
        sql.push(" AS grp FROM executions e");
        Self::push_conditions(&mut sql, filter);
        sql.push(")");
        sql
    }

    /// The figures of a summary table for each filtered execution, by group: the last point
    /// of each of `last`, the mean over the run of each of `mean` (keyed `NAME` both), and
    /// `wall_time`, the wall time of the last point of `last[0]`. Groups come in key order.
    pub async fn summaries(
        &self,
        filter: &ExecutionFilter,
        group_by: &[String],
        last: &[&str],
        mean: &[&str],
    ) -> Result<Vec<GroupFigures>> {
        let names = |sql: &mut Sql, column: &str, names: &[&str]| {
            sql.push(&format!(" AND {column} IN ("));
            for (k, name) in names.iter().enumerate() {
                if k > 0 {
                    sql.push(", ");
                }
                sql.bind(*name);
            }
            sql.push(")");
        };
        // Every execution of the selection has a row, so that one with no figures still counts.
        let mut sql = self.grouped_selection(filter, group_by);
        sql.push(
            " SELECT sel.grp AS grp, sel.eid AS eid, p.name AS name, p.value AS value, \
                  p.wall_time AS wall_time FROM sel LEFT JOIN points p ON p.execution_id = sel.eid",
        );
        names(&mut sql, "p.name", last);
        sql.push(
            " AND p.idx = (SELECT MAX(q.idx) FROM points q \
                  WHERE q.execution_id = p.execution_id AND q.name = p.name)",
        );
        sql.push(
            " UNION ALL SELECT sel.grp, sel.eid, b.name, SUM(b.total) / SUM(b.n), 0.0 \
                  FROM sel JOIN point_blocks b ON b.execution_id = sel.eid WHERE 1 = 1",
        );
        names(&mut sql, "b.name", mean);
        sql.push(" GROUP BY sel.grp, sel.eid, b.name ORDER BY 1, 2");
        let mut groups: Vec<GroupFigures> = Vec::new();
        let mut last_seen: Option<(String, i64)> = None;
        let mut last_group: Option<String> = None;
        for row in sql.query().fetch_all(&self.pool).await? {
            let grp: String = row.try_get("grp")?;
            let eid: i64 = row.try_get("eid")?;
            if last_group.as_ref() != Some(&grp) {
                groups.push(GroupFigures {
                    key: group_key(group_by, &grp)?,
                    runs: Vec::new(),
                });
                last_group = Some(grp.clone());
            }
            let runs = &mut groups
                .last_mut()
                .ok_or_else(|| StoreError::Corrupt("no group".into()))?
                .runs;
            if last_seen != Some((grp.clone(), eid)) {
                runs.push(BTreeMap::new());
                last_seen = Some((grp, eid));
            }
            let figures = runs
                .last_mut()
                .ok_or_else(|| StoreError::Corrupt("no execution".into()))?;
            let Some(name) = row.try_get::<Option<String>, _>("name")? else {
                continue;
            };
            if name == last[0] {
                figures.insert("wall_time".into(), row.try_get("wall_time")?);
            }
            figures.insert(name, row.try_get("value")?);
        }
        groups.sort_by(|a, b| key_order(&a.key, &b.key));
        Ok(groups)
    }

    /// The metric names that the filtered executions hold, in order.
    pub async fn metric_names(&self, filter: &ExecutionFilter) -> Result<Vec<String>> {
        let mut sql = Sql::new(
            self.dialect,
            "SELECT DISTINCT b.name AS name FROM point_blocks b \
             WHERE b.execution_id IN (SELECT e.id FROM executions e",
        );
        Self::push_conditions(&mut sql, filter);
        sql.push(") ORDER BY b.name");
        sql.query()
            .fetch_all(&self.pool)
            .await?
            .iter()
            .map(|r| Ok(r.try_get("name")?))
            .collect()
    }

    /// The values that the filtered executions' configurations hold at `path`.
    pub async fn setting_values(&self, filter: &ExecutionFilter, path: &str) -> Result<Vec<Value>> {
        let mut sql = Sql::new(
            self.dialect,
            "SELECT DISTINCT p.value AS value FROM job_params p WHERE p.path = ",
        );
        sql.bind(path)
            .push(" AND p.job_id IN (SELECT e.job_id FROM executions e");
        Self::push_conditions(&mut sql, filter);
        sql.push(") ORDER BY p.value");
        sql.query()
            .fetch_all(&self.pool)
            .await?
            .iter()
            .map(|r| json(&r.try_get::<String, _>("value")?))
            .collect()
    }

    /// The blocks of `metric` that the filtered executions hold, and how many executions hold
    /// any.
    async fn block_count(&self, filter: &ExecutionFilter, metric: &str) -> Result<(i64, i64)> {
        let mut sql = Sql::new(
            self.dialect,
            "SELECT COUNT(*) AS blocks, COUNT(DISTINCT b.execution_id) AS runs \
             FROM point_blocks b WHERE b.name = ",
        );
        sql.bind(metric)
            .push(" AND b.execution_id IN (SELECT e.id FROM executions e");
        Self::push_conditions(&mut sql, filter);
        let row = sql.push(")").query().fetch_one(&self.pool).await?;
        Ok((row.try_get("blocks")?, row.try_get("runs")?))
    }

    /// One execution with its configuration and the series it holds.
    pub async fn execution(&self, id: i64) -> Result<ExecutionDetail> {
        let row = sqlx::query(&format!(
            "SELECT {EXECUTION_COLUMNS}, j.config FROM executions e JOIN jobs j ON j.id = e.job_id \
             WHERE e.id = $1"
        ))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::NotFound(format!("no execution {id}")))?;
        let series = sqlx::query(
            "SELECT name, CAST(SUM(n) AS BIGINT) AS n FROM point_blocks WHERE execution_id = $1 \
             GROUP BY name ORDER BY name",
        )
        .bind(id)
        .fetch_all(&self.pool)
        .await?
        .iter()
        .map(|r| {
            Ok(SeriesInfo {
                name: r.try_get("name")?,
                points: r.try_get::<i64, _>("n")? as u64,
            })
        })
        .collect::<Result<_>>()?;
        Ok(ExecutionDetail {
            execution: execution(&row)?,
            config: json(&row.try_get::<String, _>("config")?)?,
            series,
        })
    }

    /// One metric series of an execution, in order.
    pub async fn series(&self, execution: i64, name: &str) -> Result<Series> {
        let rows = sqlx::query(
            "SELECT idx, step, wall_time, value FROM points \
             WHERE execution_id = $1 AND name = $2 ORDER BY idx",
        )
        .bind(execution)
        .bind(name)
        .fetch_all(&self.pool)
        .await?;
        if rows.is_empty() {
            self.execution(execution).await?;
        }
        let mut series = Series {
            name: name.to_owned(),
            ..Series::default()
        };
        for row in rows {
            series.idx.push(row.try_get("idx")?);
            series.step.push(row.try_get("step")?);
            series.wall_time.push(row.try_get("wall_time")?);
            series.value.push(row.try_get("value")?);
        }
        Ok(series)
    }

    /// The run events of an execution, in order.
    pub async fn events(&self, execution: i64) -> Result<Vec<RunEvent>> {
        self.execution(execution).await?;
        sqlx::query("SELECT seq, body FROM events WHERE execution_id = $1 ORDER BY seq, pos")
            .bind(execution)
            .fetch_all(&self.pool)
            .await?
            .iter()
            .map(|r| {
                Ok(RunEvent {
                    seq: r.try_get("seq")?,
                    body: json(&r.try_get::<String, _>("body")?)?,
                })
            })
            .collect()
    }

    /// Stores a token by its hash.
    pub async fn create_token(&self, hash: &str, role: Role, name: &str) -> Result<i64> {
        Ok(sqlx::query(
            "INSERT INTO tokens (hash, role, name, created_at) VALUES ($1, $2, $3, $4) RETURNING id",
        )
        .bind(hash)
        .bind(role.as_str())
        .bind(name)
        .bind(now_ms())
        .fetch_one(&self.pool)
        .await?
        .try_get("id")?)
    }

    /// The role of the token with this hash, if there is one.
    pub async fn token_role(&self, hash: &str) -> Result<Option<Role>> {
        sqlx::query("SELECT role FROM tokens WHERE hash = $1")
            .bind(hash)
            .fetch_optional(&self.pool)
            .await?
            .map(|row| parse(&row.try_get::<String, _>("role")?))
            .transpose()
    }
}
