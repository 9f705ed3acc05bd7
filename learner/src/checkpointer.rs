//! The run's checkpoints: `last` every `checkpoint_every` updates and at the end, and `best`,
//! the evaluated policy with the highest (success rate, mean return). Evaluation runs beside
//! training, so the weights it judges are saved as a candidate (`eval-<updates>`) when it
//! starts; the candidate becomes `best` or is deleted when its result arrives.

use crate::algorithms::Algorithm;
use crate::checkpoint;
use anyhow::{Context, Result};
use serde_json::{Map, Value};
use shmrl_proto::cuts;
pub use shmrl_proto::reports::EvalPoint;
use std::path::{Path, PathBuf};

pub struct Checkpointer {
    dir: PathBuf,
    /// What every checkpoint's JSON carries besides its counters (run id, spec, topology).
    run_metadata: Map<String, Value>,
    pub evals: Vec<EvalPoint>,
    pub best: Option<EvalPoint>,
}

impl Checkpointer {
    pub fn create(dir: &Path, run_metadata: Map<String, Value>) -> Result<Checkpointer> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        Ok(Checkpointer {
            dir: dir.to_path_buf(),
            run_metadata,
            evals: Vec::new(),
            best: None,
        })
    }

    /// A restarted learner's view of the folder: `best` as the life before left it (its
    /// evaluation the one to beat), and no candidates that life was still evaluating.
    pub fn resume(&mut self) -> Result<()> {
        let best = checkpoint::metadata_path(&self.dir.join("best"));
        if best.exists() {
            let text = std::fs::read_to_string(&best)
                .with_context(|| format!("reading {}", best.display()))?;
            let json: Value = serde_json::from_str(&text)
                .with_context(|| format!("parsing {}", best.display()))?;
            let point: EvalPoint = serde_json::from_value(json["eval"].clone())
                .with_context(|| format!("{}: \"eval\"", best.display()))?;
            self.evals.push(point.clone());
            self.best = Some(point);
        }
        self.remove_candidates()
    }

    /// Deterministic mode's side of a consistent cut at `rows` inserted rows: the training
    /// state, a copy of `best` as it stands, and last the record that completes the cut (the
    /// evaluations so far and `extra`). The oldest cuts beyond `cuts::KEEP` go first.
    pub fn save_cut(
        &self,
        algorithm: &dyn Algorithm,
        env_steps: u64,
        run_dir: &Path,
        rows: u64,
        extra: Map<String, Value>,
    ) -> Result<()> {
        for old in cuts::to_prune(&cuts::learner_cuts(run_dir)) {
            std::fs::remove_file(cuts::learner_cut_record(run_dir, *old))?;
            checkpoint::remove(&cuts::learner_cut_stem(run_dir, *old))?;
            checkpoint::remove(&cuts::learner_cut_best_stem(run_dir, *old))?;
        }
        let stem = cuts::learner_cut_stem(run_dir, rows);
        let metadata = self.metadata(algorithm.updates(), env_steps, self.evals.last());
        checkpoint::save(algorithm, &stem, &metadata)?;
        let has_best = checkpoint::tensors_path(&self.dir.join("best")).exists();
        if has_best {
            checkpoint::copy(
                &self.dir.join("best"),
                &cuts::learner_cut_best_stem(run_dir, rows),
            )?;
        }
        let mut record = extra;
        record.insert("rows".into(), rows.into());
        record.insert("updates".into(), algorithm.updates().into());
        record.insert("env_steps".into(), env_steps.into());
        record.insert("evals".into(), serde_json::to_value(&self.evals)?);
        record.insert("best".into(), serde_json::to_value(&self.best)?);
        record.insert("has_best".into(), has_best.into());
        checkpoint::write_json(
            &cuts::learner_cut_record(run_dir, rows),
            &Value::Object(record),
        )
    }

    /// A learner resumed from the cut at `rows`: `best` and the evaluations as they stood
    /// there, no candidates; returns the cut's record.
    pub fn resume_from_cut(&mut self, run_dir: &Path, rows: u64) -> Result<Map<String, Value>> {
        let path = cuts::learner_cut_record(run_dir, rows);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        let record: Map<String, Value> =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        let field = |key: &str| {
            record
                .get(key)
                .cloned()
                .with_context(|| format!("{}: no {key:?}", path.display()))
        };
        self.evals = serde_json::from_value(field("evals")?)
            .with_context(|| format!("{}: \"evals\"", path.display()))?;
        self.best = serde_json::from_value(field("best")?)
            .with_context(|| format!("{}: \"best\"", path.display()))?;
        checkpoint::remove(&self.dir.join("best"))?;
        if field("has_best")?.as_bool() == Some(true) {
            checkpoint::copy(
                &cuts::learner_cut_best_stem(run_dir, rows),
                &self.dir.join("best"),
            )?;
        }
        self.remove_candidates()?;
        Ok(record)
    }

    fn remove_candidates(&self) -> Result<()> {
        for entry in std::fs::read_dir(&self.dir)? {
            let path = entry?.path();
            let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            if stem.starts_with("eval-") {
                checkpoint::remove(&path.with_extension(""))?;
            }
        }
        Ok(())
    }

    fn metadata(&self, updates: u64, env_steps: u64, eval: Option<&EvalPoint>) -> Value {
        let mut json = self.run_metadata.clone();
        json.insert("updates".into(), updates.into());
        json.insert("env_steps".into(), env_steps.into());
        json.insert(
            "eval".into(),
            serde_json::to_value(eval).unwrap_or(Value::Null),
        );
        Value::Object(json)
    }

    fn candidate(&self, updates: u64) -> PathBuf {
        self.dir.join(format!("eval-{updates}"))
    }

    /// Saves the weights about to be evaluated.
    pub fn save_candidate(&self, algorithm: &dyn Algorithm, env_steps: u64) -> Result<()> {
        let updates = algorithm.updates();
        checkpoint::save(
            algorithm,
            &self.candidate(updates),
            &self.metadata(updates, env_steps, None),
        )
    }

    /// Records an evaluation of the candidate saved at `point.updates`; true if it is the new
    /// best (success first, then return; a tie keeps the earlier).
    pub fn record(&mut self, point: EvalPoint) -> Result<bool> {
        let better = self.best.as_ref().is_none_or(|b| {
            (point.success_rate, point.mean_return) > (b.success_rate, b.mean_return)
        });
        let candidate = self.candidate(point.updates);
        if better {
            checkpoint::promote(
                &candidate,
                &self.dir.join("best"),
                "eval",
                serde_json::to_value(&point)?,
            )?;
            self.best = Some(point.clone());
        } else {
            checkpoint::remove(&candidate)?;
        }
        self.evals.push(point);
        Ok(better)
    }

    pub fn save_last(&self, algorithm: &dyn Algorithm, env_steps: u64) -> Result<()> {
        checkpoint::save(
            algorithm,
            &self.dir.join("last"),
            &self.metadata(algorithm.updates(), env_steps, self.evals.last()),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algorithms::build;
    use shmrl_proto::config::AlgorithmConfig;

    fn point(updates: u64, success_rate: f64, mean_return: f64) -> EvalPoint {
        EvalPoint {
            updates,
            env_steps: 2 * updates,
            wall_s: 0.0,
            success_rate,
            mean_return,
            mean_length: 10.0,
        }
    }

    #[test]
    fn a_candidate_becomes_best_only_when_it_beats_the_best_so_far() {
        let dir = std::env::temp_dir().join(format!("shmrl-checkpointer-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut run = Map::new();
        run.insert("run_id".into(), "t".into());
        let mut keeper = Checkpointer::create(&dir, run).unwrap();
        let config: AlgorithmConfig = toml::from_str("name = \"td3\"\nactor_hidden = [4]").unwrap();
        let mut algorithm = build(&config, 3, 1, tch::Device::Cpu, 1);
        let best_json = || -> Value {
            serde_json::from_str(&std::fs::read_to_string(dir.join("best.json")).unwrap()).unwrap()
        };

        algorithm.set_updates(10);
        keeper.save_candidate(algorithm.as_ref(), 20).unwrap();
        assert!(dir.join("eval-10.safetensors").exists());
        assert!(keeper.record(point(10, 0.5, 1.0)).unwrap());
        assert!(!dir.join("eval-10.safetensors").exists());
        assert!(!dir.join("eval-10.json").exists());
        assert_eq!(best_json()["eval"]["updates"], 10);
        assert_eq!(best_json()["run_id"], "t");
        assert_eq!(best_json()["env_steps"], 20);

        // Same success, lower return: not better; the candidate goes, best stays.
        algorithm.set_updates(20);
        keeper.save_candidate(algorithm.as_ref(), 40).unwrap();
        assert!(!keeper.record(point(20, 0.5, 0.5)).unwrap());
        assert!(!dir.join("eval-20.json").exists());
        assert_eq!(best_json()["eval"]["updates"], 10);

        algorithm.set_updates(30);
        keeper.save_candidate(algorithm.as_ref(), 60).unwrap();
        assert!(keeper.record(point(30, 0.75, 0.0)).unwrap());
        assert_eq!(best_json()["eval"]["updates"], 30);
        assert_eq!(keeper.evals.len(), 3);
        assert_eq!(keeper.best.as_ref().unwrap().updates, 30);

        keeper.save_last(algorithm.as_ref(), 60).unwrap();
        let last: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("last.json")).unwrap()).unwrap();
        assert_eq!(last["eval"]["updates"], 30);
        assert_eq!(last["updates"], 30);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_resumed_checkpointer_keeps_the_best_to_beat_and_drops_unjudged_candidates() {
        let dir =
            std::env::temp_dir().join(format!("shmrl-checkpointer-resume-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let config: AlgorithmConfig = toml::from_str("name = \"td3\"\nactor_hidden = [4]").unwrap();
        let mut algorithm = build(&config, 3, 1, tch::Device::Cpu, 1);
        let mut first = Checkpointer::create(&dir, Map::new()).unwrap();
        algorithm.set_updates(10);
        first.save_candidate(algorithm.as_ref(), 20).unwrap();
        first.record(point(10, 0.5, 1.0)).unwrap();
        // the life dies while its next candidate is being evaluated
        algorithm.set_updates(20);
        first.save_candidate(algorithm.as_ref(), 40).unwrap();

        let mut next = Checkpointer::create(&dir, Map::new()).unwrap();
        next.resume().unwrap();
        assert_eq!(next.best, Some(point(10, 0.5, 1.0)));
        assert_eq!(next.evals.len(), 1);
        for file in [
            "eval-20.json",
            "eval-20.safetensors",
            "eval-20.optimizer.safetensors",
        ] {
            assert!(!dir.join(file).exists(), "{file} left behind");
        }
        // the next life's candidate must beat the first life's best
        algorithm.set_updates(30);
        next.save_candidate(algorithm.as_ref(), 60).unwrap();
        assert!(!next.record(point(30, 0.5, 0.5)).unwrap());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
