//! Artifacts against both stores: uploads fenced by the attempt and checked against their hash,
//! downloads with it, retention, policies by step, and an experiment's deletion with its
//! objects; and the artifact store's check at start-up.

use std::time::Duration;

use polab_api::{
    Artifact, ArtifactKind, ArtifactUpload, Claim, ClientError, Outcome, SHA256_HEADER,
};
use polab_server::Settings;
use polab_server::artifacts::Artifacts;
use polab_server::testing::{DIALECTS, TestServer, finish, next_claim, server, submit};
use reqwest::StatusCode;
use serde_json::json;
use sha2::{Digest, Sha256};

fn sha256(bytes: &[u8]) -> String {
    format!("{:x}", Sha256::digest(bytes))
}

async fn upload(
    s: &TestServer,
    claim: &Claim,
    kind: ArtifactKind,
    step: u64,
    body: &[u8],
    named: &str,
) -> Result<Artifact, ClientError> {
    let upload = ArtifactUpload {
        attempt: claim.attempt,
        kind,
        step,
        sha256: named.to_owned(),
    };
    s.worker
        .upload_artifact(claim.job_id, &upload, body.to_vec().into())
        .await
}

/// The status of a call that must have been refused.
fn refused<T: std::fmt::Debug>(result: Result<T, ClientError>) -> Option<StatusCode> {
    result.expect_err("refused").status()
}

fn body(step: u64) -> Vec<u8> {
    format!("checkpoint at step {step}: ")
        .repeat(1000)
        .into_bytes()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn uploads_are_fenced_checked_kept_few_and_downloaded_whole() {
    for dialect in DIALECTS {
        let settings = Settings {
            keep_artifacts: 2,
            ..Settings::default()
        };
        let (s, _db) = server(dialect, settings).await;
        submit(&s, json!({"name": "a", "config": {"env": "POCanon16-v0"}})).await;
        let claim = next_claim(&s, "w").await.expect("a claim");

        // A body that is not what its hash says is refused, and nothing is kept.
        let wrong = upload(
            &s,
            &claim,
            ArtifactKind::Checkpoint,
            100,
            &body(100),
            &sha256(b"x"),
        )
        .await
        .expect_err("a wrong hash");
        assert_eq!(
            wrong.status(),
            Some(StatusCode::UNPROCESSABLE_ENTITY),
            "{dialect:?}"
        );
        assert!(wrong.to_string().contains("nothing was stored"), "{wrong}");
        let bad = upload(&s, &claim, ArtifactKind::Checkpoint, 100, b"x", "abc").await;
        assert_eq!(refused(bad), Some(StatusCode::UNPROCESSABLE_ENTITY));

        let mut stored = Vec::new();
        for step in [100, 200, 300] {
            let bytes = body(step);
            let artifact = upload(
                &s,
                &claim,
                ArtifactKind::Checkpoint,
                step,
                &bytes,
                &sha256(&bytes),
            )
            .await
            .expect("stored");
            assert_eq!((artifact.step, artifact.size), (step, bytes.len() as u64));
            assert_eq!(artifact.execution_id, claim.execution_id);
            stored.push(artifact);
        }
        // Two kept, newest first; the pruned one's object is gone too.
        let listed = s
            .anonymous
            .job_artifacts(claim.job_id, Some(ArtifactKind::Checkpoint))
            .await
            .expect("listed");
        let steps: Vec<u64> = listed.iter().map(|a| a.step).collect();
        assert_eq!(steps, [300, 200], "{dialect:?}");
        let gone = s
            .anonymous
            .download_artifact(stored[0].id, &mut Vec::new())
            .await;
        assert_eq!(refused(gone), Some(StatusCode::NOT_FOUND));

        // Downloads are whole, and carry their hash.
        let mut bytes = Vec::new();
        let n = s
            .anonymous
            .download_artifact(listed[0].id, &mut bytes)
            .await
            .expect("downloaded");
        assert_eq!((n, bytes.clone()), (bytes.len() as u64, body(300)));
        let response = reqwest::get(format!("{}/api/artifacts/{}", s.url(), listed[0].id))
            .await
            .expect("a download");
        assert_eq!(
            response.headers()[SHA256_HEADER].to_str().expect("text"),
            sha256(&body(300))
        );

        // Policies: the latest, or one by step.
        for step in [200, 300] {
            let bytes = format!("policy {step}").into_bytes();
            upload(
                &s,
                &claim,
                ArtifactKind::Policy,
                step,
                &bytes,
                &sha256(&bytes),
            )
            .await
            .expect("a policy");
        }
        let mut latest = Vec::new();
        s.anonymous
            .download_policy(claim.execution_id, None, &mut latest)
            .await
            .expect("the latest policy");
        assert_eq!(latest, b"policy 300");
        let mut earlier = Vec::new();
        s.anonymous
            .download_policy(claim.execution_id, Some(200), &mut earlier)
            .await
            .expect("the policy at 200");
        assert_eq!(earlier, b"policy 200");
        let missing = s
            .anonymous
            .download_policy(claim.execution_id, Some(250), &mut Vec::new())
            .await;
        assert_eq!(refused(missing), Some(StatusCode::NOT_FOUND));
        let all = s
            .anonymous
            .execution_artifacts(claim.execution_id)
            .await
            .expect("all");
        assert_eq!(all.len(), 4);

        // An attempt that no longer holds the job cannot upload: here, once it has ended.
        finish(&s, &claim, Outcome::Released).await;
        let bytes = body(400);
        let late = upload(
            &s,
            &claim,
            ArtifactKind::Checkpoint,
            400,
            &bytes,
            &sha256(&bytes),
        )
        .await;
        assert_eq!(refused(late), Some(StatusCode::CONFLICT));
        let steps: Vec<u64> = s
            .anonymous
            .job_artifacts(claim.job_id, Some(ArtifactKind::Checkpoint))
            .await
            .expect("listed")
            .iter()
            .map(|a| a.step)
            .collect();
        assert_eq!(steps, [300, 200], "the refused upload left nothing");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn deleting_an_experiment_waits_for_its_jobs_and_takes_its_artifacts() {
    for dialect in DIALECTS {
        let (s, _db) = server(dialect, Settings::default()).await;
        let admin = s.anonymous.with_token(
            polab_server::create_token(&s.store, polab_api::Role::Admin, "admin")
                .await
                .expect("a token")
                .token,
        );
        let experiment = submit(&s, json!({"name": "a", "config": {"env": "POCanon16-v0"}})).await;
        let kept = submit(&s, json!({"name": "b", "config": {"env": "POCanon16-v0"}})).await;
        let claim = next_claim(&s, "w").await.expect("a claim");
        let other = next_claim(&s, "w").await.expect("another claim");
        let bytes = body(100);
        let mine = upload(
            &s,
            &claim,
            ArtifactKind::Checkpoint,
            100,
            &bytes,
            &sha256(&bytes),
        )
        .await
        .expect("stored");
        let theirs = upload(
            &s,
            &other,
            ArtifactKind::Checkpoint,
            100,
            &bytes,
            &sha256(&bytes),
        )
        .await
        .expect("stored");

        let busy = admin.delete_experiment(experiment.id).await;
        assert_eq!(refused(busy), Some(StatusCode::CONFLICT), "{dialect:?}");
        let submitter = s.submitter.delete_experiment(experiment.id).await;
        assert_eq!(refused(submitter), Some(StatusCode::FORBIDDEN));

        finish(&s, &claim, Outcome::Succeeded).await;
        admin
            .delete_experiment(experiment.id)
            .await
            .expect("deleted");
        let gone = s.anonymous.experiment(experiment.id).await;
        assert_eq!(refused(gone), Some(StatusCode::NOT_FOUND));
        let object = s
            .anonymous
            .download_artifact(mine.id, &mut Vec::new())
            .await;
        assert_eq!(refused(object), Some(StatusCode::NOT_FOUND));
        let page = s
            .anonymous
            .executions(&polab_api::ExecutionFilter::default())
            .await
            .expect("executions");
        assert_eq!(
            page.items.len(),
            1,
            "the other experiment's execution stays"
        );
        assert_eq!(page.items[0].experiment_id, kept.id);
        let mut still = Vec::new();
        s.anonymous
            .download_artifact(theirs.id, &mut still)
            .await
            .expect("the other experiment's artifact stays");
        assert_eq!(still, bytes);
    }
}

#[tokio::test]
async fn a_store_that_cannot_be_written_is_an_error_at_once() {
    let dir = tempfile::tempdir().expect("a directory");
    let file = dir.path().join("a-file");
    std::fs::write(&file, "x").expect("a file");
    let under_a_file = file.join("artifacts");
    let e = Artifacts::open(&under_a_file.display().to_string())
        .await
        .expect_err("not a directory");
    assert!(e.to_string().contains("artifact store"), "{e}");
    // A bucket on a server that is not there: refused when opened, not at the first upload.
    let options = [
        ("aws_endpoint", "http://127.0.0.1:9"),
        ("aws_allow_http", "true"),
        ("aws_access_key_id", "k"),
        ("aws_secret_access_key", "s"),
        ("aws_region", "us-east-1"),
    ]
    .map(|(k, v)| (k.to_owned(), v.to_owned()));
    let started = std::time::Instant::now();
    let e = Artifacts::open_with("s3://no-server/polab", options)
        .await
        .expect_err("unreachable");
    assert!(e.to_string().contains("s3://no-server/polab"), "{e}");
    assert!(started.elapsed() < Duration::from_secs(60));
    let e = Artifacts::open("nosuch://bucket")
        .await
        .expect_err("unknown scheme");
    assert!(e.to_string().contains("nosuch://bucket"), "{e}");
}
