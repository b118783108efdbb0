//! What a training run reports, and where it goes. A terminal, files and (later) the runner all
//! consume the same [`Event`] stream through the [`Sink`] trait.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::Path;

use polab_envs::rollout::Summary;
use serde::{Deserialize, Serialize};

use crate::duals::PidTerms;
use crate::sac::ParamCounts;

/// Which kind of episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    /// Collected for training (pre-training included), with exploration.
    Train,
    /// A deterministic evaluation episode.
    Test,
}

/// The mean, sample standard deviation, minimum and maximum of some values.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Spread {
    /// Mean.
    #[serde(deserialize_with = "f64_or_nan")]
    pub mean: f64,
    /// Sample standard deviation (n - 1).
    #[serde(deserialize_with = "f64_or_nan")]
    pub std: f64,
    /// Minimum.
    #[serde(deserialize_with = "f64_or_nan")]
    pub min: f64,
    /// Maximum.
    #[serde(deserialize_with = "f64_or_nan")]
    pub max: f64,
}

impl Spread {
    /// The spread of `values`; all zeros when there are none.
    pub fn of(values: impl IntoIterator<Item = f64>) -> Self {
        Summary::of(values).map_or_else(Self::default, |s| Self {
            mean: s.mean,
            std: s.std,
            min: s.min,
            max: s.max,
        })
    }
}

/// Reads back a figure that may be NaN: JSON has no NaN, so serde_json writes it as `null`.
/// Every figure of an event is read through it, so that every line a log holds reads back.
fn f64_or_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Option::<f64>::deserialize(d).map(|v| v.unwrap_or(f64::NAN))
}

/// One finished episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Train or test.
    pub phase: Phase,
    /// The epoch it belongs to (0-based).
    pub epoch: u64,
    /// Environment steps of training when it ended.
    pub step: u64,
    /// Sum of rewards.
    #[serde(deserialize_with = "f64_or_nan")]
    pub ret: f64,
    /// Sum of costs.
    #[serde(deserialize_with = "f64_or_nan")]
    pub cost: f64,
    /// Steps.
    pub length: usize,
}

/// The summary of one epoch (`epoch_length` environment steps and the evaluation after them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// The epoch (0-based).
    pub epoch: u64,
    /// Environment steps so far.
    pub step: u64,
    /// Gradient steps so far.
    pub updates: u64,
    /// Seconds of training so far (resumed runs count their earlier time).
    #[serde(deserialize_with = "f64_or_nan")]
    pub wall_time: f64,
    /// Environment steps per second over this epoch.
    #[serde(deserialize_with = "f64_or_nan")]
    pub steps_per_second: f64,
    /// Mean return of the training episodes that ended in this epoch (NaN if none did).
    #[serde(deserialize_with = "f64_or_nan")]
    pub train_return: f64,
    /// Mean cost of those episodes (NaN if none did).
    #[serde(deserialize_with = "f64_or_nan")]
    pub train_cost: f64,
    /// Returns of the deterministic evaluation episodes.
    pub test_return: Spread,
    /// Costs of the deterministic evaluation episodes.
    pub test_cost: Spread,
    /// Entropy temperature at the epoch's end.
    #[serde(deserialize_with = "f64_or_nan")]
    pub alpha: f64,
    /// Safety temperature at the epoch's end.
    #[serde(deserialize_with = "f64_or_nan")]
    pub sigma: f64,
    /// The terms of sigma's last update, under a PID Lagrangian.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_terms: Option<PidTerms>,
    /// Mean critic loss over the epoch's updates.
    #[serde(deserialize_with = "f64_or_nan")]
    pub q_loss: f64,
    /// Mean cost-critic loss over the epoch's updates.
    #[serde(deserialize_with = "f64_or_nan")]
    pub cost_q_loss: f64,
    /// Mean actor loss over the epoch's updates.
    #[serde(deserialize_with = "f64_or_nan")]
    pub actor_loss: f64,
    /// Mean policy entropy estimate over the epoch's updates.
    #[serde(deserialize_with = "f64_or_nan")]
    pub entropy: f64,
    /// The discounted cost threshold in force at the epoch's end.
    #[serde(deserialize_with = "f64_or_nan")]
    pub cost_threshold: f64,
    /// The thesis's R: the sum of all training rewards so far.
    #[serde(deserialize_with = "f64_or_nan")]
    pub cumulative_return: f64,
    /// The thesis's Z: the sum of all training costs so far.
    #[serde(deserialize_with = "f64_or_nan")]
    pub cumulative_cost: f64,
}

/// Everything a run reports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    /// The run starts (or resumes at `step`).
    Started {
        /// The run's name: environment, encoder, cost limit and seed.
        name: String,
        /// Environment step it starts from.
        step: u64,
        /// Parameter counts of the networks.
        params: ParamCounts,
    },
    /// Training progress, every few hundred steps, for progress displays.
    Progress {
        /// Environment steps so far.
        step: u64,
        /// Total steps of the run.
        total: u64,
        /// Entropy temperature.
        #[serde(deserialize_with = "f64_or_nan")]
        alpha: f64,
        /// Safety temperature.
        #[serde(deserialize_with = "f64_or_nan")]
        sigma: f64,
    },
    /// An episode ended.
    Episode(EpisodeRecord),
    /// An epoch ended and was evaluated.
    Epoch(EpochRecord),
    /// A checkpoint was written.
    Checkpoint {
        /// Environment steps it holds.
        step: u64,
    },
    /// The run ended; the final deterministic evaluation.
    Finished {
        /// Environment steps trained.
        step: u64,
        /// Returns of the final evaluation episodes.
        test_return: Spread,
        /// Costs of the final evaluation episodes.
        test_cost: Spread,
        /// Mean return of the training episodes acted wholly by the agent, after pre-training
        /// (NaN if none was).
        #[serde(deserialize_with = "f64_or_nan")]
        train_return: f64,
        /// Mean cost of those episodes (NaN if none was).
        #[serde(deserialize_with = "f64_or_nan")]
        train_cost: f64,
        /// Cumulative training return R.
        #[serde(deserialize_with = "f64_or_nan")]
        cumulative_return: f64,
        /// Cumulative training cost Z.
        #[serde(deserialize_with = "f64_or_nan")]
        cumulative_cost: f64,
        /// Seconds of training.
        #[serde(deserialize_with = "f64_or_nan")]
        wall_time: f64,
    },
}

/// Where events go.
pub trait Sink {
    /// Takes one event; an error stops the run.
    fn emit(&mut self, event: &Event) -> std::io::Result<()>;
}

/// Every event as one JSON line (`events.jsonl`), plus `epochs.csv` and `episodes.csv` for
/// spreadsheets and plotting scripts. Files are appended to, so a resumed run continues them.
pub struct FileSink {
    events: BufWriter<File>,
    epochs: csv::Writer<File>,
    episodes: csv::Writer<File>,
}

impl FileSink {
    /// Opens (or creates) the three files in `dir`.
    pub fn open(dir: &Path) -> std::io::Result<Self> {
        let append = |name: &str| -> std::io::Result<(File, bool)> {
            let path = dir.join(name);
            let fresh = !path.exists() || std::fs::metadata(&path)?.len() == 0;
            Ok((
                OpenOptions::new().create(true).append(true).open(path)?,
                fresh,
            ))
        };
        let csv_writer = |(file, fresh): (File, bool)| {
            csv::WriterBuilder::new()
                .has_headers(fresh)
                .from_writer(file)
        };
        Ok(Self {
            events: BufWriter::new(append("events.jsonl")?.0),
            epochs: csv_writer(append("epochs.csv")?),
            episodes: csv_writer(append("episodes.csv")?),
        })
    }
}

/// The run's log files, which [`FileSink`] writes and [`rewind_logs`] cuts back (and a
/// worker carries with each checkpoint).
pub const LOGS: [&str; 3] = ["events.jsonl", "epochs.csv", "episodes.csv"];

impl Event {
    /// The environment step it reports; none for progress and the run's end.
    fn step(&self) -> Option<u64> {
        match self {
            Event::Episode(e) => Some(e.step),
            Event::Epoch(e) => Some(e.step),
            Event::Checkpoint { step } | Event::Started { step, .. } => Some(*step),
            Event::Finished { .. } | Event::Progress { .. } => None,
        }
    }
}

/// Cuts the logs of the run in `dir` back to what they held when its checkpoint of `step`
/// was written, and answers the events kept: what a run resumed from that checkpoint will log
/// again (the episodes after it, a final evaluation under way) is dropped, so that the
/// resumed run's logs hold each event once, as an uninterrupted run's do. The cut is at that
/// checkpoint's event; a log without it (a crash between the checkpoint and its event)
/// keeps the events up to `step`. All three files are written again from the events kept
/// (`events.jsonl` as it was, figures being read back exactly, and the CSVs from it, however
/// far a crash had let them drift), synced, and each swapped in by a rename, so a crash here
/// leaves a log to cut again.
pub fn rewind_logs(dir: &Path, step: u64) -> std::io::Result<Vec<Event>> {
    let text = match std::fs::read(dir.join(LOGS[0])) {
        Ok(bytes) => String::from_utf8_lossy(&bytes).into_owned(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e),
    };
    // A line cut short by a crash does not parse, and is dropped.
    let logged: Vec<Event> = text
        .lines()
        .filter_map(|line| serde_json::from_str(line).ok())
        .collect();
    let kept = match logged
        .iter()
        .rposition(|e| matches!(e, Event::Checkpoint { step: s } if *s == step))
    {
        Some(at) => logged[..=at].to_vec(),
        None => logged
            .into_iter()
            .filter(|e| e.step().is_some_and(|s| s <= step))
            .collect(),
    };
    let fresh = dir.join("logs.tmp");
    if fresh.exists() {
        std::fs::remove_dir_all(&fresh)?;
    }
    std::fs::create_dir(&fresh)?;
    let mut sink = FileSink::open(&fresh)?;
    for event in &kept {
        sink.emit(event)?;
    }
    drop(sink);
    for log in LOGS {
        File::open(fresh.join(log))?.sync_all()?;
        std::fs::rename(fresh.join(log), dir.join(log))?;
    }
    #[cfg(unix)]
    File::open(dir)?.sync_all()?;
    std::fs::remove_dir(&fresh)?;
    Ok(kept)
}

/// `EpochRecord` flattened for CSV, whose rows cannot nest.
#[derive(Serialize)]
struct EpochRow {
    epoch: u64,
    step: u64,
    updates: u64,
    wall_time: f64,
    steps_per_second: f64,
    train_return: f64,
    train_cost: f64,
    test_return_mean: f64,
    test_return_std: f64,
    test_cost_mean: f64,
    test_cost_std: f64,
    alpha: f64,
    sigma: f64,
    q_loss: f64,
    cost_q_loss: f64,
    actor_loss: f64,
    entropy: f64,
    cost_threshold: f64,
    cumulative_return: f64,
    cumulative_cost: f64,
    sigma_p: f64,
    sigma_i: f64,
    sigma_d: f64,
}

impl Sink for FileSink {
    fn emit(&mut self, event: &Event) -> std::io::Result<()> {
        if matches!(event, Event::Progress { .. }) {
            return Ok(());
        }
        serde_json::to_writer(&mut self.events, event)?;
        self.events.write_all(b"\n")?;
        match event {
            Event::Episode(e) => self.episodes.serialize(e)?,
            Event::Epoch(e) => self.epochs.serialize(EpochRow {
                epoch: e.epoch,
                step: e.step,
                updates: e.updates,
                wall_time: e.wall_time,
                steps_per_second: e.steps_per_second,
                train_return: e.train_return,
                train_cost: e.train_cost,
                test_return_mean: e.test_return.mean,
                test_return_std: e.test_return.std,
                test_cost_mean: e.test_cost.mean,
                test_cost_std: e.test_cost.std,
                alpha: e.alpha,
                sigma: e.sigma,
                q_loss: e.q_loss,
                cost_q_loss: e.cost_q_loss,
                actor_loss: e.actor_loss,
                entropy: e.entropy,
                cost_threshold: e.cost_threshold,
                cumulative_return: e.cumulative_return,
                cumulative_cost: e.cumulative_cost,
                sigma_p: e.sigma_terms.map_or(f64::NAN, |t| t.p),
                sigma_i: e.sigma_terms.map_or(f64::NAN, |t| t.i),
                sigma_d: e.sigma_terms.map_or(f64::NAN, |t| t.d),
            })?,
            _ => {}
        }
        // Flushed per event so that a crash loses nothing already reported.
        self.events.flush()?;
        self.epochs.flush()?;
        self.episodes.flush()
    }
}

/// Collects events in memory (tests, and callers that post-process a run).
#[derive(Debug, Default)]
pub struct VecSink(pub Vec<Event>);

impl Sink for VecSink {
    fn emit(&mut self, event: &Event) -> std::io::Result<()> {
        self.0.push(event.clone());
        Ok(())
    }
}

/// Sends every event to each of several sinks.
pub struct Tee<'a>(pub Vec<&'a mut dyn Sink>);

impl Sink for Tee<'_> {
    fn emit(&mut self, event: &Event) -> std::io::Result<()> {
        self.0.iter_mut().try_for_each(|sink| sink.emit(event))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_epoch_without_episodes_or_updates_reads_back_from_its_json_line() {
        let spread = Spread::of([1.0, 3.0]);
        let record = EpochRecord {
            epoch: 0,
            step: 500,
            updates: 0,
            wall_time: 1.5,
            steps_per_second: 333.0,
            train_return: f64::NAN,
            train_cost: f64::NAN,
            test_return: spread,
            test_cost: spread,
            alpha: 1.0,
            sigma: 0.0,
            sigma_terms: None,
            q_loss: f64::NAN,
            cost_q_loss: f64::NAN,
            actor_loss: f64::NAN,
            entropy: f64::NAN,
            cost_threshold: f64::NAN,
            cumulative_return: 2.0,
            cumulative_cost: 0.0,
        };
        let line = serde_json::to_string(&Event::Epoch(record.clone())).expect("json");
        assert!(line.contains(r#""train_return":null"#), "{line}");
        let Event::Epoch(back) = serde_json::from_str(&line).expect("reads back") else {
            panic!("not an epoch: {line}");
        };
        assert!(back.train_return.is_nan() && back.q_loss.is_nan());
        assert_eq!(
            (back.step, back.test_return, back.cumulative_return),
            (500, spread, 2.0)
        );
    }

    #[test]
    fn a_log_without_its_checkpoints_event_is_cut_at_its_step_keeping_nans_and_not_torn_lines() {
        let dir = std::env::temp_dir().join(format!("polab-rewind-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let episode = |step: u64, ret: f64| {
            Event::Episode(EpisodeRecord {
                phase: Phase::Train,
                epoch: 0,
                step,
                ret,
                cost: 0.0,
                length: 30,
            })
        };
        let mut sink = FileSink::open(&dir).expect("files");
        // A reward that was NaN: the line holds a null, and still reads back.
        for event in [episode(30, f64::NAN), episode(60, 1.0), episode(90, 2.0)] {
            sink.emit(&event).expect("written");
        }
        drop(sink);
        let mut log = OpenOptions::new()
            .append(true)
            .open(dir.join(LOGS[0]))
            .expect("log");
        log.write_all(br#"{"event":"episode","pha"#)
            .expect("a torn line");

        let kept = rewind_logs(&dir, 60).expect("rewound");
        assert_eq!(kept.len(), 2, "{kept:?}");
        assert!(matches!(kept[0], Event::Episode(e) if e.ret.is_nan()));
        let lines = |name: &str| {
            let text = std::fs::read_to_string(dir.join(name)).expect("log");
            text.lines().count()
        };
        assert_eq!(lines(LOGS[0]), 2, "the torn line and step 90 are gone");
        assert_eq!(lines(LOGS[2]), 1 + 2, "the header and two rows");
        std::fs::remove_dir_all(&dir).expect("cleanup");
    }
}
