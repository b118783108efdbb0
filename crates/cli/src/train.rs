//! `polab train`: one agent, one machine, a progress bar and files.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use polab_agents::events::{Event, Phase};
use polab_agents::{Backend, EncoderKind, FileSink, RunEnd, Sink, TrainConfig, Trainer};
use polab_envs::Registry;

/// Train one agent.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// A TOML file with any of the settings (`polab train --print-config` shows them all);
    /// the flags below override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Environment id.
    #[arg(long)]
    env: Option<String>,
    /// Sequence layer of every network.
    #[arg(long)]
    encoder: Option<EncoderKind>,
    /// Episodic cost limit d (constrained training); `none` trains unconstrained.
    #[arg(long, value_parser = parse_limit, allow_hyphen_values = true)]
    cost_limit: Option<CostLimit>,
    /// Environment steps in all, pre-training included.
    #[arg(long)]
    steps: Option<u64>,
    /// Seed of the whole run.
    #[arg(long)]
    seed: Option<u64>,
    /// Directory for metrics and checkpoints (default: runs/<run name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue the run checkpointed in this directory.
    #[arg(long, conflicts_with_all = ["config", "env", "encoder", "cost_limit", "steps", "seed", "out"])]
    resume: Option<PathBuf>,
    /// Compute backend.
    #[arg(long, value_enum, default_value = "cpu")]
    backend: BackendArg,
    /// Print the resolved configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
}

/// The compute backend, as a command-line choice.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub(crate) enum BackendArg {
    Cpu,
    Gpu,
}

impl From<BackendArg> for Backend {
    fn from(arg: BackendArg) -> Self {
        match arg {
            BackendArg::Cpu => Backend::Cpu,
            BackendArg::Gpu => Backend::Gpu,
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct CostLimit(Option<f64>);

fn parse_limit(s: &str) -> Result<CostLimit, String> {
    if s.eq_ignore_ascii_case("none") {
        return Ok(CostLimit(None));
    }
    s.parse::<f64>()
        .map(|d| CostLimit(Some(d)))
        .map_err(|_| format!("`{s}` is neither a number nor `none`"))
}

fn resolve(args: &TrainArgs) -> anyhow::Result<TrainConfig> {
    let mut config = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?
        }
        None => TrainConfig::default(),
    };
    if let Some(env) = &args.env {
        config.env.clone_from(env);
    }
    if let Some(kind) = args.encoder {
        config.agent.encoder.kind = kind;
    }
    if let Some(CostLimit(limit)) = args.cost_limit {
        config.agent.cost_limit = limit;
    }
    if let Some(steps) = args.steps {
        config.steps = steps;
    }
    if let Some(seed) = args.seed {
        config.seed = seed;
    }
    Ok(config)
}

pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let registry = Registry::standard();
    let backend = Backend::from(args.backend);
    let device = backend.device().map_err(anyhow::Error::msg)?;
    let (mut trainer, dir) = match &args.resume {
        Some(dir) => {
            let trainer = Trainer::resume(dir, &registry, &device)
                .with_context(|| format!("resuming the run in {}", dir.display()))?;
            // What was logged after the checkpoint is logged again as the run goes on.
            polab_agents::rewind_logs(dir, trainer.step())
                .with_context(|| format!("cutting the logs in {} back", dir.display()))?;
            (trainer, dir.clone())
        }
        None => {
            let config = resolve(&args)?;
            if args.print_config {
                out!("{}", toml::to_string(&config)?);
                return Ok(());
            }
            let dir = args
                .out
                .clone()
                .unwrap_or_else(|| Path::new("runs").join(config.run_name()));
            if polab_agents::checkpoint_dir(&dir)?.exists() {
                bail!(
                    "{} already holds a run: continue it with --resume, or pick another --out",
                    dir.display()
                );
            }
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            std::fs::write(dir.join("config.toml"), toml::to_string(&config)?)?;
            (Trainer::new(config, &registry, &device, Some(&dir))?, dir)
        }
    };
    let counts = trainer.sac().param_counts();
    eprintln!(
        "{} | L = {} | parameters: actor {}, critics {}, cost critics {} | writing to {}",
        trainer.config().run_name(),
        trainer.sac().dims().len,
        counts.actor,
        counts.critics,
        counts.cost_critics,
        dir.display()
    );
    let _listening = stop_on_signal(trainer.stop_handle())?;
    let mut files = FileSink::open(&dir)?;
    let mut terminal = Terminal::new(trainer.config().steps, trainer.step());
    let mut sinks = polab_agents::events::Tee(vec![&mut files, &mut terminal]);
    let result = trainer.run(&mut sinks);
    terminal.bar.finish_and_clear();
    let end = result.with_context(|| {
        format!(
            "training stopped; the last checkpoint in {} is kept",
            dir.display()
        )
    })?;
    if end == RunEnd::Stopped {
        bail!(
            "stopped by a signal at step {}, checkpointed there: continue with \
             `polab train --resume {}`",
            trainer.step(),
            dir.display()
        );
    }
    Ok(())
}

/// Sets `stop` at the first SIGTERM or SIGINT (a preempted VM's notice, Ctrl-C), so that the
/// run checkpoints at its next step and `--resume` loses nothing, where the epoch's checkpoint
/// could be long past. The returned runtime listens while it lives.
fn stop_on_signal(stop: Arc<AtomicBool>) -> anyhow::Result<tokio::runtime::Runtime> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    let mut signalled = runtime.block_on(async { crate::signal::stop_signal() })?;
    runtime.spawn(async move {
        if signalled.wait_for(|stopped| *stopped).await.is_ok() {
            stop.store(true, Ordering::Relaxed);
            eprintln!(
                "\nstopping: the run checkpoints after this step (an epoch's evaluation under way \
                 finishes first); a second Ctrl-C ends it at once"
            );
        }
    });
    Ok(runtime)
}

/// The progress bar, and one line per epoch and at the end.
struct Terminal {
    bar: ProgressBar,
    last_return: f64,
    last_cost: f64,
}

impl Terminal {
    fn new(total: u64, start: u64) -> Self {
        let bar = ProgressBar::new(total);
        bar.set_style(
            ProgressStyle::with_template(
                "{bar:30} {pos}/{len} steps | {per_sec} | eta {eta} | {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_position(start);
        bar.reset_eta();
        Self {
            bar,
            last_return: f64::NAN,
            last_cost: f64::NAN,
        }
    }
}

impl Terminal {
    /// A line above the bar, or on stderr when there is no terminal to draw the bar on.
    fn line(&self, text: String) {
        if self.bar.is_hidden() {
            eprintln!("{text}")
        } else {
            self.bar.println(text)
        }
    }
}

impl Sink for Terminal {
    fn emit(&mut self, event: &Event) -> std::io::Result<()> {
        match event {
            Event::Progress { step, alpha, sigma, .. } => {
                self.bar.set_position(*step);
                self.bar.set_message(format!(
                    "return {:.1} cost {:.1} alpha {alpha:.3} sigma {sigma:.3}",
                    self.last_return, self.last_cost
                ));
            }
            Event::Episode(e) if e.phase == Phase::Train => {
                self.last_return = e.ret;
                self.last_cost = e.cost;
            }
            Event::Epoch(e) => self.line(format!(
                "epoch {:>3} | step {:>7} | train return {:>9.2} cost {:>7.2} | test return {:>9.2} ± {:<7.2} cost {:>7.2} | alpha {:.4} sigma {:.4} | {:.0} steps/s",
                e.epoch, e.step, e.train_return, e.train_cost, e.test_return.mean, e.test_return.std, e.test_cost.mean, e.alpha, e.sigma, e.steps_per_second
            )),
            Event::Finished { step, test_return, test_cost, train_return, train_cost, cumulative_return, cumulative_cost, wall_time } => {
                self.line(format!(
                    "finished at step {step} in {wall_time:.0} s | final test return {:.2} ± {:.2}, cost {:.2} ± {:.2} | train return {train_return:.2}, cost {train_cost:.2} after pre-training | R = {cumulative_return:.1}, Z = {cumulative_cost:.1}",
                    test_return.mean, test_return.std, test_cost.mean, test_cost.std
                ));
            }
            _ => {}
        }
        Ok(())
    }
}
