//! `metrics.csv`: one long-format schema (`wall_s,updates,env_steps,name,value`) for every
//! scalar the learner logs, so any new metric needs no new column.

use anyhow::{Context, Result};
use shmrl_proto::wire::EpisodeRecord;
use std::io::{BufWriter, Write};
use std::path::Path;
use std::time::Instant;

pub struct Metrics {
    out: BufWriter<std::fs::File>,
    start: Instant,
    /// The episode record's exploration level: `charts/epsilon` for ε-greedy actors (CleanRL's
    /// name), `charts/exploration_sigma` for Gaussian noise.
    exploration_metric: &'static str,
}

impl Metrics {
    pub fn create(path: &Path, epsilon_greedy: bool) -> Result<Metrics> {
        let file =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut out = BufWriter::new(file);
        writeln!(out, "wall_s,updates,env_steps,name,value")?;
        Ok(Metrics {
            out,
            start: Instant::now(),
            exploration_metric: if epsilon_greedy {
                "charts/epsilon"
            } else {
                "charts/exploration_sigma"
            },
        })
    }

    pub fn log(&mut self, updates: u64, env_steps: u64, name: &str, value: f64) {
        let _ = writeln!(
            self.out,
            "{:.3},{updates},{env_steps},{name},{value}",
            self.start.elapsed().as_secs_f64()
        );
    }

    /// One finished training episode, as an actor reported it.
    pub fn log_episode(&mut self, updates: u64, env_steps: u64, ep: &EpisodeRecord) {
        let rows = [
            ("charts/episodic_return", ep.episode_return),
            ("charts/episodic_length", ep.length as f64),
            ("charts/success", ep.success as f64),
            (self.exploration_metric, ep.exploration_sigma as f64),
        ];
        for (name, value) in rows {
            self.log(updates, env_steps, name, value);
        }
    }

    pub fn flush(&mut self) -> Result<()> {
        Ok(self.out.flush()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episodes_write_four_rows_under_the_actor_kind_s_exploration_name() {
        let dir = std::env::temp_dir().join(format!("shmrl-metrics-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("metrics.csv");
        let mut m = Metrics::create(&path, true).unwrap();
        let ep = EpisodeRecord {
            episode_return: 2.5,
            length: 7,
            success: 1,
            exploration_sigma: 0.25,
            ..Default::default()
        };
        m.log_episode(3, 40, &ep);
        m.flush().unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let rows: Vec<Vec<&str>> = text
            .lines()
            .skip(1)
            .map(|l| l.split(',').collect())
            .collect();
        let named: Vec<(&str, &str)> = rows.iter().map(|r| (r[3], r[4])).collect();
        assert_eq!(
            named,
            [
                ("charts/episodic_return", "2.5"),
                ("charts/episodic_length", "7"),
                ("charts/success", "1"),
                ("charts/epsilon", "0.25"),
            ]
        );
        assert!(rows.iter().all(|r| r[1] == "3" && r[2] == "40"));
    }
}
