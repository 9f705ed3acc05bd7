use anyhow::Result;
use clap::Parser;
use shmrl_actor::run::{run, ActorArgs};
use shmrl_proto::Topology;
use std::path::PathBuf;

/// An actor process: steps envs and publishes transitions to the run's replay server.
#[derive(Parser)]
struct Cli {
    /// Run id: the channel namespace `shmrl/<run>/…`.
    #[arg(long)]
    run_id: String,
    /// Topology TOML.
    #[arg(long)]
    topology: PathBuf,
    /// key=value overrides of the topology.
    #[arg(long = "set")]
    overrides: Vec<String>,
    /// This actor's index (0-based).
    #[arg(long)]
    index: usize,
    /// Folder for actor-<index>.json at exit.
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Fault injection: corrupt every Nth chunk with a NaN reward (0 = never).
    #[arg(long, default_value_t = 0)]
    inject_nan_every: u64,
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
    let cli = Cli::parse();
    let topology = Topology::load(&cli.topology, &cli.overrides)?;
    let report = run(ActorArgs {
        run_id: cli.run_id,
        topology,
        index: cli.index,
        run_dir: cli.run_dir,
        inject_nan_every: cli.inject_nan_every,
    })?;
    tracing::info!(
        "actor {} done: {} transitions in {} chunks, {} episodes, weights v{}",
        report.id,
        report.published,
        report.published_chunks,
        report.episodes,
        report.weight_version
    );
    Ok(())
}
