//! Expanding an experiment into its jobs: every combination of the grid, once per seed.

use serde_json::{Map, Value};
use utoipa::openapi::schema::{ArrayBuilder, ObjectBuilder, Schema, SchemaFormat, SchemaType};
use utoipa::openapi::{KnownFormat, Type};

use crate::ExperimentSpec;

/// Where a configuration names its environment id.
pub const ENV_PATH: &str = "env";
/// Where a configuration names its encoder kind.
pub const ENCODER_PATH: &str = "agent.encoder.kind";
/// Where a configuration holds its seed.
pub const SEED_PATH: &str = "seed";
/// Where a configuration holds its cost limit d (null: unconstrained).
pub const COST_LIMIT_PATH: &str = "agent.cost_limit";
/// The setting that names a job's variant (see [`ExperimentSpec::variants`]).
pub const VARIANT_PATH: &str = "variant";

/// The most jobs one experiment may expand into.
const MAX_JOBS: usize = 100_000;

/// One job of an experiment before the server stores it.
#[derive(Debug, Clone, PartialEq)]
pub struct JobSpec {
    /// The grid point and the seed, by dotted path.
    pub params: Map<String, Value>,
    /// The base configuration with the grid point and seed set.
    pub config: Value,
    /// The seed.
    pub seed: u64,
}

impl ExperimentSpec {
    /// The jobs, grid keys varying slowest in key order and seeds fastest.
    pub fn expand(&self) -> Result<Vec<JobSpec>, String> {
        if self.name.trim().is_empty() {
            return Err("an experiment needs a name".into());
        }
        if !self.config.is_object() {
            return Err("`config` must be a table of training settings".into());
        }
        if self.seeds.is_empty() {
            return Err("`seeds` must hold at least one seed".into());
        }
        if self.max_attempts == 0 {
            return Err("`max_attempts` must be at least 1".into());
        }
        if let Some(seed) = self.seeds.iter().find(|s| i64::try_from(**s).is_err()) {
            return Err(format!("seed {seed} is out of range: seeds are below 2^63"));
        }
        let mut seen = std::collections::BTreeSet::new();
        if let Some(seed) = self.seeds.iter().find(|s| !seen.insert(**s)) {
            return Err(format!("seed {seed} is listed twice"));
        }
        for (path, values) in &self.grid {
            if path == SEED_PATH || path == VARIANT_PATH {
                return Err(format!("vary `{path}` with `{path}s`, not in the grid"));
            }
            if values.is_empty() {
                return Err(format!("grid entry `{path}` has no values"));
            }
        }
        self.check_variants()?;
        let variants = self.variants.len().max(1);
        let count = self
            .grid
            .values()
            .try_fold(self.seeds.len() * variants, |n, v| n.checked_mul(v.len()))
            .filter(|&n| n <= MAX_JOBS)
            .ok_or_else(|| format!("the experiment expands into more than {MAX_JOBS} jobs"))?;
        let mut jobs = Vec::with_capacity(count);
        for k in 0..count {
            // Mixed-radix digits of k: the variant varies slowest, then the grid keys in order,
            // the seed fastest.
            let mut rest = k;
            let seed = self.seeds[rest % self.seeds.len()];
            rest /= self.seeds.len();
            let mut point = Vec::with_capacity(self.grid.len());
            for (path, values) in self.grid.iter().rev() {
                point.push((path, &values[rest % values.len()]));
                rest /= values.len();
            }
            let mut config = self.config.clone();
            let mut params = Map::new();
            if let Some(variant) = self.variants.get(rest) {
                for (path, value) in &variant.set {
                    set_path(&mut config, path, value.clone())?;
                }
                params.insert(VARIANT_PATH.into(), Value::from(variant.name.clone()));
            }
            for (path, value) in point.into_iter().rev() {
                set_path(&mut config, path, value.clone())?;
                params.insert(path.clone(), value.clone());
            }
            set_path(&mut config, SEED_PATH, Value::from(seed))?;
            params.insert(SEED_PATH.into(), Value::from(seed));
            jobs.push(JobSpec {
                params,
                config,
                seed,
            });
        }
        Ok(jobs)
    }

    fn check_variants(&self) -> Result<(), String> {
        let mut names = std::collections::BTreeSet::new();
        for variant in &self.variants {
            if variant.name.trim().is_empty() {
                return Err("a variant needs a name".into());
            }
            if !names.insert(variant.name.as_str()) {
                return Err(format!("variant `{}` is listed twice", variant.name));
            }
            for path in variant.set.keys() {
                if path == SEED_PATH || self.grid.contains_key(path) {
                    return Err(format!(
                        "variant `{}` sets `{path}`, which the {} varies",
                        variant.name,
                        if path == SEED_PATH { "seeds" } else { "grid" }
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Sets the value at a dotted path, creating the tables on the way.
pub fn set_path(config: &mut Value, path: &str, value: Value) -> Result<(), String> {
    let mut node = config;
    let mut keys = path.split('.').peekable();
    while let Some(key) = keys.next() {
        if key.is_empty() {
            return Err(format!("`{path}` is not a dotted path"));
        }
        let Value::Object(table) = node else {
            return Err(format!(
                "`{path}`: `{key}` lies inside a value that is not a table"
            ));
        };
        if keys.peek().is_none() {
            table.insert(key.to_owned(), value);
            return Ok(());
        }
        node = table
            .entry(key.to_owned())
            .or_insert_with(|| Value::Object(Map::new()));
    }
    Err(format!("`{path}` is not a dotted path"))
}

/// Every leaf of a configuration with its dotted path (arrays are leaves), in key order.
pub fn flatten(config: &Value) -> Vec<(String, Value)> {
    fn walk(prefix: &str, value: &Value, out: &mut Vec<(String, Value)>) {
        match value {
            Value::Object(table) if !table.is_empty() => {
                for (key, v) in table {
                    let path = if prefix.is_empty() {
                        key.clone()
                    } else {
                        format!("{prefix}.{key}")
                    };
                    walk(&path, v, out);
                }
            }
            _ => out.push((prefix.to_owned(), value.clone())),
        }
    }
    let mut out = Vec::new();
    walk("", config, &mut out);
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// The document's schema of [`ExperimentSpec::grid`]: dotted paths, each to a list of at least
/// one value of any type.
pub(crate) fn grid_schema() -> Schema {
    let values = ArrayBuilder::new()
        .items(ObjectBuilder::new().schema_type(SchemaType::AnyValue))
        .min_items(Some(1));
    let paths = ObjectBuilder::new()
        .schema_type(Type::String)
        .pattern(Some(r"^[^.]+(\.[^.]+)*$"));
    ObjectBuilder::new()
        .schema_type(Type::Object)
        .additional_properties(Some(values))
        .property_names(Some(paths))
        .description(Some(
            "Hyperparameters to vary: a dotted path into `config` (such as `agent.cost_limit`) and \
             the values it takes. Every combination becomes a job.",
        ))
        .into()
}

/// The document's schema of [`ExperimentSpec::seeds`]: at least one, none twice, each a
/// non-negative 64-bit integer.
pub(crate) fn seeds_schema() -> Schema {
    let seed = ObjectBuilder::new()
        .schema_type(Type::Integer)
        .format(Some(SchemaFormat::KnownFormat(KnownFormat::Int64)))
        .minimum(Some(0));
    ArrayBuilder::new()
        .items(seed)
        .min_items(Some(1))
        .unique_items(true)
        .description(Some(
            "Seeds: each grid point runs once per seed; each at most once.",
        ))
        .into()
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;

    fn spec(grid: Value, seeds: Vec<u64>) -> ExperimentSpec {
        serde_json::from_value(json!({
            "name": "canon", "config": {"env": "POCanon16-v0", "agent": {"gamma": 0.9}},
            "grid": grid, "seeds": seeds,
        }))
        .expect("a valid spec")
    }

    #[test]
    fn the_grid_expands_into_every_combination_and_seed() {
        let jobs = spec(
            json!({"agent.cost_limit": [10, 20], "agent.encoder.kind": ["mlp", "gru", "lstm"]}),
            vec![1, 2],
        )
        .expand()
        .expect("expands");
        assert_eq!(jobs.len(), 12);
        let first = &jobs[0];
        assert_eq!(
            first.config,
            json!({"env": "POCanon16-v0", "seed": 1,
                   "agent": {"gamma": 0.9, "cost_limit": 10, "encoder": {"kind": "mlp"}}})
        );
        assert_eq!(jobs[1].seed, 2);
        assert_eq!(jobs[2].params["agent.encoder.kind"], json!("gru"));
        assert_eq!(jobs[11].params["agent.cost_limit"], json!(20));
        let distinct: std::collections::BTreeSet<String> =
            jobs.iter().map(|j| j.config.to_string()).collect();
        assert_eq!(distinct.len(), 12);
    }

    #[test]
    fn bad_specs_are_refused_with_the_reason() {
        let err = |grid, seeds| spec(grid, seeds).expand().expect_err("refused");
        assert_eq!(
            err(json!({}), vec![]),
            "`seeds` must hold at least one seed"
        );
        assert_eq!(err(json!({}), vec![3, 3]), "seed 3 is listed twice");
        assert_eq!(
            err(json!({"agent.tau": []}), vec![1]),
            "grid entry `agent.tau` has no values"
        );
        assert!(err(json!({"seed": [1]}), vec![1]).contains("seeds"));
        assert!(err(json!({"agent.gamma.x": [1]}), vec![1]).contains("not a table"));
        let wide = Value::Array(vec![json!(0); 400]);
        let huge = json!({"a": wide.clone(), "b": wide});
        assert!(err(huge, vec![1]).contains("more than"));
    }

    #[test]
    fn variants_are_one_more_dimension_named_in_the_params() {
        let mut spec = spec(json!({"agent.cost_limit": [null, 20]}), vec![1]);
        spec.variants = serde_json::from_value(json!([
            {"name": "MLP", "set": {"agent.encoder.kind": "mlp", "agent.encoder.layers": 3}},
            {"name": "SA(4)", "set": {"agent.encoder.kind": "attention", "agent.encoder.heads": 4}},
        ]))
        .expect("variants");
        let jobs = spec.expand().expect("expands");
        assert_eq!(jobs.len(), 4);
        assert_eq!(jobs[0].params["variant"], json!("MLP"));
        assert_eq!(jobs[0].config["agent"]["encoder"]["layers"], json!(3));
        assert_eq!(jobs[1].params["agent.cost_limit"], json!(20));
        assert_eq!(jobs[3].params["variant"], json!("SA(4)"));
        assert_eq!(jobs[3].config["agent"]["encoder"]["heads"], json!(4));
        assert_eq!(
            jobs[3].config["agent"]["gamma"],
            json!(0.9),
            "the base is kept"
        );
        assert!(jobs[3].config["agent"]["encoder"].get("layers").is_none());

        let refused = |variants: Value| {
            let mut s = spec.clone();
            s.variants = serde_json::from_value(variants).expect("variants");
            s.expand().expect_err("refused")
        };
        assert!(refused(json!([{"name": " ", "set": {}}])).contains("name"));
        assert!(
            refused(json!([{"name": "a", "set": {}}, {"name": "a", "set": {}}])).contains("twice")
        );
        assert!(refused(json!([{"name": "a", "set": {"agent.cost_limit": 1}}])).contains("grid"));
        assert!(refused(json!([{"name": "a", "set": {"seed": 1}}])).contains("seeds"));
    }

    #[test]
    fn flatten_lists_the_leaves_by_path() {
        let leaves =
            flatten(&json!({"env": "x", "agent": {"encoder": {"kind": "gru"}, "d": null}}));
        assert_eq!(
            leaves,
            vec![
                ("agent.d".to_owned(), Value::Null),
                ("agent.encoder.kind".to_owned(), json!("gru")),
                ("env".to_owned(), json!("x")),
            ]
        );
    }
}
