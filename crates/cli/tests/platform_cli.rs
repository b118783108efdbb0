//! The platform end to end with real training: `polab work` processes against a server with the
//! agents' configuration check, killed, stopped and cut off from a restarting server; and the
//! demo, the README's main job.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use polab_api::{
    ArtifactKind, ArtifactUpload, Client, ExecutionFilter, ExecutionId, ExecutionState,
    ExperimentId, JobState, Role,
};
use polab_server::Settings;
use polab_server::artifacts::Artifacts;
use polab_server::testing::{TestServer, database, serve, serve_at, serve_with};
use reqwest::StatusCode;
use serde_json::Value;
use sha2::Digest;

const POLAB: &str = env!("CARGO_BIN_EXE_polab");

/// A small but real job: six epochs of 500 steps, a few seconds of training.
const TINY: &str = r#"
name = "tiny"
tags = ["test"]
seeds = [3]

[config]
env = "POCanon16-v0"
steps = 3000
epoch_length = 500
pretrain_steps = 100
eval_episodes = 2
final_eval_episodes = 2

[config.agent]
batch_size = 16
encoder = { kind = "mlp", hidden = 16, layers = 1 }
"#;

/// A child process killed when dropped, so that a failing test leaves none behind.
struct Worker(Child);

impl Worker {
    /// Sends SIGTERM, as `docker stop` and Kubernetes do.
    fn terminate(&self) {
        let pid = self.0.id().to_string();
        let sent = Command::new("kill").args(["-TERM", &pid]).status();
        assert!(sent.expect("kill runs").success(), "SIGTERM to {pid}");
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn worker(server: &str, token: &str, dir: &Path, name: &str, exit_when_idle: bool) -> Worker {
    let idle: &[&str] = if exit_when_idle {
        &["--exit-when-idle"]
    } else {
        &[]
    };
    worker_with(server, token, dir, name, idle)
}

/// `polab work` with these extra arguments.
fn worker_with(server: &str, token: &str, dir: &Path, name: &str, extra: &[&str]) -> Worker {
    let mut command = Command::new(POLAB);
    command
        .args([
            "work",
            "--server",
            server,
            "--name",
            name,
            "--flush-seconds",
            "0.1",
        ])
        .arg("--work-dir")
        .arg(dir)
        .args(extra)
        .env("POLAB_TOKEN", token)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null());
    Worker(command.spawn().expect("polab work starts"))
}

fn wait_exit(worker: &mut Worker, limit: Duration) -> std::process::ExitStatus {
    let started = Instant::now();
    loop {
        if let Some(status) = worker.0.try_wait().expect("wait") {
            return status;
        }
        assert!(
            started.elapsed() < limit,
            "the worker did not exit within {limit:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

async fn until<F, Fut>(what: &str, limit: Duration, mut check: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let started = Instant::now();
    while !check().await {
        assert!(started.elapsed() < limit, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn platform(lease: Duration) -> (TestServer, polab_server::testing::TestDatabase) {
    let db = database(polab_server::Dialect::Sqlite).await;
    let settings = Settings {
        lease,
        ..Settings::default()
    };
    let server = serve(&db.url, settings, Arc::new(polab_agents::resolve_config)).await;
    (server, db)
}

async fn worker_token(s: &TestServer) -> String {
    polab_server::create_token(&s.store, Role::Worker, "test")
        .await
        .expect("a token")
        .token
        .expose()
        .to_owned()
}

async fn submit_tiny(s: &TestServer) -> ExperimentId {
    let spec = toml::from_str(TINY).expect("the spec parses");
    s.submitter.submit(&spec).await.expect("submitted").id
}

/// The first execution of the experiment once it has reported an epoch.
async fn first_epoch(client: &Client, experiment: ExperimentId) -> ExecutionId {
    let started = Instant::now();
    loop {
        let page = client
            .executions(&ExecutionFilter {
                experiment: Some(experiment),
                ..Default::default()
            })
            .await
            .expect("executions");
        if let Some(e) = page.items.last() {
            let series = client.series(e.id, "test/return").await.expect("series");
            if !series.idx.is_empty() {
                return e.id;
            }
        }
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "no epoch within a minute"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn executions(client: &Client, experiment: ExperimentId) -> Vec<polab_api::Execution> {
    client
        .executions(&ExecutionFilter {
            experiment: Some(experiment),
            sort: Some("attempt".into()),
            ..Default::default()
        })
        .await
        .expect("executions")
        .items
}

/// The finished execution holds every epoch once and the final evaluation.
async fn assert_complete(client: &Client, execution: ExecutionId) {
    let series = client
        .series(execution, "test/return")
        .await
        .expect("series");
    assert_eq!(series.idx, [0, 1, 2, 3, 4, 5], "each epoch once");
    let steps: Vec<i64> = (1..=6).map(|k| 500 * k).collect();
    assert_eq!(series.step, steps);
    let last = client
        .series(execution, "final/test/return")
        .await
        .expect("final");
    assert_eq!(last.step, [3000]);
}

/// The machine is gone: a worker SIGKILLed mid-job with its work directory deleted. The job's
/// newest checkpoint in the store is then cut short; the worker that takes the job over skips
/// it for the one before, resumes from that, and its execution holds the whole run. The lost
/// attempt can no longer upload, and `polab eval` on the final policy replays the execution's
/// final test return.
async fn resume_on_another_machine(artifacts: Artifacts) {
    let db = database(polab_server::Dialect::Sqlite).await;
    let settings = Settings {
        lease: Duration::from_secs(4),
        ..Settings::default()
    };
    let addr = std::net::SocketAddr::from(([127, 0, 0, 1], 0));
    let resolve = Arc::new(polab_agents::resolve_config);
    let s = serve_with(&db.url, addr, artifacts.clone(), settings, resolve).await;
    let token = worker_token(&s).await;
    let experiment = submit_tiny(&s).await;
    let job = s.anonymous.jobs(experiment).await.expect("jobs")[0].id;
    let checkpoints = || async {
        s.anonymous
            .job_artifacts(job, Some(ArtifactKind::Checkpoint))
            .await
            .expect("artifacts")
    };

    let dirs = tempfile::tempdir().expect("dirs");
    let mut a = worker(&s.url(), &token, &dirs.path().join("a"), "a", false);
    until(
        "two checkpoints in the store",
        Duration::from_secs(60),
        || async { checkpoints().await.len() >= 2 },
    )
    .await;
    a.0.kill().expect("SIGKILL");
    let _ = a.0.wait();
    std::fs::remove_dir_all(dirs.path().join("a")).expect("the machine's disk is gone");
    until(
        "the job to be queued again",
        Duration::from_secs(30),
        || async { s.anonymous.jobs(experiment).await.expect("jobs")[0].state == JobState::Queued },
    )
    .await;

    // The newest checkpoint is cut short in the store, as a failing disk or a partial copy
    // would leave it.
    let stored = checkpoints().await;
    let (newest, previous) = (&stored[0], &stored[1]);
    let key = s.store.artifact(newest.id).await.expect("its record").key;
    let whole = artifacts
        .get(&key)
        .await
        .expect("the object")
        .map(|chunk| chunk.expect("a chunk").to_vec())
        .concat()
        .await;
    let cut = whole[..whole.len() / 2].to_vec();
    artifacts
        .put(
            &key,
            futures_util::stream::iter([Ok::<_, std::io::Error>(cut.into())]),
        )
        .await
        .expect("overwritten");

    // The lost attempt is fenced out of the store.
    let late = ArtifactUpload {
        attempt: 1,
        kind: ArtifactKind::Checkpoint,
        step: 9999,
        sha256: format!("{:x}", sha2::Sha256::digest(b"late")),
    };
    let refused = s
        .worker
        .upload_artifact(job, &late, b"late".to_vec().into())
        .await;
    assert_eq!(
        refused.expect_err("fenced").status(),
        Some(StatusCode::CONFLICT)
    );

    let mut b = worker(&s.url(), &token, &dirs.path().join("b"), "b", true);
    assert!(wait_exit(&mut b, Duration::from_secs(120)).success());
    let runs = executions(&s.anonymous, experiment).await;
    let states: Vec<_> = runs
        .iter()
        .map(|e| (e.attempt, e.state, e.worker.as_str()))
        .collect();
    assert_eq!(
        states,
        [
            (1, ExecutionState::Lost, "a/0"),
            (2, ExecutionState::Succeeded, "b/0")
        ]
    );
    assert_complete(&s.anonymous, runs[1].id).await;
    let events = s.anonymous.events(runs[1].id).await.expect("events");
    let noted = |kind: &str| {
        events
            .iter()
            .find(|e| e.body["event"] == kind)
            .map(|e| e.body["artifact"].as_i64())
    };
    assert_eq!(noted("skipped_checkpoint"), Some(Some(newest.id.0)));
    assert_eq!(noted("restored"), Some(Some(previous.id.0)));
    let resumed_at = events
        .iter()
        .filter(|e| e.body["event"] == "started")
        .filter_map(|e| e.body["step"].as_u64())
        .max();
    assert_eq!(
        resumed_at,
        Some(previous.step),
        "resumed from the previous checkpoint"
    );
    // It uploads its own checkpoints only, not again those of the attempt it resumed.
    let uploaded: Vec<u64> = events
        .iter()
        .filter(|e| e.body["event"] == "uploaded")
        .filter_map(|e| e.body["step"].as_u64())
        .collect();
    assert!(
        !uploaded.is_empty() && uploaded.iter().all(|&step| step > previous.step),
        "{uploaded:?} after {}",
        previous.step
    );

    // The final policy, downloaded by `polab eval`, plays the final evaluation again.
    let out = Command::new(POLAB)
        .args(["eval", "--json", "--policy"])
        .arg(format!("{}/api/executions/{}/policy", s.url(), runs[1].id))
        .output()
        .expect("polab eval");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: Value = serde_json::from_slice(&out.stdout).expect("JSON");
    let final_return = s
        .anonymous
        .series(runs[1].id, "final/test/return")
        .await
        .expect("final")
        .value[0];
    assert_eq!(
        summary["return"]["mean"].as_f64(),
        Some(final_return),
        "{summary}"
    );
    assert_eq!(summary["episodes"], 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_store_that_fails_mid_run_costs_the_uploads_not_the_training() {
    let dir = tempfile::tempdir().expect("a directory");
    let store = dir.path().join("artifacts");
    let artifacts = Artifacts::open(&store.display().to_string())
        .await
        .expect("a local store");
    let db = database(polab_server::Dialect::Sqlite).await;
    let addr = std::net::SocketAddr::from(([127, 0, 0, 1], 0));
    let resolve = Arc::new(polab_agents::resolve_config);
    let s = serve_with(&db.url, addr, artifacts, Settings::default(), resolve).await;
    let token = worker_token(&s).await;
    let experiment = submit_tiny(&s).await;
    let mut w = worker(&s.url(), &token, &dir.path().join("work"), "w", true);
    first_epoch(&s.anonymous, experiment).await;
    // The store's directory becomes a file: every write to it fails from now on. Moved
    // aside in one step, not removed: an upload in flight can add a file while a removal
    // walks the directory, and the removal then fails.
    std::fs::rename(&store, dir.path().join("moved")).expect("moved aside");
    std::fs::write(&store, "not a directory").expect("a file in its place");
    assert!(wait_exit(&mut w, Duration::from_secs(120)).success());
    let runs = executions(&s.anonymous, experiment).await;
    assert_eq!(runs[0].state, ExecutionState::Succeeded);
    assert_complete(&s.anonymous, runs[0].id).await;
    let events = s.anonymous.events(runs[0].id).await.expect("events");
    let failed = events
        .iter()
        .filter(|e| e.body["event"] == "artifact_error")
        .count();
    assert!(failed > 0, "the failed uploads are in the events");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_resumes_on_another_machine_from_a_local_store() {
    let dir = tempfile::tempdir().expect("a directory");
    let store = dir.path().join("artifacts").display().to_string();
    resume_on_another_machine(Artifacts::open(&store).await.expect("a local store")).await;
}

/// moto's S3 server (from the tests' virtualenv, `POLAB_PYTHON`) on a free port, with a bucket.
struct Moto {
    process: Worker,
    endpoint: String,
}

fn moto() -> Moto {
    let python = std::env::var("POLAB_PYTHON")
        .expect("POLAB_PYTHON must name the tests' Python, with moto[server]: run scripts/test");
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let server = Path::new(&python).with_file_name("moto_server");
    let process = Command::new(&server)
        .args(["-H", "127.0.0.1", "-p", &port.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("{} starts: {e}", server.display()));
    Moto {
        process: Worker(process),
        endpoint: format!("http://127.0.0.1:{port}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_resumes_on_another_machine_from_an_s3_store() {
    let moto = moto();
    let http = reqwest::Client::new();
    until("moto to answer", Duration::from_secs(30), || async {
        http.put(format!("{}/polab-test", moto.endpoint))
            .send()
            .await
            .is_ok_and(|r| r.status().is_success())
    })
    .await;
    let options = [
        ("aws_endpoint", moto.endpoint.as_str()),
        ("aws_allow_http", "true"),
        ("aws_access_key_id", "test"),
        ("aws_secret_access_key", "test"),
        ("aws_region", "us-east-1"),
    ]
    .map(|(k, v)| (k.to_owned(), v.to_owned()));
    let artifacts = Artifacts::open_with("s3://polab-test/runs", options)
        .await
        .expect("the bucket opens");
    resume_on_another_machine(artifacts).await;
    drop(moto.process);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_hands_the_job_back_and_it_resumes_from_the_checkpoint() {
    let (s, _db) = platform(Duration::from_secs(10)).await;
    let token = worker_token(&s).await;
    let experiment = submit_tiny(&s).await;
    let dir = tempfile::tempdir().expect("dir");
    let mut a = worker(&s.url(), &token, dir.path(), "a", false);
    first_epoch(&s.anonymous, experiment).await;
    let stopped = Instant::now();
    a.terminate();
    assert!(
        wait_exit(&mut a, Duration::from_secs(20)).success(),
        "exit 0 after SIGTERM"
    );
    let grace = stopped.elapsed();
    let jobs = s.anonymous.jobs(experiment).await.expect("jobs");
    assert_eq!(jobs[0].state, JobState::Queued, "handed back, not failed");
    assert_eq!(
        executions(&s.anonymous, experiment).await[0].state,
        ExecutionState::Released
    );

    // The same machine claims it again and resumes where it stopped.
    let mut b = worker(&s.url(), &token, dir.path(), "b", true);
    assert!(wait_exit(&mut b, Duration::from_secs(120)).success());
    let runs = executions(&s.anonymous, experiment).await;
    assert_eq!(runs[1].state, ExecutionState::Succeeded);
    assert_complete(&s.anonymous, runs[1].id).await;
    let events = s.anonymous.events(runs[1].id).await.expect("events");
    let resumed_at = events
        .iter()
        .filter(|e| e.body["event"] == "started")
        .filter_map(|e| e.body["step"].as_u64())
        .max();
    assert!(
        resumed_at.is_some_and(|step| step > 0),
        "resumed, not restarted: {resumed_at:?}"
    );
    assert!(grace < Duration::from_secs(20), "{grace:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_exits_once_the_queue_has_stayed_empty_for_its_idle_time() {
    let (s, _db) = platform(Duration::from_secs(10)).await;
    let token = worker_token(&s).await;
    let dir = tempfile::tempdir().expect("dir");
    let started = Instant::now();
    let mut w = worker_with(
        &s.url(),
        &token,
        dir.path(),
        "w",
        &["--exit-when-idle", "4"],
    );
    // A job that arrives while it waits is trained, and the idle time starts again after it.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let experiment = submit_tiny(&s).await;
    let status = wait_exit(&mut w, Duration::from_secs(120));
    let idle = started.elapsed();
    assert!(status.success(), "{status}");
    assert_eq!(
        s.anonymous.jobs(experiment).await.expect("jobs")[0].state,
        JobState::Succeeded
    );
    let runs = executions(&s.anonymous, experiment).await;
    let ended = runs[0].ended_at.expect("ended") - runs[0].started_at;
    assert!(
        idle >= Duration::from_millis(ended as u64 + 4000),
        "exited {idle:?} after start, the job took {ended} ms"
    );
    let bad = Command::new(POLAB)
        .args(["work", "--server", &s.url(), "--exit-when-idle=-1"])
        .output()
        .expect("polab work");
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--exit-when-idle"));
}

/// An experiment whose jobs run `sh -c script`.
async fn submit_script(s: &TestServer, script: &str, seeds: &[u64]) -> ExperimentId {
    let spec = polab_server::testing::spec(serde_json::json!({
        "name": "script", "command": ["sh", "-c", script], "seeds": seeds,
        "config": {"lr": 0.5, "env": "polab/POCanon16-v0"},
    }));
    s.submitter.submit(&spec).await.expect("submitted").id
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_command_job_gets_its_config_and_its_failure_keeps_the_end_of_its_output() {
    let (s, _db) = platform(Duration::from_secs(10)).await;
    let token = worker_token(&s).await;
    // Checks what it is given: the config twice, the seed, an attempt's token (never the
    // worker's), a directory of its own; then writes a line that is not UTF-8 and one to
    // stderr, which the tail keeps in order, and exits with its seed less one.
    let script = r#"
        echo "seed $POLAB_SEED of job $POLAB_JOB_ID, attempt $POLAB_ATTEMPT"
        test "$(cat "$POLAB_CONFIG_FILE")" = "$POLAB_CONFIG" || exit 9
        case "$POLAB_CONFIG" in *'"lr":0.5'*) ;; *) exit 8 ;; esac
        case "$POLAB_TOKEN" in polab_attempt_*) ;; *) exit 7 ;; esac
        test -d "$POLAB_WORK_DIR" && test -n "$POLAB_SERVER" || exit 6
        printf 'not \377 UTF-8\n'
        echo "about to end" >&2
        exit $((POLAB_SEED - 1))"#;
    let experiment = submit_script(&s, script, &[1, 3]).await;
    let missing = polab_server::testing::spec(serde_json::json!({
        "name": "missing", "command": ["no-such-program-here", "--flag"],
    }));
    let missing = s.submitter.submit(&missing).await.expect("submitted").id;
    let dir = tempfile::tempdir().expect("dir");
    // A program that leaves a process behind, holding its output open: the job ends with the
    // program all the same, and what it left is killed. One that escaped the group (setsid)
    // and holds the output open for two minutes keeps neither the job nor the worker's exit.
    let (leftover, escaped) = (
        dir.path().join("leftover.pid"),
        dir.path().join("escaped.pid"),
    );
    let careless = format!(
        "sleep 60 & echo $! > '{}'; setsid sleep 120 & echo $! > '{}'; echo done",
        leftover.display(),
        escaped.display()
    );
    let careless = submit_script(&s, &careless, &[1]).await;
    let mut w = worker(&s.url(), &token, dir.path(), "w", true);
    let exited = wait_exit(&mut w, Duration::from_secs(60));
    if let Ok(pid) = std::fs::read_to_string(&escaped) {
        let _ = Command::new("kill").arg(pid.trim()).status();
    }
    assert!(exited.success());

    let jobs = s.anonymous.jobs(experiment).await.expect("jobs");
    assert_eq!(jobs[0].state, JobState::Succeeded, "{:?}", jobs[0].error);
    assert_eq!(jobs[1].state, JobState::Failed);
    let error = jobs[1].error.clone().unwrap_or_default();
    assert!(error.contains("exited with status 2"), "{error}");
    assert!(
        error.contains("seed 3 of job 2, attempt 1")
            && error.contains("not \u{FFFD} UTF-8\nabout to end")
            && error.ends_with("about to end"),
        "the end of its output: {error}"
    );
    let jobs = s.anonymous.jobs(missing).await.expect("jobs");
    assert_eq!(jobs[0].state, JobState::Failed);
    let error = jobs[0].error.clone().unwrap_or_default();
    assert!(
        error.contains("cannot start `no-such-program-here`"),
        "{error}"
    );
    let runs = executions(&s.anonymous, experiment).await;
    assert_eq!(runs[0].env, "polab/POCanon16-v0");
    let jobs = s.anonymous.jobs(careless).await.expect("jobs");
    assert_eq!(jobs[0].state, JobState::Succeeded, "{:?}", jobs[0].error);
    let pid = std::fs::read_to_string(&leftover).expect("the pid");
    let stat = std::fs::read_to_string(format!("/proc/{}/stat", pid.trim())).unwrap_or_default();
    assert!(
        stat.is_empty() || stat.contains(") Z "),
        "the process left behind was killed: {stat}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_reaches_a_command_which_is_killed_after_its_grace_and_the_job_is_handed_back() {
    let (s, _db) = platform(Duration::from_secs(10)).await;
    let token = worker_token(&s).await;
    let dir = tempfile::tempdir().expect("dir");
    // One program stops when asked, the other ignores SIGTERM and is killed after the grace.
    for (script, grace) in [
        (
            "trap 'echo stopping; exit 3' TERM; echo up; while :; do sleep 0.05; done",
            "30",
        ),
        ("trap '' TERM; echo up; while :; do sleep 0.05; done", "0.5"),
    ] {
        let experiment = submit_script(&s, script, &[1]).await;
        let mut w = worker_with(
            &s.url(),
            &token,
            dir.path(),
            "w",
            &["--grace-seconds", grace],
        );
        until("the command to run", Duration::from_secs(20), || async {
            s.anonymous.jobs(experiment).await.expect("jobs")[0].state == JobState::Running
        })
        .await;
        // The program is up once its output log has a line.
        let log = dir.path().join(format!(
            "job-{}/output.log",
            s.anonymous.jobs(experiment).await.expect("jobs")[0].id
        ));
        until(
            "the program's first line",
            Duration::from_secs(20),
            || async { std::fs::read_to_string(&log).is_ok_and(|t| t.contains("up")) },
        )
        .await;
        let stopped = Instant::now();
        w.terminate();
        assert!(wait_exit(&mut w, Duration::from_secs(20)).success());
        let jobs = s.anonymous.jobs(experiment).await.expect("jobs");
        assert_eq!(jobs[0].state, JobState::Queued, "handed back: {script}");
        assert_eq!(
            executions(&s.anonymous, experiment).await[0].state,
            ExecutionState::Released
        );
        let waited = stopped.elapsed();
        assert!(waited < Duration::from_secs(10), "{waited:?}: {script}");
        s.submitter.cancel(experiment).await.expect("cancelled");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancelled_command_is_stopped_and_its_job_cancelled() {
    // A lease long enough that a loaded machine's late heartbeat cannot lose it.
    let (s, _db) = platform(Duration::from_secs(3)).await;
    let token = worker_token(&s).await;
    let experiment = submit_script(&s, "while :; do sleep 0.05; done", &[1]).await;
    let dir = tempfile::tempdir().expect("dir");
    let mut w = worker(&s.url(), &token, dir.path(), "w", true);
    until("the command to run", Duration::from_secs(20), || async {
        s.anonymous.jobs(experiment).await.expect("jobs")[0].state == JobState::Running
    })
    .await;
    s.submitter.cancel(experiment).await.expect("cancelled");
    assert!(wait_exit(&mut w, Duration::from_secs(20)).success());
    let jobs = s.anonymous.jobs(experiment).await.expect("jobs");
    assert_eq!(jobs[0].state, JobState::Cancelled);
    assert_eq!(
        executions(&s.anonymous, experiment).await[0].state,
        ExecutionState::Cancelled
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn workers_ride_out_a_server_restart_and_nothing_is_lost() {
    let db = database(polab_server::Dialect::Sqlite).await;
    let settings = || Settings {
        lease: Duration::from_secs(2),
        ..Settings::default()
    };
    let resolve = || Arc::new(polab_agents::resolve_config);
    let first = serve(&db.url, settings(), resolve()).await;
    let (url, addr) = (first.url(), first.addr);
    let token = worker_token(&first).await;
    let experiment = submit_tiny(&first).await;
    let dir = tempfile::tempdir().expect("dir");
    let mut w = worker(&url, &token, dir.path(), "w", true);
    first_epoch(&first.anonymous, experiment).await;
    let _ = first.shutdown.send(());
    first
        .task
        .await
        .expect("the server task")
        .expect("a clean stop");
    // Down for longer than a lease: the worker trains on, buffering its metrics.
    tokio::time::sleep(Duration::from_secs(3)).await;
    let second = serve_at(&db.url, addr, settings(), resolve()).await;
    assert!(wait_exit(&mut w, Duration::from_secs(120)).success());
    let runs = executions(&second.anonymous, experiment).await;
    let states: Vec<_> = runs.iter().map(|e| (e.attempt, e.state)).collect();
    assert_eq!(
        states,
        [(1, ExecutionState::Succeeded)],
        "the restart cost no attempt"
    );
    assert_complete(&second.anonymous, runs[0].id).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_checks_every_job_with_the_agents_configuration() {
    let (s, _db) = platform(Duration::from_secs(10)).await;
    for (config, needle) in [
        (r#"env = "POCanon17-v0""#, "POCanon17-v0"),
        (
            r#"env = "POCanon16-v0"
agent = { encoder = { kind = "transformer" } }"#,
            "transformer",
        ),
        (
            r#"env = "POCanon16-v0"
agent = { colour = 1 }"#,
            "colour",
        ),
        (
            r#"env = "POCanon16-v0"
steps = -5"#,
            "-5",
        ),
    ] {
        let spec = toml::from_str(&format!("name = \"bad\"\n[config]\n{config}")).expect("toml");
        let err = s.submitter.submit(&spec).await.expect_err("refused");
        assert_eq!(
            err.status(),
            Some(StatusCode::UNPROCESSABLE_ENTITY),
            "{err}"
        );
        assert!(
            err.to_string().contains(needle),
            "{err} should name {needle}"
        );
    }
    // Every shipped experiment is accepted and expands to its grid, variants and seeds: so
    // many jobs, so many of them of the variant named (of none: no variants).
    for (shipped, jobs, variant, of_variant) in [
        (
            include_str!("../../../experiments/platform/canon-encoders.toml"),
            24,
            None,
            24,
        ),
        (
            include_str!("../../../experiments/platform/pid-lagrangian.toml"),
            9,
            Some("PID"),
            3,
        ),
        (
            include_str!("../../../experiments/platform/pid-lagrangian-halfcheetah.toml"),
            6,
            Some("PID"),
            3,
        ),
        (
            include_str!("../../../experiments/platform/pid-lagrangian-halfcheetah-100k.toml"),
            2,
            Some("PID"),
            1,
        ),
        (
            include_str!("../../../experiments/platform/mixed-pretraining.toml"),
            16,
            Some("demonstrations"),
            4,
        ),
        (
            include_str!("../../../experiments/platform/stacked-attention.toml"),
            4,
            None,
            4,
        ),
    ] {
        let spec: polab_api::ExperimentSpec = toml::from_str(shipped).expect("toml");
        let e = s.submitter.submit(&spec).await.expect("valid");
        assert_eq!(e.jobs.queued, jobs, "{}", spec.name);
        let variants: Vec<Value> = s
            .anonymous
            .jobs(e.id)
            .await
            .expect("jobs")
            .iter()
            .map(|j| j.params.get("variant").cloned().unwrap_or_default())
            .collect();
        let named = variants.iter().filter(|v| v.as_str() == variant).count();
        assert_eq!(named, of_variant, "{}: {variants:?}", spec.name);
        s.submitter.cancel(e.id).await.expect("cancelled");
    }
    let spec = toml::from_str(TINY).expect("toml");
    let e = s.submitter.submit(&spec).await.expect("a valid one passes");
    let job = &s.anonymous.jobs(e.id).await.expect("jobs")[0];
    let detail: Value = serde_json::to_value(job).expect("json");
    assert_eq!(detail["encoder"], "mlp");
    let config = s
        .store
        .claim(
            &polab_api::ClaimRequest {
                worker: "w".into(),
                version: "v".into(),
                image: None,
                commands: false,
            },
            Duration::from_secs(5),
        )
        .await
        .expect("claim")
        .expect("a job")
        .config;
    assert_eq!(
        config["agent"]["gamma"], 0.99,
        "defaults are resolved into the stored config"
    );
}

#[test]
fn the_demo_runs_its_queue_to_the_end() {
    let dir = tempfile::tempdir().expect("dir");
    let out = Command::new(POLAB)
        .args([
            "demo",
            "--exit-when-done",
            "--bind",
            "127.0.0.1:0",
            "--database-url",
        ])
        .arg(format!("sqlite://{}", dir.path().join("demo.db").display()))
        .env("RUST_LOG", "warn")
        .output()
        .expect("polab demo");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("serving on http://127.0.0.1:"), "{stdout}");
    assert!(stdout.contains("/api/openapi.json"), "{stdout}");
    assert!(
        stdout.contains("queued 0  running 0  succeeded 4  failed 0"),
        "{stdout}"
    );
    assert_eq!(
        stdout.lines().filter(|l| l.ends_with("succeeded")).count(),
        4,
        "{stdout}"
    );

    // The paper's figures from the demo's results, by `polab export`.
    let (_server, url, _) = serve_sqlite(&dir.path().join("demo.db"));
    let export = |args: &[&str]| {
        let out = Command::new(POLAB)
            .arg("export")
            .args(args)
            .args(["--server", &url, "--filter", "env=POCanon16-v0"])
            .current_dir(dir.path())
            .output()
            .expect("polab export");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    export(&[
        "chart",
        "--metric",
        "test/cost",
        "--smooth",
        "0.5",
        "-o",
        "cost.svg",
    ]);
    let svg = std::fs::read_to_string(dir.path().join("cost.svg")).expect("the SVG");
    assert!(
        svg.starts_with("<svg")
            && svg.contains("agent.cost_limit=none")
            && svg.contains("cost limit 5")
    );
    let csv = export(&[
        "chart",
        "--metric",
        "test/return",
        "--x",
        "index",
        "--format",
        "csv",
    ]);
    assert!(
        csv.starts_with("group,epoch,test/return,std_lo,std_hi,executions\n"),
        "{csv}"
    );
    export(&[
        "table",
        "--baseline",
        "agent.cost_limit=null",
        "-o",
        "table.tex",
    ]);
    let tex = std::fs::read_to_string(dir.path().join("table.tex")).expect("the table");
    assert!(
        tex.contains("\\toprule") && tex.contains("agent.cost\\_limit=5"),
        "{tex}"
    );
    let json: Value = serde_json::from_str(&export(&["table", "--format", "json"])).expect("JSON");
    assert_eq!(json["rows"].as_array().map(Vec::len), Some(2), "{json}");
    let bad = Command::new(POLAB)
        .args(["export", "table", "--server", &url, "--format", "svg"])
        .output()
        .expect("polab export");
    assert_eq!(bad.status.code(), Some(1), "tables are not SVG");
}

fn health(url: &str) -> std::process::Output {
    Command::new(POLAB)
        .arg("health")
        .env("POLAB_SERVER", url)
        .output()
        .expect("polab health")
}

/// `polab serve` over the SQLite file `db` on a free port, configured through the environment
/// as the server image configures it, once it answers its health check; and that answer.
fn serve_sqlite(db: &Path) -> (Worker, String, String) {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let url = format!("http://127.0.0.1:{port}");
    let server = Worker(
        Command::new(POLAB)
            .arg("serve")
            .env("POLAB_DATABASE_URL", format!("sqlite://{}", db.display()))
            .env("POLAB_BIND", format!("127.0.0.1:{port}"))
            .env("RUST_LOG", "warn")
            .spawn()
            .expect("polab serve"),
    );
    let started = Instant::now();
    let answer = loop {
        let out = health(&url);
        if out.status.success() {
            break String::from_utf8_lossy(&out.stdout).into_owned();
        }
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "the server never answered"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    (server, url, answer)
}

#[test]
fn the_server_entrypoint_answers_its_health_check_and_stops_on_sigterm() {
    let dir = tempfile::tempdir().expect("dir");
    let (mut server, url, answer) = serve_sqlite(&dir.path().join("p.db"));
    assert!(
        answer.starts_with("ok: polab") && answer.contains("sqlite"),
        "{answer}"
    );
    server.terminate();
    assert!(
        wait_exit(&mut server, Duration::from_secs(10)).success(),
        "exit 0 on SIGTERM"
    );
    assert_eq!(
        health(&url).status.code(),
        Some(1),
        "a server that is down fails the check"
    );
}

#[test]
fn a_server_whose_artifact_store_cannot_be_written_does_not_start() {
    let dir = tempfile::tempdir().expect("dir");
    let file = dir.path().join("a-file");
    std::fs::write(&file, "x").expect("a file");
    let out = Command::new(POLAB)
        .args(["serve", "--bind", "127.0.0.1:0", "--artifacts"])
        .arg(file.join("artifacts"))
        .env(
            "POLAB_DATABASE_URL",
            format!("sqlite://{}", dir.path().join("p.db").display()),
        )
        .env("RUST_LOG", "warn")
        .output()
        .expect("polab serve");
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("artifact store") && stderr.contains("a-file"),
        "{stderr}"
    );
}
