//! `shmrl plot RUN…`: the learning curves of one or more run folders in one PNG
//! (`deploy/plot_runs.py`): training returns and greedy evaluations against env steps, and with
//! several runs their mean with a band of ± one standard error across runs.

use anyhow::{bail, Result};
use std::path::{Path, PathBuf};

/// Draws `runs` into `out`. Every run folder must hold a `metrics.csv`; the error names the one
/// that does not.
pub fn plot(runs: &[PathBuf], out: &Path, title: Option<&str>) -> Result<()> {
    if runs.is_empty() {
        bail!("shmrl plot: expected at least one run folder (runs/<run-id>)");
    }
    for run in runs {
        let csv = run.join("metrics.csv");
        if !csv.is_file() {
            bail!(
                "{}: no metrics.csv there (expected a run folder, runs/<run-id>)",
                run.display()
            );
        }
    }
    let before = std::fs::metadata(out).and_then(|m| m.modified()).ok();
    let default_title = runs
        .iter()
        .filter_map(|r| r.file_name()?.to_str())
        .collect::<Vec<_>>()
        .join(", ");
    let mut args = vec![out.to_path_buf()];
    args.extend(runs.iter().cloned());
    shmrl_launcher::summary::plot_script("plot_runs.py", &args, title.unwrap_or(&default_title));
    let after = std::fs::metadata(out).and_then(|m| m.modified()).ok();
    if after.is_none() || after == before {
        bail!(
            "{}: not written (see the plot script's message above)",
            out.display()
        );
    }
    Ok(())
}
