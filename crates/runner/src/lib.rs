//! polab's worker: claims jobs from a server, trains each with polab-agents, streams its metrics
//! in batches, renews its lease, and ends the attempt; stops cleanly when told to.
//!
//! One job per slot (`concurrency` slots). Each job trains on its own thread; the async side
//! uploads and heartbeats. Metrics are buffered while the server is unreachable and sent, in
//! order and numbered, when it is back; a batch the server already holds is stored once. When
//! the worker is told to stop (SIGTERM, SIGINT), each job checkpoints into the work directory
//! and is handed back to the queue; a later claim of it on this machine resumes from there.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use polab_agents::events::{EpisodeRecord, Phase};
use polab_agents::{Backend, Event, FileSink, RunEnd, Sink, TrainConfig, Trainer};
use polab_api::{
    Batch, Claim, ClaimRequest, Client, ClientError, Finish, Heartbeat, Outcome, Point, Token,
    metrics,
};
use polab_envs::Registry;
use serde_json::Value;
use tokio::sync::{mpsc, watch};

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
    /// Stop when the queue is empty rather than wait for more.
    pub exit_when_idle: bool,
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
            exit_when_idle: false,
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
/// back) or, with `exit_when_idle`, until the queue is empty.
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
    };
    let mut summary = WorkSummary::default();
    let mut tries = 0;
    while !*stop.borrow() {
        match client.claim(&request).await {
            Ok(response) => {
                tries = 0;
                match response.claim {
                    Some(claim) => summary.add(run_job(config, client, claim, stop.clone()).await?),
                    None if config.exit_when_idle => break,
                    None => sleep_or_stop(config.poll, &mut stop).await,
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

// Why a job's training was asked to stop.
const KEEP_GOING: u8 = 0;
const STOP_RELEASE: u8 = 1;
const STOP_CANCEL: u8 = 2;
const STOP_LOST: u8 = 3;

/// Turns run events into metric points and the events stored beside them.
#[derive(Debug, Default)]
struct Metrics {
    points: Vec<Point>,
    events: Vec<Value>,
}

impl Metrics {
    fn point(&mut self, name: &str, idx: u64, step: u64, wall_time: f64, value: f64) {
        // An epoch without a finished episode has no training return: it has no point.
        if value.is_finite() {
            self.points.push(Point {
                name: name.to_owned(),
                idx: idx as i64,
                step: step as i64,
                wall_time,
                value,
            });
        }
    }

    fn add(&mut self, event: &Event, wall_time: f64) {
        match event {
            Event::Progress { .. } => {}
            Event::Episode(EpisodeRecord {
                phase: Phase::Train,
                step,
                ret,
                cost,
                length,
                ..
            }) => {
                // A training episode is known by the step it ended at: stable across resumes.
                self.point(metrics::EPISODE_RETURN, *step, *step, wall_time, *ret);
                self.point(metrics::EPISODE_COST, *step, *step, wall_time, *cost);
                self.point(
                    metrics::EPISODE_LENGTH,
                    *step,
                    *step,
                    wall_time,
                    *length as f64,
                );
            }
            // Evaluation episodes are summarised by their epoch.
            Event::Episode(_) => {}
            Event::Epoch(e) => {
                let mut p =
                    |name: &str, value: f64| self.point(name, e.epoch, e.step, e.wall_time, value);
                p(metrics::TEST_RETURN, e.test_return.mean);
                p(metrics::TEST_RETURN_STD, e.test_return.std);
                p(metrics::TEST_COST, e.test_cost.mean);
                p(metrics::TEST_COST_STD, e.test_cost.std);
                p(metrics::TRAIN_RETURN, e.train_return);
                p(metrics::TRAIN_COST, e.train_cost);
                p(metrics::ALPHA, e.alpha);
                p(metrics::SIGMA, e.sigma);
                p(metrics::LOSS_Q, e.q_loss);
                p(metrics::LOSS_COST_Q, e.cost_q_loss);
                p(metrics::LOSS_ACTOR, e.actor_loss);
                p(metrics::ENTROPY, e.entropy);
                p(metrics::COST_THRESHOLD, e.cost_threshold);
                p(metrics::CUMULATIVE_RETURN, e.cumulative_return);
                p(metrics::CUMULATIVE_COST, e.cumulative_cost);
                p(metrics::STEPS_PER_SECOND, e.steps_per_second);
                p(metrics::UPDATES, e.updates as f64);
            }
            Event::Finished {
                step,
                test_return,
                test_cost,
                train_return,
                train_cost,
                cumulative_return,
                cumulative_cost,
                wall_time,
            } => {
                let mut p = |name: &str, value: f64| self.point(name, 0, *step, *wall_time, value);
                p(metrics::FINAL_TRAIN_RETURN, *train_return);
                p(metrics::FINAL_TRAIN_COST, *train_cost);
                p(metrics::FINAL_TEST_RETURN, test_return.mean);
                p(metrics::FINAL_TEST_RETURN_STD, test_return.std);
                p(metrics::FINAL_TEST_COST, test_cost.mean);
                p(metrics::FINAL_TEST_COST_STD, test_cost.std);
                p(metrics::FINAL_CUMULATIVE_RETURN, *cumulative_return);
                p(metrics::FINAL_CUMULATIVE_COST, *cumulative_cost);
                p(metrics::FINAL_WALL_TIME, *wall_time);
                self.events
                    .push(serde_json::to_value(event).unwrap_or_default());
            }
            Event::Started { .. } | Event::Checkpoint { .. } => {
                self.events
                    .push(serde_json::to_value(event).unwrap_or_default());
            }
        }
    }
}

/// Sends the trainer's events to the uploader (and, through [`FileSink`], to the job's local log).
struct ChannelSink {
    events: mpsc::UnboundedSender<(Event, f64)>,
    wall: f64,
}

impl Sink for ChannelSink {
    fn emit(&mut self, event: &Event) -> std::io::Result<()> {
        if let Event::Epoch(e) = event {
            self.wall = e.wall_time;
        }
        // The uploader outlives the trainer; a closed channel means the job is being abandoned.
        let _ = self.events.send((event.clone(), self.wall));
        Ok(())
    }
}

/// The events of the job's earlier attempt on this machine, up to the checkpoint it resumes
/// from: the new execution receives them first, so that it holds the whole run.
fn earlier_events(dir: &Path, checkpoint_step: u64) -> Vec<Event> {
    let Ok(text) = std::fs::read_to_string(dir.join("events.jsonl")) else {
        return Vec::new();
    };
    let mut events = Vec::new();
    for line in text.lines() {
        let Ok(event) = serde_json::from_str::<Event>(line) else {
            continue; // a line cut short by a crash
        };
        let step = match &event {
            Event::Episode(e) => e.step,
            Event::Epoch(e) => e.step,
            Event::Checkpoint { step } | Event::Started { step, .. } => *step,
            Event::Finished { .. } | Event::Progress { .. } => continue,
        };
        if step <= checkpoint_step {
            events.push(event);
        }
    }
    events
}

/// Builds the trainer for a claim: resumed from this machine's checkpoint of the same job and
/// configuration when there is one, else fresh.
fn trainer_for(
    claim: &Claim,
    dir: &Path,
    backend: Backend,
) -> Result<(Trainer, Vec<Event>), String> {
    let config: TrainConfig =
        serde_json::from_value(claim.config.clone()).map_err(|e| format!("configuration: {e}"))?;
    let registry = Registry::standard();
    let device = backend.device().map_err(|e| e.to_string())?;
    if dir.join("checkpoint").exists()
        && let Ok(trainer) = Trainer::resume(dir, &registry, &device)
        && trainer.config() == &config
    {
        let earlier = earlier_events(dir, trainer.step());
        return Ok((trainer, earlier));
    }
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir).map_err(|e| e.to_string())?;
    let trainer = Trainer::new(config, &registry, &device, Some(dir)).map_err(|e| e.to_string())?;
    Ok((trainer, Vec::new()))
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
    stop: watch::Receiver<bool>,
) -> Result<WorkSummary, WorkError> {
    let job = claim.job_id;
    let attempt = claim.attempt;
    tracing::info!(%job, attempt, "claimed");
    let dir = config.work_dir.join(format!("job-{job}"));
    let reason = Arc::new(AtomicU8::new(KEEP_GOING));
    let stop_flag: Arc<OnceLock<Arc<AtomicBool>>> = Arc::default();
    let (events_tx, mut events_rx) = mpsc::unbounded_channel();
    let backend = config.backend;
    let trainer_dir = dir.clone();
    let trainer_claim = claim.clone();
    let trainer_flag = stop_flag.clone();
    let training = tokio::task::spawn_blocking(move || -> Result<RunEnd, String> {
        let (mut trainer, earlier) = trainer_for(&trainer_claim, &trainer_dir, backend)?;
        let _ = trainer_flag.set(trainer.stop_handle());
        let mut channel = ChannelSink {
            events: events_tx,
            wall: 0.0,
        };
        for event in &earlier {
            channel.emit(event).map_err(|e| e.to_string())?;
        }
        let mut file = FileSink::open(&trainer_dir).map_err(|e| e.to_string())?;
        let mut sink = polab_agents::events::Tee(vec![&mut file, &mut channel]);
        trainer.run(&mut sink).map_err(|e| e.to_string())
    });

    // Passes a stop (the worker's, or a cancel or lost lease from below) to the trainer, which
    // checks its flag every step.
    let control_reason = reason.clone();
    let control = tokio::spawn(async move {
        loop {
            if *stop.borrow() {
                let _ = control_reason.compare_exchange(
                    KEEP_GOING,
                    STOP_RELEASE,
                    Ordering::Relaxed,
                    Ordering::Relaxed,
                );
            }
            if control_reason.load(Ordering::Relaxed) != KEEP_GOING
                && let Some(flag) = stop_flag.get()
            {
                flag.store(true, Ordering::Relaxed);
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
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

    // Uploads: numbered batches, each sent until the server has it, in order.
    let mut seq = 0;
    let mut pending = Metrics::default();
    let mut tick = tokio::time::interval(config.flush_every);
    let mut open = true;
    let mut lost = false;
    while open {
        let flush = tokio::select! {
            received = events_rx.recv() => match received {
                Some((event, wall)) => {
                    pending.add(&event, wall);
                    pending.points.len() >= config.flush_points
                }
                None => {
                    open = false;
                    true
                }
            },
            _ = tick.tick() => true,
        };
        if !flush || lost || (pending.points.is_empty() && pending.events.is_empty()) {
            continue;
        }
        let batch = Batch {
            attempt,
            seq,
            points: std::mem::take(&mut pending.points),
            events: std::mem::take(&mut pending.events),
        };
        match patiently(|| client.upload(job, &batch)).await {
            Ok(_) => seq += 1,
            Err(e) => {
                // Fenced out (409) or refused: this attempt can no longer report.
                tracing::warn!(%job, error = %e, "the server refused a batch");
                reason.store(STOP_LOST, Ordering::Relaxed);
                lost = true;
            }
        }
    }
    let ended = training.await.map_err(std::io::Error::other)?;
    heartbeat.abort();
    control.abort();
    let why = reason.load(Ordering::Relaxed);
    let (outcome, error) = match (&ended, why) {
        _ if lost || why == STOP_LOST => {
            tracing::warn!(%job, attempt, "gave the job up: another attempt holds it");
            return Ok(WorkSummary {
                lost: 1,
                ..Default::default()
            });
        }
        (Ok(RunEnd::Finished), _) => (Outcome::Succeeded, None),
        (Ok(RunEnd::Stopped), STOP_CANCEL) => (Outcome::Cancelled, None),
        (Ok(RunEnd::Stopped), _) => (Outcome::Released, None),
        (Err(e), _) => (Outcome::Failed, Some(e.clone())),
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
    // A finished job's checkpoints are of no more use; a released one's are resumed from.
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

#[cfg(test)]
mod tests {
    use polab_agents::events::{EpochRecord, Spread};

    use super::*;

    #[test]
    fn events_become_points_and_missing_figures_no_point() {
        let mut metrics = Metrics::default();
        let episode = |phase, step| {
            Event::Episode(EpisodeRecord {
                phase,
                epoch: 0,
                step,
                ret: 5.0,
                cost: 1.0,
                length: 30,
            })
        };
        metrics.add(&episode(Phase::Train, 30), 0.5);
        metrics.add(&episode(Phase::Test, 100), 0.5);
        let epoch = EpochRecord {
            epoch: 2,
            step: 300,
            updates: 250,
            wall_time: 4.0,
            steps_per_second: 75.0,
            train_return: f64::NAN,
            train_cost: f64::NAN,
            test_return: Spread::of([1.0, 3.0]),
            test_cost: Spread::of([0.0, 0.0]),
            alpha: 0.5,
            sigma: 0.0,
            q_loss: 1.0,
            cost_q_loss: f64::NAN,
            actor_loss: -1.0,
            entropy: 0.1,
            cost_threshold: f64::NAN,
            cumulative_return: 10.0,
            cumulative_cost: 2.0,
        };
        metrics.add(&Event::Epoch(epoch), 4.0);
        let names: Vec<(&str, i64, i64)> = metrics
            .points
            .iter()
            .map(|p| (p.name.as_str(), p.idx, p.step))
            .collect();
        assert_eq!(
            &names[..3],
            [
                ("episode/return", 30, 30),
                ("episode/cost", 30, 30),
                ("episode/length", 30, 30)
            ]
        );
        assert!(names.contains(&("test/return", 2, 300)));
        assert!(
            !names
                .iter()
                .any(|(n, ..)| ["train/return", "loss/cost_q", "cost_threshold"].contains(n))
        );
        assert!(metrics.points.iter().all(|p| p.value.is_finite()));
        let test_return = metrics
            .points
            .iter()
            .find(|p| p.name == "test/return")
            .expect("a point");
        assert_eq!((test_return.value, test_return.wall_time), (2.0, 4.0));
        assert!(
            metrics.events.is_empty(),
            "episodes and epochs travel as points only"
        );
    }
}
