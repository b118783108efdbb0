//! The losses of one gradient step (thesis 5.2 and algorithm 1), each a pure function of
//! tensors. The dual variables' losses, equations 5.7 and 5.8, are closed-form scalars and live
//! with the duals ([`crate::duals::Alpha::update`], [`crate::duals::Sigma::update`]).
//!
//! Every function keeps the order of its operations: a change there changes results in the last
//! bits, and runs are reproducible to the bit.

use burn::prelude::*;

/// The Q networks' target, the soft Bellman backup (Haarnoja et al. 2018b, algorithm 1's
/// `J_Q`): `y = r + gamma (1 - done) (min(Q1', Q2')(s', a') - alpha log pi(a'|s'))` with
/// `a' ~ pi(s')` and the target networks' estimates `t1`, `t2`. A truncated step keeps
/// `not_done = 1`: its `s'` is a real state to bootstrap from.
///
/// # Shapes
/// every tensor `[batch, 1]`
pub(crate) fn soft_q_target(
    rewards: Tensor<2>,
    not_done: Tensor<2>,
    (t1, t2): (Tensor<2>, Tensor<2>),
    next_log_prob: Tensor<2>,
    alpha: f64,
    gamma: f64,
) -> Tensor<2> {
    let soft_next = t1.min_pair(t2) - next_log_prob * alpha;
    rewards + not_done * soft_next * gamma
}

/// The cost critics' target (algorithm 1's `J_S`): `y_c = c + gamma (1 - done) max(Qc1',
/// Qc2')(s', a')`, pessimistic about cost as the thesis's negated "safety bonus" with clipped
/// double Q is, and without an entropy term: the cost critics learn the discounted cost alone.
///
/// # Shapes
/// every tensor `[batch, 1]`
pub(crate) fn cost_q_target(
    costs: Tensor<2>,
    not_done: Tensor<2>,
    (t1, t2): (Tensor<2>, Tensor<2>),
    gamma: f64,
) -> Tensor<2> {
    costs + not_done * t1.max_pair(t2) * gamma
}

/// A twin critic's loss, reward or cost alike: the mean squared error of each network's
/// estimates `q1`, `q2` against the targets `y`, summed over the two.
///
/// # Shapes
/// `[batch, 1]` each -> `[1]`
pub(crate) fn twin_td_loss(q1: Tensor<2>, q2: Tensor<2>, y: Tensor<2>) -> Tensor<1> {
    (q1 - y.clone()).powi_scalar(2).mean() + (q2 - y).powi_scalar(2).mean()
}

/// The actor's loss, the Lagrangian of equation 5.9: `alpha log pi(a|s) - min(Q1, Q2)(s, a)`,
/// plus `sigma max(Qc1, Qc2)(s, a)` under a cost limit, averaged over the batch, for
/// `a ~ pi(s)`. `cost` holds the pessimistic cost estimate and sigma.
///
/// # Shapes
/// `[batch, 1]` each -> `[1]`
pub(crate) fn actor_loss(
    log_prob: Tensor<2>,
    q: Tensor<2>,
    alpha: f64,
    cost: Option<(Tensor<2>, f64)>,
) -> Tensor<1> {
    let loss = log_prob * alpha - q;
    match cost {
        Some((cost_q, sigma)) => (loss + cost_q * sigma).mean(),
        None => loss.mean(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn column(values: &[f32]) -> Tensor<2> {
        Tensor::from_data(
            TensorData::new(values.to_vec(), [values.len(), 1]),
            &Device::flex(),
        )
    }

    fn values(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_into_vec::<f32>().expect("f32")
    }

    #[test]
    fn the_soft_target_bootstraps_from_the_smaller_estimate_less_the_entropy_term() {
        let y = soft_q_target(
            column(&[1.0, 1.0]),
            column(&[1.0, 0.0]),
            (column(&[3.0, 3.0]), column(&[2.0, 5.0])),
            column(&[-1.0, -1.0]),
            0.5,
            0.5,
        );
        // 1 + 0.5 (min(3, 2) + 0.5), then a terminal step: the reward alone.
        assert_eq!(values(y), [2.25, 1.0]);
    }

    #[test]
    fn the_cost_target_bootstraps_from_the_larger_estimate() {
        let y = cost_q_target(
            column(&[1.0]),
            column(&[1.0]),
            (column(&[3.0]), column(&[2.0])),
            0.5,
        );
        assert_eq!(values(y), [2.5]);
    }

    #[test]
    fn the_actor_loss_adds_sigma_times_the_cost_estimate_only_under_a_limit() {
        let loss =
            |cost| actor_loss(column(&[-2.0]), column(&[1.0]), 0.5, cost).into_scalar::<f32>();
        assert_eq!(loss(None), -2.0);
        assert_eq!(loss(Some((column(&[4.0]), 0.25))), -1.0);
    }

    #[test]
    fn the_twin_loss_sums_both_networks_mean_squared_errors() {
        let loss = twin_td_loss(
            column(&[1.0, 3.0]),
            column(&[2.0, 2.0]),
            column(&[2.0, 2.0]),
        );
        assert_eq!(loss.into_scalar::<f32>(), 1.0);
    }
}
