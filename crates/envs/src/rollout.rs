//! Running a controller for whole episodes, and summarising the results.

use crate::controller::Controller;
use crate::env::Env;
use crate::error::EnvError;
use crate::window::Window;

/// The totals of one episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Episode {
    /// Sum of rewards.
    pub ret: f64,
    /// Sum of costs.
    pub cost: f64,
    /// Number of steps.
    pub length: usize,
}

/// Runs one episode of `controller` in `env` with a window of `seq_length` frames.
pub fn run_episode(
    env: &mut dyn Env,
    controller: &mut dyn Controller,
    seq_length: usize,
    seed: Option<u64>,
) -> Result<Episode, EnvError> {
    let mut window = Window::new(seq_length, env.observation_space().dim());
    let mut action = vec![0.0; env.action_space().dim()];
    window.reset(env.reset(seed)?);
    controller.reset();
    let mut episode = Episode {
        ret: 0.0,
        cost: 0.0,
        length: 0,
    };
    loop {
        controller.act(&window, &mut action);
        let step = env.step(&action)?;
        episode.ret += step.reward;
        episode.cost += step.cost;
        episode.length += 1;
        if step.done() {
            return Ok(episode);
        }
        window.push(step.obs);
    }
}

/// Runs `episodes` episodes; the first is reset with `seed`, the rest continue its stream.
pub fn run_episodes(
    env: &mut dyn Env,
    controller: &mut dyn Controller,
    seq_length: usize,
    episodes: usize,
    seed: u64,
) -> Result<Vec<Episode>, EnvError> {
    (0..episodes)
        .map(|i| run_episode(env, controller, seq_length, (i == 0).then_some(seed)))
        .collect()
}

/// Mean, sample standard deviation (n - 1), minimum and maximum of some values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    /// Arithmetic mean.
    pub mean: f64,
    /// Sample standard deviation; 0 for fewer than two values.
    pub std: f64,
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
    /// Number of values.
    pub count: usize,
}

impl Summary {
    /// Summarises `values`; `None` when there are none.
    pub fn of(values: impl IntoIterator<Item = f64>) -> Option<Self> {
        let values: Vec<f64> = values.into_iter().collect();
        let count = values.len();
        if count == 0 {
            return None;
        }
        let mean = values.iter().sum::<f64>() / count as f64;
        let var = if count > 1 {
            values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (count - 1) as f64
        } else {
            0.0
        };
        Some(Self {
            mean,
            std: var.sqrt(),
            min: values.iter().copied().fold(f64::INFINITY, f64::min),
            max: values.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            count,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_uses_the_sample_standard_deviation() {
        let s = Summary::of([1.0, 2.0, 3.0, 4.0]).expect("values");
        assert_eq!(s.mean, 2.5);
        assert!((s.std - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!((s.min, s.max, s.count), (1.0, 4.0, 4));
        assert_eq!(Summary::of([5.0]).expect("one").std, 0.0);
        assert!(Summary::of([]).is_none());
    }
}
