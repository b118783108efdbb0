//! The job queue: every transition of a job's state. A claim leases a queued job to a worker
//! and opens an execution; heartbeats renew the lease; expired leases requeue (or fail) their
//! jobs; a restarted server renews every lease; an attempt finishes; an experiment is cancelled.

use std::time::Duration;

use polab_api::{
    Claim, ClaimRequest, ExecutionId, ExecutionState, Experiment, ExperimentId, ExperimentSpec,
    Finish, JobId, JobState, Outcome, RunRequest, RunStarted, Token,
};
use sqlx::Row;

use super::tokens::{ATTEMPT_PREFIX, new_secret};
use super::{Result, Store, StoreError, hash_token, json, millis, now_ms, parse};
use crate::changes::Change;

type AnyQuery<'q> = sqlx::query::Query<'q, sqlx::Any, sqlx::any::AnyArguments<'q>>;

/// What the queue did to expired leases.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Expired {
    /// Jobs queued again.
    pub requeued: u64,
    /// Jobs that failed for good.
    pub failed: u64,
}

impl Store {
    /// Cancels an experiment: queued jobs at once, running ones at their next heartbeat.
    pub async fn cancel_experiment(&self, id: ExperimentId) -> Result<Experiment> {
        self.experiment(id).await?;
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        let cancelled = sqlx::query(
            "UPDATE jobs SET state = $3, updated_at = $2 WHERE experiment_id = $1 AND state = $4 \
             RETURNING id",
        )
        .bind(id.0)
        .bind(now)
        .bind(JobState::Cancelled.as_str())
        .bind(JobState::Queued.as_str())
        .fetch_all(&mut *tx)
        .await?;
        sqlx::query(
            "UPDATE jobs SET cancel_requested = 1, updated_at = $2 \
             WHERE experiment_id = $1 AND state = $3",
        )
        .bind(id.0)
        .bind(now)
        .bind(JobState::Running.as_str())
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        for row in &cancelled {
            self.changes.publish(Change::Job {
                job: JobId(row.try_get("id")?),
                experiment: id,
                state: JobState::Cancelled,
                execution: None,
            });
        }
        self.experiment(id).await
    }

    /// Requeues the jobs whose lease ran out (or fails them, after `max_attempts` expiries),
    /// marking their executions lost.
    pub async fn expire_leases(&self) -> Result<Expired> {
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        let rows = sqlx::query(
            "UPDATE jobs SET \
               state = CASE WHEN cancel_requested = 1 THEN $2 \
                            WHEN expired + 1 >= max_attempts THEN $3 ELSE $4 END, \
               error = CASE WHEN expired + 1 >= max_attempts AND cancel_requested = 0 \
                            THEN 'the lease expired ' || CAST(expired + 1 AS TEXT) || ' times' \
                            ELSE error END, \
               expired = expired + 1, worker = NULL, lease_until = NULL, updated_at = $1 \
             WHERE state = $5 AND lease_until < $1 \
             RETURNING id, experiment_id, attempt, state",
        )
        .bind(now)
        .bind(JobState::Cancelled.as_str())
        .bind(JobState::Failed.as_str())
        .bind(JobState::Queued.as_str())
        .bind(JobState::Running.as_str())
        .fetch_all(&mut *tx)
        .await?;
        let mut expired = Expired::default();
        let mut changes = Vec::with_capacity(rows.len());
        for row in &rows {
            let state: JobState = parse(&row.try_get::<String, _>("state")?)?;
            match state {
                JobState::Failed => expired.failed += 1,
                _ => expired.requeued += 1,
            }
            let job = JobId(row.try_get("id")?);
            let lost = sqlx::query(
                "UPDATE executions SET state = $4, ended_at = $3, \
                 error = 'the worker stopped renewing its lease' \
                 WHERE job_id = $1 AND attempt = $2 AND state = $5 RETURNING id",
            )
            .bind(job.0)
            .bind(row.try_get::<i64, _>("attempt")?)
            .bind(now)
            .bind(ExecutionState::Lost.as_str())
            .bind(ExecutionState::Running.as_str())
            .fetch_optional(&mut *tx)
            .await?;
            changes.push(Change::Job {
                job,
                experiment: ExperimentId(row.try_get("experiment_id")?),
                state,
                execution: lost.map(|r| r.try_get("id").map(ExecutionId)).transpose()?,
            });
        }
        tx.commit().await?;
        changes.into_iter().for_each(|c| self.changes.publish(c));
        Ok(expired)
    }

    /// Renews every running lease, from now: a restarted server gives its workers a full lease
    /// to find it again rather than counting its own downtime against them.
    pub async fn renew_all_leases(&self, lease: Duration) -> Result<u64> {
        let until = now_ms() + millis(lease);
        Ok(
            sqlx::query("UPDATE jobs SET lease_until = $1 WHERE state = $2 AND lease_until < $1")
                .bind(until)
                .bind(JobState::Running.as_str())
                .execute(&self.pool)
                .await?
                .rows_affected(),
        )
    }

    /// Runs every running lease out now, as a worker gone silent past its lease would: tests
    /// of expiry that wait out no clock.
    #[cfg(feature = "testing")]
    pub async fn lapse_all_leases(&self) -> Result<u64> {
        Ok(
            sqlx::query("UPDATE jobs SET lease_until = 0 WHERE state = $1")
                .bind(JobState::Running.as_str())
                .execute(&self.pool)
                .await?
                .rows_affected(),
        )
    }

    /// Leases the next job the worker may run (highest priority, then oldest), or none.
    pub async fn claim(&self, request: &ClaimRequest, lease: Duration) -> Result<Option<Claim>> {
        if request.worker.trim().is_empty() {
            return Err(StoreError::Invalid("a worker needs a name".into()));
        }
        self.expire_leases().await?;
        let mut tx = self.pool.begin().await?;
        let next = format!(
            "(SELECT id FROM jobs WHERE state = $5 AND external = 0 \
                 AND (pin_image IS NULL OR pin_image = $6) \
                 AND (pin_version IS NULL OR pin_version = $7) \
                 AND (command IS NULL OR $8 = 1) \
                 ORDER BY priority DESC, id LIMIT 1 {})",
            self.dialect.claim_lock()
        );
        let leased = self
            .lease(&mut tx, &next, request, lease, |q| {
                q.bind(request.image.clone())
                    .bind(request.version.clone())
                    .bind(i64::from(request.commands))
            })
            .await?;
        tx.commit().await?;
        Ok(leased.map(|(claim, experiment)| self.tell_running(claim, experiment)))
    }

    /// Starts a run outside the queue: an experiment of one job, already leased to the caller,
    /// that fails when its lease runs out (nothing could run it again).
    pub async fn start_run(&self, request: &RunRequest, lease: Duration) -> Result<RunStarted> {
        let spec = ExperimentSpec {
            name: request.name.clone(),
            tags: request.tags.clone(),
            config: request.config.clone(),
            grid: Default::default(),
            variants: Vec::new(),
            seeds: vec![request.seed],
            priority: 0,
            max_attempts: 1,
            image: None,
            version: None,
            command: None,
        };
        let mut tx = self.pool.begin().await?;
        let (experiment_id, jobs) = self.insert_experiment(&mut tx, &spec, None, true).await?;
        let caller = ClaimRequest {
            worker: format!("run {}", request.name.trim()),
            version: String::new(),
            image: None,
            commands: false,
        };
        let (claim, _) = self
            .lease(&mut tx, "$6", &caller, lease, |q| q.bind(jobs[0].0))
            .await?
            .ok_or_else(|| StoreError::Corrupt("the run's new job could not be leased".into()))?;
        tx.commit().await?;
        let claim = self.tell_running(claim, experiment_id);
        Ok(RunStarted {
            experiment_id,
            job_id: claim.job_id,
            execution_id: claim.execution_id,
            attempt: claim.attempt,
            lease_seconds: claim.lease_seconds,
            token: claim
                .token
                .ok_or_else(|| StoreError::Corrupt("the run's attempt got no token".into()))?,
        })
    }

    /// Tells the listeners that a job was leased, once its lease is committed.
    fn tell_running(&self, claim: Claim, experiment: ExperimentId) -> Claim {
        self.changes.publish(Change::Job {
            job: claim.job_id,
            experiment,
            state: JobState::Running,
            execution: Some(claim.execution_id),
        });
        claim
    }

    /// Leases the job `pick` selects to `request`'s worker and opens its execution, with the
    /// job's experiment; a job that runs a command, or a run, gets a token for its attempt.
    /// `pick` is SQL for the job's id: `$5` in it is the queued state, and `bind` binds its own
    /// parameters from `$6` on.
    async fn lease(
        &self,
        tx: &mut sqlx::Transaction<'static, sqlx::Any>,
        pick: &str,
        request: &ClaimRequest,
        lease: Duration,
        bind: impl for<'q> FnOnce(AnyQuery<'q>) -> AnyQuery<'q>,
    ) -> Result<Option<(Claim, ExperimentId)>> {
        let now = now_ms();
        let claim_sql = format!(
            "UPDATE jobs SET state = $4, attempt = attempt + 1, worker = $1, \
               lease_until = $2, updated_at = $3 \
             WHERE id = {pick} AND state = $5 \
             RETURNING id, experiment_id, attempt, env, encoder, seed, config, command, external"
        );
        let query = sqlx::query(&claim_sql)
            .bind(&request.worker)
            .bind(now + millis(lease))
            .bind(now)
            .bind(JobState::Running.as_str())
            .bind(JobState::Queued.as_str());
        let Some(row) = bind(query).fetch_optional(&mut **tx).await? else {
            return Ok(None);
        };
        let command: Option<Vec<String>> = row
            .try_get::<Option<String>, _>("command")?
            .map(|text| json(&text))
            .transpose()?;
        let secret = (command.is_some() || row.try_get::<i64, _>("external")? != 0)
            .then(|| new_secret(ATTEMPT_PREFIX));
        let job_id: i64 = row.try_get("id")?;
        let experiment_id: i64 = row.try_get("experiment_id")?;
        let attempt: i64 = row.try_get("attempt")?;
        let execution_id: i64 = sqlx::query(
            "INSERT INTO executions (job_id, experiment_id, attempt, state, worker, version, \
             image, env, encoder, seed, started_at, token_hash) \
             VALUES ($1, $2, $3, $11, $4, $5, $6, $7, $8, $9, $10, $12) RETURNING id",
        )
        .bind(job_id)
        .bind(experiment_id)
        .bind(attempt)
        .bind(&request.worker)
        .bind(&request.version)
        .bind(request.image.clone())
        .bind(row.try_get::<String, _>("env")?)
        .bind(row.try_get::<String, _>("encoder")?)
        .bind(row.try_get::<i64, _>("seed")?)
        .bind(now)
        .bind(ExecutionState::Running.as_str())
        .bind(secret.as_deref().map(hash_token))
        .fetch_one(&mut **tx)
        .await?
        .try_get("id")?;
        let claim = Claim {
            job_id: JobId(job_id),
            attempt: attempt as u32,
            execution_id: ExecutionId(execution_id),
            config: json(&row.try_get::<String, _>("config")?)?,
            lease_seconds: lease.as_secs_f64(),
            command,
            token: secret.map(Token::new),
        };
        Ok(Some((claim, ExperimentId(experiment_id))))
    }

    fn fenced(job: JobId, attempt: u32) -> StoreError {
        StoreError::Fenced(format!(
            "job {job} is not running under attempt {attempt}: the lease expired, the job \
             ended, or another attempt holds it"
        ))
    }

    /// Renews the lease of `attempt`; says whether the job was cancelled.
    pub async fn heartbeat(&self, job: JobId, attempt: u32, lease: Duration) -> Result<bool> {
        let now = now_ms();
        let row = sqlx::query(
            "UPDATE jobs SET lease_until = $3 \
             WHERE id = $1 AND attempt = $2 AND state = $5 AND lease_until >= $4 \
             RETURNING cancel_requested",
        )
        .bind(job.0)
        .bind(i64::from(attempt))
        .bind(now + millis(lease))
        .bind(now)
        .bind(JobState::Running.as_str())
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| Self::fenced(job, attempt))?;
        Ok(row.try_get::<i64, _>("cancel_requested")? != 0)
    }

    /// The execution of the attempt that holds a live lease on the job, and its experiment.
    pub(super) async fn leased_execution(
        conn: &mut sqlx::AnyConnection,
        job: JobId,
        attempt: u32,
    ) -> Result<(ExecutionId, ExperimentId)> {
        let row = sqlx::query(
            "SELECT e.id, e.experiment_id FROM jobs j \
             JOIN executions e ON e.job_id = j.id AND e.attempt = j.attempt \
             WHERE j.id = $1 AND j.attempt = $2 AND j.state = $4 AND j.lease_until >= $3",
        )
        .bind(job.0)
        .bind(i64::from(attempt))
        .bind(now_ms())
        .bind(JobState::Running.as_str())
        .fetch_optional(&mut *conn)
        .await?
        .ok_or_else(|| Self::fenced(job, attempt))?;
        Ok((
            ExecutionId(row.try_get("id")?),
            ExperimentId(row.try_get("experiment_id")?),
        ))
    }

    /// Ends an attempt.
    pub async fn finish(&self, job: JobId, finish: &Finish) -> Result<polab_api::Job> {
        let (job_state, execution_state) = match finish.outcome {
            Outcome::Succeeded => (JobState::Succeeded, ExecutionState::Succeeded),
            Outcome::Failed => (JobState::Failed, ExecutionState::Failed),
            Outcome::Released => (JobState::Queued, ExecutionState::Released),
            Outcome::Cancelled => (JobState::Cancelled, ExecutionState::Cancelled),
        };
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        let (execution, experiment) = Self::leased_execution(&mut tx, job, finish.attempt).await?;
        if finish.outcome == Outcome::Released {
            let external: i64 = sqlx::query("SELECT external FROM jobs WHERE id = $1")
                .bind(job.0)
                .fetch_one(&mut *tx)
                .await?
                .try_get("external")?;
            if external != 0 {
                return Err(StoreError::Invalid(format!(
                    "job {job} is a run started outside the queue: it cannot be handed back, \
                     for nothing would run it again"
                )));
            }
        }
        sqlx::query(
            "UPDATE jobs SET state = $2, error = $3, worker = NULL, lease_until = NULL, \
             updated_at = $4 WHERE id = $1",
        )
        .bind(job.0)
        .bind(job_state.as_str())
        .bind(finish.error.clone())
        .bind(now)
        .execute(&mut *tx)
        .await?;
        sqlx::query("UPDATE executions SET state = $2, error = $3, ended_at = $4 WHERE id = $1")
            .bind(execution.0)
            .bind(execution_state.as_str())
            .bind(finish.error.clone())
            .bind(now)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        self.changes.publish(Change::Job {
            job,
            experiment,
            state: job_state,
            execution: Some(execution),
        });
        self.job(job).await
    }
}
