//! Executions searched by their results (`metric.SPEC` filters, sorts and columns) on both
//! stores, the series summaries that ingest keeps for them, and the live event stream.

use std::time::Duration;

use polab_api::{Batch, ExecutionFilter, MetricSpec, Outcome, Point};
use polab_server::testing::{
    DIALECTS, TestServer, finish, next_claim, seed_results, server, submit,
};
use polab_server::{Dialect, Settings};
use reqwest::StatusCode;
use serde_json::{Value, json};

fn specs(texts: &[&str]) -> Vec<MetricSpec> {
    texts.iter().map(|t| t.parse().expect("a spec")).collect()
}

/// The executions' figures of `column`, in the order the filter lists them.
async fn figures(s: &TestServer, filter: ExecutionFilter, column: &str) -> Vec<Option<f64>> {
    let page = s
        .anonymous
        .executions(&ExecutionFilter {
            columns: specs(&[column]),
            ..filter
        })
        .await
        .expect("a page");
    page.items.iter().map(|e| e.metrics[column]).collect()
}

fn filtered(texts: &[&str]) -> ExecutionFilter {
    ExecutionFilter {
        metrics: texts.iter().map(|t| t.parse().expect("a filter")).collect(),
        ..Default::default()
    }
}

fn sorted(sort: &str) -> ExecutionFilter {
    ExecutionFilter {
        sort: Some(sort.into()),
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn executions_filter_sort_and_list_by_figures_of_their_results() {
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        seed_results(&s).await;
        // Each run's last test return is 10 d + seed + 5: Canon (d 5, 10 by seeds 1, 2) and
        // Sail (d 5, seed 1).
        let best = figures(&s, sorted("-metric.test/return"), "test/return").await;
        assert_eq!(
            best,
            [107.0, 106.0, 57.0, 56.0, 56.0].map(Some),
            "{dialect:?}"
        );
        let worst = figures(&s, sorted("metric.test/return"), "test/return").await;
        assert_eq!(worst, [56.0, 56.0, 57.0, 106.0, 107.0].map(Some));
        // The test cost falls by one an epoch from d + seed: its maximum is the first.
        let most = figures(&s, sorted("-metric.max(test/cost)"), "max(test/cost)").await;
        assert_eq!(most, [12.0, 11.0, 7.0, 6.0, 6.0].map(Some));
        let least = figures(&s, sorted("metric.min(test/cost)"), "min(test/cost)").await;
        assert_eq!(least, [1.0, 1.0, 2.0, 6.0, 7.0].map(Some));
        // Means over the six epochs and over the last two.
        let mean = figures(&s, sorted("-metric.mean(test/return)"), "mean(test/return)").await;
        assert_eq!(mean, [104.5, 103.5, 54.5, 53.5, 53.5].map(Some));
        let tail = figures(&s, sorted("-id"), "mean(test/return,2)").await;
        let last = figures(&s, sorted("-id"), "test/return").await;
        for (t, l) in tail.iter().zip(&last) {
            assert_eq!(t.zip(*l).map(|(t, l)| l - t), Some(0.5), "{dialect:?}");
        }

        // Filters: several AND together; an execution without the series passes none.
        let count = |filter: ExecutionFilter| {
            let client = s.anonymous.clone();
            async move { client.executions(&filter).await.expect("a page").total }
        };
        assert_eq!(count(filtered(&["metric.test/return>100"])).await, 2);
        assert_eq!(count(filtered(&["metric.test/return>=57"])).await, 3);
        assert_eq!(count(filtered(&["metric.test/cost!=1"])).await, 3);
        assert_eq!(
            count(filtered(&[
                "metric.max(test/cost)<=7",
                "metric.test/return<57"
            ]))
            .await,
            2
        );
        assert_eq!(count(filtered(&["metric.no/such>-1e300"])).await, 0);
        let with_param = ExecutionFilter {
            params: vec![("agent.cost_limit".into(), json!(5))],
            ..filtered(&["metric.mean(test/return,3)>50"])
        };
        assert_eq!(count(with_param).await, 3);

        // Executions without the figure come last, both ways, then by id.
        for sort in ["metric.no/such", "-metric.no/such"] {
            let missing = figures(&s, sorted(sort), "no/such").await;
            assert_eq!(missing, [None; 5], "{sort}");
        }
        let page = s
            .anonymous
            .executions(&ExecutionFilter {
                sort: Some("-metric.test/return".into()),
                limit: Some(2),
                offset: Some(1),
                columns: specs(&["test/return", "mean(test/cost,1)"]),
                ..Default::default()
            })
            .await
            .expect("a page");
        assert_eq!(page.total, 5);
        let listed: Vec<_> = page.items.iter().map(|e| e.metrics.clone()).collect();
        assert_eq!(
            serde_json::to_value(&listed).expect("json"),
            json!([
                {"test/return": 106.0, "mean(test/cost,1)": 6.0},
                {"test/return": 57.0, "mean(test/cost,1)": 2.0},
            ])
        );
    }
}

async fn status_of(s: &TestServer, query: &str) -> (StatusCode, String) {
    let response = reqwest::get(format!("{}/api/executions?{query}", s.url()))
        .await
        .expect("an answer");
    let status = response.status();
    let body: Value = response.json().await.expect("a JSON body");
    (
        status,
        body["error"].as_str().unwrap_or_default().to_owned(),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn malformed_metric_filters_and_sorts_are_422s_that_name_them() {
    let (s, _db) = server(Dialect::Sqlite, Settings::default()).await;
    for (query, named) in [
        (
            "metric.final/test/return%3E=abc",
            "`abc` is not a finite number",
        ),
        ("metric.final/test/return=", "no comparison"),
        ("metric.%3E=5", "no series named"),
        ("sort=-metric.mean(x,0)", "at least 1"),
        ("sort=metric.", "no series named"),
        ("sort=-colour", "cannot sort by `colour`"),
        ("column=max()", "metric `max()`"),
    ] {
        let (status, error) = status_of(&s, query).await;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{query}: {error}");
        assert!(error.contains(named), "{query}: {error}");
    }
    let (status, error) = status_of(&s, "metric.x%3E1&column=x").await;
    assert_eq!((status, error.as_str()), (StatusCode::OK, ""));
}

/// The events of an open stream, as (event, id, data), read until `until` has been seen.
struct Events {
    response: reqwest::Response,
    pending: String,
}

impl Events {
    async fn open(s: &TestServer, last_id: Option<&str>) -> Self {
        let mut request = reqwest::Client::new().get(format!("{}/api/stream", s.url()));
        if let Some(id) = last_id {
            request = request.header("Last-Event-ID", id);
        }
        let response = request.send().await.expect("a stream");
        assert_eq!(response.status(), StatusCode::OK);
        assert_eq!(response.headers()["content-type"], "text/event-stream");
        Self {
            response,
            pending: String::new(),
        }
    }

    async fn next(&mut self) -> (String, String, Value) {
        loop {
            if let Some(end) = self.pending.find("\n\n") {
                let block: String = self.pending.drain(..end + 2).collect();
                let field = |name: &str| {
                    block
                        .lines()
                        .find_map(|l| l.strip_prefix(name))
                        .map(str::to_owned)
                };
                if let Some(event) = field("event: ") {
                    let data = field("data: ").expect("data");
                    let id = field("id: ").expect("an id");
                    return (event, id, serde_json::from_str(&data).expect("JSON data"));
                }
                continue;
            }
            let chunk = tokio::time::timeout(Duration::from_secs(10), self.response.chunk())
                .await
                .expect("an event within 10 s")
                .expect("the stream reads")
                .expect("the stream goes on");
            self.pending
                .push_str(std::str::from_utf8(&chunk).expect("UTF-8"));
        }
    }
}

fn points(name: &str, idx: std::ops::Range<i64>, value: impl Fn(i64) -> f64) -> Vec<Point> {
    idx.map(|i| Point {
        name: name.into(),
        idx: i,
        step: 10 * i,
        wall_time: i as f64,
        value: value(i),
    })
    .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_stream_tells_job_states_and_new_points_and_resumes_after_a_drop() {
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        let mut events = Events::open(&s, None).await;
        let (kind, start, _) = events.next().await;
        assert_eq!(kind, "reset", "a fresh stream starts over");
        let experiment = submit(
            &s,
            json!({"name": "live", "config": {"env": "POCanon16-v0"}}),
        )
        .await;
        let (kind, _, queued) = events.next().await;
        assert_eq!(kind, "job");
        assert_eq!(queued["state"], "queued");
        assert_eq!(queued["experiment"], json!(experiment.id.0));
        let claim = next_claim(&s, "w").await.expect("a job");
        let (_, _, running) = events.next().await;
        assert_eq!(
            running,
            json!({"job": claim.job_id.0, "experiment": experiment.id.0, "state": "running",
                   "execution": claim.execution_id.0})
        );

        // Points 0..40 of x, then a batch that re-sends 20..40 (kept at their first values) with
        // 40..60 new, and one re-sent whole: the summary counts each point once, and only new
        // points are told.
        let first = |i: i64| (i as f64 - 30.0).abs();
        let upload = |seq: i64, points: Vec<Point>| {
            let batch = Batch {
                attempt: claim.attempt,
                seq,
                points,
                events: vec![],
            };
            let worker = s.worker.clone();
            async move { worker.upload(claim.job_id, &batch).await.expect("upload") }
        };
        upload(0, points("x", 0..40, first)).await;
        let (kind, told, grown) = events.next().await;
        assert_eq!((kind.as_str(), &grown["names"]), ("points", &json!(["x"])));
        drop(events);
        let resent = [points("x", 20..40, |_| 1e6), points("x", 40..60, first)].concat();
        upload(1, resent.clone()).await;
        upload(1, resent).await;
        upload(2, points("x", 10..20, |_| -1e6)).await;
        finish(&s, &claim, Outcome::Succeeded).await;

        // Reconnecting from the last event seen gets what was missed, once, in order.
        let mut events = Events::open(&s, Some(&told)).await;
        let (kind, _, grown) = events.next().await;
        assert_eq!((kind.as_str(), &grown["names"]), ("points", &json!(["x"])));
        let (kind, _, ended) = events.next().await;
        assert_eq!(
            (kind.as_str(), &ended["state"]),
            ("job", &json!("succeeded"))
        );
        let everything = Events::open(&s, Some(&start)).await.next().await;
        assert_eq!(
            everything.2["state"], "queued",
            "from the start: the submit first"
        );

        let values: Vec<f64> = (0..60).map(first).collect();
        let mean = values.iter().sum::<f64>() / 60.0;
        let listed = s
            .anonymous
            .executions(&ExecutionFilter {
                id: Some(claim.execution_id),
                columns: specs(&["x", "max(x)", "min(x)", "mean(x)", "mean(x,5)"]),
                ..Default::default()
            })
            .await
            .expect("a page");
        let m = &listed.items[0].metrics;
        assert_eq!(m["x"], Some(first(59)), "{dialect:?}");
        assert_eq!(m["max(x)"], Some(30.0));
        assert_eq!(m["min(x)"], Some(0.0));
        assert!((m["mean(x)"].expect("a mean") - mean).abs() < 1e-9, "{m:?}");
        assert_eq!(m["mean(x,5)"], Some((55..60).map(first).sum::<f64>() / 5.0));
        let detail = s
            .anonymous
            .execution(claim.execution_id)
            .await
            .expect("detail");
        assert_eq!(detail.series[0].points, 60);

        // A client that goes costs nothing: its listener is gone with it.
        drop(events);
        let changes = s.store.changes();
        for _ in 0..100 {
            if changes.listeners() == 0 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        assert_eq!(changes.listeners(), 0, "{dialect:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_stream_is_a_read_that_a_protected_server_refuses_without_a_token() {
    let settings = Settings {
        protect_reads: true,
        ..Settings::default()
    };
    let (s, _db) = server(Dialect::Sqlite, settings).await;
    let anonymous = reqwest::get(format!("{}/api/stream", s.url()))
        .await
        .expect("an answer");
    assert_eq!(anonymous.status(), StatusCode::UNAUTHORIZED);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_stopping_server_ends_its_streams_rather_than_wait_for_their_clients() {
    let (s, _db) = server(Dialect::Sqlite, Settings::default()).await;
    let mut events = Events::open(&s, None).await;
    assert_eq!(events.next().await.0, "reset");
    s.shutdown
        .send(())
        .expect("the server listens for its shutdown");
    let stopped = tokio::time::timeout(Duration::from_secs(10), s.task)
        .await
        .expect("the server stops with a stream open");
    stopped.expect("the task ends").expect("it served");
    let end = tokio::time::timeout(Duration::from_secs(10), events.response.chunk()).await;
    assert!(matches!(end, Ok(Ok(None))), "the stream ends: {end:?}");
}
