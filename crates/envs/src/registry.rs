//! The registry: environment ids with their specs, the kinds (entry points) that build them,
//! the ids of the thesis pre-registered, and registration of custom ids.
//!
//! ```
//! use polab_envs::{EnvSpec, Registry};
//!
//! let mut registry = Registry::standard();
//! // The thesis's `register(id=..., kwargs=dict(seq_length=L))`, for a Canon whose balls take
//! // up to 30 steps:
//! registry.register(EnvSpec::new("POCanon30-v0", "canon", 30).max_episode_steps(1000))?;
//! let mut env = registry.make("POCanon30-v0")?;
//! let first = env.reset(Some(7))?;
//! assert_eq!(first.len(), env.observation_space().dim());
//! # Ok::<(), polab_envs::EnvError>(())
//! ```

use std::collections::BTreeMap;

use indexmap::IndexMap;

use crate::bridge;
use crate::env::Env;
use crate::error::EnvError;
use crate::kind::Kind;
use crate::native;
use crate::spec::EnvSpec;

/// Ids and kinds. [`Registry::standard`] holds the native kinds and the thesis's ids.
#[derive(Debug, Default)]
pub struct Registry {
    kinds: BTreeMap<&'static str, Kind>,
    /// In registration order, so listings follow the thesis's families and lengths.
    specs: IndexMap<String, EnvSpec>,
}

impl Registry {
    /// A registry with no kinds and no ids.
    pub fn empty() -> Self {
        Self::default()
    }

    /// The native kinds, the Gymnasium bridge's, and every pre-registered id.
    pub fn standard() -> Self {
        let mut registry = Self::empty();
        for kind in native::kinds() {
            registry.register_kind(kind);
        }
        registry.register_kind(bridge::kind());
        for spec in [native::specs(), bridge::specs()].concat() {
            if let Err(e) = registry.register(spec) {
                unreachable!("a pre-registered id is invalid: {e}");
            }
        }
        registry
    }

    /// Adds a kind, replacing one of the same name.
    pub fn register_kind(&mut self, kind: Kind) {
        self.kinds.insert(kind.name(), kind);
    }

    /// Registers an id. Errors if the id is taken or has the `gym:` prefix (those resolve by
    /// themselves), its kind is unknown or its parameters invalid (native environments are
    /// built once to check them; bridged ones only have their parameters checked, as building
    /// one starts Python).
    pub fn register(&mut self, spec: EnvSpec) -> Result<(), EnvError> {
        if spec.id.is_empty() || spec.id.chars().any(|c| c.is_whitespace() || c.is_control()) {
            return Err(EnvError::InvalidId {
                id: spec.id.clone(),
                reason: "an id must be non-empty and contain no whitespace".into(),
            });
        }
        if spec.id.starts_with(bridge::PREFIX) {
            return Err(EnvError::InvalidId {
                id: spec.id.clone(),
                reason: format!(
                    "ids starting with `{}` name Gymnasium environments and need no registration",
                    bridge::PREFIX
                ),
            });
        }
        if self.specs.contains_key(&spec.id) {
            return Err(EnvError::DuplicateId(spec.id));
        }
        self.kind(&spec)?.check(&spec)?;
        self.specs.insert(spec.id.clone(), spec);
        Ok(())
    }

    /// The spec registered under `id`; for a `gym:` id, such as `gym:HalfCheetah-v5`, the spec
    /// of that Gymnasium environment (kind `gym`, `seq_length` 1, Gymnasium's time limit).
    pub fn spec(&self, id: &str) -> Result<EnvSpec, EnvError> {
        if let Some(resolved) = bridge::resolve(id) {
            return resolved;
        }
        self.specs
            .get(id)
            .cloned()
            .ok_or_else(|| EnvError::UnknownId {
                id: id.to_owned(),
                suggestions: self.similar_ids(id),
            })
    }

    /// Builds the environment registered under `id` (or the Gymnasium one a `gym:` id names).
    pub fn make(&self, id: &str) -> Result<Box<dyn Env>, EnvError> {
        self.build(&self.spec(id)?)
    }

    /// Builds an environment from a spec, registered or not.
    pub fn build(&self, spec: &EnvSpec) -> Result<Box<dyn Env>, EnvError> {
        self.kind(spec)?.build(spec)
    }

    fn kind(&self, spec: &EnvSpec) -> Result<&Kind, EnvError> {
        self.kinds
            .get(spec.kind.as_str())
            .ok_or_else(|| EnvError::UnknownKind {
                kind: spec.kind.clone(),
                known: self.kinds.keys().map(|k| k.to_string()).collect(),
            })
    }

    /// Every registered spec, in registration order.
    pub fn specs(&self) -> impl Iterator<Item = &EnvSpec> {
        self.specs.values()
    }

    /// Every kind, by name.
    pub fn kinds(&self) -> impl Iterator<Item = &Kind> {
        self.kinds.values()
    }

    fn similar_ids(&self, id: &str) -> Vec<String> {
        let wanted = id.to_lowercase();
        let mut scored: Vec<(f64, &String)> = self
            .specs
            .keys()
            .map(|k| (strsim::jaro_winkler(&wanted, &k.to_lowercase()), k))
            .filter(|(score, _)| *score > 0.85)
            .collect();
        scored.sort_by(|a, b| b.0.total_cmp(&a.0));
        scored.into_iter().take(3).map(|(_, k)| k.clone()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::Params;

    #[test]
    fn a_custom_id_with_custom_parameters_builds_the_environment_it_names() {
        let mut registry = Registry::standard();
        let spec = EnvSpec::new("HeavyPendulum-v0", "pendulum", 8)
            .max_episode_steps(50)
            .param("gravity", 20.0)
            .param("partially_observable", true);
        registry.register(spec.clone()).expect("valid spec");
        assert_eq!(registry.spec("HeavyPendulum-v0").expect("registered"), spec);
        let mut env = registry.make("HeavyPendulum-v0").expect("builds");
        env.reset(Some(0)).expect("reset");
        let steps = (0..100)
            .take_while(|_| !env.step(&[0.0]).expect("step").done())
            .count();
        assert_eq!(steps + 1, 50, "the custom time limit applies");
    }

    #[test]
    fn registration_refuses_duplicates_unknown_kinds_and_bad_parameters() {
        let mut registry = Registry::standard();
        let taken = registry.register(EnvSpec::new("Pendulum-v1", "pendulum", 1));
        assert!(matches!(taken, Err(EnvError::DuplicateId(id)) if id == "Pendulum-v1"));
        let unknown = registry.register(EnvSpec::new("X-v0", "rocket", 1));
        assert!(matches!(unknown, Err(EnvError::UnknownKind { kind, .. }) if kind == "rocket"));
        let typo = registry.register(EnvSpec::new("X-v0", "pendulum", 1).param("gravityy", 1.0));
        let message = typo.expect_err("unknown parameter").to_string();
        assert!(message.contains("unknown field `gravityy`"), "{message}");
        let zero = registry.register(EnvSpec::new("X-v0", "pendulum", 0));
        assert!(
            zero.expect_err("zero window")
                .to_string()
                .contains("seq_length must be at least 1")
        );
        assert!(
            registry
                .register(EnvSpec::new("has space", "pendulum", 1))
                .is_err()
        );
        assert!(
            registry.spec("X-v0").is_err(),
            "nothing invalid was registered"
        );
    }

    #[test]
    fn ids_with_whitespace_or_the_gym_prefix_are_invalid_ids() {
        let mut registry = Registry::standard();
        for id in ["has space", "", "gym:Mine-v0"] {
            let refused = registry.register(EnvSpec::new(id, "pendulum", 1));
            assert!(
                matches!(&refused, Err(EnvError::InvalidId { id: named, .. }) if named == id),
                "{refused:?}"
            );
        }
        assert!(matches!(
            registry.spec("gym:"),
            Err(EnvError::InvalidId { .. })
        ));
    }

    #[test]
    fn overrides_set_the_window_the_limit_and_parameters() {
        let registry = Registry::standard();
        let base = registry.spec("Pendulum-v1").expect("registered");
        let mut overrides = Params::new();
        overrides.insert("seq_length".into(), 6.into());
        overrides.insert("max_episode_steps".into(), serde_json::Value::Null);
        overrides.insert("gravity".into(), 9.81.into());
        let spec = base.with_overrides(&overrides).expect("valid");
        assert_eq!((spec.seq_length, spec.max_episode_steps), (6, None));
        assert_eq!(spec.params["gravity"], 9.81);
        overrides.insert("seq_length".into(), (-1).into());
        assert!(base.with_overrides(&overrides).is_err());
    }

    #[test]
    fn an_unknown_id_suggests_registered_ids_that_look_alike() {
        let registry = Registry::standard();
        let message = registry
            .spec("pendulum-v1")
            .expect_err("unknown")
            .to_string();
        assert!(message.contains("did you mean Pendulum-v1"), "{message}");
    }

    #[test]
    fn a_gym_id_resolves_without_registration_to_one_frame_of_that_environment() {
        let registry = Registry::standard();
        let spec = registry.spec("gym:HalfCheetah-v5").expect("resolves");
        assert_eq!(
            (spec.kind.as_str(), spec.seq_length, spec.max_episode_steps),
            ("gym", 1, None)
        );
        assert_eq!(spec.params["id"], "HalfCheetah-v5");
        assert!(registry.spec("gym:").is_err());
        assert!(registry.specs().all(|s| !s.id.starts_with("gym:")));
    }

    #[test]
    fn gym_ids_cannot_be_registered_and_gym_parameters_are_checked_without_python() {
        let mut registry = Registry::standard();
        let prefixed = registry.register(EnvSpec::new("gym:Mine-v0", "gym", 1));
        assert!(
            prefixed
                .expect_err("reserved prefix")
                .to_string()
                .contains("need no registration")
        );
        // A spec of the gym kind registers from its parameters alone: no interpreter is started,
        // so it is accepted even for an id Gymnasium does not have; building it would fail.
        registry
            .register(EnvSpec::new("Later-v0", "gym", 2).param("id", "NotInstalled-v9"))
            .expect("parameters are valid");
        let empty_keep = registry.register(
            EnvSpec::new("X-v0", "gym", 1)
                .param("id", "HalfCheetah-v5")
                .param("keep", Vec::<usize>::new()),
        );
        assert!(
            empty_keep
                .expect_err("empty keep")
                .to_string()
                .contains("keep must list")
        );
        let no_id = registry.register(EnvSpec::new("X-v0", "gym", 1));
        assert!(
            no_id
                .expect_err("no id")
                .to_string()
                .contains("id must name")
        );
        let typo = registry.register(EnvSpec::new("X-v0", "gym", 1).param("kwarg", "{}"));
        assert!(
            typo.expect_err("typo")
                .to_string()
                .contains("unknown field `kwarg`")
        );
    }
}
