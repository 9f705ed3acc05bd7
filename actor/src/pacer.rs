//! The actor's rate limit: its fleet may not step more than `actors.max_steps_ahead` beyond
//! what the learner's updates have consumed ([`RateLimit`]).

use anyhow::{anyhow, Result};
use iceoryx2::port::subscriber::Subscriber;
use shmrl_proto::channels::{latest, Ipc, RunNode};
use shmrl_proto::rate::RateLimit;
use shmrl_proto::wire::{LearnerStatus, ReplayStats};

pub struct Pacer {
    limit: RateLimit,
    actors: u64,
    learner_status: Subscriber<Ipc, LearnerStatus, ()>,
    replay_stats: Subscriber<Ipc, ReplayStats, ()>,
    learner_updates: u64,
    fleet_inserted: u64,
}

impl Pacer {
    pub fn connect(node: &RunNode, limit: RateLimit, actors: usize) -> Result<Pacer> {
        Ok(Pacer {
            limit,
            actors: actors as u64,
            learner_status: node
                .learner_status()?
                .subscriber_builder()
                .create()
                .map_err(|e| anyhow!("learner status subscriber: {e:?}"))?,
            replay_stats: node
                .replay_stats()?
                .subscriber_builder()
                .create()
                .map_err(|e| anyhow!("replay stats subscriber: {e:?}"))?,
            learner_updates: 0,
            fleet_inserted: 0,
        })
    }

    /// The replay server's statistics channel (also the publisher's handshake and receipt).
    pub fn replay_stats(&self) -> &Subscriber<Ipc, ReplayStats, ()> {
        &self.replay_stats
    }

    /// Takes the newest learner and replay counters.
    pub fn poll(&mut self) {
        if let Some(s) = latest(&self.learner_status) {
            self.learner_updates = s.updates;
        }
        if let Some(s) = latest(&self.replay_stats) {
            self.fleet_inserted = s.total_inserted;
        }
    }

    pub fn set_fleet_inserted(&mut self, inserted: u64) {
        self.fleet_inserted = inserted;
    }

    /// Whether to wait, with this actor having published `published` rows. The replay
    /// statistics lag behind; this actor's own count times the fleet size is exact for its
    /// share and reacts at once.
    pub fn must_wait(&self, published: u64) -> bool {
        let fleet = self.fleet_inserted.max(published * self.actors);
        self.limit.fleet_must_wait(fleet, self.learner_updates)
    }
}
