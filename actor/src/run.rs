//! The actor process, a composition of named parts:
//!
//! * [`EnvLoop`]: K envs stepped together under the newest policy plus exploration;
//! * [`Outbox`]: each step through the n-step [`Adder`] into chunks for the
//!   [`TransitionPublisher`], each finished episode onto the episode channel;
//! * [`VariableClient`]: the newest broadcast weights;
//! * [`Pacer`]: the rate limit against the learner.

use crate::action_log::{ActionLog, Recording, Replaying};
use crate::adder::Adder;
use crate::env_loop::{EnvLoop, EpisodeEnd, StepSink};
use crate::lock_step::LockStep;
use crate::pacer::Pacer;
use crate::transition_publisher::TransitionPublisher;
use crate::variable_client::VariableClient;
use anyhow::{anyhow, bail, Result};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::update_connections::UpdateConnections;
use shmrl_envs::Step;
use shmrl_proto::channels::{Ipc, RunNode};
use shmrl_proto::ledger::{read_lives, LedgerWriter};
use shmrl_proto::rate::RateLimit;
pub use shmrl_proto::reports::ActorReport;
use shmrl_proto::shape::RunShape;
use shmrl_proto::wire::{EpisodeRecord, ReplayStats, RowLayout, MAX_ACTORS};
use shmrl_proto::Topology;
use std::path::PathBuf;
use std::time::Duration;

/// Iterations between looks at the weights, learner status and replay statistics: control
/// traffic changes every few ms while an iteration takes µs (the pacing also counts this
/// actor's own chunks, so it reacts at once).
const CONTROL_POLL: u64 = 8;

pub struct ActorArgs {
    pub run_id: String,
    pub topology: Topology,
    /// The launcher's run shape, checked against this actor's envs (None: not checked).
    pub shape: Option<RunShape>,
    pub index: usize,
    /// 0 for the first start, k after the launcher's k-th restart of this actor.
    pub life: u32,
    /// Where `actor-<index>.json` goes at exit, and the lives' ledgers (`ledger/`).
    pub run_dir: Option<PathBuf>,
    /// Fault injection for tests: every Nth chunk carries a NaN reward.
    pub inject_nan_every: u64,
}

/// Rows through the adder into chunks of `chunk_size` rows; finished episodes as records.
pub struct Outbox {
    adder: Adder,
    rows: RowLayout,
    chunk: Vec<f32>,
    chunk_rows: usize,
    publisher: TransitionPublisher,
    episodes: Publisher<Ipc, EpisodeRecord, ()>,
    spec_hash: u64,
    actor: usize,
    /// The weight version the current steps act with (for the episode records).
    pub weight_version: u64,
    inject_nan_every: u64,
    pub nan_chunks_injected: u64,
    /// Stepping back to a cut (deterministic resume): the replay server holds these rows
    /// already, so full chunks are counted and dropped and no episode is reported again.
    replaying: bool,
    replayed_rows: u64,
}

impl Outbox {
    /// Sends the rows gathered so far as one chunk.
    fn send_chunk(&mut self) -> Result<()> {
        if self.chunk.is_empty() {
            return Ok(());
        }
        if self.replaying {
            self.replayed_rows += (self.chunk.len() / self.rows.row_len()) as u64;
            self.chunk.clear();
            return Ok(());
        }
        let sequence = self.publisher.published_chunks;
        if self.inject_nan_every > 0 && (sequence + 1).is_multiple_of(self.inject_nan_every) {
            self.chunk[self.rows.reward()] = f32::NAN;
            self.nan_chunks_injected += 1;
        }
        self.publisher.send(&self.chunk)?;
        self.chunk.clear();
        Ok(())
    }

    /// At the budget: steps still in an n-step window leave as shorter rows (at most n − 1 per
    /// env, one chunk each so no chunk outgrows the publisher's slice), then the last chunk.
    fn flush(&mut self, envs: &EnvLoop) -> Result<()> {
        for e in 0..envs.envs() {
            if self.adder.pending(e) > 0 {
                self.send_chunk()?;
                self.adder.flush(e, envs.observation(e), &mut self.chunk);
            }
        }
        self.send_chunk()
    }

    /// Hands the episode history to a learner that subscribed after those episodes ended.
    fn update_connections(&self) {
        let _ = self.episodes.update_connections();
    }
}

impl StepSink for Outbox {
    fn transition(
        &mut self,
        env: usize,
        obs: &[f32],
        action: &[f32],
        step: &Step,
        next_obs: &[f32],
    ) -> Result<()> {
        self.adder
            .add(env, obs, action, step, next_obs, &mut self.chunk);
        if self.chunk.len() >= self.chunk_rows * self.rows.row_len() {
            self.send_chunk()?;
        }
        Ok(())
    }

    fn episode_end(&mut self, end: EpisodeEnd, env_steps: u64) -> Result<()> {
        if self.replaying {
            return Ok(());
        }
        let _ = self.episodes.send_copy(EpisodeRecord {
            spec_hash: self.spec_hash,
            actor_id: self.actor as u32,
            env_index: end.env as u32,
            episode_return: end.episode_return,
            length: end.length,
            success: u8::from(end.success),
            crashed: u8::from(end.crashed),
            terminated: u8::from(end.terminated),
            truncated: u8::from(end.truncated),
            actor_env_steps: env_steps,
            weight_version: self.weight_version,
            exploration_sigma: end.exploration as f32,
            _pad: 0,
        });
        Ok(())
    }
}

/// Deterministic mode's action log. A later life (a resumed run) first steps back to where the
/// replay server's rounds stopped, then logs on from there.
fn open_trajectory(
    run_dir: &std::path::Path,
    index: usize,
    envs: &mut EnvLoop,
    outbox: &mut Outbox,
    stats: &ReplayStats,
) -> Result<ActionLog> {
    let width = envs.rows().action_dim;
    let (mut log, records) = ActionLog::open(run_dir, index, envs.envs(), width)?;
    let cut_rows = stats.round_rows[index];
    let used = match cut_rows {
        0 => 0,
        _ => step_back_to_cut(envs, outbox, &records, cut_rows)?,
    };
    log.truncate_to(used)?;
    if cut_rows > 0 {
        tracing::info!(
            "actor {index}: stepped back to the cut ({cut_rows} rows, {} env steps, {used} \
             logged policy outputs)",
            envs.env_steps
        );
    }
    Ok(log)
}

/// Steps the envs again with the logged policy outputs until the rows they make reach
/// `cut_rows` (what the replay server's rounds hold of this actor), dropping those rows; the
/// rows of the step that crossed the cut stay in the outbox, as they did the first time.
/// Returns the records used.
fn step_back_to_cut(
    envs: &mut EnvLoop,
    outbox: &mut Outbox,
    records: &[f32],
    cut_rows: u64,
) -> Result<u64> {
    let mut replay = Replaying::new(records, envs.envs() * envs.rows().action_dim);
    outbox.replaying = true;
    while outbox.replayed_rows < cut_rows {
        envs.step(Some(&mut replay), outbox)?;
        if replay.exhausted {
            bail!(
                "the action log ends after {} policy outputs ({} env steps), before the {cut_rows} \
                 rows the replay server holds of this actor",
                replay.used,
                envs.env_steps
            );
        }
    }
    outbox.replaying = false;
    if outbox.replayed_rows != cut_rows {
        bail!(
            "stepping back through the action log made {} rows where the replay server holds \
             {cut_rows} (the log and the snapshot are not of one trajectory)",
            outbox.replayed_rows
        );
    }
    Ok(replay.used)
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
    let life = args.life;
    let deterministic = topo.run.deterministic;
    // A deterministic actor is one trajectory over all its lives: a later life steps its
    // action log back to where the replay server's rounds stopped, from the first life's seeds.
    let mut envs = EnvLoop::new(topo, index, if deterministic { 0 } else { life })?;
    let (ledger, earlier_steps) = open_ledger(args.run_dir.as_deref(), index, life)?;
    if !deterministic {
        envs.env_steps = earlier_steps;
    }
    let rows = envs.rows();
    if let Some(shape) = &args.shape {
        shape.check(rows)?;
    }
    let spec = topo.run_spec(rows.obs_dim, rows.action_dim);
    let n_step = topo.algorithm.n_step();
    let node = RunNode::create(&args.run_id, &format!("actor-{index}"))?;
    // An episode's end flushes up to n rows at once onto a chunk one row short of full.
    let max_rows = topo.actors.chunk_size + n_step - 1;
    let publisher =
        TransitionPublisher::connect(&node, index, life, ledger, &spec, rows, max_rows)?;
    let mut outbox = Outbox {
        adder: Adder::new(rows, envs.envs(), n_step, topo.algorithm.gamma()),
        rows,
        chunk: Vec::with_capacity(max_rows * rows.row_len()),
        chunk_rows: topo.actors.chunk_size,
        publisher,
        episodes: node
            .episodes()?
            .publisher_builder()
            .create()
            .map_err(|e| anyhow!("episode publisher: {e:?}"))?,
        spec_hash: spec.hash(),
        actor: index,
        weight_version: 0,
        inject_nan_every: args.inject_nan_every,
        nan_chunks_injected: 0,
        replaying: false,
        replayed_rows: 0,
    };
    let mut variables = VariableClient::connect(&node, envs.policy_layout().clone(), spec.hash())?;
    let mut pacer = Pacer::connect(&node, RateLimit::of(topo), topo.actors.count)?;
    let Some(stats) = outbox
        .publisher
        .await_replay_server(&node, pacer.replay_stats(), &spec)?
    else {
        return Ok(ActorReport {
            id: index,
            ..Default::default()
        });
    };
    pacer.set_fleet_inserted(stats.total_inserted);
    let budget = topo.actor_step_budget(index);
    let mut action_log = match (&args.run_dir, deterministic) {
        (Some(dir), true) => Some(open_trajectory(dir, index, &mut envs, &mut outbox, &stats)?),
        _ => None,
    };
    // What this life steps itself (the budget counts from the cut or the earlier lives).
    let earlier_steps = match action_log.is_some() {
        true => envs.env_steps,
        false => earlier_steps,
    };
    // The first round this life waits for is the one after what the server holds now.
    let mut lock_step = deterministic.then(|| {
        LockStep::new(
            RateLimit::of(topo),
            index,
            life,
            stats.total_inserted + stats.rows_lost,
        )
    });
    let mut iteration = 0u64;
    loop {
        iteration += 1;
        if iteration.is_multiple_of(16) && !node.keep_running() {
            break;
        }
        if iteration.is_multiple_of(CONTROL_POLL) {
            variables.poll();
            outbox.weight_version = variables.version;
            outbox.update_connections();
            pacer.poll();
            if let Some(ledger) = outbox.publisher.ledger() {
                ledger.set_env_steps(envs.env_steps - earlier_steps);
            }
        }
        if envs.env_steps >= budget {
            outbox.flush(&envs)?;
            outbox.update_connections();
            if !node.wait(Duration::from_millis(5)) {
                break;
            }
            continue;
        }
        if let Some(lock_step) = &mut lock_step {
            // In lock-step the learner can never run ahead, and a chunk sent early for the
            // pacer would cut rounds at times of the machine's choosing.
            let chunks = outbox.publisher.published_chunks;
            if !lock_step.await_round(&node, chunks, pacer.replay_stats(), &mut variables) {
                break;
            }
            outbox.weight_version = variables.version;
        } else if pacer.must_wait(outbox.publisher.published) {
            outbox.send_chunk()?;
            if !node.wait(Duration::from_micros(500)) {
                break;
            }
            continue;
        }
        match (&mut action_log, variables.policy()) {
            (Some(log), Some(policy)) => {
                envs.step(Some(&mut Recording { policy, log }), &mut outbox)?;
                log.check()?;
            }
            (_, policy) => envs.step(policy, &mut outbox)?,
        }
    }
    finish(&args, &envs, &mut outbox, &variables, &pacer, earlier_steps)
}

/// This life's ledger, and the env steps its earlier lives took: a restarted actor goes on
/// where they stopped (the same step budget, random phase and exploration schedules).
fn open_ledger(
    run_dir: Option<&std::path::Path>,
    index: usize,
    life: u32,
) -> Result<(Option<LedgerWriter>, u64)> {
    let Some(dir) = run_dir else {
        return Ok((None, 0));
    };
    let steps = read_lives(dir, index)?
        .iter()
        .filter(|l| l.life < life)
        .map(|l| l.env_steps)
        .sum();
    Ok((Some(LedgerWriter::create(dir, index, life)?), steps))
}

/// The last chunk, the wait for the replay server's count of it, the report and the ledger's
/// closing entry.
fn finish(
    args: &ActorArgs,
    envs: &EnvLoop,
    outbox: &mut Outbox,
    variables: &VariableClient,
    pacer: &Pacer,
    earlier_steps: u64,
) -> Result<ActorReport> {
    let own_steps = envs.env_steps - earlier_steps;
    outbox.send_chunk()?;
    let acknowledged = outbox
        .publisher
        .await_acknowledgement(pacer.replay_stats(), Duration::from_secs(10));
    let report = ActorReport {
        id: args.index,
        published_chunks: outbox.publisher.published_chunks,
        published: outbox.publisher.published,
        nan_chunks_injected: outbox.nan_chunks_injected,
        clipped_actions: envs.clipped_actions,
        env_steps: own_steps,
        episodes: envs.episodes,
        weight_version: variables.version,
        weight_updates: variables.updates,
        weights_refused_foreign: variables.refused_foreign,
        weights_refused_malformed: variables.refused_malformed,
        acknowledged,
    };
    if let Some(dir) = &args.run_dir {
        let path = dir.join(format!("actor-{}.json", args.index));
        shmrl_proto::reports::write(&path, &report)?;
    }
    if let Some(ledger) = outbox.publisher.ledger() {
        ledger.set_env_steps(own_steps);
        ledger.finish();
    }
    Ok(report)
}
