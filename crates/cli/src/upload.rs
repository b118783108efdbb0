//! `polab upload DIR`: sends a run that polab's Python package kept on disk (no server, or one
//! that could not be reached) to a server, as a new run.
//!
//! The directory holds `run.json` (name, tags, config, seed), `batches/NNNNNNNN.json` (points
//! and events, in order) and, once the run ended, `end.json` (its outcome). Every file is read
//! and checked before anything is sent, so a malformed one costs nothing on the server. A run
//! that a server already holds whole (`uploaded.json`) is sent again only when asked.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use polab_api::{Batch, Finish, Heartbeat, Outcome, Point, RunRequest};
use serde::Deserialize;
use serde_json::Value;

use crate::platform::{ServerArgs, runtime};

/// `polab upload`.
#[derive(Debug, clap::Args)]
pub struct UploadArgs {
    /// The run's directory, as polab's Python package writes it.
    dir: PathBuf,
    /// Send it even though a server already holds it (`uploaded.json`): as another run.
    #[arg(long)]
    again: bool,
    #[command(flatten)]
    server: ServerArgs,
}

/// `uploaded.json`: where the run already is, once a server holds all of it.
#[derive(Debug, Deserialize)]
struct UploadedFile {
    server: String,
    execution_id: i64,
}

/// One batch file: its points and events (its number is its name's).
#[derive(Debug, Deserialize)]
struct BatchFile {
    #[serde(default)]
    points: Vec<Point>,
    #[serde(default)]
    events: Vec<Value>,
}

/// `end.json`: how the run ended.
#[derive(Debug, Deserialize)]
struct EndFile {
    outcome: Outcome,
    #[serde(default)]
    error: Option<String>,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("in {}", path.display()))
}

/// The batch files in order of their numbers; a name that is no number is an error.
fn batch_files(dir: &Path) -> anyhow::Result<Vec<(u64, PathBuf)>> {
    let batches = dir.join("batches");
    if !batches.exists() {
        return Ok(Vec::new());
    }
    let mut files = Vec::new();
    for entry in
        std::fs::read_dir(&batches).with_context(|| format!("reading {}", batches.display()))?
    {
        let path = entry?.path();
        // A batch being written is a temporary file, renamed when whole: not a batch yet.
        if path.extension().and_then(|e| e.to_str()) != Some("json") {
            continue;
        }
        let number = path
            .file_stem()
            .and_then(|s| s.to_str())
            .and_then(|s| s.parse::<u64>().ok())
            .with_context(|| format!("{} is not named by a batch number", path.display()))?;
        files.push((number, path));
    }
    files.sort();
    Ok(files)
}

/// `polab upload`.
pub fn run(args: UploadArgs) -> anyhow::Result<()> {
    let dir = &args.dir;
    let uploaded = dir.join("uploaded.json");
    if uploaded.exists() && !args.again {
        let held: UploadedFile = read_json(&uploaded)?;
        anyhow::bail!(
            "{} is on {} already, as execution {}: --again sends it as another run",
            dir.display(),
            held.server,
            held.execution_id
        );
    }
    let request: RunRequest = read_json(&dir.join("run.json"))?;
    let batches = batch_files(dir)?
        .into_iter()
        .map(|(_, path)| read_json::<BatchFile>(&path))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let end_path = dir.join("end.json");
    let end = if end_path.exists() {
        read_json::<EndFile>(&end_path)?
    } else {
        EndFile {
            outcome: Outcome::Failed,
            error: Some("the run ended without a word (no end.json)".into()),
        }
    };
    let points: usize = batches.iter().map(|b| b.points.len()).sum();
    runtime()?.block_on(async {
        let client = args.server.client();
        let run = client.start_run(&request).await?;
        let client = client.with_token(run.token.clone());
        let beat_every = Duration::from_secs_f64(run.lease_seconds / 3.0);
        let mut last_beat = Instant::now();
        for (seq, file) in batches.into_iter().enumerate() {
            if last_beat.elapsed() >= beat_every {
                client
                    .heartbeat(
                        run.job_id,
                        &Heartbeat {
                            attempt: run.attempt,
                        },
                    )
                    .await?;
                last_beat = Instant::now();
            }
            let batch = Batch {
                attempt: run.attempt,
                seq: seq as i64,
                points: file.points,
                events: file.events,
            };
            client
                .upload(run.job_id, &batch)
                .await
                .with_context(|| format!("uploading batch {seq}"))?;
        }
        let finish = Finish {
            attempt: run.attempt,
            outcome: end.outcome,
            error: end.error,
        };
        client.finish(run.job_id, &finish).await?;
        outln!(
            "uploaded {} as execution {} of experiment {}: {points} points, {:?}",
            dir.display(),
            run.execution_id,
            run.experiment_id,
            end.outcome
        );
        Ok(())
    })
}
