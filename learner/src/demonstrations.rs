//! The learner's demonstrations (`algorithm.demonstrations`): a file of a teacher's one-step
//! transitions, held in memory for the whole run, from which every update's batch gets
//! `demo_rows` rows drawn uniformly on top of the replay's. The replay never sees them, so they
//! are not evicted as the run goes on (DQfD keeps its demonstrations the same way).

use crate::batch::Batch;
use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use shmrl_proto::demonstrations::read;
use shmrl_proto::wire::RowLayout;
use shmrl_proto::Topology;
use std::path::Path;
use tch::Device;

pub struct Demonstrations {
    rows: Vec<f32>,
    layout: RowLayout,
    count: usize,
    per_batch: usize,
    rng: ChaCha8Rng,
    device: Device,
    flat: Vec<f32>,
}

/// The dotted keys where two `[env]` sections differ, with both values.
fn env_differences(file: &serde_json::Value, run: &serde_json::Value, prefix: &str) -> Vec<String> {
    match (file, run) {
        (serde_json::Value::Object(f), serde_json::Value::Object(r)) => {
            let mut keys: Vec<&String> = f.keys().chain(r.keys()).collect();
            keys.sort();
            keys.dedup();
            keys.into_iter()
                .flat_map(|k| {
                    let null = serde_json::Value::Null;
                    let (a, b) = (f.get(k).unwrap_or(&null), r.get(k).unwrap_or(&null));
                    env_differences(a, b, &format!("{prefix}{k}."))
                })
                .collect()
        }
        _ if file == run => Vec::new(),
        _ => vec![format!(
            "{} (file: {file}, run: {run})",
            prefix.trim_end_matches('.')
        )],
    }
}

impl Demonstrations {
    /// The topology's demonstrations, or None when it names none. Refuses, naming the field, a
    /// file recorded on other `[env]` settings or with other row sizes.
    pub fn load(
        topo: &Topology,
        obs_dim: usize,
        action_dim: usize,
        device: Device,
        seed: u64,
    ) -> Result<Option<Demonstrations>> {
        let Some(q) = topo.algorithm.q_learning() else {
            return Ok(None);
        };
        let Some(stem) = &q.demonstrations else {
            return Ok(None);
        };
        let field = format!("field `algorithm.demonstrations`: value {stem:?}");
        let (header, mut rows) = read(Path::new(stem)).with_context(|| field.clone())?;
        let run_env = serde_json::to_value(&topo.env)?;
        let differences = env_differences(&header.env, &run_env, "");
        if !differences.is_empty() {
            bail!(
                "{field}, expected a file recorded on this run's [env] settings; they differ at {}",
                differences.join(", ")
            );
        }
        if (header.obs_dim, header.action_dim) != (obs_dim, action_dim) {
            bail!(
                "{field}, expected rows of observation size {obs_dim} and action size \
                 {action_dim}; the file's are {} and {}",
                header.obs_dim,
                header.action_dim
            );
        }
        if header.rows == 0 {
            bail!("{field}, expected at least one row; the file has none");
        }
        let layout = RowLayout::new(obs_dim, action_dim);
        // The file's discount column holds the steps (1); the TD target wants γ^1.
        for row in rows.chunks_exact_mut(layout.row_len()) {
            row[layout.discount()] = q.gamma as f32;
        }
        Ok(Some(Demonstrations {
            rows,
            layout,
            count: header.rows,
            per_batch: q.demo_rows,
            rng: ChaCha8Rng::seed_from_u64(seed),
            device,
            flat: Vec::new(),
        }))
    }

    /// Rows held.
    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// `batch` with `demo_rows` demonstration rows appended (weight 1 each).
    pub fn extend(&mut self, batch: Batch) -> Batch {
        let row = self.layout.row_len();
        self.flat.clear();
        for _ in 0..self.per_batch {
            let i = self.rng.gen_range(0..self.count);
            self.flat
                .extend_from_slice(&self.rows[i * row..(i + 1) * row]);
        }
        self.flat.extend(std::iter::repeat_n(1.0, self.per_batch));
        let demos = Batch::from_flat(
            &self.flat,
            self.per_batch,
            self.layout.obs_dim,
            self.layout.action_dim,
            self.device,
        );
        batch.with_demonstrations(demos)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shmrl_proto::demonstrations::{write, DemoHeader};

    const TOPOLOGY: &str = r#"
[run]
name = "demos"
env_steps = 100
[env]
id = "intersection"
preset = "tutorial"
[algorithm]
name = "double-dqn"
gamma = 0.9
demo_rows = 3
demonstrations = "STEM"
[actors]
count = 1
[replay]
capacity = 100
[learner]
batch_size = 4
learning_starts = 10
"#;

    fn header(env: serde_json::Value) -> DemoHeader {
        DemoHeader {
            format: String::new(),
            env,
            obs_dim: 2,
            action_dim: 1,
            rows: 0,
            crc32c: 0,
            made_by: serde_json::json!({}),
        }
    }

    #[test]
    fn rows_are_drawn_from_the_file_with_gamma_and_refused_on_other_env_settings() {
        let dir = std::env::temp_dir().join(format!("shmrl-learner-demos-{}", std::process::id()));
        let stem = dir.join("demo");
        let text = TOPOLOGY.replace("STEM", stem.to_str().unwrap());
        let topo = Topology::parse(&text, "test", &[]).unwrap();
        // Two rows: obs, action, reward, next obs, terminated, truncated, steps.
        let rows = [
            1.0, 2.0, 0.0, 0.5, 3.0, 4.0, 0.0, 0.0, 1.0, //
            5.0, 6.0, 2.0, -5.0, 7.0, 8.0, 1.0, 0.0, 1.0,
        ];
        let env = serde_json::json!({"id": "intersection", "preset": "tutorial"});
        write(&stem, header(env), &rows).unwrap();
        let mut demos = Demonstrations::load(&topo, 2, 1, Device::Cpu, 7)
            .unwrap()
            .unwrap();
        assert_eq!(demos.len(), 2);
        let replay = Batch::from_flat(&[0.0; 4 * 10], 4, 2, 1, Device::Cpu);
        let batch = demos.extend(replay);
        assert_eq!(
            (batch.len(), batch.demonstrations, batch.replay_rows()),
            (7, 3, 4)
        );
        let discount = Vec::<f32>::try_from(&batch.discount).unwrap();
        assert_eq!(&discount[4..], &[0.9, 0.9, 0.9]);
        let rewards = Vec::<f32>::try_from(&batch.rewards).unwrap();
        assert!(rewards[4..].iter().all(|r| *r == 0.5 || *r == -5.0));
        let weights = Vec::<f32>::try_from(&batch.weights).unwrap();
        assert_eq!(&weights[4..], &[1.0, 1.0, 1.0]);

        let refusal = |obs_dim| {
            Demonstrations::load(&topo, obs_dim, 1, Device::Cpu, 7)
                .err()
                .unwrap()
                .to_string()
        };
        let other = serde_json::json!({"id": "intersection", "preset": "default"});
        write(&stem, header(other), &rows).unwrap();
        let e = refusal(2);
        assert!(
            e.contains("field `algorithm.demonstrations`")
                && e.contains("differ at preset (file: \"default\", run: \"tutorial\")"),
            "{e}"
        );
        let env = serde_json::json!({"id": "intersection", "preset": "tutorial"});
        write(&stem, header(env), &rows).unwrap();
        let e = refusal(3);
        assert!(e.contains("observation size 3 and action size 1"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
