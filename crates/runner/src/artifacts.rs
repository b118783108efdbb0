//! A job's artifacts on their way to and from the server's artifact store, so that a job
//! resumes on whichever machine claims it next and its policy outlives the machine.
//!
//! At each checkpoint the trainer's thread takes a snapshot: hard links to the checkpoint's
//! files (the trainer writes the next checkpoint beside them, never over them) and copies of
//! the run's logs, at once and for almost nothing. The uploader packs the newest snapshot into
//! two tars, the checkpoint (`checkpoint/...` and the logs) and the policy (`config.json` and
//! `actor.bpk`), hashing them as it writes, and streams each to the server. A newer snapshot
//! supersedes one still waiting; a failed upload is retried, and never stops the training.
//!
//! On a claim, a machine without the job's latest checkpoint downloads it, checks its size and
//! hash against the record, and falls back to the one before when they differ.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use polab_agents::LOGS;
use polab_api::{Artifact, ArtifactKind, ArtifactUpload, Client, ClientError, JobId};
use serde_json::{Value, json};
use sha2::{Digest, Sha256};

/// Where the trainer keeps its checkpoint in a job's directory.
const CHECKPOINT: &str = "checkpoint";
/// What a policy is made of: the files `polab eval` reads.
const POLICY_FILES: [&str; 2] = ["config.json", "actor.bpk"];
/// Snapshots and packed tars, under the job's directory.
const OUTBOX: &str = "outbox";

/// A checkpoint frozen at `step`, waiting for its upload.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Snapshot {
    pub(crate) step: u64,
    pub(crate) dir: PathBuf,
}

/// Snapshots taken by this process, so that each (with the process's id) has a directory of
/// its own: a run stopped just after an epoch's checkpoint checkpoints the same step again,
/// and the uploader's discarding the first must not take the second's files with it.
static TAKEN: AtomicU64 = AtomicU64::new(0);

/// Freezes the checkpoint the trainer just wrote into `dir`.
pub(crate) fn snapshot(dir: &Path, step: u64) -> std::io::Result<Snapshot> {
    let taken = TAKEN.fetch_add(1, Ordering::Relaxed);
    let process = std::process::id();
    let to = dir
        .join(OUTBOX)
        .join(format!("step-{step}-{process}-{taken}"));
    // A directory of this name is a process's of the same id before, left by a crash.
    if to.exists() {
        std::fs::remove_dir_all(&to)?;
    }
    let checkpoint = to.join(CHECKPOINT);
    std::fs::create_dir_all(&checkpoint)?;
    for entry in std::fs::read_dir(dir.join(CHECKPOINT))? {
        let entry = entry?;
        std::fs::hard_link(entry.path(), checkpoint.join(entry.file_name()))?;
    }
    for log in LOGS {
        let from = dir.join(log);
        if from.exists() {
            std::fs::copy(from, to.join(log))?;
        }
    }
    Ok(Snapshot { step, dir: to })
}

/// An artifact packed on disk, with what its upload names.
#[derive(Debug)]
pub(crate) struct Packed {
    pub(crate) kind: ArtifactKind,
    pub(crate) path: PathBuf,
    pub(crate) sha256: String,
}

/// Writes through to a file and hashes what passes.
struct Hashing<W> {
    out: W,
    hash: Sha256,
}

impl<W: Write> Write for Hashing<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.out.write(buf)?;
        self.hash.update(&buf[..n]);
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

/// Packs `files` (name in the tar, path on disk) into a tar at `path`; answers its hash.
fn pack(path: &Path, files: &[(String, PathBuf)]) -> std::io::Result<String> {
    let out = Hashing {
        out: BufWriter::new(File::create(path)?),
        hash: Sha256::new(),
    };
    let mut tar = tar::Builder::new(out);
    for (name, file) in files {
        tar.append_path_with_name(file, name)?;
    }
    let mut out = tar.into_inner()?;
    out.flush()?;
    Ok(format!("{:x}", out.hash.finalize()))
}

/// Packs a snapshot into its checkpoint and its policy, beside it.
pub(crate) fn pack_snapshot(snapshot: &Snapshot) -> std::io::Result<[Packed; 2]> {
    let checkpoint = snapshot.dir.join(CHECKPOINT);
    // The policy's files first: a reader after the actor stops before the replay buffer.
    let mut names: Vec<String> = std::fs::read_dir(&checkpoint)?
        .map(|e| Ok(e?.file_name().to_string_lossy().into_owned()))
        .collect::<std::io::Result<_>>()?;
    names.sort_by_key(|n| (!POLICY_FILES.contains(&n.as_str()), n.clone()));
    let mut files: Vec<(String, PathBuf)> = names
        .iter()
        .map(|n| (format!("{CHECKPOINT}/{n}"), checkpoint.join(n)))
        .collect();
    files.extend(
        LOGS.iter()
            .map(|log| (log.to_string(), snapshot.dir.join(log)))
            .filter(|(_, path)| path.exists()),
    );
    let policy: Vec<(String, PathBuf)> = POLICY_FILES
        .iter()
        .map(|n| (n.to_string(), checkpoint.join(n)))
        .collect();
    let tar = |kind: ArtifactKind, files: &[(String, PathBuf)]| -> std::io::Result<Packed> {
        let path = snapshot
            .dir
            .with_extension(format!("{}.tar", kind.as_str()));
        let sha256 = pack(&path, files)?;
        Ok(Packed { kind, path, sha256 })
    };
    Ok([
        tar(ArtifactKind::Checkpoint, &files)?,
        tar(ArtifactKind::Policy, &policy)?,
    ])
}

/// Removes a snapshot and its tars.
pub(crate) fn discard(snapshot: &Snapshot) {
    let _ = std::fs::remove_dir_all(&snapshot.dir);
    for kind in [ArtifactKind::Checkpoint, ArtifactKind::Policy] {
        let _ = std::fs::remove_file(
            snapshot
                .dir
                .with_extension(format!("{}.tar", kind.as_str())),
        );
    }
}

/// Streams a packed artifact to the server.
pub(crate) async fn upload(
    client: &Client,
    job: JobId,
    attempt: u32,
    step: u64,
    packed: &Packed,
) -> Result<Artifact, ClientError> {
    let file = tokio::fs::File::open(&packed.path)
        .await
        .map_err(ClientError::Write)?;
    let upload = ArtifactUpload {
        attempt,
        kind: packed.kind,
        step,
        sha256: packed.sha256.clone(),
    };
    client
        .upload_artifact(job, &upload, reqwest::Body::from(file))
        .await
}

/// The step of the newest checkpoint of the run in `dir`, by its event log.
pub(crate) fn local_checkpoint_step(dir: &Path) -> Option<u64> {
    if !polab_agents::checkpoint_dir(dir).ok()?.exists() {
        return None;
    }
    let text = std::fs::read_to_string(dir.join(LOGS[0])).ok()?;
    text.lines()
        .rev()
        .filter_map(|line| serde_json::from_str::<Value>(line).ok())
        .filter(|event| event["event"] == "checkpoint")
        .find_map(|event| event["step"].as_u64())
}

/// Brings the job's newest whole checkpoint from the store into `dir` when it is ahead of the
/// one there (if any). Answers notes for the execution's events: checkpoints skipped as
/// corrupt, and the one restored.
pub(crate) async fn restore(client: &Client, job: JobId, dir: &Path) -> Vec<Value> {
    let mut notes = Vec::new();
    let stored = match client
        .job_artifacts(job, Some(ArtifactKind::Checkpoint))
        .await
    {
        Ok(stored) => stored,
        Err(e) => {
            tracing::warn!(%job, error = %e, "cannot list the job's checkpoints");
            notes.push(
                json!({"event": "artifact_error", "action": "listing", "error": e.to_string()}),
            );
            return notes;
        }
    };
    let local = local_checkpoint_step(dir);
    for artifact in stored {
        if local.is_some_and(|step| step >= artifact.step) {
            break;
        }
        match fetch(client, &artifact, dir).await {
            Ok(()) => {
                tracing::info!(%job, step = artifact.step, "restored the checkpoint from the store");
                notes.push(
                    json!({"event": "restored", "artifact": artifact.id, "step": artifact.step}),
                );
                break;
            }
            Err(why) => {
                tracing::warn!(%job, artifact = %artifact.id, %why, "skipped a checkpoint");
                notes.push(json!({"event": "skipped_checkpoint", "artifact": artifact.id, "step": artifact.step, "why": why}));
            }
        }
    }
    notes
}

/// Downloads one checkpoint, checks it, and unpacks it into `dir` in place of what is there.
async fn fetch(client: &Client, artifact: &Artifact, dir: &Path) -> Result<(), String> {
    std::fs::create_dir_all(dir).map_err(|e| e.to_string())?;
    let path = dir.join("download.tar");
    let mut out = Hashing {
        out: BufWriter::new(File::create(&path).map_err(|e| e.to_string())?),
        hash: Sha256::new(),
    };
    let size = client
        .download_artifact(artifact.id, &mut out)
        .await
        .map_err(|e| e.to_string())?;
    let sha256 = format!("{:x}", out.hash.finalize());
    drop(out.out);
    let checked = if size != artifact.size {
        Err(format!("{size} bytes where {} were stored", artifact.size))
    } else if sha256 != artifact.sha256 {
        Err(format!("its SHA-256 is {sha256}, not {}", artifact.sha256))
    } else {
        unpack(&path, dir).map_err(|e| format!("unpacking: {e}"))
    };
    let _ = std::fs::remove_file(&path);
    checked
}

/// Unpacks a checkpoint or a policy tar into `dir`, replacing the checkpoint and logs there.
pub fn unpack(tar: &Path, dir: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    // A swap that a crash cut off, too: the checkpoint unpacked is the run's now.
    for stale in [CHECKPOINT, "checkpoint.tmp", "checkpoint.old"] {
        let _ = std::fs::remove_dir_all(dir.join(stale));
    }
    for log in LOGS {
        let _ = std::fs::remove_file(dir.join(log));
    }
    tar::Archive::new(File::open(tar)?).unpack(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run_dir() -> tempfile::TempDir {
        let dir = tempfile::tempdir().expect("a directory");
        let checkpoint = dir.path().join(CHECKPOINT);
        std::fs::create_dir_all(&checkpoint).expect("a checkpoint");
        for (name, body) in [
            ("replay.bin", "replay"),
            ("actor.bpk", "actor"),
            ("config.json", "{}"),
        ] {
            std::fs::write(checkpoint.join(name), body).expect("a file");
        }
        std::fs::write(
            dir.path().join("events.jsonl"),
            "{\"event\":\"checkpoint\",\"step\":100}\n{\"event\":\"checkpoint\",\"step\":200}\n",
        )
        .expect("a log");
        dir
    }

    fn entries(tar: &Path) -> Vec<String> {
        tar::Archive::new(File::open(tar).expect("a tar"))
            .entries()
            .expect("entries")
            .map(|e| {
                e.expect("an entry")
                    .path()
                    .expect("a path")
                    .display()
                    .to_string()
            })
            .collect()
    }

    #[test]
    fn a_snapshot_survives_the_next_checkpoint_and_packs_the_policy_first() {
        let dir = run_dir();
        let snapshot = snapshot(dir.path(), 200).expect("a snapshot");
        // The trainer's next checkpoint replaces the directory; the snapshot keeps its files.
        std::fs::remove_dir_all(dir.path().join(CHECKPOINT)).expect("removed");
        let [checkpoint, policy] = pack_snapshot(&snapshot).expect("packed");
        assert_eq!(
            entries(&checkpoint.path),
            [
                "checkpoint/actor.bpk",
                "checkpoint/config.json",
                "checkpoint/replay.bin",
                "events.jsonl"
            ]
        );
        assert_eq!(entries(&policy.path), ["config.json", "actor.bpk"]);
        let bytes = std::fs::read(&checkpoint.path).expect("the tar");
        assert_eq!(checkpoint.sha256, format!("{:x}", Sha256::digest(&bytes)));
        discard(&snapshot);
        assert!(!snapshot.dir.exists() && !checkpoint.path.exists());
    }

    #[test]
    fn a_second_snapshot_of_the_same_step_outlives_the_first_discarded() {
        let dir = run_dir();
        let first = snapshot(dir.path(), 200).expect("a snapshot");
        let second = snapshot(dir.path(), 200).expect("another of the same step");
        discard(&first);
        let [checkpoint, _] = pack_snapshot(&second).expect("the second packs");
        assert!(entries(&checkpoint.path).contains(&"checkpoint/actor.bpk".to_string()));
    }

    #[test]
    fn the_local_checkpoint_is_known_by_the_last_one_logged() {
        let dir = run_dir();
        assert_eq!(local_checkpoint_step(dir.path()), Some(200));
        std::fs::remove_dir_all(dir.path().join(CHECKPOINT)).expect("removed");
        assert_eq!(local_checkpoint_step(dir.path()), None);
    }

    #[test]
    fn unpacking_replaces_the_checkpoint_and_logs() {
        let from = run_dir();
        let [checkpoint, _] =
            pack_snapshot(&snapshot(from.path(), 200).expect("a snapshot")).expect("packed");
        let to = tempfile::tempdir().expect("a directory");
        std::fs::create_dir_all(to.path().join(CHECKPOINT)).expect("a stale checkpoint");
        std::fs::write(to.path().join(CHECKPOINT).join("stale.bin"), "x").expect("a file");
        unpack(&checkpoint.path, to.path()).expect("unpacked");
        assert!(!to.path().join(CHECKPOINT).join("stale.bin").exists());
        assert_eq!(
            std::fs::read_to_string(to.path().join(CHECKPOINT).join("actor.bpk")).expect("read"),
            "actor"
        );
        assert_eq!(local_checkpoint_step(to.path()), Some(200));
    }
}
