//! The native environments: their models, parameters and heuristic controllers.

use crate::registry::{EnvSpec, Kind};

pub mod canon;
pub mod flowers;
pub mod movend;
pub mod pendulum;
pub mod sail;

/// Every native kind.
pub(crate) fn kinds() -> Vec<Kind> {
    vec![
        canon::kind(),
        flowers::kind(),
        movend::kind(),
        pendulum::kind(),
        sail::kind(),
    ]
}

/// Every pre-registered id.
pub(crate) fn specs() -> Vec<EnvSpec> {
    [
        canon::specs(),
        flowers::specs(),
        movend::specs(),
        pendulum::specs(),
        sail::specs(),
    ]
    .concat()
}
