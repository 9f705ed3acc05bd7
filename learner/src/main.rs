use anyhow::Result;
use clap::Parser;
use shmrl_learner::run::{run, LearnerArgs};
use shmrl_proto::Topology;
use std::path::PathBuf;

/// The learner of a run: trains on batches from the replay server, broadcasts policy weights.
#[derive(Parser)]
struct Cli {
    #[arg(long)]
    run_id: String,
    #[arg(long)]
    topology: PathBuf,
    #[arg(long = "set")]
    overrides: Vec<String>,
    /// Folder for metrics.csv, checkpoints/ and learner.json.
    #[arg(long)]
    run_dir: PathBuf,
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
    std::fs::create_dir_all(&cli.run_dir)?;
    let report = run(LearnerArgs {
        run_id: cli.run_id,
        topology,
        run_dir: cli.run_dir,
    })?;
    tracing::info!(
        "learner done: {} updates ({:.0}/s), stop: {}",
        report.updates,
        report.updates_per_second,
        report.stop_reason
    );
    Ok(())
}
