//! Where an update's work runs: the learner's threads, which task goes on which, and the
//! channels that carry what one task needs of another. [`crate::Sac::update`] says what is
//! computed; this module only places it, and places it the same way on every call.
//!
//! The three losses share no tracked tensor (the actor's sees frozen critics and detached
//! features), so each is built and differentiated on a thread of its own, and under a sequence
//! layer the targets on a fourth: the critics' loss needs them last. The MLP's targets are too
//! small for a thread of their own: with time slices as long as the update, a third thread on
//! two cores slowed it down. With a single thread beside the caller's and cost critics, both
//! critics' losses run on it in turn while the caller computes the targets and then the actor's
//! loss. With one thread allowed the same tasks run in turn, each channel's sender first.
//! Then the optimiser steps: each network's on its own thread again, the cost critics' on the
//! caller's beside one thread that took both critics' losses.
//!
//! Where a task runs never changes what it computes: a run's results do not depend on the
//! number of threads.

use std::sync::mpsc;

use crate::encoder::EncoderKind;

/// A value another task produces, asked for when it is needed: received from a channel,
/// joined from a task, or computed on the spot.
pub(crate) type Later<'a, T> = Box<dyn FnOnce() -> T + Send + 'a>;

/// The sending end for a value a task passes on to another, which may not exist.
pub(crate) struct Handoff<T>(Option<mpsc::Sender<T>>);

impl<T> Handoff<T> {
    /// Passes on `value()`, computed only when a task waits for it.
    pub(crate) fn send(&self, value: impl FnOnce() -> T) {
        if let Some(to) = &self.0 {
            to.send(value())
                .expect("the receiving task waits for what it is handed");
        }
    }
}

/// A twin critic's loss in two parts, so that its window features reach the actor's task before
/// it waits for its targets.
pub(crate) struct TwinLoss<F, L> {
    /// The features, tracked, and a copy for the actor's loss.
    pub features: F,
    /// The loss from the tracked features and what its targets need from another task.
    pub loss: L,
}

/// The learner's threads and the layout of an update's tasks on them.
pub(crate) struct Schedule {
    /// The threads beside the caller's, `None` on one thread. They live as long as the
    /// learner: a thread started per task paid for its first matmuls' buffers and pages in
    /// every update.
    workers: Option<rayon::ThreadPool>,
    /// The targets on a thread of their own (a sequence layer's, with workers).
    targets_apart: bool,
    /// Both critics' losses in turn on the one worker, beside the caller's targets.
    twins_together: bool,
}

impl Schedule {
    /// The layout for a learner with `kind` of encoder, cost critics when `constrained`,
    /// allowed `threads` threads.
    pub(crate) fn new(
        kind: EncoderKind,
        constrained: bool,
        threads: usize,
    ) -> Result<Self, rayon::ThreadPoolBuildError> {
        let lanes = task_threads(kind, constrained, threads);
        let workers = (lanes > 0)
            .then(|| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(lanes)
                    .thread_name(|i| format!("polab-update-{i}"))
                    .build()
            })
            .transpose()?;
        Ok(Self {
            workers,
            targets_apart: lanes > 0 && kind != EncoderKind::Mlp,
            twins_together: lanes == 1 && constrained,
        })
    }

    /// Runs an update's losses: `targets`, which hands the next actions on to the cost
    /// critics; the critics' and, under a cost limit, the cost critics' losses, which hand
    /// their features on to the actor's; and the actor's loss, on the caller's thread. Returns
    /// the three losses' results.
    pub(crate) fn losses<'a, Y, N, F, S, C, A>(
        &self,
        targets: impl FnOnce(&Handoff<N>) -> Y + Send + 'a,
        critic: TwinLoss<
            impl FnOnce() -> (F, S) + Send + 'a,
            impl FnOnce(F, Later<'a, Y>) -> C + Send + 'a,
        >,
        cost: Option<
            TwinLoss<
                impl FnOnce() -> (F, S) + Send + 'a,
                impl FnOnce(F, Later<'a, N>) -> C + Send + 'a,
            >,
        >,
        actor: impl FnOnce(Later<'a, S>, Option<Later<'a, S>>) -> A,
    ) -> (C, Option<C>, A)
    where
        Y: Send + 'a,
        N: Send + 'a,
        F: Send + 'a,
        S: Send + 'a,
        C: Send + 'a,
    {
        let (targets_apart, twins_together) = (self.targets_apart, self.twins_together);
        in_scope(self.workers.as_ref(), |s| {
            let constrained = cost.is_some();
            let (next_tx, next_rx) = mpsc::channel();
            let (features_tx, features_rx) = mpsc::channel();
            let (cost_features_tx, cost_features_rx) = mpsc::channel();
            let next_actions = Handoff(constrained.then_some(next_tx));
            let targets = move || targets(&next_actions);
            let (y_tx, y_rx) = mpsc::channel();
            let (y, targets_here): (Later<'a, Y>, _) = if targets_apart {
                let task = Task::start(s, targets);
                (Box::new(move || task.join()), None)
            } else if twins_together {
                let received = move || y_rx.recv().expect("the caller sends the targets");
                (Box::new(received), Some(targets))
            } else {
                (Box::new(targets), None)
            };
            let critic_loss = critic.loss;
            let critic_loss = move |features| critic_loss(features, y);
            let critic_features = critic.features;
            let critic_features = move || shared(critic_features, &features_tx);
            let (cost_features, cost_loss) = cost
                .map(|cost| {
                    let features = cost.features;
                    let loss = cost.loss;
                    let next: Later<'a, N> = Box::new(move || {
                        next_rx
                            .recv()
                            .expect("the targets' task sends the next actions")
                    });
                    (
                        move || shared(features, &cost_features_tx),
                        move |tracked| loss(tracked, next),
                    )
                })
                .unzip();
            let twins: Later<'a, (C, Option<C>)> = if twins_together {
                // The cost critics' loss first: its targets need only the next actions, the
                // first of what the caller computes.
                let both = Task::start(s, move || {
                    let features = critic_features();
                    let cost_features = cost_features.map(|f| f());
                    let cost = cost_loss.zip(cost_features).map(|(loss, f)| loss(f));
                    (critic_loss(features), cost)
                });
                Box::new(move || both.join())
            } else {
                let critic = Task::start(s, move || critic_loss(critic_features()));
                let cost = cost_loss
                    .zip(cost_features)
                    .map(|(loss, features)| Task::start(s, move || loss(features())));
                Box::new(move || (critic.join(), cost.map(Task::join)))
            };
            if let Some(targets) = targets_here {
                // The send fails only when the critics' task panicked; the scope re-raises that.
                drop(y_tx.send(targets()));
            }
            let received = "the critics' tasks send their features";
            let features: Later<'a, S> = Box::new(move || features_rx.recv().expect(received));
            let cost_features = constrained.then(|| -> Later<'a, S> {
                Box::new(move || cost_features_rx.recv().expect(received))
            });
            let actor = actor(features, cost_features);
            let (critic, cost) = twins();
            (critic, cost, actor)
        })
    }

    /// Runs an update's optimiser steps: the critics' and the cost critics' each on a thread
    /// of its own (the cost critics' on the caller's when one worker took both critics'
    /// losses), the actor's on the caller's.
    pub(crate) fn steps(
        &self,
        critic: impl FnOnce() + Send,
        cost: Option<impl FnOnce() + Send>,
        actor: impl FnOnce(),
    ) {
        let twins_together = self.twins_together;
        in_scope(self.workers.as_ref(), |s| {
            let critic = Task::start(s, critic);
            let cost = cost.map(|cost| Task::start(s.filter(|_| !twins_together), cost));
            actor();
            critic.join();
            cost.map(Task::join);
        });
    }
}

/// A critic's tracked features from `features`, after sending their copy to the actor's task.
fn shared<F, S>(features: impl FnOnce() -> (F, S), to_actor: &mpsc::Sender<S>) -> F {
    let (tracked, copy) = features();
    to_actor
        .send(copy)
        .expect("the actor's task waits for the critics' features");
    tracked
}

/// Threads for the update's tasks beside the caller's own (the actor's), for a learner allowed
/// `threads`: one per task that runs at once (the critics', the cost critics' when
/// `constrained`, the targets' under a sequence layer), so that every task starts when it is
/// spawned and no idle worker spins beside them.
///
/// A sequence layer's update keeps that many on any number of cores: its fused layers split
/// their work into pieces for every core anyway. The MLP's tasks are all its parallelism, and
/// a runnable thread more than the cores is a task waiting on the run queue: it gets at most
/// one per core beside the caller's. On two cores its constrained update is faster with one
/// thread running both critics' losses in turn than with a thread for each (README, "Learner
/// speed").
fn task_threads(kind: EncoderKind, constrained: bool, threads: usize) -> usize {
    if threads < 2 {
        return 0;
    }
    let tasks = 1 + usize::from(constrained) + usize::from(kind != EncoderKind::Mlp);
    match kind {
        EncoderKind::Mlp => tasks.min(threads - 1),
        _ => tasks,
    }
}

/// `work` in a scope of the learner's threads, or on this one alone when it has none.
fn in_scope<'scope, R>(
    workers: Option<&rayon::ThreadPool>,
    work: impl FnOnce(Option<&rayon::Scope<'scope>>) -> R,
) -> R {
    match workers {
        Some(pool) => pool.in_place_scope(|s| work(Some(s))),
        None => work(None),
    }
}

/// A part of an update, on one of the learner's threads, or done at once on this one when the
/// learner keeps to one thread (`POLAB_THREADS=1`, as a worker running one job per core does).
///
/// There are as many threads as tasks that run at once, so every task starts when it is
/// spawned, and one waiting on another's channel never holds up a task that has no thread.
enum Task<T> {
    Running(mpsc::Receiver<T>),
    Done(T),
}

impl<T: Send> Task<T> {
    fn start<'scope>(
        scope: Option<&rayon::Scope<'scope>>,
        work: impl FnOnce() -> T + Send + 'scope,
    ) -> Self
    where
        T: 'scope,
    {
        match scope {
            Some(scope) => {
                let (done, result) = mpsc::sync_channel(1);
                // The send fails only when the caller has panicked and gone; nothing waits then.
                scope.spawn(move |_| drop(done.send(work())));
                Self::Running(result)
            }
            None => Self::Done(work()),
        }
    }

    /// The task's result; a task that panicked is re-raised by the scope, after this.
    fn join(self) -> T {
        match self {
            Self::Running(result) => result.recv().expect("an update task panicked"),
            Self::Done(value) => value,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs a stand-in update whose tasks pass numbers along every channel, and returns what
    /// each loss saw.
    fn stand_in(schedule: &Schedule, constrained: bool) -> (i32, Option<i32>, i32) {
        let cost = constrained.then_some(TwinLoss {
            features: || (20, 2),
            loss: |tracked: i32, next: Later<'_, i32>| tracked + next(),
        });
        schedule.losses(
            |next: &Handoff<i32>| {
                next.send(|| 300);
                4000
            },
            TwinLoss {
                features: || (10, 1),
                loss: |tracked: i32, y: Later<'_, i32>| tracked + y(),
            },
            cost,
            |features: Later<'_, i32>, cost: Option<Later<'_, i32>>| {
                features() + cost.map_or(0, |f| f())
            },
        )
    }

    #[test]
    fn every_layout_hands_each_task_what_it_waits_for() {
        for kind in [EncoderKind::Mlp, EncoderKind::Gru] {
            for constrained in [false, true] {
                for threads in 1..=4 {
                    let schedule = Schedule::new(kind, constrained, threads).expect("threads");
                    let expected = if constrained {
                        (4010, Some(320), 3)
                    } else {
                        (4010, None, 1)
                    };
                    assert_eq!(
                        stand_in(&schedule, constrained),
                        expected,
                        "{kind:?}, constrained {constrained}, {threads} threads"
                    );
                }
            }
        }
    }

    #[test]
    fn the_mlp_gets_a_worker_per_core_beside_the_caller_and_a_sequence_layer_one_per_task() {
        assert_eq!(task_threads(EncoderKind::Mlp, true, 1), 0);
        assert_eq!(task_threads(EncoderKind::Mlp, true, 2), 1);
        assert_eq!(task_threads(EncoderKind::Mlp, true, 8), 2);
        assert_eq!(task_threads(EncoderKind::Mlp, false, 8), 1);
        assert_eq!(task_threads(EncoderKind::Attention, true, 2), 3);
        assert_eq!(task_threads(EncoderKind::Gru, false, 2), 2);
    }
}
