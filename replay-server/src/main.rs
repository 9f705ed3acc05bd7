use anyhow::Result;
use clap::Parser;
use shmrl_proto::process::{init_logging, ProcessArgs};
use shmrl_replay::server::{run, ServerArgs};

/// The replay server of a run: stores transitions from the actors, serves batches to the learner.
#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    process: ProcessArgs,
    /// Start from this replay snapshot (`runs/<id>/replay/snapshot.bin`).
    #[arg(long)]
    restore: Option<std::path::PathBuf>,
    /// 0 for the first start, k after the launcher's k-th restart (logged).
    #[arg(long, default_value_t = 0)]
    life: u32,
}

fn main() -> Result<()> {
    init_logging();
    let cli = Cli::parse();
    if cli.life > 0 {
        tracing::info!("replay server life {} (restarted)", cli.life);
    }
    let topology = cli.process.load_topology()?;
    let shape = cli.process.load_shape(&topology, "replay server")?;
    let report = run(ServerArgs {
        run_id: cli.process.run_id,
        topology,
        shape,
        run_dir: cli.process.run_dir,
        restore: cli.restore,
    })?;
    tracing::info!(
        "replay server done: {} transitions inserted, {} batches served",
        report.total_inserted,
        report.batches_served
    );
    Ok(())
}
