//! The platform against both stores: submission and validation, the queue under a race of
//! workers, leases, fencing, idempotent ingest, bad input, filters, cancel, version pins and the
//! OpenAPI document. Workers here are scripted clients; real training is tested by the runner.

use std::collections::{BTreeMap, BTreeSet};

use polab_api::{
    Batch, ClaimRequest, Client, ExecutionFilter, ExecutionState, Finish, Heartbeat, JobState,
    Outcome, Point, TableRequest,
};
use polab_server::testing::{
    DIALECTS, TestServer, claim_request, finish, next_claim, server, spec, submit,
};
use polab_server::{Dialect, Settings};
use reqwest::StatusCode;
use serde_json::{Value, json};

/// Claims a job that must be there.
async fn claim_one(s: &TestServer, worker: &str) -> polab_api::Claim {
    next_claim(s, worker).await.expect("a queued job")
}

fn epoch_points(epochs: std::ops::Range<i64>) -> Vec<Point> {
    epochs
        .map(|e| Point {
            name: "test/return".into(),
            idx: e,
            step: 1000 * (e + 1),
            wall_time: e as f64,
            value: 10.0 * e as f64,
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_experiment_expands_into_jobs_and_bad_specs_store_nothing() {
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        let e = submit(
            &s,
            json!({
                "name": "canon", "tags": ["thesis"], "seeds": [1, 2, 3],
                "config": {"env": "POCanon16-v0", "steps": 100},
                "grid": {"agent.cost_limit": [10, 20]},
            }),
        )
        .await;
        assert_eq!(e.jobs.queued, 6, "{dialect:?}");
        let jobs = s.anonymous.jobs(e.id).await.expect("jobs");
        assert_eq!(jobs.len(), 6);
        assert_eq!(jobs[0].encoder, "mlp", "the resolver's default is stored");
        assert_eq!(jobs[3].params["agent.cost_limit"], json!(20));

        for (bad, needle) in [
            (
                json!({"name": "x", "config": {"env": "NoSuchEnv-v0"}}),
                "NoSuchEnv-v0",
            ),
            (
                json!({"name": "x", "config": {"env": "A", "colour": 1}}),
                "`colour`",
            ),
            (
                json!({"name": "x", "config": {"env": "A"}, "grid": {"env": ["A", "NoSuchEnv-v0"]}}),
                "job 2 (env = \"NoSuchEnv-v0\", seed = 0)",
            ),
            (
                json!({"name": "x", "config": {"env": "A"}, "seeds": []}),
                "seeds",
            ),
        ] {
            let err = s.submitter.submit(&spec(bad)).await.expect_err("refused");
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
        assert_eq!(
            s.anonymous.experiments().await.expect("list").len(),
            1,
            "{dialect:?}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn eight_workers_racing_for_200_jobs_run_each_exactly_once() {
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        let seeds: Vec<u64> = (0..200).collect();
        let e = submit(
            &s,
            json!({"name": "race", "config": {"env": "A"}, "seeds": seeds}),
        )
        .await;
        let mut workers = Vec::new();
        for w in 0..8 {
            let client = s.worker.clone();
            workers.push(tokio::spawn(async move {
                let mut ran = Vec::new();
                let request = claim_request(&format!("worker-{w}"));
                while let Some(claim) = client.claim(&request).await.expect("claim").claim {
                    let batch = Batch {
                        attempt: claim.attempt,
                        seq: 0,
                        points: epoch_points(0..3),
                        events: vec![json!({"event": "started"})],
                    };
                    client.upload(claim.job_id, &batch).await.expect("upload");
                    let finish = Finish {
                        attempt: claim.attempt,
                        outcome: Outcome::Succeeded,
                        error: None,
                    };
                    client.finish(claim.job_id, &finish).await.expect("finish");
                    ran.push(claim.job_id);
                }
                ran
            }));
        }
        let mut ran = Vec::new();
        for w in workers {
            ran.extend(w.await.expect("a worker"));
        }
        let distinct: BTreeSet<polab_api::JobId> = ran.iter().copied().collect();
        assert_eq!(ran.len(), 200, "{dialect:?}: every claim ran one job");
        assert_eq!(distinct.len(), 200, "{dialect:?}: no job ran twice");
        let done = s.anonymous.experiment(e.id).await.expect("experiment");
        assert_eq!(done.jobs.succeeded, 200);
        let all = ExecutionFilter {
            experiment: Some(e.id),
            limit: Some(1000),
            ..Default::default()
        };
        let executions = s.anonymous.executions(&all).await.expect("executions");
        assert_eq!(executions.total, 200);
        assert!(
            executions
                .items
                .iter()
                .all(|x| x.attempt == 1 && x.state == ExecutionState::Succeeded)
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_expired_lease_requeues_the_job_and_fences_out_the_old_attempt() {
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        let e = submit(
            &s,
            json!({"name": "lease", "config": {"env": "A"}, "max_attempts": 2}),
        )
        .await;
        let first = claim_one(&s, "a").await;
        let beat = Heartbeat {
            attempt: first.attempt,
        };
        assert!(
            !s.worker
                .heartbeat(first.job_id, &beat)
                .await
                .expect("alive")
                .cancel
        );
        let batch = |attempt, seq, epochs| Batch {
            attempt,
            seq,
            points: epoch_points(epochs),
            events: vec![],
        };
        s.worker
            .upload(first.job_id, &batch(first.attempt, 0, 0..2))
            .await
            .expect("upload");
        // Worker a goes silent; its lease runs out and b takes the job over.
        assert_eq!(
            s.store.lapse_all_leases().await.expect("lapsed"),
            1,
            "one job runs"
        );
        let second = claim_one(&s, "b").await;
        assert_eq!((second.job_id, second.attempt), (first.job_id, 2));
        for err in [
            s.worker
                .upload(first.job_id, &batch(1, 1, 2..3))
                .await
                .map(|_| ()),
            s.worker.heartbeat(first.job_id, &beat).await.map(|_| ()),
            s.worker
                .finish(
                    first.job_id,
                    &Finish {
                        attempt: 1,
                        outcome: Outcome::Succeeded,
                        error: None,
                    },
                )
                .await
                .map(|_| ()),
        ] {
            assert_eq!(
                err.expect_err("fenced").status(),
                Some(StatusCode::CONFLICT),
                "{dialect:?}"
            );
        }
        s.worker
            .upload(second.job_id, &batch(2, 0, 0..3))
            .await
            .expect("upload");
        let done = s
            .worker
            .finish(
                second.job_id,
                &Finish {
                    attempt: 2,
                    outcome: Outcome::Succeeded,
                    error: None,
                },
            )
            .await
            .expect("finish");
        assert_eq!(done.state, JobState::Succeeded);
        let page = s
            .anonymous
            .executions(&ExecutionFilter {
                experiment: Some(e.id),
                sort: Some("attempt".into()),
                ..Default::default()
            })
            .await
            .expect("executions");
        let states: Vec<_> = page
            .items
            .iter()
            .map(|x| (x.attempt, x.state, x.worker.as_str()))
            .collect();
        assert_eq!(
            states,
            [
                (1, ExecutionState::Lost, "a"),
                (2, ExecutionState::Succeeded, "b")
            ]
        );
        let series = s
            .anonymous
            .series(page.items[1].id, "test/return")
            .await
            .expect("series");
        assert_eq!(
            series.idx,
            [0, 1, 2],
            "the final execution holds each epoch once"
        );
        let lost = s
            .anonymous
            .series(page.items[0].id, "test/return")
            .await
            .expect("series");
        assert_eq!(
            lost.idx,
            [0, 1],
            "the lost attempt's upload after its lease is refused"
        );

        // With max_attempts expiries a job fails for good.
        let e = submit(
            &s,
            json!({"name": "flaky", "config": {"env": "A"}, "max_attempts": 1}),
        )
        .await;
        claim_one(&s, "c").await;
        assert_eq!(
            s.store.lapse_all_leases().await.expect("lapsed"),
            1,
            "one job runs"
        );
        assert!(
            s.worker
                .claim(&claim_request("d"))
                .await
                .expect("claim")
                .claim
                .is_none()
        );
        let jobs = s.anonymous.jobs(e.id).await.expect("jobs");
        assert_eq!(jobs[0].state, JobState::Failed);
        assert_eq!(jobs[0].error.as_deref(), Some("the lease expired 1 times"));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_resent_batch_is_stored_once() {
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        submit(&s, json!({"name": "resend", "config": {"env": "A"}})).await;
        let claim = claim_one(&s, "a").await;
        let batch = Batch {
            attempt: claim.attempt,
            seq: 0,
            points: epoch_points(0..5),
            events: vec![json!({"event": "started"})],
        };
        assert!(
            s.worker
                .upload(claim.job_id, &batch)
                .await
                .expect("first")
                .stored
        );
        assert!(
            !s.worker
                .upload(claim.job_id, &batch)
                .await
                .expect("again")
                .stored
        );
        // The same points under a new number (a worker that lost count) are not doubled either.
        let renumbered = Batch {
            seq: 1,
            ..batch.clone()
        };
        assert!(
            s.worker
                .upload(claim.job_id, &renumbered)
                .await
                .expect("renumbered")
                .stored
        );
        let series = s
            .anonymous
            .series(claim.execution_id, "test/return")
            .await
            .expect("series");
        assert_eq!(series.idx, [0, 1, 2, 3, 4], "{dialect:?}");
        assert_eq!(series.value, [0.0, 10.0, 20.0, 30.0, 40.0]);
        let events = s
            .anonymous
            .events(claim.execution_id)
            .await
            .expect("events");
        assert_eq!(events.len(), 2, "one event per stored batch");
    }
}

/// Sends a raw request; returns the status and the parsed JSON body.
async fn raw(
    method: reqwest::Method,
    url: String,
    token: Option<&str>,
    body: Option<String>,
) -> (StatusCode, Value) {
    let mut request = reqwest::Client::new().request(method, url);
    if let Some(token) = token {
        request = request.bearer_auth(token);
    }
    if let Some(body) = body {
        request = request
            .header("content-type", "application/json")
            .body(body);
    }
    let response = request.send().await.expect("an answer");
    let status = response.status();
    let text = response.text().await.expect("a body");
    let body = serde_json::from_str(&text).unwrap_or_else(|_| panic!("not JSON: {text}"));
    (status, body)
}

/// `GET /api/vocabulary` without a token.
async fn vocabulary(s: &TestServer) -> Value {
    let (status, words) = raw(
        reqwest::Method::GET,
        format!("{}/api/vocabulary", s.url()),
        None,
        None,
    )
    .await;
    assert_eq!(status, StatusCode::OK);
    words
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_requests_are_4xx_with_a_json_error_and_write_nothing() {
    for dialect in DIALECTS {
        let settings = Settings {
            max_body_bytes: 64 << 10,
            ..Settings::default()
        };
        let (s, _db) = server(dialect, settings).await;
        let token = polab_server::create_token(&s.store, polab_api::Role::Admin, "t")
            .await
            .expect("token")
            .token
            .expose()
            .to_owned();
        let worker = polab_server::create_token(&s.store, polab_api::Role::Worker, "w")
            .await
            .expect("token")
            .token
            .expose()
            .to_owned();
        let url = |path: &str| format!("{}{path}", s.url());
        let post = reqwest::Method::POST;
        let get = reqwest::Method::GET;
        let experiments = url("/api/experiments");
        let huge = format!(
            r#"{{"name": "big", "config": {{"env": "A"}}, "tags": ["{}"]}}"#,
            "x".repeat(100 << 10)
        );
        // Method, URL, token, body, and the status expected.
        type Case<'a> = (
            reqwest::Method,
            String,
            Option<&'a str>,
            Option<String>,
            StatusCode,
        );
        let cases: Vec<Case> = vec![
            (post.clone(), experiments.clone(), Some(&token), Some("{not json".into()), StatusCode::BAD_REQUEST),
            (post.clone(), experiments.clone(), Some(&token), Some(r#"{"name": 3}"#.into()), StatusCode::UNPROCESSABLE_ENTITY),
            (post.clone(), experiments.clone(), Some(&token), Some(r#"{"name": "x", "colour": 1}"#.into()), StatusCode::UNPROCESSABLE_ENTITY),
            (post.clone(), experiments.clone(), Some(&token), Some(huge), StatusCode::PAYLOAD_TOO_LARGE),
            (post.clone(), experiments.clone(), None, Some(r#"{"name": "x"}"#.into()), StatusCode::UNAUTHORIZED),
            (post.clone(), experiments.clone(), Some("polab_wrong"), Some(r#"{"name": "x"}"#.into()), StatusCode::UNAUTHORIZED),
            (post.clone(), experiments.clone(), Some(&worker), Some(r#"{"name": "x"}"#.into()), StatusCode::FORBIDDEN),
            (post.clone(), url("/api/jobs/claim"), None, Some(r#"{"worker": "a", "version": "v"}"#.into()), StatusCode::UNAUTHORIZED),
            (post.clone(), url("/api/jobs/12345/heartbeat"), Some(&worker), Some(r#"{"attempt": 1}"#.into()), StatusCode::CONFLICT),
            (post.clone(), url("/api/jobs/abc/heartbeat"), Some(&worker), Some(r#"{"attempt": 1}"#.into()), StatusCode::BAD_REQUEST),
            (post.clone(), url("/api/jobs/1/batches"), Some(&worker), Some(r#"{"attempt": 1, "seq": 0, "points": [{"name": "a", "idx": 0, "step": 0, "wall_time": 0, "value": 1e999}]}"#.into()), StatusCode::BAD_REQUEST),
            (post.clone(), url("/api/jobs/1/batches"), Some(&worker), Some(r#"{"attempt": 1, "seq": 0, "points": [{"name": "a", "idx": 0, "step": 0, "wall_time": 0, "value": NaN}]}"#.into()), StatusCode::BAD_REQUEST),
            (get.clone(), url("/api/experiments/999"), None, None, StatusCode::NOT_FOUND),
            (get.clone(), url("/api/executions/999"), None, None, StatusCode::NOT_FOUND),
            (get.clone(), url("/api/executions?colour=red"), None, None, StatusCode::UNPROCESSABLE_ENTITY),
            (get.clone(), url("/api/executions?limit=-1"), None, None, StatusCode::UNPROCESSABLE_ENTITY),
            (get.clone(), url("/api/executions?sort=password"), None, None, StatusCode::UNPROCESSABLE_ENTITY),
            (get.clone(), url("/api/nowhere"), None, None, StatusCode::NOT_FOUND),
        ];
        for (method, url, token, body, expected) in cases {
            let (status, json) = raw(method, url.clone(), token, body).await;
            assert_eq!(status, expected, "{dialect:?} {url}: {json}");
            assert!(
                json["error"].as_str().is_some_and(|e| !e.is_empty()),
                "{url}: {json}"
            );
        }
        // JSON cannot carry NaN; the store refuses non-finite values from any other caller.
        submit(&s, json!({"name": "nan", "config": {"env": "A"}})).await;
        let claim = claim_one(&s, "a").await;
        let mut points = epoch_points(0..3);
        points[2].value = f64::NAN;
        let bad = Batch {
            attempt: claim.attempt,
            seq: 0,
            points,
            events: vec![],
        };
        let err = s
            .store
            .ingest(claim.job_id, &bad)
            .await
            .expect_err("refused");
        assert!(err.to_string().contains("not finite"), "{err}");
        let detail = s
            .anonymous
            .execution(claim.execution_id)
            .await
            .expect("execution");
        assert!(
            detail.series.is_empty(),
            "nothing was written: {:?}",
            detail.series
        );
        assert_eq!(s.anonymous.experiments().await.expect("list").len(), 1);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn executions_filter_by_env_encoder_state_tag_and_any_hyperparameter() {
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        let canon = submit(
            &s,
            json!({
                "name": "canon", "tags": ["thesis"], "seeds": [1, 2],
                "config": {"env": "POCanon16-v0", "agent": {"cost_limit": 20.0}},
                "grid": {"agent.encoder.kind": ["mlp", "gru"]},
            }),
        )
        .await;
        submit(
            &s,
            json!({
                "name": "sail", "config": {"env": "POSail20-v0"}, "seeds": [1, 2, 3],
            }),
        )
        .await;
        let mut ran = BTreeMap::new();
        while let Some(claim) = next_claim(&s, "a").await {
            // Every third job fails, the rest succeed.
            let outcome = if ran.len() % 3 == 2 {
                Outcome::Failed
            } else {
                Outcome::Succeeded
            };
            finish(&s, &claim, outcome).await;
            ran.insert(claim.execution_id, outcome);
        }
        assert_eq!(ran.len(), 7);
        let count = |filter: ExecutionFilter| {
            let client: Client = s.anonymous.clone();
            async move { client.executions(&filter).await.expect("executions").total }
        };
        let f = ExecutionFilter::default;
        for (filter, expected) in [
            (f(), 7),
            (
                ExecutionFilter {
                    env: Some("POSail20-v0".into()),
                    ..f()
                },
                3,
            ),
            (
                ExecutionFilter {
                    encoder: Some("gru".into()),
                    ..f()
                },
                2,
            ),
            (
                ExecutionFilter {
                    tag: Some("thesis".into()),
                    ..f()
                },
                4,
            ),
            (
                ExecutionFilter {
                    state: Some(ExecutionState::Failed),
                    ..f()
                },
                2,
            ),
            (
                ExecutionFilter {
                    experiment: Some(canon.id),
                    ..f()
                },
                4,
            ),
        ] {
            assert_eq!(
                count(filter.clone()).await,
                expected,
                "{dialect:?} {filter:?}"
            );
        }
        let param = |path: &str, value: Value| ExecutionFilter {
            params: vec![(path.into(), value)],
            ..f()
        };
        // 20 matches the stored 20.0: numbers compare by value.
        assert_eq!(count(param("agent.cost_limit", json!(20))).await, 4);
        assert_eq!(count(param("seed", json!(2))).await, 3);
        assert_eq!(count(param("agent.encoder.kind", json!("mlp"))).await, 5);
        let both = ExecutionFilter {
            params: vec![
                ("seed".into(), json!(1)),
                ("agent.encoder.kind".into(), json!("gru")),
            ],
            ..f()
        };
        assert_eq!(count(both).await, 1);
        let page = s
            .anonymous
            .executions(&ExecutionFilter {
                sort: Some("seed".into()),
                limit: Some(2),
                offset: Some(1),
                ..f()
            })
            .await
            .expect("a page");
        assert_eq!(page.total, 7);
        assert_eq!(
            page.items.iter().map(|e| e.seed).collect::<Vec<_>>(),
            [1, 1]
        );
        let newest = s.anonymous.executions(&f()).await.expect("a page");
        let ids: Vec<polab_api::ExecutionId> = newest.items.iter().map(|e| e.id).collect();
        assert!(
            ids.windows(2).all(|w| w[0] > w[1]),
            "newest first by default: {ids:?}"
        );

        // Every sort key the vocabulary gives the page sorts, both ways; no other does.
        let words = vocabulary(&s).await;
        let keys = words["sort_keys"].as_array().expect("sort keys");
        assert_eq!(keys.len(), polab_api::SORT_KEYS.len());
        for key in keys {
            let key = key.as_str().expect("a key");
            for sort in [key.to_owned(), format!("-{key}")] {
                let page = s
                    .anonymous
                    .executions(&ExecutionFilter {
                        sort: Some(sort.clone()),
                        ..f()
                    })
                    .await
                    .unwrap_or_else(|e| panic!("sort={sort}: {e}"));
                assert_eq!(page.total, 7, "sort={sort}");
            }
        }
        let err = s
            .anonymous
            .executions(&ExecutionFilter {
                sort: Some("colour".into()),
                ..f()
            })
            .await
            .expect_err("an unknown sort key");
        assert_eq!(err.status(), Some(StatusCode::UNPROCESSABLE_ENTITY));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn executions_filter_and_group_by_their_variant() {
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        submit(
            &s,
            json!({
                "name": "architectures", "seeds": [1, 2],
                "config": {"env": "POCanon16-v0"},
                "variants": [
                    {"name": "MLP", "set": {"agent.encoder.kind": "mlp", "agent.encoder.layers": 3}},
                    {"name": "SA(4)", "set": {"agent.encoder.kind": "attention", "agent.encoder.heads": 4}},
                ],
            }),
        )
        .await;
        while let Some(claim) = next_claim(&s, "a").await {
            finish(&s, &claim, Outcome::Succeeded).await;
        }
        let by_variant = ExecutionFilter {
            params: vec![("variant".into(), json!("SA(4)"))],
            ..Default::default()
        };
        let found = s
            .anonymous
            .executions(&by_variant)
            .await
            .expect("executions");
        assert_eq!(found.total, 2, "{dialect:?}");
        assert!(found.items.iter().all(|e| e.encoder == "attention"));
        let table = s
            .anonymous
            .table(
                &ExecutionFilter::default(),
                &TableRequest {
                    group_by: Some(vec!["variant".into()]),
                    ..Default::default()
                },
            )
            .await
            .expect("table");
        let keys: Vec<_> = table
            .rows
            .iter()
            .map(|r| r.key["variant"].clone())
            .collect();
        assert_eq!(keys, [json!("MLP"), json!("SA(4)")], "{dialect:?}");
        assert!(table.rows.iter().all(|r| r.executions == 2));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn cancel_stops_queued_jobs_and_reaches_running_ones_by_heartbeat() {
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        let e = submit(
            &s,
            json!({"name": "c", "config": {"env": "A"}, "seeds": [1, 2, 3]}),
        )
        .await;
        let claim = claim_one(&s, "a").await;
        let after = s.submitter.cancel(e.id).await.expect("cancelled");
        assert_eq!(
            (after.jobs.cancelled, after.jobs.running),
            (2, 1),
            "{dialect:?}"
        );
        assert!(
            s.worker
                .claim(&claim_request("b"))
                .await
                .expect("claim")
                .claim
                .is_none()
        );
        let beat = s
            .worker
            .heartbeat(
                claim.job_id,
                &Heartbeat {
                    attempt: claim.attempt,
                },
            )
            .await
            .expect("beat");
        assert!(beat.cancel);
        finish(&s, &claim, Outcome::Cancelled).await;
        assert_eq!(
            s.anonymous
                .experiment(e.id)
                .await
                .expect("e")
                .jobs
                .cancelled,
            3
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_pinned_job_goes_only_to_a_worker_of_its_version_and_image() {
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        submit(
            &s,
            json!({"name": "pinned", "config": {"env": "A"}, "version": "abc123", "image": "ghcr.io/polab/worker:abc123"}),
        ).await;
        let worker = |version: &str, image: Option<&str>| ClaimRequest {
            worker: "w".into(),
            version: version.into(),
            image: image.map(str::to_owned),
            commands: true,
        };
        for other in [
            worker("def456", Some("ghcr.io/polab/worker:abc123")),
            worker("abc123", None),
        ] {
            assert!(
                s.worker.claim(&other).await.expect("claim").claim.is_none(),
                "{dialect:?} {other:?}"
            );
        }
        let claim = s
            .worker
            .claim(&worker("abc123", Some("ghcr.io/polab/worker:abc123")))
            .await
            .expect("claim")
            .claim
            .expect("its worker gets it");
        let detail = s
            .anonymous
            .execution(claim.execution_id)
            .await
            .expect("execution");
        assert_eq!(detail.execution.version, "abc123");
        assert_eq!(
            detail.execution.image.as_deref(),
            Some("ghcr.io/polab/worker:abc123")
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn reads_can_be_protected_and_the_openapi_document_matches_the_routes() {
    let (s, _db) = server(
        Dialect::Sqlite,
        Settings {
            protect_reads: true,
            ..Settings::default()
        },
    )
    .await;
    let err = s.anonymous.experiments().await.expect_err("protected");
    assert_eq!(err.status(), Some(StatusCode::UNAUTHORIZED));
    assert!(
        s.worker.experiments().await.is_ok(),
        "any valid token may read"
    );
    // The vocabulary names no data: it is open.
    let words = vocabulary(&s).await;
    let states: Vec<JobState> =
        serde_json::from_value(words["job_states"].clone()).expect("states");
    assert_eq!(states, JobState::ALL);
    let states: Vec<ExecutionState> =
        serde_json::from_value(words["execution_states"].clone()).expect("states");
    assert_eq!(states, ExecutionState::ALL);
    assert_eq!(
        words["metrics"].as_array().map(Vec::len),
        Some(polab_api::metrics::ALL.len())
    );

    let (status, doc) = raw(
        reqwest::Method::GET,
        format!("{}/api/openapi.json", s.url()),
        None,
        None,
    )
    .await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(
        doc,
        serde_json::to_value(polab_server::openapi()).expect("json")
    );
    let paths = doc["paths"].as_object().expect("paths");
    assert_eq!(paths.len(), 25, "{:?}", paths.keys().collect::<Vec<_>>());
    for (path, item) in paths {
        for method in item.as_object().expect("methods").keys() {
            let url = format!("{}{}", s.url(), path.replace("{id}", "1"));
            let method: reqwest::Method = method.to_uppercase().parse().expect("a method");
            let (_, body) = raw(method.clone(), url.clone(), None, Some("{}".into())).await;
            assert_ne!(
                body["error"],
                json!("no such route"),
                "{method} {path} is documented but not routed"
            );
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn aggregation_collapses_seeds_and_downsamples_in_the_store() {
    use polab_api::{Aggregation, XAxis};
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        submit(
            &s,
            json!({
                "name": "agg", "seeds": [1, 2, 3], "config": {"env": "A"},
                "grid": {"agent.cost_limit": [10, 20]},
            }),
        )
        .await;
        // Seed 3's runs are one epoch short; values encode the cost limit, seed and epoch.
        while let Some(claim) = next_claim(&s, "a").await {
            let limit = claim.config["agent"]["cost_limit"]
                .as_f64()
                .expect("a limit");
            let seed = claim.config["seed"].as_f64().expect("a seed");
            let epochs = if seed == 3.0 { 2 } else { 3 };
            let mut points: Vec<Point> = (0..epochs)
                .map(|e| Point {
                    name: "test/return".into(),
                    idx: e,
                    step: 1000 * (e + 1),
                    wall_time: e as f64,
                    value: limit * 10.0 + 10.0 * e as f64 + seed,
                })
                .collect();
            points.extend((0..1000).map(|i| Point {
                name: "episode/return".into(),
                idx: i,
                step: i,
                wall_time: i as f64,
                value: (i as f64 * 0.1).sin() * seed,
            }));
            let batch = Batch {
                attempt: claim.attempt,
                seq: 0,
                points,
                events: vec![],
            };
            s.worker.upload(claim.job_id, &batch).await.expect("upload");
        }
        let all = ExecutionFilter::default();
        let by_default = Aggregation {
            metric: "test/return".into(),
            x: XAxis::Index,
            ..Default::default()
        };
        let groups = s
            .anonymous
            .aggregate(&all, &by_default)
            .await
            .expect("aggregate");
        assert_eq!(
            groups.len(),
            2,
            "{dialect:?}: seeds collapsed, one group per cost limit"
        );
        let ten = &groups[0];
        assert_eq!(
            ten.key,
            json!({"agent.cost_limit": 10})
                .as_object()
                .expect("a map")
                .clone()
        );
        assert_eq!(ten.executions, 3);
        assert_eq!(ten.x, [0.0, 1.0, 2.0]);
        assert_eq!(ten.count, [3, 3, 2], "seed 3 has no epoch 2");
        assert_eq!(ten.mean, [102.0, 112.0, 121.5]);
        assert_eq!(ten.min, [101.0, 111.0, 121.0]);
        assert_eq!(ten.max, [103.0, 113.0, 122.0]);
        let expected_std = [1.0, 1.0, 0.5f64.sqrt()];
        assert!(
            ten.std
                .iter()
                .zip(expected_std)
                .all(|(a, b)| (a - b).abs() < 1e-9),
            "{:?}",
            ten.std
        );
        assert_eq!(groups[1].mean[0], 202.0);

        let together = Aggregation {
            group_by: Some(vec![]),
            ..by_default.clone()
        };
        let one = s
            .anonymous
            .aggregate(&all, &together)
            .await
            .expect("aggregate");
        assert_eq!((one.len(), one[0].count[0], one[0].mean[0]), (1, 6, 152.0));
        let by_seed = Aggregation {
            group_by: Some(vec!["seed".into()]),
            ..by_default.clone()
        };
        assert_eq!(
            s.anonymous
                .aggregate(&all, &by_seed)
                .await
                .expect("aggregate")
                .len(),
            3
        );
        let only_20 = ExecutionFilter {
            params: vec![("agent.cost_limit".into(), json!(20))],
            ..all.clone()
        };
        let filtered = s
            .anonymous
            .aggregate(&only_20, &together)
            .await
            .expect("aggregate");
        assert_eq!((filtered.len(), filtered[0].mean[0]), (1, 202.0));

        // 1000 points per run into at most 10 buckets, keeping each bucket's extremes.
        let long = Aggregation {
            metric: "episode/return".into(),
            x: XAxis::Step,
            group_by: Some(vec![]),
            buckets: Some(10),
        };
        let down = &s.anonymous.aggregate(&all, &long).await.expect("aggregate")[0];
        assert_eq!(down.x.len(), 10, "{dialect:?}: {:?}", down.x);
        assert!(down.x.windows(2).all(|w| w[0] < w[1]) && down.x[0] == 0.0);
        let top = down.max.iter().copied().fold(f64::MIN, f64::max);
        let bottom = down.min.iter().copied().fold(f64::MAX, f64::min);
        let true_max = (0..1000)
            .map(|i| (i as f64 * 0.1).sin() * 3.0)
            .fold(f64::MIN, f64::max);
        assert!((top - true_max).abs() < 1e-9 && (bottom + true_max).abs() < 1e-2);
        assert!(down.count.iter().all(|&n| n == 6));
        let episodes = Aggregation {
            x: XAxis::Episode,
            buckets: None,
            ..long
        };
        let ranked = &s
            .anonymous
            .aggregate(&all, &episodes)
            .await
            .expect("aggregate")[0];
        assert_eq!((ranked.x.len(), ranked.x[999]), (1000, 999.0));

        let bad = s
            .anonymous
            .aggregate(
                &all,
                &Aggregation {
                    buckets: Some(0),
                    ..by_default
                },
            )
            .await;
        assert_eq!(
            bad.expect_err("refused").status(),
            Some(StatusCode::UNPROCESSABLE_ENTITY)
        );
    }
}

/// What a downsampled aggregation over blocks should give: each block of 16 positions lands in
/// the bucket of its first x, buckets being equal over [0, the largest block start], each
/// bucket's x its first block's.
fn expected_from_blocks(
    runs: &[Vec<f64>],
    block_x: impl Fn(usize) -> f64,
    buckets: f64,
) -> Vec<[f64; 5]> {
    let blocks = runs[0].len() / 16;
    let width = block_x(blocks - 1) * 1.000001 / buckets;
    let mut per_bucket: BTreeMap<u64, Vec<(f64, f64, f64)>> = BTreeMap::new();
    let mut first_x: BTreeMap<u64, f64> = BTreeMap::new();
    for j in (0..blocks).rev() {
        first_x.insert((block_x(j) / width).floor() as u64, block_x(j));
    }
    for values in runs {
        let mut run: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
        for (j, block) in values.chunks(16).enumerate() {
            run.entry((block_x(j) / width).floor() as u64)
                .or_default()
                .extend(block);
        }
        for (b, v) in run {
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            let (lo, hi) = v
                .iter()
                .fold((f64::MAX, f64::MIN), |(l, h), &x| (l.min(x), h.max(x)));
            per_bucket.entry(b).or_default().push((mean, lo, hi));
        }
    }
    per_bucket
        .into_iter()
        .map(|(b, runs)| {
            let n = runs.len() as f64;
            let mean = runs.iter().map(|r| r.0).sum::<f64>() / n;
            let var = runs.iter().map(|r| (r.0 - mean).powi(2)).sum::<f64>() / (n - 1.0);
            let lo = runs.iter().map(|r| r.1).fold(f64::MAX, f64::min);
            let hi = runs.iter().map(|r| r.2).fold(f64::MIN, f64::max);
            [first_x[&b], mean, var.sqrt(), lo, hi]
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn long_series_aggregate_from_blocks_each_point_counted_once() {
    use polab_api::{Aggregation, XAxis};
    const POINTS: usize = 3200;
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        submit(
            &s,
            json!({"name": "long", "seeds": [1, 2], "config": {"env": "A"}}),
        )
        .await;
        let mut runs = Vec::new();
        while let Some(claim) = next_claim(&s, "a").await {
            let seed = claim.config["seed"].as_f64().expect("a seed");
            let values: Vec<f64> = (0..POINTS)
                .map(|i| ((i * 7919) % 1000) as f64 * seed)
                .collect();
            let point = |i: usize, value: f64| Point {
                name: "episode/return".into(),
                idx: i as i64,
                step: 2 * i as i64,
                wall_time: i as f64,
                value,
            };
            // Batches of 500 that overlap by 100 positions, the overlap with other values: a
            // point already held keeps its first value and counts once in its block.
            for (seq, start) in (0..POINTS).step_by(400).enumerate() {
                let points = (start..(start + 500).min(POINTS))
                    .map(|i| {
                        point(
                            i,
                            if i < start + 100 && start > 0 {
                                1e6
                            } else {
                                values[i]
                            },
                        )
                    })
                    .collect();
                let batch = Batch {
                    attempt: claim.attempt,
                    seq: seq as i64,
                    points,
                    events: vec![],
                };
                s.worker.upload(claim.job_id, &batch).await.expect("upload");
            }
            runs.push(values);
        }
        let all = ExecutionFilter::default();
        for (x, block_x) in [
            (XAxis::Step, (|j| 32.0 * j as f64) as fn(usize) -> f64),
            (XAxis::Episode, |j| 16.0 * j as f64),
        ] {
            let chart = Aggregation {
                metric: "episode/return".into(),
                x,
                group_by: Some(vec![]),
                buckets: Some(20),
            };
            let got = &s
                .anonymous
                .aggregate(&all, &chart)
                .await
                .expect("aggregate")[0];
            let expected = expected_from_blocks(&runs, block_x, 20.0);
            assert_eq!(got.x.len(), expected.len(), "{dialect:?} {x:?}");
            for (k, e) in expected.iter().enumerate() {
                let g = [got.x[k], got.mean[k], got.std[k], got.min[k], got.max[k]];
                assert!(
                    g.iter().zip(e).all(|(a, b)| (a - b).abs() < 1e-6),
                    "{dialect:?} {x:?} bucket {k}: got {g:?}, expected {e:?}"
                );
                assert_eq!(got.count[k], 2);
            }
        }
    }
}

/// Per bucket of steps (`width` wide) over `runs` (each a list of (step, value)): the first
/// step, the mean over runs of each run's mean there, and the extremes, from every point.
fn exact_buckets(runs: &[Vec<(i64, f64)>], width: f64) -> Vec<(f64, f64, f64, f64, u64)> {
    let mut buckets: BTreeMap<u64, Vec<(i64, f64, f64, f64)>> = BTreeMap::new();
    for run in runs {
        let mut own: BTreeMap<u64, Vec<(i64, f64)>> = BTreeMap::new();
        for &(step, value) in run {
            own.entry((step as f64 / width) as u64)
                .or_default()
                .push((step, value));
        }
        for (b, points) in own {
            let mean = points.iter().map(|p| p.1).sum::<f64>() / points.len() as f64;
            let lo = points.iter().map(|p| p.1).fold(f64::MAX, f64::min);
            let hi = points.iter().map(|p| p.1).fold(f64::MIN, f64::max);
            buckets
                .entry(b)
                .or_default()
                .push((points[0].0, mean, lo, hi));
        }
    }
    buckets
        .into_values()
        .map(|runs| {
            let first = runs.iter().map(|r| r.0).min().expect("a run") as f64;
            let mean = runs.iter().map(|r| r.1).sum::<f64>() / runs.len() as f64;
            let lo = runs.iter().map(|r| r.2).fold(f64::MAX, f64::min);
            let hi = runs.iter().map(|r| r.3).fold(f64::MIN, f64::max);
            (first, mean, lo, hi, runs.len() as u64)
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn charts_of_long_series_read_their_sketches_and_match_the_points() {
    use polab_api::{Aggregation, XAxis};
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        submit(
            &s,
            json!({"name": "sketched", "seeds": [1, 2, 3], "config": {"env": "A"}}),
        )
        .await;
        let mut runs = Vec::new();
        while let Some(claim) = next_claim(&s, "a").await {
            let seed = claim.config["seed"].as_i64().expect("a seed");
            // Two long series and a short one (charted from its points), of slowly changing
            // values, in overlapping batches whose re-sent points carry other values.
            let points = if seed == 3 { 200 } else { 6000 };
            let value = |i: i64| (i as f64 / 100.0).sin() * seed as f64 + i as f64 / 1000.0;
            let step = |i: i64| 5 * i + seed;
            for (seq, start) in (0..points).step_by(900).enumerate() {
                let batch = Batch {
                    attempt: claim.attempt,
                    seq: seq as i64,
                    points: (start..(start + 1000).min(points))
                        .map(|i| Point {
                            name: "episode/return".into(),
                            idx: i,
                            step: step(i),
                            wall_time: i as f64,
                            value: if i < start + 100 && start > 0 {
                                1e6
                            } else {
                                value(i)
                            },
                        })
                        .collect(),
                    events: vec![],
                };
                s.worker.upload(claim.job_id, &batch).await.expect("upload");
            }
            runs.push((0..points).map(|i| (step(i), value(i))).collect::<Vec<_>>());
        }
        let end = runs.iter().flatten().map(|p| p.0).max().expect("points");
        let chart = |buckets| Aggregation {
            metric: "episode/return".into(),
            x: XAxis::Step,
            group_by: Some(vec![]),
            buckets: Some(buckets),
        };
        let all = ExecutionFilter::default();
        for buckets in [500, 37] {
            let got = &s
                .anonymous
                .aggregate(&all, &chart(buckets))
                .await
                .expect("aggregate")[0];
            let expected = exact_buckets(&runs, end as f64 * 1.000001 / buckets as f64);
            assert_eq!(got.x.len(), expected.len(), "{dialect:?} {buckets}");
            let mut shared = 0;
            for (k, (first, mean, lo, hi, n)) in expected.into_iter().enumerate() {
                let at = format!("{dialect:?}, {buckets} buckets, bucket {k}");
                assert_eq!(got.count[k], n, "{at}");
                // A cell straddling two buckets is shared between them: within a cell's
                // change of value (at most 32 steps here) of what the points give.
                assert!(
                    (got.mean[k] - mean).abs() < 0.05,
                    "{at}: {} vs {mean}",
                    got.mean[k]
                );
                assert!(
                    (got.x[k] - first).abs() <= 32.0,
                    "{at}: {} vs {first}",
                    got.x[k]
                );
                // Its extremes count in each: never inside the points' (to a float's rounding),
                // and beyond them by at most a cell's change (6.4 points of slope under 0.031).
                let (below, above) = (lo - got.min[k], got.max[k] - hi);
                assert!(
                    (-1e-9..0.2).contains(&below),
                    "{at}: min {} vs {lo}",
                    got.min[k]
                );
                assert!(
                    (-1e-9..0.2).contains(&above),
                    "{at}: max {} vs {hi}",
                    got.max[k]
                );
                shared += usize::from(below > 1e-6 || above > 1e-6);
            }
            assert!(
                shared > 0,
                "{dialect:?} {buckets}: the sketches, not the points, drew it"
            );
        }
        // Buckets narrower than a cell: the points decide, as for short series.
        let fine = &s
            .anonymous
            .aggregate(&all, &chart(5000))
            .await
            .expect("aggregate")[0];
        let expected = exact_buckets(&runs, end as f64 * 1.000001 / 5000.0);
        assert_eq!(fine.x.len(), expected.len());
        assert!(
            fine.mean
                .iter()
                .zip(&expected)
                .all(|(m, e)| (m - e.1).abs() < 1e-9),
            "{dialect:?}"
        );
    }
}
