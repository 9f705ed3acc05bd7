//! The statistics channels a launcher reads: the replay server's (readiness, rows counted),
//! the learner's status (progress, its final status) and the episode stream.

use crate::progress::Progress;
use anyhow::{anyhow, Result};
use iceoryx2::port::subscriber::Subscriber;
use shmrl_proto::channels::{latest, Ipc, RunNode};
use shmrl_proto::wire::{EpisodeRecord, LearnerStatus, ReplayStats};

/// The channels the launcher watches: readiness, progress and the episode stream.
pub(crate) struct Watch {
    pub(crate) node: RunNode,
    pub(crate) replay_stats: Subscriber<Ipc, ReplayStats, ()>,
    pub(crate) learner_status: Subscriber<Ipc, LearnerStatus, ()>,
    episodes: Subscriber<Ipc, EpisodeRecord, ()>,
}

impl Watch {
    /// The channels of run `run_id`, watched by a node named `who`.
    pub(crate) fn connect(run_id: &str, who: &str) -> Result<Watch> {
        let node = RunNode::create(run_id, who)?;
        let replay_stats = node
            .replay_stats()?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("replay stats subscriber: {e:?}"))?;
        let learner_status = node
            .learner_status()?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("learner status subscriber: {e:?}"))?;
        let episodes = node
            .episodes()?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("episode subscriber: {e:?}"))?;
        Ok(Watch {
            node,
            replay_stats,
            learner_status,
            episodes,
        })
    }

    /// Hands what arrived to the progress line.
    pub(crate) fn report_to(&self, progress: &mut Progress) {
        while let Ok(Some(ep)) = self.episodes.receive() {
            progress.episode(ep.payload());
        }
        if let Some(s) = latest(&self.replay_stats) {
            progress.replay(&s);
        }
        if let Some(s) = latest(&self.learner_status) {
            progress.learner(&s);
        }
        progress.tick();
    }
}
