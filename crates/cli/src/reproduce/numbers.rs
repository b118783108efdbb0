//! The thesis's numbers (`experiments/thesis/numbers.toml`), transcribed from its text with the
//! table and page of each.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use serde::Deserialize;
use serde_json::Value;

/// Every table and stated figure of the thesis that an entry compares with.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThesisNumbers {
    /// The tables and sub-tables.
    #[serde(rename = "table")]
    pub tables: Vec<ThesisTable>,
    /// Figures the text states, and the hyperparameters of tables A.1 and A.2.
    #[serde(default, rename = "fact")]
    pub facts: Vec<Fact>,
}

/// One (sub-)table, as printed.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThesisTable {
    /// The thesis's number, sub-tables with their letter: `7.1a`.
    pub id: String,
    /// The caption as printed.
    pub caption: String,
    /// Its page.
    pub page: u32,
    /// polab's id of the environment it reports.
    pub env: String,
    /// The value columns' headings.
    pub columns: Vec<String>,
    /// The label of the row the values are percentages relative to, if they are.
    pub relative_to: Option<String>,
    /// What is odd about it.
    pub note: Option<String>,
    /// Its rows.
    #[serde(rename = "row")]
    pub rows: Vec<ThesisRow>,
}

/// One row of a thesis table.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThesisRow {
    /// The row's label as printed.
    pub label: String,
    /// polab's settings that identify it.
    pub params: BTreeMap<String, Value>,
    /// Its values, in column order.
    pub values: Vec<f64>,
    /// What was inferred where the text lost the table's layout.
    pub note: Option<String>,
}

/// A figure the thesis states in its text.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fact {
    /// Its id, such as `7.6.2-time-mlp-320`.
    pub id: String,
    /// Its section.
    pub section: String,
    /// Its page.
    pub page: u32,
    /// The sentence, verbatim.
    pub text: String,
    /// The number it states, if one.
    pub value: Option<f64>,
    /// The numbers it states, if several.
    pub values: Option<Vec<f64>>,
    /// The unit.
    pub unit: Option<String>,
    /// What is uncertain about it.
    pub note: Option<String>,
}

impl ThesisNumbers {
    /// Reads and checks the file: every row as wide as its table.
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let numbers: Self =
            toml::from_str(&text).with_context(|| format!("in {}", path.display()))?;
        for table in &numbers.tables {
            for row in &table.rows {
                anyhow::ensure!(
                    row.values.len() == table.columns.len(),
                    "{}: table {} row `{}` has {} values for {} columns",
                    path.display(),
                    table.id,
                    row.label,
                    row.values.len(),
                    table.columns.len()
                );
            }
            if let Some(base) = &table.relative_to {
                anyhow::ensure!(
                    table.rows.iter().any(|r| &r.label == base),
                    "{}: table {} is relative to `{base}`, which it has no row of",
                    path.display(),
                    table.id
                );
            }
        }
        Ok(numbers)
    }

    /// The table `id`, or an error naming the ones there are.
    pub fn table(&self, id: &str) -> anyhow::Result<&ThesisTable> {
        self.tables.iter().find(|t| t.id == id).with_context(|| {
            let ids: Vec<_> = self.tables.iter().map(|t| t.id.as_str()).collect();
            format!("no thesis table {id}; there are {}", ids.join(", "))
        })
    }

    /// The fact `id`, or an error.
    pub fn fact(&self, id: &str) -> anyhow::Result<&Fact> {
        self.facts
            .iter()
            .find(|f| f.id == id)
            .with_context(|| format!("no thesis fact `{id}` in the numbers file"))
    }
}
