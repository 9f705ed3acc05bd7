//! The learner process: a [`Learner`] composed of named parts, driven by [`run`].
//!
//! * [`BatchStream`]: sample requests in flight (the samples-per-insert limit), batches in;
//! * [`Algorithm::update`] in [`Learner::step`], the batch's |TD| back through the
//!   [`PrioritySink`] (prioritized replay);
//! * [`VariableSource`]: policy weights out every `broadcast_every` updates;
//! * [`Evaluator`]: greedy evaluation on its own thread, judged by the [`Checkpointer`], which
//!   keeps `best` and `last`;
//! * [`Telemetry`] and [`Metrics`]: replay counters and episodes in, status and `metrics.csv` out.

use crate::algorithms::{build, Algorithm};
use crate::batch_stream::{BatchStream, BatchStreamConfig, ReceivedBatch};
use crate::checkpoint;
use crate::checkpointer::Checkpointer;
use crate::demonstrations::Demonstrations;
use crate::evaluator::{EvalJob, EvalResult, Evaluator};
use crate::metrics::Metrics;
use crate::priority_sink::PrioritySink;
use crate::telemetry::{priorities_received, EvalSummary, Telemetry};
use crate::variable_source::VariableSource;
use anyhow::{bail, Context, Result};
use serde_json::Value;
use shmrl_policy::eval::eval_seeds;
use shmrl_policy::layout_for_env;
use shmrl_proto::channels::RunNode;
use shmrl_proto::config::{LearnerConfig, LrSchedule, Precision};
use shmrl_proto::layout::PolicyLayout;
use shmrl_proto::rate::RateLimit;
pub use shmrl_proto::reports::{EvalPoint, LearnerReport, LoopSeconds};
use shmrl_proto::shape::RunShape;
use shmrl_proto::spec::SeedUse;
use shmrl_proto::wire::{LearnerStatus, RowLayout};
use shmrl_proto::Topology;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

pub struct LearnerArgs {
    pub run_id: String,
    pub topology: Topology,
    /// The launcher's run shape (None: the learner builds one env to find it).
    pub shape: Option<RunShape>,
    pub run_dir: PathBuf,
    /// 0, or the life of a learner restarted after a crash (it resumes from `checkpoints/last`).
    pub life: u32,
    /// A deterministic run resumed from the consistent cut at these inserted rows (it starts
    /// from the cut's training state instead of `checkpoints/last`).
    pub resume_cut: Option<u64>,
}

/// Sizes of the run's data and networks.
struct Shape {
    rows: RowLayout,
    layout: PolicyLayout,
    /// The action dimension, or the number of discrete actions.
    policy_outputs: usize,
}

/// The shape from the launcher's `RunShape` when there is one, else from one env built for the
/// purpose (a learner started by hand).
fn resolve_shape(topo: &Topology, run_shape: Option<&RunShape>) -> Result<Shape> {
    let (obs_dim, action_dim, action_space) = match run_shape {
        Some(shape) => {
            let space = match shape.discrete_actions {
                Some(n) => shmrl_envs::Space::Discrete(n),
                None => shmrl_envs::Space::Box {
                    low: vec![-1.0; shape.action_dim],
                    high: vec![1.0; shape.action_dim],
                },
            };
            (shape.obs_dim, shape.action_dim, space)
        }
        None => {
            let probe = shmrl_envs::make(&topo.env.id, &topo.env.params)
                .with_context(|| format!("env section (id {:?})", topo.env.id))?;
            let (obs, act) = (probe.observation_space().dim(), probe.action_space().dim());
            (obs, act, probe.action_space())
        }
    };
    // What the actors will run; also refuses an algorithm that does not fit the action space.
    let layout = layout_for_env(&topo.algorithm, &topo.env.id, obs_dim, &action_space)?;
    let policy_outputs = match &layout {
        PolicyLayout::QNetwork(q) => q.actions,
        _ => action_dim,
    };
    Ok(Shape {
        rows: RowLayout::new(obs_dim, action_dim),
        layout,
        policy_outputs,
    })
}

/// The math of the updates, on the calling thread (where `step` runs them): threads, precision,
/// backward and fp32 products, logged as chosen; the device they run on.
fn set_up_math(cfg: &LearnerConfig) -> Result<tch::Device> {
    tch::set_num_threads(cfg.threads as i32);
    tch::set_num_interop_threads(1);
    // The updates run on this thread (`step`), so this is where the precision and the
    // backward are set.
    crate::nets::set_precision(cfg.precision);
    crate::backprop::set_backward(cfg.backward);
    crate::nets::set_fp32_matmul(cfg.fp32_matmul);
    match crate::nets::onednn_min_width() {
        Some(width) => tracing::info!(
            "learner.fp32_matmul {:?}: oneDNN multiplies the fp32 Linear layers at least \
             {width} wide, BLAS the others",
            cfg.fp32_matmul
        ),
        None => tracing::info!(
            "learner.fp32_matmul {:?}: BLAS multiplies every fp32 Linear layer",
            cfg.fp32_matmul
        ),
    }
    let device = crate::device::resolve(&cfg.device)?;
    if crate::nets::precision() == Precision::Bf16 && device == tch::Device::Cpu {
        if shmrl_proto::process::cpu_multiplies_bf16() {
            tracing::info!(
                "learner.precision {:?}: bf16 products, which this CPU multiplies in hardware",
                cfg.precision
            );
        } else {
            tracing::warn!(
                "learner.precision bf16 on a CPU without AVX512-BF16 or AMX-BF16: libtorch \
                 emulates the bf16 products, many times slower than fp32 here"
            );
        }
    }
    Ok(device)
}

pub struct Learner {
    /// A teacher's rows added to every batch (`algorithm.demonstrations`).
    demonstrations: Option<Demonstrations>,
    algorithm: Box<dyn Algorithm>,
    stream: BatchStream,
    priorities: Option<PrioritySink>,
    variables: VariableSource,
    evaluator: Evaluator,
    checkpointer: Checkpointer,
    telemetry: Telemetry,
    metrics: Metrics,
    topology: Topology,
    spec_hash: u64,
    start: Instant,
    total_inserted: u64,
    /// The replay buffer's fill (rows held / capacity) in its latest statistics.
    buffer_fill: f64,
    life: u32,
    resumed_from_updates: Option<u64>,
    replay_priorities_received: u64,
    last_submitted_eval: Option<u64>,
    /// Deterministic mode: the newest consistent cut this learner holds its side of.
    last_cut: u64,
    run_dir: PathBuf,
    eval_summary: EvalSummary,
    rate_mark: (Instant, u64),
    /// Where the loop's time went (the report's `loop_seconds`).
    pub clock: LoopSeconds,
}

impl Learner {
    pub fn connect(args: &LearnerArgs, node: &RunNode) -> Result<Learner> {
        let topo = &args.topology;
        let cfg = &topo.learner;
        let device = set_up_math(cfg)?;
        let shape = resolve_shape(topo, args.shape.as_ref())?;
        let spec = topo.run_spec(shape.rows.obs_dim, shape.rows.action_dim);
        let spec_hash = spec.hash();
        let mut algorithm = build(
            &topo.algorithm,
            shape.rows.obs_dim,
            shape.policy_outputs,
            device,
            shmrl_proto::spec::derive_seed(topo.run.seed, "learner", 0),
        );
        algorithm.set_parallel_critics(cfg.parallel_critics);
        if algorithm.policy_layout() != shape.layout {
            bail!(
                "{} exports policy layout {}, but the actors expect {}",
                algorithm.name(),
                algorithm.policy_layout().describe(),
                shape.layout.describe()
            );
        }
        let mut run_metadata = serde_json::Map::new();
        run_metadata.insert("run_id".into(), args.run_id.clone().into());
        run_metadata.insert("run_spec".into(), serde_json::to_value(&spec)?);
        run_metadata.insert("spec_hash".into(), format!("{spec_hash:#018x}").into());
        run_metadata.insert("topology".into(), serde_json::to_value(topo)?);
        let seeds = eval_seeds(
            topo.run.seed,
            SeedUse::PeriodicEval,
            cfg.eval_episodes as usize,
        );
        let eval_cpu = topo.actors.cpus.first().copied();
        let stream_config = BatchStreamConfig {
            spec_hash,
            layout: shape.rows,
            batch_size: cfg.batch_size,
            max_in_flight: cfg.requests_in_flight,
            device,
            keep_slots: topo.replay.prioritized(),
        };
        let priorities = match topo.replay.prioritized() {
            true => Some(PrioritySink::connect(node, spec_hash, cfg.batch_size)?),
            false => None,
        };
        let checkpoints = args.run_dir.join("checkpoints");
        let resumed = match (args.resume_cut, args.life) {
            (Some(rows), _) => {
                let stem = shmrl_proto::cuts::learner_cut_stem(&args.run_dir, rows);
                let metadata = checkpoint::load_training_state(algorithm.as_mut(), &stem)
                    .with_context(|| format!("resuming from the cut {}", stem.display()))?;
                Some(metadata)
            }
            (None, 0) => None,
            (None, _) => resume(algorithm.as_mut(), &checkpoints)?,
        };
        let resumed_env_steps = resumed.as_ref().and_then(|m| m["env_steps"].as_u64());
        let resumed_updates = algorithm.updates();
        // A resumed life draws other demonstration rows than the first did from its start.
        let demonstrations = Demonstrations::load(
            topo,
            shape.rows.obs_dim,
            shape.rows.action_dim,
            device,
            shmrl_proto::spec::derive_seed(topo.run.seed, "demonstrations", resumed_updates),
        )?;
        if let Some(d) = &demonstrations {
            tracing::info!("{} demonstration rows held beside the replay", d.len());
        }
        if let Some(rows) = args.resume_cut {
            // As the uninterrupted run reseeded when it took this cut.
            tch::manual_seed(cut_noise_seed(topo.run.seed, rows));
        } else if resumed.is_some() {
            // The noise streams (TD3's target smoothing) go on from a seed of the checkpoint's
            // update count: a life resumed from the same checkpoint draws the same noise, and
            // none replays the first life's draws from the start.
            tch::manual_seed(resumed_noise_seed(topo.run.seed, resumed_updates));
        }
        let mut checkpointer = Checkpointer::create(&checkpoints, run_metadata)?;
        let mut last_submitted_eval = None;
        if let Some(rows) = args.resume_cut {
            let record = checkpointer.resume_from_cut(&args.run_dir, rows)?;
            last_submitted_eval = record.get("last_submitted_eval").and_then(Value::as_u64);
        } else if args.life > 0 {
            checkpointer.resume()?;
        }
        let mut variables = VariableSource::connect(
            node,
            spec_hash,
            shape.layout.hash(),
            shape.layout.parameter_count(),
        )?;
        // Actors take only versions above the one they hold, and the last life may have sent
        // any number after its checkpoint: each life counts in its own range.
        variables.version = u64::from(args.life) << 32;
        let learner = Learner {
            demonstrations,
            variables,
            telemetry: Telemetry::connect(node)?,
            priorities,
            // Last: it waits for the replay server, and every other port must exist by then.
            stream: BatchStream::connect(node, stream_config)?,
            evaluator: Evaluator::spawn(topo.env.clone(), shape.layout, seeds, eval_cpu)?,
            checkpointer,
            metrics: Metrics::open(
                &args.run_dir.join("metrics.csv"),
                topo.algorithm.q_learning().is_some(),
                args.life > 0,
            )?,
            algorithm,
            topology: topo.clone(),
            spec_hash,
            start: Instant::now(),
            total_inserted: resumed_env_steps.unwrap_or(0),
            buffer_fill: 0.0,
            life: args.life,
            resumed_from_updates: resumed.map(|_| resumed_updates),
            replay_priorities_received: 0,
            last_submitted_eval,
            last_cut: args.resume_cut.unwrap_or(0),
            run_dir: args.run_dir.clone(),
            eval_summary: EvalSummary::default(),
            rate_mark: (Instant::now(), 0),
            clock: LoopSeconds::default(),
        };
        Ok(learner)
    }

    fn updates_earned(&self, inserted: u64) -> u64 {
        RateLimit::of(&self.topology).updates_earned(inserted)
    }

    /// The updates the run's budget plans for: `run.learner_updates`, or what `run.env_steps`
    /// earn (0 when neither is set).
    fn planned_updates(&self) -> u64 {
        let budget = &self.topology.run;
        match budget.learner_updates {
            0 if budget.env_steps > 0 => self.updates_earned(budget.env_steps),
            updates => updates,
        }
    }

    /// Why the run ends now, if it does: a budget reached or the safety cap hit.
    fn stop_reason(&self) -> Option<String> {
        let budget = &self.topology.run;
        let updates = self.algorithm.updates();
        if budget.learner_updates > 0 && updates >= budget.learner_updates {
            return Some(format!(
                "learner_updates {} reached",
                budget.learner_updates
            ));
        }
        // The env-step budget ends the run once the learner has also done the updates those
        // steps earn (the actors stop stepping at the budget and wait).
        if budget.env_steps > 0
            && self.total_inserted >= budget.env_steps
            && updates >= self.updates_earned(budget.env_steps)
        {
            return Some(format!("env_steps {} reached", budget.env_steps));
        }
        if budget.max_train_seconds > 0
            && self.start.elapsed().as_secs() >= budget.max_train_seconds
        {
            return Some(format!(
                "safety cap max_train_seconds {} reached before the budget",
                budget.max_train_seconds
            ));
        }
        None
    }

    /// Samples-per-insert limit: never run ahead of what the buffer has earned.
    fn request_batches(&mut self) -> Result<()> {
        let allowed = if self.total_inserted >= self.topology.learner.learning_starts {
            self.updates_earned(self.total_inserted) + 1
        } else {
            0
        };
        self.stream.request_up_to(self.algorithm.updates(), allowed)
    }

    /// Deterministic mode's side of the consistent cut at `rows`: taken before the first batch
    /// drawn after the server's side, when this learner has trained on exactly the batches
    /// drawn before it. Evaluations still running are awaited, so the cut holds their verdicts;
    /// the noise stream starts again from a seed of the cut, as a run resumed from it does.
    fn take_cut(&mut self, rows: u64) -> Result<()> {
        self.collect_evaluations(true)?;
        let mut extra = serde_json::Map::new();
        extra.insert(
            "last_submitted_eval".into(),
            self.last_submitted_eval.into(),
        );
        self.checkpointer
            .save_cut(self.algorithm.as_ref(), rows, &self.run_dir, rows, extra)?;
        tch::manual_seed(cut_noise_seed(self.topology.run.seed, rows));
        self.last_cut = rows;
        Ok(())
    }

    /// One update on `received`, then whatever falls due at the new update count.
    pub fn step(&mut self, received: ReceivedBatch) -> Result<()> {
        if self.topology.run.deterministic && received.cut_rows > self.last_cut {
            self.take_cut(received.cut_rows)?;
        }
        // Rows lost in a replay server's restart were stepped all the same: the budget and the
        // rate limit count env steps, not rows stored.
        self.total_inserted = self
            .total_inserted
            .max(received.total_inserted + received.rows_lost);
        let schedule = self.topology.learner.lr_schedule;
        let lr_factor = schedule.factor(self.algorithm.updates(), self.planned_updates());
        if schedule != LrSchedule::Constant {
            self.algorithm.scale_learning_rates(lr_factor);
        }
        let math = Instant::now();
        let batch = match self.demonstrations.as_mut() {
            Some(demonstrations) => demonstrations.extend(received.batch),
            None => received.batch,
        };
        let out = self.algorithm.update(&batch);
        self.clock.update += math.elapsed().as_secs_f64();
        let bookkeeping = Instant::now();
        let updates = self.algorithm.updates();
        if let (Some(sink), Some(sampled)) = (&mut self.priorities, &received.sampled) {
            sink.send(
                self.algorithm.name(),
                received.request_id,
                updates,
                sampled,
                out.td_errors.as_deref(),
            )?;
        }
        let cfg = &self.topology.learner;
        let (broadcast_every, eval_every) = (cfg.broadcast_every, cfg.eval_every);
        let checkpoint_every = cfg.checkpoint_every;
        if updates.is_multiple_of(100) {
            for (name, value) in &out.metrics {
                self.metrics.log(updates, self.total_inserted, name, *value);
            }
            if schedule != LrSchedule::Constant {
                let inserted = self.total_inserted;
                self.metrics
                    .log(updates, inserted, "charts/learning_rate_factor", lr_factor);
            }
            self.log_rates(updates);
        }
        let broadcast_due = match self.topology.run.deterministic {
            // Lock-step: the actors wait for exactly the weights of every update the rows
            // drawn from earn, and no others appear in between.
            true => updates == self.updates_earned(received.total_inserted + received.rows_lost),
            false => updates.is_multiple_of(broadcast_every),
        };
        if broadcast_due {
            self.variables.broadcast(self.algorithm.as_ref())?;
        }
        if updates.is_multiple_of(eval_every) {
            self.submit_evaluation()?;
        }
        if updates.is_multiple_of(checkpoint_every) {
            self.checkpointer
                .save_last(self.algorithm.as_ref(), self.total_inserted)?;
        }
        self.clock.bookkeeping += bookkeeping.elapsed().as_secs_f64();
        Ok(())
    }

    fn log_rates(&mut self, updates: u64) {
        let (mark, marked_updates) = self.rate_mark;
        let elapsed = self.start.elapsed().as_secs_f64().max(1e-9);
        let sps = self.total_inserted as f64 / elapsed;
        self.metrics
            .log(updates, self.total_inserted, "charts/SPS", sps);
        self.metrics.log(
            updates,
            self.total_inserted,
            "charts/buffer_fill",
            self.buffer_fill,
        );
        let dt = mark.elapsed().as_secs_f64();
        if dt > 0.0 {
            let rate = (updates - marked_updates) as f64 / dt;
            self.metrics.log(
                updates,
                self.total_inserted,
                "charts/updates_per_second",
                rate,
            );
        }
        self.rate_mark = (Instant::now(), updates);
    }

    /// Saves the current weights as a candidate and queues them for evaluation.
    fn submit_evaluation(&mut self) -> Result<()> {
        let algorithm = self.algorithm.as_ref();
        self.checkpointer
            .save_candidate(algorithm, self.total_inserted)?;
        self.evaluator.submit(EvalJob {
            updates: algorithm.updates(),
            env_steps: self.total_inserted,
            wall_s: self.start.elapsed().as_secs_f64(),
            weights: algorithm.evaluated_policy_flat(),
        })?;
        self.last_submitted_eval = Some(algorithm.updates());
        Ok(())
    }

    /// Logs and judges every finished evaluation; with `wait`, every pending one.
    fn collect_evaluations(&mut self, wait: bool) -> Result<()> {
        loop {
            let result = match wait {
                true => self.evaluator.wait_result()?,
                false => self.evaluator.try_result()?,
            };
            let Some(result) = result else {
                return Ok(());
            };
            self.record_evaluation(result)?;
        }
    }

    fn record_evaluation(&mut self, result: EvalResult) -> Result<()> {
        let EvalResult {
            updates,
            env_steps,
            wall_s,
            stats,
        } = result;
        for (name, value) in [
            ("eval/success_rate", stats.success_rate),
            ("eval/mean_return", stats.mean_return),
            ("eval/mean_length", stats.mean_length),
            ("eval/crash_rate", stats.crash_rate),
            ("eval/timeout_rate", stats.timeout_rate),
            (
                "eval/success_without_crash_rate",
                stats.success_without_crash_rate,
            ),
        ] {
            self.metrics.log(updates, env_steps, name, value);
        }
        let point = EvalPoint {
            updates,
            env_steps,
            wall_s,
            success_rate: stats.success_rate,
            mean_return: stats.mean_return,
            mean_length: stats.mean_length,
        };
        self.checkpointer.record(point)?;
        let best = self.checkpointer.best.as_ref();
        self.eval_summary = EvalSummary {
            last_success: stats.success_rate,
            last_return: stats.mean_return,
            best_success: best.map_or(f64::NAN, |b| b.success_rate),
            best_return: best.map_or(f64::NAN, |b| b.mean_return),
            evals: self.checkpointer.evals.len() as u64,
        };
        tracing::info!(
            "eval at {updates} updates / {env_steps} env steps: success {:.2}, return {:.1} (best {:.2})",
            stats.success_rate, stats.mean_return, self.eval_summary.best_success
        );
        Ok(())
    }

    /// Replay counters and episodes that arrived; the status, when it is due.
    fn exchange_telemetry(&mut self, finished: bool) {
        if let Some(s) = self.telemetry.replay_stats() {
            self.total_inserted = self.total_inserted.max(s.total_inserted + s.rows_lost);
            self.replay_priorities_received = priorities_received(&s);
            self.buffer_fill = s.buffer_len as f64 / s.capacity.max(1) as f64;
        }
        let (updates, env_steps) = (self.algorithm.updates(), self.total_inserted);
        let newest = self.variables.version;
        for ep in self.telemetry.episodes() {
            self.metrics.log_episode(updates, env_steps, &ep);
            // versions behind the newest broadcast when the episode ended; weights of an
            // earlier learner life count in another range and are not compared
            if ep.weight_version >> 32 == newest >> 32 {
                let behind = newest.saturating_sub(ep.weight_version) as f64;
                let name = format!("charts/weight_staleness/actor-{}", ep.actor_id);
                self.metrics.log(updates, env_steps, &name, behind);
            }
        }
        let status = LearnerStatus {
            spec_hash: self.spec_hash,
            updates,
            weight_version: self.variables.version,
            total_inserted: env_steps,
            finished: u8::from(finished),
            ..Default::default()
        };
        self.telemetry.publish_status(status, self.eval_summary);
    }

    /// A departing publisher's queued samples are discarded: stay until the replay server has
    /// counted every priority update sent (it stops after the learner), up to `patience`.
    fn await_priority_acknowledgement(&mut self, patience: Duration) -> bool {
        let sent = self.priorities.as_ref().map_or(0, |p| p.updates_sent);
        let waited = Instant::now();
        loop {
            if let Some(s) = self.telemetry.replay_stats() {
                self.replay_priorities_received = priorities_received(&s);
            }
            if self.replay_priorities_received >= sent {
                return true;
            }
            if waited.elapsed() >= patience {
                tracing::warn!(
                    "the replay server counted fewer priority updates than the {sent} sent"
                );
                return false;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

/// The libtorch seed of a learner resumed at `updates`: its own stream per checkpoint, never
/// the first life's (`derive_seed(seed, "learner", 0)`).
fn resumed_noise_seed(run_seed: u64, updates: u64) -> i64 {
    shmrl_proto::spec::derive_seed(run_seed, "learner-resumed", updates) as i64
}

/// The libtorch seed from the consistent cut at `rows` on (deterministic mode).
fn cut_noise_seed(run_seed: u64, rows: u64) -> i64 {
    shmrl_proto::spec::derive_seed(run_seed, "learner-cut", rows) as i64
}

/// A restarted learner's starting point: `checkpoints/last` with its optimiser state, when the
/// life before saved one (None: it died before its first checkpoint, and training starts over
/// on the data the replay server kept).
fn resume(algorithm: &mut dyn Algorithm, checkpoints: &Path) -> Result<Option<serde_json::Value>> {
    let last = checkpoints.join("last");
    if !checkpoint::optimizer_path(&last).exists() {
        tracing::warn!(
            "no {} yet: this life trains from the start",
            checkpoint::optimizer_path(&last).display()
        );
        return Ok(None);
    }
    let metadata = checkpoint::load_training_state(algorithm, &last)
        .with_context(|| format!("resuming from {}", last.display()))?;
    tracing::info!(
        "resumed from {} at {} updates",
        last.display(),
        algorithm.updates()
    );
    Ok(Some(metadata))
}

pub fn run(args: LearnerArgs) -> Result<LearnerReport> {
    let node = RunNode::create(&args.run_id, "learner")?;
    let mut learner = Learner::connect(&args, &node)?;
    learner.variables.broadcast(learner.algorithm.as_ref())?;
    learner.start = Instant::now();
    let mut mark = Instant::now();
    let stop_reason = loop {
        if !node.keep_running() {
            break "interrupted".to_string();
        }
        learner.exchange_telemetry(false);
        learner.clock.telemetry += lap(&mut mark);
        if let Some(reason) = learner.stop_reason() {
            break reason;
        }
        learner.request_batches()?;
        let received = learner.stream.receive()?;
        let worked = received.is_some();
        match worked {
            true => learner.clock.batches += lap(&mut mark),
            false => learner.clock.waiting += lap(&mut mark),
        }
        if let Some(received) = received {
            learner.step(received)?;
            mark = Instant::now();
        }
        learner.collect_evaluations(false)?;
        learner.clock.bookkeeping += lap(&mut mark);
        if !worked {
            if learner.topology.run.deterministic {
                // An actor that subscribed after the last broadcast waits for it.
                learner.variables.update_connections();
            }
            if !node.wait(Duration::from_micros(100)) {
                break "interrupted".to_string();
            }
        }
        learner.clock.waiting += lap(&mut mark);
    };
    finish(learner, stop_reason, &args)
}

/// Seconds since `mark`, which moves to now.
fn lap(mark: &mut Instant) -> f64 {
    let now = Instant::now();
    let seconds = now.duration_since(*mark).as_secs_f64();
    *mark = now;
    seconds
}

/// The last evaluation and checkpoint, the priority handshake, the final status and report.
fn finish(mut learner: Learner, stop_reason: String, args: &LearnerArgs) -> Result<LearnerReport> {
    let train_seconds = learner.start.elapsed().as_secs_f64();
    // Episodes that ended just before the stop still belong to the learning curve.
    learner.exchange_telemetry(false);
    // One last evaluation so a short run still has a best checkpoint to hand over.
    let updates = learner.algorithm.updates();
    if learner.last_submitted_eval != Some(updates) {
        learner.submit_evaluation()?;
    }
    learner.collect_evaluations(true)?;
    learner
        .checkpointer
        .save_last(learner.algorithm.as_ref(), learner.total_inserted)?;
    learner.metrics.flush()?;
    // After Ctrl-C the replay server may be stopping too: wait less.
    let patience = Duration::from_millis(match stop_reason.as_str() {
        "interrupted" => 500,
        _ => 10_000,
    });
    let priorities_acknowledged = learner.await_priority_acknowledgement(patience);
    learner.exchange_telemetry(true);
    let (sent, messages) = learner
        .priorities
        .as_ref()
        .map_or((0, 0), |p| (p.updates_sent, p.messages_sent));
    let report = LearnerReport {
        precision: crate::nets::precision(),
        fp32_onednn_min_width: crate::nets::onednn_min_width(),
        updates,
        env_steps: learner.total_inserted,
        train_seconds,
        updates_per_second: updates as f64 / train_seconds.max(1e-9),
        stop_reason,
        weight_version: learner.variables.version,
        evals: learner.checkpointer.evals.clone(),
        best: learner.checkpointer.best.clone(),
        batches_refused: learner.stream.refused,
        priority_updates_sent: sent,
        priority_messages_sent: messages,
        priorities_acknowledged,
        loop_seconds: learner.clock,
        life: learner.life,
        resumed_from_updates: learner.resumed_from_updates,
    };
    shmrl_proto::reports::write(&args.run_dir.join("learner.json"), &report)?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resumed_learner_draws_its_own_noise_per_checkpoint() {
        let first_life = shmrl_proto::spec::derive_seed(1, "learner", 0) as i64;
        let a = resumed_noise_seed(1, 10_000);
        assert_eq!(a, resumed_noise_seed(1, 10_000));
        assert_ne!(a, resumed_noise_seed(1, 20_000));
        assert_ne!(a, resumed_noise_seed(2, 10_000));
        assert_ne!(a, first_life);
        assert_ne!(resumed_noise_seed(1, 0), first_life);
    }
}
