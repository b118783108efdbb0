//! The native environments: their models, parameters and heuristic controllers.

use crate::kind::Kind;
use crate::spec::EnvSpec;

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

/// The pre-registered native spec of `id`. The kinds' tests look ids up here rather than in the
/// registry, which is built on top of this module.
#[cfg(test)]
pub(crate) fn spec(id: &str) -> Option<EnvSpec> {
    specs().into_iter().find(|spec| spec.id == id)
}

/// Builds `spec` with the native kind it names.
///
/// # Panics
/// If no native kind has that name.
#[cfg(test)]
pub(crate) fn build(spec: &EnvSpec) -> Result<Box<dyn crate::env::Env>, crate::error::EnvError> {
    let kind = kinds().into_iter().find(|kind| kind.name() == spec.kind);
    kind.expect("a native kind").build(spec)
}

/// Builds the pre-registered native id `id`.
#[cfg(test)]
pub(crate) fn make(id: &str) -> Result<Box<dyn crate::env::Env>, crate::error::EnvError> {
    let spec = spec(id).ok_or_else(|| crate::error::EnvError::UnknownId {
        id: id.to_owned(),
        suggestions: Vec::new(),
    })?;
    build(&spec)
}
