use anyhow::Result;
use clap::Parser;
use shmrl_proto::Topology;
use shmrl_replay::server::{run, ServerArgs};
use std::path::PathBuf;

/// The replay server of a run: stores transitions from the actors, serves batches to the learner.
#[derive(Parser)]
struct Cli {
    #[arg(long)]
    run_id: String,
    #[arg(long)]
    topology: PathBuf,
    #[arg(long = "set")]
    overrides: Vec<String>,
    /// Folder for replay.json at exit.
    #[arg(long)]
    run_dir: Option<PathBuf>,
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
    let report = run(ServerArgs {
        run_id: cli.run_id,
        topology,
        run_dir: cli.run_dir,
    })?;
    tracing::info!(
        "replay server done: {} transitions inserted, {} batches served",
        report.total_inserted,
        report.batches_served
    );
    Ok(())
}
