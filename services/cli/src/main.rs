//! `vla-mesh`: serve Vision-Language-Action policies to a fleet over a Zenoh service mesh.
//!
//! The binary is thin: it parses flags (clap derive, a doc comment on every flag), builds
//! validated configs, and calls into the crates that do the work: `vla-runtime` (model math),
//! `vla-checkpoint` (importing `.pt` files), `vla-worker` (stage services), `vla-router` (the
//! fleet's entry point). anyhow lives here only, to print an error's cause chain; exit codes are
//! 0 (success), 1 (the job ran and failed, e.g. a simulated fleet saw errors) and 2 (bad
//! arguments or input).

mod commands;
mod fleet;
mod mesh_args;
mod shared_memory;

use std::io::IsTerminal;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Serve Vision-Language-Action robot policies to whole fleets over a Zenoh service mesh.
#[derive(Parser)]
#[command(name = "vla-mesh", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Convert a vla_foundry checkpoint (.pt) into model.safetensors.
    Convert(commands::convert::Args),
    /// Write a randomly initialised model folder in vla_foundry's layout.
    InitModel(commands::init_model::Args),
    /// Run one forward pass in-process from a safetensors file of inputs.
    Infer(commands::infer::Args),
    /// Benchmark the model's stages against a plain faer GEMM of the same shapes.
    Bench(commands::bench::Args),
    /// Benchmark the mesh: overhead over the in-process pipeline, flow batching, router saturation.
    BenchMesh(commands::bench_mesh::Args),
    /// Serve a published policy to robots: observations in, absolute actions out, via a router.
    Gateway(commands::gateway::Args),
    /// Run one mesh process: a stage worker or the router.
    Serve(commands::serve::Args),
    /// Run the embedded default mesh (router + one worker per stage) on a built-in tiny model.
    Up(commands::up::Args),
    /// Drive a router with a simulated fleet of robots and report latency, batching and errors.
    Robots(commands::robots::Args),
    /// Run a Zenoh router (our zenohd) from a zenohd JSON5 config, until SIGINT or SIGTERM.
    Zenohd(commands::zenohd::Args),
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .with_writer(std::io::stderr)
        // Colour only for a person at a terminal: journald, `docker logs` and log files get
        // plain lines that grep and log shippers can read.
        .with_ansi(std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none())
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Convert(args) => commands::convert::run(args),
        Command::InitModel(args) => commands::init_model::run(args),
        Command::Infer(args) => commands::infer::run(args),
        Command::Bench(args) => commands::bench::run(args),
        Command::BenchMesh(args) => commands::bench_mesh::run(args),
        Command::Gateway(args) => commands::gateway::run(args),
        Command::Serve(args) => commands::serve::run(args),
        Command::Up(args) => commands::up::run(args),
        Command::Robots(args) => commands::robots::run(args),
        Command::Zenohd(args) => commands::zenohd::run(args),
    };
    match result {
        Ok(code) => code,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::from(2)
        }
    }
}
