//! `polab bench ingest`: metric points the server ingests per second over HTTP, as workers
//! upload them, and the time to read them back as a series, an aggregate and a chart.

use std::future::Future;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use polab_api::{Client, ExecutionFilter, Role};
use polab_server::artifacts::Artifacts;
use polab_server::{Settings, Store};
use serde_json::json;
use tokio::sync::watch;

use crate::platform::{runtime, start_server};

/// `polab bench ingest`.
#[derive(Debug, clap::Args)]
pub struct IngestArgs {
    /// The store to measure; a fresh SQLite file in a temporary directory when absent. Use an
    /// empty database: the benchmark submits its own experiment.
    #[arg(long)]
    database_url: Option<String>,
    /// Points each worker uploads.
    #[arg(long, default_value_t = 100_000)]
    points: usize,
    /// Points per batch.
    #[arg(long, default_value_t = 2000)]
    batch: usize,
    /// Workers uploading at once, each for its own job.
    #[arg(long, default_value_t = 4)]
    workers: usize,
}

/// How many times each read is timed.
const READS: usize = 5;

/// The times of [`READS`] runs of one request, in milliseconds.
pub(super) struct Timing {
    median: f64,
    min: f64,
}

impl Timing {
    /// `DATABASE: WHAT over HTTP in M ms (median of 5; min N ms)`, the minimum only `with_min`.
    pub(super) fn print(&self, database: &str, what: &str, with_min: bool) {
        let min = if with_min {
            format!("; min {:.1} ms", self.min)
        } else {
            String::new()
        };
        outln!(
            "{database}: {what} over HTTP in {:.1} ms (median of {READS}{min})",
            self.median
        );
    }
}

/// Times [`READS`] runs of `request` (the time to its answer only); an answer that `complete`
/// refuses is the error `short`.
pub(super) async fn time_reads<T, E, F>(
    mut request: impl FnMut() -> F,
    complete: impl Fn(&T) -> bool,
    short: &str,
) -> anyhow::Result<Timing>
where
    F: Future<Output = Result<T, E>>,
    E: std::error::Error + Send + Sync + 'static,
{
    let mut times = Vec::with_capacity(READS);
    for _ in 0..READS {
        let started = Instant::now();
        let answer = request().await?;
        times.push(started.elapsed().as_secs_f64() * 1e3);
        anyhow::ensure!(complete(&answer), "{short}");
    }
    times.sort_by(f64::total_cmp);
    Ok(Timing {
        median: times[READS / 2],
        min: times[0],
    })
}

/// Uploads `points` points per worker over HTTP, as workers do, and reads one series back.
pub fn run(args: IngestArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.points > 0 && args.batch > 0 && args.workers > 0,
        "sizes must be positive"
    );
    let dir = tempfile_dir()?;
    let url = args
        .database_url
        .clone()
        .unwrap_or_else(|| format!("sqlite://{}", dir.join("bench.db").display()));
    runtime()?.block_on(async {
        let store = Store::connect(&url).await?;
        let (_stop_tx, stop) = watch::channel(false);
        let artifacts = Artifacts::open("memory://").await?;
        let bind = "127.0.0.1:0".parse()?;
        let (addr, _server) =
            start_server(store.clone(), artifacts, bind, Settings::default(), stop).await?;
        let base = format!("http://{addr}");
        let token = |role| {
            let store = store.clone();
            async move { polab_server::create_token(&store, role, "bench").await.map(|t| t.token) }
        };
        let submitter = Client::new(&base, Some(token(Role::Submitter).await?));
        let worker = Client::new(&base, Some(token(Role::Worker).await?));
        let seeds: Vec<u64> = (0..args.workers as u64).collect();
        submitter
            .submit(&serde_json::from_value(json!({
                "name": "ingest benchmark", "config": {"env": "POCanon16-v0"}, "seeds": seeds,
            }))?)
            .await?;
        let mut claims = Vec::new();
        for w in 0..args.workers {
            let request = polab_api::ClaimRequest {
                worker: format!("bench-{w}"),
                version: polab_runner::VERSION.into(),
                image: None,
                commands: false,
            };
            claims.push(
                worker
                    .claim(&request)
                    .await?
                    .claim
                    .context("a job to upload to")?,
            );
        }
        let started = Instant::now();
        let mut uploads = tokio::task::JoinSet::new();
        for claim in &claims {
            let (client, claim, points, batch) =
                (worker.clone(), claim.clone(), args.points, args.batch);
            uploads.spawn(async move {
                for (seq, chunk) in (0..points).collect::<Vec<_>>().chunks(batch).enumerate() {
                    let batch = polab_api::Batch {
                        attempt: claim.attempt,
                        seq: seq as i64,
                        points: chunk
                            .iter()
                            .map(|&i| polab_api::Point {
                                name: "bench/value".into(),
                                idx: i as i64,
                                step: i as i64,
                                wall_time: i as f64 * 1e-3,
                                value: (i as f64).sin(),
                            })
                            .collect(),
                        events: Vec::new(),
                    };
                    client.upload(claim.job_id, &batch).await?;
                }
                Ok::<_, anyhow::Error>(())
            });
        }
        while let Some(done) = uploads.join_next().await {
            done??;
        }
        let seconds = started.elapsed().as_secs_f64();
        let total = args.points * args.workers;
        let database = store.dialect().name();
        outln!(
            "{database}: {total} points from {} workers in batches of {}: {seconds:.2} s, {:.0} points/s",
            args.workers,
            args.batch,
            total as f64 / seconds
        );
        time_reads(
            || worker.series(claims[0].execution_id, "bench/value"),
            |series| series.value.len() == args.points,
            "the series came back short",
        )
        .await?
        .print(database, &format!("the full series of {} points read back", args.points), true);
        // What a chart asks: every execution's series, seeds collapsed, bucketed in the store.
        let every_execution = ExecutionFilter::default();
        let chart = polab_api::Aggregation {
            metric: "bench/value".into(),
            x: polab_api::XAxis::Step,
            group_by: None,
            buckets: Some(500),
        };
        let aggregated = format!(
            "{} executions x {} points aggregated into 500 buckets",
            args.workers, args.points
        );
        time_reads(
            || worker.aggregate(&every_execution, &chart),
            |groups| groups.len() == 1 && groups[0].count[0] == args.workers as u64,
            "a short aggregate",
        )
        .await?
        .print(database, &aggregated, false);
        // What the web page shows: the same, drawn as an SVG chart by the server.
        let svg = polab_api::Chart {
            aggregation: chart,
            style: polab_api::ChartStyle::default(),
        };
        time_reads(
            || worker.chart(&every_execution, &svg, polab_api::Format::Svg),
            |drawn| drawn.starts_with("<svg"),
            "not an SVG",
        )
        .await?
        .print(database, "the SVG chart of it", true);
        Ok(())
    })
}

pub(super) fn tempfile_dir() -> anyhow::Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("polab-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}
