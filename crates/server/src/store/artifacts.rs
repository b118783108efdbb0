//! The records of artifacts (checkpoints and policies; their bytes are in the artifact store,
//! `crate::artifacts`): where an upload goes, its record once whole, retention, and the reads.
//! Also the deletion of an experiment, with everything recorded of it.

use polab_api::{
    Artifact, ArtifactId, ArtifactKind, ArtifactUpload, ExecutionId, ExperimentId, JobId, JobState,
};
use rand::RngCore;
use sqlx::Row;
use sqlx::any::AnyRow;

use super::{Result, Store, StoreError, now_ms, parse};

const ARTIFACT_COLUMNS: &str =
    "id, job_id, execution_id, attempt, kind, step, size, sha256, created_at, object_key";

/// An artifact's record and where its bytes are.
#[derive(Debug, Clone)]
pub struct Located {
    /// The record.
    pub artifact: Artifact,
    /// Its object's key in the artifact store.
    pub key: String,
}

fn located(row: &AnyRow) -> Result<Located> {
    Ok(Located {
        artifact: Artifact {
            id: ArtifactId(row.try_get("id")?),
            job_id: JobId(row.try_get("job_id")?),
            execution_id: ExecutionId(row.try_get("execution_id")?),
            attempt: row.try_get::<i64, _>("attempt")? as u32,
            kind: parse(&row.try_get::<String, _>("kind")?)?,
            step: row.try_get::<i64, _>("step")? as u64,
            size: row.try_get::<i64, _>("size")? as u64,
            sha256: row.try_get("sha256")?,
            created_at: row.try_get("created_at")?,
        },
        key: row.try_get("object_key")?,
    })
}

/// The prefix of every object of an experiment: deleting the experiment deletes under it.
pub fn experiment_prefix(experiment: ExperimentId) -> String {
    format!("experiments/{experiment}")
}

impl Store {
    /// Where `upload`'s object goes, if its attempt holds the job's lease: a key of its own
    /// under the experiment's prefix (the random part keeps two uploads of one step apart).
    pub async fn artifact_key(&self, job: JobId, upload: &ArtifactUpload) -> Result<String> {
        let mut conn = self.pool.acquire().await?;
        let (execution, experiment) =
            Self::leased_execution(&mut conn, job, upload.attempt).await?;
        let mut salt = [0u8; 6];
        rand::rng().fill_bytes(&mut salt);
        let salt: String = salt.iter().map(|b| format!("{b:02x}")).collect();
        Ok(format!(
            "{}/jobs/{job}/{}-{:012}-e{execution}-{salt}.tar",
            experiment_prefix(experiment),
            upload.kind.as_str(),
            upload.step
        ))
    }

    /// Records the artifact stored at `key`, if its attempt still holds the lease, and prunes
    /// the job's older artifacts of its kind past the newest `keep` (by step). Answers the
    /// record and the keys of the pruned objects, for the caller to delete.
    pub async fn record_artifact(
        &self,
        job: JobId,
        upload: &ArtifactUpload,
        key: &str,
        size: u64,
        keep: usize,
    ) -> Result<(Artifact, Vec<String>)> {
        let mut tx = self.pool.begin().await?;
        let (execution, _) = Self::leased_execution(&mut tx, job, upload.attempt).await?;
        let row = sqlx::query(&format!(
            "INSERT INTO artifacts (job_id, execution_id, attempt, kind, step, object_key, size, \
             sha256, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9) \
             RETURNING {ARTIFACT_COLUMNS}"
        ))
        .bind(job.0)
        .bind(execution.0)
        .bind(i64::from(upload.attempt))
        .bind(upload.kind.as_str())
        .bind(upload.step as i64)
        .bind(key)
        .bind(size as i64)
        .bind(&upload.sha256)
        .bind(now_ms())
        .fetch_one(&mut *tx)
        .await?;
        let artifact = located(&row)?.artifact;
        let older = sqlx::query(
            "SELECT id, object_key FROM artifacts WHERE job_id = $1 AND kind = $2 \
             ORDER BY step DESC, id DESC",
        )
        .bind(job.0)
        .bind(upload.kind.as_str())
        .fetch_all(&mut *tx)
        .await?;
        let mut pruned = Vec::new();
        for row in older.iter().skip(keep.max(1)) {
            sqlx::query("DELETE FROM artifacts WHERE id = $1")
                .bind(row.try_get::<i64, _>("id")?)
                .execute(&mut *tx)
                .await?;
            pruned.push(row.try_get("object_key")?);
        }
        tx.commit().await?;
        Ok((artifact, pruned))
    }

    /// A job's artifacts (of `kind`, or all), newest step first.
    pub async fn job_artifacts(
        &self,
        job: JobId,
        kind: Option<ArtifactKind>,
    ) -> Result<Vec<Artifact>> {
        self.job(job).await?;
        let rows = sqlx::query(&format!(
            "SELECT {ARTIFACT_COLUMNS} FROM artifacts WHERE job_id = $1 AND ($2 = '' OR kind = $2) \
             ORDER BY step DESC, id DESC"
        ))
        .bind(job.0)
        .bind(kind.map_or("", ArtifactKind::as_str))
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(|r| Ok(located(r)?.artifact)).collect()
    }

    /// The artifacts of an execution's run: its job's, from this attempt and the earlier ones
    /// it resumed, newest step first.
    pub async fn execution_artifacts(&self, execution: ExecutionId) -> Result<Vec<Artifact>> {
        let job = self.job_of(execution).await?;
        self.job_artifacts(job, None).await
    }

    /// The job an execution is an attempt at.
    async fn job_of(&self, execution: ExecutionId) -> Result<JobId> {
        let row = sqlx::query("SELECT job_id FROM executions WHERE id = $1")
            .bind(execution.0)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("no execution {execution}")))?;
        Ok(JobId(row.try_get("job_id")?))
    }

    /// One artifact and where its bytes are.
    pub async fn artifact(&self, id: ArtifactId) -> Result<Located> {
        let row = sqlx::query(&format!(
            "SELECT {ARTIFACT_COLUMNS} FROM artifacts WHERE id = $1"
        ))
        .bind(id.0)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::NotFound(format!("no artifact {id}")))?;
        located(&row)
    }

    /// The policy of an execution's run at `step`, or its latest (the final one once it ended).
    pub async fn policy(&self, execution: ExecutionId, step: Option<u64>) -> Result<Located> {
        let job = self.job_of(execution).await?;
        let row = sqlx::query(&format!(
            "SELECT {ARTIFACT_COLUMNS} FROM artifacts WHERE job_id = $1 AND kind = $2 \
             AND ($3 < 0 OR step = $3) ORDER BY step DESC, id DESC LIMIT 1"
        ))
        .bind(job.0)
        .bind(ArtifactKind::Policy.as_str())
        .bind(step.map_or(-1, |s| s as i64))
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| {
            StoreError::NotFound(match step {
                Some(s) => format!("execution {execution} has no policy at step {s}"),
                None => format!("execution {execution} has no policy yet"),
            })
        })?;
        located(&row)
    }

    /// That an experiment may be deleted: it exists and none of its jobs runs.
    pub async fn deletable(&self, id: ExperimentId) -> Result<()> {
        let mut conn = self.pool.acquire().await?;
        Self::none_running(&mut conn, id).await
    }

    async fn none_running(conn: &mut sqlx::AnyConnection, id: ExperimentId) -> Result<()> {
        let row = sqlx::query(
            "SELECT (SELECT COUNT(*) FROM experiments WHERE id = $1) AS found, \
             (SELECT COUNT(*) FROM jobs WHERE experiment_id = $1 AND state = $2) AS running",
        )
        .bind(id.0)
        .bind(JobState::Running.as_str())
        .fetch_one(&mut *conn)
        .await?;
        if row.try_get::<i64, _>("found")? == 0 {
            return Err(StoreError::NotFound(format!("no experiment {id}")));
        }
        match row.try_get::<i64, _>("running")? {
            0 => Ok(()),
            n => Err(StoreError::Busy(format!(
                "experiment {id} has {n} running jobs: cancel it and let them end first"
            ))),
        }
    }

    /// Deletes an experiment and every record of it (the objects of its artifacts, under
    /// [`experiment_prefix`], are the caller's to delete). Refused while a job of it runs.
    pub async fn delete_experiment(&self, id: ExperimentId) -> Result<()> {
        let mut tx = self.pool.begin().await?;
        Self::none_running(&mut tx, id).await?;
        let of_executions = "execution_id IN (SELECT id FROM executions WHERE experiment_id = $1)";
        for statement in [
            format!("DELETE FROM artifacts WHERE {of_executions}"),
            format!("DELETE FROM events WHERE {of_executions}"),
            format!("DELETE FROM batches WHERE {of_executions}"),
            format!("DELETE FROM points WHERE {of_executions}"),
            format!("DELETE FROM point_blocks WHERE {of_executions}"),
            format!("DELETE FROM series WHERE {of_executions}"),
            format!("DELETE FROM series_sketches WHERE {of_executions}"),
            "DELETE FROM executions WHERE experiment_id = $1".into(),
            "DELETE FROM job_params WHERE job_id IN (SELECT id FROM jobs WHERE experiment_id = $1)"
                .into(),
            "DELETE FROM jobs WHERE experiment_id = $1".into(),
            "DELETE FROM experiment_tags WHERE experiment_id = $1".into(),
            "DELETE FROM experiments WHERE id = $1".into(),
        ] {
            sqlx::query(&statement).bind(id.0).execute(&mut *tx).await?;
        }
        tx.commit().await?;
        Ok(())
    }
}
