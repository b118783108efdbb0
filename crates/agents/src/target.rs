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
