//! Adam in one pass over each parameter.
//!
//! Burn's Adam updates a parameter with a dozen tensor operations, each a pass over memory into
//! a fresh buffer; on the flex backend this one updates both moments and the parameter in one
//! loop over their values, with Burn's arithmetic in Burn's order. Its state is Burn's
//! `AdamState`, so checkpoints read the same. Other backends (wgpu) take the same arithmetic
//! as tensor operations.

use burn::optim::{AdamState, AdaptiveMomentumState, LearningRate, ModuleOptimizer, Optimizer};
use burn::prelude::*;

/// Adam (Kingma and Ba 2015) with Burn's and PyTorch's betas, 0.9 and 0.999.
#[derive(Debug, Clone)]
pub struct Adam {
    epsilon: f32,
}

const BETA_1: f32 = 0.9;
const BETA_2: f32 = 0.999;

impl Adam {
    /// A module optimizer stepping with Adam and this `epsilon`.
    pub fn optimizer(epsilon: f32) -> ModuleOptimizer {
        ModuleOptimizer::from(Self { epsilon })
    }
}

/// The scalars of step `time` (from 1): the moments' bias corrections folded into the first
/// moment's factor and into epsilon, as Burn does.
#[derive(Debug, Clone, Copy)]
struct Coefficients {
    lr: f32,
    first: f32,
    epsilon: f32,
}

impl Coefficients {
    fn new(lr: LearningRate, epsilon: f32, time: usize) -> Self {
        let time = i32::try_from(time).unwrap_or(i32::MAX);
        let correction_2 = (1.0 - BETA_2.powi(time)).sqrt();
        Self {
            lr: lr as f32,
            first: correction_2 / (1.0 - BETA_1.powi(time)),
            epsilon: epsilon * correction_2,
        }
    }
}

impl Optimizer for Adam {
    type State<const D: usize> = AdamState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<AdamState<D>>,
    ) -> (Tensor<D>, Option<AdamState<D>>) {
        // Zero moments before the first step give Burn's first moments exactly:
        // 0 * beta + g * (1 - beta) = g * (1 - beta).
        let (time, m, v) = match state {
            Some(s) => (
                s.momentum.time + 1,
                s.momentum.moment_1,
                s.momentum.moment_2,
            ),
            None => (1, tensor.zeros_like(), tensor.zeros_like()),
        };
        let c = Coefficients::new(lr, self.epsilon, time);
        let step = if super::runs_fused(&tensor) {
            step_in_one_pass
        } else {
            step_in_tensor_ops
        };
        let (tensor, m, v) = step(
            Parameter {
                value: tensor,
                grad,
                m,
                v,
            },
            c,
        );
        let momentum = AdaptiveMomentumState::new(time, m, v);
        (tensor, Some(AdamState::new(momentum)))
    }

    fn to_device<const D: usize>(mut state: AdamState<D>, device: &Device) -> AdamState<D> {
        state.momentum = state.momentum.to_device(device);
        state
    }
}

/// A parameter, its gradient and its moments: what one step reads.
struct Parameter<const D: usize> {
    value: Tensor<D>,
    grad: Tensor<D>,
    m: Tensor<D>,
    v: Tensor<D>,
}

/// The parameter and its moments after the step.
type Step<const D: usize> = (Tensor<D>, Tensor<D>, Tensor<D>);

/// Burn's Adam step as tensor operations.
fn step_in_tensor_ops<const D: usize>(p: Parameter<D>, c: Coefficients) -> Step<D> {
    let Parameter { value, grad, m, v } = p;
    let m = m
        .mul_scalar(BETA_1)
        .add(grad.clone().mul_scalar(1.0 - BETA_1));
    let v = v
        .mul_scalar(BETA_2)
        .add(grad.square().mul_scalar(1.0 - BETA_2));
    let update = m
        .clone()
        .mul_scalar(c.first)
        .div(v.clone().sqrt().add_scalar(c.epsilon));
    (value - update.mul_scalar(c.lr), m, v)
}

/// The same step in one loop over the values (moved out of the tensors when no one else holds
/// them, else copied).
fn step_in_one_pass<const D: usize>(p: Parameter<D>, c: Coefficients) -> Step<D> {
    let Parameter { value, grad, m, v } = p;
    let device = value.device();
    let grad = grad.into_data();
    let [mut p_data, mut m_data, mut v_data] = [value, m, v].map(Tensor::into_data);
    let g = grad.as_slice::<f32>().expect("gradients are f32");
    {
        let p = p_data.as_mut_slice::<f32>().expect("parameters are f32");
        let m = m_data.as_mut_slice::<f32>().expect("moments are f32");
        let v = v_data.as_mut_slice::<f32>().expect("moments are f32");
        for (((p, m), v), g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
            *m = *m * BETA_1 + *g * (1.0 - BETA_1);
            *v = *v * BETA_2 + *g * *g * (1.0 - BETA_2);
            *p -= *m * c.first / (v.sqrt() + c.epsilon) * c.lr;
        }
    }
    let tensor = |data| Tensor::from_data(data, &device);
    (tensor(p_data), tensor(m_data), tensor(v_data))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::optim::{AdamConfig, GradientsParams};
    use burn::tensor::Distribution;

    fn values(linear: &Linear) -> Vec<f32> {
        let mut all = linear
            .weight
            .val()
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32");
        let bias = linear.bias.as_ref().expect("a bias").val();
        all.extend(bias.into_data().try_into_vec::<f32>().expect("f32"));
        all
    }

    #[test]
    fn adam_in_one_pass_steps_as_burns_adam_does() {
        let device = Device::flex().autodiff();
        let _draws = crate::seeded(&device, 7);
        let start = LinearConfig::new(5, 3).init(&device);
        let before = values(&start);
        let mut ours = (start.clone(), Adam::optimizer(1e-8));
        let mut burns = (start, AdamConfig::new().with_epsilon(1e-8).init());
        for _ in 0..4 {
            let x = Tensor::<2>::random([6, 5], Distribution::Normal(0.0, 1.0), &device);
            for (linear, optim) in [&mut ours, &mut burns] {
                let loss = linear.forward(x.clone()).powi_scalar(2).mean();
                let grads = GradientsParams::from_grads(loss.backward(), &*linear);
                *linear = optim.step(1e-2, linear.clone(), grads);
            }
        }
        let (ours, burns) = (values(&ours.0), values(&burns.0));
        assert!(
            ours.iter().zip(&before).all(|(a, b)| a != b),
            "every value moved"
        );
        for (i, (a, b)) in ours.iter().zip(&burns).enumerate() {
            assert!((a - b).abs() <= 1e-7 * b.abs().max(1.0), "{i}: {a} vs {b}");
        }
    }

    #[test]
    fn one_pass_and_tensor_operations_give_the_same_step() {
        let device = Device::flex();
        let _draws = crate::seeded(&device, 9);
        let normal = Distribution::Normal(0.0, 1.0);
        let draw = || Tensor::<2>::random([4, 7], normal, &device);
        let (param, grad, m) = (draw(), draw(), draw());
        let v = draw().abs();
        let c = Coefficients::new(3e-3, 1e-8, 5);
        let parameter = || Parameter {
            value: param.clone(),
            grad: grad.clone(),
            m: m.clone(),
            v: v.clone(),
        };
        let one = step_in_one_pass(parameter(), c);
        let ops = step_in_tensor_ops(parameter(), c);
        for (a, b) in [(one.0, ops.0), (one.1, ops.1), (one.2, ops.2)] {
            let (a, b) = (a.into_data(), b.into_data());
            a.assert_approx_eq::<f32>(&b, burn::tensor::Tolerance::absolute(1e-7));
        }
    }
}
