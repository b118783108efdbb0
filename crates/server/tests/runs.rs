//! Learners other than polab's agent, against both stores: jobs that run a command, whose
//! configuration is the program's own, and runs started outside the queue by their own script;
//! both report with a token that only their attempt holds.

use polab_api::{
    Batch, Client, ClientError, ExecutionFilter, Finish, Heartbeat, JobState, Outcome, Point,
    RunRequest, RunStarted,
};
use polab_server::Settings;
use polab_server::testing::{DIALECTS, TestServer, claim_request, next_claim, server, submit};
use reqwest::StatusCode;
use serde_json::{Value, json};

fn status(result: Result<impl std::fmt::Debug, ClientError>) -> Option<StatusCode> {
    result.expect_err("refused").status()
}

fn batch(attempt: u32, seq: i64) -> Batch {
    Batch {
        attempt,
        seq,
        points: vec![Point {
            name: "test/return".into(),
            idx: seq,
            step: 1000 * (seq + 1),
            wall_time: seq as f64,
            value: -100.0 + seq as f64,
        }],
        events: vec![json!({"note": "from python"})],
    }
}

async fn start(s: &TestServer, config: Value) -> (RunStarted, Client) {
    let request = RunRequest {
        name: "sac from python".into(),
        tags: vec!["python".into()],
        config,
        seed: 7,
    };
    let run = s.submitter.start_run(&request).await.expect("started");
    let client = s.anonymous.with_token(run.token.clone());
    (run, client)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_run_outside_the_queue_reports_with_its_attempts_token_alone() {
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        let (run, client) = start(&s, json!({"env": "polab/POCanon16-v0", "lr": 0.001})).await;
        assert_eq!(run.attempt, 1, "{dialect:?}");
        assert!(
            next_claim(&s, "w").await.is_none(),
            "no worker claims a run"
        );

        assert!(
            client
                .upload(run.job_id, &batch(1, 0))
                .await
                .expect("ok")
                .stored
        );
        assert!(
            !client
                .upload(run.job_id, &batch(1, 0))
                .await
                .expect("ok")
                .stored
        );
        // The last position there is is a position like any other.
        let mut last = batch(1, 5);
        last.points[0].name = "far".into();
        last.points[0].idx = i64::MAX;
        assert!(client.upload(run.job_id, &last).await.expect("ok").stored);
        client
            .heartbeat(run.job_id, &Heartbeat { attempt: 1 })
            .await
            .expect("its own lease");
        // The token is this attempt's and nothing more.
        let spec = polab_server::testing::spec(json!({"name": "x", "command": ["true"]}));
        assert_eq!(
            status(client.submit(&spec).await),
            Some(StatusCode::FORBIDDEN)
        );
        let other = polab_api::JobId(run.job_id.0 + 1);
        assert_eq!(
            status(client.heartbeat(other, &Heartbeat { attempt: 1 }).await),
            Some(StatusCode::FORBIDDEN)
        );
        assert_eq!(
            status(client.upload(run.job_id, &batch(2, 1)).await),
            Some(StatusCode::FORBIDDEN),
            "another attempt of the same job"
        );
        assert_eq!(
            status(
                s.worker
                    .start_run(&RunRequest {
                        name: "w".into(),
                        tags: vec![],
                        config: json!({}),
                        seed: 0
                    })
                    .await
            ),
            Some(StatusCode::FORBIDDEN),
            "a worker token starts no run"
        );

        let end = |outcome| Finish {
            attempt: 1,
            outcome,
            error: None,
        };
        assert_eq!(
            status(client.finish(run.job_id, &end(Outcome::Released)).await),
            Some(StatusCode::UNPROCESSABLE_ENTITY),
            "nothing would run a run handed back"
        );
        let job = client
            .finish(run.job_id, &end(Outcome::Succeeded))
            .await
            .expect("ended");
        assert_eq!(job.state, JobState::Succeeded);
        assert_eq!(job.env, "polab/POCanon16-v0", "named where polab names it");
        assert_eq!(
            status(client.upload(run.job_id, &batch(1, 1)).await),
            Some(StatusCode::UNAUTHORIZED),
            "the token ended with its attempt"
        );

        let found = s
            .anonymous
            .executions(&ExecutionFilter {
                tag: Some("python".into()),
                params: vec![("lr".into(), json!(0.001))],
                ..Default::default()
            })
            .await
            .expect("executions");
        assert_eq!(found.items.len(), 1, "its settings filter like a job's");
        assert_eq!(found.items[0].id, run.execution_id);
        let series = s
            .anonymous
            .series(run.execution_id, "test/return")
            .await
            .expect("series");
        assert_eq!(
            series.value,
            [-100.0],
            "the batch sent twice is stored once"
        );
        let far = s
            .anonymous
            .series(run.execution_id, "far")
            .await
            .expect("series");
        assert_eq!(far.idx, [i64::MAX]);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_run_whose_lease_runs_out_fails_and_never_returns_to_the_queue() {
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        let (run, client) = start(&s, json!({})).await;
        assert_eq!(
            s.store.lapse_all_leases().await.expect("lapsed"),
            1,
            "one job runs"
        );
        s.store.expire_leases().await.expect("expired");
        let job = s.store.job(run.job_id).await.expect("the job");
        assert_eq!(job.state, JobState::Failed, "{dialect:?}");
        assert!(next_claim(&s, "w").await.is_none());
        assert_eq!(
            status(client.upload(run.job_id, &batch(1, 0)).await),
            Some(StatusCode::UNAUTHORIZED),
            "a lost attempt cannot write"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_command_job_keeps_its_config_as_given_and_its_claim_carries_a_token() {
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        // The tests' resolver refuses `lr`: a command's configuration never meets it.
        let e = submit(
            &s,
            json!({"name": "sb3", "command": ["python", "train.py"],
                   "config": {"lr": 0.1, "env": "polab/POCanon16-v0"}, "seeds": [1, 2]}),
        )
        .await;
        assert_eq!(
            e.spec.command.as_deref(),
            Some(&["python".to_owned(), "train.py".to_owned()][..])
        );
        let agent = submit(
            &s,
            json!({"name": "agent", "config": {"env": "POCanon16-v0"}}),
        )
        .await;
        assert_eq!(e.jobs.queued + agent.jobs.queued, 3, "{dialect:?}");

        let mut picky = claim_request("picky");
        picky.commands = false;
        let claim = s
            .worker
            .claim(&picky)
            .await
            .expect("claim")
            .claim
            .expect("a job");
        assert_eq!(
            claim.command, None,
            "a worker that runs no commands gets the agent's job"
        );
        assert_eq!(claim.token, None, "polab's agent needs no token of its own");
        assert!(s.worker.claim(&picky).await.expect("claim").claim.is_none());

        let claim = next_claim(&s, "w").await.expect("a command's job");
        assert_eq!(
            claim.config,
            json!({"lr": 0.1, "env": "polab/POCanon16-v0", "seed": 1})
        );
        assert!(claim.command.is_some());
        let program = s
            .anonymous
            .with_token(claim.token.clone().expect("a token"));
        let stored = program
            .upload(claim.job_id, &batch(claim.attempt, 0))
            .await
            .expect("the program reports");
        assert!(stored.stored);

        for (command, needle) in [
            (json!([]), "empty"),
            (json!(["  "]), "blank"),
            (json!(["a\u{0}b"]), "NUL"),
        ] {
            let bad = polab_server::testing::spec(json!({"name": "x", "command": command}));
            let err = s.submitter.submit(&bad).await.expect_err("refused");
            assert_eq!(err.status(), Some(StatusCode::UNPROCESSABLE_ENTITY));
            assert!(err.to_string().contains(needle), "{err}");
        }
        assert_eq!(
            s.store.experiments().await.expect("list").len(),
            2,
            "nothing half-stored"
        );
    }
}
