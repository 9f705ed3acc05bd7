//! What every process binary of a run shares: its command-line arguments and its logging.

use crate::shape::{RunShape, ShapeError};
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
    /// The run's data shape (`shape.json`, written by the launcher beside the resolved topology).
    #[arg(long)]
    pub shape: Option<PathBuf>,
}

impl ProcessArgs {
    pub fn load_topology(&self) -> Result<Topology, ConfigError> {
        Topology::load(&self.topology, &self.overrides)
    }

    /// The `--shape` file, checked against `topology`; `role` names the process in the error
    /// when the flag is missing.
    pub fn load_shape(&self, topology: &Topology, role: &str) -> Result<RunShape, ShapeError> {
        let path = self.shape.as_ref().ok_or_else(|| ShapeError::Missing {
            role: role.to_string(),
        })?;
        RunShape::load(path, topology)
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

/// This CPU as /proc/cpuinfo describes it: its vendor and the flags of its first core. Read
/// once per process (every thread that sets a precision or an fp32 library asks); empty where
/// the file cannot be read, so every question below answers no.
struct CpuInfo {
    vendor: String,
    flags: Vec<String>,
}

fn cpu_info() -> &'static CpuInfo {
    static INFO: std::sync::OnceLock<CpuInfo> = std::sync::OnceLock::new();
    INFO.get_or_init(|| {
        let text = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let field = |name: &str| {
            text.lines()
                .find(|line| line.starts_with(name))
                .and_then(|line| line.split_once(':'))
                .map_or(String::new(), |(_, value)| value.trim().to_string())
        };
        CpuInfo {
            vendor: field("vendor_id"),
            flags: field("flags")
                .split_whitespace()
                .map(str::to_string)
                .collect(),
        }
    })
}

fn cpu_has_flag(flag: &str) -> bool {
    cpu_info().flags.iter().any(|f| f == flag)
}

/// An AMD CPU with AVX-512: MKL's fp32 GEMM takes its AVX2 path there (its AVX-512 kernels
/// are for Intel's CPUs), while oneDNN's kernels use AVX-512 on any vendor's CPU.
pub fn mkl_takes_avx2_path_on_avx512() -> bool {
    cpu_info().vendor == "AuthenticAMD" && cpu_has_flag("avx512f")
}

/// Whether this CPU multiplies bf16 in hardware (AVX512-BF16 or AMX-BF16, as Linux names them
/// in /proc/cpuinfo). Without either, oneDNN emulates the bf16 products: 11–20× slower than
/// fp32 on an AVX2 EPYC (docs/benchmarks.md), so a bf16 learner there is a mistake to point out.
pub fn cpu_multiplies_bf16() -> bool {
    cpu_has_flag("avx512_bf16") || cpu_has_flag("amx_bf16")
}
