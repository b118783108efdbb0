//! Aggregation: a metric's mean, std and extremes per group and x, in the database, or over
//! the sketches of long series (bucketed here); and the per-execution figures of summary
//! tables.

use std::collections::BTreeMap;

use polab_api::ExecutionFilter;
use serde_json::{Map, Value};
use sqlx::Row;

use super::sketch::{Cell, Sketch};
use super::sql::Sql;
use super::{Result, Store, StoreError, json};

/// A group of executions and each one's summary figures, by name (see [`Store::summaries`]).
#[derive(Debug, Clone, PartialEq)]
pub struct GroupFigures {
    /// The group's values of the group-by paths.
    pub key: Map<String, Value>,
    /// Each execution's figures.
    pub runs: Vec<BTreeMap<String, f64>>,
}

/// A downsampled aggregation reads blocks instead of points once each bucket holds this many
/// blocks of an execution on average: a block then lands in the bucket where it starts, so a
/// point sits at most one block, a quarter of a bucket or less, from its own bucket.
const BLOCKS_PER_BUCKET: i64 = 4;

/// One execution's share of one bucket: the (partial) counts and sums of the cells in it, their
/// extremes and the first step there.
#[derive(Debug, Clone, Copy)]
struct Bucket {
    n: f64,
    total: f64,
    lo: f64,
    hi: f64,
    first: i64,
}

impl Default for Bucket {
    fn default() -> Self {
        Self {
            n: 0.0,
            total: 0.0,
            lo: f64::INFINITY,
            hi: f64::NEG_INFINITY,
            first: i64::MAX,
        }
    }
}

impl Bucket {
    fn add(&mut self, cell: &Cell, share: f64, first: i64) {
        self.n += share * cell.n;
        self.total += share * cell.total;
        self.lo = self.lo.min(cell.lo);
        self.hi = self.hi.max(cell.hi);
        self.first = self.first.min(first);
    }
}

/// One bucket over a group's executions: the sum and sum of squares of their means there, how
/// many, their extremes and the first step.
#[derive(Debug, Clone, Copy)]
struct Across {
    n: u64,
    sum: f64,
    sq: f64,
    lo: f64,
    hi: f64,
    first: i64,
}

impl Default for Across {
    fn default() -> Self {
        Self {
            n: 0,
            sum: 0.0,
            sq: 0.0,
            lo: f64::INFINITY,
            hi: f64::NEG_INFINITY,
            first: i64::MAX,
        }
    }
}

impl Across {
    fn add(&mut self, run: &Bucket) {
        let mean = run.total / run.n;
        self.n += 1;
        self.sum += mean;
        self.sq += mean * mean;
        self.lo = self.lo.min(run.lo);
        self.hi = self.hi.max(run.hi);
        self.first = self.first.min(run.first);
    }
}

/// The order of groups: by their values path by path, numbers by value (5 before 10), null
/// first.
fn key_order(a: &Map<String, Value>, b: &Map<String, Value>) -> std::cmp::Ordering {
    let rank = |v: &Value| match v {
        Value::Null => (0, None, String::new()),
        Value::Number(n) => (1, n.as_f64(), String::new()),
        Value::String(s) => (2, None, s.clone()),
        other => (3, None, other.to_string()),
    };
    a.values()
        .zip(b.values())
        .fold(std::cmp::Ordering::Equal, |order, (x, y)| {
            order.then_with(|| {
                let ((kx, nx, sx), (ky, ny, sy)) = (rank(x), rank(y));
                kx.cmp(&ky)
                    .then(nx.unwrap_or(0.0).total_cmp(&ny.unwrap_or(0.0)))
                    .then(sx.cmp(&sy))
            })
        })
}

/// A group's key from its JSON array of values (see `grouped_selection`).
fn group_key(group_by: &[String], grp: &str) -> Result<Map<String, Value>> {
    let values: Vec<Value> = json(grp)?;
    Ok(group_by.iter().cloned().zip(values).collect())
}

impl Store {
    /// A metric aggregated over the filtered executions, per group and x, in the database:
    /// each execution's points are averaged per x (or per bucket of x), then mean, sample
    /// std, min, max and count are taken over the group's executions.
    pub async fn aggregate(
        &self,
        filter: &ExecutionFilter,
        aggregation: &polab_api::Aggregation,
    ) -> Result<Vec<polab_api::GroupSeries>> {
        use polab_api::XAxis;
        let group_by = match &aggregation.group_by {
            Some(paths) => paths.clone(),
            None => self.varying_settings(filter).await?,
        };
        if let (XAxis::Step, Some(buckets @ 1..)) = (aggregation.x, aggregation.buckets)
            && let Some(groups) = self
                .aggregate_sketched(filter, &group_by, &aggregation.metric, buckets)
                .await?
        {
            return Ok(groups);
        }
        let mut sql = self.grouped_selection(filter, &group_by);
        let use_blocks = match aggregation.buckets {
            None => false,
            Some(0) => return Err(StoreError::Invalid("`buckets` must be at least 1".into())),
            Some(buckets) => {
                let (blocks, runs) = self.block_count(filter, &aggregation.metric).await?;
                blocks >= runs * buckets as i64 * BLOCKS_PER_BUCKET
            }
        };
        // `raw`: one row per point, or per block of points, with its x, count, sum and extremes.
        // SQLite takes a CROSS JOIN's tables in the order written: the chosen executions, then
        // their rows, rather than every row of the store probed against the choice.
        if use_blocks {
            let x = match aggregation.x {
                XAxis::Step => "b.step",
                XAxis::Index => "b.idx",
                XAxis::WallTime => "b.wall_time",
                XAxis::Episode => {
                    "CAST(SUM(b.n) OVER (PARTITION BY b.execution_id ORDER BY b.block) - b.n AS BIGINT)"
                }
            };
            sql.push(", raw AS (SELECT sel.grp AS grp, b.execution_id AS eid, ")
                .push(x)
                .push(
                    " AS x, b.n AS n, b.total AS total, b.lo AS lo, b.hi AS hi \
                       FROM sel CROSS JOIN point_blocks b \
                       WHERE b.execution_id = sel.eid AND b.name = ",
                );
        } else {
            let x = match aggregation.x {
                XAxis::Step => "p.step",
                XAxis::Index => "p.idx",
                XAxis::WallTime => "p.wall_time",
                XAxis::Episode => {
                    "ROW_NUMBER() OVER (PARTITION BY p.execution_id ORDER BY p.idx) - 1"
                }
            };
            sql.push(", raw AS (SELECT sel.grp AS grp, p.execution_id AS eid, ")
                .push(x)
                .push(
                    " AS x, 1 AS n, p.value AS total, p.value AS lo, p.value AS hi \
                       FROM sel CROSS JOIN points p \
                       WHERE p.execution_id = sel.eid AND p.name = ",
                );
        }
        sql.bind(aggregation.metric.as_str()).push(")");
        let x = match aggregation.buckets {
            None => "x".to_owned(),
            Some(buckets) => {
                // Equal buckets over [0, max x]; a hair wider than max / buckets so that the
                // largest x falls in the last bucket, not one past it.
                let width = format!(
                    "(SELECT CASE WHEN MAX(x) > 0 \
                     THEN CAST(MAX(x) AS DOUBLE PRECISION) * 1.000001 / {buckets} ELSE 1.0 END FROM raw)"
                );
                self.dialect.bucket("x", &width)
            }
        };
        sql.push(&format!(
            ", per_run AS (SELECT grp, eid, {x} AS bx, MIN(x) AS x0, SUM(total) / SUM(n) AS mean, \
             MIN(lo) AS lo, MAX(hi) AS hi FROM raw GROUP BY grp, eid, bx) \
             SELECT grp, CAST(MIN(x0) AS DOUBLE PRECISION) AS x, AVG(mean) AS mean, \
             SUM(mean * mean) AS sq, MIN(lo) AS lo, MAX(hi) AS hi, COUNT(*) AS n \
             FROM per_run GROUP BY grp, bx ORDER BY grp, bx"
        ));
        let mut groups: Vec<polab_api::GroupSeries> = Vec::new();
        let mut last_key = None;
        for row in sql.query().fetch_all(&self.pool).await? {
            let grp: String = row.try_get("grp")?;
            if last_key.as_ref() != Some(&grp) {
                groups.push(polab_api::GroupSeries {
                    key: group_key(&group_by, &grp)?,
                    ..Default::default()
                });
                last_key = Some(grp);
            }
            let g = groups
                .last_mut()
                .ok_or_else(|| StoreError::Corrupt("no group".into()))?;
            let n = row.try_get::<i64, _>("n")? as u64;
            let mean: f64 = row.try_get("mean")?;
            let sq: f64 = row.try_get("sq")?;
            let var = if n > 1 {
                ((sq - n as f64 * mean * mean) / (n - 1) as f64).max(0.0)
            } else {
                0.0
            };
            g.x.push(row.try_get("x")?);
            g.mean.push(mean);
            g.std.push(var.sqrt());
            g.min.push(row.try_get("lo")?);
            g.max.push(row.try_get("hi")?);
            g.count.push(n);
            g.executions = g.executions.max(n);
        }
        groups.sort_by(|a, b| key_order(&a.key, &b.key));
        Ok(groups)
    }

    /// The aggregation of `metric` over steps in `buckets` buckets from the sketches of the
    /// long series (and the points of the short ones), bucketed here (see [`super::sketch`]);
    /// `None` when no selected execution's series is sketched, or when a sketch's cells are
    /// wider than a bucket.
    async fn aggregate_sketched(
        &self,
        filter: &ExecutionFilter,
        group_by: &[String],
        metric: &str,
        buckets: u64,
    ) -> Result<Option<Vec<polab_api::GroupSeries>>> {
        let mut sql = self.grouped_selection(filter, group_by);
        sql.push(
            " SELECT sel.grp AS grp, sel.eid AS eid, k.width AS width, k.cells AS cells \
             FROM sel CROSS JOIN series_sketches k WHERE k.execution_id = sel.eid AND k.name = ",
        )
        .bind(metric);
        let mut runs: BTreeMap<(String, i64), Vec<Cell>> = BTreeMap::new();
        let mut widest = 0;
        for row in sql.query().fetch_all(&self.pool).await? {
            let sketch =
                Sketch::decode(row.try_get("width")?, &row.try_get::<Vec<u8>, _>("cells")?)?;
            widest = widest.max(sketch.width);
            runs.insert(
                (row.try_get("grp")?, row.try_get("eid")?),
                sketch.cells.into_iter().flatten().collect(),
            );
        }
        if runs.is_empty() {
            return Ok(None);
        }
        let mut sql = self.grouped_selection(filter, group_by);
        // The executions without a sketch first, then their points (in that order: see
        // `aggregate`).
        sql.push(
            ", short AS (SELECT grp, eid FROM sel WHERE NOT EXISTS (SELECT 1 \
             FROM series_sketches k WHERE k.execution_id = sel.eid AND k.name = ",
        )
        .bind(metric)
        .push(
            ")) SELECT short.grp AS grp, short.eid AS eid, p.step AS step, p.value AS value \
             FROM short CROSS JOIN points p WHERE p.execution_id = short.eid AND p.name = ",
        )
        .bind(metric);
        for row in sql.query().fetch_all(&self.pool).await? {
            let step = row.try_get::<i64, _>("step")?.max(0);
            runs.entry((row.try_get("grp")?, row.try_get("eid")?))
                .or_default()
                .push(Cell::of(step, row.try_get("value")?));
        }
        // Equal buckets over [0, max step], as the database's path makes them.
        let end = runs.values().flatten().map(|c| c.last).max().unwrap_or(0);
        let width = if end > 0 {
            end as f64 * 1.000001 / buckets as f64
        } else {
            1.0
        };
        if widest as f64 > width {
            return Ok(None);
        }
        // Per group and bucket, over its executions: their means there, extremes and first step.
        let buckets = buckets as usize;
        let mut groups: BTreeMap<String, Vec<Across>> = BTreeMap::new();
        let mut run = vec![Bucket::default(); buckets];
        for ((grp, _), cells) in runs {
            run.fill(Bucket::default());
            for cell in cells {
                let bucket = |step: i64| ((step as f64 / width) as usize).min(buckets - 1);
                let (b0, b1) = (bucket(cell.first), bucket(cell.last));
                let span = (cell.last - cell.first) as f64;
                for (b, share) in run.iter_mut().enumerate().take(b1 + 1).skip(b0) {
                    let from = (b as f64 * width).max(cell.first as f64);
                    let to = ((b + 1) as f64 * width).min(cell.last as f64);
                    let part = if b0 == b1 {
                        1.0
                    } else {
                        ((to - from) / span).max(0.0)
                    };
                    share.add(&cell, part, from.ceil() as i64);
                }
            }
            let across = groups
                .entry(grp)
                .or_insert_with(|| vec![Across::default(); buckets]);
            for (a, r) in across.iter_mut().zip(&run).filter(|(_, r)| r.n > 0.0) {
                a.add(r);
            }
        }
        let mut series = Vec::with_capacity(groups.len());
        for (grp, buckets) in groups {
            let mut g = polab_api::GroupSeries {
                key: group_key(group_by, &grp)?,
                ..Default::default()
            };
            for a in buckets.iter().filter(|a| a.n > 0) {
                let n = a.n as f64;
                let mean = a.sum / n;
                // As the database's path: the sample variance from the sums.
                let var = if a.n > 1 {
                    ((a.sq - n * mean * mean) / (n - 1.0)).max(0.0)
                } else {
                    0.0
                };
                g.x.push(a.first as f64);
                g.mean.push(mean);
                g.std.push(var.sqrt());
                g.min.push(a.lo);
                g.max.push(a.hi);
                g.count.push(a.n);
                g.executions = g.executions.max(a.n);
            }
            series.push(g);
        }
        series.sort_by(|a, b| key_order(&a.key, &b.key));
        Ok(Some(series))
    }

    /// `WITH sel AS (...)`: the filtered executions (`eid`) with their group's key (`grp`), a
    /// JSON array of their canonical values of the `group_by` paths.
    fn grouped_selection(&self, filter: &ExecutionFilter, group_by: &[String]) -> Sql {
        let mut sql = Sql::new(self.dialect, "WITH sel AS (SELECT e.id AS eid, ");
        if group_by.is_empty() {
            sql.push("'[]'");
        } else {
            sql.push("'[' || ");
            for (k, path) in group_by.iter().enumerate() {
                if k > 0 {
                    sql.push(" || ',' || ");
                }
                sql.push("COALESCE((SELECT jp.value FROM job_params jp WHERE jp.job_id = e.job_id AND jp.path = ")
                    .bind(path.as_str())
                    .push("), 'null')");
            }
            sql.push(" || ']'");
        }
        sql.push(" AS grp FROM executions e");
        Self::push_conditions(&mut sql, filter);
        sql.push(")");
        sql
    }

    /// The figures of a summary table for each filtered execution, by group: the last point
    /// of each of `last`, the mean over the run of each of `mean` (keyed `NAME` both), and
    /// `wall_time`, the wall time of the last point of `last[0]`. Groups come in key order.
    pub async fn summaries(
        &self,
        filter: &ExecutionFilter,
        group_by: &[String],
        last: &[&str],
        mean: &[&str],
    ) -> Result<Vec<GroupFigures>> {
        let names = |sql: &mut Sql, column: &str, names: &[&str]| {
            sql.push(&format!(" AND {column} IN ("));
            for (k, name) in names.iter().enumerate() {
                if k > 0 {
                    sql.push(", ");
                }
                sql.bind(*name);
            }
            sql.push(")");
        };
        // Every execution of the selection has a row, so that one with no figures still counts.
        let mut sql = self.grouped_selection(filter, group_by);
        sql.push(
            " SELECT sel.grp AS grp, sel.eid AS eid, s.name AS name, s.last_value AS value, \
                  s.last_wall_time AS wall_time FROM sel LEFT JOIN series s ON s.execution_id = sel.eid",
        );
        names(&mut sql, "s.name", last);
        sql.push(
            " UNION ALL SELECT sel.grp, sel.eid, s.name, s.total / s.n, 0.0 \
                  FROM sel CROSS JOIN series s WHERE s.execution_id = sel.eid",
        );
        names(&mut sql, "s.name", mean);
        sql.push(" ORDER BY 1, 2");
        let mut groups: Vec<GroupFigures> = Vec::new();
        let mut last_seen: Option<(String, i64)> = None;
        let mut last_group: Option<String> = None;
        for row in sql.query().fetch_all(&self.pool).await? {
            let grp: String = row.try_get("grp")?;
            let eid: i64 = row.try_get("eid")?;
            if last_group.as_ref() != Some(&grp) {
                groups.push(GroupFigures {
                    key: group_key(group_by, &grp)?,
                    runs: Vec::new(),
                });
                last_group = Some(grp.clone());
            }
            let runs = &mut groups
                .last_mut()
                .ok_or_else(|| StoreError::Corrupt("no group".into()))?
                .runs;
            if last_seen != Some((grp.clone(), eid)) {
                runs.push(BTreeMap::new());
                last_seen = Some((grp, eid));
            }
            let figures = runs
                .last_mut()
                .ok_or_else(|| StoreError::Corrupt("no execution".into()))?;
            let Some(name) = row.try_get::<Option<String>, _>("name")? else {
                continue;
            };
            if name == last[0] {
                figures.insert("wall_time".into(), row.try_get("wall_time")?);
            }
            figures.insert(name, row.try_get("value")?);
        }
        groups.sort_by(|a, b| key_order(&a.key, &b.key));
        Ok(groups)
    }

    /// The blocks of `metric` that the filtered executions hold, and how many executions hold
    /// any.
    async fn block_count(&self, filter: &ExecutionFilter, metric: &str) -> Result<(i64, i64)> {
        let mut sql = Sql::new(
            self.dialect,
            "SELECT COUNT(*) AS blocks, COUNT(DISTINCT b.execution_id) AS runs \
             FROM point_blocks b WHERE b.name = ",
        );
        sql.bind(metric)
            .push(" AND b.execution_id IN (SELECT e.id FROM executions e");
        Self::push_conditions(&mut sql, filter);
        let row = sql.push(")").query().fetch_one(&self.pool).await?;
        Ok((row.try_get("blocks")?, row.try_get("runs")?))
    }
}
