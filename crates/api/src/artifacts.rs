//! Artifacts: what a run leaves besides its metrics, kept in the server's object store. A
//! checkpoint is the whole state a job resumes from (on any machine); a policy is the actor and
//! the configuration that rebuilds it, what `polab eval` runs.

use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use crate::{ArtifactId, ExecutionId, JobId};

/// The header that carries an artifact's SHA-256 (hex) when it is downloaded.
pub const SHA256_HEADER: &str = "x-polab-sha256";

/// What an artifact holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ArtifactKind {
    /// A run's whole state: learner, replay buffer, progress and its events so far (a tar).
    Checkpoint,
    /// The actor and its configuration (a tar of `config.json` and `actor.bpk`).
    Policy,
}

impl ArtifactKind {
    /// Its name in the API and the store.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Checkpoint => "checkpoint",
            Self::Policy => "policy",
        }
    }
}

impl std::str::FromStr for ArtifactKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "checkpoint" => Ok(Self::Checkpoint),
            "policy" => Ok(Self::Policy),
            other => Err(format!(
                "unknown artifact kind {other:?} (checkpoint or policy)"
            )),
        }
    }
}

/// A stored artifact.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct Artifact {
    /// Its id: `GET /api/artifacts/{id}` downloads it.
    pub id: ArtifactId,
    /// The job it belongs to.
    pub job_id: JobId,
    /// The execution (attempt) that uploaded it.
    pub execution_id: ExecutionId,
    /// That attempt's number.
    pub attempt: u32,
    /// What it holds.
    pub kind: ArtifactKind,
    /// The environment step the run had reached.
    pub step: u64,
    /// Its size in bytes.
    pub size: u64,
    /// The SHA-256 of its bytes, hex.
    pub sha256: String,
    /// When it was stored (Unix milliseconds).
    pub created_at: i64,
}

/// The query of an artifact's upload (its body is the artifact's bytes).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ArtifactUpload {
    /// The attempt uploading; an attempt that no longer holds the job is refused (409).
    pub attempt: u32,
    /// What it holds.
    #[param(inline)]
    pub kind: ArtifactKind,
    /// The environment step the run had reached.
    pub step: u64,
    /// The SHA-256 of the bytes sent, hex: a body that does not match is refused (422).
    #[param(pattern = "^[0-9a-fA-F]{64}$")]
    pub sha256: String,
}

/// Which of a job's artifacts to list.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ArtifactQuery {
    /// Only this kind.
    #[param(inline)]
    pub kind: Option<ArtifactKind>,
}

/// Which of an execution's policies to download.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct PolicyQuery {
    /// The policy checkpointed at this step; the latest (the final one, once the run has ended)
    /// when absent.
    pub step: Option<u64>,
}
