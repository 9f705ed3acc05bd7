//! Rows to the replay server: the handshake before the first chunk, chunks under per-life
//! sequence numbers (each counted in the life's ledger before it leaves), and the wait for the
//! server's count at the end. The actor and the publishing benchmark both go through it.

use anyhow::{anyhow, bail, Result};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shmrl_proto::channels::{latest, Ipc, RunNode, SliceService};
use shmrl_proto::ledger::LedgerWriter;
use shmrl_proto::spec::spec_text_str;
use shmrl_proto::wire::{ReplayStats, RowLayout, TransitionHeader};
use shmrl_proto::RunSpec;
use std::time::{Duration, Instant};

/// How long [`TransitionPublisher::await_acknowledgement`] waits for the count before it sends
/// the chunk without rows: a live server counts a chunk within a few milliseconds.
const MARKER_AFTER: Duration = Duration::from_millis(250);

pub struct TransitionPublisher {
    service: SliceService<TransitionHeader>,
    publisher: Publisher<Ipc, [f32], TransitionHeader>,
    header: TransitionHeader,
    row_len: usize,
    actor: usize,
    life: u32,
    /// Where each chunk is counted before it is sent (None: not counted outside the process).
    ledger: Option<LedgerWriter>,
    /// Chunks and rows sent so far; the next chunk's sequence number is `published_chunks`.
    pub published_chunks: u64,
    pub published: u64,
}

impl TransitionPublisher {
    /// `max_rows`: the most rows one chunk will hold; `life`: which life of the actor this is.
    pub fn connect(
        node: &RunNode,
        actor: usize,
        life: u32,
        ledger: Option<LedgerWriter>,
        spec: &RunSpec,
        rows: RowLayout,
        max_rows: usize,
    ) -> Result<TransitionPublisher> {
        let service = node.transitions(actor)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(max_rows * rows.row_len())
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(|e| anyhow!("transition publisher: {e:?}"))?;
        Ok(TransitionPublisher {
            service,
            publisher,
            header: TransitionHeader {
                spec_hash: spec.hash(),
                actor_id: actor as u32,
                count: 0,
                sequence: 0,
                obs_dim: rows.obs_dim as u32,
                action_dim: rows.action_dim as u32,
                life,
                _pad: 0,
                rows_before: 0,
            },
            row_len: rows.row_len(),
            actor,
            life,
            ledger,
            published_chunks: 0,
            published: 0,
        })
    }

    /// A chunk sent before the replay server subscribes is lost silently: waits (up to 60 s)
    /// for its statistics, refuses a server of another run spec, then waits for its
    /// subscription. None if a termination signal came first.
    pub fn await_replay_server(
        &self,
        node: &RunNode,
        replay_stats: &Subscriber<Ipc, ReplayStats, ()>,
        spec: &RunSpec,
    ) -> Result<Option<ReplayStats>> {
        let waited = Instant::now();
        let stats = loop {
            if let Some(s) = latest(replay_stats) {
                break s;
            }
            if !node.wait(Duration::from_millis(2)) {
                return Ok(None);
            }
            if waited.elapsed() > Duration::from_secs(60) {
                bail!(
                    "no replay server answered on run {:?} within 60 s",
                    node.run_id
                );
            }
        };
        if stats.spec_hash != spec.hash() {
            bail!(
                "run spec mismatch: this actor has {}; the replay server has {}",
                spec.describe(),
                spec_text_str(&stats.spec_text)
            );
        }
        while self.service.dynamic_config().number_of_subscribers() == 0 {
            if !node.wait(Duration::from_millis(1)) {
                return Ok(None);
            }
        }
        Ok(Some(stats))
    }

    /// Sends `rows` (whole rows; nothing when empty) as the next chunk.
    pub fn send(&mut self, rows: &[f32]) -> Result<()> {
        if rows.is_empty() {
            return Ok(());
        }
        self.publish(rows)
    }

    /// `rows` as the next chunk, also when there are none (see [`Self::await_acknowledgement`]).
    fn publish(&mut self, rows: &[f32]) -> Result<()> {
        debug_assert_eq!(rows.len() % self.row_len, 0);
        let count = rows.len() / self.row_len;
        let header = TransitionHeader {
            count: count as u32,
            sequence: self.published_chunks,
            rows_before: self.published,
            ..self.header
        };
        // Counted before it leaves: a process killed from here on leaves the chunk counted as
        // published and, if it never arrives, as lost.
        if let Some(ledger) = &self.ledger {
            ledger.count_chunk(count as u64);
        }
        // A signal arriving while a send waits on a full queue (back-pressure) returns without
        // delivering: send the chunk again under the same sequence number.
        let mut attempt = 0;
        loop {
            let mut sample = self
                .publisher
                .loan_slice_uninit(rows.len())
                .map_err(|e| anyhow!("loaning a transition chunk: {e:?}"))?;
            *sample.user_header_mut() = header;
            match sample.write_from_slice(rows).send() {
                Ok(_) => break,
                Err(e) if attempt < 100 => {
                    attempt += 1;
                    tracing::debug!("resending chunk {} after {e:?}", header.sequence);
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(e) => bail!("sending transition chunk {}: {e:?}", header.sequence),
            }
        }
        self.published_chunks += 1;
        self.published += count as u64;
        Ok(())
    }

    pub fn ledger(&self) -> Option<&LedgerWriter> {
        self.ledger.as_ref()
    }

    /// A publisher that goes away discards what its subscriber has not taken yet: waits until
    /// the replay server has counted every chunk sent (received, refused, or known lost in a
    /// sequence gap), up to `patience`.
    ///
    /// A replay server restarted after its predecessor was killed learns of lost chunks from
    /// the sequence gap before the next chunk it receives; chunks sent while no server
    /// listened, the last ones included, leave it no next chunk. So when the count lags for
    /// [`MARKER_AFTER`] while a server listens, one chunk without rows follows: it carries the
    /// next sequence number and the rows sent before it, which is all the gap count needs.
    pub fn await_acknowledgement(
        &mut self,
        replay_stats: &Subscriber<Ipc, ReplayStats, ()>,
        patience: Duration,
    ) -> bool {
        let started = Instant::now();
        let deadline = started + patience;
        let mut marker_sent = false;
        while Instant::now() < deadline {
            if let Some(s) = latest(replay_stats) {
                let c = &s.actors[self.actor];
                if c.life == u64::from(self.life)
                    && c.chunks + c.refused_chunks + c.gap_chunks >= self.published_chunks
                {
                    return true;
                }
            }
            let listened = self.service.dynamic_config().number_of_subscribers() > 0;
            if !marker_sent && listened && started.elapsed() >= MARKER_AFTER {
                marker_sent = true;
                if let Err(e) = self.publish(&[]) {
                    tracing::warn!("actor {}: the chunk without rows: {e:#}", self.actor);
                }
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        tracing::warn!(
            "actor {}: the replay server did not confirm all {} chunks within {patience:?}",
            self.actor,
            self.published_chunks
        );
        false
    }
}
