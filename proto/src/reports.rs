//! What each process writes into the run folder at exit (`actor-<i>.json`, `replay.json`,
//! `learner.json`), as one set of types for the writer and every reader: a report that lacks
//! a field is an error naming the file and the field, never a silent 0.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Debug, Default, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActorReport {
    pub id: usize,
    pub published_chunks: u64,
    pub published: u64,
    pub nan_chunks_injected: u64,
    /// Steps whose continuous action was clipped into the action box.
    pub clipped_actions: u64,
    pub env_steps: u64,
    pub episodes: u64,
    pub weight_version: u64,
    pub weight_updates: u64,
    /// Weight broadcasts refused: of another run or layout, and malformed (a length, a
    /// non-finite weight, or a payload that does not fit the layout).
    pub weights_refused_foreign: u64,
    pub weights_refused_malformed: u64,
    /// Whether the replay server confirmed every chunk before the actor exited.
    pub acknowledged: bool,
}

/// What the replay server took from one actor: the sums over its lives, then each life.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActorIngest {
    pub id: usize,
    pub received_chunks: u64,
    pub received: u64,
    pub refused_chunks: u64,
    pub refused: u64,
    pub gap_chunks: u64,
    pub gap_rows: u64,
    pub lives: Vec<LifeIngest>,
}

/// What the replay server took from one life of an actor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LifeIngest {
    pub life: u32,
    pub received_chunks: u64,
    pub received: u64,
    pub refused_chunks: u64,
    pub refused: u64,
    pub gap_chunks: u64,
    /// Rows of the chunks that never arrived, as the server counted them from sequence gaps.
    pub gap_rows: u64,
}

impl ActorIngest {
    /// Actor `id`'s line from its lives' counts.
    pub fn from_lives(id: usize, lives: Vec<LifeIngest>) -> ActorIngest {
        let sum = |f: fn(&LifeIngest) -> u64| lives.iter().map(f).sum();
        ActorIngest {
            id,
            received_chunks: sum(|l| l.received_chunks),
            received: sum(|l| l.received),
            refused_chunks: sum(|l| l.refused_chunks),
            refused: sum(|l| l.refused),
            gap_chunks: sum(|l| l.gap_chunks),
            gap_rows: sum(|l| l.gap_rows),
            lives,
        }
    }
}

/// Counts of priority entries (one per batch row) and of messages.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorityCounts {
    pub applied: u64,
    pub stale: u64,
    pub refused: u64,
    pub messages: u64,
    pub messages_refused: u64,
}

impl PriorityCounts {
    /// Entries received, whatever became of them.
    pub fn received(&self) -> u64 {
        self.applied + self.stale + self.refused
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServerReport {
    pub buffer_len: usize,
    pub capacity: usize,
    pub total_inserted: u64,
    pub batches_served: u64,
    pub refused_wrong_spec: u64,
    pub refused_requests: u64,
    /// "uniform" or "prioritized", and β of the next batch (prioritized only).
    pub sampler: String,
    pub beta: Option<f64>,
    /// Priority updates received from the learner (entries and messages); applied + stale +
    /// refused entries add up to what it sent.
    pub priority_updates: PriorityCounts,
    pub actors: Vec<ActorIngest>,
    /// The snapshot this server started from (a restart or a resumed run), if any.
    pub restored: Option<RestoredSnapshot>,
    pub snapshots: SnapshotCounts,
    /// Deterministic mode's consistent cuts (`replay/cut-<rows>.bin`).
    #[serde(default)]
    pub cuts: SnapshotCounts,
}

/// Where a run folder keeps the replay server's snapshot (see `shmrl_replay::snapshot`).
pub const REPLAY_SNAPSHOT: &str = "replay/snapshot.bin";

/// What a replay server took from the snapshot it started from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RestoredSnapshot {
    pub path: String,
    /// Rows put back into the buffer, and the insert count they continue.
    pub rows: u64,
    pub total_inserted: u64,
    pub batches_served: u64,
    pub file_bytes: u64,
    pub read_seconds: f64,
}

/// The snapshots a replay server wrote (periodic and at exit).
#[derive(Debug, Default, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SnapshotCounts {
    /// Where they go (empty: snapshots off, no run folder).
    pub path: String,
    pub written: u64,
    pub failed: u64,
    /// Periodic snapshots not taken because the previous one was still being written.
    pub skipped_busy: u64,
    pub last_rows: u64,
    pub last_bytes: u64,
    /// Longest time the serving loop stopped to copy the buffer for a snapshot (the encoding
    /// and the write run on a thread of their own), and the last write's own time.
    pub max_copy_ms: f64,
    pub last_write_seconds: f64,
}

/// One periodic greedy evaluation of the learner's policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalPoint {
    pub updates: u64,
    pub env_steps: u64,
    pub wall_s: f64,
    pub success_rate: f64,
    pub mean_return: f64,
    pub mean_length: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LearnerReport {
    pub updates: u64,
    pub env_steps: u64,
    pub train_seconds: f64,
    pub updates_per_second: f64,
    pub stop_reason: String,
    pub weight_version: u64,
    pub evals: Vec<EvalPoint>,
    pub best: Option<EvalPoint>,
    pub batches_refused: u64,
    /// Prioritized replay: priority entries (one per trained batch row) and messages sent, and
    /// whether the replay server had counted them all before the learner left.
    pub priority_updates_sent: u64,
    pub priority_messages_sent: u64,
    pub priorities_acknowledged: bool,
    /// Where the learner's loop spent its training seconds.
    pub loop_seconds: LoopSeconds,
    /// The learner's life (0 unless the launcher restarted it after a crash) and, for a later
    /// life, the update count of the checkpoint it resumed from (None: none was there yet).
    #[serde(default)]
    pub life: u32,
    #[serde(default)]
    pub resumed_from_updates: Option<u64>,
    /// The Linear arithmetic the updates used (`learner.precision`, `auto` resolved); reports
    /// written before it existed were fp32.
    #[serde(default)]
    pub precision: crate::config::Precision,
    /// The narrowest fp32 Linear layer oneDNN multiplied (`learner.fp32_matmul` resolved);
    /// absent: BLAS multiplied every one (and reports from before the option).
    #[serde(default)]
    pub fp32_onednn_min_width: Option<i64>,
}

/// The learner loop's wall time by part, in seconds; the parts add up to the loop's time.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoopSeconds {
    /// `Algorithm::update`: forward, backward and optimiser steps (the math).
    pub update: f64,
    /// Taking a batch that arrived and making its tensors; sending sample requests.
    pub batches: f64,
    /// After an update: priorities out, metrics, weight broadcasts, evaluation hand-off and
    /// checkpoints; collecting evaluation results.
    pub bookkeeping: f64,
    /// Replay counters, episodes and the status channel.
    pub telemetry: f64,
    /// Waiting with nothing to do: no batch had arrived (the samples-per-insert limit, or the
    /// replay server still drawing).
    pub waiting: f64,
}

impl LoopSeconds {
    pub fn total(&self) -> f64 {
        self.update + self.batches + self.bookkeeping + self.telemetry + self.waiting
    }

    /// The share of the loop's time outside the update's math (0 when nothing ran).
    pub fn outside_update_share(&self) -> f64 {
        let total = self.total();
        if total > 0.0 {
            1.0 - self.update / total
        } else {
            0.0
        }
    }
}

#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct ReportError {
    pub path: String,
    pub message: String,
}

/// Writes `report` as pretty JSON.
pub fn write<T: Serialize>(path: &Path, report: &T) -> Result<(), ReportError> {
    let fail = |message: String| ReportError {
        path: path.display().to_string(),
        message,
    };
    let text = serde_json::to_string_pretty(report).map_err(|e| fail(e.to_string()))?;
    std::fs::write(path, text).map_err(|e| fail(e.to_string()))
}

/// Reads a report; Ok(None) when the file does not exist (its process never got to write it).
pub fn read<T: DeserializeOwned>(path: &Path) -> Result<Option<T>, ReportError> {
    let fail = |message: String| ReportError {
        path: path.display().to_string(),
        message,
    };
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(fail(e.to_string())),
    };
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| fail(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_report_reads_back_as_written_and_a_missing_field_is_named() {
        let dir = std::env::temp_dir().join(format!("shmrl-reports-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("actor-0.json");
        let report = ActorReport {
            id: 0,
            published: 96,
            published_chunks: 3,
            acknowledged: true,
            ..Default::default()
        };
        write(&path, &report).unwrap();
        assert_eq!(read::<ActorReport>(&path).unwrap(), Some(report));
        assert_eq!(
            read::<ActorReport>(&dir.join("actor-9.json")).unwrap(),
            None
        );

        std::fs::write(&path, r#"{"id": 0, "published_chunks": 3}"#).unwrap();
        let err = read::<ActorReport>(&path).unwrap_err().to_string();
        assert!(
            err.contains("actor-0.json") && err.contains("missing field `published`"),
            "{err}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
