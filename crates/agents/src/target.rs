//! Polyak-averaged target networks: `target <- tau * online + (1 - tau) * target`.
//!
//! Burn has no built-in for it. A target network is the online network's `valid()` snapshot,
//! which keeps the parameter ids, so each target parameter finds its online twin by id.

use std::collections::HashMap;

use burn::module::{ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::prelude::*;

/// Collects every float parameter, flattened and without autodiff, by id.
struct Collect(HashMap<ParamId, Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val().inner();
        let n = value.shape().num_elements();
        self.0.insert(param.id, value.reshape([n]));
    }
}

/// Moves each parameter a fraction `tau` of the way to its online twin.
struct Blend {
    online: HashMap<ParamId, Tensor<1>>,
    tau: f64,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(online) = self.online.remove(&param.id) else {
            return param;
        };
        let tau = self.tau;
        param.map(|target| {
            let shape = target.shape();
            target * (1.0 - tau) + online.reshape(shape) * tau
        })
    }
}

/// `target` moved `tau` of the way towards `online` (parameters matched by id).
pub fn polyak<M: Module>(target: M, online: &M, tau: f64) -> M {
    let mut collect = Collect(HashMap::new());
    online.visit(&mut collect);
    target.map(&mut Blend {
        online: collect.0,
        tau,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};

    fn weights(layer: &Linear) -> Vec<f32> {
        layer
            .weight
            .val()
            .inner()
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32")
    }

    #[test]
    fn polyak_moves_each_target_parameter_tau_of_the_way_to_its_online_twin() {
        let device = Device::flex().autodiff();
        // Seeded only so that its draws leave other tests' alone.
        let _draws = crate::seeded(&device, 1);
        let online = LinearConfig::new(3, 2).init(&device);
        let target = online.valid();
        // Make the online layer differ from the target by a known amount.
        let online = Linear {
            weight: online.weight.map(|w| w + 1.0),
            ..online
        };
        let before = weights(&target);
        let moved = polyak(target, &online, 0.25);
        for (b, m) in before.iter().zip(weights(&moved)) {
            assert!((m - (b + 0.25)).abs() < 1e-6, "{b} -> {m}");
        }
        let fully = polyak(moved, &online, 1.0);
        assert_eq!(weights(&fully), weights(&online));
    }
}
