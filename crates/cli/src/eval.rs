//! `polab eval`: a trained policy, from a file or the server, for deterministic episodes; on
//! the run's own seed these are the episodes of its final evaluation, so their mean is the
//! execution's final test return.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use polab_agents::events::{Event, Spread};
use polab_agents::{Backend, Sink, Trainer};
use polab_api::{Client, Token};
use polab_envs::Registry;

use crate::train::BackendArg;

/// Run a trained policy.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The policy: a URL (`.../api/executions/ID/policy`, `.../api/artifacts/ID`), a policy
    /// or checkpoint tar, or a directory (a run's, or an unpacked policy).
    #[arg(long)]
    policy: String,
    /// Environment id (one of the same dimensions); the policy's own when absent.
    #[arg(long)]
    env: Option<String>,
    /// Episodes (the run's `final_eval_episodes` when absent).
    #[arg(long)]
    episodes: Option<usize>,
    /// Seed of the episodes; the run's when absent, which replays its final evaluation.
    #[arg(long)]
    seed: Option<u64>,
    /// API token, for a server that protects reads.
    #[arg(long, env = "POLAB_TOKEN", hide_env_values = true)]
    token: Option<Token>,
    /// Compute backend.
    #[arg(long, value_enum, default_value = "cpu")]
    backend: BackendArg,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

/// Prints each episode as it ends.
struct Episodes {
    quiet: bool,
}

impl Sink for Episodes {
    fn emit(&mut self, event: &Event) -> std::io::Result<()> {
        if let (Event::Episode(e), false) = (event, self.quiet) {
            eprintln!(
                "episode: return {:.3}, cost {:.3}, {} steps",
                e.ret, e.cost, e.length
            );
        }
        Ok(())
    }
}

/// A local directory holding the policy: `policy` itself, or the tar it names (downloaded
/// first when it is a URL) unpacked into `scratch`.
fn policy_dir(args: &EvalArgs, scratch: &Path) -> anyhow::Result<PathBuf> {
    let tar = if args.policy.starts_with("http://") || args.policy.starts_with("https://") {
        let path = scratch.join("policy.tar");
        let mut file = std::io::BufWriter::new(std::fs::File::create(&path)?);
        let client = Client::new("", args.token.clone());
        tokio::runtime::Runtime::new()?
            .block_on(client.download_url(&args.policy, &mut file))
            .with_context(|| format!("downloading {}", args.policy))?;
        path
    } else {
        let path = PathBuf::from(&args.policy);
        if path.is_dir() {
            return Ok(path);
        }
        path
    };
    let dir = scratch.join("policy");
    polab_runner::unpack(&tar, &dir).with_context(|| format!("unpacking {}", tar.display()))?;
    Ok(dir)
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let scratch = std::env::temp_dir().join(format!("polab-eval-{}", std::process::id()));
    std::fs::create_dir_all(&scratch)?;
    let evaluated = evaluate(&args, &scratch);
    let _ = std::fs::remove_dir_all(&scratch);
    evaluated
}

fn evaluate(args: &EvalArgs, scratch: &Path) -> anyhow::Result<()> {
    let dir = policy_dir(args, scratch)?;
    let device = Backend::from(args.backend)
        .device()
        .map_err(anyhow::Error::msg)?;
    let registry = Registry::standard();
    let mut trainer = Trainer::for_policy(&dir, args.seed, args.env.as_deref(), &registry, &device)
        .context("loading the policy")?;
    let episodes = args
        .episodes
        .unwrap_or(trainer.config().final_eval_episodes);
    anyhow::ensure!(episodes > 0, "--episodes must be positive");
    let mut sink = Episodes { quiet: args.json };
    let records = trainer.evaluate_final(episodes, &mut sink)?;
    let ret = Spread::of(records.iter().map(|e| e.ret));
    let cost = Spread::of(records.iter().map(|e| e.cost));
    let config = trainer.config();
    if args.json {
        let summary = serde_json::json!({
            "env": config.env, "seed": config.seed, "episodes": episodes,
            "return": {"mean": ret.mean, "std": ret.std},
            "cost": {"mean": cost.mean, "std": cost.std},
        });
        outln!("{summary}");
    } else {
        outln!(
            "{} (seed {}), {episodes} episodes: return {:.3} ± {:.3}, cost {:.3} ± {:.3}",
            config.env,
            config.seed,
            ret.mean,
            ret.std,
            cost.mean,
            cost.std
        );
    }
    Ok(())
}
