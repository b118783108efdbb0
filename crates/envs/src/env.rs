//! The [`Env`] trait every environment implements, and [`NativeEnv`], which turns a [`Model`]
//! (the dynamics of one native environment) into an [`Env`] with action checks, clipping,
//! seeding and a time limit shared by all of them.

use rand::SeedableRng;

use crate::controller::Controller;
use crate::error::EnvError;
use crate::rng::EnvRng;
use crate::space::BoxSpace;

/// The seed an environment uses when it is reset without one before it was ever seeded, so
/// that a run is reproducible even when nobody chose a seed.
pub const DEFAULT_SEED: u64 = 0;

/// What one step returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step<'a> {
    /// The observation after the step (one frame; see [`crate::Window`] for the agent's view).
    pub obs: &'a [f32],
    /// The reward of the step.
    pub reward: f64,
    /// The safety cost of the step (0 when the step was safe).
    pub cost: f64,
    /// The episode reached a terminal state: do not bootstrap from `obs`.
    pub terminated: bool,
    /// The episode was cut by the time limit: `obs` is a real next state to bootstrap from.
    pub truncated: bool,
}

impl Step<'_> {
    /// True if and only if the episode is over, by termination or truncation.
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// A reinforcement-learning environment with a safety cost.
///
/// Observations and actions are `f32` boxes; every action component is meaningful in `[-1, 1]`
/// and is clipped to it. The same seed and the same actions give bit-identical trajectories.
pub trait Env: Send {
    /// Bounds of one observation frame.
    fn observation_space(&self) -> &BoxSpace;

    /// Bounds of an action: always `[-1, 1]^n`.
    fn action_space(&self) -> &BoxSpace;

    /// Starts a new episode and returns its first observation. `Some(seed)` reseeds the
    /// environment's generator; `None` continues its stream (from [`DEFAULT_SEED`] if it was
    /// never seeded), so consecutive episodes differ but a run stays reproducible.
    fn reset(&mut self, seed: Option<u64>) -> Result<&[f32], EnvError>;

    /// Applies an action. Errors, without changing the state, if the action has the wrong size or
    /// a non-finite component, or if the episode is over.
    fn step(&mut self, action: &[f32]) -> Result<Step<'_>, EnvError>;

    /// Draws the current state as a standalone SVG document.
    fn render_svg(&self) -> Result<String, EnvError>;

    /// The environment's heuristic ("legacy") controller, if it has one.
    fn heuristic(&self) -> Option<Box<dyn Controller>>;
}

/// What a model's step produced, before the time limit is applied.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Outcome {
    /// The reward of the step.
    pub reward: f64,
    /// The safety cost of the step.
    pub cost: f64,
    /// The episode reached a terminal state.
    pub terminated: bool,
}

/// The dynamics of a native environment. [`NativeEnv`] does the checks, the clipping, the
/// seeding and the time limit, so a model only simulates.
pub trait Model: Send + 'static {
    /// Bounds of one observation frame. Every observation the model writes must lie inside.
    fn observation_space(&self) -> BoxSpace;

    /// Number of action components.
    fn action_dim(&self) -> usize;

    /// Starts a new episode, drawing from `rng`, and writes the first observation into `obs`.
    fn reset(&mut self, rng: &mut EnvRng, obs: &mut [f32]);

    /// Advances one step with an action whose components are finite and in `[-1, 1]`, and writes
    /// the next observation into `obs`.
    fn step(&mut self, action: &[f32], rng: &mut EnvRng, obs: &mut [f32]) -> Outcome;

    /// Draws the current state as a standalone SVG document.
    fn render_svg(&self) -> String;

    /// A controller that solves the task moderately well from the observations alone.
    fn heuristic(&self) -> Box<dyn Controller>;
}

/// Checks that `action` fits an `expected`-dimensional action space and copies it, clipped to
/// `[-1, 1]`, into `clipped`. Shared by every [`Env`] so that all of them reject the same inputs.
pub fn check_action(
    action: &[f32],
    expected: usize,
    clipped: &mut Vec<f32>,
) -> Result<(), EnvError> {
    if action.len() != expected {
        return Err(EnvError::ActionSize {
            expected,
            got: action.len(),
        });
    }
    if let Some((index, &value)) = action.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(EnvError::NonFiniteAction { index, value });
    }
    clipped.clear();
    clipped.extend(action.iter().map(|a| a.clamp(-1.0, 1.0)));
    Ok(())
}

/// A [`Model`] made into an [`Env`].
#[derive(Debug)]
pub struct NativeEnv<M> {
    model: M,
    rng: EnvRng,
    obs: Vec<f32>,
    clipped: Vec<f32>,
    observation_space: BoxSpace,
    action_space: BoxSpace,
    max_episode_steps: Option<usize>,
    elapsed: usize,
    running: bool,
}

impl<M: Model> NativeEnv<M> {
    /// Wraps `model`; episodes are truncated after `max_episode_steps` steps when it is `Some`.
    pub fn new(model: M, max_episode_steps: Option<usize>) -> Self {
        let observation_space = model.observation_space();
        let action_space = BoxSpace::uniform(model.action_dim(), -1.0, 1.0);
        Self {
            obs: vec![0.0; observation_space.dim()],
            clipped: Vec::with_capacity(action_space.dim()),
            rng: EnvRng::seed_from_u64(DEFAULT_SEED),
            model,
            observation_space,
            action_space,
            max_episode_steps,
            elapsed: 0,
            running: false,
        }
    }

    /// The wrapped model.
    pub fn model(&self) -> &M {
        &self.model
    }
}

impl<M: Model> Env for NativeEnv<M> {
    fn observation_space(&self) -> &BoxSpace {
        &self.observation_space
    }

    fn action_space(&self) -> &BoxSpace {
        &self.action_space
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<&[f32], EnvError> {
        if let Some(seed) = seed {
            self.rng = EnvRng::seed_from_u64(seed);
        }
        self.model.reset(&mut self.rng, &mut self.obs);
        self.elapsed = 0;
        self.running = true;
        Ok(&self.obs)
    }

    fn step(&mut self, action: &[f32]) -> Result<Step<'_>, EnvError> {
        if !self.running {
            return Err(EnvError::NeedsReset);
        }
        check_action(action, self.action_space.dim(), &mut self.clipped)?;
        let outcome = self.model.step(&self.clipped, &mut self.rng, &mut self.obs);
        self.elapsed += 1;
        let truncated = !outcome.terminated
            && self
                .max_episode_steps
                .is_some_and(|max| self.elapsed >= max);
        self.running = !(outcome.terminated || truncated);
        Ok(Step {
            obs: &self.obs,
            reward: outcome.reward,
            cost: outcome.cost,
            terminated: outcome.terminated,
            truncated,
        })
    }

    fn render_svg(&self) -> Result<String, EnvError> {
        Ok(self.model.render_svg())
    }

    fn heuristic(&self) -> Option<Box<dyn Controller>> {
        Some(self.model.heuristic())
    }
}
