//! Checkpoints: a run's whole state in one directory, `DIR/checkpoint/`, written beside the old
//! one and swapped in by renames, so a crash while writing leaves the previous checkpoint whole.
//!
//! Layout: `config.json` (the run's [`TrainConfig`]), the learner's burnpack files and
//! `duals.json` (see `Sac::save`), `progress.json` (counters, the current episode's actions,
//! generator state) and `replay.bin` (the replay buffer, postcard-encoded).

use std::path::{Path, PathBuf};

use burn::prelude::Device;

use crate::replay::ReplayBuffer;
use crate::sac::{Dims, Sac, SacConfig};
use crate::train::{Progress, TrainConfig, TrainError};

fn current(dir: &Path) -> PathBuf {
    dir.join("checkpoint")
}

fn io(what: &str, path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Checkpoint(format!("{what} {}: {e}", path.display()))
}

/// Writes a checkpoint of the run into `dir/checkpoint`, replacing the previous one atomically.
pub(crate) fn save(
    dir: &Path,
    config: &TrainConfig,
    sac: &Sac,
    replay: &ReplayBuffer,
    progress: &Progress,
) -> Result<(), TrainError> {
    let fresh = dir.join("checkpoint.tmp");
    let old = dir.join("checkpoint.old");
    for stale in [&fresh, &old] {
        if stale.exists() {
            std::fs::remove_dir_all(stale).map_err(|e| io("removing", stale, e))?;
        }
    }
    std::fs::create_dir_all(&fresh).map_err(|e| io("creating", &fresh, e))?;
    let write = |name: &str, bytes: Vec<u8>| {
        let path = fresh.join(name);
        std::fs::write(&path, bytes).map_err(|e| io("writing", &path, e))
    };
    let json = |e: serde_json::Error| TrainError::Checkpoint(format!("encoding: {e}"));
    write(
        "config.json",
        serde_json::to_vec_pretty(config).map_err(json)?,
    )?;
    write("progress.json", serde_json::to_vec(progress).map_err(json)?)?;
    write(
        "replay.bin",
        postcard::to_stdvec(replay)
            .map_err(|e| TrainError::Checkpoint(format!("encoding replay: {e}")))?,
    )?;
    sac.save(&fresh).map_err(TrainError::Checkpoint)?;
    let target = current(dir);
    if target.exists() {
        std::fs::rename(&target, &old).map_err(|e| io("moving", &target, e))?;
    }
    std::fs::rename(&fresh, &target).map_err(|e| io("moving", &fresh, e))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(|e| io("removing", &old, e))?;
    }
    Ok(())
}

/// The configuration of the run checkpointed in `dir`.
pub(crate) fn read_config(dir: &Path) -> Result<TrainConfig, TrainError> {
    let path = current(dir).join("config.json");
    let bytes = std::fs::read(&path).map_err(|e| io("reading", &path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| io("parsing", &path, e))
}

/// The learner, replay buffer and progress of the run checkpointed in `dir`.
pub(crate) fn load(
    dir: &Path,
    config: SacConfig,
    dims: Dims,
    device: &Device,
) -> Result<(Sac, ReplayBuffer, Progress), TrainError> {
    let root = current(dir);
    let read = |name: &str| {
        let path = root.join(name);
        std::fs::read(&path).map_err(|e| io("reading", &path, e))
    };
    let progress: Progress = serde_json::from_slice(&read("progress.json")?)
        .map_err(|e| io("parsing", &root.join("progress.json"), e))?;
    let replay: ReplayBuffer = postcard::from_bytes(&read("replay.bin")?)
        .map_err(|e| io("decoding", &root.join("replay.bin"), e))?;
    let sac = Sac::load(config, dims, device, &root).map_err(TrainError::Checkpoint)?;
    Ok((sac, replay, progress))
}
