//! `polab`: the command line of polab.
//!
//! Exit codes: 0 on success, 1 when the command failed (the error is printed), 2 for a usage
//! error (clap's message).

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// The update frees tensors on other threads than made them; glibc's per-thread arenas then
/// trimmed and refaulted pages (docs/performance.md), mimalloc keeps them.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `println!` for a command's output. Rust ignores SIGPIPE, so that a write to a closed pipe
/// (a helper's stdin) is an error rather than the end of polab, and `println!` panics on one.
/// Where the closed pipe is stdout (`polab envs list | head`), nothing is left to say to
/// anyone: the command ends quietly with success, as ripgrep does.
macro_rules! outln {
    ($($arg:tt)*) => {
        $crate::write_stdout(format_args!("{}\n", format_args!($($arg)*)))
    };
}

/// `print!` for a command's output, as [`outln!`].
macro_rules! out {
    ($($arg:tt)*) => {
        $crate::write_stdout(format_args!($($arg)*))
    };
}

mod bench;
mod envs;
mod eval;
mod export;
mod platform;
mod reproduce;
mod signal;
mod train;
mod upload;

/// Safe reinforcement learning in long-horizon, partially observable environments.
#[derive(Debug, Parser)]
#[command(name = "polab", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// List, run, render and benchmark the environments.
    #[command(subcommand)]
    Envs(envs::EnvsCommand),
    /// Benchmarks of the learner.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Train one agent (safety-aware SAC) and write its metrics and checkpoints.
    Train(Box<train::TrainArgs>),
    /// Run a trained policy (a file, or an execution's from the server) for deterministic
    /// episodes.
    Eval(eval::EvalArgs),
    /// A server, two workers and a small experiment queue in one process: the platform at a
    /// glance.
    Demo(platform::DemoArgs),
    /// Run the experiment server (REST API, store, queue).
    Serve(platform::ServeArgs),
    /// Manage API tokens.
    #[command(subcommand)]
    Token(platform::TokenCommand),
    /// Submit an experiment (a TOML file) to a server.
    Submit(platform::SubmitArgs),
    /// Show an experiment's job counts by state.
    Status(platform::StatusArgs),
    /// Check that a server answers (exit 0) or not (exit 1).
    Health(platform::HealthArgs),
    /// Work a server's queue: claim jobs, train them (or run their command), stream their
    /// metrics.
    Work(Box<platform::WorkArgs>),
    /// Send a run that polab's Python package kept on disk to a server, as a new run.
    Upload(upload::UploadArgs),
    /// Export a chart or summary table from a server as SVG, LaTeX or CSV.
    #[command(subcommand)]
    Export(export::ExportCommand),
    /// Run a table or figure of the thesis and compare it with the thesis's numbers
    /// (`polab reproduce list` lists them).
    Reproduce(Box<reproduce::ReproduceArgs>),
}

fn main() -> ExitCode {
    match try_main(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Writes a command's output to stdout (see [`outln!`]).
fn write_stdout(text: std::fmt::Arguments) {
    use std::io::Write;
    if let Err(e) = std::io::stdout().lock().write_fmt(text) {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        panic!("failed printing to stdout: {e}");
    }
}

fn try_main(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Envs(command) => envs::run(command),
        Command::Train(args) => train::run(*args),
        Command::Eval(args) => eval::run(args),
        Command::Bench(command) => bench::run(command),
        Command::Demo(args) => platform::demo(args),
        Command::Serve(args) => platform::serve(args),
        Command::Token(command) => platform::token(command),
        Command::Submit(args) => platform::submit(args),
        Command::Status(args) => platform::status(args),
        Command::Health(args) => platform::health(args),
        Command::Work(args) => platform::work(*args),
        Command::Upload(args) => upload::run(args),
        Command::Export(command) => export::run(command),
        Command::Reproduce(args) => reproduce::run(*args),
    }
}
