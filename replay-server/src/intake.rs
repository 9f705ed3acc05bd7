//! What flows into the replay server: transition chunks from each actor (checked by
//! [`Ingest`], stored in the [`Store`]) and |TD| priorities from the learner.

use crate::buffer::RingBuffer;
use crate::ingest::Ingest;
use crate::priorities::PriorityIngest;
use crate::sampler::Sampler;
use anyhow::{anyhow, Result};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::sample::Sample;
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
    /// Deterministic mode: chunks go in by rounds, not as they arrive.
    pub rounds: Option<Rounds>,
}

type Chunk = Sample<Ipc, [f32], TransitionHeader>;

/// Deterministic mode's order of insertion: round r is the r-th chunk of every actor still
/// stepping, inserted together in actor order once all of them arrived, so the buffer's rows
/// and the moments batches are drawn between (see `BatchService::limit`) do not depend on
/// which process the machine ran first. An actor leaves the rounds once the rows it takes in
/// all (`Topology::actor_steps_taken`) are in.
///
/// Every `cut_every` rows the rounds also stop at a **consistent cut**: once the round after the
/// one that crossed the mark is complete — so every batch the rows before it earn has been
/// served and trained on, and no actor has stepped past it — the server snapshots itself before
/// inserting that round. A killed run resumes from such a cut byte for byte.
pub struct Rounds {
    held: Vec<Option<Chunk>>,
    /// Each actor's rows taken in, every life and session counted.
    pub rows_taken: Vec<u64>,
    rows_planned: Vec<u64>,
    pub completed: u64,
    cut_every: u64,
    next_cut: u64,
    /// A complete round waits while the server takes the cut at these inserted rows.
    pub cut_due: Option<u64>,
}

impl Rounds {
    pub fn new(rows_planned: Vec<u64>, cut_every: u64) -> Rounds {
        Rounds {
            held: rows_planned.iter().map(|_| None).collect(),
            rows_taken: vec![0; rows_planned.len()],
            rows_planned,
            completed: 0,
            cut_every,
            next_cut: cut_every,
            cut_due: None,
        }
    }

    /// Goes on from a cut taken at `inserted` rows, each actor having sent `rows_taken`.
    pub fn restore(&mut self, inserted: u64, rows_taken: Vec<u64>) {
        self.rows_taken = rows_taken;
        self.cut_taken(inserted);
    }

    /// The cut at `inserted` rows is captured: the held round may go in.
    pub fn cut_taken(&mut self, inserted: u64) {
        self.cut_due = None;
        if let Some(cuts_so_far) = inserted.checked_div(self.cut_every) {
            self.next_cut = (cuts_so_far + 1) * self.cut_every;
        }
    }

    fn stepping(&self, actor: usize) -> bool {
        self.rows_taken[actor] < self.rows_planned[actor]
    }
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
            rounds: None,
        })
    }

    /// Checks one chunk and stores the rows it passes, each run of consecutive good rows in
    /// one copy (a whole chunk, unless a row was refused).
    fn take(ingest: &mut Ingest, store: &mut Store, chunk: &Chunk) {
        let row_len = store.buffer.row_len();
        let payload = chunk.payload();
        // A refusal is logged and counted inside; nothing stored changes.
        if let Ok(accepted) = ingest.check(chunk.user_header(), payload) {
            for (first, end) in consecutive_runs(&accepted.rows) {
                store.insert_rows(&payload[first * row_len..end * row_len]);
            }
        }
    }

    /// Whole rounds (deterministic mode); with `closing`, also what is held of an unfinished
    /// one, in actor order, so that every chunk sent is counted before the server exits.
    fn drain_rounds(&mut self, store: &mut Store, closing: bool) -> Result<usize> {
        let Some(rounds) = &mut self.rounds else {
            return Ok(0);
        };
        if rounds.cut_due.is_some() && !closing {
            return Ok(0);
        }
        let mut n = 0;
        loop {
            for (actor, subscriber) in self.subscribers.iter().enumerate() {
                if rounds.held[actor].is_none() && (rounds.stepping(actor) || closing) {
                    rounds.held[actor] = subscriber
                        .receive()
                        .map_err(|e| anyhow!("receiving transitions of actor {actor}: {e:?}"))?;
                }
            }
            let incomplete = (0..rounds.held.len())
                .any(|actor| rounds.stepping(actor) && rounds.held[actor].is_none());
            if rounds.held.iter().all(Option::is_none) || (incomplete && !closing) {
                return Ok(n);
            }
            let inserted = store.buffer.total_inserted();
            if !incomplete && !closing && rounds.cut_every > 0 && inserted >= rounds.next_cut {
                rounds.cut_due = Some(inserted);
                return Ok(n);
            }
            for actor in 0..rounds.held.len() {
                if let Some(chunk) = rounds.held[actor].take() {
                    rounds.rows_taken[actor] += u64::from(chunk.user_header().count);
                    Self::take(&mut self.ingest, store, &chunk);
                    n += 1;
                }
            }
            if !incomplete {
                rounds.completed += 1;
            }
        }
    }

    /// Round-robin over the actors, at most `limit` chunks from each (`usize::MAX`: the
    /// server is closing); by whole rounds in deterministic mode. Returns chunks taken.
    pub fn drain(&mut self, store: &mut Store, limit: usize) -> Result<usize> {
        if self.rounds.is_some() {
            return self.drain_rounds(store, limit == usize::MAX);
        }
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
                Self::take(&mut self.ingest, store, &sample);
            }
        }
        Ok(n)
    }
}

/// `[first, end)` for each run of consecutive indices in ascending `rows` (no allocation: it
/// runs for every chunk).
fn consecutive_runs(rows: &[usize]) -> impl Iterator<Item = (usize, usize)> + '_ {
    rows.chunk_by(|a, b| *b == a + 1)
        .map(|run| (run[0], run[run.len() - 1] + 1))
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

#[cfg(test)]
mod tests {
    use super::consecutive_runs;

    #[test]
    fn good_rows_are_copied_in_consecutive_runs() {
        let runs = |rows: &[usize]| consecutive_runs(rows).collect::<Vec<_>>();
        assert_eq!(runs(&[0, 1, 2, 3]), [(0, 4)]);
        assert_eq!(runs(&[0, 1, 3, 4, 6]), [(0, 2), (3, 5), (6, 7)]);
        assert_eq!(runs(&[2]), [(2, 3)]);
        assert!(runs(&[]).is_empty());
    }
}
