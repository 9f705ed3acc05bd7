//! The actor process: step K envs, publish transition chunks, follow the newest weights.

use crate::adder::Adder;
use crate::exploration::{EpsilonGreedy, Exploration, GaussianSchedule};
use crate::policy::{from_layout, layout_for_env, DiscreteRandomPolicy, Policy, RandomPolicy};
use anyhow::{bail, Context, Result};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use shmrl_envs::{Env, Space};
use shmrl_proto::channels::{latest, RunNode};
use shmrl_proto::spec::{derive_seed, episode_seed, spec_text_str, SeedUse};
use shmrl_proto::wire::{EpisodeRecord, RowLayout, TransitionHeader, WeightsHeader, MAX_ACTORS};
use shmrl_proto::Topology;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Iterations between looks at the weights, learner status and replay statistics.
const CONTROL_POLL: u64 = 8;

pub struct ActorArgs {
    pub run_id: String,
    pub topology: Topology,
    pub index: usize,
    /// Where `actor-<index>.json` goes at exit.
    pub run_dir: Option<PathBuf>,
    /// Fault injection for tests: every Nth chunk carries a NaN reward.
    pub inject_nan_every: u64,
}

#[derive(Debug, Default, Serialize)]
pub struct ActorReport {
    pub id: usize,
    pub published_chunks: u64,
    pub published: u64,
    pub nan_chunks_injected: u64,
    pub env_steps: u64,
    pub episodes: u64,
    pub weight_version: u64,
    pub weight_updates: u64,
    /// Whether the replay server confirmed every chunk before the actor exited.
    pub acknowledged: bool,
}

struct EnvSlot {
    env: Box<dyn Env>,
    obs: Vec<f32>,
    episode_return: f64,
    episode_length: u32,
    exploration: Exploration,
}

pub fn run(args: ActorArgs) -> Result<ActorReport> {
    let topo = &args.topology;
    let index = args.index;
    if index >= topo.actors.count.min(MAX_ACTORS) {
        bail!(
            "actor index {index}: expected 0..{} (actors.count)",
            topo.actors.count
        );
    }
    let k = topo.actors.envs_per_actor;
    let mut envs = Vec::with_capacity(k);
    for _ in 0..k {
        envs.push(
            shmrl_envs::make(&topo.env.id, &topo.env.params)
                .with_context(|| format!("env section of the topology (id {:?})", topo.env.id))?,
        );
    }
    let obs_dim = envs[0].observation_space().dim();
    let action_space = envs[0].action_space();
    let act_dim = action_space.dim();
    let layout = layout_for_env(&topo.algorithm, &topo.env.id, obs_dim, &action_space)?;
    let (low, high) = match &action_space {
        Space::Box { low, high } => (low.clone(), high.clone()),
        Space::Discrete(n) => (vec![0.0], vec![(*n - 1) as f32]),
    };
    // Ape-X's i and N run over every env of the fleet.
    let fleet_envs = topo.actors.count * k;
    let mut slots = Vec::with_capacity(k);
    for (e, env) in envs.into_iter().enumerate() {
        let exploration = match (&action_space, topo.algorithm.q_learning()) {
            (Space::Discrete(n), Some(q)) => Exploration::EpsilonGreedy(EpsilonGreedy::new(
                &q.epsilon,
                *n,
                index * k + e,
                fleet_envs,
            )),
            _ => Exploration::Gaussian(GaussianSchedule::new(&topo.actors.exploration)),
        };
        slots.push(EnvSlot {
            obs: vec![0.0; obs_dim],
            env,
            episode_return: 0.0,
            episode_length: 0,
            exploration,
        });
        let seed = episode_seed(topo.run.seed, SeedUse::Training, (index * 4096 + e) as u64);
        let slot = slots.last_mut().unwrap();
        slot.env.reset(Some(seed), &mut slot.obs);
    }
    let spec = topo.run_spec(obs_dim, act_dim);
    let spec_hash = spec.hash();
    let row_layout = RowLayout::new(obs_dim, act_dim);
    let row_len = row_layout.row_len();
    let mut adder = Adder::new(
        row_layout,
        k,
        topo.algorithm.n_step(),
        topo.algorithm.gamma(),
    );
    let expected_layout = layout.hash();

    let node = RunNode::create(&args.run_id, &format!("actor-{index}"))?;
    let transitions = node.transitions(index)?;
    let publisher = transitions
        .publisher_builder()
        // an episode's end flushes up to n rows at once onto a chunk one row short of full
        .initial_max_slice_len((topo.actors.chunk_size + topo.algorithm.n_step() - 1) * row_len)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .map_err(|e| anyhow::anyhow!("transition publisher: {e:?}"))?;
    let episodes = node
        .episodes()?
        .publisher_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("episode publisher: {e:?}"))?;
    let weights = node
        .weights()?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("weights subscriber: {e:?}"))?;
    let replay_stats = node
        .replay_stats()?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("replay stats subscriber: {e:?}"))?;
    let learner_status = node
        .learner_status()?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("learner status subscriber: {e:?}"))?;

    // A chunk sent before the replay server subscribes is lost silently, so wait for it and
    // compare run specs before the first step.
    let mut stats = None;
    let waited = Instant::now();
    while stats.is_none() {
        if !node.wait(Duration::from_millis(2)) {
            return Ok(ActorReport {
                id: index,
                ..Default::default()
            });
        }
        stats = latest(&replay_stats);
        if waited.elapsed() > Duration::from_secs(60) {
            bail!(
                "no replay server answered on run {:?} within 60 s",
                args.run_id
            );
        }
    }
    let stats = stats.unwrap();
    if stats.spec_hash != spec_hash {
        bail!(
            "run spec mismatch: this actor has {}; the replay server has {}",
            spec.describe(),
            spec_text_str(&stats.spec_text)
        );
    }
    while transitions.dynamic_config().number_of_subscribers() == 0 {
        if !node.wait(Duration::from_millis(1)) {
            break;
        }
    }

    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(topo.run.seed, "actor", index as u64));
    let random_rng =
        ChaCha8Rng::seed_from_u64(derive_seed(topo.run.seed, "actor-random", index as u64));
    let mut random: Box<dyn Policy> = match &action_space {
        Space::Discrete(n) => Box::new(DiscreteRandomPolicy {
            n: *n,
            rng: random_rng,
        }),
        Space::Box { .. } => Box::new(RandomPolicy {
            low: low.clone(),
            high: high.clone(),
            rng: random_rng,
        }),
    };
    let mut policy: Option<Box<dyn Policy>> = None;
    let mut report = ActorReport {
        id: index,
        ..Default::default()
    };
    let mut chunk: Vec<f32> =
        Vec::with_capacity((topo.actors.chunk_size + topo.algorithm.n_step() - 1) * row_len);
    let mut batch_obs = vec![0.0f32; k * obs_dim];
    let mut actions = vec![0.0f32; k * act_dim];
    let mut next_obs = vec![0.0f32; obs_dim];
    let mut learner_updates = 0u64;
    let mut fleet_inserted = stats.total_inserted;
    let mut warned_weights = false;
    let ratio = topo.learner.updates_per_insert;
    let allowed_ahead = topo.actors.max_steps_ahead;
    // This actor's share of the run's env-step budget: the fleet stops stepping at the budget
    // (overshooting by less than envs_per_actor) while the learner finishes its updates.
    let step_budget = match topo.run.env_steps {
        0 => u64::MAX,
        total => {
            let count = topo.actors.count as u64;
            total / count + u64::from((index as u64) < total % count)
        }
    };
    let mut iteration = 0u64;

    let send_chunk = |chunk: &mut Vec<f32>, report: &mut ActorReport| -> Result<()> {
        if chunk.is_empty() {
            return Ok(());
        }
        let count = chunk.len() / row_len;
        if args.inject_nan_every > 0
            && (report.published_chunks + 1).is_multiple_of(args.inject_nan_every)
        {
            chunk[row_layout.reward()] = f32::NAN;
            report.nan_chunks_injected += 1;
        }
        let header = TransitionHeader {
            spec_hash,
            actor_id: index as u32,
            count: count as u32,
            sequence: report.published_chunks,
            obs_dim: obs_dim as u32,
            action_dim: act_dim as u32,
        };
        // A signal arriving while a send waits on a full queue interrupts it undelivered;
        // send the chunk again under the same sequence number.
        let mut attempt = 0;
        loop {
            let mut sample = publisher
                .loan_slice_uninit(chunk.len())
                .map_err(|e| anyhow::anyhow!("loaning a transition chunk: {e:?}"))?;
            *sample.user_header_mut() = header;
            match sample.write_from_slice(chunk).send() {
                Ok(_) => break,
                Err(e) if attempt < 100 => {
                    attempt += 1;
                    tracing::debug!("resending chunk {} after {e:?}", header.sequence);
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(e) => anyhow::bail!("sending transition chunk {}: {e:?}", header.sequence),
            }
        }
        report.published_chunks += 1;
        report.published += count as u64;
        chunk.clear();
        Ok(())
    };

    loop {
        iteration += 1;
        if iteration.is_multiple_of(16) && !node.keep_running() {
            break;
        }
        // Control traffic changes every few ms while an iteration takes µs: look every
        // CONTROL_POLL iterations (the pacing below also counts this actor's own chunks).
        let poll_control = iteration.is_multiple_of(CONTROL_POLL);
        // Newest policy, if the learner broadcast one.
        if let Some(sample) = poll_control
            .then(|| weights.receive().ok().flatten())
            .flatten()
        {
            let header: WeightsHeader = *sample.user_header();
            if header.spec_hash != spec_hash || header.layout_hash != expected_layout {
                if !warned_weights {
                    tracing::error!(
                        "ignoring weights version {}: spec hash {:#x} / layout {:#x}, expected {:#x} / {:#x}",
                        header.version, header.spec_hash, header.layout_hash, spec_hash, expected_layout
                    );
                    warned_weights = true;
                }
            } else if header.version > report.weight_version {
                match from_layout(&layout, sample.payload()) {
                    Ok(p) => {
                        policy = Some(p);
                        report.weight_version = header.version;
                        report.weight_updates += 1;
                    }
                    Err(e) => tracing::error!("weights version {}: {e}", header.version),
                }
            }
        }
        if poll_control {
            // hands the episode history to a learner that subscribed after those episodes ended
            let _ = episodes.update_connections();
            if let Some(s) = latest(&learner_status) {
                learner_updates = s.updates;
            }
            if let Some(s) = latest(&replay_stats) {
                fleet_inserted = s.total_inserted;
            }
        }
        if report.env_steps >= step_budget {
            // The budget counts env steps and the learner waits for as many rows: steps still
            // in an n-step window leave as shorter rows (at most n − 1 per env, one chunk each
            // so no chunk outgrows the publisher's slice).
            for (e, slot) in slots.iter().enumerate() {
                if adder.pending(e) > 0 {
                    send_chunk(&mut chunk, &mut report)?;
                    adder.flush(e, &slot.obs, &mut chunk);
                }
            }
            send_chunk(&mut chunk, &mut report)?;
            let _ = episodes.update_connections();
            if !node.wait(Duration::from_millis(5)) {
                break;
            }
            continue;
        }
        // Keep the fleet from running far ahead of what the learner consumes.
        if allowed_ahead > 0 {
            let allowed = topo.learner.learning_starts as f64
                + learner_updates as f64 / ratio
                + allowed_ahead as f64;
            // The replay statistics lag behind; this actor's own count times the fleet size
            // is exact for its share and reacts at once.
            let fleet =
                (fleet_inserted as f64).max((report.published * topo.actors.count as u64) as f64);
            if fleet > allowed {
                send_chunk(&mut chunk, &mut report)?;
                if !node.wait(Duration::from_micros(500)) {
                    break;
                }
                continue;
            }
        }

        // Act: random until the policy exists and the warm-up is over, then policy + noise
        // (or ε-greedy; its schedules count the fleet's steps as this actor's times the fleet).
        for (e, slot) in slots.iter().enumerate() {
            batch_obs[e * obs_dim..(e + 1) * obs_dim].copy_from_slice(&slot.obs);
        }
        let fleet_steps = report.env_steps * topo.actors.count as u64;
        match policy.as_mut() {
            Some(p) if report.env_steps >= topo.actors.random_steps => {
                p.act(&batch_obs, k, &mut actions);
                for (e, slot) in slots.iter().enumerate() {
                    slot.exploration.perturb(
                        &mut rng,
                        &mut actions[e * act_dim..(e + 1) * act_dim],
                        &low,
                        &high,
                        fleet_steps,
                    );
                }
            }
            _ => random.act(&batch_obs, k, &mut actions),
        }

        // Step and store.
        for (e, slot) in slots.iter_mut().enumerate() {
            let action = &actions[e * act_dim..(e + 1) * act_dim];
            let step = slot.env.step(action, &mut next_obs)?;
            report.env_steps += 1;
            slot.episode_return += step.reward;
            slot.episode_length += 1;
            // next_obs is the step's own final observation, also when the episode ends (the
            // reset below overwrites slot.obs only).
            adder.add(e, &slot.obs, action, &step, &next_obs, &mut chunk);
            if step.terminated || step.truncated {
                let record = EpisodeRecord {
                    spec_hash,
                    actor_id: index as u32,
                    env_index: e as u32,
                    episode_return: slot.episode_return,
                    length: slot.episode_length,
                    success: step.info.success as u8,
                    crashed: step.info.crashed as u8,
                    terminated: step.terminated as u8,
                    truncated: step.truncated as u8,
                    actor_env_steps: report.env_steps,
                    weight_version: report.weight_version,
                    // σ of the Gaussian noise, or ε of ε-greedy.
                    exploration_sigma: slot.exploration.level(fleet_steps) as f32,
                    _pad: 0,
                };
                let _ = episodes.send_copy(record);
                report.episodes += 1;
                slot.exploration.on_episode_end();
                slot.episode_return = 0.0;
                slot.episode_length = 0;
                slot.env.reset(None, &mut slot.obs);
            } else {
                slot.obs.copy_from_slice(&next_obs);
            }
            if chunk.len() >= topo.actors.chunk_size * row_len {
                send_chunk(&mut chunk, &mut report)?;
            }
        }
    }

    send_chunk(&mut chunk, &mut report)?;
    // A publisher that goes away discards what its subscriber has not taken yet: stay until the
    // replay server has counted every chunk.
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline {
        if let Some(s) = latest(&replay_stats) {
            let c = &s.actors[index];
            if c.chunks + c.refused_chunks >= report.published_chunks {
                report.acknowledged = true;
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    if !report.acknowledged {
        tracing::warn!(
            "actor {index}: the replay server did not confirm all {} chunks within 10 s",
            report.published_chunks
        );
    }
    if let Some(dir) = &args.run_dir {
        let path = dir.join(format!("actor-{index}.json"));
        std::fs::write(&path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(report)
}
