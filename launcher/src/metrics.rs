//! Reading a run's `metrics.csv` (the learner writes it: `wall_s,updates,env_steps,name,value`).

use anyhow::{Context, Result};
use std::path::Path;

#[derive(Debug, Clone, PartialEq)]
pub struct MetricRow {
    pub wall_s: f64,
    pub updates: u64,
    pub env_steps: u64,
    pub name: String,
    pub value: f64,
}

/// Every row of `path`, in file order; lines without five fields are skipped, a number that does
/// not parse is an error naming the file and the line.
pub fn read(path: &Path) -> Result<Vec<MetricRow>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 5 {
            continue;
        }
        let row = (|| -> Result<MetricRow> {
            Ok(MetricRow {
                wall_s: f[0].parse()?,
                updates: f[1].parse()?,
                env_steps: f[2].parse()?,
                name: f[3].to_string(),
                value: f[4].parse()?,
            })
        })()
        .with_context(|| format!("{} line {}: {line:?}", path.display(), i + 1))?;
        rows.push(row);
    }
    Ok(rows)
}
