//! The experiment platform's commands: `serve`, `token`, `submit`, `status`, `work` and `demo`.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use polab_agents::resolve_config;
use polab_api::{Client, ExecutionFilter, ExperimentId, ExperimentSpec, Role, Token};
use polab_runner::{WorkError, WorkSummary, WorkerConfig};
use polab_server::artifacts::Artifacts;
use polab_server::{AppState, Settings, Store};
use serde_json::json;
use tokio::sync::watch;
use tokio::task::JoinHandle;

use crate::signal::stop_signal;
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
    fn url(&self) -> String {
        self.database_url.clone().unwrap_or_else(Store::default_url)
    }

    pub(crate) async fn open(&self) -> anyhow::Result<Store> {
        let url = self.url();
        Store::connect(&url)
            .await
            .with_context(|| format!("opening the store at {url}"))
    }
}

/// Where artifacts go.
#[derive(Debug, clap::Args)]
pub struct ArtifactArgs {
    /// The artifact store (checkpoints and policies): a directory, `s3://BUCKET/PREFIX`,
    /// `gs://...`, `az://...` or `memory://`; cloud stores read their credentials and endpoint
    /// from the environment (`AWS_ACCESS_KEY_ID`, `AWS_ENDPOINT`, ...). Default: `artifacts/`
    /// beside the SQLite file, or under the user's data directory.
    #[arg(long, env = "POLAB_ARTIFACTS")]
    artifacts: Option<String>,
    /// Checkpoints (and policies) kept per job: the newest, by step.
    #[arg(long, default_value_t = 3)]
    keep_artifacts: usize,
}

impl ArtifactArgs {
    pub(crate) async fn open(&self, database: &DatabaseArgs) -> anyhow::Result<Artifacts> {
        let url = self
            .artifacts
            .clone()
            .unwrap_or_else(|| Artifacts::default_url(&database.url()));
        Ok(Artifacts::open(&url).await?)
    }
}

/// `polab serve`.
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    #[command(flatten)]
    database: DatabaseArgs,
    #[command(flatten)]
    artifacts: ArtifactArgs,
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
    /// Exit once the queue has been empty for this many seconds (at once when none are given):
    /// a cloud VM's worker exits and the VM shuts down, so that an empty queue costs nothing.
    #[arg(long, value_name = "SECONDS", num_args = 0..=1, default_missing_value = "0")]
    exit_when_idle: Option<f64>,
    /// Leave jobs that run a command (a program of the submitter's) to other workers.
    #[arg(long)]
    no_commands: bool,
    /// Seconds a job's command has to exit after SIGTERM before it is killed.
    #[arg(long, default_value_t = 10.0)]
    grace_seconds: f64,
}

/// `polab demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    #[command(flatten)]
    database: DatabaseArgs,
    #[command(flatten)]
    artifacts: ArtifactArgs,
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

pub(crate) async fn start_server(
    store: Store,
    artifacts: Artifacts,
    bind: SocketAddr,
    settings: Settings,
    mut stop: watch::Receiver<bool>,
) -> anyhow::Result<(SocketAddr, tokio::task::JoinHandle<std::io::Result<()>>)> {
    let listener = tokio::net::TcpListener::bind(bind)
        .await
        .with_context(|| format!("listening on {bind}"))?;
    let addr = listener.local_addr()?;
    let state = AppState::new(store, artifacts, settings, Arc::new(resolve_config));
    let task = tokio::spawn(polab_server::serve(listener, state, async move {
        let _ = stop.wait_for(|s| *s).await;
    }));
    Ok((addr, task))
}

/// `polab serve`.
pub fn serve(args: ServeArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let store = args.database.open().await?;
        let artifacts = args.artifacts.open(&args.database).await?;
        let mut settings = settings(args.lease_seconds, args.protect_reads)?;
        settings.keep_artifacts = args.artifacts.keep_artifacts;
        let artifacts_url = artifacts.url().to_owned();
        let (addr, task) = start_server(
            store.clone(),
            artifacts,
            args.bind,
            settings,
            stop_signal()?,
        )
        .await?;
        tracing::info!(
            database = store.dialect().name(),
            artifacts = %artifacts_url,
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
        outln!("{}", token.token.expose());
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
        outln!(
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
        outln!("experiment {} `{}`", e.id, e.name);
        outln!(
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
        outln!("ok: polab {} on {}", health.version, health.database);
        Ok(())
    })
}

fn worker_config(args: &WorkArgs) -> anyhow::Result<WorkerConfig> {
    anyhow::ensure!(
        args.flush_seconds.is_finite() && args.flush_seconds > 0.0,
        "--flush-seconds must be positive"
    );
    anyhow::ensure!(
        args.grace_seconds.is_finite() && args.grace_seconds >= 0.0,
        "--grace-seconds must be a number of seconds, 0 or more"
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
    if let Some(seconds) = args.exit_when_idle {
        anyhow::ensure!(
            seconds.is_finite() && seconds >= 0.0,
            "--exit-when-idle takes seconds, zero or more"
        );
        config.exit_when_idle = Some(Duration::from_secs_f64(seconds));
    }
    config.flush_every = Duration::from_secs_f64(args.flush_seconds);
    config.commands = !args.no_commands;
    config.grace = Duration::from_secs_f64(args.grace_seconds);
    Ok(config)
}

/// `polab work`: exits 0 after a stop signal once its jobs are handed back.
pub fn work(args: WorkArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let config = worker_config(&args)?;
        tracing::info!(server = %config.server, version = polab_runner::VERSION, "worker starts");
        let summary = polab_runner::work(config, stop_signal()?).await?;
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
        let artifacts = args.artifacts.open(&args.database).await?;
        let stop = stop_signal()?;
        // The server stops last, once the workers have handed their jobs back through it.
        let (server_done, server_stop) = watch::channel(false);
        let (addr, server) = start_server(
            store.clone(),
            artifacts,
            args.bind,
            Settings::default(),
            server_stop,
        )
        .await?;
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
        outln!("polab demo: serving on {base}/api/ (described at {base}/api/openapi.json)");
        outln!(
            "experiment {}: {} jobs, two workers",
            experiment.id,
            experiment.jobs.total()
        );
        let work = demo_work_dir(&args.database.url());
        let workers =
            local_workers(&store, &base, 2, "demo", &work, args.exit_when_done, &stop).await?;
        let ended = wait_for(&submitter, experiment.id, &stop).await?;
        print_results(&submitter, experiment.id).await?;
        if !args.exit_when_done {
            outln!("serving on {base}/api/ until Ctrl-C");
        }
        for w in workers {
            w.await??;
        }
        if ended.jobs.finished() {
            // No job is left to resume from its checkpoints.
            let _ = std::fs::remove_dir_all(&work);
        }
        if args.exit_when_done {
            // The workers are done; stop the server too.
            server.abort();
        } else {
            let _ = server_done.send(true);
            server.await??;
        }
        Ok(())
    })
}

/// The demo's workers' directories, one set per database: job ids count from one in each, and
/// demos on two databases at once (a test beside a user's) would otherwise share job directories.
/// The same database's demo, restarted, finds its handed-back jobs' checkpoints again.
fn demo_work_dir(database_url: &str) -> PathBuf {
    use std::hash::{Hash, Hasher};
    let mut hasher = std::hash::DefaultHasher::new();
    database_url.hash(&mut hasher);
    std::env::temp_dir().join(format!("polab-demo-{:016x}", hasher.finish()))
}

/// Workers of this process for the server at `base` on `store`: `count` of them, named
/// `{name}-worker-N`, each with its own token and its work directory `work/worker-N` (where a
/// job handed back is resumed from when the same directory takes it again).
pub(crate) async fn local_workers(
    store: &Store,
    base: &str,
    count: usize,
    name: &str,
    work: &Path,
    exit_when_idle: bool,
    stop: &watch::Receiver<bool>,
) -> anyhow::Result<Vec<JoinHandle<Result<WorkSummary, WorkError>>>> {
    let mut workers = Vec::with_capacity(count);
    for w in 0..count {
        let token = polab_server::create_token(store, Role::Worker, name).await?;
        let mut config = WorkerConfig::new(base, Some(token.token));
        config.name = format!("{name}-worker-{w}");
        config.work_dir = work.join(format!("worker-{w}"));
        config.poll = Duration::from_millis(500);
        config.exit_when_idle = exit_when_idle.then_some(Duration::ZERO);
        workers.push(tokio::spawn(polab_runner::work(config, stop.clone())));
    }
    Ok(workers)
}

/// Waits until every job of `experiment` has finished, or `stop` turns true, printing the job
/// counts as they change; the experiment as it then is.
pub(crate) async fn wait_for(
    client: &Client,
    experiment: ExperimentId,
    stop: &watch::Receiver<bool>,
) -> anyhow::Result<polab_api::Experiment> {
    let mut last = None;
    loop {
        let e = client.experiment(experiment).await?;
        if last != Some(e.jobs) {
            let j = e.jobs;
            outln!(
                "  queued {}  running {}  succeeded {}  failed {}  cancelled {}",
                j.queued,
                j.running,
                j.succeeded,
                j.failed,
                j.cancelled
            );
            last = Some(j);
        }
        if e.jobs.finished() || *stop.borrow() {
            return Ok(e);
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
}

async fn print_results(client: &Client, experiment: ExperimentId) -> anyhow::Result<()> {
    let filter = ExecutionFilter {
        experiment: Some(experiment),
        sort: Some("id".into()),
        limit: Some(1000),
        ..Default::default()
    };
    outln!(
        "{:>9}  {:>10}  {:>4}  {:>10}  {:>8}  state",
        "execution",
        "cost limit",
        "seed",
        "return",
        "cost"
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
        outln!(
            "{:>9}  {:>10}  {:>4}  {:>10}  {:>8}  {}",
            e.id,
            limit,
            e.seed,
            figure(last(polab_api::metrics::FINAL_TEST_RETURN).await?),
            figure(last(polab_api::metrics::FINAL_TEST_COST).await?),
            e.state.as_str()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::demo_work_dir;

    #[test]
    fn each_database_has_its_own_demo_directories() {
        let [a, b] = ["sqlite:///data/a.db", "sqlite:///data/b.db"].map(demo_work_dir);
        assert_ne!(a, b);
        assert_eq!(a, demo_work_dir("sqlite:///data/a.db"), "found again");
    }
}
