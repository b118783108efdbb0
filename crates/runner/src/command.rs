//! A job that runs a program instead of polab's agent (any learner, in any language; polab's
//! Python package reads what it is given). The program gets the job's configuration and a token
//! for its attempt alone, and reports its metrics itself; the worker renews the lease, passes a
//! stop on as SIGTERM (SIGKILL after the grace period), and ends the attempt by the program's
//! exit status, with the tail of its output when it failed.
//!
//! The program runs in a process group of its own, so that a stop reaches what it started too,
//! and what it leaves running when it exits is killed with the group. A worker killed outright
//! cannot stop it; its uploads are refused once the lease has expired.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, PipeReader, Write};
use std::path::Path;
use std::process::{ExitStatus, Stdio};
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use polab_api::Claim;
use tokio::process::Child;

use crate::{Ended, KEEP_GOING, WorkError, WorkerConfig};

/// How much of a failed program's output its job's error quotes.
const TAIL_BYTES: usize = 4096;

/// The environment a program is started with, by name.
pub mod vars {
    /// The server's address.
    pub const SERVER: &str = "POLAB_SERVER";
    /// The attempt's token: it may upload the attempt's batches, and nothing else of note.
    pub const TOKEN: &str = "POLAB_TOKEN";
    /// The job's id.
    pub const JOB_ID: &str = "POLAB_JOB_ID";
    /// The attempt, which every batch names.
    pub const ATTEMPT: &str = "POLAB_ATTEMPT";
    /// The execution that records the attempt.
    pub const EXECUTION_ID: &str = "POLAB_EXECUTION_ID";
    /// The job's configuration, as JSON.
    pub const CONFIG: &str = "POLAB_CONFIG";
    /// A file that holds the same JSON.
    pub const CONFIG_FILE: &str = "POLAB_CONFIG_FILE";
    /// The job's seed.
    pub const SEED: &str = "POLAB_SEED";
    /// A directory of the job's own on this machine, kept while the job is handed back, so a
    /// program may resume from what it leaves there.
    pub const WORK_DIR: &str = "POLAB_WORK_DIR";
}

/// The last lines of a program's output, up to [`TAIL_BYTES`], for a failure's message.
#[derive(Debug, Default)]
struct Tail {
    lines: VecDeque<String>,
    bytes: usize,
}

impl Tail {
    fn push(&mut self, line: String) {
        self.bytes += line.len() + 1;
        self.lines.push_back(line);
        while self.bytes > TAIL_BYTES && self.lines.len() > 1 {
            if let Some(old) = self.lines.pop_front() {
                self.bytes -= old.len() + 1;
            }
        }
    }

    fn text(&self) -> String {
        Vec::from(self.lines.clone()).join("\n")
    }
}

/// Copies the program's output into its log file and the shared tail, line by line, until
/// the last writer closes it (reading a pipe blocks: a thread's work). Bytes that
/// are not UTF-8 are replaced, not a reason to stop reading: a program whose output is not
/// read blocks once the pipe is full.
fn drain(output: PipeReader, mut log: std::fs::File, tail: &Mutex<Tail>) {
    for line in BufReader::new(output).split(b'\n') {
        let Ok(line) = line else { break };
        let line = String::from_utf8_lossy(&line).into_owned();
        let _ = writeln!(log, "{line}");
        if let Ok(mut tail) = tail.lock() {
            tail.push(line);
        }
    }
}

/// Sends `signal` to the process group `group` (the program's: its id).
#[cfg(unix)]
fn signal(group: Option<u32>, signal: nix::sys::signal::Signal) {
    if let Some(pid) = group.and_then(|id| i32::try_from(id).ok()) {
        let _ = nix::sys::signal::killpg(nix::unistd::Pid::from_raw(pid), signal);
    }
}

/// Asks the program to stop: SIGTERM to its group.
#[cfg(unix)]
fn terminate(_child: &mut Child, group: Option<u32>) {
    signal(group, nix::sys::signal::Signal::SIGTERM);
}

/// Asks the program to stop: where there are no signals, a kill.
#[cfg(not(unix))]
fn terminate(child: &mut Child, _group: Option<u32>) {
    let _ = child.start_kill();
}

/// Stops the program and what it started at once.
#[cfg_attr(not(unix), allow(unused_variables))]
fn kill(child: &mut Child, group: Option<u32>) {
    #[cfg(unix)]
    signal(group, nix::sys::signal::Signal::SIGKILL);
    let _ = child.start_kill();
}

/// Why an exit status is a failure, in words.
fn failure(command: &[String], status: ExitStatus) -> String {
    #[cfg(unix)]
    if let Some(signal) = std::os::unix::process::ExitStatusExt::signal(&status) {
        return format!("`{}` was killed by signal {signal}", command.join(" "));
    }
    match status.code() {
        Some(code) => format!("`{}` exited with status {code}", command.join(" ")),
        None => format!("`{}` ended abnormally", command.join(" ")),
    }
}

/// Runs `command` for the claimed job in `dir` until it exits or `reason` asks it to stop.
pub(crate) async fn run(
    config: &WorkerConfig,
    claim: &Claim,
    command: &[String],
    dir: &Path,
    reason: &Arc<AtomicU8>,
) -> Result<Ended, WorkError> {
    let Some((program, args)) = command.split_first() else {
        return Ok(Ended::Failed("the job's command is empty".into()));
    };
    std::fs::create_dir_all(dir)?;
    let config_text = claim.config.to_string();
    let config_file = dir.join("config.json");
    std::fs::write(&config_file, &config_text)?;
    let seed = claim.config.get("seed").map(|s| s.to_string());
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join("output.log"))?;
    // One pipe for both of the program's streams, so that its lines reach the log (and a
    // failure's tail) in the order it wrote them.
    let (output, output_writer) = std::io::pipe()?;
    let mut process = tokio::process::Command::new(program);
    process
        .args(args)
        .env(vars::SERVER, &config.server)
        .env(vars::JOB_ID, claim.job_id.to_string())
        .env(vars::ATTEMPT, claim.attempt.to_string())
        .env(vars::EXECUTION_ID, claim.execution_id.to_string())
        .env(vars::CONFIG, &config_text)
        .env(vars::CONFIG_FILE, &config_file)
        .env(vars::SEED, seed.unwrap_or_default())
        .env(vars::WORK_DIR, dir)
        .stdin(Stdio::null())
        .stdout(output_writer.try_clone()?)
        .stderr(output_writer)
        .kill_on_drop(true);
    // The worker's own token never reaches the program: only the attempt's does.
    match &claim.token {
        Some(token) => process.env(vars::TOKEN, token.expose()),
        None => process.env_remove(vars::TOKEN),
    };
    #[cfg(unix)]
    process.process_group(0);
    let mut child = match process.spawn() {
        Ok(child) => child,
        Err(e) => {
            return Ok(Ended::Failed(format!("cannot start `{program}`: {e}")));
        }
    };
    tracing::info!(job = %claim.job_id, command = %command.join(" "), "started the job's command");

    // The command's copies of the pipe's writing end go, or its reading would never end.
    drop(process);
    let tail = Arc::new(Mutex::new(Tail::default()));
    // A thread of its own, not the runtime's blocking pool, whose shutdown would wait on a
    // process that escaped the group and holds the pipe open.
    let (drained_tx, drained) = tokio::sync::oneshot::channel();
    {
        let tail = tail.clone();
        std::thread::spawn(move || {
            drain(output, log, &tail);
            let _ = drained_tx.send(());
        });
    }

    let group = child.id();
    let mut kill_at = None;
    let status = loop {
        tokio::select! {
            status = child.wait() => break status?,
            _ = tokio::time::sleep(Duration::from_millis(50)) => {}
        }
        if reason.load(Ordering::Relaxed) == KEEP_GOING {
            continue;
        }
        match kill_at {
            None => {
                terminate(&mut child, group);
                kill_at = Some(tokio::time::Instant::now() + config.grace);
            }
            Some(at) if tokio::time::Instant::now() >= at => {
                tracing::warn!(job = %claim.job_id, "the command outlived its grace period: killed");
                kill(&mut child, group);
            }
            Some(_) => {}
        }
    };
    // The job ends with its program: what the program left running in its group goes too, and
    // with it the last holders of its output pipe.
    kill(&mut child, group);
    let _ = tokio::time::timeout(Duration::from_secs(5), drained).await;
    if kill_at.is_some() {
        return Ok(Ended::Stopped);
    }
    if status.success() {
        return Ok(Ended::Finished);
    }
    let tail = tail.lock().map(|t| t.text()).unwrap_or_default();
    let mut message = failure(command, status);
    if !tail.is_empty() {
        message.push_str("; the end of its output:\n");
        message.push_str(&tail);
    }
    Ok(Ended::Failed(message))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tail_keeps_the_last_lines_within_its_size() {
        let mut tail = Tail::default();
        for k in 0..2000 {
            tail.push(format!("line {k}"));
        }
        let text = tail.text();
        assert!(text.len() <= TAIL_BYTES, "{}", text.len());
        assert!(text.ends_with("line 1999"));
        assert!(text.starts_with("line "), "whole lines only: {text:.20}");
        assert!(!text.contains("line 0\n"));
    }

    #[test]
    fn one_long_line_is_kept_whole_rather_than_lost() {
        let mut tail = Tail::default();
        tail.push("x".repeat(3 * TAIL_BYTES));
        assert_eq!(tail.text().len(), 3 * TAIL_BYTES);
    }
}
