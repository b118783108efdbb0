//! `polab reproduce`: each of the thesis's tables and figures from one command. An entry of
//! `experiments/thesis/` is submitted at a budget (to a server, or to an embedded one with
//! local workers), waited for, and written out as the summary table (LaTeX, CSV), its charts
//! (SVG, pgfplots) and a comparison with the thesis's numbers and claims.

mod compare;
mod entry;
mod estimate;
mod numbers;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::Context;
use polab_agents::resolve_config;
use polab_api::{
    Aggregation, Chart, ChartStyle, Client, ExecutionFilter, ExecutionState, Experiment,
    ExperimentSpec, Format, Role, TableRequest, Token, metrics,
};
use polab_server::Settings;
use tokio::sync::watch;

use self::compare::{Report, compare_table, measured, planned, unmatched};
use self::entry::{Budget, Named};
use self::numbers::ThesisNumbers;
use crate::platform::{ArtifactArgs, DatabaseArgs, local_workers, runtime, start_server, wait_for};
use crate::signal::stop_signal;

/// The file of the thesis's numbers, beside the entries.
pub const NUMBERS_FILE: &str = "numbers.toml";

/// `polab reproduce`.
#[derive(Debug, clap::Args)]
pub struct ReproduceArgs {
    /// Entries to run, by name (`table-7.3`); `all` runs every one, `list` lists them.
    #[arg(required = true)]
    entries: Vec<String>,
    /// thesis: as the thesis states it; laptop: a quarter of the steps, two seeds; smoke: a
    /// few seconds a job.
    #[arg(long, value_enum, default_value_t = Budget::Laptop)]
    budget: Budget,
    /// A server whose workers train (`polab work`); absent: an embedded server on the store of
    /// `--database-url`, with `--workers` workers in this process.
    #[arg(long)]
    server: Option<String>,
    /// The server's API token (a submitter's).
    #[arg(long, env = "POLAB_TOKEN", hide_env_values = true)]
    token: Option<Token>,
    #[command(flatten)]
    database: DatabaseArgs,
    #[command(flatten)]
    artifacts: ArtifactArgs,
    /// Workers of the embedded server (with `POLAB_THREADS=1`, one per core trains fastest);
    /// with `--estimate`, the workers its hours are reckoned for.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Each entry's outputs go to OUT/ENTRY/ (and the local workers' checkpoints to OUT/.work/).
    #[arg(long, short, default_value = "reproduction")]
    out: PathBuf,
    /// The directory of the entries and of numbers.toml.
    #[arg(long, default_value = "experiments/thesis")]
    from: PathBuf,
    /// Submit anew even where the server already holds an entry's experiment.
    #[arg(long)]
    fresh: bool,
    /// Submit nothing: time each entry's cells here for a few seconds each and print the
    /// worker-hours its jobs would take at the budget on this machine.
    #[arg(long, conflicts_with_all = ["server", "fresh"])]
    estimate: bool,
}

/// `polab reproduce`.
pub fn run(args: ReproduceArgs) -> anyhow::Result<()> {
    let all = entry::load_all(&args.from)?;
    if args.entries == ["list"] {
        return list(&all);
    }
    let chosen = select(&all, &args.entries)?;
    let numbers = ThesisNumbers::load(&args.from.join(NUMBERS_FILE))?;
    let specs = chosen
        .iter()
        .map(|named| prepare(named, &numbers, args.budget))
        .collect::<anyhow::Result<Vec<_>>>()?;
    if args.estimate {
        return estimate(&chosen, &specs, args.budget, args.workers);
    }
    runtime()?.block_on(async {
        // Local workers stop when this process is told to, or once everything is done.
        let (done, stop) = watch::channel(false);
        let mut signal = stop_signal()?;
        let forward = done.clone();
        tokio::spawn(async move {
            if signal.wait_for(|s| *s).await.is_ok() {
                let _ = forward.send(true);
            }
        });
        // The embedded server stops last, once its workers have handed their jobs back
        // through it (a checkpoint's upload, the job's release).
        let (server_done, server_stop) = watch::channel(false);
        // The embedded server's store, for its workers' tokens.
        let (client, local) = match &args.server {
            Some(url) => (Client::new(url, args.token.clone()), None),
            None => {
                let store = args.database.open().await?;
                let artifacts = args.artifacts.open(&args.database).await?;
                let bind = ([127, 0, 0, 1], 0).into();
                let settings = Settings::default();
                let (addr, _server) =
                    start_server(store.clone(), artifacts, bind, settings, server_stop).await?;
                let base = format!("http://{addr}");
                let token = polab_server::create_token(&store, Role::Submitter, "reproduce")
                    .await?
                    .token;
                outln!("an embedded server on {base}, {} workers", args.workers);
                (Client::new(&base, Some(token)), Some(store))
            }
        };
        let held = if args.fresh {
            Vec::new()
        } else {
            client.experiments().await?
        };
        let mut experiments = Vec::with_capacity(chosen.len());
        for (named, spec) in chosen.iter().zip(&specs) {
            let id = match held.iter().filter(|e| &e.spec == spec).max_by_key(|e| e.id) {
                Some(e) => {
                    outln!("{}: reusing experiment {} `{}`", named.name, e.id, e.name);
                    e.id
                }
                None => {
                    let e = client.submit(spec).await?;
                    outln!(
                        "{}: experiment {} `{}`, {} jobs",
                        named.name,
                        e.id,
                        e.name,
                        e.jobs.total()
                    );
                    e.id
                }
            };
            experiments.push(id);
        }
        // Started once the queue holds every job: they leave when it is empty.
        let workers = match &local {
            Some(store) => {
                // Under the outputs: two runs beside each other do not share checkpoints, and
                // a run stopped and started again resumes its jobs.
                let work = args.out.join(".work");
                local_workers(
                    store,
                    client.base(),
                    args.workers,
                    "reproduce",
                    &work,
                    true,
                    &stop,
                )
                .await?
            }
            None => Vec::new(),
        };
        for ((named, spec), id) in chosen.iter().zip(&specs).zip(experiments) {
            outln!("{}: waiting for experiment {id}", named.name);
            let experiment = wait_for(&client, id, &stop).await?;
            if !experiment.jobs.finished() {
                outln!(
                    "stopped: experiment {id} stays on the server; run the same command to wait on"
                );
                break;
            }
            let dir = args.out.join(&named.name);
            write_outputs(&client, named, spec, &experiment, &numbers, &dir).await?;
        }
        let _ = done.send(true);
        for w in workers {
            w.await??;
        }
        let _ = server_done.send(true);
        Ok(())
    })
}

/// The entry's experiment at `budget`, once everything it refers to is there: each thesis table
/// and fact it names, a measure of each of a table's columns, and, among the groups the
/// experiment will have, exactly one for each row of a table.
fn prepare(
    named: &Named,
    numbers: &ThesisNumbers,
    budget: Budget,
) -> anyhow::Result<ExperimentSpec> {
    let entry = &named.entry;
    let context = || format!("entry {}", named.name);
    for id in &entry.facts {
        numbers.fact(id).with_context(context)?;
    }
    let spec = entry.experiment(budget)?;
    let groups = planned(&entry.experiment, &spec, entry.group_by.as_deref(), |c| {
        resolve_config(c).ok()
    })
    .map_err(anyhow::Error::msg)
    .with_context(context)?;
    for compared in &entry.tables {
        let table = numbers.table(&compared.table).with_context(context)?;
        if let Some(heading) = table
            .columns
            .iter()
            .find(|c| !compared.columns.contains_key(*c))
        {
            anyhow::bail!(
                "entry {}: thesis table {} has a column `{heading}` it does not measure",
                named.name,
                table.id
            );
        }
        let missing = unmatched(table, &groups);
        anyhow::ensure!(
            missing.is_empty(),
            "entry {}: thesis rows without a group of their own:\n  {}",
            named.name,
            missing.join("\n  ")
        );
    }
    Ok(spec)
}

/// `polab reproduce list`: each entry with its jobs and environment steps at every budget.
fn list(all: &[Named]) -> anyhow::Result<()> {
    let width = all
        .iter()
        .map(|n| n.name.len())
        .fold("entry".len(), usize::max);
    outln!(
        "{:<width$} {:>17} {:>17} {:>11}  title",
        "entry",
        "thesis jobs/steps",
        "laptop jobs/steps",
        "smoke jobs"
    );
    for named in all {
        let size = |budget| -> anyhow::Result<(usize, u64)> {
            let jobs = named
                .entry
                .experiment(budget)?
                .expand()
                .map_err(anyhow::Error::msg)?;
            let steps = jobs
                .iter()
                .filter_map(|j| j.config.get("steps").and_then(|s| s.as_u64()))
                .sum();
            Ok((jobs.len(), steps))
        };
        let (thesis, laptop, smoke) = (
            size(Budget::Thesis)?,
            size(Budget::Laptop)?,
            size(Budget::Smoke)?,
        );
        outln!(
            "{:<width$} {:>17} {:>17} {:>11}  {}",
            named.name,
            format!("{} / {}", thesis.0, thesis.1),
            format!("{} / {}", laptop.0, laptop.1),
            smoke.0,
            named.entry.title
        );
    }
    Ok(())
}

/// `polab reproduce --estimate`: each entry's jobs, environment steps, cells, worker-hours and
/// hours on `workers` local workers at `budget`, from its cells timed here on the CPU.
fn estimate(
    chosen: &[&Named],
    specs: &[ExperimentSpec],
    budget: Budget,
    workers: usize,
) -> anyhow::Result<()> {
    outln!(
        "budget `{}`: every cell timed here for about {} s on the CPU with {} threads \
         (POLAB_THREADS); evaluation episodes costed at the environment's limit",
        budget.as_str(),
        estimate::PROBE.as_secs(),
        polab_agents::threads()
    );
    let mut timer = estimate::Timer::new(estimate::PROBE);
    let mut rows = Vec::with_capacity(chosen.len());
    // Every job's seconds, in the order they are submitted and claimed.
    let mut queue = Vec::new();
    for (named, spec) in chosen.iter().zip(specs) {
        eprintln!("{}:", named.name);
        let jobs = spec.expand().map_err(anyhow::Error::msg)?;
        let (mut cells, mut seconds, mut steps) = (BTreeSet::new(), Vec::new(), 0);
        for job in &jobs {
            let (cell, job_seconds) = timer.job(&job.config)?;
            cells.insert(cell);
            seconds.push(job_seconds);
            steps += job
                .config
                .get("steps")
                .and_then(|s| s.as_u64())
                .unwrap_or(0);
        }
        rows.push((
            &named.name,
            jobs.len(),
            steps,
            cells.len(),
            seconds.iter().sum::<f64>() / 3600.0,
            estimate::wall_hours(&seconds, workers),
        ));
        queue.extend(seconds);
    }
    let on_workers = format!("hours on {workers}");
    outln!(
        "{:<20} {:>6} {:>12} {:>6} {:>13} {:>11}",
        "entry",
        "jobs",
        "steps",
        "cells",
        "worker-hours",
        on_workers
    );
    for (name, jobs, steps, cells, hours, wall) in &rows {
        outln!("{name:<20} {jobs:>6} {steps:>12} {cells:>6} {hours:>13.2} {wall:>11.2}");
    }
    let total: f64 = rows.iter().map(|r| r.4).sum();
    outln!(
        "in all {total:.1} worker-hours ({} cells), {:.1} hours on {workers} workers (--workers), \
         each on a core of its own with POLAB_THREADS=1 and timed as if alone",
        timer.cells(),
        estimate::wall_hours(&queue, workers)
    );
    Ok(())
}

/// The entries `names` asks for (`all`: every one), or an error naming the choices.
fn select<'a>(all: &'a [Named], names: &[String]) -> anyhow::Result<Vec<&'a Named>> {
    if names == ["all"] {
        return Ok(all.iter().collect());
    }
    names
        .iter()
        .map(|name| {
            all.iter().find(|n| &n.name == name).with_context(|| {
                let names: Vec<_> = all.iter().map(|n| n.name.as_str()).collect();
                format!(
                    "no entry `{name}`; the entries are {}, `all` and `list`",
                    names.join(", ")
                )
            })
        })
        .collect()
}

/// Writes an entry's summary table, charts and comparison into `dir`.
async fn write_outputs(
    client: &Client,
    named: &Named,
    spec: &ExperimentSpec,
    experiment: &Experiment,
    numbers: &ThesisNumbers,
    dir: &Path,
) -> anyhow::Result<()> {
    let entry = &named.entry;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let write = |name: &str, text: &str| {
        let path = dir.join(name);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))
    };
    let filter = ExecutionFilter {
        experiment: Some(experiment.id),
        state: Some(ExecutionState::Succeeded),
        ..Default::default()
    };
    let request = TableRequest {
        group_by: entry.group_by.clone(),
        baseline: Vec::new(),
    };
    let table = client.table(&filter, &request).await?;
    write(
        "table.tex",
        &client.table_text(&filter, &request, Format::Tex).await?,
    )?;
    write(
        "table.csv",
        &client.table_text(&filter, &request, Format::Csv).await?,
    )?;
    let jobs = experiment.jobs;
    if jobs.succeeded > 0 {
        for chart in &entry.charts {
            let request = Chart {
                aggregation: Aggregation {
                    metric: chart.metric.clone(),
                    x: chart.x,
                    group_by: entry.group_by.clone(),
                    buckets: None,
                },
                style: ChartStyle {
                    log_y: chart.log_y,
                    title: Some(format!("{}: {}", entry.title, chart.metric)),
                    ..ChartStyle::default()
                },
            };
            for format in [Format::Svg, Format::Tex] {
                let text = client.chart(&filter, &request, format).await?;
                write(&format!("{}.{}", chart.file_stem(), format.as_str()), &text)?;
            }
        }
    }
    let groups = measured(&entry.experiment, spec, &table, |config| {
        resolve_config(config).ok()
    });
    let tables = entry
        .tables
        .iter()
        .map(|compared| {
            let table = numbers.table(&compared.table)?;
            Ok((table, compare_table(table, &compared.columns, &groups)))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let claims: Vec<_> = entry
        .claims
        .iter()
        .map(|c| (c, c.decide(&groups)))
        .collect();
    let facts = entry
        .facts
        .iter()
        .map(|id| numbers.fact(id))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let wall: f64 = groups
        .iter()
        .filter_map(|g| g.cells.get(metrics::WALL_TIME))
        .map(|s| s.mean * s.n as f64)
        .sum();
    let provenance = format!(
        "polab {}, budget `{}`: experiment {} `{}` on {}; {} of {} jobs succeeded, {} failed, {} \
         cancelled. Training took {:.0} s of wall time summed over the executions. polab's \
         figures are mean ± sample std over seeds (n executions).",
        env!("CARGO_PKG_VERSION"),
        spec.tags
            .iter()
            .find_map(|t| t.strip_prefix("budget:"))
            .unwrap_or("?"),
        experiment.id,
        experiment.name,
        client.base(),
        jobs.succeeded,
        jobs.total(),
        jobs.failed,
        jobs.cancelled,
        wall
    );
    let report = Report {
        title: &entry.title,
        provenance,
        tables,
        claims,
        facts,
        groups: &groups,
    };
    write("comparison.md", &report.markdown())?;
    write("comparison.csv", &report.csv())?;
    for (claim, decided) in &report.claims {
        outln!("  {}: {}", decided.verdict, claim.text);
    }
    outln!("{}: written to {}", named.name, dir.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn thesis_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../experiments/thesis")
    }

    /// Every entry at every budget: prepared (its thesis rows matched), its jobs valid
    /// configurations, and each group its claims name picked out by exactly one of its groups.
    #[test]
    fn every_entry_runs_at_every_budget_and_matches_its_thesis_rows() {
        let dir = thesis_dir();
        let all = entry::load_all(&dir).expect("the entries");
        let numbers = ThesisNumbers::load(&dir.join(NUMBERS_FILE)).expect("the numbers");
        assert!(all.len() >= 15, "{} entries", all.len());
        for named in &all {
            let entry = &named.entry;
            for budget in [Budget::Thesis, Budget::Laptop, Budget::Smoke] {
                let spec = match prepare(named, &numbers, budget) {
                    Ok(spec) => spec,
                    Err(e) => panic!("{} at {budget:?}: {e:#}", named.name),
                };
                for job in spec.expand().expect("expands") {
                    if let Err(e) = resolve_config(job.config.clone()) {
                        panic!("{} at {budget:?}: {e}: {}", named.name, job.config);
                    }
                }
                let groups = planned(&entry.experiment, &spec, entry.group_by.as_deref(), |c| {
                    resolve_config(c).ok()
                })
                .expect("groups");
                for claim in &entry.claims {
                    let decided = claim.decide(&groups);
                    assert!(
                        matches!(&decided.verdict, compare::Verdict::NoData(why) if why.contains("has no")),
                        "{}: claim `{}` does not pick its groups: {}",
                        named.name,
                        claim.text,
                        decided.verdict
                    );
                }
            }
        }
    }

    #[test]
    fn an_unknown_entry_is_an_error_naming_the_choices() {
        let all = entry::load_all(&thesis_dir()).expect("the entries");
        let err = select(&all, &["table-9.9".to_owned()])
            .expect_err("refused")
            .to_string();
        assert!(
            err.contains("table-9.9") && err.contains("table-7.3"),
            "{err}"
        );
        assert_eq!(
            select(&all, &["all".to_owned()]).map(|s| s.len()).ok(),
            Some(all.len())
        );
    }
}
