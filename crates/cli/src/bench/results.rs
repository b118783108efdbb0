//! `polab bench results`: the results service at a fleet's scale. Thousands of executions, each
//! with 20 settings and a long series, stored straight into the store; then the reads the web
//! page and a researcher make, timed over HTTP: the executions list filtered by a setting and
//! sorted by a final metric, paged; filtered by a metric; the metric names; the aggregated chart
//! of every execution in 10 groups; the summary table.

use std::time::{Duration, Instant};

use anyhow::Context;
use polab_api::{
    Aggregation, Batch, ClaimRequest, Client, ExecutionFilter, Finish, MetricSpec, Outcome, Point,
    Role, TableRequest, XAxis,
};
use polab_server::artifacts::Artifacts;
use polab_server::{Settings, Store};
use serde_json::{Value, json};
use tokio::sync::watch;

use super::ingest::{tempfile_dir, time_reads};
use crate::platform::{runtime, start_server};

/// `polab bench results`.
#[derive(Debug, clap::Args)]
pub struct ResultsArgs {
    /// The store to measure; a fresh SQLite file in a temporary directory when absent. An
    /// empty database is filled; one that this benchmark filled before, at the same sizes, is
    /// measured again as it is.
    #[arg(long)]
    database_url: Option<String>,
    /// Executions (a multiple of 10: ten groups of seeds).
    #[arg(long, default_value_t = 1000)]
    executions: usize,
    /// Points of each execution's long series (`episode/return`).
    #[arg(long, default_value_t = 10_000)]
    points: usize,
}

/// The settings besides the group (`p00`) and the seed: 19 of them, so that each job has 20.
const FIXED_SETTINGS: usize = 19;
const GROUPS: usize = 10;
/// Points per stored batch, as a worker sends them.
const BATCH: usize = 10_000;
const SERIES: &str = "episode/return";

/// An execution's final test return: its group, then its seed, decide the order.
fn final_return(group: i64, seed: i64) -> f64 {
    group as f64 * 10.0 + seed as f64 * 0.01
}

/// Its final test cost: spread over [0, 50) across seeds.
fn final_cost(seed: i64) -> f64 {
    ((seed * 7) % 50) as f64
}

pub fn run(args: ResultsArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.executions >= GROUPS && args.executions.is_multiple_of(GROUPS) && args.points > 0,
        "--executions must be a positive multiple of {GROUPS}, --points positive"
    );
    let dir = tempfile_dir()?;
    let url = args
        .database_url
        .clone()
        .unwrap_or_else(|| format!("sqlite://{}", dir.join("results.db").display()));
    runtime()?.block_on(async {
        let store = Store::connect(&url).await?;
        let database = store.dialect().name();
        let name = format!("results benchmark: {} x {}", args.executions, args.points);
        let seeds = args.executions / GROUPS;
        let held = store.experiments().await?;
        match held.as_slice() {
            [] => {
                let started = Instant::now();
                load(&store, &args, &name).await?;
                outln!(
                    "{database}: {} executions x {} points of {SERIES} (20 settings each) stored in {:.1} s",
                    args.executions,
                    args.points,
                    started.elapsed().as_secs_f64()
                );
            }
            [x] if x.name == name && x.jobs.succeeded == args.executions as u64 => {
                outln!("{database}: measuring the {name} stored before");
            }
            _ => anyhow::bail!(
                "the database holds other experiments: use an empty one, or one this benchmark \
                 filled at these sizes"
            ),
        }

        let (_stop_tx, stop) = watch::channel(false);
        let artifacts = Artifacts::open("memory://").await?;
        let bind = "127.0.0.1:0".parse()?;
        let (addr, _server) =
            start_server(store.clone(), artifacts, bind, Settings::default(), stop).await?;
        let token = polab_server::create_token(&store, Role::Worker, "bench").await?;
        let client = Client::new(&format!("http://{addr}"), Some(token.token));

        let columns: Vec<MetricSpec> = ["final/test/return", "final/test/cost"]
            .iter()
            .map(|c| c.parse().map_err(anyhow::Error::msg))
            .collect::<anyhow::Result<_>>()?;
        let best = |filter: ExecutionFilter| ExecutionFilter {
            sort: Some("-metric.final/test/return".into()),
            limit: Some(50),
            columns: columns.clone(),
            ..filter
        };
        let group = |g: i64| ExecutionFilter {
            params: vec![("p00".into(), json!(g))],
            ..Default::default()
        };
        let top = seeds as i64 - 1;
        let first_return = |page: &polab_api::Page<polab_api::Execution>| {
            page.items.first().and_then(|e| e.metrics["final/test/return"])
        };
        let in_group = best(group(3));
        time_reads(
            || client.executions(&in_group),
            |page| first_return(page) == Some(final_return(3, top)) && page.items.len() == 50.min(seeds),
            "the best of group 3 is not first",
        )
        .await?
        .print(database, "the 50 best of one group of settings by final test return", true);
        let overall = best(ExecutionFilter::default());
        time_reads(
            || client.executions(&overall),
            |page| first_return(page) == Some(final_return(9, top)),
            "the best execution is not first",
        )
        .await?
        .print(database, "the 50 best of all by final test return", true);
        let second = ExecutionFilter {
            offset: Some(50),
            ..overall.clone()
        };
        time_reads(
            || client.executions(&second),
            |page| page.total == args.executions as u64,
            "a short second page",
        )
        .await?
        .print(database, "their second page", true);
        let costly = best(ExecutionFilter {
            metrics: vec![
                "metric.final/test/cost>40"
                    .parse()
                    .map_err(anyhow::Error::msg)?,
            ],
            ..Default::default()
        });
        let expected = (0..seeds as i64).filter(|s| final_cost(*s) > 40.0).count() * GROUPS;
        time_reads(
            || client.executions(&costly),
            |page| page.total == expected as u64,
            "the wrong executions exceed the cost",
        )
        .await?
        .print(database, "the 50 best of those whose final cost exceeds 40", true);
        let page_load = ExecutionFilter {
            limit: Some(50),
            ..Default::default()
        };
        time_reads(
            || async {
                let page = client.executions(&page_load).await?;
                let names = client.metrics(&ExecutionFilter::default()).await?;
                Ok::<_, polab_api::ClientError>((page, names))
            },
            |(page, names)| page.items.len() == 50 && names.len() == 3,
            "the page's first load is short",
        )
        .await?
        .print(database, "the executions page's first load (newest 50, metric names)", true);

        let everything = ExecutionFilter::default();
        let chart = Aggregation {
            metric: SERIES.into(),
            x: XAxis::Step,
            group_by: Some(vec!["p00".into()]),
            buckets: Some(500),
        };
        time_reads(
            || client.aggregate(&everything, &chart),
            |groups| groups.len() == GROUPS && groups[0].count[0] == seeds as u64,
            "a short aggregate",
        )
        .await?
        .print(
            database,
            &format!("{SERIES} of all in {GROUPS} groups, 500 buckets"),
            true,
        );
        let one_group = group(3);
        time_reads(
            || client.aggregate(&one_group, &chart),
            |groups| groups.len() == 1 && groups[0].count[0] == seeds as u64,
            "a short aggregate",
        )
        .await?
        .print(database, &format!("{SERIES} of one group, 500 buckets"), true);
        let table = TableRequest {
            group_by: Some(vec!["p00".into()]),
            baseline: Vec::new(),
        };
        time_reads(
            || client.table(&everything, &table),
            |t| t.rows.len() == GROUPS,
            "a short table",
        )
        .await?
        .print(database, &format!("the summary table of all in {GROUPS} groups"), true);
        Ok(())
    })
}

/// Stores the executions: one experiment whose grid is the group (`p00`) by seeds, every job
/// claimed, its points ingested batch by batch as a worker sends them, and finished.
async fn load(store: &Store, args: &ResultsArgs, name: &str) -> anyhow::Result<()> {
    let seeds = args.executions / GROUPS;
    let mut config = json!({"env": "POCanon16-v0"});
    for k in 1..=FIXED_SETTINGS {
        config[format!("p{k:02}")] = json!(k as f64 * 0.5);
    }
    let spec = serde_json::from_value(json!({
        "name": name, "command": ["true"], "config": config,
        "grid": {"p00": (0..GROUPS).collect::<Vec<_>>()},
        "seeds": (0..seeds).collect::<Vec<_>>(),
    }))?;
    let no_check = |config: Value| Ok::<_, String>(config);
    store.create_experiment(&spec, &no_check).await?;
    let request = ClaimRequest {
        worker: "bench".into(),
        version: polab_runner::VERSION.into(),
        image: None,
        commands: true,
    };
    let lease = Duration::from_secs(24 * 3600);
    while let Some(claim) = store.claim(&request, lease).await? {
        let group = claim.config["p00"].as_i64().context("a group")?;
        let seed = claim.config["seed"].as_i64().context("a seed")?;
        let series = (0..args.points as i64).map(|i| Point {
            name: SERIES.into(),
            idx: i,
            step: i,
            wall_time: i as f64 * 1e-3,
            value: group as f64 + (i as f64 / 50.0).sin() + seed as f64 * 1e-3,
        });
        let finals = [
            ("final/test/return", final_return(group, seed)),
            ("final/test/cost", final_cost(seed)),
        ]
        .map(|(name, value)| Point {
            name: name.into(),
            idx: 0,
            step: args.points as i64,
            wall_time: args.points as f64 * 1e-3,
            value,
        });
        let points: Vec<Point> = series.chain(finals).collect();
        for (seq, chunk) in points.chunks(BATCH).enumerate() {
            let batch = Batch {
                attempt: claim.attempt,
                seq: seq as i64,
                points: chunk.to_vec(),
                events: Vec::new(),
            };
            store.ingest(claim.job_id, &batch).await?;
        }
        let finish = Finish {
            attempt: claim.attempt,
            outcome: Outcome::Succeeded,
            error: None,
        };
        store.finish(claim.job_id, &finish).await?;
    }
    Ok(())
}
