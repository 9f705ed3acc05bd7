//! Sample requests in, batches out: requests queue until the buffer holds a batch's worth;
//! a request of another run or an out-of-range size is refused and counted.

use crate::intake::Store;
use anyhow::{anyhow, Result};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shmrl_proto::channels::{Ipc, RunNode};
use shmrl_proto::rate::RateLimit;
use shmrl_proto::wire::{batch_payload_len, BatchHeader, RowLayout, SampleRequest};
use std::collections::VecDeque;

pub struct BatchService {
    requests: Subscriber<Ipc, SampleRequest, ()>,
    batches: Publisher<Ipc, [f32], BatchHeader>,
    spec_hash: u64,
    rows: RowLayout,
    max_batch: usize,
    pending: VecDeque<SampleRequest>,
    slots: Vec<usize>,
    weights: Vec<f32>,
    pub refused_requests: u64,
    pub batches_served: u64,
    /// Deterministic mode: never more batches than the rows inserted so far earn, so that each
    /// batch is drawn between the same two rounds in every run.
    pub limit: Option<RateLimit>,
    /// Deterministic mode: the inserted rows of the newest consistent cut (in every header).
    pub cut_rows: u64,
}

impl BatchService {
    pub fn connect(
        node: &RunNode,
        spec_hash: u64,
        rows: RowLayout,
        max_batch: usize,
    ) -> Result<BatchService> {
        let requests = node
            .sample_requests()?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("sample request subscriber: {e:?}"))?;
        let batches = node
            .batches()?
            .publisher_builder()
            .initial_max_slice_len(batch_payload_len(max_batch, rows.row_len()))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(|e| anyhow!("batch publisher: {e:?}"))?;
        Ok(BatchService {
            requests,
            batches,
            spec_hash,
            rows,
            max_batch,
            pending: VecDeque::new(),
            slots: Vec::with_capacity(max_batch),
            weights: Vec::with_capacity(max_batch),
            refused_requests: 0,
            batches_served: 0,
            limit: None,
            cut_rows: 0,
        })
    }

    /// Queues every request that arrived.
    pub fn take_requests(&mut self) -> Result<()> {
        while let Some(req) = self
            .requests
            .receive()
            .map_err(|e| anyhow!("receiving sample requests: {e:?}"))?
        {
            let req = *req.payload();
            let size = req.batch_size as usize;
            if req.spec_hash != self.spec_hash || size == 0 || size > self.max_batch {
                self.refused_requests += 1;
                tracing::warn!(
                    "refused sample request {}: spec hash {:#x} (expected {:#x}), batch {} (expected 1..={})",
                    req.request_id, req.spec_hash, self.spec_hash, req.batch_size, self.max_batch
                );
                continue;
            }
            self.pending.push_back(req);
        }
        Ok(())
    }

    /// Answers queued requests in order while the buffer holds enough rows; returns batches sent.
    /// Answers the pending requests the buffer can fill; `rows_lost` goes into each header.
    pub fn serve(&mut self, store: &mut Store, rows_lost: u64) -> Result<usize> {
        let row_len = self.rows.row_len();
        let mut served = 0;
        while let Some(req) = self.pending.front().copied() {
            let count = req.batch_size as usize;
            let buffer = &store.buffer;
            if buffer.len() < count {
                break;
            }
            if let Some(limit) = &self.limit {
                if self.batches_served >= limit.updates_earned(buffer.total_inserted() + rows_lost)
                {
                    break;
                }
            }
            self.pending.pop_front();
            store
                .sampler
                .sample(buffer.len(), count, &mut self.slots, &mut self.weights);
            let mut sample = self
                .batches
                .loan_slice_uninit(batch_payload_len(count, row_len))
                .map_err(|e| anyhow!("loaning a batch: {e:?}"))?;
            *sample.user_header_mut() = BatchHeader {
                spec_hash: self.spec_hash,
                request_id: req.request_id,
                count: count as u32,
                obs_dim: self.rows.obs_dim as u32,
                action_dim: self.rows.action_dim as u32,
                _pad: 0,
                buffer_len: buffer.len() as u64,
                total_inserted: buffer.total_inserted(),
                rows_lost,
                cut_rows: self.cut_rows,
            };
            buffer.write_batch(&self.slots, &self.weights, sample.payload_mut());
            // SAFETY: write_batch writes every element of the slice (it checks the length).
            let sample = unsafe { sample.assume_init() };
            sample
                .send()
                .map_err(|e| anyhow!("sending a batch: {e:?}"))?;
            self.batches_served += 1;
            served += 1;
        }
        Ok(served)
    }
}
