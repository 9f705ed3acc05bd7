//! What every process binary of a run shares: its command-line arguments and its logging.

use crate::{ConfigError, Topology};
use std::path::PathBuf;

/// The arguments the launcher passes to every process of a run.
#[derive(Debug, Clone, clap::Args)]
pub struct ProcessArgs {
    /// Run id: the channel namespace `shmrl/<run>/…`.
    #[arg(long)]
    pub run_id: String,
    /// Topology TOML.
    #[arg(long)]
    pub topology: PathBuf,
    /// key=value overrides of the topology.
    #[arg(long = "set")]
    pub overrides: Vec<String>,
    /// Folder for the process's report (and the learner's metrics and checkpoints).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
}

impl ProcessArgs {
    pub fn load_topology(&self) -> Result<Topology, ConfigError> {
        Topology::load(&self.topology, &self.overrides)
    }
}

/// Logs to stderr (the launcher sends it to `logs/<role>.log`); `RUST_LOG` overrides the level.
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
}
