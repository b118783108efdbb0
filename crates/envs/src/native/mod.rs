//! The native environments: their models, parameters and heuristic controllers.

use crate::registry::{EnvSpec, Kind};

pub mod canon;
pub mod pendulum;

/// Every native kind.
pub(crate) fn kinds() -> Vec<Kind> {
    vec![canon::kind(), pendulum::kind()]
}

/// Every pre-registered id.
pub(crate) fn specs() -> Vec<EnvSpec> {
    [canon::specs(), pendulum::specs()].concat()
}
