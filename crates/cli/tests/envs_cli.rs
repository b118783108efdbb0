//! The `polab envs` commands, run as a user runs them.

use std::process::{Command, Output};

fn polab(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_polab"))
        .args(args)
        .output()
        .expect("polab runs")
}

fn stdout(output: &Output) -> String {
    String::from_utf8_lossy(&output.stdout).into_owned()
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

#[test]
fn list_shows_ids_with_their_sizes_and_sequence_length() {
    let out = polab(&["envs", "list"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let line = stdout(&out)
        .lines()
        .find(|l| l.starts_with("POPendulum-v0 "))
        .expect("POPendulum-v0 listed")
        .to_owned();
    let fields: Vec<&str> = line.split_whitespace().collect();
    assert_eq!(fields, ["POPendulum-v0", "pendulum", "3", "1", "4", "200"]);
}

#[test]
fn output_into_a_closed_pipe_ends_quietly_with_success() {
    // `polab envs list | head -0`: the reader is gone before polab's first line.
    let (reader, writer) = std::io::pipe().expect("a pipe");
    drop(reader);
    let out = Command::new(env!("CARGO_BIN_EXE_polab"))
        .args(["envs", "list"])
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .expect("polab runs");
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(!stderr(&out).contains("panicked"), "{}", stderr(&out));
}

#[test]
fn rollout_prints_the_mean_and_spread_of_return_cost_and_length() {
    let out = polab(&[
        "envs",
        "rollout",
        "Pendulum-v1",
        "--policy",
        "random",
        "--episodes",
        "5",
        "--seed",
        "3",
        "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_str(&stdout(&out)).expect("json");
    assert_eq!(v["episodes"], 5);
    assert_eq!(v["length"]["mean"], 200.0);
    let ret = &v["return"];
    let (mean, min, max) = (
        ret["mean"].as_f64(),
        ret["min"].as_f64(),
        ret["max"].as_f64(),
    );
    let (mean, min, max) = (mean.expect("mean"), min.expect("min"), max.expect("max"));
    assert!(min <= mean && mean <= max && max < 0.0, "{ret}");
    assert!(ret["std"].as_f64().expect("std") > 0.0);
}

#[test]
fn rollout_is_reproducible_for_a_seed() {
    let args = [
        "envs",
        "rollout",
        "POPendulum-v0",
        "--policy",
        "random",
        "--episodes",
        "3",
        "--seed",
        "9",
        "--json",
    ];
    assert_eq!(stdout(&polab(&args)), stdout(&polab(&args)));
}

#[test]
fn an_unknown_id_is_a_clear_error_with_a_suggestion() {
    let out = polab(&["envs", "rollout", "POPendulum-v1"]);
    assert_eq!(out.status.code(), Some(1));
    let err = stderr(&out);
    assert!(
        err.contains("unknown environment id `POPendulum-v1`"),
        "{err}"
    );
    assert!(err.contains("POPendulum-v0"), "{err}");
}

#[test]
fn an_unknown_or_ill_typed_parameter_is_a_clear_error() {
    let out = polab(&["envs", "rollout", "Pendulum-v1", "--param", "gravty=9.8"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        stderr(&out).contains("unknown field `gravty`"),
        "{}",
        stderr(&out)
    );
    let out = polab(&["envs", "rollout", "Pendulum-v1", "--param", "gravity=-1"]);
    assert!(
        stderr(&out).contains("gravity must be a positive number"),
        "{}",
        stderr(&out)
    );
    let out = polab(&[
        "envs",
        "rollout",
        "Pendulum-v1",
        "--param",
        "seq_length=\"long\"",
    ]);
    assert!(stderr(&out).contains("seq_length"), "{}", stderr(&out));
}

#[test]
fn a_parameter_override_changes_the_dynamics() {
    let run = |extra: &[&str]| {
        let mut args = vec![
            "envs",
            "rollout",
            "Pendulum-v1",
            "--episodes",
            "2",
            "--json",
        ];
        args.extend_from_slice(extra);
        let out = polab(&args);
        assert!(out.status.success(), "{}", stderr(&out));
        serde_json::from_str::<serde_json::Value>(&stdout(&out)).expect("json")
    };
    let short = run(&["--param", "max_episode_steps=50"]);
    assert_eq!(short["length"]["mean"], 50.0);
    assert_ne!(run(&["--param", "gravity=4"])["return"], run(&[])["return"]);
}

#[test]
fn render_writes_one_svg_per_frame() {
    let dir = std::env::temp_dir().join(format!("polab-render-{}", std::process::id()));
    let out = polab(&[
        "envs",
        "render",
        "POPendulum-v0",
        "--steps",
        "7",
        "-o",
        dir.to_str().expect("utf-8 path"),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let mut frames: Vec<_> = std::fs::read_dir(&dir)
        .expect("dir")
        .map(|e| e.expect("entry").file_name())
        .collect();
    frames.sort();
    assert_eq!(frames.len(), 8);
    assert_eq!(frames[0], "frame-0000.svg");
    let svg = std::fs::read_to_string(dir.join("frame-0007.svg")).expect("frame");
    assert!(svg.starts_with("<svg") && svg.contains("th = "), "{svg}");
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

#[test]
fn bench_reports_steps_per_second_for_each_id() {
    let out = polab(&[
        "envs",
        "bench",
        "Pendulum-v1",
        "POPendulum-v0",
        "--seconds",
        "0.05",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    for id in ["Pendulum-v1", "POPendulum-v0"] {
        let line = text
            .lines()
            .find(|l| l.starts_with(id))
            .expect("a line per id");
        let rate: f64 = line
            .split_whitespace()
            .nth(1)
            .expect("rate")
            .parse()
            .expect("number");
        assert!(rate > 0.0, "{line}");
    }
}
