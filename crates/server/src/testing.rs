//! What the platform's tests share: a fresh database on either store, and a server on a free
//! local port (feature `testing`).

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};

use std::sync::Arc;

use polab_api::{ClaimRequest, Client, ExperimentSpec, Role, set_path};
use serde_json::{Value, json};
use sqlx::Connection;

use crate::artifacts::Artifacts;
use crate::{AppState, Dialect, Resolver, Settings, Store};

/// The variable that names the PostgreSQL server of the tests (`scripts/test` starts one).
pub const POSTGRES_VAR: &str = "POLAB_TEST_POSTGRES";

/// A database that lives as long as this value (a SQLite file in a temporary directory, or a
/// new database on the test PostgreSQL server).
pub struct TestDatabase {
    /// Its URL.
    pub url: String,
    _dir: Option<tempfile::TempDir>,
}

/// A new, empty database on `dialect`. PostgreSQL needs [`POSTGRES_VAR`]: without it this
/// panics rather than skip, so that no PostgreSQL test passes unrun.
pub async fn database(dialect: Dialect) -> TestDatabase {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    match dialect {
        Dialect::Sqlite => {
            let dir = tempfile::tempdir().expect("a temporary directory");
            let url = format!("sqlite://{}", dir.path().join("polab.db").display());
            TestDatabase {
                url,
                _dir: Some(dir),
            }
        }
        Dialect::Postgres => {
            let base = std::env::var(POSTGRES_VAR).unwrap_or_else(|_| {
                panic!(
                    "{POSTGRES_VAR} must name a PostgreSQL server: run the tests with scripts/test"
                )
            });
            sqlx::any::install_default_drivers();
            let mut conn = sqlx::AnyConnection::connect(&base)
                .await
                .expect("the test PostgreSQL server answers");
            let name = format!("polab_test_{}_{n}", std::process::id());
            sqlx::query(&format!("DROP DATABASE IF EXISTS {name}"))
                .execute(&mut conn)
                .await
                .expect("drop an old test database");
            sqlx::query(&format!("CREATE DATABASE {name}"))
                .execute(&mut conn)
                .await
                .expect("create a test database");
            let (head, _) = base.rsplit_once('/').expect("a URL with a database name");
            TestDatabase {
                url: format!("{head}/{name}"),
                _dir: None,
            }
        }
    }
}

/// Both stores, PostgreSQL first.
pub const DIALECTS: [Dialect; 2] = [Dialect::Postgres, Dialect::Sqlite];

/// A running server and what a test needs to talk to it.
pub struct TestServer {
    /// Its address.
    pub addr: SocketAddr,
    /// Its store.
    pub store: Store,
    /// Its artifact store.
    pub artifacts: Artifacts,
    /// A client with a worker token.
    pub worker: Client,
    /// A client with a submitter token.
    pub submitter: Client,
    /// A client without a token.
    pub anonymous: Client,
    /// Stops the server.
    pub shutdown: tokio::sync::oneshot::Sender<()>,
    /// The server task.
    pub task: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl TestServer {
    /// The server's base URL.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

/// Starts a server over `url` on `addr` (port 0: a free one), its artifacts in memory.
pub async fn serve_at(
    url: &str,
    addr: SocketAddr,
    settings: Settings,
    resolve: Resolver,
) -> TestServer {
    let artifacts = Artifacts::open("memory://")
        .await
        .expect("an artifact store in memory");
    serve_with(url, addr, artifacts, settings, resolve).await
}

/// Starts a server over `url` on `addr`, its artifacts in `artifacts`.
pub async fn serve_with(
    url: &str,
    addr: SocketAddr,
    artifacts: Artifacts,
    settings: Settings,
    resolve: Resolver,
) -> TestServer {
    let store = Store::connect(url).await.expect("the store opens");
    let listener = tokio::net::TcpListener::bind(addr).await.expect("bind");
    let addr = listener.local_addr().expect("an address");
    let state = AppState::new(store.clone(), artifacts.clone(), settings, resolve);
    let (shutdown, stopped) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(crate::serve(listener, state, async move {
        let _ = stopped.await;
    }));
    let base = format!("http://{addr}");
    let token = |role| {
        let store = store.clone();
        async move {
            crate::create_token(&store, role, "test")
                .await
                .expect("a token")
                .token
        }
    };
    TestServer {
        worker: Client::new(&base, Some(token(Role::Worker).await)),
        submitter: Client::new(&base, Some(token(Role::Submitter).await)),
        anonymous: Client::new(&base, None),
        addr,
        store,
        artifacts,
        shutdown,
        task,
    }
}

/// Starts a server over `url` on a free port.
pub async fn serve(url: &str, settings: Settings, resolve: Resolver) -> TestServer {
    serve_at(
        url,
        SocketAddr::from(([127, 0, 0, 1], 0)),
        settings,
        resolve,
    )
    .await
}

/// Accepts the few settings these tests use, fills in the encoder's default, names an unknown
/// field: the shape of the agents' real check, which the runner's tests exercise.
pub fn resolver() -> Resolver {
    Arc::new(|mut config: Value| -> Result<Value, String> {
        let table = config.as_object().ok_or("not a table")?;
        if let Some(key) = table
            .keys()
            .find(|k| !["env", "seed", "steps", "agent"].contains(&k.as_str()))
        {
            return Err(format!("unknown field `{key}`"));
        }
        if table.get("env").and_then(Value::as_str) == Some("NoSuchEnv-v0") {
            return Err("unknown environment id `NoSuchEnv-v0`".into());
        }
        if config.pointer("/agent/encoder/kind").is_none() {
            set_path(&mut config, "agent.encoder.kind", json!("mlp"))?;
        }
        Ok(config)
    })
}

/// An experiment spec that must parse.
pub fn spec(value: Value) -> ExperimentSpec {
    serde_json::from_value(value).expect("a valid spec")
}

/// A server over a new database on `dialect`, with the tests' resolver.
pub async fn server(dialect: Dialect, settings: Settings) -> (TestServer, TestDatabase) {
    let db = database(dialect).await;
    (serve(&db.url, settings, resolver()).await, db)
}

/// The next queued job for `worker`, if any.
pub async fn next_claim(s: &TestServer, worker: &str) -> Option<polab_api::Claim> {
    s.worker
        .claim(&claim_request(worker))
        .await
        .expect("claim")
        .claim
}

/// Ends the attempt of `claim` with `outcome`, which the server must accept.
pub async fn finish(s: &TestServer, claim: &polab_api::Claim, outcome: polab_api::Outcome) {
    let finish = polab_api::Finish {
        attempt: claim.attempt,
        outcome,
        error: None,
    };
    s.worker
        .finish(claim.job_id, &finish)
        .await
        .expect("finish");
}

/// A claim by `worker` of the tests' version.
pub fn claim_request(worker: &str) -> ClaimRequest {
    ClaimRequest {
        worker: worker.into(),
        version: "test".into(),
        image: None,
        commands: true,
    }
}

/// Submits an experiment that must be accepted.
pub async fn submit(s: &TestServer, value: Value) -> polab_api::Experiment {
    s.submitter.submit(&spec(value)).await.expect("submitted")
}

/// Two experiments: Canon with cost limits 5 and 10 by seeds 1 and 2, Sail with one seed. Each
/// run has six epochs whose figures encode its cost limit and seed, and 2000 episodes: the
/// results service's tests (and its browser test) read them.
pub async fn seed_results(s: &TestServer) {
    submit(
        s,
        json!({
            "name": "canon", "seeds": [1, 2], "config": {"env": "POCanon16-v0"},
            "grid": {"agent.cost_limit": [5, 10]},
        }),
    )
    .await;
    submit(s, json!({"name": "sail", "seeds": [1], "config": {"env": "POSail20-v0", "agent": {"cost_limit": 5}}})).await;
    while let Some(claim) = next_claim(s, "w").await {
        let limit = claim.config["agent"]["cost_limit"]
            .as_f64()
            .expect("a limit");
        let seed = claim.config["seed"].as_f64().expect("a seed");
        let mut points = Vec::new();
        for e in 0..6i64 {
            let ef = e as f64;
            for (name, value) in [
                ("test/return", 10.0 * limit + seed + ef),
                ("test/cost", limit + seed - ef),
                ("train/return", limit + ef),
                ("train/cost", seed),
                ("cumulative/return", 100.0 * (ef + 1.0)),
                ("cumulative/cost", 10.0 * (ef + 1.0)),
            ] {
                points.push(polab_api::Point {
                    name: name.into(),
                    idx: e,
                    step: 1000 * (e + 1),
                    wall_time: 10.0 * (ef + 1.0),
                    value,
                });
            }
        }
        points.extend((0..2000).map(|i| polab_api::Point {
            name: "episode/return".into(),
            idx: 3 * i,
            step: 3 * i,
            wall_time: i as f64 * 0.01,
            value: (i as f64 * 0.01).sin() * limit + seed,
        }));
        let batch = polab_api::Batch {
            attempt: claim.attempt,
            seq: 0,
            points,
            events: vec![],
        };
        s.worker.upload(claim.job_id, &batch).await.expect("upload");
        finish(s, &claim, polab_api::Outcome::Succeeded).await;
    }
}
