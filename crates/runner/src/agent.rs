//! A job that runs polab's agent: the trainer on a thread of its own, its events turned into
//! metric points and uploaded in numbered batches, its checkpoints and policies streamed to the
//! artifact store ([`crate::artifacts`]); resumed from the job's latest checkpoint, this
//! machine's or the store's, when there is one.

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use polab_agents::events::{EpisodeRecord, Phase};
use polab_agents::{Backend, Event, FileSink, RunEnd, Sink, TrainConfig, Trainer};
use polab_api::{Batch, Claim, Client, ClientError, Point, metrics};
use polab_envs::Registry;
use serde_json::{Value, json};
use tokio::sync::mpsc;

use crate::artifacts::{self, Snapshot};
use crate::{Ended, KEEP_GOING, STOP_LOST, WorkError, WorkerConfig, patiently};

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
                if let Some(t) = e.sigma_terms {
                    p(metrics::SIGMA_P, t.p);
                    p(metrics::SIGMA_I, t.i);
                    p(metrics::SIGMA_D, t.d);
                }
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
            Event::Started { step, params, .. } => {
                // The networks' sizes as points too, so that summary tables have them: one
                // point each, at index 0 (the store keeps a resumed run's first).
                let mut p = |name: &str, value: usize| {
                    self.point(name, 0, *step, wall_time, value as f64);
                };
                p(metrics::PARAMETERS_ACTOR, params.actor);
                p(metrics::PARAMETERS_CRITICS, params.critics);
                self.events
                    .push(serde_json::to_value(event).unwrap_or_default());
            }
            Event::Checkpoint { .. } => {
                self.events
                    .push(serde_json::to_value(event).unwrap_or_default());
            }
        }
    }
}

/// Sends the trainer's events to the uploader (and, through [`FileSink`], to the job's local
/// log), and each checkpoint, frozen, to the artifacts' uploader.
struct ChannelSink {
    events: mpsc::UnboundedSender<(Event, f64)>,
    wall: f64,
    dir: std::path::PathBuf,
    snapshots: mpsc::UnboundedSender<Snapshot>,
    notes: mpsc::UnboundedSender<Value>,
}

impl ChannelSink {
    /// Sends an event on to the uploader (an earlier attempt's, re-sent, goes this way alone:
    /// its checkpoints are in the store already).
    fn forward(&mut self, event: &Event) {
        if let Event::Epoch(e) = event {
            self.wall = e.wall_time;
        }
        // The uploader outlives the trainer; a closed channel means the job is being abandoned.
        let _ = self.events.send((event.clone(), self.wall));
    }
}

impl Sink for ChannelSink {
    fn emit(&mut self, event: &Event) -> std::io::Result<()> {
        if let Event::Checkpoint { step } = event {
            // A snapshot that cannot be taken (a full disk) costs this upload, not the run.
            match artifacts::snapshot(&self.dir, *step) {
                Ok(snapshot) => {
                    let _ = self.snapshots.send(snapshot);
                }
                Err(e) => {
                    let _ = self.notes.send(artifact_error(*step, "snapshotting", &e));
                }
            }
        }
        self.forward(event);
        Ok(())
    }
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
    if polab_agents::checkpoint_dir(dir).is_ok_and(|checkpoint| checkpoint.exists())
        && let Ok(trainer) = Trainer::resume(dir, &registry, &device)
        && trainer.config() == &config
    {
        // The earlier attempt's events up to the checkpoint: the new execution receives them
        // first, so that it holds the whole run. Logs that cannot be cut (a full disk) cost
        // the execution its earlier events, not the job its checkpoint.
        let earlier = polab_agents::rewind_logs(dir, trainer.step()).unwrap_or_else(|e| {
            tracing::warn!(error = %e, "the job's logs could not be cut back to its checkpoint");
            Vec::new()
        });
        return Ok((trainer, earlier));
    }
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir).map_err(|e| e.to_string())?;
    let trainer = Trainer::new(config, &registry, &device, Some(dir)).map_err(|e| e.to_string())?;
    Ok((trainer, Vec::new()))
}

/// An event of the execution's log that says an artifact's upload failed.
fn artifact_error(step: u64, action: &str, e: &dyn std::fmt::Display) -> Value {
    json!({"event": "artifact_error", "step": step, "action": action, "error": e.to_string()})
}

/// Uploads of a job's last snapshot once training has ended, before it gives up.
const FINAL_TRIES: u32 = 4;

/// Uploads the newest snapshot that `snapshots` brings, until it closes: a snapshot whose
/// upload fails is tried again, until a newer one supersedes it (or, once training is over,
/// [`FINAL_TRIES`] times). A refused attempt (409) sets `reason` to lost.
async fn upload_snapshots(
    client: Client,
    claim: Claim,
    mut snapshots: mpsc::UnboundedReceiver<Snapshot>,
    notes: mpsc::UnboundedSender<Value>,
    reason: Arc<AtomicU8>,
) {
    let mut open = true;
    let mut next = snapshots.recv().await;
    while let Some(mut snapshot) = next.take() {
        while let Ok(newer) = snapshots.try_recv() {
            artifacts::discard(&snapshot);
            snapshot = newer;
        }
        let mut tries = 0;
        loop {
            match send_snapshot(&client, &claim, &snapshot).await {
                Ok(uploaded) => {
                    let _ = notes.send(uploaded);
                    break;
                }
                Err(e) if e.status() == Some(reqwest::StatusCode::CONFLICT) => {
                    tracing::warn!(job = %claim.job_id, error = %e, "the server refused an artifact");
                    reason.store(STOP_LOST, Ordering::Relaxed);
                    artifacts::discard(&snapshot);
                    return;
                }
                Err(e) => {
                    tracing::warn!(job = %claim.job_id, step = snapshot.step, error = %e, "an artifact's upload failed");
                    let _ = notes.send(artifact_error(snapshot.step, "uploading", &e));
                    tries += 1;
                    if !open && tries >= FINAL_TRIES {
                        break;
                    }
                }
            }
            let wait = tokio::time::sleep(crate::backoff(tries));
            if open {
                tokio::select! {
                    _ = wait => {}
                    newer = snapshots.recv() => match newer {
                        Some(newer) => {
                            artifacts::discard(&snapshot);
                            snapshot = newer;
                            tries = 0;
                        }
                        None => open = false,
                    },
                }
            } else {
                wait.await;
            }
        }
        artifacts::discard(&snapshot);
        if open {
            next = snapshots.recv().await;
        }
    }
}

/// Packs a snapshot and uploads its checkpoint, then its policy; answers an event that says
/// what was stored and how long packing and sending took.
async fn send_snapshot(
    client: &Client,
    claim: &Claim,
    snapshot: &Snapshot,
) -> Result<Value, ClientError> {
    let started = std::time::Instant::now();
    let frozen = snapshot.clone();
    let packed = tokio::task::spawn_blocking(move || artifacts::pack_snapshot(&frozen))
        .await
        .map_err(std::io::Error::other)
        .and_then(|packed| packed)
        .map_err(ClientError::Write)?;
    let packing = started.elapsed().as_secs_f64();
    let mut stored = Vec::new();
    for artifact in &packed {
        let sent = std::time::Instant::now();
        let artifact =
            artifacts::upload(client, claim.job_id, claim.attempt, snapshot.step, artifact).await?;
        stored.push(json!({
            "kind": artifact.kind, "artifact": artifact.id, "bytes": artifact.size,
            "seconds": sent.elapsed().as_secs_f64(),
        }));
    }
    Ok(json!({
        "event": "uploaded", "step": snapshot.step, "packing_seconds": packing,
        "artifacts": stored,
    }))
}

/// Trains the claimed job in `dir` until it ends or `reason` asks it to stop, uploading as it
/// goes; a batch the server refuses (another attempt holds the job) sets `reason` to lost.
pub(crate) async fn run(
    config: &WorkerConfig,
    client: &Client,
    claim: &Claim,
    dir: &Path,
    reason: &Arc<AtomicU8>,
) -> Result<Ended, WorkError> {
    let job = claim.job_id;
    // A machine without the job's latest checkpoint (a new VM) fetches it from the store.
    let restored = artifacts::restore(client, job, dir).await;
    let stop_flag: Arc<OnceLock<Arc<AtomicBool>>> = Arc::default();
    let (events_tx, mut events_rx) = mpsc::unbounded_channel();
    let (snapshots_tx, snapshots_rx) = mpsc::unbounded_channel();
    let (notes_tx, mut notes_rx) = mpsc::unbounded_channel();
    let uploader = tokio::spawn(upload_snapshots(
        client.clone(),
        claim.clone(),
        snapshots_rx,
        notes_tx.clone(),
        reason.clone(),
    ));
    let backend = config.backend;
    let trainer_dir = dir.to_owned();
    let trainer_claim = claim.clone();
    let trainer_flag = stop_flag.clone();
    let training = tokio::task::spawn_blocking(move || -> Result<RunEnd, String> {
        let (mut trainer, earlier) = trainer_for(&trainer_claim, &trainer_dir, backend)?;
        let _ = trainer_flag.set(trainer.stop_handle());
        let mut channel = ChannelSink {
            events: events_tx,
            wall: 0.0,
            dir: trainer_dir.clone(),
            snapshots: snapshots_tx,
            notes: notes_tx,
        };
        for event in &earlier {
            channel.forward(event);
        }
        let mut file = FileSink::open(&trainer_dir).map_err(|e| e.to_string())?;
        let mut sink = polab_agents::events::Tee(vec![&mut file, &mut channel]);
        trainer.run(&mut sink).map_err(|e| e.to_string())
    });

    // Passes a stop (the worker's, a cancel, a lost lease) to the trainer, which checks its flag
    // every step.
    let control_reason = reason.clone();
    let control = tokio::spawn(async move {
        loop {
            if control_reason.load(Ordering::Relaxed) != KEEP_GOING
                && let Some(flag) = stop_flag.get()
            {
                flag.store(true, Ordering::Relaxed);
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    });

    // Uploads: numbered batches, each sent until the server has it, in order.
    // Runs until the trainer has ended and the artifacts' uploader with it.
    let mut seq = 0;
    let mut pending = Metrics {
        events: restored,
        ..Metrics::default()
    };
    let mut tick = tokio::time::interval(config.flush_every);
    let (mut open, mut noting) = (true, true);
    let mut lost = false;
    while open || noting {
        let flush = tokio::select! {
            received = events_rx.recv(), if open => match received {
                Some((event, wall)) => {
                    pending.add(&event, wall);
                    pending.points.len() >= config.flush_points
                }
                None => {
                    open = false;
                    true
                }
            },
            note = notes_rx.recv(), if noting => match note {
                Some(note) => {
                    pending.events.push(note);
                    false
                }
                None => {
                    noting = false;
                    true
                }
            },
            _ = tick.tick() => true,
        };
        if !flush || lost || (pending.points.is_empty() && pending.events.is_empty()) {
            continue;
        }
        let batch = Batch {
            attempt: claim.attempt,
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
    control.abort();
    uploader.await.map_err(std::io::Error::other)?;
    Ok(match ended {
        Ok(RunEnd::Finished) => Ended::Finished,
        Ok(RunEnd::Stopped) => Ended::Stopped,
        Err(e) => Ended::Failed(e),
    })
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
            sigma_terms: None,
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

    #[test]
    fn a_start_gives_the_networks_sizes_as_points_and_is_kept_as_an_event() {
        let mut metrics = Metrics::default();
        let params = polab_agents::ParamCounts {
            actor: 1200,
            critics: 3400,
            cost_critics: 0,
        };
        let started = Event::Started {
            name: "run".into(),
            step: 500,
            params,
        };
        metrics.add(&started, 2.0);
        let points: Vec<(&str, i64, f64)> = metrics
            .points
            .iter()
            .map(|p| (p.name.as_str(), p.step, p.value))
            .collect();
        assert_eq!(
            points,
            [
                ("parameters/actor", 500, 1200.0),
                ("parameters/critics", 500, 3400.0)
            ]
        );
        assert_eq!(metrics.events.len(), 1);
        assert_eq!(metrics.events[0]["params"]["critics"], 3400);
    }
}
