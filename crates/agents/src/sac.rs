//! Safety-aware soft actor-critic (thesis algorithm 1): SAC (Haarnoja et al. 2018b) with twin
//! cost critics and a Lagrange multiplier sigma on the cost constraint. [`Sac::update`] is the
//! algorithm; its equations are in `losses.rs` and [`crate::duals`], its threads in
//! `schedule.rs`, and a learner's saving and loading in `checkpoint.rs`.

use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::duals::{Alpha, CostLimitMode, CostLimitSchedule, PidTerms, Sigma, SigmaPid};
use crate::encoder::EncoderConfig;
use crate::error::{ConfigError, SacError, UpdateError};
use crate::losses;
use crate::networks::{Actor, TwinQ};
use crate::replay::Batch;
use crate::schedule::{Handoff, Later, Schedule, TwinLoss};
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
    /// What sigma holds the cost critic to: `discounted` (the episodic limit spread over the
    /// horizon, the default) or `thesis` (d itself, as equation 5.8 is written).
    pub cost_limit_mode: CostLimitMode,
    /// Initial safety temperature sigma.
    pub initial_sigma: f64,
    /// Learning rate of sigma, in sigma per unit of cost-critic excess per update (the
    /// integral gain of a PID controller).
    pub sigma_learning_rate: f64,
    /// A PID Lagrangian for sigma (`{ kp, kd, smoothing }`); `None`: the plain update.
    pub sigma_pid: Option<SigmaPid>,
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
            cost_limit_mode: CostLimitMode::Discounted,
            initial_sigma: 0.0,
            sigma_learning_rate: 1e-3,
            sigma_pid: None,
        }
    }
}

impl SacConfig {
    /// Checks every value, naming the field at fault.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.encoder.validate()?;
        let in_unit = |field: &'static str, v: f64| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(ConfigError::invalid(
                    field,
                    format!("must lie in [0, 1], got {v}"),
                ))
            }
        };
        let positive = |field: &'static str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ConfigError::invalid(
                    field,
                    format!("must be a positive number, got {v}"),
                ))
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
            return Err(ConfigError::invalid("batch_size", "must be at least 1"));
        }
        if let Some(pid) = &self.sigma_pid {
            for (field, v) in [("sigma_pid.kp", pid.kp), ("sigma_pid.kd", pid.kd)] {
                if !(v.is_finite() && v >= 0.0) {
                    return Err(ConfigError::invalid(
                        field,
                        format!("must be >= 0, got {v}"),
                    ));
                }
            }
            if !(0.0..1.0).contains(&pid.smoothing) {
                return Err(ConfigError::invalid(
                    "sigma_pid.smoothing",
                    format!("must lie in [0, 1), got {}", pid.smoothing),
                ));
            }
        }
        if !(self.initial_sigma.is_finite() && self.initial_sigma >= 0.0) {
            return Err(ConfigError::invalid(
                "initial_sigma",
                format!("must be >= 0, got {}", self.initial_sigma),
            ));
        }
        if let Some(d) = self.cost_limit
            && !(d.is_finite() && d >= 0.0)
        {
            return Err(ConfigError::invalid(
                "cost_limit",
                format!("must be a non-negative number, got {d}"),
            ));
        }
        if let Some(s) = &self.cost_limit_schedule {
            let Some(d) = self.cost_limit else {
                return Err(ConfigError::invalid(
                    "cost_limit_schedule",
                    "needs a cost_limit",
                ));
            };
            if s.start.is_nan() || s.start < d {
                return Err(ConfigError::invalid(
                    "cost_limit_schedule.start",
                    format!("must be >= cost_limit ({d}), got {}", s.start),
                ));
            }
            if s.shape == crate::duals::ScheduleShape::Exponential
                && s.start.is_finite()
                && d <= 0.0
            {
                return Err(ConfigError::invalid(
                    "cost_limit_schedule.shape",
                    "\"exponential\" needs a positive cost_limit",
                ));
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
    /// [`CostLimitMode`]).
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

/// The cost critics and their dual, present only under a cost limit.
pub(crate) struct Safety {
    pub(crate) critic: TwinQ,
    pub(crate) target: TwinQ,
    pub(crate) optim: ModuleOptimizer,
    pub(crate) sigma: Sigma,
    pub(crate) limit: f64,
}

/// The learner: networks, targets, optimizers and dual variables. The fields are the crate's
/// for the checkpoint module, which saves and restores them.
pub struct Sac {
    config: SacConfig,
    dims: Dims,
    device: Device,
    pub(crate) actor: Actor,
    pub(crate) critic: TwinQ,
    pub(crate) target: TwinQ,
    pub(crate) actor_optim: ModuleOptimizer,
    pub(crate) critic_optim: ModuleOptimizer,
    pub(crate) safety: Option<Safety>,
    pub(crate) alpha: Alpha,
    pub(crate) updates: u64,
    /// Where an update's tasks run.
    schedule: Schedule,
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

/// A batch as the update's tensors, with the noise of its two policy samples.
struct BatchTensors {
    window: Tensor<3>,
    next_window: Tensor<3>,
    action: Tensor<2>,
    not_done: Tensor<2>,
    rewards: Tensor<2>,
    costs: Tensor<2>,
    next_noise: Tensor<2>,
    actor_noise: Tensor<2>,
}

/// A loss's value and its gradients.
struct Loss {
    value: f64,
    grads: GradientsParams,
}

impl Loss {
    /// `loss` and its gradients with respect to `module`'s parameters.
    fn of<M: Module>(loss: Tensor<1>, module: &M) -> Self {
        Self {
            value: scalar(&loss),
            grads: GradientsParams::from_grads(loss.backward(), module),
        }
    }
}

/// The actor's loss and what the duals and the statistics need of it.
struct ActorLoss {
    loss: Loss,
    mean_log_prob: f64,
    q_mean: f64,
    cost_q_mean: Option<f64>,
}

impl Sac {
    /// A learner with networks initialised from `seed` on `device`, a base (non-autodiff)
    /// device; gradients are taken on its autodiff twin.
    pub fn new(
        config: SacConfig,
        dims: Dims,
        device: &Device,
        seed: u64,
    ) -> Result<Self, SacError> {
        // Every initial weight is drawn under the one lock on Burn's generator.
        let _draws = crate::seeded(device, seed);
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
        // The update's tasks get threads of their own on the CPU alone. A GPU runs each
        // kernel on all its cores already, and Burn's wgpu backend computed wrong targets when
        // two threads issued kernels at once (tests/gpu.rs).
        let threads = if crate::fused::is_flex(device) {
            crate::threads()
        } else {
            1
        };
        let schedule = Schedule::new(config.encoder.kind, config.cost_limit.is_some(), threads)?;
        let safety = config.cost_limit.map(|d| {
            let critic = twin();
            Safety {
                target: critic.valid(),
                critic,
                optim: optim(),
                sigma: Sigma::new(config.initial_sigma, config.sigma_learning_rate),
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
            schedule,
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

    /// The terms of sigma's last PID update, with a PID controller.
    pub fn sigma_terms(&self) -> Option<PidTerms> {
        self.config.sigma_pid?;
        self.safety.as_ref().map(|s| s.sigma.terms())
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

    /// `batch` as tensors, and the noise of the next and the current actions, drawn in that
    /// order from `rng`.
    fn tensors(&self, batch: &Batch, rng: &mut impl Rng) -> BatchTensors {
        let rows = batch.size;
        BatchTensors {
            window: self.window_tensor(&batch.windows, rows),
            next_window: self.window_tensor(&batch.next_windows, rows),
            action: Tensor::from_data(
                TensorData::new(batch.actions.clone(), [rows, self.dims.action]),
                &self.device,
            ),
            not_done: self.column(&batch.not_done),
            rewards: self.column(&batch.rewards),
            costs: self.column(&batch.costs),
            next_noise: self.noise(rows, rng),
            actor_noise: self.noise(rows, rng),
        }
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
        self.config
            .cost_limit_mode
            .threshold(episodic, self.config.gamma, self.dims.horizon)
    }

    /// One gradient step on `batch` (algorithm 1's inner loop): the targets, the critics' and
    /// the cost critics' losses, the actor's, then, if every loss is finite, the optimiser
    /// steps, alpha, sigma and the target networks. Every loss is computed from the parameters
    /// as they were before the step, as in Haarnoja et al.'s reference implementation, so that a
    /// non-finite loss is caught before anything changes. `step` is the environment step, for
    /// the cost-limit schedule. The losses' and the steps' tasks run where the learner's
    /// schedule puts them; results do not depend on where.
    pub fn update(
        &mut self,
        batch: &Batch,
        step: u64,
        rng: &mut impl Rng,
    ) -> Result<UpdateStats, UpdateError> {
        let (gamma, alpha, update) = (self.config.gamma, self.alpha.value(), self.updates);
        let BatchTensors {
            window,
            next_window,
            action,
            not_done,
            rewards,
            costs,
            next_noise,
            actor_noise,
        } = self.tensors(batch, rng);
        let (window, next_window, action, not_done) = (&window, &next_window, &action, &not_done);
        let (actor, critic, target) = (&self.actor, &self.critic, &self.target);
        let safety = self.safety.as_ref();

        let (critic_loss, cost_loss, actor_loss) = self.schedule.losses(
            // Targets, without a graph: a' ~ pi(s'), then the soft Bellman backup. The next
            // actions go on to the cost critics' targets.
            move |next_actions: &Handoff<Tensor<2>>| {
                let next = actor.valid().sample(next_window.clone(), next_noise);
                next_actions.send(|| next.action.clone());
                let estimates = target.forward(next_window.clone(), next.action);
                losses::soft_q_target(
                    rewards,
                    not_done.clone(),
                    estimates,
                    next.log_prob,
                    alpha,
                    gamma,
                )
            },
            // The critics' loss against those targets; their window features go on to the
            // actor's loss.
            TwinLoss {
                features: move || with_detached(critic.features(window.clone().autodiff())),
                loss: move |features, y: Later<'_, Tensor<2>>| {
                    let (q1, q2) = critic.heads(features, action.clone().autodiff());
                    Loss::of(losses::twin_td_loss(q1, q2, y().autodiff()), critic)
                },
            },
            // The cost critics' loss against their own targets, from the same next actions.
            safety.map(|safety| TwinLoss {
                features: move || with_detached(safety.critic.features(window.clone().autodiff())),
                loss: move |features, next_action: Later<'_, Tensor<2>>| {
                    let (c1, c2) = safety.critic.heads(features, action.clone().autodiff());
                    let estimates = safety.target.forward(next_window.clone(), next_action());
                    let y = losses::cost_q_target(costs, not_done.clone(), estimates, gamma);
                    Loss::of(losses::twin_td_loss(c1, c2, y.autodiff()), &safety.critic)
                },
            }),
            // The actor's loss (equation 5.9), through frozen critics: their gradients flow to the
            // action, not to their weights, and they see the features their own losses computed.
            move |features: Later<'_, [Tensor<2>; 2]>, cost_features: Option<Later<'_, _>>| {
                let sample = actor.sample(window.clone().autodiff(), actor_noise.autodiff());
                let (q1, q2) = critic
                    .clone()
                    .no_grad()
                    .heads(features(), sample.action.clone());
                let q = q1.min_pair(q2);
                let cost = safety.zip(cost_features).map(|(safety, features)| {
                    let (c1, c2) = safety
                        .critic
                        .clone()
                        .no_grad()
                        .heads(features(), sample.action.clone());
                    (c1.max_pair(c2), safety.sigma.value())
                });
                let loss =
                    losses::actor_loss(sample.log_prob.clone(), q.clone(), alpha, cost.clone());
                ActorLoss {
                    loss: Loss::of(loss, actor),
                    mean_log_prob: scalar(&sample.log_prob.mean()),
                    q_mean: scalar(&q.mean()),
                    cost_q_mean: cost.map(|(c, _)| scalar(&c.mean())),
                }
            },
        );

        // Nothing is stepped unless every loss is finite.
        let q_loss = finite("critic", critic_loss.value, update)?;
        let cost_q_loss = cost_loss
            .as_ref()
            .map(|loss| finite("cost critic", loss.value, update))
            .transpose()?;
        let actor_value = finite("actor", actor_loss.loss.value, update)?;

        // The optimiser steps. Each critic's target network follows it at once, on the same
        // thread (Polyak averaging, algorithm 1's last lines): it depends on nothing else.
        let (lr, tau) = (self.config.learning_rate, self.config.tau);
        let threshold = self
            .safety
            .as_ref()
            .map(|s| self.cost_threshold(s.limit, step));
        let (actor, actor_optim) = (&mut self.actor, &mut self.actor_optim);
        let (critic, critic_optim, target) =
            (&mut self.critic, &mut self.critic_optim, &mut self.target);
        let cost_step = self.safety.as_mut().zip(cost_loss).map(|(safety, loss)| {
            move || {
                safety.critic = safety.optim.step(lr, safety.critic.clone(), loss.grads);
                safety.target = polyak(safety.target.clone(), &safety.critic, tau);
            }
        });
        self.schedule.steps(
            move || {
                *critic = critic_optim.step(lr, critic.clone(), critic_loss.grads);
                *target = polyak(target.clone(), critic, tau);
            },
            cost_step,
            move || *actor = actor_optim.step(lr, actor.clone(), actor_loss.loss.grads),
        );

        // The entropy temperature (equation 5.7), then the safety temperature (5.8).
        self.alpha
            .update(actor_loss.mean_log_prob, self.config.alpha_learning_rate);
        let mut stats = UpdateStats {
            q_loss,
            actor_loss: actor_value,
            entropy: -actor_loss.mean_log_prob,
            alpha: self.alpha.value(),
            q_mean: actor_loss.q_mean,
            ..UpdateStats::default()
        };
        if let (Some(safety), Some(value), Some(cost_q_mean), Some(threshold)) = (
            self.safety.as_mut(),
            cost_q_loss,
            actor_loss.cost_q_mean,
            threshold,
        ) {
            safety.sigma.update(
                cost_q_mean,
                threshold,
                self.config.sigma_learning_rate,
                self.config.sigma_pid.as_ref(),
            );
            stats.cost_q_loss = value;
            stats.cost_q_mean = cost_q_mean;
            stats.cost_threshold = threshold;
            stats.sigma = safety.sigma.value();
        }
        self.updates += 1;
        Ok(stats)
    }
}

/// A critic's tracked `features` and a detached copy, for the actor's loss.
fn with_detached(features: [Tensor<2>; 2]) -> ([Tensor<2>; 2], [Tensor<2>; 2]) {
    let copy = features.clone().map(Tensor::detach);
    (features, copy)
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

/// The value of a one-element tensor.
fn scalar(t: &Tensor<1>) -> f64 {
    t.clone().into_scalar::<f32>() as f64
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;
    use crate::backend::Backend;
    use crate::duals::discounted_limit;

    /// A batch of `size` rows, every cost 1 and every value in [0, 1).
    fn constant_cost_batch(dims: Dims, size: usize) -> Batch {
        let ramp = |n: usize| (0..n).map(|i| (i % 7) as f32 / 7.0).collect::<Vec<_>>();
        Batch {
            size,
            windows: ramp(size * dims.len * dims.obs),
            actions: ramp(size * dims.action),
            rewards: ramp(size),
            costs: vec![1.0; size],
            next_windows: ramp(size * dims.len * dims.obs),
            not_done: vec![1.0; size],
        }
    }

    /// Sigma after one update, the cost estimate it saw and the threshold it used.
    fn one_update(mode: CostLimitMode, d: f64) -> (f64, f64, f64) {
        let dims = Dims {
            len: 2,
            obs: 3,
            action: 1,
            horizon: 200,
        };
        let mut config = SacConfig {
            batch_size: 8,
            cost_limit: Some(d),
            cost_limit_mode: mode,
            initial_sigma: 0.5,
            sigma_learning_rate: 0.1,
            ..SacConfig::default()
        };
        config.encoder.hidden = 8;
        let device = Backend::Cpu.device().expect("cpu");
        let mut sac = Sac::new(config, dims, &device, 3).expect("learner");
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        let stats = sac
            .update(&constant_cost_batch(dims, 8), 1, &mut rng)
            .expect("finite");
        (stats.sigma, stats.cost_q_mean, stats.cost_threshold)
    }

    #[test]
    fn the_thesis_mode_steps_sigma_by_the_cost_estimate_minus_d_as_equation_5_8() {
        let d = 0.05;
        let (sigma, cost_q, threshold) = one_update(CostLimitMode::Thesis, d);
        assert_eq!(threshold, d);
        let expected = (0.5 + 0.1 * (cost_q - d)).max(0.0);
        assert!((sigma - expected).abs() < 1e-12, "{sigma} vs {expected}");

        let (sigma, cost_q, threshold) = one_update(CostLimitMode::Discounted, d);
        assert_eq!(threshold, discounted_limit(d, 0.99, 200));
        assert!(threshold < d, "the discounted threshold is tighter");
        let expected = (0.5 + 0.1 * (cost_q - threshold)).max(0.0);
        assert!((sigma - expected).abs() < 1e-12, "{sigma} vs {expected}");
    }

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
