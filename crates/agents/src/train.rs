//! The training loop (thesis algorithm 1 around the learner): pre-training steps by the random or
//! the heuristic policy or a mixture of both (the mixtures and replay buffers: `experience`),
//! then one gradient step per environment step, epochs of fixed length, deterministic
//! evaluation after each epoch and at the end, checkpoints, and an event stream.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::prelude::Device;
use polab_envs::{Controller, Env, EnvError, EnvSpec, Params, Registry, Window};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::checkpoint;
use crate::error::{CheckpointError, ConfigError, SacError, UpdateError};
use crate::events::{EpisodeRecord, EpochRecord, Event, Phase, Sink, Spread};
use crate::experience::{self, PretrainMix, PretrainPolicy, Replay};
use crate::sac::{Dims, Sac, SacConfig, UpdateStats};

/// The generator of the learner's noise and of replay sampling.
pub type TrainRng = rand_pcg::Pcg64Mcg;

/// Every setting of a run: the environment and budgets here, the learner's in `agent`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Environment id, such as `POCanon16-v0`.
    pub env: String,
    /// Overrides of the environment's parameters (as `polab envs --param`).
    pub env_params: Params,
    /// Window length L; `None` takes the id's `seq_length`.
    pub seq_length: Option<usize>,
    /// Seed of everything: weights, environment, exploration, replay sampling.
    pub seed: u64,
    /// Environment steps in all, pre-training included.
    pub steps: u64,
    /// Environment steps per epoch (10 000, thesis table A.1).
    pub epoch_length: u64,
    /// Steps acted by `pretrain_policy` before the agent acts and learns.
    pub pretrain_steps: u64,
    /// Who acts during pre-training.
    pub pretrain_policy: PretrainPolicy,
    /// The split of a `mixed` pre-training between the heuristic and the random policy.
    pub pretrain_mix: PretrainMix,
    /// The share of training episodes after pre-training that the heuristic acts, drawn per
    /// episode from the run's seed (8.3.2's demonstrations later in training); the agent
    /// learns throughout them.
    pub heuristic_episodes: f64,
    /// With a share, the heuristic's episodes are kept in a replay buffer of their own and each
    /// batch draws this share of its rows from it; without, one buffer holds everything.
    pub demo_share: Option<f64>,
    /// Deterministic evaluation episodes after each epoch (20, table A.1).
    pub eval_episodes: usize,
    /// Deterministic evaluation episodes after training (100, table A.1).
    pub final_eval_episodes: usize,
    /// Keep at most this many transitions; `None` keeps all (table A.1).
    pub replay_capacity: Option<usize>,
    /// The learner.
    pub agent: SacConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            env: "POCanon16-v0".into(),
            env_params: Params::new(),
            seq_length: None,
            seed: 0,
            steps: 50_000,
            epoch_length: 10_000,
            pretrain_steps: 5_000,
            pretrain_policy: PretrainPolicy::Random,
            pretrain_mix: PretrainMix::default(),
            heuristic_episodes: 0.0,
            demo_share: None,
            eval_episodes: 20,
            final_eval_episodes: 100,
            replay_capacity: None,
            agent: SacConfig::default(),
        }
    }
}

impl TrainConfig {
    /// The run's name: environment, encoder, cost limit and seed.
    pub fn run_name(&self) -> String {
        let limit = self
            .agent
            .cost_limit
            .map_or("unconstrained".to_owned(), |d| format!("d{d}"));
        format!(
            "{}-{:?}-{limit}-s{}",
            self.env, self.agent.encoder.kind, self.seed
        )
        .to_lowercase()
    }

    /// The learner's sizes for this run on `env`, made from `spec`: windows of `seq_length`
    /// frames, else the id's.
    pub fn dims(&self, spec: &EnvSpec, env: &dyn Env) -> Dims {
        Dims {
            len: self.seq_length.unwrap_or(spec.seq_length),
            obs: env.observation_space().dim(),
            action: env.action_space().dim(),
            horizon: spec.max_episode_steps.unwrap_or(UNLIMITED_HORIZON),
        }
    }

    /// Checks every setting and that the environment id and its parameters exist in
    /// `registry`, without building anything: what a server asks before it queues a job.
    pub fn check(&self, registry: &Registry) -> Result<(), TrainError> {
        self.validate()?;
        registry.spec(&self.env)?.with_overrides(&self.env_params)?;
        Ok(())
    }

    fn validate(&self) -> Result<(), ConfigError> {
        self.agent.validate()?;
        let at_least_one = |field, value: u64| {
            if value == 0 {
                Err(ConfigError::invalid(field, "must be at least 1"))
            } else {
                Ok(())
            }
        };
        at_least_one("steps", self.steps)?;
        at_least_one("epoch_length", self.epoch_length)?;
        if self.seq_length == Some(0) {
            return Err(ConfigError::invalid("seq_length", "must be at least 1"));
        }
        if self.replay_capacity == Some(0) {
            return Err(ConfigError::invalid(
                "replay_capacity",
                "must be at least 1",
            ));
        }
        experience::share("pretrain_mix.heuristic", self.pretrain_mix.heuristic)?;
        experience::share("heuristic_episodes", self.heuristic_episodes)?;
        if let Some(share) = self.demo_share {
            experience::share("demo_share", share)?;
            if !self.uses_heuristic() {
                return Err(ConfigError::invalid(
                    "demo_share",
                    "needs the heuristic's experience: pretrain_policy heuristic or mixed, \
                     or heuristic_episodes above 0",
                ));
            }
        }
        Ok(())
    }

    /// Whether the heuristic acts at all in this run.
    fn uses_heuristic(&self) -> bool {
        let pretrains = match self.pretrain_policy {
            PretrainPolicy::Random => false,
            PretrainPolicy::Heuristic => true,
            PretrainPolicy::Mixed => self.pretrain_mix.heuristic > 0.0,
        };
        (pretrains && self.pretrain_steps > 0) || self.heuristic_episodes > 0.0
    }

    /// Who acts the training episode `episode`, which starts at step `first_step`.
    fn episode_actor(&self, episode: u64, first_step: u64) -> Actor {
        let draw = unit(derive_seed(self.seed, EPISODE_ACTORS, episode));
        if first_step < self.pretrain_steps {
            let heuristic = match self.pretrain_policy {
                PretrainPolicy::Random => false,
                PretrainPolicy::Heuristic => true,
                PretrainPolicy::Mixed => {
                    self.pretrain_mix
                        .heuristic_acts(first_step, self.pretrain_steps, draw)
                }
            };
            if heuristic {
                Actor::Heuristic
            } else {
                Actor::Random
            }
        } else if draw < self.heuristic_episodes {
            Actor::Heuristic
        } else {
            Actor::Agent
        }
    }

    /// Who acts `step` of the training episode `episode`, which starts at `first_step`: its
    /// actor, but the agent once pre-training ends within a pre-training episode.
    fn step_actor(&self, episode: u64, first_step: u64, step: u64) -> Actor {
        if first_step < self.pretrain_steps && step >= self.pretrain_steps {
            Actor::Agent
        } else {
            self.episode_actor(episode, first_step)
        }
    }
}

/// A submitted run's configuration resolved: every default filled in, every setting and the
/// environment id with its parameters checked against the standard registry, as a server asks
/// before it queues a job (the shape of the server's `Resolver`). `Err` says what is wrong.
pub fn resolve_config(config: serde_json::Value) -> Result<serde_json::Value, ResolveError> {
    let config: TrainConfig = serde_json::from_value(config)?;
    config.check(&Registry::standard())?;
    Ok(serde_json::to_value(&config)?)
}

/// Why [`resolve_config`] refused a configuration.
#[derive(Debug, thiserror::Error)]
pub enum ResolveError {
    /// It is not a training configuration: an unknown field, a value of the wrong type.
    #[error(transparent)]
    Parse(#[from] serde_json::Error),
    /// A setting, the environment id or one of its parameters is invalid.
    #[error(transparent)]
    Invalid(#[from] TrainError),
}

/// Why a run stopped early.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A setting is invalid.
    #[error("invalid configuration: {0}")]
    Config(#[from] ConfigError),
    /// The learner's threads could not be started.
    #[error("cannot start the update's threads: {0}")]
    Threads(rayon::ThreadPoolBuildError),
    /// The environment refused something.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// A loss diverged; the last checkpoint (if any) is the last good state.
    #[error("training diverged: {0}")]
    Diverged(#[from] UpdateError),
    /// Writing events or files failed.
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    /// A checkpoint could not be written or read.
    #[error("checkpoint: {0}")]
    Checkpoint(#[from] CheckpointError),
}

impl From<SacError> for TrainError {
    fn from(e: SacError) -> Self {
        match e {
            SacError::Config(e) => Self::Config(e),
            SacError::Threads(e) => Self::Threads(e),
        }
    }
}

/// Where a run stands: everything besides the networks and the replay buffer that a resumed
/// run needs to continue exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Progress {
    pub step: u64,
    pub episode: u64,
    pub episode_return: f64,
    pub episode_cost: f64,
    /// The current episode's actions, so that a resumed run replays the environment to the
    /// exact state it was in (episodes are reset with seeds derived from the run's).
    pub episode_actions: Vec<f32>,
    pub cumulative_return: f64,
    pub cumulative_cost: f64,
    pub wall_time: f64,
    pub rng: TrainRng,
    /// This epoch's training episode results and update statistics so far.
    pub epoch_returns: Vec<f64>,
    pub epoch_costs: Vec<f64>,
    pub epoch_stats: Vec<UpdateStats>,
    pub epoch_start_step: u64,
    /// The run's wall time when this epoch began, so that an epoch's steps per second count
    /// its time before a resume too (absent from checkpoints written before it was kept:
    /// their epochs are timed from the resume).
    #[serde(default)]
    pub epoch_start_wall: Option<f64>,
    /// The training episodes acted wholly by the agent, after pre-training (absent from
    /// checkpoints written before it was kept).
    #[serde(default)]
    pub after_pretraining: EpisodeTotals,
}

/// Counts and sums of some episodes' returns and costs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub(crate) struct EpisodeTotals {
    pub episodes: u64,
    pub ret: f64,
    pub cost: f64,
}

impl EpisodeTotals {
    fn add(&mut self, record: &EpisodeRecord) {
        self.episodes += 1;
        self.ret += record.ret;
        self.cost += record.cost;
    }

    /// The mean return and cost per episode; NaN when there was none.
    fn means(&self) -> (f64, f64) {
        let n = self.episodes as f64;
        (self.ret / n, self.cost / n)
    }
}

/// Who acts a training episode (and the steps of it: a pre-training episode's actor hands over to
/// the agent at the end of pre-training; a heuristic episode after it is the heuristic's to its
/// end).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Actor {
    Random,
    Heuristic,
    Agent,
}

/// A seed's value as a uniform draw from [0, 1): its top 53 bits.
fn unit(seed: u64) -> f64 {
    (seed >> 11) as f64 / (1u64 << 53) as f64
}

/// SplitMix64 of a seed, a stream and an index: independent seeds for episode resets.
fn derive_seed(seed: u64, stream: u64, index: u64) -> u64 {
    let mut z = seed
        ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ index.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

const TRAIN_EPISODES: u64 = 1;
const EVAL_EPISODES: u64 = 2;
const EPISODE_ACTORS: u64 = 3;
/// The episode length assumed for the cost limit when an id has no time limit.
const UNLIMITED_HORIZON: usize = 1000;
/// The evaluation round of the final evaluation (the epochs' rounds are their numbers).
const FINAL_ROUND: u64 = u64::MAX;
/// A progress event every this many steps.
const PROGRESS_EVERY: u64 = 250;

/// A training run: environment, learner, replay buffer and progress.
pub struct Trainer {
    config: TrainConfig,
    spec: EnvSpec,
    env: Box<dyn Env>,
    eval_env: Box<dyn Env>,
    sac: Sac,
    replay: Replay,
    window: Window,
    /// The heuristic, when it acts; random pre-training draws from the run's generator.
    heuristic: Option<Box<dyn Controller>>,
    progress: Progress,
    dir: Option<PathBuf>,
    stop: Arc<AtomicBool>,
}

/// How [`Trainer::run`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunEnd {
    /// Trained every step and evaluated the final policy.
    Finished,
    /// Stopped early through [`Trainer::stop_handle`], after a checkpoint (with a directory).
    Stopped,
}

impl Trainer {
    /// A new run. With `dir`, checkpoints are written there after every epoch.
    pub fn new(
        config: TrainConfig,
        registry: &Registry,
        device: &Device,
        dir: Option<&Path>,
    ) -> Result<Self, TrainError> {
        config.validate()?;
        let spec = registry
            .spec(&config.env)?
            .with_overrides(&config.env_params)?;
        let env = registry.build(&spec)?;
        let eval_env = registry.build(&spec)?;
        let dims = config.dims(&spec, env.as_ref());
        let len = dims.len;
        let heuristic = if config.uses_heuristic() {
            Some(env.heuristic().ok_or_else(|| ConfigError::NoHeuristic {
                env: spec.id.clone(),
            })?)
        } else {
            None
        };
        let sac = Sac::new(config.agent.clone(), dims, device, config.seed)?;
        Ok(Self {
            replay: Replay::new(
                len,
                dims.obs,
                dims.action,
                config.replay_capacity,
                config.demo_share,
            ),
            window: Window::new(len, dims.obs),
            progress: Progress {
                step: 0,
                episode: 0,
                episode_return: 0.0,
                episode_cost: 0.0,
                episode_actions: Vec::new(),
                cumulative_return: 0.0,
                cumulative_cost: 0.0,
                wall_time: 0.0,
                rng: TrainRng::seed_from_u64(config.seed),
                epoch_returns: Vec::new(),
                epoch_costs: Vec::new(),
                epoch_stats: Vec::new(),
                epoch_start_step: 0,
                epoch_start_wall: Some(0.0),
                after_pretraining: EpisodeTotals::default(),
            },
            config,
            spec,
            env,
            eval_env,
            sac,
            heuristic,
            dir: dir.map(Path::to_path_buf),
            stop: Arc::new(AtomicBool::new(false)),
        })
    }

    /// Continues the run checkpointed in `dir`, as if it had never stopped.
    pub fn resume(dir: &Path, registry: &Registry, device: &Device) -> Result<Self, TrainError> {
        let config = checkpoint::read_config(dir)?;
        let mut trainer = Self::new(config, registry, device, Some(dir))?;
        let keeps_demos = trainer.replay.demos.is_some();
        let (sac, (main, demos), progress) = checkpoint::load(dir, trainer.sac, keeps_demos)?;
        trainer.sac = sac;
        trainer.replay = trainer.replay.with_contents(main, demos);
        trainer.progress = progress;
        trainer.replay_current_episode()?;
        Ok(trainer)
    }

    /// A fresh run of the configuration saved with a policy in `dir` (a policy's
    /// `config.json` and `actor.bpk`, or a run's checkpoint), acting with that policy's actor:
    /// [`Trainer::evaluate_final`] then plays the episodes of the run's final evaluation. `seed`
    /// and `env` replace the configuration's (an environment of the same dimensions).
    pub fn for_policy(
        dir: &Path,
        seed: Option<u64>,
        env: Option<&str>,
        registry: &Registry,
        device: &Device,
    ) -> Result<Self, TrainError> {
        let mut config: TrainConfig = checkpoint::read_policy_config(dir)?;
        if let Some(seed) = seed {
            config.seed = seed;
        }
        if let Some(env) = env {
            config.env = env.to_owned();
            config.env_params = Params::new();
        }
        let mut trainer = Self::new(config, registry, device, None)?;
        trainer.sac = checkpoint::load_actor(dir, trainer.sac)?;
        Ok(trainer)
    }

    /// `episodes` deterministic episodes of the final evaluation: those of the run's final
    /// figures (the first `final_eval_episodes`), for the same seed.
    pub fn evaluate_final(
        &mut self,
        episodes: usize,
        sink: &mut dyn Sink,
    ) -> Result<Vec<EpisodeRecord>, TrainError> {
        self.evaluate(FINAL_ROUND, episodes, sink)
    }

    /// The run's configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// The learner.
    pub fn sac(&self) -> &Sac {
        &self.sac
    }

    /// The environment spec trained on, overrides applied.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Environment steps taken.
    pub fn step(&self) -> u64 {
        self.progress.step
    }

    /// A flag that, once set (from any thread), makes [`Trainer::run`] checkpoint at the next
    /// step (in the final evaluation: end it, the last step's checkpoint standing) and return
    /// [`RunEnd::Stopped`]: how a worker hands a job back when told to stop.
    pub fn stop_handle(&self) -> Arc<AtomicBool> {
        self.stop.clone()
    }

    fn checkpoint(&mut self, sink: &mut dyn Sink) -> Result<(), TrainError> {
        if let Some(dir) = &self.dir {
            checkpoint::save(dir, &self.config, &self.sac, &self.replay, &self.progress)?;
            sink.emit(&Event::Checkpoint {
                step: self.progress.step,
            })?;
        }
        Ok(())
    }

    /// The current episode's first step.
    fn episode_first_step(&self) -> u64 {
        let dim = self.env.action_space().dim();
        self.progress.step - (self.progress.episode_actions.len() / dim) as u64
    }

    /// Who acts the current episode: its first step's actor, whose experience it is.
    fn episode_actor(&self) -> Actor {
        self.config
            .episode_actor(self.progress.episode, self.episode_first_step())
    }

    fn start_episode(&mut self) -> Result<(), TrainError> {
        let seed = derive_seed(self.config.seed, TRAIN_EPISODES, self.progress.episode);
        self.progress.episode_return = 0.0;
        self.progress.episode_cost = 0.0;
        self.progress.episode_actions.clear();
        let heuristic = self.episode_actor() == Actor::Heuristic;
        let obs = self.env.reset(Some(seed))?;
        self.window.reset(obs);
        self.replay.start_episode(heuristic, obs);
        if let Some(heuristic) = &mut self.heuristic {
            heuristic.reset();
        }
        Ok(())
    }

    /// Brings a fresh environment to the state of the checkpointed episode by replaying its
    /// actions from its seeded reset; the replay buffer already holds these steps.
    fn replay_current_episode(&mut self) -> Result<(), TrainError> {
        let seed = derive_seed(self.config.seed, TRAIN_EPISODES, self.progress.episode);
        self.window.reset(self.env.reset(Some(seed))?);
        let dim = self.env.action_space().dim();
        let actions = std::mem::take(&mut self.progress.episode_actions);
        let first_step = self.progress.step - (actions.len() / dim) as u64;
        let episode = self.progress.episode;
        let mut scratch = vec![0.0; dim];
        if let Some(heuristic) = &mut self.heuristic {
            heuristic.reset();
        }
        for (k, action) in actions.chunks_exact(dim).enumerate() {
            // A heuristic may keep state within an episode: it sees the windows it saw then.
            let at = first_step + k as u64;
            if self.config.step_actor(episode, first_step, at) == Actor::Heuristic
                && let Some(heuristic) = &mut self.heuristic
            {
                heuristic.act(&self.window, &mut scratch);
            }
            let step = self.env.step(action)?;
            self.window.push(step.obs);
        }
        self.progress.episode_actions = actions;
        Ok(())
    }

    /// Runs to the configured number of steps, emitting events to `sink`, then evaluates the
    /// final policy. A run resumed at its end only evaluates.
    pub fn run(&mut self, sink: &mut dyn Sink) -> Result<RunEnd, TrainError> {
        let started = Instant::now();
        let wall_before = self.progress.wall_time;
        let wall = |started: &Instant| wall_before + started.elapsed().as_secs_f64();
        sink.emit(&Event::Started {
            name: self.config.run_name(),
            step: self.progress.step,
            params: self.sac.param_counts(),
        })?;
        if self.progress.step == 0 {
            self.start_episode()?;
        }
        let mut epoch_began = *self.progress.epoch_start_wall.get_or_insert(wall_before);
        let dim = self.env.action_space().dim();
        let mut action = vec![0.0; dim];
        // The step of this run's last checkpoint: a stop asked for during an epoch's
        // evaluation is seen after that epoch's checkpoint, which need not be written twice.
        let mut checkpointed = None;
        while self.progress.step < self.config.steps {
            if self.stop.load(Ordering::Relaxed) {
                if checkpointed != Some(self.progress.step) {
                    self.progress.wall_time = wall(&started);
                    self.checkpoint(sink)?;
                }
                return Ok(RunEnd::Stopped);
            }
            let pretraining = self.progress.step < self.config.pretrain_steps;
            let (episode, first_step) = (self.progress.episode, self.episode_first_step());
            let heuristic_episode =
                self.config.episode_actor(episode, first_step) == Actor::Heuristic;
            let actor = self
                .config
                .step_actor(episode, first_step, self.progress.step);
            match (actor, &mut self.heuristic) {
                (Actor::Heuristic, Some(heuristic)) => heuristic.act(&self.window, &mut action),
                (Actor::Random, _) => action
                    .iter_mut()
                    .for_each(|a| *a = self.progress.rng.random_range(-1.0..=1.0)),
                _ => {
                    action = self
                        .sac
                        .act(self.window.as_slice(), 1, true, &mut self.progress.rng);
                }
            }
            let step = self.env.step(&action)?;
            let (reward, cost, terminated, done) =
                (step.reward, step.cost, step.terminated, step.done());
            self.replay.push(
                heuristic_episode,
                &action,
                reward,
                cost,
                step.obs,
                terminated,
            );
            self.window.push(step.obs);
            self.progress.episode_actions.extend_from_slice(&action);
            self.progress.step += 1;
            self.progress.episode_return += reward;
            self.progress.episode_cost += cost;
            self.progress.cumulative_return += reward;
            self.progress.cumulative_cost += cost;

            if !pretraining && self.replay.len() >= self.config.agent.batch_size {
                let batch = self
                    .replay
                    .sample(self.config.agent.batch_size, &mut self.progress.rng);
                let stats = self
                    .sac
                    .update(&batch, self.progress.step, &mut self.progress.rng)?;
                self.progress.epoch_stats.push(stats);
            }
            if done {
                let record = EpisodeRecord {
                    phase: Phase::Train,
                    epoch: self.epoch(),
                    step: self.progress.step,
                    ret: self.progress.episode_return,
                    cost: self.progress.episode_cost,
                    length: self.progress.episode_actions.len() / dim,
                };
                self.progress.epoch_returns.push(record.ret);
                self.progress.epoch_costs.push(record.cost);
                // Acted wholly by the agent if it started past pre-training (the thesis's
                // "after random exploration") and is not a heuristic episode.
                if self.episode_actor() == Actor::Agent {
                    self.progress.after_pretraining.add(&record);
                }
                sink.emit(&Event::Episode(record))?;
                self.progress.episode += 1;
                self.start_episode()?;
            }
            if self.progress.step.is_multiple_of(PROGRESS_EVERY) {
                sink.emit(&Event::Progress {
                    step: self.progress.step,
                    total: self.config.steps,
                    alpha: self.sac.alpha(),
                    sigma: self.sac.sigma(),
                })?;
            }
            let epoch_over =
                (self.progress.step - self.progress.epoch_start_step) >= self.config.epoch_length;
            if epoch_over || self.progress.step == self.config.steps {
                let now = wall(&started);
                let epoch = self.epoch_end(now, now - epoch_began, sink)?;
                sink.emit(&Event::Epoch(epoch))?;
                self.progress.wall_time = wall(&started);
                self.progress.epoch_start_wall = Some(self.progress.wall_time);
                self.checkpoint(sink)?;
                checkpointed = Some(self.progress.step);
                // The next epoch is timed from after the checkpoint's writing (in a run
                // resumed from it, from just before).
                epoch_began = wall(&started);
            }
        }
        // A stop ends the final evaluation too: the checkpoint of the last step stands, and
        // the run resumed from it evaluates again (its logs cut back to that checkpoint).
        let mut finals = Vec::with_capacity(self.config.final_eval_episodes);
        for i in 0..self.config.final_eval_episodes as u64 {
            if self.stop.load(Ordering::Relaxed) {
                return Ok(RunEnd::Stopped);
            }
            finals.push(self.evaluate_episode(FINAL_ROUND, i, sink)?);
        }
        let (train_return, train_cost) = self.progress.after_pretraining.means();
        sink.emit(&Event::Finished {
            step: self.progress.step,
            train_return,
            train_cost,
            test_return: Spread::of(finals.iter().map(|e| e.ret)),
            test_cost: Spread::of(finals.iter().map(|e| e.cost)),
            cumulative_return: self.progress.cumulative_return,
            cumulative_cost: self.progress.cumulative_cost,
            wall_time: wall(&started),
        })?;
        Ok(RunEnd::Finished)
    }

    fn epoch(&self) -> u64 {
        self.progress.epoch_start_step / self.config.epoch_length
    }

    /// Evaluates, summarises the epoch and starts the next one.
    fn epoch_end(
        &mut self,
        wall_time: f64,
        epoch_seconds: f64,
        sink: &mut dyn Sink,
    ) -> Result<EpochRecord, TrainError> {
        let epoch = self.epoch();
        let tests = self.evaluate(epoch, self.config.eval_episodes, sink)?;
        let stats = std::mem::take(&mut self.progress.epoch_stats);
        let mean = |f: fn(&UpdateStats) -> f64| {
            if stats.is_empty() {
                f64::NAN
            } else {
                stats.iter().map(f).sum::<f64>() / stats.len() as f64
            }
        };
        let mean_of = |v: &[f64]| {
            if v.is_empty() {
                f64::NAN
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        };
        let steps = self.progress.step - self.progress.epoch_start_step;
        let record = EpochRecord {
            epoch,
            step: self.progress.step,
            updates: self.sac.updates(),
            wall_time,
            steps_per_second: steps as f64 / epoch_seconds.max(1e-9),
            train_return: mean_of(&self.progress.epoch_returns),
            train_cost: mean_of(&self.progress.epoch_costs),
            test_return: Spread::of(tests.iter().map(|e| e.ret)),
            test_cost: Spread::of(tests.iter().map(|e| e.cost)),
            alpha: self.sac.alpha(),
            sigma: self.sac.sigma(),
            sigma_terms: self.sac.sigma_terms(),
            q_loss: mean(|s| s.q_loss),
            cost_q_loss: mean(|s| s.cost_q_loss),
            actor_loss: mean(|s| s.actor_loss),
            entropy: mean(|s| s.entropy),
            cost_threshold: stats.last().map_or(f64::NAN, |s| s.cost_threshold),
            cumulative_return: self.progress.cumulative_return,
            cumulative_cost: self.progress.cumulative_cost,
        };
        self.progress.epoch_returns.clear();
        self.progress.epoch_costs.clear();
        self.progress.epoch_start_step = self.progress.step;
        Ok(record)
    }

    /// `episodes` deterministic episodes on the evaluation environment, seeded from the run's
    /// seed and `round`, so every round (and a resumed run) sees the same episodes.
    fn evaluate(
        &mut self,
        round: u64,
        episodes: usize,
        sink: &mut dyn Sink,
    ) -> Result<Vec<EpisodeRecord>, TrainError> {
        (0..episodes as u64)
            .map(|i| self.evaluate_episode(round, i, sink))
            .collect()
    }

    /// The evaluation episode `i` of `round` (see [`Trainer::evaluate`]).
    fn evaluate_episode(
        &mut self,
        round: u64,
        i: u64,
        sink: &mut dyn Sink,
    ) -> Result<EpisodeRecord, TrainError> {
        let mut window = Window::new(self.window.len(), self.window.dim());
        let seed = derive_seed(
            self.config.seed,
            EVAL_EPISODES,
            round.wrapping_mul(1 << 20) ^ i,
        );
        window.reset(self.eval_env.reset(Some(seed))?);
        let (mut ret, mut cost, mut length) = (0.0, 0.0, 0);
        loop {
            let action = self
                .sac
                .act(window.as_slice(), 1, false, &mut self.progress.rng);
            let step = self.eval_env.step(&action)?;
            ret += step.reward;
            cost += step.cost;
            length += 1;
            if step.done() {
                break;
            }
            window.push(step.obs);
        }
        let record = EpisodeRecord {
            phase: Phase::Test,
            epoch: self.epoch(),
            step: self.progress.step,
            ret,
            cost,
            length,
        };
        sink.emit(&Event::Episode(record))?;
        Ok(record)
    }
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;

    #[test]
    fn a_resolved_config_holds_every_default() {
        let resolved = resolve_config(json!({"env": "POCanon16-v0", "seed": 3})).expect("valid");
        assert_eq!(resolved["seed"], 3);
        assert_eq!(resolved["agent"]["gamma"], 0.99);
        assert_eq!(resolved["agent"]["encoder"]["kind"], "mlp");
        let again = resolve_config(resolved.clone()).expect("still valid");
        assert_eq!(again, resolved, "resolving twice changes nothing");
    }

    #[test]
    fn a_refused_config_is_named_by_what_is_wrong_with_it() {
        for (config, needle) in [
            (json!({"env": "POCanon17-v0"}), "POCanon17-v0"),
            (
                json!({"agent": {"encoder": {"kind": "transformer"}}}),
                "transformer",
            ),
            (json!({"agent": {"colour": 1}}), "colour"),
            (json!({"steps": -5}), "-5"),
            (json!({"agent": {"gamma": 1.5}}), "gamma must lie in [0, 1]"),
            (
                json!({"epoch_length": 0}),
                "epoch_length must be at least 1",
            ),
            (
                json!({"env_params": {"max_episode_steps": "long"}}),
                "max_episode_steps",
            ),
        ] {
            let err = resolve_config(config.clone())
                .expect_err("refused")
                .to_string();
            assert!(err.contains(needle), "{config}: {err} should name {needle}");
        }
    }

    #[test]
    fn heuristic_episodes_come_at_their_stated_rate_and_a_pre_training_mix_at_its_share() {
        let config = TrainConfig {
            pretrain_steps: 10_000,
            pretrain_policy: PretrainPolicy::Mixed,
            pretrain_mix: PretrainMix {
                heuristic: 0.3,
                order: experience::MixOrder::Interleaved,
            },
            heuristic_episodes: 0.1,
            ..Default::default()
        };
        let n = 4000;
        let share = |first_step: u64, actor: Actor| {
            let hits = (0..n)
                .filter(|&e| config.episode_actor(e, first_step) == actor)
                .count();
            hits as f64 / n as f64
        };
        // Within four standard deviations of the stated share.
        let near = |got: f64, p: f64| (got - p).abs() < 4.0 * (p * (1.0 - p) / n as f64).sqrt();
        let pretraining = share(0, Actor::Heuristic);
        assert!(near(pretraining, 0.3), "{pretraining}");
        assert_eq!(share(0, Actor::Agent), 0.0);
        let later = share(10_000, Actor::Heuristic);
        assert!(near(later, 0.1), "{later}");
        assert_eq!(share(10_000, Actor::Random), 0.0);
    }

    #[test]
    fn an_invalid_setting_is_an_error_that_names_its_field() {
        let mut config = TrainConfig::default();
        config.agent.encoder.hidden = 0;
        let err = config.check(&Registry::standard()).expect_err("refused");
        assert!(
            matches!(
                &err,
                TrainError::Config(ConfigError::Invalid {
                    field: "encoder.hidden",
                    ..
                })
            ),
            "{err}"
        );
        assert_eq!(
            err.to_string(),
            "invalid configuration: encoder.hidden must be at least 1"
        );
    }
}
