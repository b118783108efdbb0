//! Controllers: policies that are not learned. The random policy and each environment's
//! heuristic ("legacy controller", thesis 6.1) act through this one trait, on the same
//! [`Window`] an agent sees.

use rand::{Rng, SeedableRng};

use crate::rng::EnvRng;
use crate::window::Window;

/// A policy that picks an action from the window of recent observations.
pub trait Controller: Send {
    /// Called at the start of every episode, before the first `act`.
    fn reset(&mut self) {}

    /// Writes an action, each component in `[-1, 1]`, into `action`.
    fn act(&mut self, window: &Window, action: &mut [f32]);
}

/// Uniformly random actions in `[-1, 1]^n`.
#[derive(Debug, Clone)]
pub struct RandomController {
    rng: EnvRng,
}

impl RandomController {
    /// A random policy whose actions are fixed by `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            rng: EnvRng::seed_from_u64(seed),
        }
    }
}

impl Controller for RandomController {
    fn act(&mut self, _window: &Window, action: &mut [f32]) {
        for a in action {
            *a = self.rng.random_range(-1.0..=1.0);
        }
    }
}
