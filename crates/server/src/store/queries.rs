//! Reads of executions: the filtered list, one execution's detail, its series and events, the
//! metric names and setting values of a selection.

use polab_api::{
    Execution, ExecutionDetail, ExecutionFilter, ExecutionId, ExperimentId, JobId, MetricSpec,
    Page, RunEvent, Series, SeriesInfo, SortKey, Summary,
};
use serde_json::Value;
use sqlx::Row;
use sqlx::any::AnyRow;

use super::sql::Sql;
use super::{Result, Store, StoreError, canonical, json, parse};

const EXECUTION_COLUMNS: &str = "e.id, e.job_id, e.experiment_id, e.attempt, e.state, e.worker, \
     e.version, e.image, e.env, e.encoder, e.seed, j.params, e.started_at, e.ended_at, e.error";

fn execution(row: &AnyRow) -> Result<Execution> {
    Ok(Execution {
        id: ExecutionId(row.try_get("id")?),
        job_id: JobId(row.try_get("job_id")?),
        experiment_id: ExperimentId(row.try_get("experiment_id")?),
        attempt: row.try_get::<i64, _>("attempt")? as u32,
        state: parse(&row.try_get::<String, _>("state")?)?,
        worker: row.try_get("worker")?,
        version: row.try_get("version")?,
        image: row.try_get("image")?,
        env: row.try_get("env")?,
        encoder: row.try_get("encoder")?,
        seed: row.try_get::<i64, _>("seed")? as u64,
        params: json(&row.try_get::<String, _>("params")?)?,
        started_at: row.try_get("started_at")?,
        ended_at: row.try_get("ended_at")?,
        error: row.try_get("error")?,
        metrics: Default::default(),
    })
}

/// Pushes a figure of execution `e`'s results, as a scalar subquery: NULL where `e` has no such
/// series.
fn push_figure(sql: &mut Sql, spec: &MetricSpec) {
    let column = match spec.summary {
        Summary::Last => "s.last_value",
        Summary::Max => "s.hi",
        Summary::Min => "s.lo",
        Summary::Mean => "s.total / s.n",
        Summary::MeanOfLast(k) => {
            sql.push(
                "(SELECT AVG(t.value) FROM (SELECT q.value AS value FROM points q \
                 WHERE q.execution_id = e.id AND q.name = ",
            )
            .bind(spec.name.as_str())
            .push(&format!(" ORDER BY q.idx DESC LIMIT {k}) t)"));
            return;
        }
    };
    sql.push(&format!(
        "(SELECT {column} FROM series s WHERE s.execution_id = e.id AND s.name = "
    ))
    .bind(spec.name.as_str())
    .push(")");
}

impl Store {
    /// Appends the WHERE clause of a filter over executions `e`.
    pub(super) fn push_conditions(conditions: &mut Sql, filter: &ExecutionFilter) {
        conditions.push(" WHERE 1 = 1");
        if let Some(id) = filter.id {
            conditions.push(" AND e.id = ").bind(id);
        }
        if let Some(id) = filter.experiment {
            conditions.push(" AND e.experiment_id = ").bind(id);
        }
        if let Some(env) = &filter.env {
            conditions.push(" AND e.env = ").bind(env.as_str());
        }
        if let Some(encoder) = &filter.encoder {
            conditions.push(" AND e.encoder = ").bind(encoder.as_str());
        }
        if let Some(state) = filter.state {
            conditions.push(" AND e.state = ").bind(state.as_str());
        }
        if let Some(tag) = &filter.tag {
            conditions
                .push(" AND EXISTS (SELECT 1 FROM experiment_tags t WHERE t.experiment_id = e.experiment_id AND t.tag = ")
                .bind(tag.as_str())
                .push(")");
        }
        for (path, value) in &filter.params {
            conditions
                .push(" AND EXISTS (SELECT 1 FROM job_params p WHERE p.job_id = e.job_id AND p.path = ")
                .bind(path.as_str())
                .push(" AND p.value = ")
                .bind(canonical(value))
                .push(")");
        }
        // NULL, for an execution without the series, passes no comparison.
        for metric in &filter.metrics {
            conditions.push(" AND ");
            push_figure(conditions, &metric.spec);
            conditions
                .push(&format!(" {} ", metric.comparison.symbol()))
                .bind(metric.value);
        }
    }

    /// Executions matching a filter, sorted and paged, with the figures of their results that
    /// the filter asks for as columns.
    pub async fn executions(&self, filter: &ExecutionFilter) -> Result<Page<Execution>> {
        let (key, descending) =
            SortKey::parse(filter.sort.as_deref().unwrap_or("-id")).map_err(StoreError::Invalid)?;
        let limit = filter.limit.unwrap_or(100);
        if limit > polab_api::MAX_PAGE {
            return Err(StoreError::Invalid(format!(
                "`limit` may be at most {}",
                polab_api::MAX_PAGE
            )));
        }
        let direction = if descending { "DESC" } else { "ASC" };
        let mut count = Sql::new(self.dialect, "SELECT COUNT(*) AS n FROM executions e");
        Self::push_conditions(&mut count, filter);
        let total = count
            .query()
            .fetch_one(&self.pool)
            .await?
            .try_get::<i64, _>("n")? as u64;
        let mut select = Sql::new(self.dialect, &format!("SELECT {EXECUTION_COLUMNS}"));
        for (k, spec) in filter.columns.iter().enumerate() {
            select.push(", ");
            push_figure(&mut select, spec);
            select.push(&format!(" AS m{k}"));
        }
        select.push(" FROM executions e JOIN jobs j ON j.id = e.job_id");
        Self::push_conditions(&mut select, filter);
        select.push(" ORDER BY ");
        match key {
            SortKey::Column(column) => select.push(&format!("e.{column} {direction}")),
            SortKey::Metric(spec) => {
                push_figure(&mut select, &spec);
                select.push(&format!(" {direction} NULLS LAST"))
            }
        };
        select
            .push(&format!(", e.id {direction} LIMIT "))
            .bind(limit as i64)
            .push(" OFFSET ")
            .bind(filter.offset.unwrap_or(0) as i64);
        let items = select
            .query()
            .fetch_all(&self.pool)
            .await?
            .iter()
            .map(|row| {
                let mut item = execution(row)?;
                for (k, spec) in filter.columns.iter().enumerate() {
                    let value: Option<f64> = row.try_get(format!("m{k}").as_str())?;
                    item.metrics.insert(spec.to_string(), value);
                }
                Ok(item)
            })
            .collect::<Result<_>>()?;
        Ok(Page { total, items })
    }

    /// The settings that vary among the filtered executions, the seed aside: the default
    /// grouping, which collapses seeds.
    pub async fn varying_settings(&self, filter: &ExecutionFilter) -> Result<Vec<String>> {
        let mut sql = Sql::new(
            self.dialect,
            "SELECT p.path FROM job_params p WHERE p.job_id IN (SELECT e.job_id FROM executions e",
        );
        Self::push_conditions(&mut sql, filter);
        sql.push(") GROUP BY p.path HAVING COUNT(DISTINCT p.value) > 1 ORDER BY p.path");
        let mut paths = Vec::new();
        for row in sql.query().fetch_all(&self.pool).await? {
            let path: String = row.try_get("path")?;
            if path != polab_api::SEED_PATH {
                paths.push(path);
            }
        }
        Ok(paths)
    }

    /// The metric names that the filtered executions hold, in order.
    pub async fn metric_names(&self, filter: &ExecutionFilter) -> Result<Vec<String>> {
        let mut sql = Sql::new(
            self.dialect,
            "SELECT DISTINCT s.name AS name FROM series s \
             WHERE s.execution_id IN (SELECT e.id FROM executions e",
        );
        Self::push_conditions(&mut sql, filter);
        sql.push(") ORDER BY s.name");
        sql.query()
            .fetch_all(&self.pool)
            .await?
            .iter()
            .map(|r| Ok(r.try_get("name")?))
            .collect()
    }

    /// The values that the filtered executions' configurations hold at `path`.
    pub async fn setting_values(&self, filter: &ExecutionFilter, path: &str) -> Result<Vec<Value>> {
        let mut sql = Sql::new(
            self.dialect,
            "SELECT DISTINCT p.value AS value FROM job_params p WHERE p.path = ",
        );
        sql.bind(path)
            .push(" AND p.job_id IN (SELECT e.job_id FROM executions e");
        Self::push_conditions(&mut sql, filter);
        sql.push(") ORDER BY p.value");
        sql.query()
            .fetch_all(&self.pool)
            .await?
            .iter()
            .map(|r| json(&r.try_get::<String, _>("value")?))
            .collect()
    }

    /// One execution with its configuration and the series it holds.
    pub async fn execution(&self, id: ExecutionId) -> Result<ExecutionDetail> {
        let row = sqlx::query(&format!(
            "SELECT {EXECUTION_COLUMNS}, j.config FROM executions e JOIN jobs j ON j.id = e.job_id \
             WHERE e.id = $1"
        ))
        .bind(id.0)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::NotFound(format!("no execution {id}")))?;
        let series =
            sqlx::query("SELECT name, n FROM series WHERE execution_id = $1 ORDER BY name")
                .bind(id.0)
                .fetch_all(&self.pool)
                .await?
                .iter()
                .map(|r| {
                    Ok(SeriesInfo {
                        name: r.try_get("name")?,
                        points: r.try_get::<i64, _>("n")? as u64,
                    })
                })
                .collect::<Result<_>>()?;
        Ok(ExecutionDetail {
            execution: execution(&row)?,
            config: json(&row.try_get::<String, _>("config")?)?,
            series,
        })
    }

    /// One metric series of an execution, in order.
    pub async fn series(&self, execution: ExecutionId, name: &str) -> Result<Series> {
        let rows = sqlx::query(
            "SELECT idx, step, wall_time, value FROM points \
             WHERE execution_id = $1 AND name = $2 ORDER BY idx",
        )
        .bind(execution.0)
        .bind(name)
        .fetch_all(&self.pool)
        .await?;
        if rows.is_empty() {
            self.execution(execution).await?;
        }
        let mut series = Series {
            name: name.to_owned(),
            ..Series::default()
        };
        for row in rows {
            series.idx.push(row.try_get("idx")?);
            series.step.push(row.try_get("step")?);
            series.wall_time.push(row.try_get("wall_time")?);
            series.value.push(row.try_get("value")?);
        }
        Ok(series)
    }

    /// The run events of an execution, in order.
    pub async fn events(&self, execution: ExecutionId) -> Result<Vec<RunEvent>> {
        self.execution(execution).await?;
        sqlx::query("SELECT seq, body FROM events WHERE execution_id = $1 ORDER BY seq, pos")
            .bind(execution.0)
            .fetch_all(&self.pool)
            .await?
            .iter()
            .map(|r| {
                Ok(RunEvent {
                    seq: r.try_get("seq")?,
                    body: json(&r.try_get::<String, _>("body")?)?,
                })
            })
            .collect()
    }
}
