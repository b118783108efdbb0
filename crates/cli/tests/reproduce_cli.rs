//! `polab reproduce`: every entry of `experiments/thesis/` at the smoke budget through an
//! embedded server and its workers, the experiment reused on a second run, and bad input.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const POLAB: &str = env!("CARGO_BIN_EXE_polab");

fn thesis_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../experiments/thesis")
}

fn reproduce(dir: &Path, args: &[&str]) -> Output {
    let database = format!("sqlite://{}", dir.join("polab.sqlite").display());
    Command::new(POLAB)
        .arg("reproduce")
        .args(args)
        .args([
            "--budget",
            "smoke",
            "--workers",
            "2",
            "--database-url",
            &database,
        ])
        .arg("--out")
        .arg(dir.join("out"))
        .arg("--from")
        .arg(thesis_dir())
        .env("RUST_LOG", "warn")
        .output()
        .expect("polab runs")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

fn entries() -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(thesis_dir())
        .expect("the entries")
        .filter_map(|e| e.ok()?.path().file_stem()?.to_str().map(str::to_owned))
        .filter(|n| n != "numbers")
        .collect();
    names.sort();
    names
}

#[test]
fn every_entry_runs_at_the_smoke_budget_and_writes_its_table_charts_and_comparison() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let run = reproduce(dir.path(), &["all"]);
    let (stdout, stderr) = (text(&run.stdout), text(&run.stderr));
    assert!(run.status.success(), "{stdout}\n{stderr}");
    for name in entries() {
        let out = dir.path().join("out").join(&name);
        for file in ["comparison.md", "comparison.csv", "table.tex", "table.csv"] {
            assert!(out.join(file).is_file(), "{name}: {file} is missing");
        }
        let comparison = std::fs::read_to_string(out.join("comparison.md")).expect("readable");
        assert!(
            comparison.contains("budget `smoke`"),
            "{name}: {comparison}"
        );
        assert!(
            comparison.contains(", 0 failed"),
            "{name}: no job fails: {comparison}"
        );
        assert!(
            !comparison.contains("no group has"),
            "{name}: every thesis row and claim finds its group: {comparison}"
        );
        let entry =
            std::fs::read_to_string(thesis_dir().join(format!("{name}.toml"))).expect("the entry");
        if entry.contains("[[chart]]") {
            let svgs = std::fs::read_dir(&out)
                .expect("the outputs")
                .filter(|e| {
                    e.as_ref()
                        .is_ok_and(|e| e.path().extension().is_some_and(|x| x == "svg"))
                })
                .count();
            assert!(svgs > 0, "{name}: its charts are drawn");
        }
    }

    // The store holds every entry's experiment now: a second run reuses it, `--fresh` does not.
    let again = reproduce(dir.path(), &["table-7.3"]);
    let stdout = text(&again.stdout);
    assert!(again.status.success(), "{stdout}{}", text(&again.stderr));
    assert!(stdout.contains("table-7.3: reusing experiment"), "{stdout}");
    let fresh = reproduce(dir.path(), &["table-7.3", "--fresh"]);
    let stdout = text(&fresh.stdout);
    assert!(fresh.status.success(), "{stdout}{}", text(&fresh.stderr));
    assert!(
        !stdout.contains("reusing") && stdout.contains("4 jobs"),
        "{stdout}"
    );
}

#[test]
fn an_unknown_entry_or_budget_is_an_error_naming_the_choices() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let unknown = reproduce(dir.path(), &["table-9.9"]);
    let stderr = text(&unknown.stderr);
    assert_eq!(unknown.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("table-9.9") && stderr.contains("table-7.3"),
        "{stderr}"
    );

    let budget = Command::new(POLAB)
        .args(["reproduce", "table-7.3", "--budget", "huge"])
        .output()
        .expect("polab runs");
    let stderr = text(&budget.stderr);
    assert_eq!(budget.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("laptop") && stderr.contains("smoke"),
        "{stderr}"
    );

    let listed = Command::new(POLAB)
        .args(["reproduce", "list", "--from"])
        .arg(thesis_dir())
        .output()
        .expect("polab runs");
    let stdout = text(&listed.stdout);
    assert!(listed.status.success(), "{}", text(&listed.stderr));
    for name in entries() {
        assert!(stdout.contains(&name), "{name} is listed: {stdout}");
    }
    // The columns line up under the header whatever the names' lengths: every row's thesis
    // jobs/steps ends where its heading does.
    let mut lines = stdout.lines();
    let header = lines.next().expect("a header");
    let end = header.find("thesis jobs/steps").expect("the heading") + "thesis jobs/steps".len();
    for row in lines {
        let (cell, rest) = row.split_at(end);
        assert!(
            cell.ends_with(|c: char| c.is_ascii_digit()) && rest.starts_with(' '),
            "aligned with the header:\n{header}\n{row}"
        );
    }
}

/// `--estimate` times the entry's cells and prints its worker-hours and its hours on
/// `--workers`, and submits nothing: no store is made. It is not for a server.
#[test]
fn an_estimate_times_the_cells_and_submits_nothing() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let run = reproduce(dir.path(), &["figure-7.2", "--estimate"]);
    let (stdout, stderr) = (text(&run.stdout), text(&run.stderr));
    assert!(run.status.success(), "{stderr}");
    let row = stdout
        .lines()
        .find(|l| l.starts_with("figure-7.2 "))
        .unwrap_or_else(|| panic!("a row for the entry: {stdout}"));
    let fields: Vec<&str> = row.split_whitespace().collect();
    // Jobs, steps and cells at the smoke budget: three variants of one seed, 64 steps each.
    assert_eq!(fields[1..4], ["3", "192", "3"], "{row}");
    let hours: f64 = fields[4].parse().expect("worker-hours");
    assert!(hours.is_finite() && hours >= 0.0, "{row}");
    assert!(stdout.contains("hours on 2"), "{stdout}");
    let wall: f64 = fields[5].parse().expect("hours on the workers");
    assert!(wall <= hours, "{row}");
    assert_eq!(stderr.matches("training and").count(), 3, "{stderr}");
    assert!(!dir.path().join("polab.sqlite").exists());

    let server = reproduce(
        dir.path(),
        &["figure-7.2", "--estimate", "--server", "http://127.0.0.1:9"],
    );
    assert_eq!(server.status.code(), Some(2), "{}", text(&server.stderr));
}

/// SIGTERM mid-run: the local workers checkpoint and hand their jobs back through the embedded
/// server, which stays up until they have (it used to stop at once, and their uploads and
/// releases found no one to take them), and the process exits cleanly.
#[test]
fn sigterm_hands_the_jobs_back_before_the_embedded_server_stops() {
    use std::io::{BufRead, BufReader};
    use std::process::Stdio;

    let dir = tempfile::tempdir().expect("a temporary directory");
    let database = format!("sqlite://{}", dir.path().join("polab.sqlite").display());
    let mut child = Command::new(POLAB)
        .args([
            "reproduce",
            "figure-7.2",
            "--budget",
            "laptop",
            "--workers",
            "2",
        ])
        .args(["--database-url", &database])
        .arg("--out")
        .arg(dir.path().join("out"))
        .arg("--from")
        .arg(thesis_dir())
        .env("RUST_LOG", "info")
        .env("POLAB_THREADS", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("polab starts");
    let mut lines = BufReader::new(child.stderr.take().expect("stderr")).lines();
    let mut log = Vec::new();
    while log
        .iter()
        .filter(|l: &&String| l.contains("claimed"))
        .count()
        < 2
    {
        log.push(
            lines
                .next()
                .expect("both workers claim a job")
                .expect("a line"),
        );
    }
    // Into their jobs' training, past their first steps.
    std::thread::sleep(std::time::Duration::from_secs(2));
    let pid = child.id().to_string();
    let sent = Command::new("kill").args(["-TERM", &pid]).status();
    assert!(sent.expect("kill runs").success());
    log.extend(lines.map_while(Result::ok));
    let status = child.wait().expect("polab exits");
    let log = log.join("\n");
    assert!(status.success(), "{log}");
    assert_eq!(log.matches("Released").count(), 2, "{log}");
    assert!(
        !log.contains("unreachable") && !log.contains("upload failed"),
        "{log}"
    );
}
