//! Experiments: a submission expanded into its jobs, all or nothing; experiments and jobs read back.

use polab_api::{
    ENCODER_PATH, ENV_PATH, Experiment, ExperimentId, ExperimentSpec, JobCounts, JobId, JobSpec,
    JobState, VARIANT_PATH, flatten,
};
use serde_json::{Map, Value};
use sqlx::Row;
use sqlx::any::AnyRow;

use super::sql::{Arg, Sql, insert_rows};
use super::{Result, Store, StoreError, canonical, json, now_ms, parse};
use crate::Resolve;
use crate::changes::Change;

const JOB_COLUMNS: &str = "id, experiment_id, state, attempt, params, env, encoder, seed, error";

/// A command as stored (JSON text), once it is known to be one a worker can start.
fn check_command(command: &[String]) -> Result<String> {
    match command.first() {
        None => Err(StoreError::Invalid(
            "`command` must name a program: it is empty".into(),
        )),
        Some(program) if program.trim().is_empty() => Err(StoreError::Invalid(
            "`command` must name a program: its first word is blank".into(),
        )),
        _ if command.iter().any(|word| word.contains('\0')) => Err(StoreError::Invalid(
            "`command` holds a NUL character, which no program can receive".into(),
        )),
        _ => serde_json::to_string(command).map_err(|e| StoreError::Invalid(e.to_string())),
    }
}

fn job(row: &AnyRow) -> Result<polab_api::Job> {
    Ok(polab_api::Job {
        id: JobId(row.try_get("id")?),
        experiment_id: ExperimentId(row.try_get("experiment_id")?),
        state: parse(&row.try_get::<String, _>("state")?)?,
        attempt: row.try_get::<i64, _>("attempt")? as u32,
        params: json::<Map<String, Value>>(&row.try_get::<String, _>("params")?)?,
        env: row.try_get("env")?,
        encoder: row.try_get("encoder")?,
        seed: row.try_get::<i64, _>("seed")? as u64,
        error: row.try_get("error")?,
    })
}

impl Store {
    /// Stores an experiment and its jobs, all or nothing. `resolve` turns each job's
    /// configuration into its resolved form (defaults filled in) or says why it is invalid.
    pub async fn create_experiment(
        &self,
        spec: &ExperimentSpec,
        resolve: &dyn Resolve,
    ) -> Result<Experiment> {
        let mut tx = self.pool.begin().await?;
        // A command's configuration is its own business: it is stored as submitted.
        let resolve = spec.command.is_none().then_some(resolve);
        let (id, jobs) = self
            .insert_experiment(&mut tx, spec, resolve, false)
            .await?;
        tx.commit().await?;
        for job in jobs {
            self.changes.publish(Change::Job {
                job,
                experiment: id,
                state: JobState::Queued,
                execution: None,
            });
        }
        self.experiment(id).await
    }

    /// Stores an experiment and its jobs in `tx`, each configuration resolved by `resolve` or,
    /// without one, stored as given (`external`: jobs no worker claims, as a run started by its
    /// own script); the experiment's id and its jobs' ids, in order.
    pub(super) async fn insert_experiment(
        &self,
        tx: &mut sqlx::Transaction<'static, sqlx::Any>,
        spec: &ExperimentSpec,
        resolve: Option<&dyn Resolve>,
        external: bool,
    ) -> Result<(ExperimentId, Vec<JobId>)> {
        let jobs: Vec<JobSpec> = spec.expand().map_err(StoreError::Invalid)?;
        let command = spec.command.as_deref().map(check_command).transpose()?;
        let mut resolved = Vec::with_capacity(jobs.len());
        for (k, job) in jobs.into_iter().enumerate() {
            let config = match resolve {
                Some(resolve) => resolve.resolve(job.config),
                None => Ok(job.config),
            };
            let config = config.map_err(|e| {
                let point: Vec<String> = job
                    .params
                    .iter()
                    .map(|(p, v)| format!("{p} = {v}"))
                    .collect();
                StoreError::Invalid(format!("job {} ({}): {e}", k + 1, point.join(", ")))
            })?;
            // polab's agent always names an environment and an encoder; another learner's
            // configuration may name them at the same paths, to be filtered by them alike.
            let text = |path: &str| {
                let found = flatten(&config)
                    .into_iter()
                    .find(|(p, _)| p == path)
                    .and_then(|(_, v)| v.as_str().map(str::to_owned));
                match found {
                    Some(text) => Ok(text),
                    None if resolve.is_none() => Ok(String::new()),
                    None => Err(StoreError::Invalid(format!(
                        "the resolved configuration lacks `{path}`"
                    ))),
                }
            };
            resolved.push((
                text(ENV_PATH)?,
                text(ENCODER_PATH)?,
                job.params,
                job.seed,
                config,
            ));
        }
        let now = now_ms();
        let spec_text =
            serde_json::to_string(spec).map_err(|e| StoreError::Invalid(e.to_string()))?;
        let id: i64 = sqlx::query(
            "INSERT INTO experiments (name, spec, created_at) VALUES ($1, $2, $3) RETURNING id",
        )
        .bind(&spec.name)
        .bind(&spec_text)
        .bind(now)
        .fetch_one(&mut **tx)
        .await?
        .try_get("id")?;
        let mut tags = spec.tags.clone();
        tags.sort();
        tags.dedup();
        insert_rows(
            self.dialect,
            tx,
            "INSERT INTO experiment_tags (experiment_id, tag) VALUES ",
            "",
            tags.into_iter()
                .map(|t| vec![Arg::Int(id), Arg::Text(t)])
                .collect(),
        )
        .await?;
        let mut job_ids = Vec::with_capacity(resolved.len());
        for (env, encoder, params, seed, config) in resolved {
            // The settings executions filter and group by: the resolved configuration's, and
            // the variant's name, which is no setting of the configuration.
            let mut settings = flatten(&config);
            if let Some(name) = params.get(VARIANT_PATH) {
                settings.push((VARIANT_PATH.to_owned(), name.clone()));
            }
            let job: i64 = sqlx::query(
                "INSERT INTO jobs (experiment_id, state, priority, max_attempts, pin_image, \
                 pin_version, env, encoder, seed, params, config, created_at, updated_at, \
                 command, external) \
                 VALUES ($1, $12, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $11, $13, $14) \
                 RETURNING id",
            )
            .bind(id)
            .bind(spec.priority)
            .bind(i64::from(spec.max_attempts))
            .bind(spec.image.clone())
            .bind(spec.version.clone())
            .bind(env)
            .bind(encoder)
            .bind(seed as i64)
            .bind(Value::Object(params).to_string())
            .bind(config.to_string())
            .bind(now)
            .bind(JobState::Queued.as_str())
            .bind(command.clone())
            .bind(i64::from(external))
            .fetch_one(&mut **tx)
            .await?
            .try_get("id")?;
            job_ids.push(JobId(job));
            insert_rows(
                self.dialect,
                tx,
                "INSERT INTO job_params (job_id, path, value) VALUES ",
                "",
                settings
                    .into_iter()
                    .map(|(path, value)| {
                        vec![Arg::Int(job), Arg::Text(path), Arg::Text(canonical(&value))]
                    })
                    .collect(),
            )
            .await?;
        }
        Ok((ExperimentId(id), job_ids))
    }

    async fn job_counts(
        &self,
        experiment: Option<ExperimentId>,
    ) -> Result<Vec<(ExperimentId, JobCounts)>> {
        let mut sql = Sql::new(
            self.dialect,
            "SELECT experiment_id, state, COUNT(*) AS n FROM jobs",
        );
        if let Some(id) = experiment {
            sql.push(" WHERE experiment_id = ").bind(id);
        }
        sql.push(" GROUP BY experiment_id, state ORDER BY experiment_id");
        let mut counts: Vec<(ExperimentId, JobCounts)> = Vec::new();
        for row in sql.query().fetch_all(&self.pool).await? {
            let id = ExperimentId(row.try_get("experiment_id")?);
            let state: JobState = parse(&row.try_get::<String, _>("state")?)?;
            let n = row.try_get::<i64, _>("n")? as u64;
            match counts.last_mut() {
                Some((last, c)) if *last == id => c.add(state, n),
                _ => {
                    let mut c = JobCounts::default();
                    c.add(state, n);
                    counts.push((id, c));
                }
            }
        }
        Ok(counts)
    }

    async fn experiment_rows(&self, id: Option<ExperimentId>) -> Result<Vec<Experiment>> {
        let mut sql = Sql::new(self.dialect, "SELECT id, spec, created_at FROM experiments");
        if let Some(id) = id {
            sql.push(" WHERE id = ").bind(id);
        }
        sql.push(" ORDER BY id");
        let counts = self.job_counts(id).await?;
        sql.query()
            .fetch_all(&self.pool)
            .await?
            .iter()
            .map(|row| {
                let id = ExperimentId(row.try_get("id")?);
                let spec: ExperimentSpec = json(&row.try_get::<String, _>("spec")?)?;
                Ok(Experiment {
                    id,
                    name: spec.name.clone(),
                    tags: spec.tags.clone(),
                    created_at: row.try_get("created_at")?,
                    jobs: counts
                        .iter()
                        .find(|(e, _)| *e == id)
                        .map(|(_, c)| *c)
                        .unwrap_or_default(),
                    spec,
                })
            })
            .collect()
    }

    /// Every experiment, oldest first, with its job counts.
    pub async fn experiments(&self) -> Result<Vec<Experiment>> {
        self.experiment_rows(None).await
    }

    /// One experiment.
    pub async fn experiment(&self, id: ExperimentId) -> Result<Experiment> {
        self.experiment_rows(Some(id))
            .await?
            .pop()
            .ok_or_else(|| StoreError::NotFound(format!("no experiment {id}")))
    }

    /// The jobs of an experiment, in order.
    pub async fn jobs(&self, experiment: ExperimentId) -> Result<Vec<polab_api::Job>> {
        self.experiment(experiment).await?;
        sqlx::query(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE experiment_id = $1 ORDER BY id"
        ))
        .bind(experiment.0)
        .fetch_all(&self.pool)
        .await?
        .iter()
        .map(job)
        .collect()
    }

    /// One job.
    pub async fn job(&self, id: JobId) -> Result<polab_api::Job> {
        let row = sqlx::query(&format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1"))
            .bind(id.0)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("no job {id}")))?;
        job(&row)
    }
}
