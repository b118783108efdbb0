//! `polab bench agents`: the learner's speed per encoder, window length and constraint.

use std::time::Instant;

use anyhow::Context;
use clap::{Args, Subcommand};
use polab_agents::{Backend, Dims, EncoderKind, ReplayBuffer, Sac, SacConfig};
use polab_envs::{RandomController, Registry, Window, rollout};
use rand::SeedableRng;

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Gradient steps and actions per second of the learner, on an environment's sizes.
    Agents(AgentsArgs),
    /// Metric points the server ingests per second, and the time to read a long series back.
    Ingest(crate::platform::IngestArgs),
}

#[derive(Debug, Args)]
pub struct AgentsArgs {
    /// Environment whose observation and action sizes the networks get.
    #[arg(long, default_value = "POCanon16-v0")]
    env: String,
    /// Encoders to measure.
    #[arg(long, value_delimiter = ',', default_value = "mlp,lstm,gru,attention")]
    encoders: Vec<EncoderKind>,
    /// Window lengths L to measure.
    #[arg(long, value_delimiter = ',', default_value = "2,4,8,16,32")]
    lengths: Vec<usize>,
    /// Width of every hidden layer.
    #[arg(long, default_value_t = 256)]
    hidden: usize,
    /// Attention heads.
    #[arg(long, default_value_t = 2)]
    heads: usize,
    /// Batch size.
    #[arg(long, default_value_t = 256)]
    batch: usize,
    /// Timed gradient steps per cell (after 3 untimed ones).
    #[arg(long, default_value_t = 20)]
    updates: usize,
}

pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Agents(args) => agents(args),
        BenchCommand::Ingest(args) => crate::platform::bench_ingest(args),
    }
}

fn agents(args: AgentsArgs) -> anyhow::Result<()> {
    let registry = Registry::standard();
    let spec = registry.spec(&args.env)?;
    let mut env = registry.make(&spec.id)?;
    let (obs, action) = (env.observation_space().dim(), env.action_space().dim());
    let device = Backend::Cpu.device().map_err(anyhow::Error::msg)?;
    println!(
        "{} (H = {obs}, |A| = {action}), hidden {}, batch {}, {} timed updates per cell",
        spec.id, args.hidden, args.batch, args.updates
    );
    println!(
        "{:<10} {:>4} {:>13} {:>10} {:>10} {:>12} {:>12}",
        "encoder", "L", "constrained", "updates/s", "act (us)", "steps/s", "parameters"
    );
    for &kind in &args.encoders {
        for &len in &args.lengths {
            // A replay buffer of real transitions (random policy) for these sizes.
            let mut replay = ReplayBuffer::new(len, obs, action, None);
            let mut random = RandomController::new(0);
            let mut window = Window::new(len, obs);
            let mut act = vec![0.0; action];
            let first = env.reset(Some(0))?;
            window.reset(first);
            replay.start_episode(first);
            for _ in 0..4 * args.batch {
                polab_envs::Controller::act(&mut random, &window, &mut act);
                let step = env.step(&act)?;
                replay.push(&act, step.reward, step.cost, step.obs, step.terminated);
                let (done, next) = (step.done(), step.obs.to_vec());
                window.push(&next);
                if done {
                    let first = env.reset(None)?;
                    window.reset(first);
                    replay.start_episode(first);
                }
            }
            for constrained in [false, true] {
                let mut config = SacConfig {
                    batch_size: args.batch,
                    ..SacConfig::default()
                };
                config.encoder.kind = kind;
                config.encoder.hidden = args.hidden;
                config.encoder.heads = args.heads;
                config.cost_limit = constrained.then_some(10.0);
                let dims = Dims {
                    len,
                    obs,
                    action,
                    horizon: spec.max_episode_steps.unwrap_or(1000),
                };
                let mut sac = Sac::new(config, dims, &device, 0).map_err(anyhow::Error::msg)?;
                let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(0);
                let mut time_update = || -> anyhow::Result<f64> {
                    let batch = replay.sample(args.batch, &mut rng);
                    let started = Instant::now();
                    sac.update(&batch, 0, &mut rng).context("update")?;
                    Ok(started.elapsed().as_secs_f64())
                };
                for _ in 0..3 {
                    time_update()?;
                }
                let update_seconds: Vec<f64> = (0..args.updates)
                    .map(|_| time_update())
                    .collect::<anyhow::Result<_>>()?;
                let update = rollout::Summary::of(update_seconds)
                    .context("no updates timed")?
                    .mean;
                let started = Instant::now();
                let acts = 200;
                for _ in 0..acts {
                    sac.act(window.as_slice(), 1, true, &mut rng);
                }
                let act_seconds = started.elapsed().as_secs_f64() / acts as f64;
                let counts = sac.param_counts();
                println!(
                    "{:<10} {len:>4} {:>13} {:>10.1} {:>10.0} {:>12.1} {:>12}",
                    format!("{kind:?}").to_lowercase(),
                    if constrained { "yes" } else { "no" },
                    1.0 / update,
                    act_seconds * 1e6,
                    1.0 / (update + act_seconds),
                    counts.actor + counts.critics + counts.cost_critics
                );
            }
        }
    }
    Ok(())
}
