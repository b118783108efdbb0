//! What can go wrong: [`EnvError`] for building and driving environments, and [`ParamError`]
//! for the parameter a kind refuses, so that callers can tell which parameter is at fault.

/// Everything that can go wrong when building or driving an environment.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// No environment is registered under this id.
    #[error("unknown environment id `{id}`{}", did_you_mean(.suggestions))]
    UnknownId {
        /// The id asked for.
        id: String,
        /// Registered ids that look alike.
        suggestions: Vec<String>,
    },
    /// The id cannot be registered or resolved as it is written.
    #[error("invalid environment id `{id}`: {reason}")]
    InvalidId {
        /// The id given.
        id: String,
        /// What is wrong with it.
        reason: String,
    },
    /// No environment kind (entry point) has this name.
    #[error("unknown environment kind `{kind}` (known kinds: {})", .known.join(", "))]
    UnknownKind {
        /// The kind asked for.
        kind: String,
        /// The kinds that exist.
        known: Vec<String>,
    },
    /// The parameters do not fit the environment kind.
    // The parameter's error is part of the message rather than its source, so that `{:#}`
    // (how the CLI prints) does not repeat it.
    #[error("invalid parameters for `{id}`: {error}")]
    InvalidParams {
        /// The environment id (or kind) being built.
        id: String,
        /// Which parameter is wrong, and why.
        error: ParamError,
    },
    /// An id is registered twice.
    #[error("environment id `{0}` is already registered")]
    DuplicateId(String),
    /// The action has the wrong number of components.
    #[error("action has {got} components, the environment expects {expected}")]
    ActionSize {
        /// The action space's dimension.
        expected: usize,
        /// The length of the action given.
        got: usize,
    },
    /// An action component is NaN or infinite.
    #[error("action component {index} is {value}, not a finite number")]
    NonFiniteAction {
        /// Which component.
        index: usize,
        /// Its value.
        value: f32,
    },
    /// `step` was called before the first `reset` or after the episode ended.
    #[error("the episode is over (or never started): call reset before step")]
    NeedsReset,
    /// The environment cannot do what was asked (rendering a bridged environment, say).
    #[error("{0}")]
    Unsupported(String),
    /// The Gymnasium bridge failed: Python or Gymnasium is missing, the environment raised, or
    /// its Python process exited. The text says which, and what to install.
    #[error("Gymnasium bridge: {0}")]
    Bridge(String),
}

fn did_you_mean(suggestions: &[String]) -> String {
    if suggestions.is_empty() {
        " (`polab envs list` shows the registered ids)".to_owned()
    } else {
        format!(" (did you mean {}?)", suggestions.join(", "))
    }
}

/// A parameter an environment kind refuses; every variant names the parameter.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParamError {
    /// The kind has no parameter of this name.
    #[error("unknown field `{name}`, {}", expected(.known))]
    Unknown {
        /// The name given.
        name: String,
        /// The kind's parameters.
        known: Vec<String>,
    },
    /// The value does not have the parameter's type (a string for a number, say).
    #[error("{name}: {message}")]
    Type {
        /// The parameter.
        name: String,
        /// What the value is and what was expected.
        message: String,
    },
    /// The value has the right type but is out of range, or does not fit another parameter.
    #[error("{name} {rule}")]
    Invalid {
        /// The parameter.
        name: String,
        /// What the value must be, and what it is: `must be in (0, 1], got 2`.
        rule: String,
    },
}

impl ParamError {
    /// A refused value of `name`; `rule` reads after the name: `must be positive, got -1`.
    pub fn invalid(name: impl Into<String>, rule: impl Into<String>) -> Self {
        Self::Invalid {
            name: name.into(),
            rule: rule.into(),
        }
    }

    /// The parameter at fault.
    pub fn name(&self) -> &str {
        match self {
            Self::Unknown { name, .. } | Self::Type { name, .. } | Self::Invalid { name, .. } => {
                name
            }
        }
    }
}

/// Serde's wording for the fields a struct has, so the message reads as it did when serde
/// refused unknown fields itself.
fn expected(known: &[String]) -> String {
    let quoted: Vec<String> = known.iter().map(|k| format!("`{k}`")).collect();
    match quoted.as_slice() {
        [] => "there are no fields".to_owned(),
        [one] => format!("expected {one}"),
        [a, b] => format!("expected {a} or {b}"),
        many => format!("expected one of {}", many.join(", ")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unknown_parameter_reads_as_serde_words_it() {
        let known = |names: &[&str]| names.iter().map(|n| n.to_string()).collect::<Vec<_>>();
        let unknown = |names: &[&str]| {
            ParamError::Unknown {
                name: "gravty".into(),
                known: known(names),
            }
            .to_string()
        };
        assert_eq!(unknown(&[]), "unknown field `gravty`, there are no fields");
        assert_eq!(unknown(&["a"]), "unknown field `gravty`, expected `a`");
        assert_eq!(
            unknown(&["a", "b"]),
            "unknown field `gravty`, expected `a` or `b`"
        );
        assert_eq!(
            unknown(&["a", "b", "c"]),
            "unknown field `gravty`, expected one of `a`, `b`, `c`"
        );
    }

    #[test]
    fn every_parameter_error_names_its_parameter() {
        let invalid = ParamError::invalid("gravity", "must be a positive number, got -1");
        assert_eq!(invalid.name(), "gravity");
        assert_eq!(
            invalid.to_string(),
            "gravity must be a positive number, got -1"
        );
        let typed = ParamError::Type {
            name: "level".into(),
            message: "unknown variant `medium`".into(),
        };
        assert_eq!(typed.name(), "level");
        assert_eq!(typed.to_string(), "level: unknown variant `medium`");
    }
}
