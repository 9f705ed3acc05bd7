//! What a resumed run continues from: the earlier sessions its folder holds — each actor's
//! lives (their ledgers, and how each ended), the learner's lives, the replay snapshot, and a
//! line per earlier session from its `summary.json`.

use anyhow::{Context, Result};
use serde_json::{json, Value};
use shmrl_proto::cuts;
use shmrl_proto::ledger::read_lives;
use shmrl_proto::reports::{self, LearnerReport, REPLAY_SNAPSHOT};
use std::path::{Path, PathBuf};

const EARLIER: &str = "ended in an earlier session";

#[derive(Debug, Default)]
pub struct EarlierSessions {
    /// Per actor: how each life of the earlier sessions ended (its next life is the length).
    pub actor_lives_ended: Vec<Vec<String>>,
    /// How each earlier learner life ended; a resumed learner's life is at least 1, so that it
    /// starts from `checkpoints/last`.
    pub learner_lives_ended: Vec<String>,
    /// The replay snapshot to start from, if one was written.
    pub snapshot: Option<PathBuf>,
    /// A deterministic run's consistent cut (its inserted rows): the replay server starts from
    /// its side of it, the learner from its own (`--resume-cut`), the actors step back to it.
    pub cut: Option<u64>,
    /// One line per earlier session (its wall time, stop reason, steps and updates).
    pub sessions: Vec<Value>,
}

impl EarlierSessions {
    /// The earlier sessions of the run in `dir`, for a topology of `actors` actors.
    pub fn read(dir: &Path, actors: usize) -> Result<EarlierSessions> {
        let summary: Option<Value> = std::fs::read_to_string(dir.join("summary.json"))
            .ok()
            .map(|text| serde_json::from_str(&text))
            .transpose()
            .with_context(|| format!("{}", dir.join("summary.json").display()))?;
        let ended_in_summary = |actor: usize, life: usize| -> Option<String> {
            let lives = summary.as_ref()?["actors"].get(actor)?["lives"].as_array()?;
            let line = lives
                .iter()
                .find(|l| l["life"].as_u64() == Some(life as u64))?;
            line["ended"].as_str().map(String::from)
        };
        let mut actor_lives_ended: Vec<Vec<String>> = Vec::new();
        for actor in 0..actors {
            let lives = read_lives(dir, actor)?.len();
            actor_lives_ended.push(
                (0..lives)
                    .map(|life| ended_in_summary(actor, life).unwrap_or_else(|| EARLIER.into()))
                    .collect(),
            );
        }
        let learner: Option<LearnerReport> = reports::read(&dir.join("learner.json"))?;
        let learner_reported = learner.is_some();
        let mut learner_lives_ended: Vec<String> = summary
            .as_ref()
            .and_then(|s| s["learner_lives_ended"].as_array().cloned())
            .unwrap_or_default()
            .iter()
            .map(|v| v.as_str().unwrap_or(EARLIER).to_string())
            .collect();
        let learner_lives = learner.map_or(0, |l| l.life as usize + 1).max(1);
        learner_lives_ended.resize(learner_lives.max(learner_lives_ended.len()), EARLIER.into());
        let snapshot = Some(dir.join(REPLAY_SNAPSHOT)).filter(|p| p.exists());
        let mut sessions: Vec<Value> = summary
            .as_ref()
            .and_then(|s| s["sessions"].as_array().cloned())
            .unwrap_or_default();
        match &summary {
            // The summary's own session is its last line already when it was resumed itself.
            Some(s) if sessions.is_empty() => sessions.push(session_line(s)),
            Some(_) => {}
            // A session whose launcher was killed writes no summary, but its processes left
            // their ledgers (or a learner report): it still counts as a session.
            None if actor_lives_ended.iter().any(|l| !l.is_empty()) || learner_reported => {
                sessions.push(json!({ "stop_reason": "ended without a summary (killed)" }))
            }
            None => {}
        }
        Ok(EarlierSessions {
            actor_lives_ended,
            learner_lives_ended,
            snapshot,
            cut: None,
            sessions,
        })
    }

    /// A deterministic run goes on from the newest cut both the replay server and the learner
    /// completed, not from the latest snapshot and checkpoint (which need not be of one moment).
    pub fn from_cut(&mut self, dir: &Path) -> Result<()> {
        let rows = cuts::latest_common(dir).map_err(anyhow::Error::msg)?;
        self.snapshot = Some(cuts::replay_cut_path(dir, rows));
        self.cut = Some(rows);
        Ok(())
    }

    pub fn actor(&self, index: usize) -> Vec<String> {
        self.actor_lives_ended
            .get(index)
            .cloned()
            .unwrap_or_default()
    }
}

/// One session in brief, from its summary.
pub fn session_line(summary: &Value) -> Value {
    json!({
        "wall_seconds": summary["wall_seconds"],
        "stop_reason": summary["stop_reason"],
        "env_steps": summary["env_steps"],
        "learner_updates": summary["learner_updates"],
    })
}
