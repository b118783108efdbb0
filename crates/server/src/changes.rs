//! What changed in the store, told to whoever listens (the server's event stream,
//! `GET /api/stream`): jobs that changed state and executions that stored new points. Changes
//! are numbered, and the latest are kept, so that a listener that reconnects with the last
//! number it saw gets every change after it, or is told to start over when they are gone.
//!
//! One server process tells what passed through it: servers sharing one PostgreSQL store
//! each tell their own workers' changes.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, PoisonError};

use polab_api::{ExecutionId, ExperimentId, JobId, JobState};
use serde::Serialize;
use tokio::sync::{broadcast, watch};

/// How many of the latest changes a reconnecting listener can get back.
const KEPT: usize = 4096;
/// How many changes a listener may fall behind before it is told to start over.
const QUEUED: usize = 1024;

/// One change.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum Change {
    /// A job changed state.
    Job {
        /// The job.
        job: JobId,
        /// Its experiment.
        experiment: ExperimentId,
        /// Its new state.
        state: JobState,
        /// The execution of the attempt the change concerns, if there is one.
        execution: Option<ExecutionId>,
    },
    /// An execution stored points it did not hold before.
    Points {
        /// The job.
        job: JobId,
        /// Its experiment.
        experiment: ExperimentId,
        /// The execution.
        execution: ExecutionId,
        /// The series that grew.
        names: Vec<String>,
    },
}

impl Change {
    /// The event's name in the stream.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Job { .. } => "job",
            Self::Points { .. } => "points",
        }
    }
}

/// A change and its number.
#[derive(Debug, Clone)]
pub struct Numbered {
    /// Its number, from 1, in this process.
    pub seq: u64,
    /// The change.
    pub change: Arc<Change>,
}

/// What a new listener gets: the changes it missed (or `None`: too many, or from another run of
/// the server, so it must start over) and the changes from now on.
pub struct Subscription {
    /// The changes after the listener's last one, or `None` when it must start over.
    pub missed: Option<Vec<Numbered>>,
    /// The changes to come.
    pub receiver: broadcast::Receiver<Numbered>,
    /// The number of the latest change (0: none yet).
    pub latest: u64,
}

#[derive(Debug)]
struct Kept {
    latest: u64,
    recent: VecDeque<Numbered>,
}

/// The changes of this server process: cloned handles share them.
#[derive(Debug, Clone)]
pub struct Changes {
    inner: Arc<Inner>,
}

#[derive(Debug)]
struct Inner {
    /// Tells this run of the server from earlier ones in an event's id.
    run: u64,
    sender: broadcast::Sender<Numbered>,
    kept: Mutex<Kept>,
    /// Set when the server stops: listeners end, so that no open stream holds it up.
    closed: watch::Sender<bool>,
}

impl Default for Changes {
    fn default() -> Self {
        Self {
            inner: Arc::new(Inner {
                run: rand::random::<u32>().into(),
                sender: broadcast::channel(QUEUED).0,
                kept: Mutex::new(Kept {
                    latest: 0,
                    recent: VecDeque::with_capacity(KEPT),
                }),
                closed: watch::channel(false).0,
            }),
        }
    }
}

impl Changes {
    /// Tells every listener of `change`.
    pub fn publish(&self, change: Change) {
        let mut kept = self.kept();
        kept.latest += 1;
        let numbered = Numbered {
            seq: kept.latest,
            change: Arc::new(change),
        };
        if kept.recent.len() == KEPT {
            kept.recent.pop_front();
        }
        kept.recent.push_back(numbered.clone());
        // Sent under the lock, so that a subscriber sees each change once: in what it missed
        // or in its receiver. No listener is no error.
        let _ = self.inner.sender.send(numbered);
    }

    /// A new listener, which last saw the change of id `last_id` (an event id this process
    /// gave), or none.
    pub fn subscribe(&self, last_id: Option<&str>) -> Subscription {
        let kept = self.kept();
        let receiver = self.inner.sender.subscribe();
        let missed = last_id.and_then(|id| {
            let seq = self.seq_of(id)?;
            let oldest = kept.recent.front().map_or(kept.latest + 1, |n| n.seq);
            (seq <= kept.latest && seq + 1 >= oldest).then(|| {
                kept.recent
                    .iter()
                    .filter(|n| n.seq > seq)
                    .cloned()
                    .collect()
            })
        });
        Subscription {
            missed,
            receiver,
            latest: kept.latest,
        }
    }

    /// The id of change `seq` in the stream: `RUN-SEQ`.
    pub fn id(&self, seq: u64) -> String {
        format!("{}-{seq}", self.inner.run)
    }

    /// Ends every listener's stream, now and from now on: the server is stopping.
    pub fn close(&self) {
        self.inner.closed.send_replace(true);
    }

    /// Completes once [`close`](Self::close) has been called.
    pub async fn closed(&self) {
        let mut closed = self.inner.closed.subscribe();
        // The sender lives as long as `self`: waiting cannot fail.
        let _ = closed.wait_for(|c| *c).await;
    }

    /// How many listeners there are now.
    pub fn listeners(&self) -> usize {
        self.inner.sender.receiver_count()
    }

    fn seq_of(&self, id: &str) -> Option<u64> {
        let (run, seq) = id.trim().split_once('-')?;
        (run.parse::<u64>().ok()? == self.inner.run)
            .then(|| seq.parse().ok())
            .flatten()
    }

    fn kept(&self) -> std::sync::MutexGuard<'_, Kept> {
        // A panic while holding the lock leaves the queue whole: each step above is complete.
        self.inner
            .kept
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn points(n: i64) -> Change {
        Change::Points {
            job: JobId(1),
            experiment: ExperimentId(1),
            execution: ExecutionId(n),
            names: vec!["x".into()],
        }
    }

    fn executions(changes: &[Numbered]) -> Vec<i64> {
        changes
            .iter()
            .map(|n| match *n.change {
                Change::Points { execution, .. } => execution.0,
                Change::Job { .. } => -1,
            })
            .collect()
    }

    #[tokio::test]
    async fn a_listener_that_reconnects_gets_what_it_missed_once() {
        let changes = Changes::default();
        let mut first = changes.subscribe(None);
        assert!(first.missed.is_none(), "a new listener starts over");
        changes.publish(points(1));
        let seen = first.receiver.recv().await.expect("a change");
        drop(first);
        changes.publish(points(2));
        changes.publish(points(3));
        let mut again = changes.subscribe(Some(&changes.id(seen.seq)));
        assert_eq!(executions(&again.missed.expect("kept")), [2, 3]);
        changes.publish(points(4));
        assert_eq!(
            executions(&[again.receiver.recv().await.expect("live")]),
            [4]
        );
        assert_eq!(again.latest, 3);
    }

    #[test]
    fn ids_of_another_run_or_long_gone_changes_start_over() {
        let changes = Changes::default();
        changes.publish(points(1));
        let another_run = format!("{}-1", changes.inner.run + 1);
        assert!(changes.subscribe(Some(&another_run)).missed.is_none());
        assert!(changes.subscribe(Some(&changes.id(1))).missed.is_some());
        assert!(changes.subscribe(Some("garbage")).missed.is_none());
        assert!(
            changes.subscribe(Some(&changes.id(7))).missed.is_none(),
            "not given yet"
        );
        for n in 0..KEPT as i64 {
            changes.publish(points(n + 2));
        }
        assert!(
            changes.subscribe(Some(&changes.id(0))).missed.is_none(),
            "dropped"
        );
        let kept = changes
            .subscribe(Some(&changes.id(1)))
            .missed
            .expect("all kept");
        assert_eq!(kept.len(), KEPT);
    }

    #[tokio::test]
    async fn closing_ends_the_wait_of_every_listener() {
        let changes = Changes::default();
        let waiting = tokio::spawn({
            let changes = changes.clone();
            async move { changes.closed().await }
        });
        changes.close();
        waiting.await.expect("ended");
        changes.closed().await;
    }

    #[test]
    fn listeners_that_go_are_gone() {
        let changes = Changes::default();
        let a = changes.subscribe(None);
        let b = changes.subscribe(None);
        assert_eq!(changes.listeners(), 2);
        drop((a, b));
        assert_eq!(changes.listeners(), 0);
    }
}
