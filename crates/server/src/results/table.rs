//! Summary tables: per group of executions (seeds collapsed), the final test return and cost,
//! the training return and cost (over all epochs, and after pre-training), R, Z, wall time and
//! the actor's parameter count as mean ± std over the group's executions, optionally relative
//! to a baseline group; as JSON, a booktabs table, or CSV.

use std::collections::BTreeMap;

use polab_api::{Cell, Column, Row, SummaryTable, TableRequest, group_label, metrics};
use serde_json::Value;

use super::latex;
use crate::store::GroupFigures;

/// Figures taken from each execution's last point of the series: the final evaluation's
/// (`final/...`, more episodes, at the end of a run) and the last epoch's.
pub const LAST: [&str; 13] = [
    metrics::TEST_RETURN,
    metrics::TEST_COST,
    metrics::CUMULATIVE_RETURN,
    metrics::CUMULATIVE_COST,
    metrics::WALL_TIME,
    metrics::FINAL_TEST_RETURN,
    metrics::FINAL_TEST_COST,
    metrics::FINAL_TRAIN_RETURN,
    metrics::FINAL_TRAIN_COST,
    metrics::FINAL_CUMULATIVE_RETURN,
    metrics::FINAL_CUMULATIVE_COST,
    metrics::FINAL_WALL_TIME,
    metrics::PARAMETERS_ACTOR,
];
/// Figures averaged over each execution's whole series.
pub const MEAN: [&str; 2] = [metrics::TRAIN_RETURN, metrics::TRAIN_COST];

/// The columns in order: key, heading, and the figures that give it, the first an execution
/// has: a finished run's final evaluation, else (a run cut short or still going) its last
/// epoch.
const COLUMNS: [(&str, &str, &[&str]); 10] = [
    (
        metrics::TEST_RETURN,
        "Test return",
        &[metrics::FINAL_TEST_RETURN, metrics::TEST_RETURN],
    ),
    (
        metrics::TEST_COST,
        "Test cost",
        &[metrics::FINAL_TEST_COST, metrics::TEST_COST],
    ),
    (
        metrics::TRAIN_RETURN,
        "Train return (mean)",
        &[metrics::TRAIN_RETURN],
    ),
    (
        metrics::TRAIN_COST,
        "Train cost (mean)",
        &[metrics::TRAIN_COST],
    ),
    (
        metrics::FINAL_TRAIN_RETURN,
        "Train return (after pre-training)",
        &[metrics::FINAL_TRAIN_RETURN],
    ),
    (
        metrics::FINAL_TRAIN_COST,
        "Train cost (after pre-training)",
        &[metrics::FINAL_TRAIN_COST],
    ),
    (
        metrics::CUMULATIVE_RETURN,
        "R",
        &[metrics::FINAL_CUMULATIVE_RETURN, metrics::CUMULATIVE_RETURN],
    ),
    (
        metrics::CUMULATIVE_COST,
        "Z",
        &[metrics::FINAL_CUMULATIVE_COST, metrics::CUMULATIVE_COST],
    ),
    (
        metrics::WALL_TIME,
        "Wall time (s)",
        &[metrics::FINAL_WALL_TIME, metrics::WALL_TIME],
    ),
    (
        metrics::PARAMETERS_ACTOR,
        "Parameters (actor)",
        &[metrics::PARAMETERS_ACTOR],
    ),
];

/// Whether two setting values are the same (numbers by value: 20 is 20.0).
fn same(a: &Value, b: &Value) -> bool {
    match (a.as_f64(), b.as_f64()) {
        (Some(x), Some(y)) => x == y,
        _ => a == b,
    }
}

fn cell(values: &[f64]) -> Cell {
    let n = values.len();
    if n == 0 {
        return Cell::default();
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let std = if n > 1 {
        (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
    } else {
        0.0
    };
    Cell {
        mean: Some(mean),
        std: Some(std),
        n: n as u64,
        relative: None,
    }
}

/// The table of `groups` (each group's key and its executions' figures, see
/// `Store::summaries`), with figures relative to the group that `request.baseline` names.
pub fn summary_table(
    request: &TableRequest,
    group_by: Vec<String>,
    groups: Vec<GroupFigures>,
) -> Result<SummaryTable, String> {
    let mut rows: Vec<Row> = groups
        .into_iter()
        .map(|GroupFigures { key, runs }| Row {
            cells: COLUMNS
                .iter()
                .map(|(_, _, figures)| {
                    let first =
                        |r: &BTreeMap<String, f64>| figures.iter().find_map(|f| r.get(*f).copied());
                    cell(&runs.iter().filter_map(first).collect::<Vec<_>>())
                })
                .collect(),
            executions: runs.len() as u64,
            baseline: false,
            key,
        })
        .collect();
    if !request.baseline.is_empty() {
        if let Some((path, _)) = request.baseline.iter().find(|(p, _)| !group_by.contains(p)) {
            return Err(format!(
                "the baseline names `{path}`, which the rows are not grouped by ({})",
                group_by.join(", ")
            ));
        }
        let matches = |row: &Row| {
            request
                .baseline
                .iter()
                .all(|(path, value)| row.key.get(path).is_some_and(|v| same(v, value)))
        };
        let base = rows.iter().position(matches).ok_or_else(|| {
            let wanted: Vec<String> = request
                .baseline
                .iter()
                .map(|(p, v)| format!("{p}={v}"))
                .collect();
            format!("no group has {}", wanted.join(", "))
        })?;
        let base_means: Vec<Option<f64>> = rows[base].cells.iter().map(|c| c.mean).collect();
        rows[base].baseline = true;
        for row in &mut rows {
            for (cell, base) in row.cells.iter_mut().zip(&base_means) {
                cell.relative = match (cell.mean, base) {
                    (Some(m), Some(b)) if *b != 0.0 => Some(100.0 * (m - b) / b.abs()),
                    _ => None,
                };
            }
        }
    }
    Ok(SummaryTable {
        group_by,
        columns: COLUMNS
            .iter()
            .map(|(key, label, _)| Column {
                key: (*key).to_owned(),
                label: (*label).to_owned(),
            })
            .collect(),
        rows,
    })
}

/// The table as a standalone booktabs table.
pub fn tex(table: &SummaryTable) -> String {
    let mut body = format!(
        "\\begin{{tabular}}{{l{}}}\n\\toprule\n",
        "r".repeat(table.columns.len())
    );
    let heading: Vec<String> = std::iter::once("Group".to_owned())
        .chain(table.columns.iter().map(|c| latex::escape(&c.label)))
        .collect();
    body.push_str(&format!("{} \\\\\n\\midrule\n", heading.join(" & ")));
    for row in &table.rows {
        let mut cells = vec![latex::escape(&group_label(&row.key))];
        for c in &row.cells {
            cells.push(match (c.mean, c.std) {
                (Some(m), Some(s)) => {
                    let relative = c
                        .relative
                        .filter(|_| !row.baseline)
                        .map_or(String::new(), |r| format!(" ({r:+.1}\\%)"));
                    let (m, s) = polab_api::mean_and_spread(m, s);
                    format!("${m} \\pm {s}${relative}")
                }
                _ => "--".to_owned(),
            });
        }
        body.push_str(&format!("{} \\\\\n", cells.join(" & ")));
    }
    body.push_str("\\bottomrule\n\\end{tabular}\n");
    latex::standalone(&["booktabs"], "", &body)
}

/// The table as CSV: per group and column the mean, std, count and relative figure.
pub fn csv(table: &SummaryTable) -> Result<String, String> {
    let fail = |e: csv::Error| format!("writing CSV: {e}");
    let mut out = csv::Writer::from_writer(Vec::new());
    let mut header = vec![
        "group".to_owned(),
        "executions".to_owned(),
        "baseline".to_owned(),
    ];
    for c in &table.columns {
        for part in ["mean", "std", "n", "relative_%"] {
            header.push(format!("{} {part}", c.key));
        }
    }
    out.write_record(&header).map_err(fail)?;
    let opt = |v: Option<f64>| v.map_or(String::new(), latex::number);
    for row in &table.rows {
        let mut record = vec![
            group_label(&row.key),
            row.executions.to_string(),
            row.baseline.to_string(),
        ];
        for c in &row.cells {
            record.extend([opt(c.mean), opt(c.std), c.n.to_string(), opt(c.relative)]);
        }
        out.write_record(&record).map_err(fail)?;
    }
    let bytes = out.into_inner().map_err(|e| format!("writing CSV: {e}"))?;
    String::from_utf8(bytes).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn runs(figures: &[&[(&str, f64)]]) -> Vec<BTreeMap<String, f64>> {
        figures
            .iter()
            .map(|r| r.iter().map(|(k, v)| ((*k).to_owned(), *v)).collect())
            .collect()
    }

    fn group(key: Value, figures: &[&[(&str, f64)]]) -> GroupFigures {
        GroupFigures {
            key: key.as_object().cloned().unwrap_or_default(),
            runs: runs(figures),
        }
    }

    fn groups() -> Vec<GroupFigures> {
        vec![
            group(
                json!({"agent.encoder.kind": "gru"}),
                &[
                    &[("test/return", 150.0), ("test/cost", 1.0)],
                    &[("test/return", 250.0)],
                ],
            ),
            group(
                json!({"agent.encoder.kind": "mlp"}),
                &[
                    &[("test/return", 100.0), ("test/cost", 4.0)],
                    &[("test/return", 100.0), ("test/cost", 0.0)],
                ],
            ),
        ]
    }

    #[test]
    fn cells_are_mean_and_sample_std_over_the_executions_that_have_them() {
        let table = summary_table(
            &TableRequest::default(),
            vec!["agent.encoder.kind".into()],
            groups(),
        )
        .expect("a table");
        let gru = &table.rows[0];
        assert_eq!(
            (gru.executions, gru.cells[0].mean, gru.cells[0].n),
            (2, Some(200.0), 2)
        );
        assert!((gru.cells[0].std.expect("a std") - 5000f64.sqrt()).abs() < 1e-9);
        assert_eq!(
            (gru.cells[1].mean, gru.cells[1].std, gru.cells[1].n),
            (Some(1.0), Some(0.0), 1)
        );
        assert_eq!(gru.cells[2], Cell::default(), "no training figures");
        assert!(
            table
                .rows
                .iter()
                .all(|r| !r.baseline && r.cells.iter().all(|c| c.relative.is_none()))
        );
    }

    #[test]
    fn a_finished_runs_final_evaluation_is_its_test_figure() {
        let groups = vec![group(
            json!({}),
            &[
                &[
                    ("test/return", 10.0),
                    ("final/test/return", 12.0),
                    ("wall_time", 5.0),
                    ("final/wall_time", 6.0),
                ],
                &[("test/return", 20.0), ("wall_time", 7.0)],
            ],
        )];
        let table = summary_table(&TableRequest::default(), vec![], groups).expect("a table");
        let cell = |key: &str| {
            let k = table.columns.iter().position(|c| c.key == key);
            table.rows[0].cells[k.expect("a column")].clone()
        };
        assert_eq!(
            cell(metrics::TEST_RETURN).mean,
            Some(16.0),
            "12 (final) and 20 (last epoch)"
        );
        assert_eq!(cell(metrics::WALL_TIME).mean, Some(6.5));
    }

    #[test]
    fn figures_relative_to_the_baseline_are_percent_of_its_magnitude() {
        let request = TableRequest {
            group_by: None,
            baseline: vec![("agent.encoder.kind".into(), json!("mlp"))],
        };
        let table =
            summary_table(&request, vec!["agent.encoder.kind".into()], groups()).expect("a table");
        let (gru, mlp) = (&table.rows[0], &table.rows[1]);
        assert!(mlp.baseline && !gru.baseline);
        assert_eq!(gru.cells[0].relative, Some(100.0), "200 vs 100: +100%");
        assert_eq!(gru.cells[1].relative, Some(-50.0), "1 vs 2: -50%");
        assert_eq!(mlp.cells[0].relative, Some(0.0));
        assert_eq!(gru.cells[2].relative, None);
        let negative = vec![
            group(json!({"d": 1}), &[&[("test/return", -50.0)]]),
            group(json!({"d": 2.0}), &[&[("test/return", -100.0)]]),
        ];
        let request = TableRequest {
            group_by: None,
            baseline: vec![("d".into(), json!(2))],
        };
        let table = summary_table(&request, vec!["d".into()], negative).expect("2 matches 2.0");
        assert_eq!(
            table.rows[0].cells[0].relative,
            Some(50.0),
            "-50 is 50% better than -100"
        );

        let unknown = TableRequest {
            group_by: None,
            baseline: vec![("agent.encoder.kind".into(), json!("lstm"))],
        };
        let err = summary_table(&unknown, vec!["agent.encoder.kind".into()], groups())
            .expect_err("refused");
        assert!(err.contains("no group has"), "{err}");
        let ungrouped = TableRequest {
            group_by: None,
            baseline: vec![("seed".into(), json!(1))],
        };
        assert!(summary_table(&ungrouped, vec!["agent.encoder.kind".into()], groups()).is_err());
    }

    #[test]
    fn latex_and_csv_tables_escape_labels_and_show_relative_figures() {
        let request = TableRequest {
            group_by: None,
            baseline: vec![("a_b".into(), json!("x%"))],
        };
        let groups = vec![
            group(json!({"a_b": "x%"}), &[&[("test/return", 10.0)]]),
            group(json!({"a_b": "y&z"}), &[&[("test/return", 15.0)]]),
        ];
        let table = summary_table(&request, vec!["a_b".into()], groups).expect("a table");
        let tex = tex(&table);
        assert!(tex.contains("\\usepackage{booktabs}") && tex.contains("\\toprule"));
        assert!(tex.contains("a\\_b=x\\% & $10.00 \\pm 0.00$ & --"), "{tex}");
        assert!(
            tex.contains("a\\_b=y\\&z & $15.00 \\pm 0.00$ (+50.0\\%)"),
            "{tex}"
        );
        let csv = csv(&table).expect("writes");
        let lines: Vec<&str> = csv.lines().collect();
        assert!(lines[0].starts_with("group,executions,baseline,test/return mean,test/return std"));
        assert!(
            lines[2].starts_with("a_b=y&z,1,false,15,0,1,50,"),
            "{}",
            lines[2]
        );
    }
}
