//! Ingest: a worker's batch of points and events, stored once however often it is sent, and
//! the point blocks that aggregations read.

use std::collections::BTreeMap;

use polab_api::{Batch, JobId};

use super::sql::{Arg, insert_rows};
use super::{Result, Store, StoreError};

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
        let execution = Self::leased_execution(&mut tx, job, batch.attempt).await?;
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
        insert_rows(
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
        // The blocks this batch touched, rebuilt from the points now held (so that a point sent
        // again counts once).
        let mut spans: BTreeMap<&str, (i64, i64)> = BTreeMap::new();
        for p in &batch.points {
            let span = spans.entry(&p.name).or_insert((p.idx, p.idx));
            *span = (span.0.min(p.idx), span.1.max(p.idx));
        }
        for (name, (first, last)) in spans {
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
            .bind(name)
            .bind(first / BLOCK * BLOCK)
            // The block's last position, which fits in an i64 even for the last block.
            .bind(last / BLOCK * BLOCK + (BLOCK - 1))
            .execute(&mut *tx)
            .await?;
        }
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
        Ok(true)
    }
}
