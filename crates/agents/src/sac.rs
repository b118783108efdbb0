//! Safety-aware soft actor-critic (thesis algorithm 1): SAC (Haarnoja et al. 2018b) with twin
//! cost critics and a Lagrange multiplier sigma on the cost constraint.

use std::path::Path;
use std::sync::mpsc;

use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::duals::{Alpha, CostLimitSchedule, Sigma, discounted_limit};
use crate::encoder::{EncoderConfig, EncoderKind};
use crate::networks::{Actor, TwinQ};
use crate::replay::Batch;
use crate::target::polyak;

/// Every setting of the learner. Defaults follow the thesis's appendix A where it gives one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SacConfig {
    /// The networks' architecture.
    pub encoder: EncoderConfig,
    /// Discount factor gamma (0.99, table A.1).
    pub gamma: f64,
    /// Target smoothing coefficient tau (0.005, table A.1).
    pub tau: f64,
    /// Transitions per gradient step (256, table A.1).
    pub batch_size: usize,
    /// Adam learning rate of the actor and all critics (0.001, table A.2).
    pub learning_rate: f64,
    /// Adam's epsilon (1e-8 as in PyTorch; Burn's own default is 1e-5).
    pub adam_epsilon: f64,
    /// Initial entropy temperature alpha.
    pub initial_alpha: f64,
    /// `true`: alpha is tuned towards the target entropy -|A|; `false`: fixed at `initial_alpha`.
    pub tune_alpha: bool,
    /// Learning rate of log alpha.
    pub alpha_learning_rate: f64,
    /// The episodic cost limit d; `None` trains unconstrained, with no cost critics. Reads a
    /// number, or `null` or `"none"` (TOML has no null: a grid of limits needs a word for it).
    #[serde(deserialize_with = "limit_or_none")]
    pub cost_limit: Option<f64>,
    /// Optionally start from a looser limit and tighten to `cost_limit` (thesis 7.9).
    pub cost_limit_schedule: Option<CostLimitSchedule>,
    /// Initial safety temperature sigma.
    pub initial_sigma: f64,
    /// Learning rate of sigma, in sigma per unit of cost-critic excess per update.
    pub sigma_learning_rate: f64,
}

fn limit_or_none<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Limit {
        Number(f64),
        Word(String),
    }
    match Option::<Limit>::deserialize(d)? {
        None => Ok(None),
        Some(Limit::Number(d)) => Ok(Some(d)),
        Some(Limit::Word(w)) if w.eq_ignore_ascii_case("none") => Ok(None),
        Some(Limit::Word(w)) => Err(serde::de::Error::custom(format!(
            "cost_limit must be a number or \"none\", got \"{w}\""
        ))),
    }
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            encoder: EncoderConfig::default(),
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            learning_rate: 1e-3,
            adam_epsilon: 1e-8,
            initial_alpha: 1.0,
            tune_alpha: true,
            alpha_learning_rate: 1e-3,
            cost_limit: None,
            cost_limit_schedule: None,
            initial_sigma: 0.0,
            sigma_learning_rate: 1e-3,
        }
    }
}

impl SacConfig {
    /// Checks every value, naming the field at fault.
    pub fn validate(&self) -> Result<(), String> {
        self.encoder.validate()?;
        let in_unit = |name: &str, v: f64| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(format!("{name} must lie in [0, 1], got {v}"))
            }
        };
        let positive = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("{name} must be a positive number, got {v}"))
            }
        };
        in_unit("gamma", self.gamma)?;
        in_unit("tau", self.tau)?;
        positive("learning_rate", self.learning_rate)?;
        positive("adam_epsilon", self.adam_epsilon)?;
        positive("initial_alpha", self.initial_alpha)?;
        positive("alpha_learning_rate", self.alpha_learning_rate)?;
        positive("sigma_learning_rate", self.sigma_learning_rate)?;
        if self.batch_size == 0 {
            return Err("batch_size must be at least 1".into());
        }
        if !(self.initial_sigma.is_finite() && self.initial_sigma >= 0.0) {
            return Err(format!(
                "initial_sigma must be >= 0, got {}",
                self.initial_sigma
            ));
        }
        if let Some(d) = self.cost_limit
            && !(d.is_finite() && d >= 0.0)
        {
            return Err(format!("cost_limit must be a non-negative number, got {d}"));
        }
        if let Some(s) = &self.cost_limit_schedule {
            let Some(d) = self.cost_limit else {
                return Err("cost_limit_schedule needs a cost_limit".into());
            };
            if s.start.is_nan() || s.start < d {
                return Err(format!(
                    "cost_limit_schedule.start must be >= cost_limit ({d}), got {}",
                    s.start
                ));
            }
            if s.shape == crate::duals::ScheduleShape::Exponential
                && s.start.is_finite()
                && d <= 0.0
            {
                return Err(
                    "an exponential cost_limit_schedule needs a positive cost_limit".into(),
                );
            }
        }
        Ok(())
    }
}

/// The sizes a learner is built for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Dims {
    /// Window length L.
    pub len: usize,
    /// Features per frame H.
    pub obs: usize,
    /// Action components |A|.
    pub action: usize,
    /// Steps of an episode, to turn the episodic cost limit into the critic's (see
    /// [`discounted_limit`]).
    pub horizon: usize,
}

/// What one gradient step measured.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct UpdateStats {
    /// Mean squared TD error of the twin Q networks (summed over the two).
    pub q_loss: f64,
    /// The same for the twin cost critics (0 when unconstrained).
    pub cost_q_loss: f64,
    /// The actor's Lagrangian loss (equation 5.9).
    pub actor_loss: f64,
    /// Policy entropy estimate, `-mean log pi`.
    pub entropy: f64,
    /// Entropy temperature after the step.
    pub alpha: f64,
    /// Safety temperature after the step.
    pub sigma: f64,
    /// Mean `min(Q1, Q2)` of the policy's actions.
    pub q_mean: f64,
    /// Mean pessimistic cost estimate `max(Qc1, Qc2)` of the policy's actions.
    pub cost_q_mean: f64,
    /// The discounted threshold sigma compared the cost estimate with.
    pub cost_threshold: f64,
}

/// Why a gradient step was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UpdateError {
    /// A loss was NaN or infinite; no parameter was changed by the step.
    #[error(
        "the {which} loss is {value} (not finite) at update {update}; the networks were left as they were"
    )]
    NonFiniteLoss {
        /// Which loss.
        which: &'static str,
        /// Its value.
        value: f64,
        /// The update's number.
        update: u64,
    },
}

/// The cost critics and their dual, present only under a cost limit.
struct Safety {
    critic: TwinQ,
    target: TwinQ,
    optim: ModuleOptimizer,
    sigma: Sigma,
    limit: f64,
}

/// The learner: networks, targets, optimizers and dual variables.
pub struct Sac {
    config: SacConfig,
    dims: Dims,
    device: Device,
    actor: Actor,
    critic: TwinQ,
    target: TwinQ,
    actor_optim: ModuleOptimizer,
    critic_optim: ModuleOptimizer,
    safety: Option<Safety>,
    alpha: Alpha,
    updates: u64,
    /// The threads an update's tasks run on, `None` on one thread (see [`Task`]).
    workers: Option<rayon::ThreadPool>,
}

impl std::fmt::Debug for Sac {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sac")
            .field("dims", &self.dims)
            .field("updates", &self.updates)
            .finish_non_exhaustive()
    }
}

/// Parameter counts of the networks (thesis figure 7.12).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ParamCounts {
    /// The actor.
    pub actor: usize,
    /// Both Q networks.
    pub critics: usize,
    /// Both cost critics (0 when unconstrained).
    pub cost_critics: usize,
}

impl Sac {
    /// A learner with networks initialised from `seed` on `device`, a base (non-autodiff)
    /// device; gradients are taken on its autodiff twin.
    pub fn new(config: SacConfig, dims: Dims, device: &Device, seed: u64) -> Result<Self, String> {
        // Burn draws initial weights from one process-wide generator: seeding it and drawing
        // every weight under one lock keeps learners built on parallel threads (tests, a worker
        // running several jobs) reproducible.
        static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let _guard = INIT
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        device.seed(seed);
        config.validate()?;
        let base = device.clone();
        let ad = base.clone().autodiff();
        let optim = || crate::fused::Adam::optimizer(config.adam_epsilon as f32);
        let twin = || {
            materialized(TwinQ::new(
                &config.encoder,
                dims.len,
                dims.obs,
                dims.action,
                &ad,
            ))
        };
        let actor = materialized(Actor::new(
            &config.encoder,
            dims.len,
            dims.obs,
            dims.action,
            &ad,
        ));
        let critic = twin();
        let lanes = task_threads(
            config.encoder.kind,
            config.cost_limit.is_some(),
            crate::threads(),
        );
        let workers = (lanes > 0)
            .then(|| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(lanes)
                    .thread_name(|i| format!("polab-update-{i}"))
                    .build()
                    .map_err(|e| format!("cannot start the update's threads: {e}"))
            })
            .transpose()?;
        let safety = config.cost_limit.map(|d| {
            let critic = twin();
            Safety {
                target: critic.valid(),
                critic,
                optim: optim(),
                sigma: Sigma::new(config.initial_sigma),
                limit: d,
            }
        });
        Ok(Self {
            actor,
            target: critic.valid(),
            critic,
            actor_optim: optim(),
            critic_optim: optim(),
            safety,
            alpha: Alpha::new(
                config.initial_alpha,
                config.tune_alpha,
                -(dims.action as f64),
            ),
            updates: 0,
            workers,
            config,
            dims,
            device: base,
        })
    }

    /// The sizes the learner was built for.
    pub fn dims(&self) -> Dims {
        self.dims
    }

    /// The configuration.
    pub fn config(&self) -> &SacConfig {
        &self.config
    }

    /// Gradient steps taken so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The entropy temperature.
    pub fn alpha(&self) -> f64 {
        self.alpha.value()
    }

    /// The safety temperature (0 when unconstrained).
    pub fn sigma(&self) -> f64 {
        self.safety.as_ref().map_or(0.0, |s| s.sigma.value())
    }

    /// Parameter counts per network.
    pub fn param_counts(&self) -> ParamCounts {
        ParamCounts {
            actor: self.actor.num_params(),
            critics: self.critic.num_params(),
            cost_critics: self.safety.as_ref().map_or(0, |s| s.critic.num_params()),
        }
    }

    fn window_tensor(&self, data: &[f32], rows: usize) -> Tensor<3> {
        Tensor::from_data(
            TensorData::new(data.to_vec(), [rows, self.dims.len, self.dims.obs]),
            &self.device,
        )
    }

    fn column(&self, data: &[f32]) -> Tensor<2> {
        Tensor::from_data(
            TensorData::new(data.to_vec(), [data.len(), 1]),
            &self.device,
        )
    }

    fn noise(&self, rows: usize, rng: &mut impl Rng) -> Tensor<2> {
        let values: Vec<f32> = (0..rows * self.dims.action)
            .map(|_| rng.sample(StandardNormal))
            .collect();
        Tensor::from_data(
            TensorData::new(values, [rows, self.dims.action]),
            &self.device,
        )
    }

    /// Actions for `rows` windows (`[rows, L, H]` row-major): sampled from the policy when
    /// `explore`, else the deterministic `tanh(mean)`.
    pub fn act(&self, windows: &[f32], rows: usize, explore: bool, rng: &mut impl Rng) -> Vec<f32> {
        let actor = self.actor.valid();
        let window = self.window_tensor(windows, rows);
        let action = if explore {
            actor.sample(window, self.noise(rows, rng)).action
        } else {
            actor.deterministic(window)
        };
        action
            .into_data()
            .try_into_vec::<f32>()
            .expect("the actor outputs f32")
    }

    /// The critic's cost threshold at environment step `step`.
    fn cost_threshold(&self, d: f64, step: u64) -> f64 {
        let episodic = self
            .config
            .cost_limit_schedule
            .map_or(d, |s| s.limit_at(d, step));
        discounted_limit(episodic, self.config.gamma, self.dims.horizon)
    }

    /// One gradient step on `batch` (algorithm 1's inner loop): the critics, the cost critics,
    /// the actor, then alpha and sigma, then the targets. Every loss is computed from the
    /// parameters as they were before the step, as in Haarnoja et al.'s reference
    /// implementation, so that a non-finite loss is caught before anything changes. `step` is
    /// the environment step, for the cost-limit schedule.
    pub fn update(
        &mut self,
        batch: &Batch,
        step: u64,
        rng: &mut impl Rng,
    ) -> Result<UpdateStats, UpdateError> {
        let rows = batch.size;
        let gamma = self.config.gamma;
        let lr = self.config.learning_rate;
        let alpha = self.alpha.value();
        let updates = self.updates;
        let window = self.window_tensor(&batch.windows, rows);
        let next_window = self.window_tensor(&batch.next_windows, rows);
        let action = Tensor::from_data(
            TensorData::new(batch.actions.clone(), [rows, self.dims.action]),
            &self.device,
        );
        let not_done = self.column(&batch.not_done);
        let rewards = self.column(&batch.rewards);
        let costs = self.column(&batch.costs);
        let next_noise = self.noise(rows, rng);
        let actor_noise = self.noise(rows, rng);

        // The three losses share no tracked tensor (the actor's sees frozen critics and detached
        // features), so each is built and differentiated on a thread of its own, and under a
        // sequence layer the targets on a fourth: the critics' loss needs them last. (The
        // MLP's targets are too small for that: a third thread on two cores made its update
        // 20% slower, time slices being as long as the update.) With a single thread beside
        // the caller's and cost critics, both critics' losses run on it in turn while the
        // caller computes the targets and then the actor's loss (see [`task_threads`]).
        // Channels carry what one needs of another: the next actions for the cost targets,
        // the critics' window features for the actor's loss. With one thread allowed the same
        // tasks run in turn, each channel's sender first. Nothing is stepped until every loss
        // is known to be finite.
        let workers = self.workers.as_ref();
        let lanes = workers.map_or(0, rayon::ThreadPool::current_num_threads);
        let targets_apart = lanes > 0 && self.config.encoder.kind != EncoderKind::Mlp;
        let twins_together = lanes == 1 && self.safety.is_some();
        let (actor, critic, target) = (&self.actor, &self.critic, &self.target);
        let safety = self.safety.as_ref();
        let (window, next_window, action, not_done) = (&window, &next_window, &action, &not_done);
        let (critic_step, cost_step, actor_step) = in_scope(workers, |s| {
            let (next_tx, next_rx) = mpsc::channel();
            let (features_tx, features_rx) = mpsc::channel();
            let (cost_features_tx, cost_features_rx) = mpsc::channel();
            // Targets, without a graph: y = r + gamma (1 - done) (min Q'(s', a') - alpha
            // log pi(a'|s')), a' ~ pi(s'). A truncated step keeps not_done = 1: its s' is a
            // real state to bootstrap from.
            let targets = move || {
                let next = actor.valid().sample(next_window.clone(), next_noise);
                if safety.is_some() {
                    next_tx
                        .send(next.action.clone())
                        .expect("the cost critics' task waits for the next actions");
                }
                let (t1, t2) = target.forward(next_window.clone(), next.action);
                let soft_next = t1.min_pair(t2) - next.log_prob * alpha;
                rewards + not_done.clone() * soft_next * gamma
            };
            let (y_tx, y_rx) = mpsc::channel();
            let (targets, targets_here): (Box<dyn FnOnce() -> Tensor<2> + Send>, _) =
                if targets_apart {
                    let task = Task::start(s, targets);
                    (Box::new(move || task.join()), None)
                } else if twins_together {
                    let received = move || y_rx.recv().expect("the caller sends the targets");
                    (Box::new(received), Some(targets))
                } else {
                    (Box::new(targets), None)
                };
            let critic_td =
                move |features| td_step(critic, features, action, "critic", updates, targets);
            // Cost critics: y_c = c + gamma (1 - done) max(Qc1', Qc2')(s', a'), pessimistic
            // about cost as the thesis's negated "safety bonus" with clipped double Q is.
            let cost_td = safety.map(|safety| {
                move |features| {
                    td_step(
                        &safety.critic,
                        features,
                        action,
                        "cost critic",
                        updates,
                        || {
                            let next_action = next_rx
                                .recv()
                                .expect("the targets' task sends the next actions");
                            let (c1, c2) = safety.target.forward(next_window.clone(), next_action);
                            costs + not_done.clone() * c1.max_pair(c2) * gamma
                        },
                    )
                }
            });
            let critic_features = move || shared_features(critic, window, &features_tx);
            let cost_features = safety
                .map(|safety| move || shared_features(&safety.critic, window, &cost_features_tx));
            let twins: Box<dyn FnOnce() -> (TdStep, Option<TdStep>) + Send> = if twins_together {
                // The cost critics first: their targets need only the next actions, the first
                // of what the caller computes.
                let both = Task::start(s, move || {
                    let features = critic_features();
                    let cost_features = cost_features.map(|f| f());
                    let cost_step = cost_td.zip(cost_features).map(|(td, f)| td(f));
                    (critic_td(features), cost_step)
                });
                Box::new(move || both.join())
            } else {
                let critic_step = Task::start(s, move || critic_td(critic_features()));
                let cost_step = cost_td
                    .zip(cost_features)
                    .map(|(td, features)| Task::start(s, move || td(features())));
                Box::new(move || (critic_step.join(), cost_step.map(Task::join)))
            };
            if let Some(targets) = targets_here {
                // The send fails only when the critics' task panicked; the scope re-raises that.
                drop(y_tx.send(targets()));
            }
            let actor_step = actor_step(
                actor,
                critic,
                safety,
                window,
                actor_noise,
                alpha,
                &features_rx,
                &cost_features_rx,
                updates,
            );
            let (critic_step, cost_step) = twins();
            (critic_step, cost_step, actor_step)
        });
        let (q_loss, critic_grads) = critic_step?;
        let (cost_q_loss, cost_grads) = cost_step.transpose()?.unzip();
        let actor_step = actor_step?;

        // Every loss is finite: apply the steps, each network's on its own thread as well, but
        // for the cost critics' on the caller's beside one thread that took both critics'
        // losses.
        let tau = self.config.tau;
        let threshold = self
            .safety
            .as_ref()
            .map(|s| self.cost_threshold(s.limit, step));
        let (actor, actor_optim) = (&mut self.actor, &mut self.actor_optim);
        let (critic, critic_optim, target) =
            (&mut self.critic, &mut self.critic_optim, &mut self.target);
        in_scope(workers, |s| {
            let critic = Task::start(s, || {
                *critic = critic_optim.step(lr, critic.clone(), critic_grads);
                *target = polyak(target.clone(), critic, tau);
            });
            let cost = self.safety.as_mut().zip(cost_grads).map(|(safety, grads)| {
                Task::start(s.filter(|_| !twins_together), move || {
                    safety.critic = safety.optim.step(lr, safety.critic.clone(), grads);
                    safety.target = polyak(safety.target.clone(), &safety.critic, tau);
                })
            });
            *actor = actor_optim.step(lr, actor.clone(), actor_step.grads);
            critic.join();
            cost.map(Task::join);
        });
        self.alpha
            .update(actor_step.mean_log_prob, self.config.alpha_learning_rate);

        let mut stats = UpdateStats {
            q_loss,
            actor_loss: actor_step.loss,
            entropy: -actor_step.mean_log_prob,
            alpha: self.alpha.value(),
            q_mean: actor_step.q_mean,
            ..UpdateStats::default()
        };
        if let (Some(safety), Some(value), Some(cost_q_mean), Some(threshold)) = (
            self.safety.as_mut(),
            cost_q_loss,
            actor_step.cost_q_mean,
            threshold,
        ) {
            safety
                .sigma
                .update(cost_q_mean, threshold, self.config.sigma_learning_rate);
            stats.cost_q_loss = value;
            stats.cost_q_mean = cost_q_mean;
            stats.cost_threshold = threshold;
            stats.sigma = safety.sigma.value();
        }
        self.updates += 1;
        Ok(stats)
    }
}

/// Threads for the update's tasks beside the caller's own (the actor's), for a learner allowed
/// `threads`: one per task that runs at once (the critics', the cost critics' when
/// `constrained`, the targets' under a sequence layer), so that every task starts when it is
/// spawned and no idle worker spins beside them.
///
/// A sequence layer's update keeps that many on any number of cores: its fused layers split
/// their work into pieces for every core anyway. The MLP's tasks are all its parallelism, and
/// a runnable thread more than the cores is a task waiting on the run queue: it gets at most
/// one per core beside the caller's. On two cores its constrained update ran 125-131 updates
/// per second with a thread for each critics' loss and 142-144 with one running both in turn
/// (README, "Learner speed").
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
/// The threads live as long as the learner: a thread started per task paid for its first
/// matmuls' buffers and pages in every update.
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

/// `Err` naming the loss when `value` is not finite.
fn finite(which: &'static str, value: f64, update: u64) -> Result<f64, UpdateError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(UpdateError::NonFiniteLoss {
            which,
            value,
            update,
        })
    }
}

/// A twin critic's loss and its gradients.
type TdStep = Result<(f64, GradientsParams), UpdateError>;

/// `critic`'s features of `window`, tracked, after sending a detached copy to the actor's task.
fn shared_features(
    critic: &TwinQ,
    window: &Tensor<3>,
    to_actor: &mpsc::Sender<[Tensor<2>; 2]>,
) -> [Tensor<2>; 2] {
    let features = critic.features(window.clone().autodiff());
    to_actor
        .send(features.clone().map(Tensor::detach))
        .expect("the actor's thread waits for the critics' features");
    features
}

/// A twin critic's loss, the mean squared TD error of both networks against the targets
/// `y()`, and its gradients, from its features of the window. The estimates are made before
/// the targets are asked for, so that this loss waits for them no longer than it must.
fn td_step(
    critic: &TwinQ,
    features: [Tensor<2>; 2],
    action: &Tensor<2>,
    which: &'static str,
    update: u64,
    y: impl FnOnce() -> Tensor<2>,
) -> TdStep {
    let (q1, q2) = critic.heads(features, action.clone().autodiff());
    let y = y().autodiff();
    let loss = (q1 - y.clone()).powi_scalar(2).mean() + (q2 - y).powi_scalar(2).mean();
    let value = finite(which, scalar(&loss), update)?;
    Ok((value, GradientsParams::from_grads(loss.backward(), critic)))
}

/// The actor's loss and what the duals need of it, computed before any network steps.
struct ActorStep {
    loss: f64,
    grads: GradientsParams,
    mean_log_prob: f64,
    q_mean: f64,
    cost_q_mean: Option<f64>,
}

/// The actor's loss (equation 5.9), `alpha log pi - min Q + sigma max Qc`, with frozen critics
/// (their gradients flow to the action, not to their weights) over the window features the
/// critics' threads send, and its gradients.
#[allow(clippy::too_many_arguments)]
fn actor_step(
    actor: &Actor,
    critic: &TwinQ,
    safety: Option<&Safety>,
    window: &Tensor<3>,
    noise: Tensor<2>,
    alpha: f64,
    features: &mpsc::Receiver<[Tensor<2>; 2]>,
    cost_features: &mpsc::Receiver<[Tensor<2>; 2]>,
    update: u64,
) -> Result<ActorStep, UpdateError> {
    let received = "the critics' threads send their features";
    let sample = actor.sample(window.clone().autodiff(), noise.autodiff());
    let (p1, p2) = critic
        .clone()
        .no_grad()
        .heads(features.recv().expect(received), sample.action.clone());
    let q_pi = p1.min_pair(p2);
    let mut loss = sample.log_prob.clone() * alpha - q_pi.clone();
    let cost_pi = safety.map(|safety| {
        let (c1, c2) = safety
            .critic
            .clone()
            .no_grad()
            .heads(cost_features.recv().expect(received), sample.action.clone());
        (c1.max_pair(c2), safety.sigma.value())
    });
    if let Some((cost_pi, sigma)) = &cost_pi {
        loss = loss + cost_pi.clone() * *sigma;
    }
    let loss = loss.mean();
    let value = finite("actor", scalar(&loss), update)?;
    Ok(ActorStep {
        loss: value,
        grads: GradientsParams::from_grads(loss.backward(), actor),
        mean_log_prob: scalar(&sample.log_prob.mean()),
        q_mean: scalar(&q_pi.mean()),
        cost_q_mean: cost_pi.map(|(c, _)| scalar(&c.mean())),
    })
}

/// `module` with every parameter drawn now. Burn initialises parameters lazily, at first use,
/// which would draw from its generator outside the lock held in [`Sac::new`].
fn materialized<M: Module>(module: M) -> M {
    struct Touch;
    impl burn::module::ModuleVisitor for Touch {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            let _ = param.val();
        }
    }
    module.visit(&mut Touch);
    module
}

/// The dual variables and counters of a checkpoint.
#[derive(Serialize, Deserialize)]
struct Duals {
    alpha: Alpha,
    sigma: Option<Sigma>,
    updates: u64,
}

impl Sac {
    /// Writes networks, targets, optimizer states and duals into `dir` (burnpack files and
    /// `duals.json`).
    pub(crate) fn save(&self, dir: &Path) -> Result<(), String> {
        let err = |what: &str, e: &dyn std::fmt::Display| format!("saving {what}: {e}");
        self.actor
            .clone()
            .save_file(dir.join("actor.bpk"))
            .map_err(|e| err("actor", &e))?;
        self.critic
            .clone()
            .save_file(dir.join("critic.bpk"))
            .map_err(|e| err("critic", &e))?;
        self.target
            .clone()
            .save_file(dir.join("critic_target.bpk"))
            .map_err(|e| err("target", &e))?;
        self.actor_optim
            .save(dir.join("actor_optim.bpk"))
            .map_err(|e| err("actor optimizer", &e))?;
        self.critic_optim
            .save(dir.join("critic_optim.bpk"))
            .map_err(|e| err("critic optimizer", &e))?;
        if let Some(s) = &self.safety {
            s.critic
                .clone()
                .save_file(dir.join("cost_critic.bpk"))
                .map_err(|e| err("cost critic", &e))?;
            s.target
                .clone()
                .save_file(dir.join("cost_critic_target.bpk"))
                .map_err(|e| err("cost target", &e))?;
            s.optim
                .save(dir.join("cost_critic_optim.bpk"))
                .map_err(|e| err("cost optimizer", &e))?;
        }
        let duals = Duals {
            alpha: self.alpha.clone(),
            sigma: self.safety.as_ref().map(|s| s.sigma.clone()),
            updates: self.updates,
        };
        let json = serde_json::to_vec_pretty(&duals).map_err(|e| err("duals", &e))?;
        std::fs::write(dir.join("duals.json"), json).map_err(|e| err("duals", &e))
    }

    /// A learner restored from what [`Sac::save`] wrote.
    pub(crate) fn load(
        config: SacConfig,
        dims: Dims,
        device: &Device,
        dir: &Path,
    ) -> Result<Self, String> {
        let err = |what: &str, e: &dyn std::fmt::Display| {
            format!("loading {what} from {}: {e}", dir.display())
        };
        // The weights are overwritten by the checkpoint's, so the seed does not matter.
        let mut sac = Self::new(config, dims, device, 0)?;
        sac.actor = sac
            .actor
            .try_load_file(dir.join("actor.bpk"))
            .map_err(|e| err("actor", &e))?;
        sac.critic = sac
            .critic
            .try_load_file(dir.join("critic.bpk"))
            .map_err(|e| err("critic", &e))?;
        sac.target = sac
            .target
            .try_load_file(dir.join("critic_target.bpk"))
            .map_err(|e| err("target", &e))?;
        sac.actor_optim = sac
            .actor_optim
            .load(dir.join("actor_optim.bpk"))
            .map_err(|e| err("actor optimizer", &e))?;
        sac.critic_optim = sac
            .critic_optim
            .load(dir.join("critic_optim.bpk"))
            .map_err(|e| err("critic optimizer", &e))?;
        let json = std::fs::read(dir.join("duals.json")).map_err(|e| err("duals", &e))?;
        let duals: Duals = serde_json::from_slice(&json).map_err(|e| err("duals", &e))?;
        sac.alpha = duals.alpha;
        sac.updates = duals.updates;
        if let Some(s) = sac.safety.take() {
            let sigma = duals
                .sigma
                .ok_or_else(|| err("sigma", &"missing for a constrained run"))?;
            sac.safety = Some(Safety {
                critic: s
                    .critic
                    .try_load_file(dir.join("cost_critic.bpk"))
                    .map_err(|e| err("cost critic", &e))?,
                target: s
                    .target
                    .try_load_file(dir.join("cost_critic_target.bpk"))
                    .map_err(|e| err("cost target", &e))?,
                optim: s
                    .optim
                    .load(dir.join("cost_critic_optim.bpk"))
                    .map_err(|e| err("cost optimizer", &e))?,
                sigma,
                limit: s.limit,
            });
        }
        Ok(sac)
    }
}

/// The value of a one-element tensor.
fn scalar(t: &Tensor<1>) -> f64 {
    t.clone().into_scalar::<f32>() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cost_limit_reads_as_a_number_null_or_none() {
        let limit = |text: &str| {
            serde_json::from_str::<SacConfig>(&format!(r#"{{"cost_limit": {text}}}"#))
                .map(|c| c.cost_limit)
                .map_err(|e| e.to_string())
        };
        assert_eq!(limit("20"), Ok(Some(20.0)));
        assert_eq!(limit("null"), Ok(None));
        assert_eq!(limit(r#""None""#), Ok(None));
        assert!(limit(r#""twenty""#).is_err_and(|e| e.contains("twenty")));
        assert_eq!(
            SacConfig::default().cost_limit,
            None,
            "absent: unconstrained"
        );
    }
}
