//! The experiment platform's commands: `serve`, `token`, `submit`, `status`, `work` and `demo`.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use polab_api::{Client, ExecutionFilter, ExperimentId, ExperimentSpec, Role, Token};
use polab_runner::{WorkerConfig, resolve_config};
use polab_server::{AppState, Settings, Store};
use serde_json::json;
use tokio::sync::watch;

use crate::train::BackendArg;

/// Where the server is, and the token to use.
#[derive(Debug, clap::Args)]
pub struct ServerArgs {
    /// The server's address.
    #[arg(long, env = "POLAB_SERVER", default_value = "http://127.0.0.1:8080")]
    server: String,
    /// An API token.
    #[arg(long, env = "POLAB_TOKEN", hide_env_values = true)]
    token: Option<Token>,
}

impl ServerArgs {
    pub(crate) fn client(&self) -> Client {
        Client::new(&self.server, self.token.clone())
    }
}

/// Which database.
#[derive(Debug, clap::Args)]
pub struct DatabaseArgs {
    /// `postgres://...` or `sqlite://PATH`; the embedded SQLite file under the user's data
    /// directory when absent.
    #[arg(long, env = "POLAB_DATABASE_URL")]
    database_url: Option<String>,
}

impl DatabaseArgs {
    async fn open(&self) -> anyhow::Result<Store> {
        let url = self.database_url.clone().unwrap_or_else(Store::default_url);
        Store::connect(&url)
            .await
            .with_context(|| format!("opening the store at {url}"))
    }
}

/// `polab serve`.
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    #[command(flatten)]
    database: DatabaseArgs,
    /// Address to listen on.
    #[arg(long, env = "POLAB_BIND", default_value = "127.0.0.1:8080")]
    bind: SocketAddr,
    /// Seconds a lease lasts without a heartbeat.
    #[arg(long, default_value_t = 60.0)]
    lease_seconds: f64,
    /// Reads need a token too.
    #[arg(long)]
    protect_reads: bool,
}

/// `polab token`.
#[derive(Debug, clap::Subcommand)]
pub enum TokenCommand {
    /// Create an API token in the store and print it (it is shown once).
    Create {
        #[command(flatten)]
        database: DatabaseArgs,
        /// What it may do.
        #[arg(long, value_parser = parse_role)]
        role: Role,
        /// Who or what holds it.
        #[arg(long, default_value = "")]
        name: String,
    },
}

fn parse_role(s: &str) -> Result<Role, String> {
    s.parse()
}

/// `polab submit`.
#[derive(Debug, clap::Args)]
pub struct SubmitArgs {
    /// The experiment, as TOML: `name`, `config` (a training config), `grid`, `seeds`, ...
    file: PathBuf,
    #[command(flatten)]
    server: ServerArgs,
}

/// `polab status`.
#[derive(Debug, clap::Args)]
pub struct StatusArgs {
    /// The experiment's id.
    experiment: i64,
    #[command(flatten)]
    server: ServerArgs,
}

/// `polab health`.
#[derive(Debug, clap::Args)]
pub struct HealthArgs {
    #[command(flatten)]
    server: ServerArgs,
}

/// `polab work`.
#[derive(Debug, clap::Args)]
pub struct WorkArgs {
    #[command(flatten)]
    server: ServerArgs,
    /// Jobs at a time.
    #[arg(long, default_value_t = 1)]
    concurrency: usize,
    /// Where jobs keep checkpoints; a job handed back resumes from here when this machine
    /// claims it again.
    #[arg(long, env = "POLAB_WORK_DIR")]
    work_dir: Option<PathBuf>,
    /// The worker's name (host and process id when absent).
    #[arg(long)]
    name: Option<String>,
    /// The image this worker runs in: jobs pinned to another are left alone.
    #[arg(long, env = "POLAB_IMAGE")]
    image: Option<String>,
    /// Compute backend.
    #[arg(long, value_enum, default_value = "cpu")]
    backend: BackendArg,
    /// Send metrics at least this often.
    #[arg(long, default_value_t = 2.0)]
    flush_seconds: f64,
    /// Exit once the queue is empty.
    #[arg(long)]
    exit_when_idle: bool,
}

/// `polab demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    #[command(flatten)]
    database: DatabaseArgs,
    /// Address to serve on.
    #[arg(long, default_value = "127.0.0.1:8080")]
    bind: SocketAddr,
    /// Stop once the experiment is done instead of serving on.
    #[arg(long)]
    exit_when_done: bool,
}

pub(crate) fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,sqlx=warn,tower_http=warn".into()),
        )
        .with_writer(std::io::stderr)
        .try_init()
        .ok();
    Ok(tokio::runtime::Runtime::new()?)
}

/// Turns true at the first SIGTERM or SIGINT.
fn stop_signal() -> watch::Receiver<bool> {
    let (tx, rx) = watch::channel(false);
    tokio::spawn(async move {
        let ctrl_c = tokio::signal::ctrl_c();
        #[cfg(unix)]
        {
            let mut term =
                tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                    .expect("a SIGTERM handler");
            tokio::select! {
                _ = ctrl_c => {}
                _ = term.recv() => {}
            }
        }
        #[cfg(not(unix))]
        let _ = ctrl_c.await;
        tracing::info!("stopping: jobs checkpoint and go back to the queue");
        let _ = tx.send(true);
    });
    rx
}

fn settings(lease_seconds: f64, protect_reads: bool) -> anyhow::Result<Settings> {
    anyhow::ensure!(
        lease_seconds.is_finite() && lease_seconds > 0.0,
        "--lease-seconds must be positive"
    );
    Ok(Settings {
        lease: Duration::from_secs_f64(lease_seconds),
        protect_reads,
        ..Settings::default()
    })
}

async fn start_server(
    store: Store,
    bind: SocketAddr,
    settings: Settings,
    mut stop: watch::Receiver<bool>,
) -> anyhow::Result<(SocketAddr, tokio::task::JoinHandle<std::io::Result<()>>)> {
    let listener = tokio::net::TcpListener::bind(bind)
        .await
        .with_context(|| format!("listening on {bind}"))?;
    let addr = listener.local_addr()?;
    let state = AppState::new(store, settings, Arc::new(resolve_config));
    let task = tokio::spawn(polab_server::serve(listener, state, async move {
        let _ = stop.wait_for(|s| *s).await;
    }));
    Ok((addr, task))
}

/// `polab serve`.
pub fn serve(args: ServeArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let store = args.database.open().await?;
        let settings = settings(args.lease_seconds, args.protect_reads)?;
        let (addr, task) = start_server(store.clone(), args.bind, settings, stop_signal()).await?;
        tracing::info!(
            database = store.dialect().name(),
            "serving on http://{addr}"
        );
        task.await??;
        Ok(())
    })
}

/// `polab token`.
pub fn token(command: TokenCommand) -> anyhow::Result<()> {
    let TokenCommand::Create {
        database,
        role,
        name,
    } = command;
    runtime()?.block_on(async {
        let store = database.open().await?;
        let token = polab_server::create_token(&store, role, &name).await?;
        println!("{}", token.token.expose());
        Ok(())
    })
}

/// `polab submit`.
pub fn submit(args: SubmitArgs) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&args.file)
        .with_context(|| format!("reading {}", args.file.display()))?;
    let spec: ExperimentSpec =
        toml::from_str(&text).with_context(|| format!("in {}", args.file.display()))?;
    runtime()?.block_on(async {
        let experiment = args.server.client().submit(&spec).await?;
        println!(
            "experiment {} `{}`: {} jobs queued",
            experiment.id,
            experiment.name,
            experiment.jobs.total()
        );
        Ok(())
    })
}

/// `polab status`.
pub fn status(args: StatusArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let e = args
            .server
            .client()
            .experiment(ExperimentId(args.experiment))
            .await?;
        let j = e.jobs;
        println!("experiment {} `{}`", e.id, e.name);
        println!(
            "queued {}  running {}  succeeded {}  failed {}  cancelled {}  (total {})",
            j.queued,
            j.running,
            j.succeeded,
            j.failed,
            j.cancelled,
            j.total()
        );
        Ok(())
    })
}

/// `polab health`: exit 0 when the server answers (the images' health check).
pub fn health(args: HealthArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let health = args.server.client().health().await?;
        anyhow::ensure!(health.status == "ok", "the server says {}", health.status);
        println!("ok: polab {} on {}", health.version, health.database);
        Ok(())
    })
}

fn worker_config(args: &WorkArgs) -> anyhow::Result<WorkerConfig> {
    anyhow::ensure!(
        args.flush_seconds.is_finite() && args.flush_seconds > 0.0,
        "--flush-seconds must be positive"
    );
    let mut config = WorkerConfig::new(&args.server.server, args.server.token.clone());
    config.concurrency = args.concurrency;
    if let Some(dir) = &args.work_dir {
        config.work_dir.clone_from(dir);
    }
    if let Some(name) = &args.name {
        config.name.clone_from(name);
    }
    config.image.clone_from(&args.image);
    config.backend = args.backend.into();
    config.exit_when_idle = args.exit_when_idle;
    config.flush_every = Duration::from_secs_f64(args.flush_seconds);
    Ok(config)
}

/// `polab work`: exits 0 after a stop signal once its jobs are handed back.
pub fn work(args: WorkArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let config = worker_config(&args)?;
        tracing::info!(server = %config.server, version = polab_runner::VERSION, "worker starts");
        let summary = polab_runner::work(config, stop_signal()).await?;
        tracing::info!(?summary, "worker stops");
        Ok(())
    })
}

/// The demo's queue: two cost limits by two seeds of a small MLP agent on Canon.
fn demo_spec() -> ExperimentSpec {
    serde_json::from_value(json!({
        "name": "demo: POCanon16, unconstrained and d = 5",
        "tags": ["demo"],
        "seeds": [1, 2],
        "config": {
            "env": "POCanon16-v0",
            "steps": 3000, "epoch_length": 1000, "pretrain_steps": 500,
            "eval_episodes": 5, "final_eval_episodes": 10,
            "agent": {"batch_size": 64, "encoder": {"kind": "mlp", "hidden": 32, "layers": 2}},
        },
        "grid": {"agent.cost_limit": [null, 5.0]},
    }))
    .expect("the demo's spec is valid")
}

/// `polab demo`: a server on SQLite, two workers and a small queue, in one process.
pub fn demo(args: DemoArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let store = args.database.open().await?;
        let stop = stop_signal();
        let (addr, server) =
            start_server(store.clone(), args.bind, Settings::default(), stop.clone()).await?;
        let base = format!("http://{addr}");
        let submitter = Client::new(
            &base,
            Some(
                polab_server::create_token(&store, Role::Submitter, "demo")
                    .await?
                    .token,
            ),
        );
        let experiment = submitter.submit(&demo_spec()).await?;
        println!("polab demo: serving on {base}/api/ (described at {base}/api/openapi.json)");
        println!(
            "experiment {}: {} jobs, two workers",
            experiment.id,
            experiment.jobs.total()
        );
        let mut workers = Vec::new();
        for w in 0..2 {
            let token = polab_server::create_token(&store, Role::Worker, "demo").await?;
            let mut config = WorkerConfig::new(&base, Some(token.token));
            config.name = format!("demo-worker-{w}");
            config.work_dir = std::env::temp_dir().join(format!("polab-demo-{w}"));
            config.poll = Duration::from_millis(500);
            config.exit_when_idle = args.exit_when_done;
            workers.push(tokio::spawn(polab_runner::work(config, stop.clone())));
        }
        let mut last = None;
        loop {
            let e = submitter.experiment(experiment.id).await?;
            if last != Some(e.jobs) {
                let j = e.jobs;
                println!(
                    "  queued {}  running {}  succeeded {}  failed {}",
                    j.queued, j.running, j.succeeded, j.failed
                );
                last = Some(j);
            }
            if e.jobs.finished() || *stop.borrow() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
        print_results(&submitter, experiment.id).await?;
        if !args.exit_when_done {
            println!("serving on {base}/api/ until Ctrl-C");
        }
        for w in workers {
            w.await??;
        }
        if args.exit_when_done {
            // The workers are done; stop the server too.
            server.abort();
        } else {
            server.await??;
        }
        Ok(())
    })
}

async fn print_results(client: &Client, experiment: ExperimentId) -> anyhow::Result<()> {
    let filter = ExecutionFilter {
        experiment: Some(experiment),
        sort: Some("id".into()),
        limit: Some(1000),
        ..Default::default()
    };
    println!(
        "{:>9}  {:>10}  {:>4}  {:>10}  {:>8}  state",
        "execution", "cost limit", "seed", "return", "cost"
    );
    for e in client.executions(&filter).await?.items {
        let last = |name: &'static str| async move {
            Ok::<_, anyhow::Error>(client.series(e.id, name).await?.value.last().copied())
        };
        let figure = |v: Option<f64>| v.map_or("-".to_owned(), |v| format!("{v:.1}"));
        let limit = e.params.get("agent.cost_limit").map_or("-".into(), |v| {
            if v.is_null() {
                "none".to_owned()
            } else {
                v.to_string()
            }
        });
        println!(
            "{:>9}  {:>10}  {:>4}  {:>10}  {:>8}  {}",
            e.id,
            limit,
            e.seed,
            figure(last("final/test/return").await?),
            figure(last("final/test/cost").await?),
            e.state.as_str()
        );
    }
    Ok(())
}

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

/// Uploads `points` points per worker over HTTP, as workers do, and reads one series back.
pub fn bench_ingest(args: IngestArgs) -> anyhow::Result<()> {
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
        let (addr, _server) =
            start_server(store.clone(), "127.0.0.1:0".parse()?, Settings::default(), stop).await?;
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
            };
            claims.push(worker.claim(&request).await?.claim.context("a job to upload to")?);
        }
        let started = std::time::Instant::now();
        let mut uploads = tokio::task::JoinSet::new();
        for claim in &claims {
            let (client, claim, points, batch) = (worker.clone(), claim.clone(), args.points, args.batch);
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
        println!(
            "{}: {total} points from {} workers in batches of {}: {:.2} s, {:.0} points/s",
            store.dialect().name(),
            args.workers,
            args.batch,
            seconds,
            total as f64 / seconds
        );
        let mut times = Vec::new();
        for _ in 0..5 {
            let started = std::time::Instant::now();
            let series = worker.series(claims[0].execution_id, "bench/value").await?;
            times.push(started.elapsed().as_secs_f64() * 1e3);
            anyhow::ensure!(series.value.len() == args.points, "the series came back short");
        }
        times.sort_by(f64::total_cmp);
        println!(
            "{}: the full series of {} points read back over HTTP in {:.1} ms (median of 5; min {:.1} ms)",
            store.dialect().name(),
            args.points,
            times[2],
            times[0]
        );
        // What a chart asks: every execution's series, seeds collapsed, bucketed in the store.
        let chart = polab_api::Aggregation {
            metric: "bench/value".into(),
            x: polab_api::XAxis::Step,
            group_by: None,
            buckets: Some(500),
        };
        let mut times = Vec::new();
        for _ in 0..5 {
            let started = std::time::Instant::now();
            let groups = worker.aggregate(&ExecutionFilter::default(), &chart).await?;
            times.push(started.elapsed().as_secs_f64() * 1e3);
            anyhow::ensure!(groups.len() == 1 && groups[0].count[0] == args.workers as u64, "a short aggregate");
        }
        times.sort_by(f64::total_cmp);
        println!(
            "{}: {} executions x {} points aggregated into 500 buckets over HTTP in {:.1} ms (median of 5)",
            store.dialect().name(),
            args.workers,
            args.points,
            times[2]
        );
        // What the web page shows: the same, drawn as an SVG chart by the server.
        let svg = polab_api::Chart {
            aggregation: chart,
            style: polab_api::ChartStyle::default(),
        };
        let mut times = Vec::new();
        for _ in 0..5 {
            let started = std::time::Instant::now();
            let drawn = worker
                .chart(&ExecutionFilter::default(), &svg, polab_api::Format::Svg)
                .await?;
            times.push(started.elapsed().as_secs_f64() * 1e3);
            anyhow::ensure!(drawn.starts_with("<svg"), "not an SVG");
        }
        times.sort_by(f64::total_cmp);
        println!(
            "{}: the SVG chart of it over HTTP in {:.1} ms (median of 5; min {:.1} ms)",
            store.dialect().name(),
            times[2],
            times[0]
        );
        Ok(())
    })
}

fn tempfile_dir() -> anyhow::Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("polab-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}
