//! The benchmarks. `polab bench agents`: the learner's speed per encoder, window length,
//! attention blocks and constraint; `polab bench replay`: the memory of a replay buffer; `polab bench ingest`
//! ([`ingest`]): the server's ingest and reads.
//!
//! `bench agents` takes two timings per cell: one `Sac::update` alone (a batch sampled from a replay buffer of real
//! transitions, the sampling untimed), and the training loop as `Trainer::run` interleaves it
//! after pre-training: act, step the environment, store the step, sample a batch, update.
//! `--json` prints the fields that `bench/sac_torch.py` prints for its PyTorch twin, so that
//! `scripts/bench-agents` can compare the two.

use std::time::Instant;

use anyhow::Context;
use clap::{Args, Subcommand};
use polab_agents::{Backend, Dims, EncoderKind, ReplayBuffer, Sac, SacConfig};
use polab_envs::{Env, RandomController, Registry, Window, rollout};
use rand::SeedableRng;

use crate::train::BackendArg;

mod ingest;
mod results;

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Gradient steps and actions per second of the learner, on an environment's sizes.
    Agents(AgentsArgs),
    /// Metric points the server ingests per second, and the time to read a long series back.
    Ingest(ingest::IngestArgs),
    /// The results service at scale: thousands of executions with long series, searched,
    /// sorted, aggregated and tabulated over HTTP.
    Results(results::ResultsArgs),
    /// The memory a replay buffer filled by random actions takes, against the windows it
    /// stands for.
    Replay(ReplayArgs),
}

#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// Environment to step (its window length L is the id's).
    #[arg(long, default_value = "POFlowers320-v0")]
    env: String,
    /// Transitions to store.
    #[arg(long, default_value_t = 400_000)]
    steps: usize,
}

#[derive(Debug, Args)]
pub struct AgentsArgs {
    /// Environment whose observation and action sizes the networks get, and that the
    /// training loop steps.
    #[arg(long, default_value = "POCanon16-v0")]
    env: String,
    /// Encoders to measure.
    #[arg(long, value_delimiter = ',', default_value = "mlp,lstm,gru,attention")]
    encoders: Vec<EncoderKind>,
    /// Window lengths L to measure.
    #[arg(long, value_delimiter = ',', default_value = "2,4,8,16,32,40")]
    lengths: Vec<usize>,
    /// Without (`no`) and with (`yes`) a cost limit, that is twin cost critics and sigma.
    #[arg(long, value_delimiter = ',', default_value = "no,yes", value_parser = yes_no)]
    constrained: Vec<bool>,
    /// Width of every hidden layer.
    #[arg(long, default_value_t = 256)]
    hidden: usize,
    /// Attention heads.
    #[arg(long, default_value_t = 2)]
    heads: usize,
    /// Attention's stacked blocks to measure (0: the single layer); other encoders have none.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    blocks: Vec<usize>,
    /// The width of the blocks' frame embedding.
    #[arg(long, default_value_t = 16)]
    block_width: usize,
    /// Batch size.
    #[arg(long, default_value_t = 256)]
    batch: usize,
    /// Timed gradient steps per cell (after 3 untimed ones).
    #[arg(long, default_value_t = 20)]
    updates: usize,
    /// Timed steps of the training loop per cell (act, environment step, update); 0 skips it.
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// One JSON object per cell and line instead of the table.
    #[arg(long)]
    json: bool,
    /// Compute backend.
    #[arg(long, value_enum, default_value = "cpu")]
    backend: BackendArg,
}

fn yes_no(s: &str) -> Result<bool, String> {
    match s.to_ascii_lowercase().as_str() {
        "yes" | "true" => Ok(true),
        "no" | "false" => Ok(false),
        _ => Err(format!("`{s}` is neither yes nor no")),
    }
}

pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Agents(args) => agents(args),
        BenchCommand::Ingest(args) => ingest::run(args),
        BenchCommand::Results(args) => results::run(args),
        BenchCommand::Replay(args) => replay(args),
    }
}

/// Fills a replay buffer with `args.steps` transitions of random actions and prints its
/// resident memory: the buffer keeps each frame once and cuts windows out when sampling, so it
/// grows with steps x H, not steps x L x H.
fn replay(args: ReplayArgs) -> anyhow::Result<()> {
    let registry = Registry::standard();
    let spec = registry.spec(&args.env)?;
    let env = registry.make(&spec.id)?;
    let (obs, action, len) = (
        env.observation_space().dim(),
        env.action_space().dim(),
        spec.seq_length,
    );
    let before = resident_bytes()?;
    let mut episode = Episode {
        env,
        window: Window::new(len, obs),
    };
    let mut replay = ReplayBuffer::new(len, obs, action, None);
    let first = episode.env.reset(Some(0))?;
    episode.window.reset(first);
    replay.start_episode(first);
    let (mut random, mut act) = (RandomController::new(0), vec![0.0; action]);
    let started = Instant::now();
    for _ in 0..args.steps {
        polab_envs::Controller::act(&mut random, &episode.window, &mut act);
        episode.step(&act, &mut replay)?;
    }
    let filled = started.elapsed();
    let grown = resident_bytes()?.saturating_sub(before);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
    let started = Instant::now();
    let batch = replay.sample(256, &mut rng);
    let sampled = started.elapsed();
    let mib = |bytes: f64| bytes / (1024.0 * 1024.0);
    let frame_bytes = (replay.frames() * obs * 4) as f64;
    let windows_bytes = (replay.len() * 2 * len * obs * 4) as f64;
    outln!(
        "{} (L = {len}, H = {obs}, |A| = {action}): {} transitions, {} frames stored in {:.1} s",
        spec.id,
        replay.len(),
        replay.frames(),
        filled.as_secs_f64()
    );
    outln!(
        "resident memory grew by {:.1} MiB ({:.0} bytes per transition); the frames alone are \
         {:.1} MiB; storing each transition's window and next window would take {:.1} MiB",
        mib(grown as f64),
        grown as f64 / replay.len() as f64,
        mib(frame_bytes),
        mib(windows_bytes)
    );
    outln!(
        "a batch of {} windows ({} x {len} x {obs}) is cut out in {:.1} ms",
        batch.size,
        batch.size,
        sampled.as_secs_f64() * 1e3
    );
    Ok(())
}

/// This process's resident memory, from `/proc/self/statm` (Linux, pages of 4 KiB).
fn resident_bytes() -> anyhow::Result<usize> {
    let statm = std::fs::read_to_string("/proc/self/statm")
        .context("reading /proc/self/statm (resident memory is measured on Linux only)")?;
    let pages: usize = statm
        .split_whitespace()
        .nth(1)
        .and_then(|p| p.parse().ok())
        .context("/proc/self/statm has no resident page count")?;
    Ok(pages * 4096)
}

/// What one cell measured.
struct Cell {
    updates_per_s: f64,
    act_us: f64,
    /// Training-loop steps per second; `None` when not measured.
    steps_per_s: Option<f64>,
}

/// The state of an episode in progress: the environment and the agent's view of it.
pub(crate) struct Episode {
    pub env: Box<dyn Env>,
    pub window: Window,
}

impl Episode {
    /// Steps `action`, stores the transition and moves the window, starting a new episode at
    /// the end of one, as `Trainer::run` does.
    pub fn step(&mut self, action: &[f32], replay: &mut ReplayBuffer) -> anyhow::Result<()> {
        let step = self.env.step(action)?;
        replay.push(action, step.reward, step.cost, step.obs, step.terminated);
        self.window.push(step.obs);
        if step.done() {
            let first = self.env.reset(None)?;
            self.window.reset(first);
            replay.start_episode(first);
        }
        Ok(())
    }
}

fn agents(args: AgentsArgs) -> anyhow::Result<()> {
    let registry = Registry::standard();
    let spec = registry.spec(&args.env)?;
    let env = registry.make(&spec.id)?;
    let (obs, action) = (env.observation_space().dim(), env.action_space().dim());
    let horizon = spec.max_episode_steps.unwrap_or(1000);
    let device = Backend::from(args.backend)
        .device()
        .map_err(anyhow::Error::msg)?;
    if !args.json {
        outln!(
            "{} (H = {obs}, |A| = {action}), hidden {}, batch {}, {} timed updates and {} loop \
             steps per cell; {} threads (POLAB_THREADS) for the update's losses and the fused \
             layers",
            spec.id,
            args.hidden,
            args.batch,
            args.updates,
            args.steps,
            polab_agents::threads()
        );
        outln!(
            "{:<10} {:>4} {:>6} {:>13} {:>10} {:>10} {:>12} {:>12}",
            "encoder",
            "L",
            "blocks",
            "constrained",
            "updates/s",
            "act (us)",
            "steps/s",
            "parameters"
        );
    }
    let mut episode = Episode {
        env,
        window: Window::new(1, obs),
    };
    for &kind in &args.encoders {
        let blocks: &[usize] = if kind == EncoderKind::Attention {
            &args.blocks
        } else {
            &[0]
        };
        for &len in &args.lengths {
            // A replay buffer of real transitions (random policy) for these sizes.
            let mut replay = ReplayBuffer::new(len, obs, action, None);
            let mut random = RandomController::new(0);
            episode.window = Window::new(len, obs);
            let first = episode.env.reset(Some(0))?;
            episode.window.reset(first);
            replay.start_episode(first);
            let mut act = vec![0.0; action];
            for _ in 0..4 * args.batch {
                polab_envs::Controller::act(&mut random, &episode.window, &mut act);
                episode.step(&act, &mut replay)?;
            }
            for (&blocks, &constrained) in blocks
                .iter()
                .flat_map(|b| args.constrained.iter().map(move |c| (b, c)))
            {
                let mut config = SacConfig {
                    batch_size: args.batch,
                    ..SacConfig::default()
                };
                config.encoder.kind = kind;
                config.encoder.hidden = args.hidden;
                config.encoder.heads = args.heads;
                config.encoder.blocks = blocks;
                config.encoder.block_width = args.block_width;
                config.cost_limit = constrained.then_some(10.0);
                let dims = Dims {
                    len,
                    obs,
                    action,
                    horizon,
                };
                let mut sac = Sac::new(config, dims, &device, 0).map_err(anyhow::Error::msg)?;
                // Each cell trains on its own copy, so that cells do not see each other's steps.
                let mut replay = replay.clone();
                let cell = measure(&args, &mut sac, &mut replay, &mut episode)?;
                let counts = sac.param_counts();
                let total = counts.actor + counts.critics + counts.cost_critics;
                let name = format!("{kind:?}").to_lowercase();
                if args.json {
                    let line = serde_json::json!({
                        "impl": "polab",
                        "backend": Backend::from(args.backend),
                        "env": spec.id,
                        "threads": polab_agents::threads(),
                        "encoder": name,
                        "L": len,
                        "blocks": blocks,
                        "block_width": args.block_width,
                        "constrained": constrained,
                        "hidden": args.hidden,
                        "heads": args.heads,
                        "batch": args.batch,
                        "obs": obs,
                        "action": action,
                        "horizon": horizon,
                        "updates": args.updates,
                        "updates_per_s": cell.updates_per_s,
                        "act_us": cell.act_us,
                        "steps": args.steps,
                        "steps_per_s": cell.steps_per_s,
                        "params": {
                            "actor": counts.actor,
                            "critics": counts.critics,
                            "cost_critics": counts.cost_critics,
                            "total": total,
                        },
                    });
                    outln!("{line}");
                } else {
                    outln!(
                        "{name:<10} {len:>4} {blocks:>6} {:>13} {:>10.1} {:>10.0} {:>12} {total:>12}",
                        if constrained { "yes" } else { "no" },
                        cell.updates_per_s,
                        cell.act_us,
                        cell.steps_per_s
                            .map_or("-".to_owned(), |s| format!("{s:.1}")),
                    );
                }
            }
        }
    }
    Ok(())
}

/// Times `sac`'s updates alone, its actions alone, then the training loop.
fn measure(
    args: &AgentsArgs,
    sac: &mut Sac,
    replay: &mut ReplayBuffer,
    episode: &mut Episode,
) -> anyhow::Result<Cell> {
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(0);
    let mut time_update = |sac: &mut Sac| -> anyhow::Result<f64> {
        let batch = replay.sample(args.batch, &mut rng);
        let started = Instant::now();
        sac.update(&batch, 0, &mut rng).context("update")?;
        Ok(started.elapsed().as_secs_f64())
    };
    // The first updates allocate the optimisers' state: not what a long run sees.
    for _ in 0..3 {
        time_update(sac)?;
    }
    let update_seconds: Vec<f64> = (0..args.updates)
        .map(|_| time_update(sac))
        .collect::<anyhow::Result<_>>()?;
    let update = rollout::Summary::of(update_seconds)
        .context("no updates timed")?
        .mean;

    let acts = 200;
    let started = Instant::now();
    for _ in 0..acts {
        sac.act(episode.window.as_slice(), 1, true, &mut rng);
    }
    let act_seconds = started.elapsed().as_secs_f64() / acts as f64;

    // The loop of `Trainer::run` after pre-training: one update per environment step, the
    // batch sampling and the buffer's growth included.
    let steps_per_s = if args.steps == 0 {
        None
    } else {
        let started = Instant::now();
        for step in 0..args.steps {
            let action = sac.act(episode.window.as_slice(), 1, true, &mut rng);
            episode.step(&action, replay)?;
            let batch = replay.sample(args.batch, &mut rng);
            sac.update(&batch, step as u64, &mut rng)
                .context("update")?;
        }
        Some(args.steps as f64 / started.elapsed().as_secs_f64())
    };
    Ok(Cell {
        updates_per_s: 1.0 / update,
        act_us: act_seconds * 1e6,
        steps_per_s,
    })
}
