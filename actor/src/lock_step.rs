//! The actor's side of deterministic mode (`run.deterministic`): before it steps the rows of
//! its next chunk, the replay server must have inserted its last chunk — which it does only
//! together with the same chunk of every other actor, in actor order — and the actor must hold
//! the weights of every update the rows inserted so far earn. No newer weights can exist at
//! that moment (the learner cannot update past them without this actor's next chunk), so every
//! chunk of every run with one seed is stepped with one exact policy.

use crate::variable_client::VariableClient;
use iceoryx2::port::subscriber::Subscriber;
use shmrl_proto::channels::{latest, Ipc, RunNode};
use shmrl_proto::rate::RateLimit;
use shmrl_proto::wire::ReplayStats;
use std::time::Duration;

pub struct LockStep {
    limit: RateLimit,
    actor: usize,
    life: u64,
    /// Chunks this actor had sent when it last held the weights they earn.
    synced_chunks: Option<u64>,
    /// Rows the replay server had inserted (and lost) once it took this actor's last chunk.
    inserted: Option<u64>,
    /// What it held before this life's first chunk (0, or a resumed run's cut).
    inserted_at_start: u64,
}

impl LockStep {
    /// `inserted_at_start`: the rows the replay server held when this life connected (no round
    /// goes in without this actor's chunk, so that is the last round's total).
    pub fn new(limit: RateLimit, actor: usize, life: u32, inserted_at_start: u64) -> LockStep {
        LockStep {
            limit,
            actor,
            life: u64::from(life),
            synced_chunks: None,
            inserted: None,
            inserted_at_start,
        }
    }

    /// Returns at once while no chunk was sent since the last round; otherwise waits for the
    /// round's insertion and its weights. False: the run stopped meanwhile.
    pub fn await_round(
        &mut self,
        node: &RunNode,
        published_chunks: u64,
        replay_stats: &Subscriber<Ipc, ReplayStats, ()>,
        variables: &mut VariableClient,
    ) -> bool {
        if self.synced_chunks == Some(published_chunks) {
            return true;
        }
        if published_chunks == 0 {
            self.inserted = Some(self.inserted_at_start);
        }
        loop {
            if self.inserted.is_none() {
                if let Some(s) = latest(replay_stats) {
                    let c = &s.actors[self.actor];
                    if c.life == self.life
                        && c.chunks + c.refused_chunks + c.gap_chunks >= published_chunks
                    {
                        self.inserted = Some(s.total_inserted + s.rows_lost);
                    }
                }
            }
            variables.poll();
            if let Some(inserted) = self.inserted {
                let earned = self.limit.updates_earned(inserted);
                if variables.policy().is_some() && variables.learner_step >= earned {
                    self.synced_chunks = Some(published_chunks);
                    self.inserted = None;
                    return true;
                }
            }
            if !node.wait(Duration::from_micros(50)) {
                return false;
            }
        }
    }
}
