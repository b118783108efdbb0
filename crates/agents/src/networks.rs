//! The actor and the critics (thesis 5.1, "Networks"): the same encoder shape, their own
//! weights, and different heads.

use burn::prelude::*;
use burn::tensor::activation::softplus;

use crate::encoder::{EncoderConfig, Network};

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
    net: Network,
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
        Self {
            net: Network::new(config, len, dim, 0, 2 * action_dim, device),
            action_dim,
        }
    }

    /// The Gaussian's mean and log standard deviation before squashing.
    ///
    /// # Shapes
    /// `[batch, L, H] -> ([batch, A], [batch, A])`
    pub fn forward(&self, window: Tensor<3>) -> (Tensor<2>, Tensor<2>) {
        let out = self.net.forward(window, None);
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

/// Twin Q networks (clipped double Q, Fujimoto et al. 2018), for the reward or for the cost.
#[derive(Module, Debug)]
pub struct TwinQ {
    q1: Network,
    q2: Network,
}

impl TwinQ {
    /// Two independently initialised Q networks; the action joins after the sequence layer.
    pub fn new(
        config: &EncoderConfig,
        len: usize,
        dim: usize,
        action_dim: usize,
        device: &Device,
    ) -> Self {
        let q = || Network::new(config, len, dim, action_dim, 1, device);
        Self { q1: q(), q2: q() }
    }

    /// Both estimates.
    ///
    /// # Shapes
    /// `[batch, L, H]`, `[batch, A]` -> (`[batch, 1]`, `[batch, 1]`)
    pub fn forward(&self, window: Tensor<3>, action: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        self.heads(self.features(window), action)
    }

    /// Each network's sequence features of `window`. Under a frozen copy of the same weights
    /// they serve [`TwinQ::heads`] again, detached: the actor's loss differentiates the
    /// critics only with respect to the action, which joins after the sequence layer, so it
    /// need not run the recurrent or attention layers a second time.
    ///
    /// # Shapes
    /// `[batch, L, H]` -> `[[batch, features]; 2]`
    pub fn features(&self, window: Tensor<3>) -> [Tensor<2>; 2] {
        [self.q1.features(window.clone()), self.q2.features(window)]
    }

    /// Both estimates from [`TwinQ::features`].
    ///
    /// # Shapes
    /// `[[batch, features]; 2]`, `[batch, A]` -> (`[batch, 1]`, `[batch, 1]`)
    pub fn heads(&self, [f1, f2]: [Tensor<2>; 2], action: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        (
            self.q1.head(f1, Some(action.clone())),
            self.q2.head(f2, Some(action)),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoder::{EncoderKind, PositionEmbedding};

    fn tensor(values: &[f32], rows: usize) -> Tensor<2> {
        let cols = values.len() / rows;
        Tensor::from_data(
            TensorData::new(values.to_vec(), [rows, cols]),
            &Device::flex(),
        )
    }

    fn values(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_into_vec::<f32>().expect("f32")
    }

    #[test]
    fn the_squashed_log_probability_matches_the_change_of_variables_formula() {
        // p(y) = N(atanh y; mean, std) / (1 - y^2) for y = tanh(u), computed here in f64.
        let (means, log_stds, noise) = (
            [0.3f32, -1.2, 2.0, 0.0],
            [-0.5f32, 0.4, -1.0, 0.0],
            [0.7f32, -1.5, 0.2, 3.0],
        );
        let sample = squashed_gaussian(tensor(&means, 4), tensor(&log_stds, 4), tensor(&noise, 4));
        let (actions, log_probs) = (values(sample.action), values(sample.log_prob));
        for i in 0..4 {
            let (m, s) = (f64::from(means[i]), f64::from(log_stds[i]).exp());
            let u = m + s * f64::from(noise[i]);
            let y = u.tanh();
            let normal =
                -0.5 * ((u - m) / s).powi(2) - s.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
            let reference = normal - (1.0 - y * y).ln();
            assert!((f64::from(actions[i]) - y).abs() < 1e-6);
            assert!(
                (f64::from(log_probs[i]) - reference).abs() < 1e-3,
                "{i}: {} vs {reference}",
                log_probs[i]
            );
        }
    }

    #[test]
    fn the_squashed_density_integrates_to_one() {
        // Riemann sum of exp(log p(y)) over y in (-1, 1) for mean 0.5, std 0.8.
        let n = 20_000;
        let (mean, log_std) = (0.5f32, 0.8f32.ln());
        let ys: Vec<f64> = (0..n)
            .map(|i| -1.0 + (i as f64 + 0.5) * 2.0 / n as f64)
            .collect();
        let noise: Vec<f32> = ys
            .iter()
            .map(|y| ((y.atanh() - f64::from(mean)) / 0.8) as f32)
            .collect();
        let sample = squashed_gaussian(
            tensor(&vec![mean; n], n),
            tensor(&vec![log_std; n], n),
            tensor(&noise, n),
        );
        let mass: f64 = values(sample.log_prob)
            .iter()
            .map(|lp| f64::from(*lp).exp() * 2.0 / n as f64)
            .sum();
        assert!((mass - 1.0).abs() < 1e-2, "{mass}");
    }

    #[test]
    fn every_encoder_gives_the_heads_the_right_shapes() {
        let device = Device::flex();
        // Seeded only so that its draws leave other tests' alone.
        let _draws = crate::seeded(&device, 1);
        let kinds = [
            EncoderKind::Mlp,
            EncoderKind::Lstm,
            EncoderKind::Gru,
            EncoderKind::Attention,
        ];
        for kind in kinds {
            for (len, heads, position, residual, blocks) in [
                (1, 1, PositionEmbedding::Fixed, false, 0),
                (4, 2, PositionEmbedding::Learned, true, 0),
                (7, 3, PositionEmbedding::None, false, 0),
                (16, 4, PositionEmbedding::Fixed, true, 0),
                (5, 2, PositionEmbedding::Fixed, false, 1),
                (6, 1, PositionEmbedding::Learned, true, 3),
            ] {
                let blocks = if kind == EncoderKind::Attention {
                    blocks
                } else {
                    0
                };
                let config = EncoderConfig {
                    kind,
                    hidden: 8,
                    layers: 2,
                    heads,
                    position,
                    residual,
                    blocks,
                    block_width: 6,
                };
                let (dim, action_dim, batch) = (3, 2, 5);
                let window = Tensor::<3>::ones([batch, len, dim], &device);
                let actor = Actor::new(&config, len, dim, action_dim, &device);
                let (mean, log_std) = actor.forward(window.clone());
                assert_eq!(mean.dims(), [batch, action_dim], "{config:?} L={len}");
                assert_eq!(log_std.dims(), [batch, action_dim]);
                let critic = TwinQ::new(&config, len, dim, action_dim, &device);
                let (q1, q2) = critic.forward(window, Tensor::zeros([batch, action_dim], &device));
                assert_eq!(
                    (q1.dims(), q2.dims()),
                    ([batch, 1], [batch, 1]),
                    "{config:?} L={len}"
                );
            }
        }
    }

    #[test]
    fn attention_sees_the_order_of_frames_only_with_a_position_embedding() {
        let device = Device::flex();
        let _draws = crate::seeded(&device, 3);
        let frames: Vec<f32> = (0..12).map(|i| (i as f32 * 0.37).sin()).collect();
        let mut reversed = Vec::new();
        for f in frames.chunks(3).rev() {
            reversed.extend_from_slice(f);
        }
        let window =
            |v: &[f32]| Tensor::<3>::from_data(TensorData::new(v.to_vec(), [1, 4, 3]), &device);
        for (position, order_matters) in [
            (PositionEmbedding::None, false),
            (PositionEmbedding::Fixed, true),
        ] {
            let config = EncoderConfig {
                kind: EncoderKind::Attention,
                hidden: 8,
                layers: 1,
                heads: 2,
                position,
                ..Default::default()
            };
            let actor = Actor::new(&config, 4, 3, 1, &device);
            // Without positions the attended sequence is a permutation, but flattening it for
            // the dense layers keeps the frame order, so compare the pooled attention instead.
            let crate::encoder::Sequence::Attention(attention) = &actor.net.sequence else {
                unreachable!()
            };
            let pooled = |v: &[f32]| -> Vec<f32> {
                let out = attention.forward(window(v)).reshape([4, 3]).sum_dim(0);
                out.into_data().try_into_vec::<f32>().expect("f32")
            };
            let (a, b) = (pooled(&frames), pooled(&reversed));
            let same = a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5);
            assert_eq!(!same, order_matters, "{position:?}: {a:?} vs {b:?}");
        }
    }
}
