//! An entry of the thesis's evaluation: one file of `experiments/thesis/`, the experiment it
//! runs at the thesis's budget, and what its results are set beside. [`Budget`] scales it to
//! a laptop or to a seconds-long smoke run.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use polab_agents::TrainConfig;
use polab_api::{ExperimentSpec, XAxis, set_path};
use serde::Deserialize;
use serde_json::Value;

use super::compare::Claim;

/// One entry, as its file says.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Entry {
    /// What it reproduces, for people: "Table 7.3: ...".
    pub title: String,
    /// The thesis's tables its results are set beside.
    #[serde(default, rename = "compare")]
    pub tables: Vec<Compared>,
    /// The thesis's figures from its text (fact ids of `numbers.toml`) it quotes beside them.
    #[serde(default)]
    pub facts: Vec<String>,
    /// Settings the summary table and the charts group by; absent: every setting that varies
    /// but the seed.
    #[serde(default)]
    pub group_by: Option<Vec<String>>,
    /// The experiment at the thesis's budget.
    pub experiment: ExperimentSpec,
    /// Charts to draw.
    #[serde(default, rename = "chart")]
    pub charts: Vec<ChartEntry>,
    /// The thesis's claims about these results, checked against polab's.
    #[serde(default, rename = "claim")]
    pub claims: Vec<Claim>,
}

/// A thesis table an entry's results are set beside.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Compared {
    /// Its id in `numbers.toml`, such as `7.1a`.
    pub table: String,
    /// Each of its column headings and the summary-table column that measures it.
    pub columns: BTreeMap<String, String>,
}

/// A chart of an entry.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChartEntry {
    /// The metric series, such as `test/return`.
    pub metric: String,
    /// The x axis (`step` when absent).
    #[serde(default)]
    pub x: XAxis,
    /// A logarithmic y axis.
    #[serde(default)]
    pub log_y: bool,
}

impl ChartEntry {
    /// The file name of the chart, without extension: `test-return`.
    pub fn file_stem(&self) -> String {
        self.metric.replace('/', "-")
    }
}

/// An entry file by name: the file stem, such as `table-7.3`.
#[derive(Debug, Clone)]
pub struct Named {
    /// The name.
    pub name: String,
    /// The entry.
    pub entry: Entry,
}

/// Every entry of `dir` (each `*.toml` but `numbers.toml`), by name.
pub fn load_all(dir: &Path) -> anyhow::Result<Vec<Named>> {
    let listing = std::fs::read_dir(dir).with_context(|| {
        format!(
            "reading the entries in {} (run from the repository's root, or pass --from DIR)",
            dir.display()
        )
    })?;
    let mut paths: Vec<PathBuf> = listing
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .filter(|p| p.file_name().is_some_and(|n| n != super::NUMBERS_FILE))
        .collect();
    paths.sort();
    paths
        .into_iter()
        .map(|path| {
            let name = path
                .file_stem()
                .and_then(|s| s.to_str())
                .with_context(|| format!("{} has no usable name", path.display()))?
                .to_owned();
            let text = std::fs::read_to_string(&path)
                .with_context(|| format!("reading {}", path.display()))?;
            let entry: Entry =
                toml::from_str(&text).with_context(|| format!("in {}", path.display()))?;
            Ok(Named { name, entry })
        })
        .collect()
}

/// How much of the thesis's budget an entry runs at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Budget {
    /// As the thesis states it, for a fleet.
    Thesis,
    /// A quarter of every step count (epochs keep their number), the first two seeds, at most
    /// 10 evaluation episodes per epoch and 20 at the end: the suite's core in hours on a
    /// laptop.
    Laptop,
    /// One seed, two epochs of 32 steps, episodes cut at 16 steps, one evaluation episode,
    /// windows of 4 frames, layers 16 wide: about a second a job, so that CI runs every entry.
    Smoke,
}

impl Budget {
    /// Its name, as typed.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Thesis => "thesis",
            Self::Laptop => "laptop",
            Self::Smoke => "smoke",
        }
    }
}

/// The settings a budget scales, wherever the base configuration, the grid or a variant sets
/// them.
const STEP_COUNTS: [&str; 3] = ["steps", "pretrain_steps", "epoch_length"];
/// The width of every layer at the smoke budget, wherever it is set.
const SMOKE_WIDTH: (&str, u64) = ("agent.encoder.hidden", 16);

impl Entry {
    /// The experiment at `budget`, named by it.
    pub fn experiment(&self, budget: Budget) -> anyhow::Result<ExperimentSpec> {
        let mut spec = self.experiment.clone();
        spec.name = format!("{} [{}]", spec.name, budget.as_str());
        spec.tags.push(format!("budget:{}", budget.as_str()));
        let defaults = serde_json::to_value(TrainConfig::default())?;
        let at = |config: &Value, path: &str| config.get(path).or(defaults.get(path)).cloned();
        let scale: &dyn Fn(&str, &Value) -> Value = match budget {
            Budget::Thesis => return Ok(spec),
            Budget::Laptop => &|_, v| {
                v.as_u64()
                    .map_or_else(|| v.clone(), |n| Value::from(n.div_ceil(4)))
            },
            Budget::Smoke => &|path, _| match path {
                "steps" => Value::from(64),
                "epoch_length" => Value::from(32),
                _ => Value::from(16),
            },
        };
        for path in STEP_COUNTS {
            let base = at(&spec.config, path).context("a step count without a default")?;
            set_everywhere(&mut spec, path, base, |v| scale(path, v))?;
        }
        let (seeds, eval, final_eval) = match budget {
            Budget::Laptop => (2, 10, 20),
            _ => (1, 1, 1),
        };
        spec.seeds.truncate(seeds);
        for (path, most) in [("eval_episodes", eval), ("final_eval_episodes", final_eval)] {
            let n = at(&spec.config, path)
                .and_then(|v| v.as_u64())
                .unwrap_or(most);
            set_path(&mut spec.config, path, Value::from(n.min(most)))
                .map_err(anyhow::Error::msg)?;
        }
        if budget == Budget::Smoke {
            let set = |spec: &mut ExperimentSpec, path, value: u64| {
                set_path(&mut spec.config, path, Value::from(value)).map_err(anyhow::Error::msg)
            };
            set(&mut spec, "agent.batch_size", 16)?;
            set(&mut spec, "env_params.max_episode_steps", 16)?;
            // Short windows and narrow layers: a smoke run checks that the entry runs, not what
            // it learns (nor how fast at its own L).
            set(&mut spec, "seq_length", 4)?;
            let (path, narrow) = (SMOKE_WIDTH.0, Value::from(SMOKE_WIDTH.1));
            set_everywhere(&mut spec, path, narrow.clone(), |_| narrow.clone())?;
        }
        Ok(spec)
    }
}

/// Sets `path` to `f(base)` in the base configuration, and to `f(v)` for each value `v` the
/// grid or a variant gives it.
fn set_everywhere(
    spec: &mut ExperimentSpec,
    path: &str,
    base: Value,
    f: impl Fn(&Value) -> Value,
) -> anyhow::Result<()> {
    set_path(&mut spec.config, path, f(&base)).map_err(anyhow::Error::msg)?;
    if let Some(values) = spec.grid.get_mut(path) {
        values.iter_mut().for_each(|v| *v = f(v));
    }
    for variant in &mut spec.variants {
        if let Some(v) = variant.set.get_mut(path) {
            *v = f(v);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;

    fn entry() -> Entry {
        toml::from_str(
            r#"
            title = "Move pre-training"
            [experiment]
            name = "thesis: move"
            seeds = [1, 2, 3]
            [experiment.config]
            env = "POMove2d-v0"
            steps = 40000
            eval_episodes = 20
            [experiment.grid]
            pretrain_steps = [10000, 20000]
            [[experiment.variants]]
            name = "long"
            set = { steps = 60000 }
            "#,
        )
        .expect("an entry")
    }

    #[test]
    fn the_thesis_budget_is_the_file_as_written() {
        let spec = entry().experiment(Budget::Thesis).expect("spec");
        assert_eq!(spec.config["steps"], json!(40000));
        assert_eq!(spec.seeds, [1, 2, 3]);
        assert_eq!(spec.name, "thesis: move [thesis]");
    }

    #[test]
    fn the_laptop_budget_quarters_every_step_count_wherever_it_is_set() {
        let spec = entry().experiment(Budget::Laptop).expect("spec");
        assert_eq!(spec.config["steps"], json!(10000));
        // Absent from the file: the default's quarter.
        let epoch = TrainConfig::default().epoch_length.div_ceil(4);
        assert_eq!(spec.config["epoch_length"], json!(epoch));
        assert_eq!(spec.grid["pretrain_steps"], [json!(2500), json!(5000)]);
        assert_eq!(spec.variants[0].set["steps"], json!(15000));
        assert_eq!(spec.seeds, [1, 2]);
        assert_eq!(spec.config["eval_episodes"], json!(10));
        assert_eq!(spec.config["final_eval_episodes"], json!(20));
        assert!(spec.tags.contains(&"budget:laptop".to_owned()));
    }

    #[test]
    fn the_smoke_budget_runs_two_short_epochs_of_short_episodes() {
        let spec = entry().experiment(Budget::Smoke).expect("spec");
        assert_eq!(spec.config["steps"], json!(64));
        assert_eq!(spec.config["epoch_length"], json!(32));
        assert_eq!(spec.grid["pretrain_steps"], [json!(16), json!(16)]);
        assert_eq!(spec.config["env_params"]["max_episode_steps"], json!(16));
        assert_eq!(spec.config["seq_length"], json!(4));
        assert_eq!(spec.seeds, [1]);
        assert_eq!(spec.config["agent"]["encoder"]["hidden"], json!(16));
        spec.expand().expect("still a valid experiment");
    }
}
