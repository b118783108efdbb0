//! polab's results beside the thesis's: every cell of a thesis table next to polab's mean ±
//! std over seeds, and each of the thesis's claims with a verdict computed from the data.

use std::collections::BTreeMap;
use std::fmt::{self, Write as _};

use polab_api::{ExperimentSpec, SummaryTable, VARIANT_PATH, group_label, set_path};
use serde::Deserialize;
use serde_json::{Map, Value};

use super::numbers::{Fact, ThesisTable};

/// A figure over seeds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stat {
    /// Mean.
    pub mean: f64,
    /// Sample standard deviation.
    pub std: f64,
    /// Executions.
    pub n: u64,
}

impl Stat {
    /// The standard error of the mean; infinite from one execution, whose spread is unknown.
    fn sem(&self) -> f64 {
        if self.n < 2 {
            f64::INFINITY
        } else {
            self.std / (self.n as f64).sqrt()
        }
    }
}

impl fmt::Display for Stat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (mean, std) = polab_api::mean_and_spread(self.mean, self.std);
        write!(f, "{mean} ± {std} (n={})", self.n)
    }
}

/// Four significant digits, in the thesis's exponent notation outside [0.01, 10^5).
pub fn figure(v: f64) -> String {
    if !v.is_finite() {
        return v.to_string();
    }
    let a = v.abs();
    if a == 0.0 || (0.01..1e5).contains(&a) {
        let magnitude = if a == 0.0 {
            0
        } else {
            a.log10().floor() as i32
        };
        let decimals = (3 - magnitude).max(0) as usize;
        format!("{v:.decimals$}")
    } else {
        format!("{v:.3e}")
    }
}

/// One group of polab's executions: its settings in full and its figures by column key.
#[derive(Debug, Clone)]
pub struct Measured {
    /// How the summary table names the group.
    pub label: String,
    /// The training configuration the group ran, with its variant's and grid point's settings.
    pub settings: Value,
    /// Figures by the summary table's column keys (`test/return`, `final/train/cost`, ...).
    pub cells: BTreeMap<String, Stat>,
}

/// The settings of the group `key` of an experiment run at some budget (`run`), as the
/// entry's thesis-budget experiment (`thesis`) states them: its configuration with the
/// group's variant and grid values set, grid values scaled by the budget read back at their
/// place in the thesis's grid, then completed by `resolve` (the learner's defaults) where it
/// can be, and the variant's name under `variant`.
pub fn settings(
    thesis: &ExperimentSpec,
    run: &ExperimentSpec,
    key: &Map<String, Value>,
    resolve: impl Fn(Value) -> Option<Value>,
) -> Value {
    let mut settings = thesis.config.clone();
    let variant = key.get(VARIANT_PATH).and_then(Value::as_str);
    if let Some(v) = thesis
        .variants
        .iter()
        .find(|v| Some(v.name.as_str()) == variant)
    {
        for (path, value) in &v.set {
            let _ = set_path(&mut settings, path, value.clone());
        }
    }
    for (path, value) in key {
        if path == VARIANT_PATH {
            continue;
        }
        let at_thesis = run
            .grid
            .get(path)
            .zip(thesis.grid.get(path))
            .and_then(|(ran, stated)| {
                ran.iter()
                    .position(|v| v == value)
                    .and_then(|i| stated.get(i))
            });
        let _ = set_path(&mut settings, path, at_thesis.unwrap_or(value).clone());
    }
    let mut settings = resolve(settings.clone()).unwrap_or(settings);
    if let (Some(name), Value::Object(table)) = (variant, &mut settings) {
        table.insert(VARIANT_PATH.into(), Value::from(name));
    }
    settings
}

/// polab's groups from a summary table of the executions of `run`, the entry's experiment
/// `thesis` at some budget.
pub fn measured(
    thesis: &ExperimentSpec,
    run: &ExperimentSpec,
    table: &SummaryTable,
    resolve: impl Fn(Value) -> Option<Value>,
) -> Vec<Measured> {
    table
        .rows
        .iter()
        .map(|row| {
            let cells = table
                .columns
                .iter()
                .zip(&row.cells)
                .filter_map(|(column, cell)| {
                    let (mean, std) = (cell.mean?, cell.std.unwrap_or(0.0));
                    Some((
                        column.key.clone(),
                        Stat {
                            mean,
                            std,
                            n: cell.n,
                        },
                    ))
                })
                .collect();
            Measured {
                label: group_label(&row.key),
                settings: settings(thesis, run, &row.key, &resolve),
                cells,
            }
        })
        .collect()
}

/// The groups an experiment will have, grouped by `group_by` (absent: every setting that
/// varies but the seed), with no figures yet: what a thesis table can be matched with before
/// anything runs.
pub fn planned(
    thesis: &ExperimentSpec,
    run: &ExperimentSpec,
    group_by: Option<&[String]>,
    resolve: impl Fn(Value) -> Option<Value>,
) -> Result<Vec<Measured>, String> {
    let jobs = run.expand()?;
    let mut keys: Vec<Map<String, Value>> = Vec::new();
    for job in &jobs {
        let key: Map<String, Value> = job
            .params
            .iter()
            .filter(|(path, _)| match group_by {
                Some(paths) => paths.contains(path),
                None => path.as_str() != polab_api::SEED_PATH,
            })
            .map(|(p, v)| (p.clone(), v.clone()))
            .collect();
        if !keys.contains(&key) {
            keys.push(key);
        }
    }
    Ok(keys
        .iter()
        .map(|key| Measured {
            label: group_label(key),
            settings: settings(thesis, run, key, &resolve),
            cells: BTreeMap::new(),
        })
        .collect())
}

/// The thesis rows of `table` that do not pick out exactly one of `groups`, with why.
pub fn unmatched(table: &ThesisTable, groups: &[Measured]) -> Vec<String> {
    table
        .rows
        .iter()
        .filter_map(|row| {
            pick(groups, &row.params)
                .err()
                .map(|why| format!("{} `{}`: {why}", table.id, row.label))
        })
        .collect()
}

/// The value at a dotted path; `Null` where absent.
fn lookup<'a>(settings: &'a Value, path: &str) -> &'a Value {
    path.split('.')
        .try_fold(settings, |node, key| node.get(key))
        .unwrap_or(&Value::Null)
}

/// Whether a setting has the value a selector asks for: numbers by value, and `"none"` (the
/// unconstrained limit in TOML) as null.
fn same(actual: &Value, wanted: &Value) -> bool {
    let unset = |v: &Value| v.is_null() || v.as_str() == Some("none");
    match (actual.as_f64(), wanted.as_f64()) {
        (Some(a), Some(b)) => a == b,
        _ => (unset(actual) && unset(wanted)) || actual == wanted,
    }
}

/// Settings that pick out groups.
pub type Selector = BTreeMap<String, Value>;

/// The one group `selector` picks out, or why there is none.
fn pick<'a>(groups: &'a [Measured], selector: &Selector) -> Result<&'a Measured, String> {
    let found: Vec<_> = groups
        .iter()
        .filter(|g| {
            selector
                .iter()
                .all(|(path, wanted)| same(lookup(&g.settings, path), wanted))
        })
        .collect();
    match found.as_slice() {
        [one] => Ok(one),
        [] => Err(format!("no group has {}", describe(selector))),
        many => Err(format!(
            "{} groups have {}: {}",
            many.len(),
            describe(selector),
            many.iter()
                .map(|g| g.label.as_str())
                .collect::<Vec<_>>()
                .join("; ")
        )),
    }
}

fn describe(selector: &Selector) -> String {
    selector
        .iter()
        .map(|(path, value)| format!("{path}={value}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// One of the thesis's claims about an entry's results, in a form the data can decide.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Claim {
    /// The claim in words.
    pub text: String,
    /// Where the thesis makes it.
    pub source: String,
    /// The summary-table column it is about (`test/cost`, `final/train/return`, ...).
    pub metric: String,
    /// Groups along which the metric rises.
    #[serde(default)]
    pub increasing: Vec<Selector>,
    /// Groups along which the metric falls.
    #[serde(default)]
    pub decreasing: Vec<Selector>,
    /// Groups the first of which has the highest metric: above each of the others.
    #[serde(default)]
    pub highest: Vec<Selector>,
    /// Groups the first of which has the lowest metric: below each of the others.
    #[serde(default)]
    pub lowest: Vec<Selector>,
    /// Groups whose metric is the first's, within `tolerance`.
    #[serde(default)]
    pub alike: Vec<Selector>,
    /// Groups along which the metric grows by `ratio` at each step, within `tolerance` of it.
    #[serde(default)]
    pub growth: Vec<Selector>,
    /// Each step's ratio of means in a `growth` claim.
    pub ratio: Option<f64>,
    /// How far `alike` groups may lie from the first group's mean, or a `growth` claim's step
    /// ratios from `ratio`, as a fraction of it.
    #[serde(default)]
    pub tolerance: f64,
    /// Groups whose metric lies below `below` or above `above`.
    #[serde(default)]
    pub groups: Vec<Selector>,
    /// The bound the groups stay under.
    pub below: Option<f64>,
    /// The bound the groups stay over.
    pub above: Option<f64>,
}

/// What the data say of a claim. A difference counts when it exceeds twice its standard error
/// (the groups' standard errors of the mean added in quadrature; a group of one execution has
/// no spread to go by, so its differences never count).
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Every step goes the claimed way, beyond the spread.
    Holds,
    /// The means go the claimed way, but some step lies within the spread.
    Leans,
    /// Some mean goes against the claim, within the spread.
    Unclear,
    /// Some step goes against the claim, beyond the spread.
    Fails,
    /// The data cannot decide: a group is missing or ambiguous, or the claim is malformed.
    NoData(String),
}

impl fmt::Display for Verdict {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Holds => f.write_str("holds"),
            Self::Leans => f.write_str("leans (the means agree, within the spread)"),
            Self::Unclear => f.write_str("unclear (the means do not agree, within the spread)"),
            Self::Fails => f.write_str("fails"),
            Self::NoData(why) => write!(f, "no verdict: {why}"),
        }
    }
}

/// How one comparison `a < b` comes out.
fn below(a: (f64, f64), b: (f64, f64)) -> Verdict {
    let ((ma, sa), (mb, sb)) = (a, b);
    let diff = mb - ma;
    // A group of one execution has an infinite standard error: its differences stay within.
    let margin = 2.0 * sa.hypot(sb);
    if diff > margin {
        Verdict::Holds
    } else if diff < -margin {
        Verdict::Fails
    } else if diff > 0.0 {
        Verdict::Leans
    } else {
        Verdict::Unclear
    }
}

/// How `b` lying within `tolerance` of `a` comes out: the distance of the means against the
/// tolerance, beyond or within twice the difference's standard error.
fn alike(a: (f64, f64), b: (f64, f64), tolerance: f64) -> Verdict {
    let ((ma, sa), (mb, sb)) = (a, b);
    let excess = (mb - ma).abs() - tolerance * ma.abs();
    let margin = 2.0 * sa.hypot(sb);
    if excess + margin <= 0.0 {
        Verdict::Holds
    } else if excess > margin {
        Verdict::Fails
    } else if excess <= 0.0 {
        Verdict::Leans
    } else {
        Verdict::Unclear
    }
}

/// The ratio `b / a` of two means and its standard error, to first order (the delta method);
/// `None` where `a` is 0.
fn step_ratio(a: (f64, f64), b: (f64, f64)) -> Option<(f64, f64)> {
    let ((ma, sa), (mb, sb)) = (a, b);
    if ma == 0.0 {
        return None;
    }
    let r = mb / ma;
    Some((r, sb.hypot(r * sa) / ma.abs()))
}

/// The weakest of some verdicts.
fn weakest(verdicts: impl IntoIterator<Item = Verdict>) -> Verdict {
    let rank = |v: &Verdict| match v {
        Verdict::Holds => 0,
        Verdict::Leans => 1,
        Verdict::Unclear => 2,
        Verdict::Fails => 3,
        Verdict::NoData(_) => 4,
    };
    verdicts
        .into_iter()
        .max_by_key(rank)
        .unwrap_or_else(|| Verdict::NoData("the claim names no group".into()))
}

/// A claim decided, with the figures it was decided on.
#[derive(Debug, Clone)]
pub struct Decided {
    /// The verdict.
    pub verdict: Verdict,
    /// Each group's label and figure, in the claim's order.
    pub evidence: Vec<(String, Stat)>,
}

impl Claim {
    /// The verdict of polab's `groups` on this claim.
    pub fn decide(&self, groups: &[Measured]) -> Decided {
        let likeness = !self.alike.is_empty() || !self.growth.is_empty();
        if self.tolerance < 0.0 || (self.tolerance != 0.0 && !likeness) {
            return no_data(
                "`tolerance`, a fraction of at least 0, belongs to an `alike` or `growth` claim",
            );
        }
        if self.growth.is_empty() != self.ratio.is_none() || self.ratio.is_some_and(|r| r <= 0.0) {
            return no_data("a `growth` claim, and it alone, states a `ratio` above 0");
        }
        let mut named = [
            &self.increasing,
            &self.decreasing,
            &self.highest,
            &self.lowest,
            &self.alike,
            &self.growth,
            &self.groups,
        ]
        .into_iter()
        .filter(|c| !c.is_empty());
        let (Some(chain), None) = (named.next(), named.next()) else {
            return no_data(
                "a claim names its groups in one of `increasing`, `decreasing`, `highest`, \
                 `lowest`, `alike`, `growth` and `groups`",
            );
        };
        let mut evidence = Vec::new();
        for selector in chain {
            let group = match pick(groups, selector) {
                Ok(g) => g,
                Err(why) => return no_data(&why),
            };
            let Some(stat) = group.cells.get(&self.metric) else {
                return no_data(&format!("{} has no `{}`", group.label, self.metric));
            };
            evidence.push((group.label.clone(), *stat));
        }
        let at = |s: &Stat| (s.mean, s.sem());
        let verdict = if !self.groups.is_empty() {
            match (self.below, self.above) {
                (Some(bound), None) => {
                    weakest(evidence.iter().map(|(_, s)| below(at(s), (bound, 0.0))))
                }
                (None, Some(bound)) => {
                    weakest(evidence.iter().map(|(_, s)| below((bound, 0.0), at(s))))
                }
                _ => return no_data("a claim on `groups` needs one of `below` and `above`"),
            }
        } else if chain.len() < 2 {
            return no_data("a comparison needs two groups at least");
        } else if !self.alike.is_empty() {
            let first = at(&evidence[0].1);
            weakest(
                evidence[1..]
                    .iter()
                    .map(|(_, s)| alike(first, at(s), self.tolerance)),
            )
        } else if let Some(ratio) = self.ratio {
            let steps: Option<Vec<_>> = evidence
                .windows(2)
                .map(|w| step_ratio(at(&w[0].1), at(&w[1].1)))
                .collect();
            let Some(steps) = steps else {
                return no_data("a `growth` step starts from a mean of 0");
            };
            weakest(
                steps
                    .into_iter()
                    .map(|r| alike((ratio, 0.0), r, self.tolerance)),
            )
        } else if !self.highest.is_empty() || !self.lowest.is_empty() {
            let (first, top) = (at(&evidence[0].1), !self.highest.is_empty());
            weakest(evidence[1..].iter().map(|(_, s)| {
                if top {
                    below(at(s), first)
                } else {
                    below(first, at(s))
                }
            }))
        } else {
            let rising = !self.increasing.is_empty();
            weakest(evidence.windows(2).map(|w| {
                let (a, b) = (at(&w[0].1), at(&w[1].1));
                if rising { below(a, b) } else { below(b, a) }
            }))
        };
        Decided { verdict, evidence }
    }
}

fn no_data(why: &str) -> Decided {
    Decided {
        verdict: Verdict::NoData(why.to_owned()),
        evidence: Vec::new(),
    }
}

/// One cell of a thesis table beside polab's.
#[derive(Debug, Clone)]
pub struct CellComparison {
    /// The thesis's row label.
    pub row: String,
    /// The thesis's column heading.
    pub column: String,
    /// The thesis's value as printed.
    pub thesis: f64,
    /// polab's figure: mean ± std over seeds, or, in a relative table, the percentage relative
    /// to the baseline group's mean (std then 0).
    pub polab: Result<Stat, String>,
}

/// Every cell of `table` beside polab's, its columns measured by `columns` (thesis heading ->
/// summary-table key).
pub fn compare_table(
    table: &ThesisTable,
    columns: &BTreeMap<String, String>,
    groups: &[Measured],
) -> Vec<CellComparison> {
    let baseline = table.relative_to.as_ref().map(|label| {
        table
            .rows
            .iter()
            .find(|r| &r.label == label)
            .map(|r| pick(groups, &r.params))
    });
    let mut out = Vec::new();
    for row in &table.rows {
        let group = pick(groups, &row.params);
        for (heading, &thesis) in table.columns.iter().zip(&row.values) {
            let polab = (|| {
                let key = columns
                    .get(heading)
                    .ok_or_else(|| format!("the entry measures no `{heading}`"))?;
                let group = group.as_ref().map_err(Clone::clone)?;
                let stat = *group
                    .cells
                    .get(key)
                    .ok_or_else(|| format!("{} has no `{key}`", group.label))?;
                match &baseline {
                    None => Ok(stat),
                    Some(base) => {
                        let base = base
                            .as_ref()
                            .ok_or("the baseline row is missing")?
                            .as_ref()
                            .map_err(|e| format!("baseline: {e}"))?;
                        let b = base
                            .cells
                            .get(key)
                            .ok_or_else(|| format!("the baseline has no `{key}`"))?
                            .mean;
                        Ok(Stat {
                            mean: 100.0 * (stat.mean - b) / b.abs(),
                            std: 0.0,
                            n: stat.n,
                        })
                    }
                }
            })();
            out.push(CellComparison {
                row: row.label.clone(),
                column: heading.clone(),
                thesis,
                polab,
            });
        }
    }
    out
}

/// The comparison of one entry as Markdown: each thesis table beside polab's, the claims with
/// their verdicts, the thesis's stated figures, and what polab ran.
pub struct Report<'a> {
    /// The entry's title.
    pub title: &'a str,
    /// What was run, for the header: budget, experiment, executions.
    pub provenance: String,
    /// The thesis tables and their comparisons.
    pub tables: Vec<(&'a ThesisTable, Vec<CellComparison>)>,
    /// The claims and their verdicts.
    pub claims: Vec<(&'a Claim, Decided)>,
    /// The thesis's stated figures the entry quotes.
    pub facts: Vec<&'a Fact>,
    /// polab's groups.
    pub groups: &'a [Measured],
}

impl Report<'_> {
    /// The report as Markdown.
    pub fn markdown(&self) -> String {
        let mut md = format!("# {}\n\n{}\n", self.title, self.provenance);
        for (table, cells) in &self.tables {
            let _ = write!(
                md,
                "\n## Thesis table {} (p. {}), {}\n\n{}\n\n",
                table.id, table.page, table.env, table.caption
            );
            if let Some(base) = &table.relative_to {
                let _ = writeln!(
                    md,
                    "Values are percentages relative to `{base}`; polab's are its means' \
                     percentages relative to its own `{base}`.\n"
                );
            }
            md.push_str("| row |");
            for c in &table.columns {
                let _ = write!(md, " {c}: thesis | polab |");
            }
            md.push_str("\n|---|");
            md.push_str(&"---|---|".repeat(table.columns.len()));
            md.push('\n');
            for row in cells.chunks(table.columns.len().max(1)) {
                let _ = write!(md, "| {} |", row[0].row);
                for cell in row {
                    let polab = match &cell.polab {
                        Ok(s) if table.relative_to.is_some() => {
                            format!("{:+.2}% (n={})", s.mean, s.n)
                        }
                        Ok(s) => s.to_string(),
                        Err(why) => format!("- ({why})"),
                    };
                    let _ = write!(md, " {} | {polab} |", figure(cell.thesis));
                }
                md.push('\n');
            }
            let notes: Vec<_> = table
                .rows
                .iter()
                .filter_map(|r| r.note.as_ref().map(|n| format!("- {}: {n}", r.label)))
                .chain(table.note.iter().map(|n| format!("- the table: {n}")))
                .collect();
            if !notes.is_empty() {
                let _ = write!(md, "\nTranscription notes:\n{}\n", notes.join("\n"));
            }
        }
        if !self.claims.is_empty() {
            md.push_str("\n## The thesis's claims\n\n");
            for (claim, decided) in &self.claims {
                let evidence = decided
                    .evidence
                    .iter()
                    .map(|(label, s)| format!("{label}: {s}"))
                    .collect::<Vec<_>>()
                    .join("; ");
                let _ = writeln!(
                    md,
                    "- **{}**: {} ({}; `{}`: {evidence})",
                    decided.verdict, claim.text, claim.source, claim.metric
                );
            }
        }
        if !self.facts.is_empty() {
            md.push_str("\n## The thesis's stated figures\n\n");
            for fact in &self.facts {
                let value = match (fact.value, &fact.values) {
                    (Some(v), _) => format!(" = {}", figure(v)),
                    (None, Some(vs)) => format!(
                        " = {}",
                        vs.iter().map(|&v| figure(v)).collect::<Vec<_>>().join(", ")
                    ),
                    _ => String::new(),
                };
                let unit = fact.unit.as_deref().unwrap_or("");
                let note = fact
                    .note
                    .as_deref()
                    .map_or(String::new(), |n| format!(" ({n})"));
                let _ = writeln!(
                    md,
                    "- {} (section {}, p. {}){value} {unit}: \"{}\"{note}",
                    fact.id, fact.section, fact.page, fact.text
                );
            }
        }
        let keys: std::collections::BTreeSet<&String> =
            self.groups.iter().flat_map(|g| g.cells.keys()).collect();
        md.push_str("\n## polab's groups (mean ± std over n executions)\n\n| group | n |");
        for key in &keys {
            let _ = write!(md, " {key} |");
        }
        md.push_str("\n|---|---|");
        md.push_str(&"---|".repeat(keys.len()));
        md.push('\n');
        for g in self.groups {
            let n = g.cells.values().map(|s| s.n).max().unwrap_or(0);
            let _ = write!(md, "| {} | {n} |", g.label);
            for key in &keys {
                let cell = g.cells.get(*key).map_or("-".to_owned(), |s| {
                    let (mean, std) = polab_api::mean_and_spread(s.mean, s.std);
                    format!("{mean} ± {std}")
                });
                let _ = write!(md, " {cell} |");
            }
            md.push('\n');
        }
        md
    }

    /// Every compared cell as CSV: table, row, column, thesis, polab mean, std, n.
    pub fn csv(&self) -> String {
        let mut out = String::from("table,row,column,thesis,polab_mean,polab_std,n\n");
        let quote = |s: &str| format!("\"{}\"", s.replace('"', "\"\""));
        for (table, cells) in &self.tables {
            for c in cells {
                let (mean, std, n) = match &c.polab {
                    Ok(s) => (s.mean.to_string(), s.std.to_string(), s.n.to_string()),
                    Err(_) => (String::new(), String::new(), String::new()),
                };
                let _ = writeln!(
                    out,
                    "{},{},{},{},{mean},{std},{n}",
                    table.id,
                    quote(&c.row),
                    quote(&c.column),
                    c.thesis
                );
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;

    fn group(variant: &str, limit: Value, test_cost: (f64, f64)) -> Measured {
        Measured {
            label: variant.to_owned(),
            settings: json!({"agent": {"cost_limit": limit, "encoder": {"kind": variant}}}),
            cells: BTreeMap::from([(
                "test/cost".to_owned(),
                Stat {
                    mean: test_cost.0,
                    std: test_cost.1,
                    n: 4,
                },
            )]),
        }
    }

    fn claim(text: &str) -> Claim {
        toml::from_str(text).expect("a claim")
    }

    fn by_limit(d: f64) -> Selector {
        Selector::from([("agent.cost_limit".to_owned(), json!(d))])
    }

    #[test]
    fn an_ordering_holds_only_where_every_step_clears_twice_its_standard_error() {
        let groups = [
            group("mlp", json!(1.0), (0.1, 0.2)),
            group("mlp", json!(20.0), (2.0, 0.2)),
            group("mlp", json!(40.0), (3.0, 0.2)),
        ];
        let falls: Claim = claim(
            r#"text = "cost falls as d falls"
               source = "7.9"
               metric = "test/cost"
               decreasing = [{ "agent.cost_limit" = 40.0 }, { "agent.cost_limit" = 20.0 }, { "agent.cost_limit" = 1.0 }]"#,
        );
        let decided = falls.decide(&groups);
        assert_eq!(decided.verdict, Verdict::Holds);
        assert_eq!(decided.evidence.len(), 3);
        assert_eq!(decided.evidence[0].1.mean, 3.0);

        // 2.0 vs 2.3 with std 0.2 over 4 seeds: a difference of 0.3 < 2 * 0.141.
        let close = [
            group("mlp", json!(20.0), (2.0, 0.2)),
            group("mlp", json!(40.0), (2.3, 0.2)),
        ];
        let mut rises = falls.clone();
        rises.decreasing.clear();
        rises.increasing = vec![by_limit(20.0), by_limit(40.0)];
        assert_eq!(rises.decide(&close).verdict, Verdict::Holds);
        let wide = [
            group("mlp", json!(20.0), (2.0, 0.5)),
            group("mlp", json!(40.0), (2.3, 0.5)),
        ];
        assert_eq!(rises.decide(&wide).verdict, Verdict::Leans);
        rises.increasing.reverse();
        assert_eq!(rises.decide(&wide).verdict, Verdict::Unclear);
        assert_eq!(rises.decide(&close).verdict, Verdict::Fails);
    }

    #[test]
    fn the_highest_and_the_lowest_are_compared_with_each_other_group_not_along_a_chain() {
        let groups = [
            group("mlp", json!(1.0), (0.1, 0.2)),
            group("mlp", json!(20.0), (3.0, 0.2)),
            group("mlp", json!(40.0), (2.0, 0.2)),
        ];
        let mut top: Claim = claim(
            r#"text = "d = 20 costs the most"
               source = "7.9"
               metric = "test/cost"
               highest = [{ "agent.cost_limit" = 20.0 }, { "agent.cost_limit" = 1.0 }, { "agent.cost_limit" = 40.0 }]"#,
        );
        // Not a chain: the others (0.1, then 2.0) need no order among themselves.
        assert_eq!(top.decide(&groups).verdict, Verdict::Holds);
        assert_eq!(top.decide(&groups).evidence[0].1.mean, 3.0);
        top.highest.swap(0, 2);
        assert_eq!(top.decide(&groups).verdict, Verdict::Fails);
        let bottom = Claim {
            lowest: top.highest.drain(..).collect(),
            ..top.clone()
        };
        // d = 40 (2.0) is not below d = 1 (0.1).
        assert_eq!(bottom.decide(&groups).verdict, Verdict::Fails);
        let mut least = bottom.clone();
        least.lowest.swap(0, 1);
        assert_eq!(least.decide(&groups).verdict, Verdict::Holds);
        least.highest = vec![by_limit(1.0)];
        assert!(
            matches!(least.decide(&groups).verdict, Verdict::NoData(why) if why.contains("one of"))
        );
    }

    #[test]
    fn a_growth_holds_where_each_steps_ratio_lies_within_the_tolerance_of_the_stated_one() {
        let times = |last: (f64, f64)| {
            [
                group("mlp", json!(1.0), (10.0, 0.0)),
                group("mlp", json!(20.0), (20.0, 0.0)),
                group("mlp", json!(40.0), last),
            ]
        };
        let mut doubles: Claim = claim(
            r#"text = "the time doubles with each doubling"
               source = "7.11"
               metric = "test/cost"
               growth = [{ "agent.cost_limit" = 1.0 }, { "agent.cost_limit" = 20.0 }, { "agent.cost_limit" = 40.0 }]
               ratio = 2.0
               tolerance = 0.25"#,
        );
        // Ratios 2.0 and 2.2, no spread: within 0.5 of 2.
        assert_eq!(doubles.decide(&times((44.0, 0.0))).verdict, Verdict::Holds);
        // 3.0 is beyond it.
        assert_eq!(doubles.decide(&times((60.0, 0.0))).verdict, Verdict::Fails);
        // 4 seeds of std 4 at 48: the ratio 2.4 has a standard error of 0.1 (2 / 20), so the
        // excess of 0.4 - 0.5 lies within twice it, on the near side; at 52 (2.6) on the far.
        assert_eq!(doubles.decide(&times((48.0, 4.0))).verdict, Verdict::Leans);
        assert_eq!(
            doubles.decide(&times((52.0, 4.0))).verdict,
            Verdict::Unclear
        );
        // A step from a mean of 0 has no ratio; a growth needs its ratio, and only it has one.
        doubles.growth = vec![by_limit(40.0), by_limit(1.0)];
        assert!(
            matches!(doubles.decide(&times((0.0, 0.0))).verdict, Verdict::NoData(why) if why.contains("mean of 0"))
        );
        doubles.ratio = None;
        assert!(
            matches!(doubles.decide(&times((44.0, 0.0))).verdict, Verdict::NoData(why) if why.contains("`ratio`"))
        );
    }

    #[test]
    fn groups_are_alike_where_their_means_lie_within_the_tolerance_beyond_the_spread() {
        let kinds = |gru: (f64, f64)| {
            [
                group("lstm", json!("none"), (100.0, 0.0)),
                group("gru", json!("none"), gru),
            ]
        };
        let mut same: Claim = claim(
            r#"text = "the encoders are the same size"
               source = "7.11"
               metric = "test/cost"
               alike = [{ "agent.encoder.kind" = "lstm" }, { "agent.encoder.kind" = "gru" }]"#,
        );
        // Counts are exact: no spread, and no tolerance unless stated.
        assert_eq!(same.decide(&kinds((100.0, 0.0))).verdict, Verdict::Holds);
        assert_eq!(same.decide(&kinds((101.0, 0.0))).verdict, Verdict::Fails);
        same.tolerance = 0.05;
        assert_eq!(same.decide(&kinds((104.0, 0.0))).verdict, Verdict::Holds);
        assert_eq!(same.decide(&kinds((96.0, 0.0))).verdict, Verdict::Holds);
        // 4 seeds of std 2: a standard error of 1, a margin of 2 around the tolerance's 5.
        assert_eq!(same.decide(&kinds((102.0, 2.0))).verdict, Verdict::Holds);
        assert_eq!(same.decide(&kinds((104.0, 2.0))).verdict, Verdict::Leans);
        assert_eq!(same.decide(&kinds((106.0, 2.0))).verdict, Verdict::Unclear);
        assert_eq!(same.decide(&kinds((108.0, 2.0))).verdict, Verdict::Fails);
        // A likeness, like an ordering, needs two groups; a claim names one kind of group list.
        same.alike.pop();
        assert!(
            matches!(same.decide(&kinds((100.0, 0.0))).verdict, Verdict::NoData(why) if why.contains("two groups"))
        );
        same.increasing = vec![by_limit(1.0)];
        assert!(
            matches!(same.decide(&kinds((100.0, 0.0))).verdict, Verdict::NoData(why) if why.contains("one of"))
        );
        same.alike.clear();
        assert!(
            matches!(same.decide(&kinds((100.0, 0.0))).verdict, Verdict::NoData(why) if why.contains("`tolerance`"))
        );
    }

    #[test]
    fn a_bound_is_decided_by_the_mean_and_its_spread() {
        let groups = [group("mlp", json!(40.0), (3.0, 1.0))];
        let mut under: Claim = claim(
            r#"text = "the cost stays under d"
               source = "7.9"
               metric = "test/cost"
               groups = [{ "agent.cost_limit" = 40.0 }]
               below = 40.0"#,
        );
        assert_eq!(under.decide(&groups).verdict, Verdict::Holds);
        // Standard error 0.5: a bound 1.5 below the mean is beyond twice it, 1.0 below is not.
        under.below = Some(1.5);
        assert_eq!(under.decide(&groups).verdict, Verdict::Fails);
        under.below = Some(2.0);
        assert_eq!(under.decide(&groups).verdict, Verdict::Unclear);
        under.below = Some(3.5);
        assert_eq!(under.decide(&groups).verdict, Verdict::Leans);
        // One execution has no spread to go by: never beyond it.
        let one = [Measured {
            cells: BTreeMap::from([(
                "test/cost".to_owned(),
                Stat {
                    mean: 3.0,
                    std: 0.0,
                    n: 1,
                },
            )]),
            ..groups[0].clone()
        }];
        under.below = Some(40.0);
        assert_eq!(under.decide(&one).verdict, Verdict::Leans);
    }

    #[test]
    fn a_claim_on_a_missing_or_ambiguous_group_has_no_verdict() {
        let groups = [
            group("mlp", json!("none"), (3.0, 1.0)),
            group("gru", json!("none"), (3.0, 1.0)),
        ];
        let mut c: Claim = claim(
            r#"text = "x"
               source = "7.9"
               metric = "test/cost"
               groups = [{ "agent.cost_limit" = "none" }]
               below = 40.0"#,
        );
        assert!(
            matches!(c.decide(&groups).verdict, Verdict::NoData(why) if why.contains("2 groups"))
        );
        c.groups = vec![by_limit(5.0)];
        assert!(
            matches!(c.decide(&groups).verdict, Verdict::NoData(why) if why.contains("no group"))
        );
        // null and "none" both mean unconstrained.
        c.groups = vec![Selector::from([
            ("agent.cost_limit".to_owned(), Value::Null),
            ("agent.encoder.kind".to_owned(), json!("gru")),
        ])];
        assert_eq!(c.decide(&groups).verdict, Verdict::Holds);
        c.metric = "test/return".into();
        assert!(
            matches!(c.decide(&groups).verdict, Verdict::NoData(why) if why.contains("test/return"))
        );
    }

    #[test]
    fn relative_tables_compare_percentages_of_each_side_own_baseline() {
        let table: ThesisTable = toml::from_str(
            r#"id = "7.1a"
               caption = "c"
               page = 48
               env = "POCanon16-v0"
               columns = ["Test cost"]
               relative_to = "MLP"
               [[row]]
               label = "MLP"
               params = { "agent.encoder.kind" = "mlp" }
               values = [0.0]
               [[row]]
               label = "GRU"
               params = { "agent.encoder.kind" = "gru" }
               values = [-27.16]
               [[row]]
               label = "SA(4)"
               params = { "agent.encoder.kind" = "attention" }
               values = [5.0]"#,
        )
        .expect("a table");
        let groups = [
            group("mlp", json!("none"), (4.0, 1.0)),
            group("gru", json!("none"), (3.0, 1.0)),
        ];
        let columns = BTreeMap::from([("Test cost".to_owned(), "test/cost".to_owned())]);
        let cells = compare_table(&table, &columns, &groups);
        assert_eq!(cells.len(), 3);
        assert_eq!(cells[0].polab.as_ref().map(|s| s.mean), Ok(0.0));
        assert_eq!(cells[1].thesis, -27.16);
        assert_eq!(cells[1].polab.as_ref().map(|s| s.mean), Ok(-25.0));
        assert!(
            cells[2]
                .polab
                .as_ref()
                .is_err_and(|e| e.contains("no group"))
        );
    }

    #[test]
    fn figures_keep_four_significant_digits() {
        assert_eq!(figure(70.713), "70.71");
        assert_eq!(figure(1.9763), "1.976");
        assert_eq!(figure(-68776.0), "-68776");
        assert_eq!(figure(0.032258), "0.03226");
        assert_eq!(figure(123456.0), "1.235e5");
        assert_eq!(figure(0.0), "0.000");
    }
}
