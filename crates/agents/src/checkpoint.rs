//! Checkpoints: a run's whole state in one directory, `DIR/checkpoint/`, written beside the old
//! one, synced to disk and swapped in by renames, so a crash while writing leaves the previous
//! checkpoint whole, and a crash between the renames leaves the new one, which the next read
//! or write moves into place (see [`checkpoint_dir`]).
//!
//! Layout: `config.json` (the run's configuration), the learner's burnpack files (networks,
//! targets, optimizer states) and `duals.json` (alpha, sigma, the update count),
//! `progress.json` (the training loop's counters, the current episode's actions, generator
//! state), `replay.bin` (the replay buffer, postcard-encoded) and, where the heuristic's
//! experience is kept apart, `demos.bin` (its buffer). The configuration and the
//! progress are the training loop's; this module stores what it is given.

use std::path::{Path, PathBuf};

use burn::prelude::Module;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::duals::{Alpha, Sigma};
use crate::error::CheckpointError;
use crate::experience::Replay;
use crate::replay::ReplayBuffer;
use crate::sac::{Sac, Safety};

/// The checkpoint being written, and the one it replaces while the two are swapped.
const FRESH: &str = "checkpoint.tmp";
const OLD: &str = "checkpoint.old";

/// Where the checkpoint of the run in `dir` is, `dir/checkpoint` (it may not exist), after
/// finishing a swap that a crash cut off between its renames: then `checkpoint` is missing
/// and `checkpoint.old` is there, and `checkpoint.tmp` is whole (the first rename comes after
/// it is written and synced), so it is the newest state. Whoever looks for a run's checkpoint
/// looks through this.
pub fn checkpoint_dir(dir: &Path) -> Result<PathBuf, CheckpointError> {
    let target = dir.join("checkpoint");
    let (fresh, old) = (dir.join(FRESH), dir.join(OLD));
    if !target.exists() && old.exists() && fresh.exists() {
        std::fs::rename(&fresh, &target).map_err(|e| io("moving", &fresh, e))?;
        #[cfg(unix)]
        sync(dir)?;
        std::fs::remove_dir_all(&old).map_err(|e| io("removing", &old, e))?;
    }
    Ok(target)
}

/// Flushes `path` (a file, or on Unix a directory's entries) to the disk, so that a checkpoint
/// survives a machine that loses power after the process has exited.
fn sync(path: &Path) -> Result<(), CheckpointError> {
    let file = std::fs::File::open(path).map_err(|e| io("opening", path, e))?;
    file.sync_all().map_err(|e| io("syncing", path, e))
}

fn io(action: &'static str, path: &Path, source: std::io::Error) -> CheckpointError {
    CheckpointError::Io {
        action,
        path: path.to_path_buf(),
        source,
    }
}

fn format(action: &'static str, path: &Path, e: impl std::fmt::Display) -> CheckpointError {
    CheckpointError::Format {
        action,
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// Writes a checkpoint of the run into `dir/checkpoint`, replacing the previous one atomically.
pub(crate) fn save(
    dir: &Path,
    config: &impl Serialize,
    sac: &Sac,
    replay: &Replay,
    progress: &impl Serialize,
) -> Result<(), CheckpointError> {
    let target = checkpoint_dir(dir)?;
    let (fresh, old) = (dir.join(FRESH), dir.join(OLD));
    for stale in [&fresh, &old] {
        if stale.exists() {
            std::fs::remove_dir_all(stale).map_err(|e| io("removing", stale, e))?;
        }
    }
    std::fs::create_dir_all(&fresh).map_err(|e| io("creating", &fresh, e))?;
    let write = |name: &str, bytes: Result<Vec<u8>, String>| {
        let path = fresh.join(name);
        let bytes = bytes.map_err(|e| format("encoding", &path, e))?;
        std::fs::write(&path, bytes).map_err(|e| io("writing", &path, e))
    };
    let text = |e: serde_json::Error| e.to_string();
    write(
        "config.json",
        serde_json::to_vec_pretty(config).map_err(text),
    )?;
    write("progress.json", serde_json::to_vec(progress).map_err(text))?;
    let buffer = |buffer: &ReplayBuffer| postcard::to_stdvec(buffer).map_err(|e| e.to_string());
    write(REPLAY, buffer(&replay.main))?;
    if let Some(demos) = &replay.demos {
        write(DEMOS, buffer(demos))?;
    }
    save_learner(sac, &fresh)?;
    for entry in std::fs::read_dir(&fresh).map_err(|e| io("listing", &fresh, e))? {
        sync(&entry.map_err(|e| io("listing", &fresh, e))?.path())?;
    }
    #[cfg(unix)]
    sync(&fresh)?;
    if target.exists() {
        std::fs::rename(&target, &old).map_err(|e| io("moving", &target, e))?;
    }
    std::fs::rename(&fresh, &target).map_err(|e| io("moving", &fresh, e))?;
    #[cfg(unix)]
    sync(dir)?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(|e| io("removing", &old, e))?;
    }
    Ok(())
}

/// The configuration of the run checkpointed in `dir`.
pub(crate) fn read_config<C: DeserializeOwned>(dir: &Path) -> Result<C, CheckpointError> {
    let path = checkpoint_dir(dir)?.join("config.json");
    let bytes = std::fs::read(&path).map_err(|e| io("reading", &path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| format("parsing", &path, e))
}

/// The replay buffers of a checkpoint: the main one, and the heuristic's where it has its own.
pub(crate) type Buffers = (ReplayBuffer, Option<ReplayBuffer>);

/// `sac` restored to the learner, and the replay buffers and progress, of the run checkpointed
/// in `dir`. `sac` must be built for the checkpoint's configuration: every weight, optimizer
/// state and dual is overwritten, so its seed does not matter. With `demos` (the
/// configuration keeps the heuristic's experience apart) its buffer must be there too: a run
/// resumed without it would sample every batch from one buffer.
pub(crate) fn load<P: DeserializeOwned>(
    dir: &Path,
    sac: Sac,
    demos: bool,
) -> Result<(Sac, Buffers, P), CheckpointError> {
    let root = checkpoint_dir(dir)?;
    let read = |name: &str| {
        let path = root.join(name);
        std::fs::read(&path).map_err(|e| io("reading", &path, e))
    };
    let progress: P = serde_json::from_slice(&read("progress.json")?)
        .map_err(|e| format("parsing", &root.join("progress.json"), e))?;
    let buffer = |name: &str| -> Result<ReplayBuffer, CheckpointError> {
        postcard::from_bytes(&read(name)?).map_err(|e| format("decoding", &root.join(name), e))
    };
    let main = buffer(REPLAY)?;
    let demos = demos.then(|| buffer(DEMOS)).transpose()?;
    let sac = load_learner(sac, &root)?;
    Ok((sac, (main, demos), progress))
}

/// Where a policy's files are in `dir`: a policy's own directory (`config.json` and
/// `actor.bpk`, what a policy artifact unpacks to), or a run's directory with a checkpoint.
fn policy_root(dir: &Path) -> Result<PathBuf, CheckpointError> {
    let checkpoint = checkpoint_dir(dir)?;
    Ok(if checkpoint.join(ACTOR.file).exists() {
        checkpoint
    } else {
        dir.to_path_buf()
    })
}

/// The configuration of the policy in `dir` (see [`policy_root`]).
pub(crate) fn read_policy_config<C: DeserializeOwned>(dir: &Path) -> Result<C, CheckpointError> {
    let path = policy_root(dir)?.join("config.json");
    let bytes = std::fs::read(&path).map_err(|e| io("reading", &path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| format("parsing", &path, e))
}

/// `sac` with the actor of the policy in `dir`; the rest of it untouched.
pub(crate) fn load_actor(dir: &Path, mut sac: Sac) -> Result<Sac, CheckpointError> {
    sac.actor = ACTOR.load(&policy_root(dir)?, sac.actor)?;
    Ok(sac)
}

/// The dual variables and counters of a checkpoint.
#[derive(Serialize, Deserialize)]
struct Duals {
    alpha: Alpha,
    sigma: Option<Sigma>,
    updates: u64,
}

/// Where a part of the learner is kept: its name in errors and its file.
struct Part {
    name: &'static str,
    file: &'static str,
}

const ACTOR: Part = Part::new("actor", "actor.bpk");
const CRITIC: Part = Part::new("critic", "critic.bpk");
const TARGET: Part = Part::new("target", "critic_target.bpk");
const ACTOR_OPTIM: Part = Part::new("actor optimizer", "actor_optim.bpk");
const CRITIC_OPTIM: Part = Part::new("critic optimizer", "critic_optim.bpk");
const COST_CRITIC: Part = Part::new("cost critic", "cost_critic.bpk");
const COST_TARGET: Part = Part::new("cost target", "cost_critic_target.bpk");
const COST_OPTIM: Part = Part::new("cost optimizer", "cost_critic_optim.bpk");
const DUALS: &str = "duals.json";
const REPLAY: &str = "replay.bin";
/// The heuristic's replay buffer, where it has one of its own.
const DEMOS: &str = "demos.bin";

impl Part {
    const fn new(name: &'static str, file: &'static str) -> Self {
        Self { name, file }
    }

    /// Runs `record` on this part's file in `dir`, naming the part in its error.
    fn record<T>(
        &self,
        action: &'static str,
        dir: &Path,
        record: impl FnOnce(&Path) -> Result<T, burn::store::RecordError>,
    ) -> Result<T, CheckpointError> {
        let path = dir.join(self.file);
        record(&path).map_err(|source| CheckpointError::Record {
            action,
            part: self.name,
            path,
            source,
        })
    }

    fn save(&self, dir: &Path, module: &impl Module) -> Result<(), CheckpointError> {
        self.record("saving", dir, |path| module.clone().save_file(path))
    }

    fn load<M: Module>(&self, dir: &Path, module: M) -> Result<M, CheckpointError> {
        self.record("loading", dir, |path| module.try_load_file(path))
    }
}

/// Writes the learner's networks, targets, optimizer states and duals into `dir`.
fn save_learner(sac: &Sac, dir: &Path) -> Result<(), CheckpointError> {
    ACTOR.save(dir, &sac.actor)?;
    CRITIC.save(dir, &sac.critic)?;
    TARGET.save(dir, &sac.target)?;
    ACTOR_OPTIM.record("saving", dir, |path| sac.actor_optim.save(path))?;
    CRITIC_OPTIM.record("saving", dir, |path| sac.critic_optim.save(path))?;
    if let Some(s) = &sac.safety {
        COST_CRITIC.save(dir, &s.critic)?;
        COST_TARGET.save(dir, &s.target)?;
        COST_OPTIM.record("saving", dir, |path| s.optim.save(path))?;
    }
    let duals = Duals {
        alpha: sac.alpha.clone(),
        sigma: sac.safety.as_ref().map(|s| s.sigma.clone()),
        updates: sac.updates,
    };
    let path = dir.join(DUALS);
    let json = serde_json::to_vec_pretty(&duals).map_err(|e| format("encoding", &path, e))?;
    std::fs::write(&path, json).map_err(|e| io("writing", &path, e))
}

/// `sac` with what [`save_learner`] wrote into `dir`.
fn load_learner(mut sac: Sac, dir: &Path) -> Result<Sac, CheckpointError> {
    sac.actor = ACTOR.load(dir, sac.actor)?;
    sac.critic = CRITIC.load(dir, sac.critic)?;
    sac.target = TARGET.load(dir, sac.target)?;
    sac.actor_optim = ACTOR_OPTIM.record("loading", dir, |path| sac.actor_optim.load(path))?;
    sac.critic_optim = CRITIC_OPTIM.record("loading", dir, |path| sac.critic_optim.load(path))?;
    let path = dir.join(DUALS);
    let json = std::fs::read(&path).map_err(|e| io("reading", &path, e))?;
    let duals: Duals = serde_json::from_slice(&json).map_err(|e| format("parsing", &path, e))?;
    sac.alpha = duals.alpha;
    sac.updates = duals.updates;
    if let Some(s) = sac.safety.take() {
        let sigma = duals.sigma.ok_or(CheckpointError::MissingSigma { path })?;
        sac.safety = Some(Safety {
            critic: COST_CRITIC.load(dir, s.critic)?,
            target: COST_TARGET.load(dir, s.target)?,
            optim: COST_OPTIM.record("loading", dir, |path| s.optim.load(path))?,
            sigma,
            limit: s.limit,
        });
    }
    Ok(sac)
}
