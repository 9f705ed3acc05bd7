use anyhow::{Context, Result};
use clap::Parser;
use shmrl_learner::allocator::{self, MallocPolicy};
use shmrl_learner::denormals::{self, DenormalMode};
use shmrl_learner::run::{run, LearnerArgs};
use shmrl_proto::process::{init_logging, ProcessArgs};

/// The learner of a run: trains on batches from the replay server, broadcasts policy weights.
#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    process: ProcessArgs,
    /// Which life of the learner this is: 0 at the start of a run; the launcher restarts a
    /// learner killed mid-run with 1, 2, …, and a later life resumes from `checkpoints/last`.
    #[arg(long, default_value_t = 0)]
    life: u32,
    /// A deterministic run resumed from its consistent cut at these inserted rows
    /// (`checkpoints/cuts/<rows>.*`), which the launcher chose.
    #[arg(long)]
    resume_cut: Option<u64>,
}

fn main() -> Result<()> {
    allocator::apply(MallocPolicy::Keep);
    // before any thread starts, so that every thread of the process inherits it
    denormals::apply(DenormalMode::Flush);
    init_logging();
    let cli = Cli::parse();
    let topology = cli.process.load_topology()?;
    let shape = match cli.process.shape {
        Some(_) => Some(cli.process.load_shape(&topology, "learner")?),
        None => None,
    };
    let run_dir = cli
        .process
        .run_dir
        .context("--run-dir: required for the learner (metrics.csv, checkpoints/, learner.json)")?;
    std::fs::create_dir_all(&run_dir)?;
    let report = run(LearnerArgs {
        run_id: cli.process.run_id,
        topology,
        shape,
        run_dir,
        life: cli.life,
        resume_cut: cli.resume_cut,
    })?;
    tracing::info!(
        "learner done: {} updates ({:.0}/s), stop: {}",
        report.updates,
        report.updates_per_second,
        report.stop_reason
    );
    Ok(())
}
