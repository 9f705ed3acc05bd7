use anyhow::Result;
use clap::Parser;
use shmrl_actor::run::{run, ActorArgs};
use shmrl_proto::process::{init_logging, ProcessArgs};

/// An actor process: steps envs and publishes transitions to the run's replay server.
#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    process: ProcessArgs,
    /// This actor's index (0-based).
    #[arg(long)]
    index: usize,
    /// Which life of this actor this is (the launcher counts its restarts).
    #[arg(long, default_value_t = 0)]
    life: u32,
    /// Fault injection: corrupt every Nth chunk with a NaN reward (0 = never).
    #[arg(long, default_value_t = 0)]
    inject_nan_every: u64,
}

fn main() -> Result<()> {
    init_logging();
    let cli = Cli::parse();
    let topology = cli.process.load_topology()?;
    let shape = match cli.process.shape {
        Some(_) => Some(cli.process.load_shape(&topology, "actor")?),
        None => None,
    };
    let report = run(ActorArgs {
        run_id: cli.process.run_id,
        topology,
        shape,
        index: cli.index,
        life: cli.life,
        run_dir: cli.process.run_dir,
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
