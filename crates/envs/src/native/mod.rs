//! The native environments: their models, parameters and heuristic controllers.

use crate::registry::{EnvSpec, Kind};

pub mod movend;
pub mod pendulum;

/// Every native kind.
pub(crate) fn kinds() -> Vec<Kind> {
    vec![pendulum::kind(), movend::kind()]
}

/// Every pre-registered id.
pub(crate) fn specs() -> Vec<EnvSpec> {
    [pendulum::specs(), movend::specs()].concat()
}
