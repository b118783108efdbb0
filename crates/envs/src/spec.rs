//! Environment ids as data: an [`EnvSpec`] names a kind, the window length L, the time limit and
//! the kind's [`Params`].

use serde::{Deserialize, Serialize};

use crate::error::{EnvError, ParamError};

/// Parameters of an environment: a JSON object, checked by its kind when the id is registered.
pub type Params = serde_json::Map<String, serde_json::Value>;

/// An environment id with everything needed to build it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSpec {
    /// The id, `Name-vN` by convention.
    pub id: String,
    /// The kind (entry point) that builds it, such as `canon`.
    pub kind: String,
    /// L, the thesis's `seq_length`: the window of frames the agent sees by default. Kinds whose
    /// dynamics have a time horizon (Canon's ball flight, Flowers' season) use it for that too.
    pub seq_length: usize,
    /// Episodes are truncated after this many steps; `None` leaves it to the dynamics.
    pub max_episode_steps: Option<usize>,
    /// The kind's parameters; those left out take the kind's defaults.
    #[serde(default)]
    pub params: Params,
}

impl EnvSpec {
    /// A spec with no time limit and default parameters.
    pub fn new(id: impl Into<String>, kind: impl Into<String>, seq_length: usize) -> Self {
        Self {
            id: id.into(),
            kind: kind.into(),
            seq_length,
            max_episode_steps: None,
            params: Params::new(),
        }
    }

    /// Sets the time limit.
    pub fn max_episode_steps(mut self, steps: usize) -> Self {
        self.max_episode_steps = Some(steps);
        self
    }

    /// Sets one parameter.
    pub fn param(mut self, name: &str, value: impl Into<serde_json::Value>) -> Self {
        self.params.insert(name.to_owned(), value.into());
        self
    }

    /// This spec with `overrides` applied: the keys `seq_length` and `max_episode_steps` set
    /// those fields (`max_episode_steps = null` removes the limit), every other key a parameter.
    pub fn with_overrides(&self, overrides: &Params) -> Result<Self, EnvError> {
        let invalid = |name: &str, e: serde_json::Error| EnvError::InvalidParams {
            id: self.id.clone(),
            error: ParamError::Type {
                name: name.to_owned(),
                message: e.to_string(),
            },
        };
        let mut spec = self.clone();
        for (key, value) in overrides {
            match key.as_str() {
                "seq_length" => {
                    spec.seq_length =
                        serde_json::from_value(value.clone()).map_err(|e| invalid(key, e))?;
                }
                "max_episode_steps" => {
                    spec.max_episode_steps =
                        serde_json::from_value(value.clone()).map_err(|e| invalid(key, e))?;
                }
                _ => {
                    spec.params.insert(key.clone(), value.clone());
                }
            }
        }
        Ok(spec)
    }
}
