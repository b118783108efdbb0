//! `polab reproduce --estimate`: what an entry costs at a budget on this machine, from the
//! step costs of its own cells timed here for a few seconds each, without submitting anything.
//! A cell is a job's configuration but for its seed and its step and episode counts: the
//! settings that change what a step costs.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use anyhow::Context;
use polab_agents::{Backend, ReplayBuffer, Sac, TrainConfig, resolve_config};
use polab_envs::{Controller, RandomController, Registry, Window};
use rand::SeedableRng;
use serde_json::Value;

use crate::bench::Episode;

/// How long a cell's training steps are timed.
pub const PROBE: Duration = Duration::from_secs(2);

/// The settings of a job that scale its length, not its steps' cost.
const COUNTS: [&str; 6] = [
    "seed",
    "steps",
    "pretrain_steps",
    "epoch_length",
    "eval_episodes",
    "final_eval_episodes",
];

/// Seconds per step of one cell on this machine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepCosts {
    /// A pre-training step: a random action, the environment's step, the replay's push. (A
    /// heuristic's action costs about as little.)
    pub pretrain: f64,
    /// A training step: the agent's action, the environment's step, a batch and one update.
    pub train: f64,
    /// An evaluation step: a deterministic action and the environment's step.
    pub eval: f64,
    /// Steps an evaluation episode lasts at most (the environment's limit, the learner's
    /// horizon): evaluation is costed as if every episode ran to it.
    pub episode: u64,
}

impl StepCosts {
    /// The seconds a job of `config` takes: its pre-training, its training steps and its
    /// evaluation episodes (after each epoch and at the end), as `Trainer::run` takes them.
    pub fn job_seconds(&self, config: &TrainConfig) -> f64 {
        let pretrain = config.pretrain_steps.min(config.steps);
        let epochs = config.steps.div_ceil(config.epoch_length);
        let episodes = epochs * config.eval_episodes as u64 + config.final_eval_episodes as u64;
        pretrain as f64 * self.pretrain
            + (config.steps - pretrain) as f64 * self.train
            + (episodes * self.episode) as f64 * self.eval
    }
}

/// The hours `workers` take over jobs of `seconds`, claimed in this order (the queue's, by
/// id) each by the first worker free: the last job's end.
pub fn wall_hours(seconds: &[f64], workers: usize) -> f64 {
    let mut free_at = vec![0.0_f64; workers.max(1)];
    for job in seconds {
        let first = free_at
            .iter_mut()
            .min_by(|a, b| a.total_cmp(b))
            .expect("a worker");
        *first += job;
    }
    free_at.into_iter().fold(0.0, f64::max) / 3600.0
}

/// Times cells and remembers them, so that each is timed once however many jobs share it.
pub struct Timer {
    registry: Registry,
    /// How long a cell's training steps are timed (at least a few, whatever it says).
    probe: Duration,
    cells: HashMap<String, StepCosts>,
}

impl Timer {
    /// A timer that times each cell's training steps for about `probe`.
    pub fn new(probe: Duration) -> Self {
        Self {
            registry: Registry::standard(),
            probe,
            cells: HashMap::new(),
        }
    }

    /// Cells timed so far.
    pub fn cells(&self) -> usize {
        self.cells.len()
    }

    /// The job of `config` (as submitted: a job's configuration): its cell and the seconds it
    /// takes here.
    pub fn job(&mut self, config: &Value) -> anyhow::Result<(String, f64)> {
        let resolved = resolve_config(config.clone())?;
        let train: TrainConfig = serde_json::from_value(resolved.clone())?;
        let mut cell = resolved;
        if let Some(fields) = cell.as_object_mut() {
            for field in COUNTS {
                fields.remove(field);
            }
        }
        let key = cell.to_string();
        let costs = match self.cells.get(&key) {
            Some(costs) => *costs,
            None => {
                let costs = time_cell(&train, &self.registry, self.probe)
                    .with_context(|| format!("timing the cell {key}"))?;
                self.cells.insert(key.clone(), costs);
                costs
            }
        };
        Ok((key, costs.job_seconds(&train)))
    }
}

/// What sets a cell's speed, for people: `POFlowers320-v0, attention (2 heads) 128 wide, L = 320,
/// unconstrained`.
fn describe(config: &TrainConfig, len: usize) -> String {
    let encoder = &config.agent.encoder;
    let kind = serde_json::to_value(encoder.kind)
        .ok()
        .and_then(|k| k.as_str().map(str::to_owned))
        .unwrap_or_default();
    let heads = if encoder.kind == polab_agents::EncoderKind::Attention {
        format!(" ({} heads)", encoder.heads)
    } else {
        String::new()
    };
    let limit = config
        .agent
        .cost_limit
        .map_or_else(|| "unconstrained".to_owned(), |d| format!("d = {d}"));
    format!(
        "{}, {kind}{heads} {} wide, L = {len}, {limit}",
        config.env, encoder.hidden
    )
}

/// Times `config`'s steps on the CPU: random steps into a replay buffer, then the training
/// loop after pre-training (as `polab bench agents` times it), then deterministic actions.
fn time_cell(
    config: &TrainConfig,
    registry: &Registry,
    probe: Duration,
) -> anyhow::Result<StepCosts> {
    let spec = registry
        .spec(&config.env)?
        .with_overrides(&config.env_params)?;
    let env = registry.build(&spec)?;
    let dims = config.dims(&spec, env.as_ref());
    let len = dims.len;
    let device = Backend::Cpu.device().map_err(anyhow::Error::msg)?;
    let mut sac = Sac::new(config.agent.clone(), dims, &device, config.seed)?;
    let mut episode = Episode {
        env,
        window: Window::new(len, dims.obs),
    };
    let mut replay = ReplayBuffer::new(len, dims.obs, dims.action, None);
    let first = episode.env.reset(Some(config.seed))?;
    episode.window.reset(first);
    replay.start_episode(first);
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(config.seed);

    let (mut random, mut action) = (RandomController::new(config.seed), vec![0.0; dims.action]);
    let batch = config.agent.batch_size;
    // Random and deterministic steps cost little beside an update: a quarter of the probe.
    let pretrain = per_step(probe / 4, 4 * batch, || {
        random.act(&episode.window, &mut action);
        episode.step(&action, &mut replay)
    })?;
    // The first updates allocate the optimisers' state: not what a long run sees.
    let mut train_step = |step: u64| -> anyhow::Result<()> {
        let action = sac.act(episode.window.as_slice(), 1, true, &mut rng);
        episode.step(&action, &mut replay)?;
        let batch = replay.sample(batch, &mut rng);
        sac.update(&batch, step, &mut rng).context("update")?;
        Ok(())
    };
    for step in 0..3 {
        train_step(step)?;
    }
    let mut step = 3;
    let train = per_step(probe, 3, || {
        step += 1;
        train_step(step)
    })?;
    let eval = per_step(probe / 4, 3, || {
        let action = sac.act(episode.window.as_slice(), 1, false, &mut rng);
        let step = episode.env.step(&action)?;
        episode.window.push(step.obs);
        if step.done() {
            episode.window.reset(episode.env.reset(None)?);
        }
        Ok(())
    })?;
    eprintln!(
        "  {}: {:.1} training and {:.0} evaluation steps/s",
        describe(config, len),
        1.0 / train,
        1.0 / eval
    );
    Ok(StepCosts {
        pretrain,
        train,
        eval,
        episode: dims.horizon as u64,
    })
}

/// The mean seconds of `step`, run at least `least` times and then until `probe` has passed.
fn per_step(
    probe: Duration,
    least: usize,
    mut step: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<f64> {
    let started = Instant::now();
    let mut steps = 0;
    while steps < least || started.elapsed() < probe {
        step()?;
        steps += 1;
    }
    Ok(started.elapsed().as_secs_f64() / steps as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pre-training, training and evaluation each at their own cost: 1 000 random steps, 9 000
    /// trained, and 5 epochs x 2 + 10 final evaluation episodes of 200 steps.
    #[test]
    fn a_job_costs_its_pretraining_training_and_evaluation_steps() {
        let costs = StepCosts {
            pretrain: 1e-4,
            train: 1e-2,
            eval: 1e-3,
            episode: 200,
        };
        let config = TrainConfig {
            steps: 10_000,
            pretrain_steps: 1_000,
            epoch_length: 2_000,
            eval_episodes: 2,
            final_eval_episodes: 10,
            ..TrainConfig::default()
        };
        let expected = 1_000.0 * 1e-4 + 9_000.0 * 1e-2 + 20.0 * 200.0 * 1e-3;
        assert!((costs.job_seconds(&config) - expected).abs() < 1e-9);
        // A pre-training longer than the run is all of it; a last, short epoch is evaluated.
        let short = TrainConfig {
            steps: 500,
            pretrain_steps: 1_000,
            epoch_length: 300,
            ..config
        };
        let expected = 500.0 * 1e-4 + (2.0 * 2.0 + 10.0) * 200.0 * 1e-3;
        assert!((costs.job_seconds(&short) - expected).abs() < 1e-9);
    }

    /// Jobs go to the first worker free, in the queue's order: the long job last leaves the
    /// other worker idle.
    #[test]
    fn the_wall_hours_are_the_last_workers_end() {
        let hours = |seconds: &[f64], workers| wall_hours(seconds, workers) * 3600.0;
        assert_eq!(hours(&[10.0, 20.0, 30.0], 1), 60.0);
        assert_eq!(hours(&[10.0, 20.0, 30.0], 2), 40.0);
        assert_eq!(hours(&[30.0, 20.0, 10.0], 2), 30.0);
        assert_eq!(hours(&[10.0, 20.0, 30.0], 3), 30.0);
        assert_eq!(hours(&[], 2), 0.0);
    }

    /// Jobs that differ in seed and step counts share a cell and are timed once; the update
    /// makes a training step dearer than a random one, and the episode is the environment's.
    #[test]
    fn a_cell_is_timed_once_for_every_job_that_shares_it() {
        let mut timer = Timer::new(Duration::from_millis(20));
        let config = serde_json::json!({
            "env": "POPendulum-v0",
            "steps": 64,
            "pretrain_steps": 16,
            "agent": { "batch_size": 16, "encoder": { "hidden": 16 } },
        });
        let (cell, seconds) = timer.job(&config).expect("timed");
        let mut longer = config.clone();
        longer["seed"] = 7.into();
        longer["steps"] = 128.into();
        let (same, longer_seconds) = timer.job(&longer).expect("timed");
        assert_eq!((timer.cells(), &same), (1, &cell));
        assert!(longer_seconds > seconds && seconds > 0.0);
        let costs = *timer.cells.values().next().expect("a cell");
        assert!(costs.train > costs.pretrain, "{costs:?}");
        assert_eq!(costs.episode, 200);
        let mut wider = config;
        wider["agent"]["encoder"]["hidden"] = 32.into();
        timer.job(&wider).expect("timed");
        assert_eq!(timer.cells(), 2);
    }
}
