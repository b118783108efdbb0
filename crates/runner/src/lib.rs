//! polab's worker: claims jobs from a server, runs each (polab's agent, or the program the job
//! names), renews its lease, and ends the attempt; stops cleanly when told to.
//!
//! One job per slot (`concurrency` slots). An agent's job trains on its own thread while the
//! async side uploads and heartbeats ([`agent`]); metrics are buffered while the server is
//! unreachable and sent, in order and numbered, when it is back; a batch the server already
//! holds is stored once. A command's job runs its program, which reports its own metrics with
//! a token for its attempt alone ([`command`]). When the worker is told to stop (SIGTERM,
//! SIGINT), an agent's job checkpoints into the work directory and a program is sent SIGTERM;
//! either job is handed back to the queue, and a later claim of it on this machine finds its
//! directory again.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};
use std::time::Duration;

use polab_agents::Backend;
use polab_api::{Claim, ClaimRequest, Client, ClientError, Finish, Heartbeat, Outcome, Token};
use tokio::sync::watch;

mod agent;
mod artifacts;
pub mod command;

pub use artifacts::unpack;

/// The code version a worker reports: the git commit it was built from (`build.rs`; the images
/// pass it as `POLAB_VERSION`), else the crate's version.
pub const VERSION: &str = match option_env!("POLAB_VERSION") {
    Some(v) => v,
    None => env!("CARGO_PKG_VERSION"),
};

/// A worker's settings.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// The server's address.
    pub server: String,
    /// A token of role worker.
    pub token: Option<Token>,
    /// The worker's name; slots add `/N`.
    pub name: String,
    /// Jobs at a time.
    pub concurrency: usize,
    /// Where jobs keep their checkpoints and local event logs.
    pub work_dir: PathBuf,
    /// The image this worker runs in, if any (jobs pinned to another image are left alone).
    pub image: Option<String>,
    /// The compute backend.
    pub backend: Backend,
    /// Wait between claims while the queue is empty.
    pub poll: Duration,
    /// Send metrics at least this often.
    pub flush_every: Duration,
    /// ... or once this many points are waiting.
    pub flush_points: usize,
    /// Stop once the queue has been empty this long (zero: as soon as it is) rather than wait
    /// for more: a cloud VM that then shuts down costs nothing while there is no work.
    pub exit_when_idle: Option<Duration>,
    /// Take jobs that run a command (a program of the user's) as well as polab's agent.
    pub commands: bool,
    /// How long a command has to exit after SIGTERM before it is killed.
    pub grace: Duration,
}

impl WorkerConfig {
    /// Settings for `server` with the defaults: one slot, a work directory under the system's
    /// temporary directory, named after the host and process.
    pub fn new(server: &str, token: Option<Token>) -> Self {
        let host = std::env::var("HOSTNAME").unwrap_or_else(|_| "worker".into());
        Self {
            server: server.to_owned(),
            token,
            name: format!("{host}-{}", std::process::id()),
            concurrency: 1,
            work_dir: std::env::temp_dir().join("polab-worker"),
            image: None,
            backend: Backend::Cpu,
            poll: Duration::from_secs(2),
            flush_every: Duration::from_secs(2),
            flush_points: 2000,
            exit_when_idle: None,
            commands: true,
            grace: Duration::from_secs(10),
        }
    }
}

/// What a worker did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WorkSummary {
    /// Jobs trained to the end.
    pub succeeded: u64,
    /// Jobs that failed.
    pub failed: u64,
    /// Jobs handed back unfinished.
    pub released: u64,
    /// Jobs stopped by a cancel.
    pub cancelled: u64,
    /// Jobs whose lease was lost (another attempt took over).
    pub lost: u64,
}

impl WorkSummary {
    fn add(&mut self, other: WorkSummary) {
        self.succeeded += other.succeeded;
        self.failed += other.failed;
        self.released += other.released;
        self.cancelled += other.cancelled;
        self.lost += other.lost;
    }
}

/// Why a worker gave up.
#[derive(Debug, thiserror::Error)]
pub enum WorkError {
    /// The server refused the worker (a bad token, say).
    #[error("the server refused this worker: {0}")]
    Refused(ClientError),
    /// A local failure.
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
}

/// Runs `config.concurrency` slots until `stop` turns true (jobs then checkpoint and are handed
/// back) or, with `exit_when_idle`, until the queue has been empty that long.
pub async fn work(
    config: WorkerConfig,
    stop: watch::Receiver<bool>,
) -> Result<WorkSummary, WorkError> {
    std::fs::create_dir_all(&config.work_dir)?;
    let config = Arc::new(config);
    let client = Client::new(&config.server, config.token.clone());
    let mut slots = tokio::task::JoinSet::new();
    for slot in 0..config.concurrency.max(1) {
        let (config, client, stop) = (config.clone(), client.clone(), stop.clone());
        slots.spawn(async move { run_slot(slot, &config, &client, stop).await });
    }
    let mut summary = WorkSummary::default();
    let mut first_error = None;
    while let Some(result) = slots.join_next().await {
        match result.map_err(std::io::Error::other)? {
            Ok(s) => summary.add(s),
            Err(e) => {
                first_error.get_or_insert(e);
            }
        }
    }
    first_error.map_or(Ok(summary), Err)
}

/// Waits up to `delay`, or less if `stop` turns true.
async fn sleep_or_stop(delay: Duration, stop: &mut watch::Receiver<bool>) {
    tokio::select! {
        _ = tokio::time::sleep(delay) => {}
        _ = stop.wait_for(|s| *s) => {}
    }
}

/// Backoff for retries: doubling from 250 ms up to 30 s.
fn backoff(tries: u32) -> Duration {
    Duration::from_millis(250u64.saturating_mul(1 << tries.min(7))).min(Duration::from_secs(30))
}

async fn run_slot(
    slot: usize,
    config: &WorkerConfig,
    client: &Client,
    mut stop: watch::Receiver<bool>,
) -> Result<WorkSummary, WorkError> {
    let request = ClaimRequest {
        worker: format!("{}/{slot}", config.name),
        version: VERSION.to_owned(),
        image: config.image.clone(),
        commands: config.commands,
    };
    let mut summary = WorkSummary::default();
    let mut tries = 0;
    let mut idle_since = None;
    while !*stop.borrow() {
        match client.claim(&request).await {
            Ok(response) => {
                tries = 0;
                match response.claim {
                    Some(claim) => {
                        idle_since = None;
                        summary.add(run_job(config, client, claim, stop.clone()).await?);
                    }
                    None => {
                        let since = *idle_since.get_or_insert_with(std::time::Instant::now);
                        if let Some(limit) = config.exit_when_idle {
                            let left = limit.saturating_sub(since.elapsed());
                            if left.is_zero() {
                                tracing::info!(slot, idle = ?limit, "the queue stayed empty: exiting");
                                break;
                            }
                            sleep_or_stop(config.poll.min(left), &mut stop).await;
                        } else {
                            sleep_or_stop(config.poll, &mut stop).await;
                        }
                    }
                }
            }
            Err(e) if e.is_transient() => {
                tracing::warn!(error = %e, "cannot claim a job; retrying");
                sleep_or_stop(backoff(tries), &mut stop).await;
                tries += 1;
            }
            Err(e) => return Err(WorkError::Refused(e)),
        }
    }
    Ok(summary)
}

// Why a job was asked to stop.
const KEEP_GOING: u8 = 0;
const STOP_RELEASE: u8 = 1;
const STOP_CANCEL: u8 = 2;
const STOP_LOST: u8 = 3;

/// How a job's work ended, before the reason it was asked to stop (if any) is weighed.
enum Ended {
    /// Ran to the end.
    Finished,
    /// Stopped when asked.
    Stopped,
    /// Failed, for this reason.
    Failed(String),
}

/// Calls the server until it answers, backing off while it is unreachable. `Err` when it
/// refused the call.
async fn patiently<T, F, Fut>(mut call: F) -> Result<T, ClientError>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, ClientError>>,
{
    let mut tries = 0;
    loop {
        match call().await {
            Err(e) if e.is_transient() => {
                tracing::warn!(error = %e, "server unreachable; retrying");
                tokio::time::sleep(backoff(tries)).await;
                tries += 1;
            }
            other => return other,
        }
    }
}

async fn run_job(
    config: &WorkerConfig,
    client: &Client,
    claim: Claim,
    mut stop: watch::Receiver<bool>,
) -> Result<WorkSummary, WorkError> {
    let job = claim.job_id;
    let attempt = claim.attempt;
    tracing::info!(%job, attempt, "claimed");
    let dir = config.work_dir.join(format!("job-{job}"));
    let reason = Arc::new(AtomicU8::new(KEEP_GOING));

    // The worker's stop is the job's too: it is handed back.
    let stop_reason = reason.clone();
    let stopper = tokio::spawn(async move {
        if stop.wait_for(|s| *s).await.is_ok() {
            let _ = stop_reason.compare_exchange(
                KEEP_GOING,
                STOP_RELEASE,
                Ordering::Relaxed,
                Ordering::Relaxed,
            );
        }
    });

    // Heartbeats, from a task of their own so that a slow upload cannot starve the lease.
    let beat_client = client.clone();
    let beat_reason = reason.clone();
    let period = Duration::from_secs_f64((claim.lease_seconds / 3.0).max(0.05));
    let heartbeat = tokio::spawn(async move {
        loop {
            tokio::time::sleep(period).await;
            match beat_client.heartbeat(job, &Heartbeat { attempt }).await {
                Ok(answer) if answer.cancel => {
                    let _ = beat_reason.compare_exchange(
                        KEEP_GOING,
                        STOP_CANCEL,
                        Ordering::Relaxed,
                        Ordering::Relaxed,
                    );
                }
                Ok(_) => {}
                Err(e) if e.is_transient() => tracing::warn!(%job, error = %e, "heartbeat failed"),
                Err(e) => {
                    tracing::warn!(%job, error = %e, "lost the lease");
                    beat_reason.store(STOP_LOST, Ordering::Relaxed);
                    return;
                }
            }
        }
    });

    let ended = match &claim.command {
        Some(command) => command::run(config, &claim, command, &dir, &reason).await,
        None => agent::run(config, client, &claim, &dir, &reason).await,
    };
    heartbeat.abort();
    stopper.abort();
    let ended = ended?;
    let why = reason.load(Ordering::Relaxed);
    let (outcome, error) = match (ended, why) {
        (_, STOP_LOST) => {
            tracing::warn!(%job, attempt, "gave the job up: another attempt holds it");
            return Ok(WorkSummary {
                lost: 1,
                ..Default::default()
            });
        }
        (Ended::Finished, _) => (Outcome::Succeeded, None),
        (Ended::Stopped, STOP_CANCEL) => (Outcome::Cancelled, None),
        (Ended::Stopped, _) => (Outcome::Released, None),
        (Ended::Failed(e), _) => (Outcome::Failed, Some(e)),
    };
    let finish = Finish {
        attempt,
        outcome,
        error,
    };
    match patiently(|| client.finish(job, &finish)).await {
        Ok(_) => {}
        Err(e) => {
            tracing::warn!(%job, error = %e, "the server refused the job's end");
            return Ok(WorkSummary {
                lost: 1,
                ..Default::default()
            });
        }
    }
    tracing::info!(%job, attempt, outcome = ?outcome, "finished");
    // A finished job's directory is of no more use; a released one's is resumed from.
    if outcome != Outcome::Released {
        let _ = std::fs::remove_dir_all(&dir);
    }
    let mut summary = WorkSummary::default();
    match outcome {
        Outcome::Succeeded => summary.succeeded = 1,
        Outcome::Failed => summary.failed = 1,
        Outcome::Released => summary.released = 1,
        Outcome::Cancelled => summary.cancelled = 1,
    }
    Ok(summary)
}
