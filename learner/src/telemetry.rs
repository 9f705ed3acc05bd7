//! What the learner hears from and tells the rest of the run besides batches and weights: the
//! replay server's counters, the actors' finished episodes, and its own status for the
//! launcher's progress line.

use anyhow::{anyhow, Result};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use shmrl_proto::channels::{latest, Ipc, RunNode};
use shmrl_proto::wire::{EpisodeRecord, LearnerStatus, ReplayStats};
use std::time::{Duration, Instant};

pub struct Telemetry {
    status: Publisher<Ipc, LearnerStatus, ()>,
    episodes: Subscriber<Ipc, EpisodeRecord, ()>,
    replay_stats: Subscriber<Ipc, ReplayStats, ()>,
    last_status: Instant,
}

/// The evaluation figures the status carries (NaN before the first).
#[derive(Debug, Clone, Copy)]
pub struct EvalSummary {
    pub last_success: f64,
    pub last_return: f64,
    pub best_success: f64,
    pub best_return: f64,
    pub evals: u64,
}

impl Default for EvalSummary {
    fn default() -> Self {
        EvalSummary {
            last_success: f64::NAN,
            last_return: f64::NAN,
            best_success: f64::NAN,
            best_return: f64::NAN,
            evals: 0,
        }
    }
}

/// Priority entries the replay server has taken, whatever became of them.
pub fn priorities_received(s: &ReplayStats) -> u64 {
    s.priority_updates_applied + s.priority_updates_stale + s.priority_updates_refused
}

impl Telemetry {
    pub fn connect(node: &RunNode) -> Result<Telemetry> {
        Ok(Telemetry {
            status: node
                .learner_status()?
                .publisher_builder()
                .create()
                .map_err(|e| anyhow!("learner status publisher: {e:?}"))?,
            episodes: node
                .episodes()?
                .subscriber_builder()
                .create()
                .map_err(|e| anyhow!("episode subscriber: {e:?}"))?,
            replay_stats: node
                .replay_stats()?
                .subscriber_builder()
                .create()
                .map_err(|e| anyhow!("replay stats subscriber: {e:?}"))?,
            last_status: Instant::now(),
        })
    }

    /// The replay server's newest counters, if it published since the last call.
    pub fn replay_stats(&self) -> Option<ReplayStats> {
        latest(&self.replay_stats)
    }

    /// Every episode record that arrived since the last call.
    pub fn episodes(&self) -> impl Iterator<Item = EpisodeRecord> + '_ {
        std::iter::from_fn(|| match self.episodes.receive() {
            Ok(Some(sample)) => Some(*sample.payload()),
            _ => None,
        })
    }

    /// Publishes the status at most every 100 ms, and always when `finished`.
    pub fn publish_status(&mut self, mut status: LearnerStatus, eval: EvalSummary) {
        if status.finished == 0 && self.last_status.elapsed() < Duration::from_millis(100) {
            return;
        }
        status.last_eval_success = eval.last_success;
        status.last_eval_return = eval.last_return;
        status.best_eval_success = eval.best_success;
        status.best_eval_return = eval.best_return;
        status.evals = eval.evals;
        let _ = self.status.send_copy(status);
        self.last_status = Instant::now();
    }
}
