//! Ingest: a worker's batch of points and events, stored once however often it is sent, with
//! the point blocks that aggregations read and the summary of each series that searches read.

use std::collections::BTreeMap;

use polab_api::{Batch, ExecutionId, JobId, Point};

use sqlx::Row;

use super::sketch::{SKETCH_FROM, Sketch};
use super::sql::{Arg, Sql, insert_rows};
use super::{Result, Store, StoreError};
use crate::changes::Change;

/// Positions per row of `point_blocks` (also spelled out in its migration).
const BLOCK: i64 = 16;

impl Store {
    /// Stores a batch of metrics and events once; `false` when it had been stored before.
    pub async fn ingest(&self, job: JobId, batch: &Batch) -> Result<bool> {
        if let Some(p) = batch
            .points
            .iter()
            .find(|p| !p.value.is_finite() || !p.wall_time.is_finite())
        {
            return Err(StoreError::Invalid(format!(
                "point `{}` #{} is not finite (value {}, wall_time {})",
                p.name, p.idx, p.value, p.wall_time
            )));
        }
        if let Some(p) = batch.points.iter().find(|p| p.name.is_empty()) {
            return Err(StoreError::Invalid(format!("point #{} has no name", p.idx)));
        }
        if let Some(p) = batch.points.iter().find(|p| p.idx < 0) {
            return Err(StoreError::Invalid(format!(
                "point `{}` #{}: positions start at 0",
                p.name, p.idx
            )));
        }
        if batch.seq < 0 {
            return Err(StoreError::Invalid("batch numbers start at 0".into()));
        }
        let mut tx = self.pool.begin().await?;
        let (execution, experiment) = Self::leased_execution(&mut tx, job, batch.attempt).await?;
        let fresh = sqlx::query(
            "INSERT INTO batches (execution_id, seq) VALUES ($1, $2) ON CONFLICT DO NOTHING",
        )
        .bind(execution.0)
        .bind(batch.seq)
        .execute(&mut *tx)
        .await?
        .rows_affected()
            == 1;
        if !fresh {
            return Ok(false);
        }
        // A point already held (re-sent in another batch) keeps its first value.
        let stored = insert_rows(
            self.dialect,
            &mut tx,
            "INSERT INTO points (execution_id, name, idx, step, wall_time, value) VALUES ",
            " ON CONFLICT DO NOTHING",
            batch
                .points
                .iter()
                .map(|p| {
                    vec![
                        Arg::from(execution),
                        Arg::Text(p.name.clone()),
                        Arg::Int(p.idx),
                        Arg::Int(p.step),
                        Arg::Real(p.wall_time),
                        Arg::Real(p.value),
                    ]
                })
                .collect(),
        )
        .await?;
        let mut grown: BTreeMap<&str, Growth> = BTreeMap::new();
        for point in &batch.points {
            match grown.get_mut(point.name.as_str()) {
                Some(growth) => growth.add(point),
                None => {
                    grown.insert(&point.name, Growth::new(point));
                }
            }
        }
        // The blocks the new points fall in, rebuilt from the points now held.
        for (name, growth) in &grown {
            sqlx::query(&format!(
                "INSERT INTO point_blocks \
                 (execution_id, name, block, n, total, lo, hi, idx, step, wall_time) \
                 SELECT execution_id, name, idx / {BLOCK}, COUNT(*), SUM(value), MIN(value), \
                 MAX(value), MIN(idx), MIN(step), MIN(wall_time) FROM points \
                 WHERE execution_id = $1 AND name = $2 AND idx >= $3 AND idx <= $4 \
                 GROUP BY execution_id, name, idx / {BLOCK} \
                 ON CONFLICT (execution_id, name, block) DO UPDATE SET n = excluded.n, \
                 total = excluded.total, lo = excluded.lo, hi = excluded.hi, idx = excluded.idx, \
                 step = excluded.step, wall_time = excluded.wall_time"
            ))
            .bind(execution.0)
            .bind(*name)
            .bind(growth.first_idx / BLOCK * BLOCK)
            // The block's last position, which fits in an i64 even for the last block.
            .bind(growth.last.idx / BLOCK * BLOCK + (BLOCK - 1))
            .execute(&mut *tx)
            .await?;
        }
        let all_new = stored == batch.points.len() as u64;
        if all_new {
            // Every point is new (as nearly always): each series' summary grows by them.
            self.grow_series(&mut tx, execution, &grown).await?;
        } else {
            // Some were held already: the summaries are summed again from the blocks.
            for name in grown.keys() {
                Self::sum_series(&mut tx, execution, name).await?;
            }
        }
        self.sketch_long_series(&mut tx, execution, batch, &grown, all_new)
            .await?;
        insert_rows(
            self.dialect,
            &mut tx,
            "INSERT INTO events (execution_id, seq, pos, body) VALUES ",
            "",
            batch
                .events
                .iter()
                .enumerate()
                .map(|(k, e)| {
                    vec![
                        Arg::from(execution),
                        Arg::Int(batch.seq),
                        Arg::Int(k as i64),
                        Arg::Text(e.to_string()),
                    ]
                })
                .collect(),
        )
        .await?;
        tx.commit().await?;
        if stored > 0 {
            self.changes.publish(Change::Points {
                job,
                experiment,
                execution,
                names: grown.into_keys().map(str::to_owned).collect(),
            });
        }
        Ok(true)
    }

    /// Grows each series' summary row by points none of which it held. SET reads the row as it
    /// was.
    async fn grow_series(
        &self,
        tx: &mut sqlx::AnyConnection,
        execution: ExecutionId,
        grown: &BTreeMap<&str, Growth<'_>>,
    ) -> Result<()> {
        insert_rows(
            self.dialect,
            tx,
            "INSERT INTO series (execution_id, name, n, total, lo, hi, last_idx, last_step, \
             last_wall_time, last_value) VALUES ",
            " ON CONFLICT (execution_id, name) DO UPDATE SET n = series.n + excluded.n, \
             total = series.total + excluded.total, \
             lo = CASE WHEN excluded.lo < series.lo THEN excluded.lo ELSE series.lo END, \
             hi = CASE WHEN excluded.hi > series.hi THEN excluded.hi ELSE series.hi END, \
             last_idx = CASE WHEN excluded.last_idx > series.last_idx \
                 THEN excluded.last_idx ELSE series.last_idx END, \
             last_step = CASE WHEN excluded.last_idx > series.last_idx \
                 THEN excluded.last_step ELSE series.last_step END, \
             last_wall_time = CASE WHEN excluded.last_idx > series.last_idx \
                 THEN excluded.last_wall_time ELSE series.last_wall_time END, \
             last_value = CASE WHEN excluded.last_idx > series.last_idx \
                 THEN excluded.last_value ELSE series.last_value END",
            grown
                .iter()
                .map(|(name, g)| {
                    vec![
                        Arg::from(execution),
                        Arg::from(*name),
                        Arg::Int(g.n),
                        Arg::Real(g.total),
                        Arg::Real(g.lo),
                        Arg::Real(g.hi),
                        Arg::Int(g.last.idx),
                        Arg::Int(g.last.step),
                        Arg::Real(g.last.wall_time),
                        Arg::Real(g.last.value),
                    ]
                })
                .collect(),
        )
        .await?;
        Ok(())
    }

    /// Keeps the sketch of each long series that the batch grew: grown by the batch's points
    /// when all of them were new, else (and for a series that has just grown long) made from
    /// every point it holds.
    async fn sketch_long_series(
        &self,
        tx: &mut sqlx::AnyConnection,
        execution: ExecutionId,
        batch: &Batch,
        grown: &BTreeMap<&str, Growth<'_>>,
        all_new: bool,
    ) -> Result<()> {
        let mut sql = Sql::new(
            self.dialect,
            "SELECT s.name AS name, k.width AS width, k.cells AS cells FROM series s \
             LEFT JOIN series_sketches k ON k.execution_id = s.execution_id AND k.name = s.name \
             WHERE s.execution_id = ",
        );
        sql.bind(execution)
            .push(" AND s.n >= ")
            .bind(SKETCH_FROM)
            .push(" AND s.name IN (");
        for (k, name) in grown.keys().enumerate() {
            if k > 0 {
                sql.push(", ");
            }
            sql.bind(*name);
        }
        sql.push(")");
        for row in sql.query().fetch_all(&mut *tx).await? {
            let name: String = row.try_get("name")?;
            let sketch = match row.try_get::<Option<i64>, _>("width")? {
                Some(width) if all_new => {
                    let mut sketch = Sketch::decode(width, &row.try_get::<Vec<u8>, _>("cells")?)?;
                    for p in batch.points.iter().filter(|p| p.name == name) {
                        sketch.add(p.step, p.value);
                    }
                    sketch
                }
                _ => Self::sketch_of_points(tx, execution, &name).await?,
            };
            Self::store_sketch(tx, execution, &name, &sketch).await?;
        }
        Ok(())
    }

    /// Sketches the long series that have no sketch (those stored before sketches were kept);
    /// how many.
    pub(super) async fn sketch_unsketched(&self) -> Result<u64> {
        let series = sqlx::query(
            "SELECT s.execution_id AS execution_id, s.name AS name FROM series s \
             WHERE s.n >= $1 AND NOT EXISTS (SELECT 1 FROM series_sketches k \
                 WHERE k.execution_id = s.execution_id AND k.name = s.name)",
        )
        .bind(SKETCH_FROM)
        .fetch_all(&self.pool)
        .await?;
        for row in &series {
            let execution = ExecutionId(row.try_get("execution_id")?);
            let name: String = row.try_get("name")?;
            let mut tx = self.pool.begin().await?;
            let sketch = Self::sketch_of_points(&mut tx, execution, &name).await?;
            Self::store_sketch(&mut tx, execution, &name, &sketch).await?;
            tx.commit().await?;
        }
        Ok(series.len() as u64)
    }

    async fn sketch_of_points(
        tx: &mut sqlx::AnyConnection,
        execution: ExecutionId,
        name: &str,
    ) -> Result<Sketch> {
        let mut sketch = Sketch::default();
        for row in
            sqlx::query("SELECT step, value FROM points WHERE execution_id = $1 AND name = $2")
                .bind(execution.0)
                .bind(name)
                .fetch_all(&mut *tx)
                .await?
        {
            sketch.add(row.try_get("step")?, row.try_get("value")?);
        }
        Ok(sketch)
    }

    async fn store_sketch(
        tx: &mut sqlx::AnyConnection,
        execution: ExecutionId,
        name: &str,
        sketch: &Sketch,
    ) -> Result<()> {
        sqlx::query(
            "INSERT INTO series_sketches (execution_id, name, width, cells) \
             VALUES ($1, $2, $3, $4) ON CONFLICT (execution_id, name) \
             DO UPDATE SET width = excluded.width, cells = excluded.cells",
        )
        .bind(execution.0)
        .bind(name)
        .bind(sketch.width)
        .bind(sketch.encode())
        .execute(tx)
        .await?;
        Ok(())
    }

    /// Sums a series' summary row again from its blocks and its last point (as migration 0005
    /// first did for every series).
    async fn sum_series(
        tx: &mut sqlx::AnyConnection,
        execution: ExecutionId,
        name: &str,
    ) -> Result<()> {
        sqlx::query(
            "INSERT INTO series (execution_id, name, n, total, lo, hi, last_idx, last_step, \
             last_wall_time, last_value) \
             SELECT b.execution_id, b.name, SUM(b.n), SUM(b.total), MIN(b.lo), MAX(b.hi), l.idx, \
             l.step, l.wall_time, l.value FROM point_blocks b \
             JOIN points l ON l.execution_id = b.execution_id AND l.name = b.name \
                 AND l.idx = (SELECT MAX(q.idx) FROM points q \
                              WHERE q.execution_id = b.execution_id AND q.name = b.name) \
             WHERE b.execution_id = $1 AND b.name = $2 \
             GROUP BY b.execution_id, b.name, l.idx, l.step, l.wall_time, l.value \
             ON CONFLICT (execution_id, name) DO UPDATE SET n = excluded.n, \
             total = excluded.total, lo = excluded.lo, hi = excluded.hi, \
             last_idx = excluded.last_idx, last_step = excluded.last_step, \
             last_wall_time = excluded.last_wall_time, last_value = excluded.last_value",
        )
        .bind(execution.0)
        .bind(name)
        .execute(tx)
        .await?;
        Ok(())
    }
}

/// What a batch adds to one series: the count, sum and extremes of its points, the first
/// position and the last point.
struct Growth<'a> {
    n: i64,
    total: f64,
    lo: f64,
    hi: f64,
    first_idx: i64,
    last: &'a Point,
}

impl<'a> Growth<'a> {
    fn new(point: &'a Point) -> Self {
        Self {
            n: 1,
            total: point.value,
            lo: point.value,
            hi: point.value,
            first_idx: point.idx,
            last: point,
        }
    }

    fn add(&mut self, point: &'a Point) {
        self.n += 1;
        self.total += point.value;
        self.lo = self.lo.min(point.value);
        self.hi = self.hi.max(point.value);
        self.first_idx = self.first_idx.min(point.idx);
        if point.idx > self.last.idx {
            self.last = point;
        }
    }
}
