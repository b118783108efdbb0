//! Where a run's experience comes from and where it is kept: who acts in pre-training (the
//! random policy, the environment's heuristic or a mixture of both, thesis 7.10 and 8.3.2), and
//! the replay, one buffer for everything or the heuristic's experience in a buffer apart that
//! each batch draws a stated share from (8.3.2's "replay buffer sharing").

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::ConfigError;
use crate::replay::{Batch, ReplayBuffer};

/// Who acts during pre-training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PretrainPolicy {
    /// Uniformly random actions.
    Random,
    /// The environment's heuristic ("legacy") controller (thesis 7.10).
    Heuristic,
    /// Each pre-training episode one or the other, as `pretrain_mix` says.
    Mixed,
}

/// How a mixed pre-training splits its episodes between the heuristic and the random policy.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PretrainMix {
    /// The heuristic's share of pre-training, in [0, 1].
    pub heuristic: f64,
    /// Which comes when.
    pub order: MixOrder,
}

impl Default for PretrainMix {
    fn default() -> Self {
        Self {
            heuristic: 0.5,
            order: MixOrder::Interleaved,
        }
    }
}

/// The schedule of a mixed pre-training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MixOrder {
    /// Each episode the heuristic's with probability `heuristic`, drawn from the run's seed.
    Interleaved,
    /// The episodes that start in the first `heuristic` share of pre-training's steps are the
    /// heuristic's, the rest random.
    HeuristicFirst,
    /// Random episodes first, the heuristic's in the last `heuristic` share of the steps.
    RandomFirst,
}

impl PretrainMix {
    /// Whether the pre-training episode that starts at `first_step` of `pretrain_steps` is the
    /// heuristic's; `draw`, uniform in [0, 1), is the episode's own.
    pub(crate) fn heuristic_acts(&self, first_step: u64, pretrain_steps: u64, draw: f64) -> bool {
        let at = first_step as f64 / pretrain_steps as f64;
        match self.order {
            MixOrder::Interleaved => draw < self.heuristic,
            MixOrder::HeuristicFirst => at < self.heuristic,
            MixOrder::RandomFirst => at >= 1.0 - self.heuristic,
        }
    }
}

/// Checks that `value` is a share, in [0, 1].
pub(crate) fn share(field: &'static str, value: f64) -> Result<(), ConfigError> {
    if (0.0..=1.0).contains(&value) {
        Ok(())
    } else {
        Err(ConfigError::invalid(field, "must lie in [0, 1]"))
    }
}

/// The replay buffers: one for all experience, or the heuristic's episodes in a buffer of their
/// own from which each batch draws `demo_share` of its rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Replay {
    pub(crate) main: ReplayBuffer,
    pub(crate) demos: Option<ReplayBuffer>,
    demo_share: f64,
}

impl Replay {
    /// Buffers for windows of `len` frames of `dim` features and `action_dim` actions, each
    /// bounded to `capacity` transitions; with `demo_share`, the heuristic's apart.
    pub fn new(
        len: usize,
        dim: usize,
        action_dim: usize,
        capacity: Option<usize>,
        demo_share: Option<f64>,
    ) -> Self {
        let buffer = || ReplayBuffer::new(len, dim, action_dim, capacity);
        Self {
            main: buffer(),
            demos: demo_share.map(|_| buffer()),
            demo_share: demo_share.unwrap_or(0.0),
        }
    }

    /// These buffers' settings with the given contents, as a checkpoint restores them.
    pub(crate) fn with_contents(self, main: ReplayBuffer, demos: Option<ReplayBuffer>) -> Self {
        Self {
            main,
            demos,
            ..self
        }
    }

    /// Transitions stored in all.
    pub fn len(&self) -> usize {
        self.main.len() + self.demos.as_ref().map_or(0, ReplayBuffer::len)
    }

    /// True if and only if no transition is stored.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The buffer an episode goes into: the heuristic's own where it has one.
    fn buffer(&mut self, heuristic: bool) -> &mut ReplayBuffer {
        match &mut self.demos {
            Some(demos) if heuristic => demos,
            _ => &mut self.main,
        }
    }

    /// Starts an episode, the heuristic's or not, with its first observation. A whole episode
    /// goes into one buffer, since its windows reach back to its start.
    pub fn start_episode(&mut self, heuristic: bool, obs: &[f32]) {
        self.buffer(heuristic).start_episode(obs);
    }

    /// Stores one step of the current episode, which started as the heuristic's or not.
    pub fn push(
        &mut self,
        heuristic: bool,
        action: &[f32],
        reward: f64,
        cost: f64,
        next_obs: &[f32],
        terminated: bool,
    ) {
        self.buffer(heuristic)
            .push(action, reward, cost, next_obs, terminated);
    }

    /// `size` transitions: `demo_share` of them (rounded) from the heuristic's buffer, the rest
    /// from the other, each uniformly with replacement; all from one while the other is empty.
    ///
    /// # Panics
    /// If no transition is stored.
    pub fn sample(&self, size: usize, rng: &mut impl Rng) -> Batch {
        let Some(demos) = self.demos.as_ref().filter(|d| !d.is_empty()) else {
            return self.main.sample(size, rng);
        };
        if self.main.is_empty() {
            return demos.sample(size, rng);
        }
        let from_demos = (self.demo_share * size as f64).round() as usize;
        let mut batch = Batch::default();
        demos.sample_into(from_demos, rng, &mut batch);
        self.main.sample_into(size - from_demos, rng, &mut batch);
        batch
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;

    /// A replay of 1-feature frames whose episodes' rewards say where they were stored: 1 for
    /// the heuristic's, 0 for the others.
    fn replay(demo_share: Option<f64>) -> Replay {
        let mut replay = Replay::new(2, 1, 1, None, demo_share);
        for episode in 0..20 {
            let heuristic = episode % 4 == 0;
            replay.start_episode(heuristic, &[0.0]);
            for t in 1..=10 {
                let reward = if heuristic { 1.0 } else { 0.0 };
                replay.push(heuristic, &[0.0], reward, 0.0, &[t as f32], t == 10);
            }
        }
        replay
    }

    #[test]
    fn two_buffers_give_each_batch_its_stated_share_of_heuristic_rows() {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        for (share, expected) in [(0.25, 16), (0.5, 32), (0.1, 6), (0.0, 0), (1.0, 64)] {
            let replay = replay(Some(share));
            assert_eq!(replay.len(), 200);
            for _ in 0..20 {
                let batch = replay.sample(64, &mut rng);
                assert_eq!(batch.size, 64);
                assert_eq!(batch.windows.len(), 64 * 2);
                let heuristic = batch.rewards.iter().filter(|&&r| r == 1.0).count();
                assert_eq!(heuristic, expected, "share {share}");
            }
        }
    }

    #[test]
    fn one_buffer_samples_the_heuristic_in_proportion_to_its_transitions() {
        let replay = replay(None);
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(4);
        let rows = 64 * 200;
        let heuristic: usize = (0..200)
            .map(|_| {
                let batch = replay.sample(64, &mut rng);
                batch.rewards.iter().filter(|&&r| r == 1.0).count()
            })
            .sum();
        // 5 of the 20 episodes are the heuristic's: a quarter, within four standard deviations.
        let share = heuristic as f64 / rows as f64;
        assert!(
            (share - 0.25).abs() < 4.0 * (0.25f64 * 0.75 / rows as f64).sqrt(),
            "{share}"
        );
    }

    #[test]
    fn a_batch_draws_from_the_one_buffer_that_holds_anything() {
        let mut replay = Replay::new(2, 1, 1, None, Some(0.5));
        replay.start_episode(true, &[0.0]);
        replay.push(true, &[0.0], 1.0, 0.0, &[1.0], false);
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(5);
        let batch = replay.sample(8, &mut rng);
        assert_eq!(batch.rewards, [1.0; 8]);
    }

    #[test]
    fn a_mixed_schedule_gives_the_heuristic_its_share_of_pre_training() {
        let heuristic_first = PretrainMix {
            heuristic: 0.3,
            order: MixOrder::HeuristicFirst,
        };
        let random_first = PretrainMix {
            order: MixOrder::RandomFirst,
            ..heuristic_first
        };
        let starts: Vec<u64> = (0..100).map(|e| e * 10).collect();
        let count = |mix: &PretrainMix| {
            starts
                .iter()
                .filter(|&&s| mix.heuristic_acts(s, 1000, 0.0))
                .count()
        };
        assert_eq!(count(&heuristic_first), 30);
        assert_eq!(count(&random_first), 30);
        assert!(heuristic_first.heuristic_acts(290, 1000, 0.9));
        assert!(!heuristic_first.heuristic_acts(300, 1000, 0.0));
        assert!(random_first.heuristic_acts(700, 1000, 0.9));
        assert!(!random_first.heuristic_acts(690, 1000, 0.0));
        let interleaved = PretrainMix {
            heuristic: 0.3,
            order: MixOrder::Interleaved,
        };
        assert!(interleaved.heuristic_acts(900, 1000, 0.29));
        assert!(!interleaved.heuristic_acts(0, 1000, 0.3));
    }
}
