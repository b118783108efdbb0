//! The GPU path against the CPU's. From one checkpoint (the same weights, optimiser state,
//! replay buffer and random state) a run resumed on the GPU (wgpu: Burn's layers; in CI
//! Mesa's software Vulkan, lavapipe) and one resumed on the CPU (flex and polab's fused
//! layers) draw the same batches and noise, so their losses, temperatures and evaluation
//! returns agree to the rounding of the two devices' arithmetic. (It found Burn's wgpu backend
//! computing wrong targets while the learner's tasks ran on two threads: on a GPU the learner
//! keeps to one.)
//!
//! `cargo test -p polab-agents --features wgpu --test gpu` (the test needs the feature); without
//! a Vulkan (or Metal, DX12) device it fails, never skips.

use std::path::Path;

use polab_agents::events::{EpochRecord, Event};
use polab_agents::{Backend, EncoderKind, TrainConfig, Trainer, VecSink};
use polab_envs::{Params, Registry};

/// Steps of the run the checkpoint is taken from: pre-training, then one epoch of updates.
const CHECKPOINT: u64 = 24;

fn config(kind: EncoderKind, constrained: bool) -> TrainConfig {
    let mut config = TrainConfig {
        env: "POPendulum-v0".into(),
        seed: 3,
        steps: CHECKPOINT,
        epoch_length: 8,
        pretrain_steps: 16,
        ..Default::default()
    };
    config.env_params = Params::from_iter([("max_episode_steps".to_owned(), 20.into())]);
    config.eval_episodes = 1;
    config.final_eval_episodes = 2;
    config.agent.batch_size = 16;
    config.agent.encoder.kind = kind;
    config.agent.encoder.hidden = 16;
    config.agent.encoder.layers = 1;
    config.agent.cost_limit = constrained.then_some(1.0);
    config
}

/// A copy of the directory `from` at `to`.
fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("dir");
    for entry in std::fs::read_dir(from).expect("read dir") {
        let entry = entry.expect("entry");
        let target = to.join(entry.file_name());
        if entry.file_type().expect("type").is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).expect("copy");
        }
    }
}

/// The epoch after the checkpoint in `dir` and the final evaluation, resumed on `backend` from
/// a copy of it (a resumed run writes checkpoints of its own).
fn resumed(dir: &Path, backend: Backend) -> (EpochRecord, f64) {
    let copy = dir.with_extension(format!("{backend:?}"));
    copy_dir(dir, &copy);
    let device = backend.device().expect("the device");
    let mut trainer = Trainer::resume(&copy, &Registry::standard(), &device).expect("resumes");
    let mut sink = VecSink::default();
    trainer.run(&mut sink).expect("runs");
    let epoch = sink.0.iter().find_map(|e| match e {
        Event::Epoch(r) => Some(r.clone()),
        _ => None,
    });
    let finished = sink.0.iter().find_map(|e| match e {
        Event::Finished { test_return, .. } => Some(test_return.mean),
        _ => None,
    });
    std::fs::remove_dir_all(&copy).expect("cleanup");
    (
        epoch.expect("an epoch"),
        finished.expect("a final evaluation"),
    )
}

/// The CPU's `a` and the GPU's `b` of `figure` agree within [`TOLERANCE`], relative to the
/// larger of `|a|` and 0.1.
fn close(what: &str, figure: &str, a: f64, b: f64) {
    assert!(
        (a - b).abs() <= TOLERANCE * a.abs().max(0.1),
        "{what}: {figure}: CPU {a}, GPU {b}"
    );
}

/// Eight updates from the same state apart: float32 sums over batches in other orders
/// (lavapipe's differences are some hundred times smaller).
const TOLERANCE: f64 = 1e-5;

#[test]
fn a_run_resumed_on_the_gpu_follows_the_cpu() {
    let registry = Registry::standard();
    let cpu = Backend::Cpu.device().expect("cpu");
    for (kind, constrained) in [
        (EncoderKind::Mlp, true),
        (EncoderKind::Gru, false),
        (EncoderKind::Lstm, false),
        (EncoderKind::Attention, true),
    ] {
        let what = format!("{kind:?}, constrained: {constrained}");
        let dir = std::env::temp_dir().join(format!(
            "polab-gpu-{}-{kind:?}-{constrained}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let mut first =
            Trainer::new(config(kind, constrained), &registry, &cpu, Some(&dir)).expect("trainer");
        first
            .run(&mut VecSink::default())
            .expect("the run to the checkpoint");
        drop(first);
        // One more epoch of updates from the checkpoint, on each device.
        let path = dir.join("checkpoint").join("config.json");
        let mut saved: TrainConfig =
            serde_json::from_slice(&std::fs::read(&path).expect("read")).expect("json");
        saved.steps = CHECKPOINT + 8;
        std::fs::write(&path, serde_json::to_vec(&saved).expect("json")).expect("write");

        let (on_cpu, final_cpu) = resumed(&dir, Backend::Cpu);
        let (on_gpu, final_gpu) = resumed(&dir, Backend::Gpu);
        assert_eq!((on_cpu.step, on_cpu.updates), (on_gpu.step, on_gpu.updates));
        assert!(
            on_cpu.updates > 8,
            "{what}: updates before and after the checkpoint"
        );
        // Losses are means over the epoch's 8 updates.
        close(&what, "q_loss", on_cpu.q_loss, on_gpu.q_loss);
        close(&what, "actor_loss", on_cpu.actor_loss, on_gpu.actor_loss);
        close(&what, "entropy", on_cpu.entropy, on_gpu.entropy);
        close(&what, "alpha", on_cpu.alpha, on_gpu.alpha);
        if constrained {
            close(&what, "cost_q_loss", on_cpu.cost_q_loss, on_gpu.cost_q_loss);
            close(&what, "sigma", on_cpu.sigma, on_gpu.sigma);
        }
        // Deterministic evaluation episodes of 20 steps, from the same weights to rounding.
        close(
            &what,
            "test return",
            on_cpu.test_return.mean,
            on_gpu.test_return.mean,
        );
        close(&what, "final test return", final_cpu, final_gpu);
        std::fs::remove_dir_all(&dir).expect("cleanup");
    }
}
