//! What can go wrong in the crate, as values a caller can branch on: a refused setting, a
//! learner that cannot start, a diverged update, a checkpoint that cannot be written or read.
//! [`crate::TrainError`] gathers them for a whole run.

use std::path::PathBuf;

/// A setting that is refused, naming it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A setting outside the values it may take.
    #[error("{field} {rule}")]
    Invalid {
        /// The setting, as written in a config file (`gamma`, `encoder.hidden`, ...).
        field: &'static str,
        /// What it must be, with the value given where that helps.
        rule: String,
    },
    /// A name that is none of the encoders.
    #[error("`{0}` is not an encoder (mlp, lstm, gru, attention)")]
    UnknownEncoder(String),
    /// Heuristic pre-training asked of an environment that has no heuristic controller.
    #[error("{env} has no heuristic controller for pre-training")]
    NoHeuristic {
        /// The environment id.
        env: String,
    },
}

impl ConfigError {
    /// `field` refused for not meeting `rule`.
    pub(crate) fn invalid(field: &'static str, rule: impl Into<String>) -> Self {
        Self::Invalid {
            field,
            rule: rule.into(),
        }
    }
}

/// Why a learner could not be built.
#[derive(Debug, thiserror::Error)]
pub enum SacError {
    /// A setting is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The threads of the update could not be started.
    #[error("cannot start the update's threads: {0}")]
    Threads(#[from] rayon::ThreadPoolBuildError),
}

/// Why a gradient step was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UpdateError {
    /// A loss was NaN or infinite; no parameter was changed by the step.
    #[error(
        "the {which} loss is {value} (not finite) at update {update}; the networks were left as they were"
    )]
    NonFiniteLoss {
        /// Which loss.
        which: &'static str,
        /// Its value.
        value: f64,
        /// The update's number.
        update: u64,
    },
}

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file or directory could not be created, written, read, moved or removed.
    #[error("{action} {}: {source}", path.display())]
    Io {
        /// What was being done: `writing`, `moving`, ...
        action: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// The system's error.
        source: std::io::Error,
    },
    /// A file's content could not be encoded, or what was read could not be decoded.
    #[error("{action} {}: {reason}", path.display())]
    Format {
        /// What was being done: `encoding`, `parsing`, `decoding`.
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The encoder's or decoder's error.
        reason: String,
    },
    /// A network's or optimizer's state could not be saved or loaded.
    #[error("{action} {part} ({}): {source}", path.display())]
    Record {
        /// `saving` or `loading`.
        action: &'static str,
        /// Which part of the learner: `actor`, `critic optimizer`, ...
        part: &'static str,
        /// Its file.
        path: PathBuf,
        /// Burn's error.
        source: burn::store::RecordError,
    },
    /// A constrained run's checkpoint without its safety temperature.
    #[error("{}: sigma is missing for a constrained run", path.display())]
    MissingSigma {
        /// The duals' file.
        path: PathBuf,
    },
}
