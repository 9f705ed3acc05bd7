use anyhow::{bail, Result};
use clap::Parser;
use shmrl_bridge::bridge::{run, BridgeArgs, Side};
use shmrl_proto::process::init_logging;

/// The bridge of one host of a run that spans hosts: carries the channels that cross hosts
/// between this host's shared memory and Zenoh.
#[derive(Parser)]
struct Cli {
    #[arg(long)]
    run_id: String,
    /// This host's name.
    #[arg(long)]
    host: String,
    /// "learner" (the replay server's and learner's host) or "actors".
    #[arg(long)]
    side: String,
    /// The actor indices the actor hosts run, comma-separated.
    #[arg(long, value_delimiter = ',')]
    actors: Vec<usize>,
    /// Zenoh endpoints to listen on (e.g. tcp/169.254.77.1:7447).
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh endpoints to connect to.
    #[arg(long)]
    connect: Vec<String>,
    /// Where bridge-<host>.json goes at exit.
    #[arg(long)]
    run_dir: Option<std::path::PathBuf>,
}

fn main() -> Result<()> {
    init_logging();
    let cli = Cli::parse();
    let side = match cli.side.as_str() {
        "learner" => Side::Learner,
        "actors" => Side::Actors,
        other => bail!("--side {other:?}: expected \"learner\" or \"actors\""),
    };
    let report = run(BridgeArgs {
        run_id: cli.run_id,
        host: cli.host,
        side,
        actors: cli.actors,
        listen: cli.listen,
        connect: cli.connect,
        run_dir: cli.run_dir,
    })?;
    let rows: u64 = report.transitions.iter().map(|t| t.rows).sum();
    tracing::info!(
        "bridge {} done: {rows} rows, {} episodes, {} weight broadcasts carried",
        report.host,
        report.episodes,
        report.weights
    );
    Ok(())
}
