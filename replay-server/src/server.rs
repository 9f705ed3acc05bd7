//! The replay-server process loop: ingest chunks, apply priority updates, answer sample
//! requests, publish statistics.

use crate::buffer::RingBuffer;
use crate::ingest::Ingest;
use crate::priorities::{PriorityCounts, PriorityIngest};
use crate::sampler::Sampler;
use anyhow::{anyhow, Context, Result};
use iceoryx2::prelude::*;
use rand::SeedableRng;
use serde::Serialize;
use shmrl_proto::channels::RunNode;
use shmrl_proto::spec::{derive_seed, spec_text};
use shmrl_proto::wire::{
    batch_payload_len, BatchHeader, ReplayStats, RowLayout, SampleRequest, MAX_ACTORS,
};
use shmrl_proto::Topology;
use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::{Duration, Instant};

pub struct ServerArgs {
    pub run_id: String,
    pub topology: Topology,
    /// Where `replay.json` goes at exit.
    pub run_dir: Option<PathBuf>,
}

#[derive(Debug, Serialize)]
pub struct ActorIngest {
    pub id: usize,
    pub received_chunks: u64,
    pub received: u64,
    pub refused_chunks: u64,
    pub refused: u64,
    pub gap_chunks: u64,
}

#[derive(Debug, Serialize)]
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
}

const STATS_PERIOD: Duration = Duration::from_millis(2);
const STATS_IDLE_PERIOD: Duration = Duration::from_millis(20);
const IDLE_WAIT: Duration = Duration::from_micros(200);

pub fn run(args: ServerArgs) -> Result<ServerReport> {
    let topo = &args.topology;
    let env = shmrl_envs::make(&topo.env.id, &topo.env.params)
        .with_context(|| format!("env section of the topology (id {:?})", topo.env.id))?;
    let (obs_dim, act_dim) = (env.observation_space().dim(), env.action_space().dim());
    drop(env);
    let spec = topo.run_spec(obs_dim, act_dim);
    let spec_hash = spec.hash();
    let row_len = RowLayout::new(obs_dim, act_dim).row_len();
    let mut buffer = RingBuffer::new(topo.replay.capacity, row_len);
    let mut sampler: Box<dyn Sampler> = crate::sampler::build(
        &topo.replay,
        rand_chacha::ChaCha8Rng::seed_from_u64(derive_seed(topo.run.seed, "replay", 0)),
    );
    let mut ingest = Ingest::new(spec_hash, obs_dim, act_dim);
    let mut priority_ingest = PriorityIngest::new(spec_hash);

    let node = RunNode::create(&args.run_id, "replay-server")?;
    let mut transitions = Vec::with_capacity(topo.actors.count);
    for actor in 0..topo.actors.count {
        transitions.push(
            node.transitions(actor)?
                .subscriber_builder()
                .buffer_size(shmrl_proto::channels::TRANSITION_QUEUE)
                .create()
                .map_err(|e| anyhow!("transition subscriber of actor {actor}: {e:?}"))?,
        );
    }
    // Subscribed before the request subscriber appears: the learner starts once that one does,
    // so its first priority update finds this one connected.
    let priorities = node
        .priorities()?
        .subscriber_builder()
        .buffer_size(shmrl_proto::channels::PRIORITY_QUEUE)
        .create()
        .map_err(|e| anyhow!("priority subscriber: {e:?}"))?;
    let requests = node
        .sample_requests()?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("sample request subscriber: {e:?}"))?;
    let max_batch = topo.learner.batch_size;
    let batches = node
        .batches()?
        .publisher_builder()
        .initial_max_slice_len(batch_payload_len(max_batch, row_len))
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .map_err(|e| anyhow!("batch publisher: {e:?}"))?;
    let stats_publisher = node
        .replay_stats()?
        .publisher_builder()
        .create()
        .map_err(|e| anyhow!("replay stats publisher: {e:?}"))?;

    let mut stats = ReplayStats {
        spec_hash,
        capacity: buffer.capacity() as u64,
        spec_text: spec_text(&spec),
        ..Default::default()
    };
    let publish_stats = |stats: &mut ReplayStats,
                         buffer: &RingBuffer,
                         ingest: &Ingest,
                         priorities: &PriorityCounts| {
        stats.buffer_len = buffer.len() as u64;
        stats.total_inserted = buffer.total_inserted();
        stats.refused_wrong_spec = ingest.refused_wrong_spec;
        stats.priority_updates_applied = priorities.applied;
        stats.priority_updates_stale = priorities.stale;
        stats.priority_updates_refused = priorities.refused;
        stats.priority_messages = priorities.messages;
        stats.priority_messages_refused = priorities.messages_refused;
        stats.actors = ingest.counts;
        let _ = stats_publisher.send_copy(*stats);
    };
    publish_stats(&mut stats, &buffer, &ingest, &priority_ingest.counts);
    tracing::info!("replay server ready: {}", spec.describe());

    let mut pending: VecDeque<SampleRequest> = VecDeque::new();
    let mut slots = Vec::with_capacity(max_batch);
    let mut weights = Vec::with_capacity(max_batch);
    let mut refused_requests = 0u64;
    let mut last_stats = Instant::now();
    let mut dirty = false;
    let mut iteration = 0u64;

    // Every queued priority message, applied in arrival order.
    let drain_priorities = |buffer: &RingBuffer,
                            sampler: &mut Box<dyn Sampler>,
                            priority_ingest: &mut PriorityIngest|
     -> Result<usize> {
        let mut n = 0;
        while let Some(sample) = priorities
            .receive()
            .map_err(|e| anyhow!("receiving priorities: {e:?}"))?
        {
            n += 1;
            // A refusal is logged and counted inside; nothing stored changes.
            let _ = priority_ingest.apply(
                sample.user_header(),
                sample.payload(),
                buffer,
                sampler.as_mut(),
            );
        }
        Ok(n)
    };

    let drain = |buffer: &mut RingBuffer,
                 ingest: &mut Ingest,
                 sampler: &mut Box<dyn Sampler>,
                 limit: usize|
     -> Result<usize> {
        // Round-robin over the actors, at most `limit` chunks from each.
        let mut n = 0;
        for (actor, subscriber) in transitions.iter().enumerate() {
            let mut taken = 0;
            while taken < limit {
                let Some(sample) = subscriber
                    .receive()
                    .map_err(|e| anyhow!("receiving transitions of actor {actor}: {e:?}"))?
                else {
                    break;
                };
                taken += 1;
                n += 1;
                let payload = sample.payload();
                if let Ok(accepted) = ingest.check(sample.user_header(), payload) {
                    for &r in &accepted.rows {
                        buffer.insert_rows(&payload[r * row_len..(r + 1) * row_len], |slot| {
                            sampler.on_insert(slot)
                        });
                    }
                }
            }
        }
        Ok(n)
    };

    loop {
        iteration += 1;
        if iteration.is_multiple_of(64) && !node.keep_running() {
            break;
        }
        let received = drain(&mut buffer, &mut ingest, &mut sampler, 64)?
            + drain_priorities(&buffer, &mut sampler, &mut priority_ingest)?;
        dirty |= received > 0;

        while let Some(req) = requests
            .receive()
            .map_err(|e| anyhow!("receiving sample requests: {e:?}"))?
        {
            let req = *req.payload();
            if req.spec_hash != spec_hash
                || req.batch_size == 0
                || req.batch_size as usize > max_batch
            {
                refused_requests += 1;
                tracing::warn!(
                    "refused sample request {}: spec hash {:#x} (expected {:#x}), batch {} (expected 1..={max_batch})",
                    req.request_id, req.spec_hash, spec_hash, req.batch_size
                );
                continue;
            }
            pending.push_back(req);
        }
        let mut served = 0;
        while let Some(req) = pending.front().copied() {
            let count = req.batch_size as usize;
            if buffer.len() < count {
                break;
            }
            pending.pop_front();
            sampler.sample(buffer.len(), count, &mut slots, &mut weights);
            let mut sample = batches
                .loan_slice_uninit(batch_payload_len(count, row_len))
                .map_err(|e| anyhow!("loaning a batch: {e:?}"))?;
            *sample.user_header_mut() = BatchHeader {
                spec_hash,
                request_id: req.request_id,
                count: count as u32,
                obs_dim: obs_dim as u32,
                action_dim: act_dim as u32,
                _pad: 0,
                buffer_len: buffer.len() as u64,
                total_inserted: buffer.total_inserted(),
            };
            buffer.write_batch(&slots, &weights, sample.payload_mut());
            // SAFETY: write_batch writes every element of the slice (it checks the length).
            let sample = unsafe { sample.assume_init() };
            sample
                .send()
                .map_err(|e| anyhow!("sending a batch: {e:?}"))?;
            stats.batches_served += 1;
            served += 1;
        }
        // Also republished when idle: a subscriber that connects late receives the history
        // sample only on the next send.
        let since = last_stats.elapsed();
        if (dirty && since >= STATS_PERIOD) || since >= STATS_IDLE_PERIOD {
            publish_stats(&mut stats, &buffer, &ingest, &priority_ingest.counts);
            last_stats = Instant::now();
            dirty = false;
        }
        if received == 0 && served == 0 && !node.wait(IDLE_WAIT) {
            break;
        }
    }

    // Take what is still queued: actors (and the learner, for priorities) wait for these
    // counts before they exit.
    let mut quiet_since = Instant::now();
    while quiet_since.elapsed() < Duration::from_millis(50) {
        if drain(&mut buffer, &mut ingest, &mut sampler, usize::MAX)?
            + drain_priorities(&buffer, &mut sampler, &mut priority_ingest)?
            > 0
        {
            quiet_since = Instant::now();
        }
        publish_stats(&mut stats, &buffer, &ingest, &priority_ingest.counts);
        std::thread::sleep(Duration::from_millis(1));
    }
    publish_stats(&mut stats, &buffer, &ingest, &priority_ingest.counts);

    let report = ServerReport {
        buffer_len: buffer.len(),
        capacity: buffer.capacity(),
        total_inserted: buffer.total_inserted(),
        batches_served: stats.batches_served,
        refused_wrong_spec: ingest.refused_wrong_spec,
        refused_requests,
        sampler: topo.replay.sampler.clone(),
        beta: sampler.beta(),
        priority_updates: priority_ingest.counts,
        actors: (0..MAX_ACTORS)
            .filter(|&i| ingest.counts[i].next_sequence > 0 || i < topo.actors.count)
            .map(|i| {
                let c = ingest.counts[i];
                ActorIngest {
                    id: i,
                    received_chunks: c.chunks,
                    received: c.transitions,
                    refused_chunks: c.refused_chunks,
                    refused: c.refused_transitions,
                    gap_chunks: c.gap_chunks,
                }
            })
            .collect(),
    };
    if let Some(dir) = &args.run_dir {
        let path = dir.join("replay.json");
        std::fs::write(&path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(report)
}
