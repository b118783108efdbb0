//! The REST API of polab's experiment platform: the request and response types that the server,
//! the runner workers and the CLI share, and [`Client`], a typed client of it.
//!
//! Times are Unix times in milliseconds. Training configurations travel as JSON objects (a
//! `TrainConfig` of polab-agents), so that this crate and the server need no learner to pass
//! them on; the server checks them through the validator it is given.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use utoipa::ToSchema;

mod artifacts;
mod client;
mod ids;
pub mod metrics;
mod query;
mod search;
mod spec;
mod whole;

pub use artifacts::{
    Artifact, ArtifactKind, ArtifactQuery, ArtifactUpload, PolicyQuery, SHA256_HEADER,
};
pub use client::{Client, ClientError};
pub use ids::{ArtifactId, ExecutionId, ExperimentId, JobId, Token, TokenId};
pub use query::{AggregateQuery, ChartQuery, ExecutionQuery, TableQuery};
pub use search::{Comparison, METRIC_PREFIX, MetricFilter, MetricSpec, SortKey, Summary};
pub use spec::{
    COST_LIMIT_PATH, ENCODER_PATH, ENV_PATH, JobSpec, SEED_PATH, VARIANT_PATH, flatten, set_path,
};

/// The header-free error body of every 4xx and 5xx answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ErrorBody {
    /// What went wrong, for a person.
    pub error: String,
}

/// An experiment as submitted: a base training configuration, a grid of hyperparameters and
/// seeds. It expands into one job per grid point and seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ExperimentSpec {
    /// A name for people: not blank (some character outside `char::is_whitespace`).
    #[schema(
        pattern = r"[^\t\n\v\f\r \u0085\u00a0\u1680\u2000-\u200a\u2028\u2029\u202f\u205f\u3000]"
    )]
    pub name: String,
    /// Free labels to filter executions by.
    #[serde(default)]
    pub tags: Vec<String>,
    /// The base training configuration (a polab-agents `TrainConfig`; omitted fields take their
    /// defaults).
    #[serde(default = "empty_object")]
    #[schema(value_type = Object)]
    pub config: Value,
    /// Hyperparameters to vary: a dotted path into `config` (such as `agent.cost_limit`) and the
    /// values it takes. Every combination becomes a job.
    #[serde(default)]
    #[schema(schema_with = spec::grid_schema)]
    pub grid: BTreeMap<String, Vec<Value>>,
    /// Named sets of settings, run as one more dimension of the grid: each job takes one
    /// variant's settings and records its name as the `variant` setting. A table of
    /// architectures (MLP, GRU, SA(4), ...) is a list, not a product.
    #[serde(default)]
    pub variants: Vec<Variant>,
    /// Seeds: each grid point runs once per seed; each at most once.
    #[serde(default = "default_seeds", deserialize_with = "whole::many")]
    #[schema(schema_with = spec::seeds_schema)]
    pub seeds: Vec<u64>,
    /// Higher runs first; equal priorities run in submission order.
    #[serde(default, deserialize_with = "whole::one")]
    pub priority: i64,
    /// How many leases of a job may expire (a worker that vanished) before it fails.
    #[serde(default = "default_max_attempts", deserialize_with = "whole::one")]
    #[schema(minimum = 1, maximum = 4294967295_i64, format = Int64)]
    pub max_attempts: u32,
    /// Only workers running this image may take the jobs.
    #[serde(default)]
    pub image: Option<String>,
    /// Only workers of this code version (git commit) may take the jobs.
    #[serde(default)]
    pub version: Option<String>,
    /// A program to run instead of polab's agent, with its arguments (`["python", "train.py"]`):
    /// the worker starts it with the job's configuration, which is then free-form (any table of
    /// the program's hyperparameters).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(min_items = 1)]
    pub command: Option<Vec<String>>,
}

/// One entry of [`ExperimentSpec::variants`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Variant {
    /// Its name, the value of the jobs' `variant` setting: not blank, unique in the experiment.
    pub name: String,
    /// Dotted paths into `config` and the value each takes in this variant.
    #[schema(value_type = Object)]
    pub set: BTreeMap<String, Value>,
}

fn empty_object() -> Value {
    Value::Object(Map::new())
}

fn default_seeds() -> Vec<u64> {
    vec![0]
}

fn default_max_attempts() -> u32 {
    3
}

/// The state of a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobState {
    /// Waiting for a worker.
    Queued,
    /// Leased to a worker.
    Running,
    /// Trained to the end.
    Succeeded,
    /// Failed for good (an error, or too many expired leases).
    Failed,
    /// Cancelled by a user.
    Cancelled,
}

/// The state of an execution (one attempt at a job).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ExecutionState {
    /// A worker holds the lease.
    Running,
    /// Trained to the end.
    Succeeded,
    /// Stopped by an error.
    Failed,
    /// The lease expired: the worker vanished.
    Lost,
    /// The worker handed the job back (it was stopping, for example a preempted VM).
    Released,
    /// Stopped because its experiment was cancelled.
    Cancelled,
}

macro_rules! text_enum {
    ($ty:ty { $($variant:ident => $text:literal),* $(,)? }) => {
        impl $ty {
            /// Every value, in order.
            pub const ALL: &[Self] = &[$(Self::$variant),*];

            /// The name stored and sent for this value.
            pub fn as_str(self) -> &'static str {
                match self { $(Self::$variant => $text),* }
            }
        }
        impl std::str::FromStr for $ty {
            type Err = String;
            fn from_str(s: &str) -> Result<Self, String> {
                match s {
                    $($text => Ok(Self::$variant),)*
                    _ => Err(format!(
                        "unknown {} `{s}`, expected one of: {}",
                        stringify!($ty),
                        [$($text),*].join(", ")
                    )),
                }
            }
        }
    };
}

mod report;

pub use report::{
    Band, CHART_BUCKETS, Cell, Chart, ChartStyle, Column, Format, Row, SummaryTable, TableRequest,
    group_label, mean_and_spread,
};

/// Comma-separated setting paths (`group_by=a,b`); empty yields none.
fn split_paths(v: &str) -> Vec<String> {
    v.split(',')
        .filter(|p| !p.is_empty())
        .map(str::to_owned)
        .collect()
}

text_enum!(JobState { Queued => "queued", Running => "running", Succeeded => "succeeded",
    Failed => "failed", Cancelled => "cancelled" });
text_enum!(ExecutionState { Running => "running", Succeeded => "succeeded", Failed => "failed",
    Lost => "lost", Released => "released", Cancelled => "cancelled" });
text_enum!(Role { Worker => "worker", Submitter => "submitter", Admin => "admin" });

/// An experiment and how far its jobs have come.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Experiment {
    /// Its id.
    pub id: ExperimentId,
    /// Its name.
    pub name: String,
    /// Its labels.
    pub tags: Vec<String>,
    /// When it was submitted.
    pub created_at: i64,
    /// The spec it was submitted with.
    pub spec: ExperimentSpec,
    /// Jobs per state.
    pub jobs: JobCounts,
}

/// How many jobs are in each state.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct JobCounts {
    /// Waiting for a worker.
    pub queued: u64,
    /// Leased to a worker.
    pub running: u64,
    /// Done.
    pub succeeded: u64,
    /// Failed for good.
    pub failed: u64,
    /// Cancelled.
    pub cancelled: u64,
}

impl JobCounts {
    /// All jobs.
    pub fn total(&self) -> u64 {
        self.queued + self.running + self.succeeded + self.failed + self.cancelled
    }

    /// Whether every job has come to an end.
    pub fn finished(&self) -> bool {
        self.queued + self.running == 0
    }

    /// Adds `n` jobs in `state`.
    pub fn add(&mut self, state: JobState, n: u64) {
        *match state {
            JobState::Queued => &mut self.queued,
            JobState::Running => &mut self.running,
            JobState::Succeeded => &mut self.succeeded,
            JobState::Failed => &mut self.failed,
            JobState::Cancelled => &mut self.cancelled,
        } += n;
    }
}

/// One job: a grid point and seed of an experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Job {
    /// Its id.
    pub id: JobId,
    /// The experiment it belongs to.
    pub experiment_id: ExperimentId,
    /// Its state.
    pub state: JobState,
    /// Claims so far; the current or last execution's attempt number.
    pub attempt: u32,
    /// The grid point and seed (dotted paths to values).
    #[schema(value_type = Object)]
    pub params: Map<String, Value>,
    /// Environment id.
    pub env: String,
    /// Encoder kind.
    pub encoder: String,
    /// Seed.
    pub seed: u64,
    /// The last error, if it failed.
    pub error: Option<String>,
}

/// What a worker says when it asks for a job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ClaimRequest {
    /// The worker's name, unique among the workers (host and slot, say): not blank.
    #[schema(
        pattern = r"[^\t\n\v\f\r \u0085\u00a0\u1680\u2000-\u200a\u2028\u2029\u202f\u205f\u3000]"
    )]
    pub worker: String,
    /// The worker's code version (git commit).
    pub version: String,
    /// The image the worker runs in, if any.
    #[serde(default)]
    pub image: Option<String>,
    /// Whether the worker runs jobs that give a `command` (else it leaves them to others).
    #[serde(default = "yes")]
    pub commands: bool,
}

fn yes() -> bool {
    true
}

/// A job leased to a worker.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Claim {
    /// The job.
    pub job_id: JobId,
    /// The attempt this lease is for: every later call about the job names it.
    pub attempt: u32,
    /// The execution that records this attempt.
    pub execution_id: ExecutionId,
    /// The resolved training configuration (a command's: as submitted).
    #[schema(value_type = Object)]
    pub config: Value,
    /// The lease runs out this many seconds after the claim or the last heartbeat.
    pub lease_seconds: f64,
    /// The program to run, for a job that gives one; none: polab's agent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command: Option<Vec<String>>,
    /// A token valid only for this attempt while it runs, for the program to report with: it
    /// may upload this attempt's batches, renew its lease and end it, and nothing else.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<String>)]
    pub token: Option<Token>,
}

/// A run started outside the queue (a script logging through polab's Python package): an
/// experiment of one job, leased at once to the caller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RunRequest {
    /// A name for people: not blank.
    #[schema(
        pattern = r"[^\t\n\v\f\r \u0085\u00a0\u1680\u2000-\u200a\u2028\u2029\u202f\u205f\u3000]"
    )]
    pub name: String,
    /// Free labels to filter executions by.
    #[serde(default)]
    pub tags: Vec<String>,
    /// The run's hyperparameters: any table, filtered and grouped by as a job's configuration.
    #[serde(default = "empty_object")]
    #[schema(value_type = Object)]
    pub config: Value,
    /// The run's seed.
    #[serde(default, deserialize_with = "whole::one")]
    #[schema(minimum = 0, maximum = 9223372036854775807_i64, format = Int64)]
    pub seed: u64,
}

/// A run started: its ids and the attempt's lease, with the token to report it with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RunStarted {
    /// The experiment that holds the run.
    pub experiment_id: ExperimentId,
    /// The run's job: heartbeats, batches and the end go to it.
    pub job_id: JobId,
    /// The execution that records it.
    pub execution_id: ExecutionId,
    /// The attempt every later call names.
    pub attempt: u32,
    /// The lease runs out this many seconds after the start or the last heartbeat; a run whose
    /// lease runs out fails (nothing runs it again).
    pub lease_seconds: f64,
    /// The attempt's token: it may upload the run's batches, renew its lease and end it.
    #[schema(value_type = String)]
    pub token: Token,
}

/// The answer to a claim: a job, or none when the queue holds nothing for this worker.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ClaimResponse {
    /// The leased job.
    pub claim: Option<Claim>,
}

/// A worker's sign of life for the job it runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Heartbeat {
    /// The attempt the worker holds.
    #[serde(deserialize_with = "whole::one")]
    #[schema(maximum = 4294967295_i64, format = Int64)]
    pub attempt: u32,
}

/// The answer to a heartbeat.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct HeartbeatResponse {
    /// The job was cancelled: stop it and report `cancelled`.
    pub cancel: bool,
    /// The renewed lease's length.
    pub lease_seconds: f64,
}

/// One metric value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Point {
    /// The series, such as `test/return` or `train/episode_return`.
    #[schema(min_length = 1)]
    pub name: String,
    /// The position in its series (the epoch, or the episode number): a series holds each once.
    #[serde(deserialize_with = "whole::one")]
    #[schema(minimum = 0)]
    pub idx: i64,
    /// Environment steps when it was measured.
    #[serde(deserialize_with = "whole::one")]
    pub step: i64,
    /// Seconds of training when it was measured.
    pub wall_time: f64,
    /// The value; must be finite.
    pub value: f64,
}

/// A batch of metrics from a worker. Batches of an attempt are numbered from 0; a batch sent
/// again (its answer was lost) is stored once.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Batch {
    /// The attempt the worker holds.
    #[serde(deserialize_with = "whole::one")]
    #[schema(maximum = 4294967295_i64, format = Int64)]
    pub attempt: u32,
    /// The batch's number within the attempt.
    #[serde(deserialize_with = "whole::one")]
    #[schema(minimum = 0)]
    pub seq: i64,
    /// Metric values.
    #[serde(default)]
    pub points: Vec<Point>,
    /// Run events (start, checkpoints, end): JSON objects from the runner, stored as sent.
    #[serde(default)]
    #[schema(value_type = Vec<Value>)]
    pub events: Vec<Value>,
}

/// The answer to a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct BatchResponse {
    /// False when the batch had been stored before (a resend).
    pub stored: bool,
}

/// How an attempt ended, from the worker.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    /// Trained to the end.
    Succeeded,
    /// Stopped by an error: the job fails.
    Failed,
    /// Handed back unfinished: the job is queued again.
    Released,
    /// Stopped after a cancel.
    Cancelled,
}

/// The end of an attempt.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Finish {
    /// The attempt the worker holds.
    #[serde(deserialize_with = "whole::one")]
    #[schema(maximum = 4294967295_i64, format = Int64)]
    pub attempt: u32,
    /// How it ended.
    pub outcome: Outcome,
    /// The error, when it failed.
    #[serde(default)]
    pub error: Option<String>,
}

/// One execution: an attempt at a job, with what ran it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Execution {
    /// Its id.
    pub id: ExecutionId,
    /// The job.
    pub job_id: JobId,
    /// The experiment.
    pub experiment_id: ExperimentId,
    /// The attempt number.
    pub attempt: u32,
    /// Its state.
    pub state: ExecutionState,
    /// The worker that ran it.
    pub worker: String,
    /// The worker's code version.
    pub version: String,
    /// The worker's image.
    pub image: Option<String>,
    /// Environment id.
    pub env: String,
    /// Encoder kind.
    pub encoder: String,
    /// Seed.
    pub seed: u64,
    /// The job's grid point and seed.
    #[schema(value_type = Object)]
    pub params: Map<String, Value>,
    /// When it started.
    pub started_at: i64,
    /// When it ended.
    pub ended_at: Option<i64>,
    /// The error, if it failed.
    pub error: Option<String>,
    /// The figures of its results that the list was asked for (`column=SPEC`), by spec; null
    /// where it has no such series. Absent when none was asked for.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub metrics: BTreeMap<String, Option<f64>>,
}

/// An execution with its resolved configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ExecutionDetail {
    /// The execution.
    #[serde(flatten)]
    pub execution: Execution,
    /// The resolved training configuration.
    #[schema(value_type = Object)]
    pub config: Value,
    /// The series it holds and their lengths.
    pub series: Vec<SeriesInfo>,
}

/// A metric series' name and length.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct SeriesInfo {
    /// The series.
    pub name: String,
    /// Points in it.
    pub points: u64,
}

/// A page of results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Page<T> {
    /// Results matching the filter, in all pages.
    pub total: u64,
    /// This page's results.
    pub items: Vec<T>,
}

/// One metric series, column by column (compact for long series).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Series {
    /// The series.
    pub name: String,
    /// Positions in the series.
    pub idx: Vec<i64>,
    /// Environment steps.
    pub step: Vec<i64>,
    /// Seconds of training.
    pub wall_time: Vec<f64>,
    /// Values.
    pub value: Vec<f64>,
}

/// A stored run event.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RunEvent {
    /// The batch it came in.
    pub seq: i64,
    /// The event, as the worker sent it.
    #[schema(value_type = Value)]
    pub body: Value,
}

/// What an API token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Claim jobs and report on them.
    Worker,
    /// Submit and cancel experiments.
    Submitter,
    /// Everything, tokens included.
    Admin,
}

impl Role {
    /// Whether a token of this role may do what `needed` may.
    pub fn allows(self, needed: Role) -> bool {
        self == Role::Admin || self == needed
    }
}

/// A request for a new API token.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TokenRequest {
    /// What it may do.
    pub role: Role,
    /// A name for people (who or what holds it).
    #[serde(default)]
    pub name: String,
}

/// A new API token. The secret is shown once: the server keeps only its hash.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct NewToken {
    /// Its id.
    pub id: TokenId,
    /// What it may do.
    pub role: Role,
    /// The secret, for `Authorization: Bearer ...`.
    pub token: Token,
}

/// The server's version and settings a client may need.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Health {
    /// `ok`.
    pub status: String,
    /// The server's version.
    pub version: String,
    /// The store: `postgres` or `sqlite`.
    pub database: String,
}

/// The keys executions sort by (`-` in front for descending).
pub const SORT_KEYS: &[&str] = &[
    "id",
    "started_at",
    "ended_at",
    "env",
    "encoder",
    "seed",
    "state",
    "attempt",
];

/// The largest page of executions.
pub const MAX_PAGE: u64 = 1000;

/// Filters of the executions list, as query parameters. Hyperparameters filter as
/// `param.PATH=VALUE` (for example `param.agent.cost_limit=20`), where VALUE is JSON or a bare
/// string.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ExecutionFilter {
    /// Only this execution.
    pub id: Option<ExecutionId>,
    /// Only this experiment's.
    pub experiment: Option<ExperimentId>,
    /// Only this environment id.
    pub env: Option<String>,
    /// Only this encoder kind.
    pub encoder: Option<String>,
    /// Only this state.
    pub state: Option<ExecutionState>,
    /// Only executions whose experiment has this tag.
    pub tag: Option<String>,
    /// Dotted hyperparameter paths and the JSON value each must have.
    pub params: Vec<(String, Value)>,
    /// Comparisons that a figure of the results must pass (`metric.SPEC OP NUMBER`).
    pub metrics: Vec<MetricFilter>,
    /// Sort key (one of [`SORT_KEYS`] or `metric.SPEC`), `-` in front for descending; `-id`
    /// when absent.
    pub sort: Option<String>,
    /// Figures of the results that the executions list shows beside each execution
    /// (`column=SPEC`, repeated).
    pub columns: Vec<MetricSpec>,
    /// Page size (at most 1000; 100 when absent).
    pub limit: Option<u64>,
    /// Results to skip.
    pub offset: Option<u64>,
}

/// The words of the API that a client lists for people: states, sort keys and the metrics
/// polab's runner records (`GET /api/vocabulary`), so that the web page names none of them
/// itself.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Vocabulary {
    /// Every job state.
    pub job_states: &'static [JobState],
    /// Every execution state.
    pub execution_states: &'static [ExecutionState],
    /// The keys executions sort by.
    pub sort_keys: &'static [&'static str],
    /// Every metric polab's runner records.
    pub metrics: &'static [metrics::Metric],
    /// The metrics an execution's overview shows first, of those it has.
    pub overview: [&'static str; 6],
}

impl Vocabulary {
    /// This version's vocabulary.
    pub const CURRENT: Self = Self {
        job_states: JobState::ALL,
        execution_states: ExecutionState::ALL,
        sort_keys: SORT_KEYS,
        metrics: &metrics::ALL,
        overview: metrics::OVERVIEW,
    };
}

impl ExecutionFilter {
    /// The filter as query pairs.
    pub fn to_query(&self) -> Vec<(String, String)> {
        let mut q = Vec::new();
        let mut put = |k: &str, v: Option<String>| {
            if let Some(v) = v {
                q.push((k.to_owned(), v));
            }
        };
        put("id", self.id.map(|v| v.to_string()));
        put("experiment", self.experiment.map(|v| v.to_string()));
        put("env", self.env.clone());
        put("encoder", self.encoder.clone());
        put("state", self.state.map(|s| s.as_str().to_owned()));
        put("tag", self.tag.clone());
        put("sort", self.sort.clone());
        put("limit", self.limit.map(|v| v.to_string()));
        put("offset", self.offset.map(|v| v.to_string()));
        for (path, value) in &self.params {
            q.push((format!("param.{path}"), value.to_string()));
        }
        q.extend(self.metrics.iter().map(MetricFilter::to_pair));
        q.extend(
            self.columns
                .iter()
                .map(|c| ("column".to_owned(), c.to_string())),
        );
        q
    }

    /// Parses query pairs, naming the first that is not understood.
    pub fn from_query(pairs: &[(String, String)]) -> Result<Self, String> {
        let mut f = Self::default();
        // Ids, offsets and limits are stored as 64-bit signed integers.
        let int = |k: &str, v: &str| {
            v.parse::<i64>()
                .ok()
                .filter(|n| *n >= 0)
                .ok_or_else(|| format!("query parameter `{k}` must be a non-negative integer"))
        };
        for (k, v) in pairs {
            match k.as_str() {
                "id" => f.id = Some(ExecutionId(int(k, v)?)),
                "experiment" => f.experiment = Some(ExperimentId(int(k, v)?)),
                "env" => f.env = Some(v.clone()),
                "encoder" => f.encoder = Some(v.clone()),
                "state" => f.state = Some(v.parse()?),
                "tag" => f.tag = Some(v.clone()),
                "sort" => {
                    SortKey::parse(v)?;
                    f.sort = Some(v.clone());
                }
                "column" => f.columns.push(v.parse()?),
                "limit" => {
                    let limit = int(k, v)? as u64;
                    if limit > MAX_PAGE {
                        return Err(format!("`limit` may be at most {MAX_PAGE}"));
                    }
                    f.limit = Some(limit);
                }
                "offset" => f.offset = Some(int(k, v)? as u64),
                _ if k.starts_with(METRIC_PREFIX) => f.metrics.push(MetricFilter::from_pair(k, v)?),
                _ => match k.strip_prefix("param.") {
                    Some(path) if !path.is_empty() => {
                        f.params.push((path.to_owned(), report::query_value(v)));
                    }
                    _ => return Err(format!("unknown query parameter `{k}`")),
                },
            }
        }
        Ok(f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn filters_round_trip_through_the_query() {
        let f = ExecutionFilter {
            experiment: Some(ExperimentId(3)),
            env: Some("POCanon16-v0".into()),
            state: Some(ExecutionState::Lost),
            params: vec![
                ("agent.cost_limit".into(), Value::from(20.0)),
                ("agent.encoder.kind".into(), Value::from("gru")),
            ],
            metrics: vec!["metric.final/test/cost<=20".parse().expect("a filter")],
            sort: Some("-metric.mean(test/return,5)".into()),
            columns: vec!["max(test/return)".parse().expect("a spec")],
            limit: Some(10),
            ..Default::default()
        };
        assert_eq!(ExecutionFilter::from_query(&f.to_query()), Ok(f));
        let bare = ExecutionFilter::from_query(&[("param.env".into(), "POSail20-v0".into())]);
        assert_eq!(
            bare.map(|f| f.params),
            Ok(vec![("env".into(), Value::from("POSail20-v0"))])
        );
        let err = ExecutionFilter::from_query(&[("colour".into(), "red".into())]);
        assert_eq!(err, Err("unknown query parameter `colour`".into()));
        assert!(ExecutionFilter::from_query(&[("state".into(), "asleep".into())]).is_err());
    }

    #[test]
    fn roles_allow_their_own_and_admin_everything() {
        assert!(Role::Admin.allows(Role::Worker));
        assert!(Role::Worker.allows(Role::Worker));
        assert!(!Role::Worker.allows(Role::Submitter));
        assert!(!Role::Submitter.allows(Role::Admin));
    }
}

/// The x axis of an aggregated series.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum XAxis {
    /// Environment steps.
    #[default]
    Step,
    /// The point's position in its series: the epoch, for per-epoch series.
    Index,
    /// Seconds of training.
    WallTime,
    /// The point's rank in its series (0, 1, ...): the episode, for per-episode series.
    Episode,
}

text_enum!(XAxis { Step => "step", Index => "index", WallTime => "wall_time", Episode => "episode" });

/// One group's series, aggregated over its executions per x.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct GroupSeries {
    /// The group's values of the group-by paths.
    #[schema(value_type = Object)]
    pub key: Map<String, Value>,
    /// Executions in the group.
    pub executions: u64,
    /// x: the smallest x of the bucket's points when downsampled.
    pub x: Vec<f64>,
    /// Mean over the executions (each execution's bucket mean first, when downsampled).
    pub mean: Vec<f64>,
    /// Sample standard deviation (n - 1) over the executions; 0 where n = 1.
    pub std: Vec<f64>,
    /// Smallest value of any execution (over the whole bucket, when downsampled).
    pub min: Vec<f64>,
    /// Largest value of any execution.
    pub max: Vec<f64>,
    /// Executions with a value at this x.
    pub count: Vec<u64>,
}

/// The most buckets an aggregation may ask for: far more than any chart draws, and few enough
/// that the store's arithmetic on them cannot overflow.
pub const MAX_BUCKETS: u64 = 1_000_000;

/// An aggregation: which series, on which x, grouped by which settings.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Aggregation {
    /// The metric series, such as `test/return`.
    pub metric: String,
    /// The x axis.
    pub x: XAxis,
    /// Dotted setting paths to group by; `None`: every setting that varies among the
    /// filtered executions except the seed (seeds collapsed).
    pub group_by: Option<Vec<String>>,
    /// Downsample to at most this many buckets of x per group.
    pub buckets: Option<u64>,
}

impl Aggregation {
    /// The aggregation as query pairs (beside the filter's).
    pub fn to_query(&self) -> Vec<(String, String)> {
        let mut q = vec![
            ("metric".to_owned(), self.metric.clone()),
            ("x".to_owned(), self.x.as_str().to_owned()),
        ];
        if let Some(paths) = &self.group_by {
            q.push(("group_by".to_owned(), paths.join(",")));
        }
        if let Some(b) = self.buckets {
            q.push(("buckets".to_owned(), b.to_string()));
        }
        q
    }

    /// Splits query pairs into an aggregation and the filter of its executions. `group_by=`
    /// (empty) groups everything together; no `group_by` collapses only the seeds.
    pub fn from_query(pairs: &[(String, String)]) -> Result<(Self, ExecutionFilter), String> {
        let mut aggregation = Self::default();
        let mut rest = Vec::new();
        for (k, v) in pairs {
            match k.as_str() {
                "metric" => aggregation.metric.clone_from(v),
                "x" => aggregation.x = v.parse()?,
                "group_by" => aggregation.group_by = Some(split_paths(v)),
                "buckets" => {
                    let buckets = v
                        .parse()
                        .ok()
                        .filter(|b| (1..=MAX_BUCKETS).contains(b))
                        .ok_or_else(|| {
                            format!(
                                "query parameter `buckets` must be an integer in [1, {MAX_BUCKETS}]"
                            )
                        })?;
                    aggregation.buckets = Some(buckets);
                }
                _ => rest.push((k.clone(), v.clone())),
            }
        }
        if aggregation.metric.is_empty() {
            return Err("query parameter `metric` is required".into());
        }
        Ok((aggregation, ExecutionFilter::from_query(&rest)?))
    }
}
