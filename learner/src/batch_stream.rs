//! The learner's side of sampling: keeps sample requests in flight up to what the
//! samples-per-insert limit allows, and turns each batch that arrives into tensors. Requests a
//! replay server took with it when it died are given up after [`REQUEST_PATIENCE`] and sent
//! again, so the learner resumes sampling from the restarted server; an answer to a request
//! given up that still arrives is dropped.

use crate::batch::Batch;
use anyhow::{anyhow, bail, Result};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shmrl_proto::channels::{Ipc, RunNode};
use shmrl_proto::wire::{
    batch_payload_len, read_sampled_slots, BatchHeader, RowLayout, SampleRequest, SampledSlot,
};
use std::time::{Duration, Instant};

/// How long requests may go unanswered before they count as lost with their server. A live
/// server answers in milliseconds once it holds a batch's worth of rows.
pub const REQUEST_PATIENCE: Duration = Duration::from_secs(2);

/// One batch ready for an update.
pub struct ReceivedBatch {
    pub batch: Batch,
    pub request_id: u64,
    /// The replay server's insert count when it drew the batch, and the rows it knows were
    /// lost.
    pub total_inserted: u64,
    pub rows_lost: u64,
    /// Deterministic mode: the newest consistent cut the server took before drawing it.
    pub cut_rows: u64,
    /// Where each row lives in the buffer (prioritized replay only: its priorities go back).
    pub sampled: Option<Vec<SampledSlot>>,
}

pub struct BatchStream {
    requests: Publisher<Ipc, SampleRequest, ()>,
    batches: Subscriber<Ipc, [f32], BatchHeader>,
    spec_hash: u64,
    layout: RowLayout,
    batch_size: usize,
    max_in_flight: usize,
    device: tch::Device,
    keep_slots: bool,
    in_flight: usize,
    next_request: u64,
    /// Answers to requests below this id were given up on.
    given_up_below: u64,
    last_answer: Instant,
    /// Batches whose header or length did not match this run.
    pub refused: u64,
    /// Times the requests in flight were given up, and late answers to them dropped.
    pub requests_given_up: u64,
    pub late_answers: u64,
}

pub struct BatchStreamConfig {
    pub spec_hash: u64,
    pub layout: RowLayout,
    pub batch_size: usize,
    pub max_in_flight: usize,
    pub device: tch::Device,
    /// Read each row's buffer slot (the sampled-slot tail) for priority updates.
    pub keep_slots: bool,
}

impl BatchStream {
    /// Connects and waits (up to 60 s) until the replay server listens: a request sent before
    /// that is lost.
    pub fn connect(node: &RunNode, config: BatchStreamConfig) -> Result<BatchStream> {
        let request_service = node.sample_requests()?;
        let requests = request_service
            .publisher_builder()
            .create()
            .map_err(|e| anyhow!("sample request publisher: {e:?}"))?;
        let batches = node
            .batches()?
            .subscriber_builder()
            .buffer_size(32)
            .create()
            .map_err(|e| anyhow!("batch subscriber: {e:?}"))?;
        let waited = Instant::now();
        while request_service.dynamic_config().number_of_subscribers() == 0 {
            if !node.wait(Duration::from_millis(2)) {
                bail!(
                    "stopped before the replay server of run {:?} appeared",
                    node.run_id
                );
            }
            if waited.elapsed() > Duration::from_secs(60) {
                bail!("no replay server on run {:?} within 60 s", node.run_id);
            }
        }
        Ok(BatchStream {
            requests,
            batches,
            spec_hash: config.spec_hash,
            layout: config.layout,
            batch_size: config.batch_size,
            max_in_flight: config.max_in_flight,
            device: config.device,
            keep_slots: config.keep_slots,
            in_flight: 0,
            next_request: 0,
            given_up_below: 0,
            last_answer: Instant::now(),
            refused: 0,
            requests_given_up: 0,
            late_answers: 0,
        })
    }

    /// Sends requests until `max_in_flight` are out or `updates` plus those in flight reach
    /// `allowed` (the updates the inserted rows have earned).
    pub fn request_up_to(&mut self, updates: u64, allowed: u64) -> Result<()> {
        if self.in_flight > 0 && self.last_answer.elapsed() > REQUEST_PATIENCE {
            tracing::warn!(
                "{} sample requests unanswered for {REQUEST_PATIENCE:?}: giving them up and \
                 asking again (a restarted replay server?)",
                self.in_flight
            );
            self.given_up_below = self.next_request;
            self.in_flight = 0;
            self.requests_given_up += 1;
        }
        if self.in_flight == 0 {
            // Nothing outstanding: the patience counts from the next request.
            self.last_answer = Instant::now();
        }
        while self.in_flight < self.max_in_flight && updates + (self.in_flight as u64) < allowed {
            self.requests
                .send_copy(SampleRequest {
                    spec_hash: self.spec_hash,
                    request_id: self.next_request,
                    batch_size: self.batch_size as u32,
                    _pad: 0,
                })
                .map_err(|e| anyhow!("sending a sample request: {e:?}"))?;
            self.next_request += 1;
            self.in_flight += 1;
        }
        Ok(())
    }

    /// The next batch that arrived, if any; a batch that does not fit this run is counted in
    /// `refused`, logged and skipped.
    pub fn receive(&mut self) -> Result<Option<ReceivedBatch>> {
        while let Some(sample) = self
            .batches
            .receive()
            .map_err(|e| anyhow!("receiving a batch: {e:?}"))?
        {
            let header = *sample.user_header();
            if header.request_id < self.given_up_below {
                self.late_answers += 1;
                continue;
            }
            self.in_flight = self.in_flight.saturating_sub(1);
            self.last_answer = Instant::now();
            let count = header.count as usize;
            let row_len = self.layout.row_len();
            let expected_len = batch_payload_len(count, row_len);
            if header.spec_hash != self.spec_hash
                || header.obs_dim as usize != self.layout.obs_dim
                || header.action_dim as usize != self.layout.action_dim
                || sample.payload().len() != expected_len
            {
                self.refused += 1;
                tracing::warn!(
                    "refused batch {}: spec {:#x} dims {}x{} len {}, expected spec {:#x} dims {}x{} len {expected_len}",
                    header.request_id, header.spec_hash, header.obs_dim, header.action_dim,
                    sample.payload().len(), self.spec_hash, self.layout.obs_dim,
                    self.layout.action_dim
                );
                continue;
            }
            let payload = sample.payload();
            let batch = Batch::from_flat(
                &payload[..count * (row_len + 1)],
                count,
                self.layout.obs_dim,
                self.layout.action_dim,
                self.device,
            );
            let sampled = self
                .keep_slots
                .then(|| read_sampled_slots(payload, count, row_len));
            return Ok(Some(ReceivedBatch {
                batch,
                request_id: header.request_id,
                total_inserted: header.total_inserted,
                rows_lost: header.rows_lost,
                cut_rows: header.cut_rows,
                sampled,
            }));
        }
        Ok(None)
    }
}
