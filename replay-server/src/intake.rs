//! What flows into the replay server: transition chunks from each actor (checked by
//! [`Ingest`], stored in the [`Store`]) and |TD| priorities from the learner.

use crate::buffer::RingBuffer;
use crate::ingest::Ingest;
use crate::priorities::PriorityIngest;
use crate::sampler::Sampler;
use anyhow::{anyhow, Result};
use iceoryx2::port::subscriber::Subscriber;
use shmrl_proto::channels::{Ipc, RunNode, PRIORITY_QUEUE, TRANSITION_QUEUE};
use shmrl_proto::wire::{PrioritiesHeader, PriorityUpdate, TransitionHeader};

/// The rows and how they are drawn.
pub struct Store {
    pub buffer: RingBuffer,
    pub sampler: Box<dyn Sampler>,
}

impl Store {
    /// Stores whole rows, telling the sampler each slot they took.
    pub fn insert_rows(&mut self, rows: &[f32]) {
        let sampler = &mut self.sampler;
        self.buffer
            .insert_rows(rows, |slot| sampler.on_insert(slot));
    }
}

pub struct TransitionIntake {
    subscribers: Vec<Subscriber<Ipc, [f32], TransitionHeader>>,
    pub ingest: Ingest,
}

impl TransitionIntake {
    /// One subscriber per actor (see `RunNode::transitions`).
    pub fn connect(node: &RunNode, actors: usize, ingest: Ingest) -> Result<TransitionIntake> {
        let subscribers = (0..actors)
            .map(|actor| {
                node.transitions(actor)?
                    .subscriber_builder()
                    .buffer_size(TRANSITION_QUEUE)
                    .create()
                    .map_err(|e| anyhow!("transition subscriber of actor {actor}: {e:?}"))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(TransitionIntake {
            subscribers,
            ingest,
        })
    }

    /// Round-robin over the actors, at most `limit` chunks from each; returns chunks taken.
    pub fn drain(&mut self, store: &mut Store, limit: usize) -> Result<usize> {
        let row_len = store.buffer.row_len();
        let mut n = 0;
        for (actor, subscriber) in self.subscribers.iter().enumerate() {
            for _ in 0..limit {
                let Some(sample) = subscriber
                    .receive()
                    .map_err(|e| anyhow!("receiving transitions of actor {actor}: {e:?}"))?
                else {
                    break;
                };
                n += 1;
                let payload = sample.payload();
                // A refusal is logged and counted inside; nothing stored changes.
                if let Ok(accepted) = self.ingest.check(sample.user_header(), payload) {
                    for &r in &accepted.rows {
                        store.insert_rows(&payload[r * row_len..(r + 1) * row_len]);
                    }
                }
            }
        }
        Ok(n)
    }
}

pub struct PriorityIntake {
    subscriber: Subscriber<Ipc, [PriorityUpdate], PrioritiesHeader>,
    pub ingest: PriorityIngest,
}

impl PriorityIntake {
    pub fn connect(node: &RunNode, ingest: PriorityIngest) -> Result<PriorityIntake> {
        let subscriber = node
            .priorities()?
            .subscriber_builder()
            .buffer_size(PRIORITY_QUEUE)
            .create()
            .map_err(|e| anyhow!("priority subscriber: {e:?}"))?;
        Ok(PriorityIntake { subscriber, ingest })
    }

    /// Every queued priority message, applied in arrival order; returns messages taken.
    pub fn drain(&mut self, store: &mut Store) -> Result<usize> {
        let mut n = 0;
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| anyhow!("receiving priorities: {e:?}"))?
        {
            n += 1;
            // A refusal is logged and counted inside; nothing stored changes.
            let _ = self.ingest.apply(
                sample.user_header(),
                sample.payload(),
                &store.buffer,
                store.sampler.as_mut(),
            );
        }
        Ok(n)
    }
}
