//! `polab train`, run as a user runs it: files written, resume, and clear errors.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn polab(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_polab"))
        .args(args)
        .output()
        .expect("polab runs")
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("polab-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// `text` as the file `name` in `dir`, made if need be.
fn config_file(dir: &Path, name: &str, text: &str) -> PathBuf {
    std::fs::create_dir_all(dir).expect("dir");
    let path = dir.join(name);
    std::fs::write(&path, text).expect("config");
    path
}

fn write_config(dir: &Path, steps: u64) -> PathBuf {
    let text = format!(
        "env = \"POPendulum-v0\"\nsteps = {steps}\nepoch_length = 60\npretrain_steps = 30\neval_episodes = 1\n\
         final_eval_episodes = 2\n[env_params]\nmax_episode_steps = 20\n[agent]\nbatch_size = 8\n\
         [agent.encoder]\nkind = \"gru\"\nhidden = 8\nlayers = 1\n"
    );
    config_file(dir, "tiny.toml", &text)
}

fn epoch_rows(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("epochs.csv")).expect("epochs.csv");
    text.lines().map(str::to_owned).collect()
}

#[test]
fn train_writes_metrics_and_a_checkpoint_and_resume_continues_the_files() {
    let dir = scratch("train");
    let config = write_config(&dir, 120);
    let out = dir.join("run");
    let run = polab(&[
        "train",
        "--config",
        config.to_str().expect("utf-8"),
        "--seed",
        "3",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert!(run.status.success(), "{}", stderr(&run));
    let err = stderr(&run);
    assert!(
        err.contains("parameters: actor"),
        "parameter counts are printed: {err}"
    );
    assert!(err.contains("final test return"), "{err}");
    let rows = epoch_rows(&out);
    assert_eq!(rows.len(), 3, "a header and two epochs: {rows:?}");
    assert!(rows[0].starts_with("epoch,step,updates"));
    assert!(out.join("checkpoint").join("actor.bpk").exists());
    let events = std::fs::read_to_string(out.join("events.jsonl")).expect("events");
    assert!(
        events
            .lines()
            .all(|l| serde_json::from_str::<serde_json::Value>(l).is_ok())
    );
    assert!(events.contains("\"event\":\"finished\""));

    // A second run into the same directory is refused rather than mixed with the first.
    let again = polab(&[
        "train",
        "--config",
        config.to_str().expect("utf-8"),
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert_eq!(again.status.code(), Some(1));
    assert!(stderr(&again).contains("--resume"), "{}", stderr(&again));

    // Resuming a finished run only re-evaluates; the metric files are appended to, not replaced.
    let resumed = polab(&["train", "--resume", out.to_str().expect("utf-8")]);
    assert!(resumed.status.success(), "{}", stderr(&resumed));
    assert_eq!(epoch_rows(&out).len(), 3);
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

/// The rows of `epochs.csv` without the columns that measure time, then `episodes.csv`.
fn timeless_rows(dir: &Path) -> Vec<String> {
    let epochs = epoch_rows(dir);
    let header: Vec<&str> = epochs[0].split(',').collect();
    let timed = ["wall_time", "steps_per_second"].map(|c| header.iter().position(|h| *h == c));
    assert!(timed.iter().all(Option::is_some), "{header:?}");
    let mut rows: Vec<String> = epochs
        .iter()
        .map(|row| {
            let values = row.split(',').enumerate();
            let timeless = values.filter(|(i, _)| !timed.contains(&Some(*i)));
            timeless.map(|(_, v)| v).collect::<Vec<_>>().join(",")
        })
        .collect();
    let episodes = std::fs::read_to_string(dir.join("episodes.csv")).expect("episodes.csv");
    rows.extend(episodes.lines().map(str::to_owned));
    rows
}

#[test]
fn a_run_on_one_thread_equals_the_run_on_several() {
    // Constrained attention: the update's four tasks (targets, critics, cost critics, actor)
    // run on threads of their own, or in turn on one. The constrained MLP: on two threads both
    // critics' losses run in turn beside the actor's, on three each on its own.
    let dir = scratch("threads");
    let run = |encoder: &str, threads: &str| {
        let text = format!(
            "env = \"POPendulumCost-v0\"\nsteps = 120\nepoch_length = 60\npretrain_steps = 30\n\
             eval_episodes = 1\nfinal_eval_episodes = 1\n[env_params]\nmax_episode_steps = 20\n\
             [agent]\nbatch_size = 8\ncost_limit = 1.0\n[agent.encoder]\nkind = \"{encoder}\"\n\
             hidden = 8\nlayers = 1\nheads = 2\n"
        );
        let config = config_file(&dir, &format!("{encoder}.toml"), &text);
        let out = dir.join(format!("{encoder}-threads-{threads}"));
        let run = Command::new(env!("CARGO_BIN_EXE_polab"))
            .args(["train", "--seed", "5", "--config"])
            .arg(&config)
            .arg("--out")
            .arg(&out)
            .env("POLAB_THREADS", threads)
            .output()
            .expect("polab runs");
        assert!(run.status.success(), "{}", stderr(&run));
        timeless_rows(&out)
    };
    for (encoder, threads) in [
        ("attention", ["1", "3"].as_slice()),
        ("mlp", &["1", "2", "3"]),
    ] {
        let alone = run(encoder, "1");
        assert!(alone.len() > 5, "{encoder}: epochs and episodes: {alone:?}");
        for threads in &threads[1..] {
            assert_eq!(
                run(encoder, threads),
                alone,
                "{encoder} on {threads} threads"
            );
        }
    }
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

/// The steps of the `event` events in a run's `events.jsonl`, in order.
fn event_steps(dir: &Path, event: &str) -> Vec<u64> {
    let text = std::fs::read_to_string(dir.join("events.jsonl")).unwrap_or_default();
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|e| e["event"] == event)
        .filter_map(|e| e["step"].as_u64())
        .collect()
}

/// `polab train ARGS`, left to run until `episodes.csv` in `out` has `rows` rows, then sent
/// SIGTERM; its output once it has exited.
fn terminated_after(args: &[&std::ffi::OsStr], out: &Path, rows: usize) -> Output {
    signalled_after(args, out, rows, &["TERM"])
}

/// `polab train --config` with the config `text`, into `dir/run`, sent `signals` as
/// [`signalled_after`] sends them; its output, and the run's directory.
fn trained_until_signalled(
    dir: &Path,
    text: &str,
    rows: usize,
    signals: &[&str],
) -> (Output, PathBuf) {
    let config = config_file(dir, "run.toml", text);
    let out = dir.join("run");
    let args = [
        "train".as_ref(),
        "--config".as_ref(),
        config.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ];
    (signalled_after(&args, &out, rows, signals), out)
}

/// As [`terminated_after`], with the `signals` (`kill`'s names) a second apart.
fn signalled_after(args: &[&std::ffi::OsStr], out: &Path, rows: usize, signals: &[&str]) -> Output {
    let child = Command::new(env!("CARGO_BIN_EXE_polab"))
        .args(args)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("polab runs");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    while episodes_in(out) < rows {
        assert!(
            std::time::Instant::now() < deadline,
            "{rows} episodes in 2 min"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let pid = child.id().to_string();
    for (i, signal) in signals.iter().enumerate() {
        if i > 0 {
            std::thread::sleep(std::time::Duration::from_secs(1));
        }
        let sent = Command::new("kill")
            .args([&format!("-{signal}"), &pid])
            .status();
        assert!(sent.expect("kill runs").success(), "SIG{signal} to {pid}");
    }
    child.wait_with_output().expect("polab exits")
}

#[test]
fn sigterm_checkpoints_the_run_where_it_stands_and_resume_goes_on_from_there() {
    // One epoch longer than the test waits: without the signal's checkpoint there is none.
    let dir = scratch("sigterm");
    let text = "env = \"POPendulum-v0\"\nsteps = 1000000\nepoch_length = 1000000\n\
                pretrain_steps = 30\n[env_params]\nmax_episode_steps = 20\n[agent]\n\
                batch_size = 8\n[agent.encoder]\nkind = \"mlp\"\nhidden = 8\nlayers = 1\n";
    let (first, out) = trained_until_signalled(&dir, text, 4, &["TERM"]);
    let err = stderr(&first);
    assert_eq!(first.status.code(), Some(1), "{err}");
    assert!(
        err.contains("stopped by a signal at step") && err.contains("--resume"),
        "{err}"
    );
    let stopped = event_steps(&out, "checkpoint");
    assert_eq!(stopped.len(), 1, "one checkpoint, the signal's");
    assert!(stopped[0] >= 60, "three episodes of 20 steps: {stopped:?}");
    assert!(err.contains(&format!("at step {}", stopped[0])), "{err}");
    assert!(out.join("checkpoint").join("actor.bpk").exists());

    // Resumed, it starts where the signal stopped it, and stops again further on.
    let second = terminated_after(
        &["train".as_ref(), "--resume".as_ref(), out.as_os_str()],
        &out,
        episodes_in(&out) + 3,
    );
    assert_eq!(second.status.code(), Some(1), "{}", stderr(&second));
    assert_eq!(event_steps(&out, "started"), [0, stopped[0]]);
    let checkpoints = event_steps(&out, "checkpoint");
    assert!(
        checkpoints.len() == 2 && checkpoints[1] > checkpoints[0],
        "{checkpoints:?}"
    );
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

/// A run of one epoch, two training episodes, with `eval` test episodes after it and `final_eval`
/// at the end; its networks wide enough that a thousand episodes take about a second.
fn one_epoch(eval: u32, final_eval: u32) -> String {
    format!(
        "env = \"POPendulum-v0\"\nsteps = 40\nepoch_length = 40\npretrain_steps = 30\n\
         eval_episodes = {eval}\nfinal_eval_episodes = {final_eval}\n[env_params]\n\
         max_episode_steps = 20\n[agent]\nbatch_size = 8\n[agent.encoder]\n\
         kind = \"mlp\"\nhidden = 256\nlayers = 3\n"
    )
}

#[test]
fn a_second_ctrl_c_ends_the_run_at_once() {
    // The epoch's evaluation takes a minute; the first signal waits for it, a second Ctrl-C
    // does not.
    let dir = scratch("twice");
    // The header, two training episodes and five of the epoch's test episodes.
    // Two SIGTERMs first, as a process manager may send: the second is let pass.
    let signals = ["TERM", "TERM", "INT"];
    let (run, out) = trained_until_signalled(&dir, &one_epoch(50_000, 1), 8, &signals);
    let err = stderr(&run);
    assert_eq!(run.status.code(), Some(130), "128 + SIGINT: {err}");
    assert!(err.contains("a second Ctrl-C ends it at once"), "{err}");
    assert!(
        event_steps(&out, "checkpoint").is_empty(),
        "ended before it"
    );
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

#[test]
fn a_signal_ends_the_final_evaluation_and_resume_evaluates_again_logging_each_episode_once() {
    let dir = scratch("final");
    // The header, two training episodes, the epoch's test episode and five of the final ones.
    let (stopped, out) = trained_until_signalled(&dir, &one_epoch(1, 5000), 9, &["TERM"]);
    let err = stderr(&stopped);
    assert_eq!(stopped.status.code(), Some(1), "{err}");
    assert!(err.contains("stopped by a signal at step 40"), "{err}");
    assert!(
        episodes_in(&out) < 1 + 2 + 1 + 5000,
        "the evaluation was cut short"
    );
    assert_eq!(
        event_steps(&out, "checkpoint"),
        [40],
        "the last step's, once"
    );

    let resumed = polab(&["train", "--resume", out.to_str().expect("utf-8")]);
    assert!(resumed.status.success(), "{}", stderr(&resumed));
    assert_eq!(episodes_in(&out), 1 + 2 + 1 + 5000, "each episode once");
    assert_eq!(event_steps(&out, "finished"), [40]);
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

/// The rows of `episodes.csv` in `dir`, its header among them.
fn episodes_in(dir: &Path) -> usize {
    let text = std::fs::read_to_string(dir.join("episodes.csv")).unwrap_or_default();
    text.lines().count()
}

#[test]
fn bad_settings_are_clear_errors() {
    let dir = scratch("bad");
    let typo = config_file(&dir, "typo.toml", "env = \"POPendulum-v0\"\nstepz = 10\n");
    let out = polab(&[
        "train",
        "--config",
        typo.to_str().expect("utf-8"),
        "--out",
        dir.join("r").to_str().expect("utf-8"),
    ]);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        stderr(&out).contains("unknown field `stepz`"),
        "{}",
        stderr(&out)
    );

    let out = polab(&[
        "train",
        "--env",
        "POPendulum-v0",
        "--cost-limit",
        "-3",
        "--out",
        dir.join("r").to_str().expect("utf-8"),
    ]);
    assert!(stderr(&out).contains("cost_limit"), "{}", stderr(&out));
    let out = polab(&["train", "--encoder", "transformer"]);
    assert_eq!(out.status.code(), Some(2));
    let out = polab(&[
        "train",
        "--resume",
        dir.join("nothing-here").to_str().expect("utf-8"),
    ]);
    assert_eq!(out.status.code(), Some(1));
    assert!(stderr(&out).contains("resuming"), "{}", stderr(&out));
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

#[test]
fn print_config_shows_every_setting_with_the_overrides_applied() {
    let out = polab(&[
        "train",
        "--env",
        "POCanon16-v0",
        "--encoder",
        "attention",
        "--cost-limit",
        "20",
        "--print-config",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout);
    let value: toml::Table = toml::from_str(&text).expect("valid TOML");
    assert_eq!(value["env"].as_str(), Some("POCanon16-v0"));
    assert_eq!(value["agent"]["cost_limit"].as_float(), Some(20.0));
    assert_eq!(
        value["agent"]["encoder"]["kind"].as_str(),
        Some("attention")
    );
}

#[test]
fn sac_trains_end_to_end_on_the_partially_observable_half_cheetah_through_the_bridge() {
    // Needs POLAB_PYTHON with Gymnasium and MuJoCo (scripts/test sets it up); without it the
    // bridge's error fails this test, it does not skip.
    let dir = scratch("cheetah");
    let text = "env = \"POHalfCheetah-v0\"\nsteps = 100\nepoch_length = 50\npretrain_steps = 40\n\
                eval_episodes = 1\nfinal_eval_episodes = 1\n[env_params]\nmax_episode_steps = 25\n\
                [agent]\nbatch_size = 8\ncost_limit = 5.0\n[agent.encoder]\nkind = \"mlp\"\nhidden = 16\n";
    let config = config_file(&dir, "cheetah.toml", text);
    let out = dir.join("run");
    let run = polab(&[
        "train",
        "--config",
        config.to_str().expect("utf-8"),
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert!(run.status.success(), "{}", stderr(&run));
    let rows = epoch_rows(&out);
    assert_eq!(rows.len(), 3, "{rows:?}");
    let header: Vec<&str> = rows[0].split(',').collect();
    let last: Vec<&str> = rows[2].split(',').collect();
    let column = |name: &str| last[header.iter().position(|h| *h == name).expect("column")];
    assert_eq!(column("step"), "100");
    assert!(column("updates").parse::<u64>().expect("updates") > 0);
    assert!(column("q_loss").parse::<f64>().expect("loss").is_finite());
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

#[test]
fn bench_agents_reports_a_row_per_encoder_length_blocks_and_constraint() {
    let out = polab(&[
        "bench",
        "agents",
        "--encoders",
        "mlp,attention",
        "--lengths",
        "2,3",
        "--blocks",
        "0,1",
        "--block-width",
        "4",
        "--hidden",
        "8",
        "--batch",
        "8",
        "--updates",
        "1",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout);
    let rows: Vec<Vec<&str>> = text
        .lines()
        .skip(2)
        .map(|l| l.split_whitespace().collect())
        .collect();
    // The MLP has no blocks: 2 lengths x 2 constraints; attention 2 x 2 blocks x 2.
    assert_eq!(rows.len(), 12, "{text}");
    for row in &rows {
        let updates: f64 = row[4].parse().expect("updates/s");
        let params: usize = row[7].parse().expect("parameters");
        assert!(updates > 0.0 && params > 0, "{row:?}");
    }
    let params = |i: usize| rows[i][7].parse::<usize>().expect("parameters");
    // The constrained row of a cell counts the cost critics too.
    assert!(params(1) > params(0));
    // Attention at L = 2: the single layer, then a block.
    assert_eq!(
        (rows[4][0], rows[4][2], rows[6][2]),
        ("attention", "0", "1")
    );
    assert!(params(6) > params(4), "{text}");
}

/// A build without the GPU path (`cargo test` without `--features polab-cli/wgpu`; scripts/test
/// builds it) names the feature.
#[cfg(not(feature = "wgpu"))]
#[test]
fn bench_agents_on_a_gpu_without_the_gpu_build_says_how_to_get_one() {
    let out = polab(&["bench", "agents", "--backend", "gpu", "--json"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("--features wgpu"), "{}", stderr(&out));
    assert!(out.stdout.is_empty(), "no cell was measured");
}

/// The GPU build trains and benches on the machine's GPU (lavapipe, a software Vulkan, in CI);
/// that its numbers follow the CPU's is `polab-agents`' gpu test.
#[cfg(feature = "wgpu")]
#[test]
fn train_and_bench_run_on_the_gpu_in_the_gpu_build() {
    let dir = scratch("gpu");
    let config = write_config(&dir, 60);
    let out = dir.join("run");
    let run = polab(&[
        "train",
        "--config",
        config.to_str().expect("utf-8"),
        "--backend",
        "gpu",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert!(run.status.success(), "{}", stderr(&run));
    let rows = epoch_rows(&out);
    assert_eq!(rows.len(), 1 + 1, "a header and one epoch: {rows:?}");
    assert!(out.join("checkpoint").join("actor.bpk").exists());

    let bench = polab(&[
        "bench",
        "agents",
        "--backend",
        "gpu",
        "--encoders",
        "mlp",
        "--lengths",
        "2",
        "--constrained",
        "no",
        "--hidden",
        "16",
        "--batch",
        "16",
        "--updates",
        "2",
        "--steps",
        "0",
        "--json",
    ]);
    assert!(bench.status.success(), "{}", stderr(&bench));
    let cell: serde_json::Value = serde_json::from_slice(&bench.stdout).expect("one JSON cell");
    assert!(
        cell["updates_per_s"].as_f64().is_some_and(|u| u > 0.0),
        "{cell}"
    );
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

#[test]
fn every_training_config_in_experiments_resolves() {
    // The files README and docs point `polab train --config` at: a setting renamed or an
    // environment gone would otherwise surface only in someone's long run.
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../experiments");
    let mut configs: Vec<PathBuf> = std::fs::read_dir(&dir)
        .expect("experiments/")
        .map(|entry| entry.expect("entry").path())
        .filter(|path| path.extension().is_some_and(|e| e == "toml"))
        .collect();
    configs.sort();
    assert!(configs.len() >= 5, "{configs:?}");
    for config in &configs {
        let out = polab(&[
            "train",
            "--config",
            config.to_str().expect("utf-8"),
            "--print-config",
        ]);
        assert!(
            out.status.success(),
            "{}: {}",
            config.display(),
            stderr(&out)
        );
        let file: toml::Table =
            toml::from_str(&std::fs::read_to_string(config).expect("read")).expect("valid TOML");
        let printed: toml::Table =
            toml::from_str(&String::from_utf8_lossy(&out.stdout)).expect("valid TOML");
        assert_eq!(printed["env"], file["env"], "{}", config.display());
    }
}
