//! The learner process loop: keep sample requests in flight, update on every batch that
//! arrives, send the batch's new |TD| priorities back (prioritized replay), broadcast policy
//! weights, evaluate the greedy policy and keep the best checkpoint.

use crate::algorithms::{build, Algorithm};
use crate::batch::Batch;
use crate::checkpoint;
use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::prelude::*;
use serde::Serialize;
use shmrl_actor::eval::{eval_seeds, evaluate, EvalStats};
use shmrl_actor::policy::{from_layout, layout_for_env};
use shmrl_proto::channels::{latest, RunNode};
use shmrl_proto::spec::SeedUse;
use shmrl_proto::wire::{
    batch_payload_len, read_sampled_slots, EpisodeRecord, LearnerStatus, PrioritiesHeader,
    PriorityUpdate, SampleRequest, WeightsHeader,
};
use shmrl_proto::Topology;
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

pub struct LearnerArgs {
    pub run_id: String,
    pub topology: Topology,
    pub run_dir: PathBuf,
}

#[derive(Debug, Clone, Serialize)]
pub struct EvalPoint {
    pub updates: u64,
    pub env_steps: u64,
    pub wall_s: f64,
    pub success_rate: f64,
    pub mean_return: f64,
    pub mean_length: f64,
}

#[derive(Debug, Serialize)]
pub struct LearnerReport {
    pub updates: u64,
    pub env_steps: u64,
    pub train_seconds: f64,
    pub updates_per_second: f64,
    pub stop_reason: String,
    pub weight_version: u64,
    pub evals: Vec<EvalPoint>,
    pub best: Option<EvalPoint>,
    pub batches_refused: u64,
    /// Prioritized replay: priority entries (one per trained batch row) and messages sent, and
    /// whether the replay server had counted them all before the learner left.
    pub priority_updates_sent: u64,
    pub priority_messages_sent: u64,
    pub priorities_acknowledged: bool,
}

/// `exploration_metric` names the record's exploration value: σ or ε.
fn log_episode(
    metrics: &mut Metrics,
    updates: u64,
    env_steps: u64,
    ep: &EpisodeRecord,
    exploration_metric: &str,
) {
    metrics.log(
        updates,
        env_steps,
        "charts/episodic_return",
        ep.episode_return,
    );
    metrics.log(
        updates,
        env_steps,
        "charts/episodic_length",
        ep.length as f64,
    );
    metrics.log(updates, env_steps, "charts/success", ep.success as f64);
    metrics.log(
        updates,
        env_steps,
        exploration_metric,
        ep.exploration_sigma as f64,
    );
}

/// Appends `wall_s,updates,env_steps,name,value` rows (long format: any metric, one schema).
struct Metrics {
    out: std::io::BufWriter<std::fs::File>,
    start: Instant,
}

impl Metrics {
    fn create(path: &std::path::Path) -> Result<Metrics> {
        let file =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut out = std::io::BufWriter::new(file);
        writeln!(out, "wall_s,updates,env_steps,name,value")?;
        Ok(Metrics {
            out,
            start: Instant::now(),
        })
    }
    fn log(&mut self, updates: u64, env_steps: u64, name: &str, value: f64) {
        let _ = writeln!(
            self.out,
            "{:.3},{updates},{env_steps},{name},{value}",
            self.start.elapsed().as_secs_f64()
        );
    }
}

fn device(name: &str) -> Result<tch::Device> {
    match name {
        "cpu" => Ok(tch::Device::Cpu),
        "cuda" => Ok(tch::Device::Cuda(0)),
        other => {
            let n = other
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .ok_or_else(|| {
                    anyhow!("learner.device {other:?}: expected \"cpu\", \"cuda\" or \"cuda:N\"")
                })?;
            Ok(tch::Device::Cuda(n))
        }
    }
}

pub fn run(args: LearnerArgs) -> Result<LearnerReport> {
    let topo = &args.topology;
    let cfg = &topo.learner;
    tch::set_num_threads(cfg.threads as i32);
    tch::set_num_interop_threads(1);
    let device = device(&cfg.device)?;
    if let tch::Device::Cuda(n) = device {
        if !tch::Cuda::is_available() || n >= tch::Cuda::device_count() as usize {
            bail!(
                "learner.device {:?}: no such CUDA device on this machine",
                cfg.device
            );
        }
    }
    let make_env = || shmrl_envs::make(&topo.env.id, &topo.env.params);
    let probe = make_env().with_context(|| format!("env section (id {:?})", topo.env.id))?;
    let (obs_dim, act_dim) = (probe.observation_space().dim(), probe.action_space().dim());
    // What the actors will run; also refuses an algorithm that does not fit the action space.
    let layout = layout_for_env(
        &topo.algorithm,
        &topo.env.id,
        obs_dim,
        &probe.action_space(),
    )?;
    // The network's outputs: the action dimension, or the number of discrete actions.
    let policy_outputs = match &layout {
        shmrl_proto::layout::PolicyLayout::QNetwork(q) => q.actions,
        _ => act_dim,
    };
    drop(probe);
    let spec = topo.run_spec(obs_dim, act_dim);
    let spec_hash = spec.hash();
    let row_len = shmrl_proto::wire::RowLayout::new(obs_dim, act_dim).row_len();
    let mut algorithm: Box<dyn Algorithm> = build(
        &topo.algorithm,
        obs_dim,
        policy_outputs,
        device,
        shmrl_proto::spec::derive_seed(topo.run.seed, "learner", 0),
    );
    if algorithm.policy_layout() != layout {
        bail!(
            "{} exports policy layout {}, but the actors expect {}",
            algorithm.name(),
            algorithm.policy_layout().describe(),
            layout.describe()
        );
    }
    let layout_hash = layout.hash();
    let checkpoints = args.run_dir.join("checkpoints");
    std::fs::create_dir_all(&checkpoints)
        .with_context(|| format!("creating {}", checkpoints.display()))?;
    let mut metrics = Metrics::create(&args.run_dir.join("metrics.csv"))?;

    let node = RunNode::create(&args.run_id, "learner")?;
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
    let weights = node
        .weights()?
        .publisher_builder()
        .initial_max_slice_len(layout.parameter_count())
        .create()
        .map_err(|e| anyhow!("weights publisher: {e:?}"))?;
    let status_publisher = node
        .learner_status()?
        .publisher_builder()
        .create()
        .map_err(|e| anyhow!("learner status publisher: {e:?}"))?;
    let episodes = node
        .episodes()?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("episode subscriber: {e:?}"))?;
    let replay_stats = node
        .replay_stats()?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("replay stats subscriber: {e:?}"))?;
    // Only prioritized replay has use for TD errors; with uniform replay nothing is published.
    let priorities = if topo.replay.prioritized() {
        Some(
            node.priorities()?
                .publisher_builder()
                .initial_max_slice_len(cfg.batch_size)
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .create()
                .map_err(|e| anyhow!("priorities publisher: {e:?}"))?,
        )
    } else {
        None
    };

    // The episode record's exploration level is ε for ε-greedy actors (CleanRL's name).
    let exploration_metric = if topo.algorithm.q_learning().is_some() {
        "charts/epsilon"
    } else {
        "charts/exploration_sigma"
    };
    let mut version = 0u64;
    let broadcast = |algorithm: &dyn Algorithm, version: &mut u64| -> Result<()> {
        let flat = algorithm.policy_flat();
        *version += 1;
        let mut sample = weights
            .loan_slice_uninit(flat.len())
            .map_err(|e| anyhow!("loaning weights: {e:?}"))?;
        *sample.user_header_mut() = WeightsHeader {
            spec_hash,
            version: *version,
            learner_step: algorithm.updates(),
            layout_hash,
            len: flat.len() as u64,
        };
        sample
            .write_from_slice(&flat)
            .send()
            .map_err(|e| anyhow!("sending weights: {e:?}"))?;
        Ok(())
    };

    // The replay server must be listening before a request is sent, or it is lost.
    let waited = Instant::now();
    while request_service.dynamic_config().number_of_subscribers() == 0 {
        if !node.wait(Duration::from_millis(2)) {
            bail!(
                "stopped before the replay server of run {:?} appeared",
                args.run_id
            );
        }
        if waited.elapsed() > Duration::from_secs(60) {
            bail!("no replay server on run {:?} within 60 s", args.run_id);
        }
    }
    broadcast(algorithm.as_ref(), &mut version)?;

    let seeds = eval_seeds(
        topo.run.seed,
        SeedUse::PeriodicEval,
        cfg.eval_episodes as usize,
    );
    let mut evals: Vec<EvalPoint> = Vec::new();
    let mut best: Option<EvalPoint> = None;
    let metadata = |updates: u64, env_steps: u64, eval: Option<&EvalPoint>| {
        serde_json::json!({
            "run_id": args.run_id,
            "updates": updates,
            "env_steps": env_steps,
            "run_spec": spec,
            "spec_hash": format!("{spec_hash:#018x}"),
            "topology": topo,
            "eval": eval,
        })
    };
    let run_eval = |algorithm: &dyn Algorithm| -> Result<EvalStats> {
        let mut policy = from_layout(&layout, &algorithm.policy_flat())?;
        Ok(evaluate(&make_env, policy.as_mut(), &seeds, 0)?)
    };
    // Greedy evaluation on the fixed seeds; a new best (success, then return) is saved.
    let evaluate_and_keep_best = |algorithm: &dyn Algorithm,
                                  env_steps: u64,
                                  wall_s: f64,
                                  metrics: &mut Metrics,
                                  best: &mut Option<EvalPoint>,
                                  evals: &mut Vec<EvalPoint>|
     -> Result<EvalPoint> {
        let stats = run_eval(algorithm)?;
        let updates = algorithm.updates();
        let point = EvalPoint {
            updates,
            env_steps,
            wall_s,
            success_rate: stats.success_rate,
            mean_return: stats.mean_return,
            mean_length: stats.mean_length,
        };
        metrics.log(updates, env_steps, "eval/success_rate", stats.success_rate);
        metrics.log(updates, env_steps, "eval/mean_return", stats.mean_return);
        metrics.log(updates, env_steps, "eval/mean_length", stats.mean_length);
        metrics.log(updates, env_steps, "eval/crash_rate", stats.crash_rate);
        metrics.log(updates, env_steps, "eval/timeout_rate", stats.timeout_rate);
        metrics.log(
            updates,
            env_steps,
            "eval/success_without_crash_rate",
            stats.success_without_crash_rate,
        );
        let better = best.as_ref().is_none_or(|b| {
            (point.success_rate, point.mean_return) > (b.success_rate, b.mean_return)
        });
        if better {
            checkpoint::save(
                algorithm,
                &checkpoints.join("best"),
                &metadata(updates, env_steps, Some(&point)),
            )?;
            *best = Some(point.clone());
        }
        evals.push(point.clone());
        Ok(point)
    };

    let start = Instant::now();
    let mut total_inserted = 0u64;
    let mut in_flight = 0usize;
    let mut next_request = 0u64;
    let mut batches_refused = 0u64;
    let (mut priority_updates_sent, mut priority_messages_sent) = (0u64, 0u64);
    let mut replay_priorities_received = 0u64;
    let mut last_status = Instant::now();
    let mut last_sps = (Instant::now(), 0u64);
    let mut best_success = f64::NAN;
    let mut last_eval = (f64::NAN, f64::NAN);
    let updates_earned = |inserted: u64| {
        (inserted.saturating_sub(cfg.learning_starts) as f64 * cfg.updates_per_insert) as u64
    };
    let stop_reason;
    loop {
        if !node.keep_running() {
            stop_reason = "interrupted".to_string();
            break;
        }
        if let Some(s) = latest(&replay_stats) {
            total_inserted = s.total_inserted;
            replay_priorities_received = priorities_received(&s);
        }
        let updates = algorithm.updates();
        let budget = &topo.run;
        if budget.learner_updates > 0 && updates >= budget.learner_updates {
            stop_reason = format!("learner_updates {} reached", budget.learner_updates);
            break;
        }
        // The env-step budget ends the run once the learner has also done the updates those
        // steps earn (the actors stop stepping at the budget and wait).
        if budget.env_steps > 0
            && total_inserted >= budget.env_steps
            && updates >= updates_earned(budget.env_steps)
        {
            stop_reason = format!("env_steps {} reached", budget.env_steps);
            break;
        }
        if budget.max_train_seconds > 0 && start.elapsed().as_secs() >= budget.max_train_seconds {
            stop_reason = format!(
                "safety cap max_train_seconds {} reached before the budget",
                budget.max_train_seconds
            );
            break;
        }

        // Samples-per-insert limit: never run ahead of what the buffer has earned.
        let allowed = if total_inserted >= cfg.learning_starts {
            updates_earned(total_inserted) + 1
        } else {
            0
        };
        while in_flight < cfg.requests_in_flight && updates + (in_flight as u64) < allowed {
            requests
                .send_copy(SampleRequest {
                    spec_hash,
                    request_id: next_request,
                    batch_size: cfg.batch_size as u32,
                    _pad: 0,
                })
                .map_err(|e| anyhow!("sending a sample request: {e:?}"))?;
            next_request += 1;
            in_flight += 1;
        }

        let mut worked = false;
        if let Some(sample) = batches
            .receive()
            .map_err(|e| anyhow!("receiving a batch: {e:?}"))?
        {
            worked = true;
            in_flight = in_flight.saturating_sub(1);
            let header = *sample.user_header();
            let count = header.count as usize;
            if header.spec_hash != spec_hash
                || header.obs_dim as usize != obs_dim
                || header.action_dim as usize != act_dim
                || sample.payload().len() != batch_payload_len(count, row_len)
            {
                batches_refused += 1;
                tracing::warn!(
                    "refused batch {}: spec {:#x} dims {}x{} len {}, expected spec {spec_hash:#x} dims {obs_dim}x{act_dim} len {}",
                    header.request_id, header.spec_hash, header.obs_dim, header.action_dim,
                    sample.payload().len(), batch_payload_len(count, row_len)
                );
                continue;
            }
            total_inserted = total_inserted.max(header.total_inserted);
            // Rows and IS weights become tensors; the rows' slots stay here for the priorities.
            let payload = sample.payload();
            let batch = Batch::from_flat(
                &payload[..count * (row_len + 1)],
                count,
                obs_dim,
                act_dim,
                device,
            );
            let sampled = priorities
                .is_some()
                .then(|| read_sampled_slots(payload, count, row_len));
            drop(sample);
            let out = algorithm.update(&batch);
            let updates = algorithm.updates();
            if let (Some(publisher), Some(sampled)) = (&priorities, sampled) {
                let Some(td) = &out.td_errors else {
                    bail!(
                        "algorithm {} returns no TD errors; replay.sampler = \"prioritized\" needs them",
                        algorithm.name()
                    );
                };
                if td.len() != count {
                    bail!(
                        "algorithm {} returned {} TD errors for a batch of {count}",
                        algorithm.name(),
                        td.len()
                    );
                }
                let sample = publisher
                    .loan_slice_uninit(count)
                    .map_err(|e| anyhow!("loaning a priority update: {e:?}"))?;
                let mut sample = sample.write_from_fn(|i| PriorityUpdate {
                    slot: sampled[i].slot,
                    generation: sampled[i].generation,
                    td_abs: td[i],
                });
                *sample.user_header_mut() = PrioritiesHeader {
                    spec_hash,
                    learner_update: updates,
                    request_id: header.request_id,
                    count: count as u32,
                    _pad: 0,
                };
                sample
                    .send()
                    .map_err(|e| anyhow!("sending a priority update: {e:?}"))?;
                priority_updates_sent += count as u64;
                priority_messages_sent += 1;
            }
            if updates.is_multiple_of(100) {
                for (name, value) in &out.metrics {
                    metrics.log(updates, total_inserted, name, *value);
                }
                let (t0, u0) = last_sps;
                let dt = t0.elapsed().as_secs_f64();
                metrics.log(
                    updates,
                    total_inserted,
                    "charts/SPS",
                    total_inserted as f64 / start.elapsed().as_secs_f64().max(1e-9),
                );
                if dt > 0.0 {
                    metrics.log(
                        updates,
                        total_inserted,
                        "charts/updates_per_second",
                        (updates - u0) as f64 / dt,
                    );
                }
                last_sps = (Instant::now(), updates);
            }
            if updates.is_multiple_of(cfg.broadcast_every) {
                broadcast(algorithm.as_ref(), &mut version)?;
            }
            if updates.is_multiple_of(cfg.eval_every) {
                let point = evaluate_and_keep_best(
                    algorithm.as_ref(),
                    total_inserted,
                    start.elapsed().as_secs_f64(),
                    &mut metrics,
                    &mut best,
                    &mut evals,
                )?;
                last_eval = (point.success_rate, point.mean_return);
                best_success = best.as_ref().map_or(f64::NAN, |b| b.success_rate);
                tracing::info!(
                    "eval at {updates} updates / {total_inserted} env steps: success {:.2}, return {:.1} (best {:.2})",
                    point.success_rate, point.mean_return, best_success
                );
            }
            if updates.is_multiple_of(cfg.checkpoint_every) {
                checkpoint::save(
                    algorithm.as_ref(),
                    &checkpoints.join("last"),
                    &metadata(updates, total_inserted, evals.last()),
                )?;
            }
        }

        while let Ok(Some(ep)) = episodes.receive() {
            log_episode(
                &mut metrics,
                algorithm.updates(),
                total_inserted,
                ep.payload(),
                exploration_metric,
            );
        }
        if last_status.elapsed() >= Duration::from_millis(100) {
            let _ = status_publisher.send_copy(LearnerStatus {
                spec_hash,
                updates: algorithm.updates(),
                weight_version: version,
                total_inserted,
                last_eval_success: last_eval.0,
                last_eval_return: last_eval.1,
                best_eval_success: best_success,
                evals: evals.len() as u64,
                finished: 0,
                _pad: [0; 7],
            });
            last_status = Instant::now();
        }
        if !worked && !node.wait(Duration::from_micros(100)) {
            stop_reason = "interrupted".to_string();
            break;
        }
    }
    let train_seconds = start.elapsed().as_secs_f64();
    // Episodes that ended just before the stop still belong to the learning curve.
    while let Ok(Some(ep)) = episodes.receive() {
        log_episode(
            &mut metrics,
            algorithm.updates(),
            total_inserted,
            ep.payload(),
            exploration_metric,
        );
    }

    // One last evaluation so a short run still has a best checkpoint to hand over.
    let updates = algorithm.updates();
    if evals.last().is_none_or(|e| e.updates != updates) {
        evaluate_and_keep_best(
            algorithm.as_ref(),
            total_inserted,
            train_seconds,
            &mut metrics,
            &mut best,
            &mut evals,
        )?;
    }
    checkpoint::save(
        algorithm.as_ref(),
        &checkpoints.join("last"),
        &metadata(updates, total_inserted, evals.last()),
    )?;
    metrics.out.flush()?;
    // A departing publisher's queued samples are discarded: stay until the replay server has
    // counted every priority update sent (it is still running; it stops after the learner).
    // After Ctrl-C the replay server may be stopping too: wait less.
    let patience = Duration::from_millis(if stop_reason == "interrupted" {
        500
    } else {
        10_000
    });
    let mut priorities_acknowledged = replay_priorities_received >= priority_updates_sent;
    let waited = Instant::now();
    while !priorities_acknowledged && waited.elapsed() < patience {
        if let Some(s) = latest(&replay_stats) {
            priorities_acknowledged = priorities_received(&s) >= priority_updates_sent;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    if !priorities_acknowledged {
        tracing::warn!(
            "the replay server counted fewer priority updates than the {priority_updates_sent} sent"
        );
    }
    let _ = status_publisher.send_copy(LearnerStatus {
        spec_hash,
        updates,
        weight_version: version,
        total_inserted,
        last_eval_success: last_eval.0,
        last_eval_return: last_eval.1,
        best_eval_success: best.as_ref().map_or(f64::NAN, |b| b.success_rate),
        evals: evals.len() as u64,
        finished: 1,
        _pad: [0; 7],
    });
    let report = LearnerReport {
        updates,
        env_steps: total_inserted,
        train_seconds,
        updates_per_second: updates as f64 / train_seconds.max(1e-9),
        stop_reason,
        weight_version: version,
        evals,
        best,
        batches_refused,
        priority_updates_sent,
        priority_messages_sent,
        priorities_acknowledged,
    };
    let path = args.run_dir.join("learner.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(report)
}

/// Priority entries the replay server has taken, whatever became of them.
fn priorities_received(s: &shmrl_proto::wire::ReplayStats) -> u64 {
    s.priority_updates_applied + s.priority_updates_stale + s.priority_updates_refused
}
