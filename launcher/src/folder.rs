//! A run's folder: the options a launcher starts from, the resolved topology and shape it
//! writes, and the arguments every process of the run gets.

use crate::procs::{Placement, Proc};
use anyhow::{anyhow, Context, Result};
use shmrl_proto::shape::RunShape;
use shmrl_proto::Topology;
use std::path::{Path, PathBuf};

pub struct LaunchOptions {
    pub topology_path: PathBuf,
    pub overrides: Vec<String>,
    pub runs_dir: PathBuf,
    pub run_id: Option<String>,
    /// Folder holding the `actor`, `replay-server` and `learner` binaries.
    pub bin_dir: PathBuf,
    /// Extra arguments per actor index (fault injection in tests).
    pub actor_extra_args: Vec<(usize, Vec<String>)>,
    pub show_progress: bool,
    /// Make the plots through the project's Python (skipped when it is missing).
    pub plots: bool,
    /// Continue this stopped or crashed run (its folder) instead of starting one; the topology
    /// is the one it stored, with `overrides` on top.
    pub resume: Option<PathBuf>,
    /// The host of a topology with `[hosts]` this launcher runs (`shmrl host --name`); None:
    /// every host, each in a network namespace of this machine (`shmrl run`).
    pub host: Option<String>,
}

pub struct RunOutcome {
    pub run_dir: PathBuf,
    pub summary: serde_json::Value,
}

/// Seconds since the epoch as `YYYYMMDD-HHMMSS` (UTC).
pub fn timestamp() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + (m <= 2) as i64;
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

/// The run's folder, its resolved topology and shape, and the arguments every process gets.
pub(crate) struct RunFolder {
    pub(crate) run_id: String,
    pub(crate) dir: PathBuf,
    pub(crate) logs: PathBuf,
    common_args: Vec<String>,
}

impl RunFolder {
    pub(crate) fn create(
        opts: &LaunchOptions,
        topology: &Topology,
        shape: &RunShape,
    ) -> Result<RunFolder> {
        let run_id = opts.run_id.clone().unwrap_or_else(|| {
            format!(
                "{}-s{}-{}",
                topology.run.name,
                topology.run.seed,
                timestamp()
            )
        });
        RunFolder::at(opts.runs_dir.join(&run_id), run_id, topology, shape)
    }

    /// The folder of a run to resume: its id is the folder's name; the topology (with this
    /// session's overrides) and the shape are written again.
    pub(crate) fn reopen(dir: &Path, topology: &Topology, shape: &RunShape) -> Result<RunFolder> {
        let run_id = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .ok_or_else(|| anyhow!("--resume {}: not a run folder", dir.display()))?;
        RunFolder::at(dir.to_path_buf(), run_id, topology, shape)
    }

    pub(crate) fn at(
        dir: PathBuf,
        run_id: String,
        topology: &Topology,
        shape: &RunShape,
    ) -> Result<RunFolder> {
        let logs = dir.join("logs");
        std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
        let resolved = dir.join("topology.toml");
        std::fs::write(&resolved, toml::to_string(topology)?)
            .with_context(|| format!("writing {}", resolved.display()))?;
        let shape_path = dir.join("shape.json");
        shape
            .save(&shape_path)
            .with_context(|| format!("writing {}", shape_path.display()))?;
        let common_args = [
            "--run-id",
            &run_id,
            "--topology",
            &resolved.display().to_string(),
            "--run-dir",
            &dir.display().to_string(),
            "--shape",
            &shape_path.display().to_string(),
        ]
        .map(String::from)
        .to_vec();
        Ok(RunFolder {
            run_id,
            dir,
            logs,
            common_args,
        })
    }

    /// This host's bridge (`bridge.log`), with `args`.
    pub(crate) fn spawn_bridge(&self, opts: &LaunchOptions, args: Vec<String>) -> Result<Proc> {
        Proc::spawn(
            "bridge",
            &opts.bin_dir.join("bridge"),
            args,
            Placement::default(),
            self.logs.join("bridge.log"),
            Vec::new(),
        )
    }

    pub(crate) fn spawn(
        &self,
        opts: &LaunchOptions,
        (role, binary): (&str, &str),
        extra: &[String],
        placement: Placement,
        earlier_lives: Vec<String>,
    ) -> Result<Proc> {
        let args = [self.common_args.as_slice(), extra].concat();
        Proc::spawn(
            role,
            &opts.bin_dir.join(binary),
            args,
            placement,
            self.logs.join(format!("{role}.log")),
            earlier_lives,
        )
    }
}
