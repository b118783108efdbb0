//! The results service over HTTP: charts (SVG, pgfplots, CSV), summary tables, the metric list,
//! the LaTeX outputs through a real pdflatex, and the web pages in a real headless Chromium.

use std::path::{Path, PathBuf};
use std::process::Command;

use polab_api::{Band, Chart, ChartStyle, ExecutionFilter, Format, TableRequest, XAxis};
use polab_server::testing::{DIALECTS, TestServer, seed_results, server};
use polab_server::{Dialect, Settings};
use reqwest::StatusCode;
use serde_json::json;

fn canon() -> ExecutionFilter {
    ExecutionFilter {
        env: Some("POCanon16-v0".into()),
        ..Default::default()
    }
}

fn chart(metric: &str, style: ChartStyle) -> Chart {
    Chart {
        aggregation: polab_api::Aggregation {
            metric: metric.into(),
            x: XAxis::Step,
            group_by: None,
            buckets: Some(polab_api::CHART_BUCKETS),
        },
        style,
    }
}

async fn get(s: &TestServer, query: &str) -> reqwest::Response {
    reqwest::get(format!("{}{query}", s.url()))
        .await
        .expect("an answer")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn charts_tables_and_metrics_over_http_on_both_stores() {
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        seed_results(&s).await;
        let metrics = s.anonymous.metrics(&canon()).await.expect("metrics");
        assert_eq!(metrics.len(), 7, "{dialect:?}: {metrics:?}");
        assert_eq!(
            (metrics[0].as_str(), metrics[6].as_str()),
            ("cumulative/cost", "train/return")
        );

        let svg = get(
            &s,
            "/api/chart?env=POCanon16-v0&metric=test/cost&band=minmax&smooth=0.5",
        )
        .await;
        assert_eq!(svg.status(), StatusCode::OK);
        assert_eq!(svg.headers()["content-type"], "image/svg+xml");
        let svg = svg.text().await.expect("a body");
        assert!(
            svg.starts_with("<svg") && svg.contains("width=\"800\""),
            "{dialect:?}"
        );
        for label in [
            "agent.cost_limit=5",
            "agent.cost_limit=10",
            "cost limit 5",
            "cost limit 10",
        ] {
            assert!(svg.contains(label), "{dialect:?}: the SVG names {label}");
        }
        let csv = s
            .anonymous
            .chart(
                &canon(),
                &chart("test/return", ChartStyle::default()),
                Format::Csv,
            )
            .await
            .expect("csv");
        let rows: Vec<&str> = csv.lines().collect();
        assert_eq!(rows.len(), 1 + 2 * 6, "two groups of six epochs");
        // Limit 5 at epoch 0: seeds 1 and 2 give 51 and 52: mean 51.5, std sqrt(0.5).
        let first: Vec<&str> = rows[1].split(',').collect();
        assert_eq!(&first[..3], ["agent.cost_limit=5", "1000", "51.5"]);
        let lo: f64 = first[3].parse().expect("a number");
        assert!((lo - (51.5 - 0.5f64.sqrt())).abs() < 1e-9);
        let tex = s
            .anonymous
            .chart(
                &canon(),
                &chart(
                    "episode/return",
                    ChartStyle {
                        band: Band::None,
                        ..Default::default()
                    },
                ),
                Format::Tex,
            )
            .await
            .expect("tex");
        assert!(
            tex.contains("\\begin{axis}") && !tex.contains("-- cycle"),
            "no band"
        );
        let one = ExecutionFilter {
            id: Some(polab_api::ExecutionId(1)),
            ..Default::default()
        };
        let single = s
            .anonymous
            .chart(
                &one,
                &chart("test/return", ChartStyle::default()),
                Format::Csv,
            )
            .await;
        assert_eq!(
            single.expect("csv").lines().count(),
            1 + 6,
            "one execution, one group"
        );

        let request = TableRequest {
            group_by: None,
            baseline: vec![("agent.cost_limit".into(), json!(5))],
        };
        let table = s
            .anonymous
            .table(&canon(), &request)
            .await
            .expect("a table");
        assert_eq!(table.group_by, ["agent.cost_limit"]);
        let (five, ten) = (&table.rows[0], &table.rows[1]);
        assert!(five.baseline && !ten.baseline && five.executions == 2);
        let col = |key: &str| {
            table
                .columns
                .iter()
                .position(|c| c.key == key)
                .expect("a column")
        };
        // Final test return: 10 d + seed + 5 -> 56.5 and 106.5; training return: mean of d + e.
        assert_eq!(five.cells[col("test/return")].mean, Some(56.5));
        assert_eq!(ten.cells[col("test/return")].mean, Some(106.5));
        let relative = ten.cells[col("test/return")].relative.expect("relative");
        assert!((relative - 100.0 * 50.0 / 56.5).abs() < 1e-9);
        assert_eq!(ten.cells[col("train/return")].mean, Some(12.5));
        assert_eq!(five.cells[col("train/cost")].mean, Some(1.5));
        assert_eq!(five.cells[col("cumulative/return")].mean, Some(600.0));
        assert_eq!(five.cells[col("wall_time")].mean, Some(60.0));
        let tex = s
            .anonymous
            .table_text(&canon(), &request, Format::Tex)
            .await
            .expect("tex");
        assert!(tex.contains("agent.cost\\_limit=10 & $10"), "{tex}");
        assert!(tex.contains("106.50 \\pm 0.71$ (+88.5\\%)"), "{tex}");

        let none = get(&s, "/api/chart?metric=no/such&env=POCanon16-v0").await;
        assert_eq!(
            none.status(),
            StatusCode::NOT_FOUND,
            "{dialect:?}: no points, no chart"
        );
        for (query, why) in [
            ("/api/chart?metric=test/return&format=pdf", "unknown format"),
            (
                "/api/chart?metric=test/return&format=json",
                "charts are not JSON",
            ),
            ("/api/table?format=svg", "tables are not SVG"),
            (
                "/api/chart?metric=test/return&smooth=2",
                "smoothing out of range",
            ),
            (
                "/api/table?group_by=agent.cost_limit&baseline.agent.cost_limit=7",
                "no such group",
            ),
            ("/api/table?baseline.seed=1", "baseline not grouped by"),
            ("/api/chart?band=std", "no metric"),
        ] {
            let answer = get(&s, query).await;
            assert_eq!(
                answer.status(),
                StatusCode::UNPROCESSABLE_ENTITY,
                "{dialect:?}: {why}"
            );
            let body: serde_json::Value = answer.json().await.expect("a JSON error");
            assert!(body["error"].is_string(), "{why}");
        }
    }
}

/// Writes `source` to DIR/NAME.tex, runs pdflatex on it, and returns the PDF.
fn pdflatex(dir: &Path, name: &str, source: &str) -> PathBuf {
    std::fs::write(dir.join(format!("{name}.tex")), source).expect("write the source");
    let out = Command::new("pdflatex")
        .args([
            "-interaction=nonstopmode",
            "-halt-on-error",
            &format!("{name}.tex"),
        ])
        .current_dir(dir)
        .output()
        .expect("pdflatex runs (scripts/test installs TeX Live)");
    assert!(
        out.status.success(),
        "pdflatex failed on {name}:\n{}\n{source}",
        String::from_utf8_lossy(&out.stdout)
    );
    dir.join(format!("{name}.pdf"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn latex_figures_and_tables_compile_with_pdflatex() {
    let (s, _db) = server(Dialect::Sqlite, Settings::default()).await;
    seed_results(&s).await;
    let dir = tempfile::tempdir().expect("a directory");
    let style = ChartStyle {
        smooth: 0.3,
        title: Some("Canon_16: cost & return, 100% {seeds} #2 $".into()),
        ..Default::default()
    };
    let figures = [
        ("cost", chart("test/cost", style.clone())),
        (
            "log",
            chart(
                "cumulative/return",
                ChartStyle {
                    log_x: true,
                    log_y: true,
                    band: Band::MinMax,
                    ..style
                },
            ),
        ),
    ];
    for (name, chart) in figures {
        let tex = s
            .anonymous
            .chart(&canon(), &chart, Format::Tex)
            .await
            .expect("tex");
        let pdf = pdflatex(dir.path(), name, &tex);
        assert!(
            std::fs::metadata(&pdf).expect("a PDF").len() > 1000,
            "{name}"
        );
    }
    let request = TableRequest {
        group_by: Some(vec!["env".into(), "agent.cost_limit".into()]),
        baseline: vec![("env".into(), json!("POSail20-v0"))],
    };
    let tex = s
        .anonymous
        .table_text(&ExecutionFilter::default(), &request, Format::Tex)
        .await
        .expect("tex");
    let pdf = pdflatex(dir.path(), "table", &tex);
    assert!(std::fs::metadata(&pdf).expect("a PDF").len() > 1000);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_web_pages_work_in_headless_chromium() {
    // Reads protected, so that the page signs in; the admin token lets the script act as a
    // worker for its live chart too.
    let settings = Settings {
        protect_reads: true,
        ..Settings::default()
    };
    let (s, _db) = server(Dialect::Sqlite, settings).await;
    seed_results(&s).await;
    let token = polab_server::create_token(&s.store, polab_api::Role::Admin, "browser")
        .await
        .expect("a token")
        .token;
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let node_path = std::env::var("POLAB_NODE_PATH")
        .map(PathBuf::from)
        .unwrap_or_else(|_| root.join("target/webnode/node_modules"));
    let script = root.join("web/tests/browser.cjs");
    let url = s.url();
    let out = tokio::task::spawn_blocking(move || {
        Command::new("node")
            .arg(script)
            .env("POLAB_URL", url)
            .env("POLAB_TOKEN", token.expose())
            .env("NODE_PATH", node_path)
            .output()
            .expect("node runs (scripts/test installs playwright-core and Chromium)")
    })
    .await
    .expect("the browser test ends");
    let report = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "the browser test failed:\n{report}");
    assert!(report.contains("ok:"), "{report}");
    println!("{report}");
}
