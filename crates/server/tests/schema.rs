//! The schema on both stores: the two migration sets stay in step, the `state` columns take only
//! the states polab_api names, and the migration that added those checks kept every row.

use std::borrow::Cow;
use std::collections::BTreeSet;
use std::path::PathBuf;

use polab_api::{ExecutionFilter, ExecutionId, ExecutionState, ExperimentId, JobId, JobState};
use polab_server::testing::{DIALECTS, database};
use polab_server::{Dialect, Store};
use sqlx::migrate::Migrator;
use sqlx::{AnyConnection, Connection, Row};

fn migrations(dialect: Dialect) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../migrations")
        .join(dialect.name())
}

/// A connection to the test database at `url`, creating a SQLite file if there is none.
async fn connect(url: &str) -> AnyConnection {
    sqlx::any::install_default_drivers();
    let create = if url.starts_with("sqlite:") {
        "?mode=rwc"
    } else {
        ""
    };
    AnyConnection::connect(&format!("{url}{create}"))
        .await
        .expect("the database opens")
}

/// Every table's columns, each with whether it takes NULL, and the indexes made by name.
async fn schema(
    dialect: Dialect,
    url: &str,
) -> (BTreeSet<(String, String, bool)>, BTreeSet<String>) {
    let (columns, indexes) = match dialect {
        Dialect::Postgres => (
            "SELECT CAST(table_name AS TEXT) AS t, CAST(column_name AS TEXT) AS c, \
             CAST(CASE WHEN is_nullable = 'YES' THEN 1 ELSE 0 END AS BIGINT) AS nullable \
             FROM information_schema.columns \
             WHERE table_schema = current_schema() AND table_name <> '_sqlx_migrations'",
            // The indexes behind primary keys and UNIQUE constraints are PostgreSQL's own.
            "SELECT CAST(indexname AS TEXT) AS name FROM pg_indexes \
             WHERE schemaname = current_schema() \
             AND indexname NOT IN (SELECT conname FROM pg_constraint)",
        ),
        // SQLite's integer primary key (the rowid) is never NULL though not declared NOT NULL.
        Dialect::Sqlite => (
            "SELECT m.name AS t, p.name AS c, \
             CAST(CASE WHEN p.\"notnull\" = 0 AND p.pk = 0 THEN 1 ELSE 0 END AS BIGINT) AS nullable \
             FROM sqlite_master m JOIN pragma_table_info(m.name) p \
             WHERE m.type = 'table' AND m.name NOT LIKE 'sqlite_%' \
             AND m.name <> '_sqlx_migrations'",
            "SELECT name FROM sqlite_master WHERE type = 'index' AND sql IS NOT NULL",
        ),
    };
    let mut conn = connect(url).await;
    let columns = sqlx::query(columns)
        .fetch_all(&mut conn)
        .await
        .expect("the columns")
        .iter()
        .map(|r| {
            (
                r.get::<String, _>("t"),
                r.get::<String, _>("c"),
                r.get::<i64, _>("nullable") == 1,
            )
        })
        .collect();
    let indexes = sqlx::query(indexes)
        .fetch_all(&mut conn)
        .await
        .expect("the indexes")
        .iter()
        .map(|r| r.get::<String, _>("name"))
        .collect();
    (columns, indexes)
}

#[tokio::test]
async fn both_migration_sets_have_the_same_files_and_build_the_same_tables() {
    let names = |dialect| -> BTreeSet<String> {
        std::fs::read_dir(migrations(dialect))
            .expect("the migrations")
            .map(|e| {
                e.expect("an entry")
                    .file_name()
                    .to_string_lossy()
                    .into_owned()
            })
            .collect()
    };
    assert_eq!(names(Dialect::Postgres), names(Dialect::Sqlite));

    let mut schemas = Vec::new();
    for dialect in DIALECTS {
        let db = database(dialect).await;
        Store::connect(&db.url).await.expect("the store migrates");
        schemas.push(schema(dialect, &db.url).await);
    }
    let (columns, indexes) = &schemas[0];
    assert!(
        columns.contains(&("jobs".into(), "state".into(), false)),
        "{columns:?}"
    );
    assert!(indexes.contains("jobs_queue"), "{indexes:?}");
    assert_eq!(schemas[0], schemas[1], "postgres, then sqlite");
}

/// A new experiment row; its id.
async fn experiment(conn: &mut AnyConnection) -> i64 {
    sqlx::query(
        "INSERT INTO experiments (name, spec, created_at) \
         VALUES ('x', '{\"name\": \"x\"}', 0) RETURNING id",
    )
    .fetch_one(&mut *conn)
    .await
    .expect("an experiment")
    .get("id")
}

/// Inserts a job of `experiment` in `state`.
async fn insert_job(
    conn: &mut AnyConnection,
    experiment: i64,
    state: &str,
) -> Result<i64, sqlx::Error> {
    Ok(sqlx::query(
        "INSERT INTO jobs (experiment_id, state, priority, max_attempts, env, encoder, seed, \
         params, config, created_at, updated_at) \
         VALUES ($1, $2, 0, 3, 'POCanon16-v0', 'mlp', 1, '{}', '{\"seed\": 1}', 0, 0) RETURNING id",
    )
    .bind(experiment)
    .bind(state)
    .fetch_one(&mut *conn)
    .await?
    .get("id"))
}

/// Inserts an execution of `job`'s attempt `attempt` in `state`.
async fn insert_execution(
    conn: &mut AnyConnection,
    experiment: i64,
    job: i64,
    attempt: i64,
    state: &str,
) -> Result<i64, sqlx::Error> {
    Ok(sqlx::query(
        "INSERT INTO executions (job_id, experiment_id, attempt, state, worker, version, env, \
         encoder, seed, started_at) \
         VALUES ($1, $2, $3, $4, 'w', 'test', 'POCanon16-v0', 'mlp', 1, 0) RETURNING id",
    )
    .bind(job)
    .bind(experiment)
    .bind(attempt)
    .bind(state)
    .fetch_one(&mut *conn)
    .await?
    .get("id"))
}

#[tokio::test]
async fn the_database_refuses_a_state_that_polab_api_does_not_name() {
    for dialect in DIALECTS {
        let db = database(dialect).await;
        Store::connect(&db.url).await.expect("the store migrates");
        let mut conn = connect(&db.url).await;
        let e = experiment(&mut conn).await;
        let mut job = 0;
        for state in JobState::ALL {
            job = insert_job(&mut conn, e, state.as_str())
                .await
                .unwrap_or_else(|err| panic!("{dialect:?} refused job state {state:?}: {err}"));
        }
        let err = insert_job(&mut conn, e, "paused")
            .await
            .expect_err("an unknown job state");
        assert!(
            err.to_string().contains("CHECK") || err.to_string().contains("check"),
            "{err}"
        );
        for (attempt, state) in (1..).zip(ExecutionState::ALL) {
            insert_execution(&mut conn, e, job, attempt, state.as_str())
                .await
                .unwrap_or_else(|err| {
                    panic!("{dialect:?} refused execution state {state:?}: {err}")
                });
        }
        insert_execution(&mut conn, e, job, 99, "queued")
            .await
            .expect_err("executions are never queued");
        sqlx::query("UPDATE jobs SET state = 'Running' WHERE id = $1")
            .bind(job)
            .execute(&mut conn)
            .await
            .expect_err("states are lowercase");
    }
}

#[tokio::test]
async fn the_state_checks_migration_keeps_every_job_and_execution() {
    for dialect in DIALECTS {
        let db = database(dialect).await;
        let mut before = Migrator::new(migrations(dialect))
            .await
            .expect("the migrations");
        let checks = before
            .migrations
            .iter()
            .position(|m| m.description == "state checks")
            .expect("the state checks migration");
        before.migrations = Cow::Owned(before.migrations[..checks].to_vec());
        let mut conn = connect(&db.url).await;
        before.run(&mut conn).await.expect("the earlier migrations");
        let e = experiment(&mut conn).await;
        let queued = insert_job(&mut conn, e, "queued").await.expect("a job");
        let running = insert_job(&mut conn, e, "running").await.expect("a job");
        let lost = insert_execution(&mut conn, e, running, 1, "lost")
            .await
            .expect("an execution");
        let live = insert_execution(&mut conn, e, running, 2, "running")
            .await
            .expect("an execution");
        sqlx::query(
            "INSERT INTO points (execution_id, name, idx, step, wall_time, value) \
             VALUES ($1, 'test/return', 0, 10, 1.0, 5.0)",
        )
        .bind(live)
        .execute(&mut conn)
        .await
        .expect("a point");
        conn.close().await.expect("closed");

        let store = Store::connect(&db.url).await.expect("the store migrates");
        let jobs = store.jobs(ExperimentId(e)).await.expect("the jobs");
        let states: Vec<_> = jobs.iter().map(|j| (j.id, j.state)).collect();
        assert_eq!(
            states,
            [
                (JobId(queued), JobState::Queued),
                (JobId(running), JobState::Running)
            ],
            "{dialect:?}"
        );
        let executions = store
            .executions(&ExecutionFilter {
                experiment: Some(ExperimentId(e)),
                sort: Some("id".into()),
                ..Default::default()
            })
            .await
            .expect("the executions");
        let states: Vec<_> = executions.items.iter().map(|x| (x.id, x.state)).collect();
        assert_eq!(
            states,
            [
                (ExecutionId(lost), ExecutionState::Lost),
                (ExecutionId(live), ExecutionState::Running)
            ]
        );
        let series = store
            .series(ExecutionId(live), "test/return")
            .await
            .expect("the series");
        assert_eq!(series.value, [5.0]);
        if dialect == Dialect::Sqlite {
            let mut conn = connect(&db.url).await;
            let broken = sqlx::query("PRAGMA foreign_key_check")
                .fetch_all(&mut conn)
                .await
                .expect("the check");
            assert!(broken.is_empty(), "{} rows lost their parent", broken.len());
        }
        insert_job(&mut connect(&db.url).await, e, "paused")
            .await
            .expect_err("the check holds after the migration");
    }
}
