//! The actor and the critics (thesis 5.1, "Networks"): the same encoder shape, their own
//! weights, and different heads.

use burn::prelude::*;
use burn::tensor::activation::softplus;

use crate::encoder::{Dense, EncoderConfig, Sequence};

/// `log std` is clamped to this range, as in Haarnoja et al.'s reference SAC, so that the
/// policy neither collapses to a point nor explodes early in training.
const LOG_STD_MIN: f64 = -20.0;
const LOG_STD_MAX: f64 = 2.0;

/// The tanh-squashed Gaussian policy.
///
/// # Shapes
/// window `[batch, L, H]` -> mean and log std `[batch, A]` each
#[derive(Module, Debug)]
pub struct Actor {
    sequence: Sequence,
    head: Dense,
    action_dim: usize,
}

/// Actions with their log-probabilities.
#[derive(Debug, Clone)]
pub struct PolicySample {
    /// Squashed actions in `(-1, 1)`, `[batch, A]`.
    pub action: Tensor<2>,
    /// `log pi(action | window)`, `[batch, 1]`.
    pub log_prob: Tensor<2>,
}

impl Actor {
    /// An actor for windows of `len` frames of `dim` features and `action_dim` actions.
    pub fn new(
        config: &EncoderConfig,
        len: usize,
        dim: usize,
        action_dim: usize,
        device: &Device,
    ) -> Self {
        let features = Sequence::features(config, len, dim);
        Self {
            sequence: Sequence::new(config, len, dim, device),
            head: Dense::new(
                features,
                config.hidden,
                config.layers,
                2 * action_dim,
                device,
            ),
            action_dim,
        }
    }

    /// The Gaussian's mean and log standard deviation before squashing.
    ///
    /// # Shapes
    /// `[batch, L, H] -> ([batch, A], [batch, A])`
    pub fn forward(&self, window: Tensor<3>) -> (Tensor<2>, Tensor<2>) {
        let out = self.head.forward(self.sequence.forward(window));
        let mean = out.clone().narrow(1, 0, self.action_dim);
        let log_std = out
            .narrow(1, self.action_dim, self.action_dim)
            .clamp(LOG_STD_MIN, LOG_STD_MAX);
        (mean, log_std)
    }

    /// The deterministic action, `tanh(mean)`, for evaluation.
    ///
    /// # Shapes
    /// `[batch, L, H] -> [batch, A]`
    pub fn deterministic(&self, window: Tensor<3>) -> Tensor<2> {
        self.forward(window).0.tanh()
    }

    /// Reparameterised actions `tanh(mean + std * noise)` and their log-probabilities, given
    /// standard normal `noise` `[batch, A]` drawn by the caller (so that runs are reproducible
    /// and resumable from the caller's generator).
    pub fn sample(&self, window: Tensor<3>, noise: Tensor<2>) -> PolicySample {
        let (mean, log_std) = self.forward(window);
        squashed_gaussian(mean, log_std, noise)
    }
}

/// `tanh(mean + exp(log_std) noise)` and its log-density: the Gaussian's, minus the log-Jacobian
/// of tanh, `log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))`, which stays finite where
/// `1 - tanh(u)^2` underflows (the form used by Spinning Up and CleanRL).
pub fn squashed_gaussian(mean: Tensor<2>, log_std: Tensor<2>, noise: Tensor<2>) -> PolicySample {
    let u = mean + log_std.clone().exp() * noise.clone();
    let gaussian = noise.powi_scalar(2) * -0.5 - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln();
    let log_jacobian =
        (-u.clone() - softplus(u.clone() * -2.0, 1.0) + std::f64::consts::LN_2) * 2.0;
    PolicySample {
        action: u.tanh(),
        log_prob: (gaussian - log_jacobian).sum_dim(1),
    }
}

/// One Q network: the action joins after the sequence layer.
///
/// # Shapes
/// window `[batch, L, H]`, action `[batch, A]` -> `[batch, 1]`
#[derive(Module, Debug)]
pub struct QNetwork {
    sequence: Sequence,
    head: Dense,
}

impl QNetwork {
    fn new(
        config: &EncoderConfig,
        len: usize,
        dim: usize,
        action_dim: usize,
        device: &Device,
    ) -> Self {
        let features = Sequence::features(config, len, dim);
        Self {
            sequence: Sequence::new(config, len, dim, device),
            head: Dense::new(
                features + action_dim,
                config.hidden,
                config.layers,
                1,
                device,
            ),
        }
    }

    /// # Shapes
    /// `[batch, L, H]`, `[batch, A]` -> `[batch, 1]`
    pub fn forward(&self, window: Tensor<3>, action: Tensor<2>) -> Tensor<2> {
        let features = self.sequence.forward(window);
        self.head.forward(Tensor::cat(vec![features, action], 1))
    }
}

/// Twin Q networks (clipped double Q, Fujimoto et al. 2018), for the reward or for the cost.
#[derive(Module, Debug)]
pub struct TwinQ {
    q1: QNetwork,
    q2: QNetwork,
}

impl TwinQ {
    /// Two independently initialised Q networks.
    pub fn new(
        config: &EncoderConfig,
        len: usize,
        dim: usize,
        action_dim: usize,
        device: &Device,
    ) -> Self {
        Self {
            q1: QNetwork::new(config, len, dim, action_dim, device),
            q2: QNetwork::new(config, len, dim, action_dim, device),
        }
    }

    /// Both estimates.
    ///
    /// # Shapes
    /// `[batch, L, H]`, `[batch, A]` -> (`[batch, 1]`, `[batch, 1]`)
    pub fn forward(&self, window: Tensor<3>, action: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        (
            self.q1.forward(window.clone(), action.clone()),
            self.q2.forward(window, action),
        )
    }
}
