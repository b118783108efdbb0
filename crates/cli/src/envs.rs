//! `polab envs ...`: list, roll out, render and benchmark environments.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::{Args, Subcommand, ValueEnum};
use polab_envs::rollout::{self, Summary};
use polab_envs::{
    Controller, Env, EnvError, EnvSpec, Params, RandomController, Registry, Window, bridge,
};
use rand::{Rng, SeedableRng};

#[derive(Debug, Subcommand)]
pub enum EnvsCommand {
    /// The registered ids with their observation and action sizes and sequence length L.
    List {
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// The environment kinds and their parameters with default values.
    Kinds,
    /// Run a policy for whole episodes and print the mean and spread of return, cost and length.
    Rollout {
        #[command(flatten)]
        env: EnvArgs,
        /// Which controller acts.
        #[arg(long, value_enum, default_value_t = Policy::Heuristic)]
        policy: Policy,
        /// Number of episodes.
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Seed of the first episode (and of the random policy); later episodes continue its stream.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Write the frames of one episode as SVG files, so the dynamics can be looked at.
    Render {
        #[command(flatten)]
        env: EnvArgs,
        /// Which controller acts.
        #[arg(long, value_enum, default_value_t = Policy::Heuristic)]
        policy: Policy,
        /// At most this many steps (the episode may end sooner).
        #[arg(long, default_value_t = 100)]
        steps: usize,
        /// Seed of the episode.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Directory for `frame-0000.svg`, `frame-0001.svg`, ...; created if missing.
        #[arg(short, long)]
        out: PathBuf,
    },
    /// Environment steps per second, one thread, random actions, for each id.
    ///
    /// Bridged ids (`gym:...`, HalfCheetah) include the Python subprocess and its pipe. Without
    /// ids, every registered one is measured, and bridged ones that cannot start (no Python or
    /// no Gymnasium) are skipped with a note; an id named explicitly must start.
    Bench {
        /// Ids to measure, `gym:` ids included; all registered ids when none is given.
        ids: Vec<String>,
        /// Seconds of stepping per environment.
        #[arg(long, default_value_t = 1.0)]
        seconds: f64,
    },
}

/// Which environment, with optional parameter overrides.
#[derive(Debug, Args)]
pub struct EnvArgs {
    /// A registered id, such as POCanon16-v0 (`polab envs list`), or a Gymnasium id with the
    /// `gym:` prefix, such as gym:HalfCheetah-v5 (its keyword arguments: `--param kwargs={...}`).
    id: String,
    /// Override a parameter, `seq_length` or `max_episode_steps`: `--param level=\"hard\"`.
    /// The value is read as JSON, or taken as a string when it is not JSON.
    #[arg(long = "param", value_name = "KEY=VALUE")]
    params: Vec<String>,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Policy {
    /// Uniformly random actions.
    Random,
    /// The environment's heuristic ("legacy") controller.
    Heuristic,
}

pub fn run(command: EnvsCommand) -> anyhow::Result<()> {
    let registry = Registry::standard();
    match command {
        EnvsCommand::List { json } => list(&registry, json),
        EnvsCommand::Kinds => {
            for kind in registry.kinds() {
                outln!("{:<10} {}", kind.name(), kind.summary());
                for (name, value) in kind.defaults() {
                    outln!("    {name} = {value}");
                }
            }
            Ok(())
        }
        EnvsCommand::Rollout {
            env,
            policy,
            episodes,
            seed,
            json,
        } => {
            if episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            let (spec, mut env) = make(&registry, &env)?;
            let mut controller = controller(env.as_ref(), policy, seed);
            let started = Instant::now();
            let results = rollout::run_episodes(
                env.as_mut(),
                controller.as_mut(),
                spec.seq_length,
                episodes,
                seed,
            )?;
            print_rollout(
                &spec,
                policy,
                seed,
                &results,
                started.elapsed().as_secs_f64(),
                json,
            );
            Ok(())
        }
        EnvsCommand::Render {
            env,
            policy,
            steps,
            seed,
            out,
        } => render(&registry, &env, policy, steps, seed, &out),
        EnvsCommand::Bench { ids, seconds } => bench(&registry, ids, seconds),
    }
}

fn make(registry: &Registry, args: &EnvArgs) -> anyhow::Result<(EnvSpec, Box<dyn Env>)> {
    let mut overrides = Params::new();
    for pair in &args.params {
        let (key, value) = pair
            .split_once('=')
            .with_context(|| format!("--param `{pair}` is not KEY=VALUE"))?;
        let value = serde_json::from_str(value)
            .unwrap_or_else(|_| serde_json::Value::String(value.to_owned()));
        overrides.insert(key.trim().to_owned(), value);
    }
    let spec = registry.spec(&args.id)?.with_overrides(&overrides)?;
    let env = registry.build(&spec)?;
    Ok((spec, env))
}

fn controller(env: &dyn Env, policy: Policy, seed: u64) -> Box<dyn Controller> {
    match (policy, env.heuristic()) {
        (Policy::Heuristic, Some(heuristic)) => heuristic,
        (Policy::Heuristic, None) => {
            eprintln!("this environment has no heuristic; acting randomly");
            Box::new(RandomController::new(seed))
        }
        (Policy::Random, _) => Box::new(RandomController::new(seed)),
    }
}

fn list(registry: &Registry, json: bool) -> anyhow::Result<()> {
    let mut rows = Vec::new();
    for spec in registry.specs() {
        // The sizes of a bridged id come from Gymnasium: without it, the id is still listed.
        let (obs, act) = match registry.build(spec) {
            Ok(env) => (
                Some(env.observation_space().dim()),
                Some(env.action_space().dim()),
            ),
            Err(EnvError::Bridge(message)) if spec.kind == bridge::KIND => {
                eprintln!("{}: sizes unknown: {}", spec.id, first_line(&message));
                (None, None)
            }
            Err(e) => return Err(e.into()),
        };
        rows.push((spec, obs, act));
    }
    if json {
        let rows: Vec<_> = rows
            .iter()
            .map(|(spec, obs, act)| serde_json::json!({"spec": spec, "observation_dim": obs, "action_dim": act}))
            .collect();
        outln!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    outln!(
        "{:<22} {:<9} {:>4} {:>4} {:>5} {:>6}",
        "id",
        "kind",
        "obs",
        "act",
        "L",
        "steps"
    );
    let or_unknown = |n: Option<usize>| n.map_or("?".to_owned(), |n| n.to_string());
    for (spec, obs, act) in rows {
        let (obs, act) = (or_unknown(obs), or_unknown(act));
        let steps = spec
            .max_episode_steps
            .map_or("-".to_owned(), |s| s.to_string());
        outln!(
            "{:<22} {:<9} {obs:>4} {act:>4} {:>5} {steps:>6}",
            spec.id,
            spec.kind,
            spec.seq_length
        );
    }
    Ok(())
}

fn print_rollout(
    spec: &EnvSpec,
    policy: Policy,
    seed: u64,
    episodes: &[rollout::Episode],
    seconds: f64,
    json: bool,
) {
    let stats = |f: fn(&rollout::Episode) -> f64| {
        Summary::of(episodes.iter().map(f)).expect("at least one episode")
    };
    let rows = [
        ("return", stats(|e| e.ret)),
        ("cost", stats(|e| e.cost)),
        ("length", stats(|e| e.length as f64)),
    ];
    if json {
        let summary = |s: &Summary| serde_json::json!({"mean": s.mean, "std": s.std, "min": s.min, "max": s.max});
        let out = serde_json::json!({
            "id": spec.id,
            "policy": format!("{policy:?}").to_lowercase(),
            "episodes": episodes.len(),
            "seed": seed,
            "return": summary(&rows[0].1),
            "cost": summary(&rows[1].1),
            "length": summary(&rows[2].1),
        });
        outln!("{out}");
        return;
    }
    outln!(
        "{} | {} policy | {} episodes | seed {seed} | {seconds:.2} s",
        spec.id,
        format!("{policy:?}").to_lowercase(),
        episodes.len()
    );
    outln!(
        "{:<8} {:>12} {:>12} {:>12} {:>12}",
        "",
        "mean",
        "std",
        "min",
        "max"
    );
    for (name, s) in rows {
        outln!(
            "{name:<8} {:>12.3} {:>12.3} {:>12.3} {:>12.3}",
            s.mean,
            s.std,
            s.min,
            s.max
        );
    }
}

fn render(
    registry: &Registry,
    args: &EnvArgs,
    policy: Policy,
    steps: usize,
    seed: u64,
    out: &PathBuf,
) -> anyhow::Result<()> {
    let (spec, mut env) = make(registry, args)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut controller = controller(env.as_ref(), policy, seed);
    let mut window = Window::new(spec.seq_length, env.observation_space().dim());
    let mut action = vec![0.0; env.action_space().dim()];
    window.reset(env.reset(Some(seed))?);
    controller.reset();
    let write = |env: &dyn Env, t: usize| -> anyhow::Result<()> {
        let path = out.join(format!("frame-{t:04}.svg"));
        std::fs::write(&path, env.render_svg()?)
            .with_context(|| format!("writing {}", path.display()))
    };
    write(env.as_ref(), 0)?;
    let mut frames = 1;
    let (mut ret, mut cost) = (0.0, 0.0);
    for t in 1..=steps {
        controller.act(&window, &mut action);
        let step = env.step(&action)?;
        ret += step.reward;
        cost += step.cost;
        let done = step.done();
        window.push(step.obs);
        write(env.as_ref(), t)?;
        frames += 1;
        if done {
            break;
        }
    }
    outln!(
        "wrote {frames} frames to {} (return {ret:.3}, cost {cost:.3})",
        out.display()
    );
    Ok(())
}

fn bench(registry: &Registry, ids: Vec<String>, seconds: f64) -> anyhow::Result<()> {
    if !(seconds.is_finite() && seconds > 0.0) {
        bail!("--seconds must be a positive number");
    }
    let skip_unavailable = ids.is_empty();
    let ids: Vec<String> = if ids.is_empty() {
        registry.specs().map(|s| s.id.clone()).collect()
    } else {
        ids
    };
    // Actions are drawn beforehand so that the figure is the environment's cost alone.
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(0);
    outln!("{:<22} {:>14} {:>10}", "id", "steps/s", "ns/step");
    for id in ids {
        let mut env = match registry.make(&id) {
            Ok(env) => env,
            Err(EnvError::Bridge(message)) if skip_unavailable => {
                eprintln!("{id}: skipped: {}", first_line(&message));
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        let dim = env.action_space().dim();
        let actions: Vec<f32> = (0..4096 * dim)
            .map(|_| rng.random_range(-1.0..=1.0))
            .collect();
        env.reset(Some(0))?;
        let mut steps = 0usize;
        let started = Instant::now();
        while started.elapsed().as_secs_f64() < seconds {
            for action in actions.chunks_exact(dim) {
                if env.step(action)?.done() {
                    env.reset(None)?;
                }
            }
            steps += 4096;
        }
        let elapsed = started.elapsed().as_secs_f64();
        outln!(
            "{id:<22} {:>14.0} {:>10.1}",
            steps as f64 / elapsed,
            elapsed * 1e9 / steps as f64
        );
    }
    Ok(())
}

/// The first line of a bridge error: the rest is the helper's stderr, too long for a note.
fn first_line(message: &str) -> &str {
    message.lines().next().unwrap_or(message)
}
