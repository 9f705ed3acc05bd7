//! `shmrl status RUN`: a running topology's live counters, read from its own statistics
//! channels (the replay server's statistics, the learner's status, the episode records) over
//! a short window, so rates are measured rather than guessed. Nothing is asked of the run: a
//! status reader is one more subscriber.

use anyhow::{anyhow, bail, Result};
use iceoryx2::port::subscriber::Subscriber;
use serde::Serialize;
use shmrl_proto::channels::{latest, Ipc, RunNode};
use shmrl_proto::wire::{EpisodeRecord, LearnerStatus, ReplayStats, MAX_ACTORS};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// One actor as the status sees it.
#[derive(Debug, Clone, Serialize)]
pub struct ActorStatus {
    pub id: usize,
    /// Its newest life (0 unless restarted).
    pub life: u64,
    pub received: u64,
    pub refused: u64,
    pub gap_chunks: u64,
    /// From its latest episode in the window: its env steps and the weight version it acted
    /// with, and how many versions that is behind the learner's newest.
    pub env_steps: Option<u64>,
    pub weight_version: Option<u64>,
    pub staleness_versions: Option<u64>,
    pub last_return: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Status {
    pub run_id: String,
    pub window_seconds: f64,
    pub buffer_len: u64,
    pub capacity: u64,
    pub buffer_fill: f64,
    pub total_inserted: u64,
    pub transitions_per_second: f64,
    pub batches_served: u64,
    pub updates: u64,
    pub updates_per_second: f64,
    pub weight_version: u64,
    pub evaluations: u64,
    pub last_eval_success: Option<f64>,
    pub last_eval_return: Option<f64>,
    pub best_eval_success: Option<f64>,
    pub episodes_in_window: usize,
    pub mean_return_in_window: Option<f64>,
    pub actors: Vec<ActorStatus>,
}

/// The run's channels, read by a node of its own.
pub struct StatusReader {
    run_id: String,
    node: RunNode,
    replay_stats: Subscriber<Ipc, ReplayStats, ()>,
    learner_status: Subscriber<Ipc, LearnerStatus, ()>,
    episodes: Subscriber<Ipc, EpisodeRecord, ()>,
}

impl StatusReader {
    pub fn connect(run_id: &str) -> Result<StatusReader> {
        let node = RunNode::create(run_id, "status")?;
        let sub = |what: &str, e: &dyn std::fmt::Debug| anyhow!("{what} subscriber: {e:?}");
        Ok(StatusReader {
            run_id: run_id.to_string(),
            replay_stats: node
                .replay_stats()?
                .subscriber_builder()
                .create()
                .map_err(|e| sub("replay stats", &e))?,
            learner_status: node
                .learner_status()?
                .subscriber_builder()
                .create()
                .map_err(|e| sub("learner status", &e))?,
            episodes: node
                .episodes()?
                .subscriber_builder()
                .create()
                .map_err(|e| sub("episode", &e))?,
            node,
        })
    }

    /// False once Ctrl-C arrived.
    pub fn keep_running(&self) -> bool {
        self.node.keep_running()
    }

    /// The first statistics of each kind, then the last ones `window` later; fails naming the
    /// run when it publishes nothing within 5 s (not running, or another run id).
    pub fn sample(&self, window: Duration) -> Result<Status> {
        let first = Instant::now();
        let (mut replay0, mut learner0) = (None, None);
        while replay0.is_none() || learner0.is_none() {
            replay0 = latest(&self.replay_stats).or(replay0);
            learner0 = latest(&self.learner_status).or(learner0);
            if first.elapsed() > Duration::from_secs(5) {
                bail!(
                    "run {:?} published no {} within 5 s: is it running (shmrl run prints its id)?",
                    self.run_id,
                    if replay0.is_none() {
                        "replay statistics"
                    } else {
                        "learner status"
                    }
                );
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let (replay0, learner0) = (replay0.expect("seen"), learner0.expect("seen"));
        // The episode channel replays its recent history to a new subscriber: that history
        // gives each actor's latest episode, but only episodes after this point are counted.
        let mut last_episode: BTreeMap<usize, EpisodeRecord> = BTreeMap::new();
        while let Ok(Some(ep)) = self.episodes.receive() {
            last_episode.insert(ep.payload().actor_id as usize, *ep.payload());
        }
        let start = Instant::now();
        let mut returns = Vec::new();
        let (mut replay, mut learner) = (replay0, learner0);
        while start.elapsed() < window {
            while let Ok(Some(ep)) = self.episodes.receive() {
                let ep = *ep.payload();
                returns.push(ep.episode_return);
                last_episode.insert(ep.actor_id as usize, ep);
            }
            replay = latest(&self.replay_stats).unwrap_or(replay);
            learner = latest(&self.learner_status).unwrap_or(learner);
            std::thread::sleep(Duration::from_millis(20));
        }
        let seconds = start.elapsed().as_secs_f64();
        let rate = |a: u64, b: u64| b.saturating_sub(a) as f64 / seconds;
        let evaluated = learner.evals > 0;
        let actors = (0..MAX_ACTORS)
            .filter(|&i| {
                let c = replay.actors[i];
                c.chunks + c.refused_chunks > 0 || c.life > 0 || last_episode.contains_key(&i)
            })
            .map(|i| {
                let c = replay.actors[i];
                let ep = last_episode.get(&i);
                ActorStatus {
                    id: i,
                    life: c.life,
                    received: c.transitions,
                    refused: c.refused_transitions,
                    gap_chunks: c.gap_chunks,
                    env_steps: ep.map(|e| e.actor_env_steps),
                    weight_version: ep.map(|e| e.weight_version),
                    staleness_versions: ep
                        .map(|e| learner.weight_version.saturating_sub(e.weight_version)),
                    last_return: ep.map(|e| e.episode_return),
                }
            })
            .collect();
        Ok(Status {
            run_id: self.run_id.clone(),
            window_seconds: seconds,
            buffer_len: replay.buffer_len,
            capacity: replay.capacity,
            buffer_fill: replay.buffer_len as f64 / replay.capacity.max(1) as f64,
            total_inserted: replay.total_inserted,
            transitions_per_second: rate(replay0.total_inserted, replay.total_inserted),
            batches_served: replay.batches_served,
            updates: learner.updates,
            updates_per_second: rate(learner0.updates, learner.updates),
            weight_version: learner.weight_version,
            evaluations: learner.evals,
            last_eval_success: evaluated.then_some(learner.last_eval_success),
            last_eval_return: evaluated.then_some(learner.last_eval_return),
            best_eval_success: evaluated.then_some(learner.best_eval_success),
            episodes_in_window: returns.len(),
            mean_return_in_window: (!returns.is_empty())
                .then(|| returns.iter().sum::<f64>() / returns.len() as f64),
            actors,
        })
    }
}

/// The status as a small table for a terminal.
pub fn table(s: &Status) -> String {
    let opt = |v: Option<f64>, digits: usize| v.map_or("-".into(), |v| format!("{v:.digits$}"));
    let mut out = format!(
        "run {}  (over {:.1} s)\n\
         buffer     {} / {} ({:.1} %), {} inserted, {:.0} transitions/s\n\
         learner    {} updates, {:.1} updates/s, weights v{}, {} batches served\n\
         evaluation {} done, last success {} return {}, best success {}\n\
         episodes   {} in the window, mean return {}\n\
         actor  life  received  refused  gaps  env steps  weights  behind  last return\n",
        s.run_id,
        s.window_seconds,
        s.buffer_len,
        s.capacity,
        100.0 * s.buffer_fill,
        s.total_inserted,
        s.transitions_per_second,
        s.updates,
        s.updates_per_second,
        s.weight_version,
        s.batches_served,
        s.evaluations,
        opt(s.last_eval_success, 2),
        opt(s.last_eval_return, 2),
        opt(s.best_eval_success, 2),
        s.episodes_in_window,
        opt(s.mean_return_in_window, 2),
    );
    for a in &s.actors {
        let n = |v: Option<u64>| v.map_or("-".into(), |v| v.to_string());
        out += &format!(
            "{:>5}  {:>4}  {:>8}  {:>7}  {:>4}  {:>9}  {:>7}  {:>6}  {:>11}\n",
            a.id,
            a.life,
            a.received,
            a.refused,
            a.gap_chunks,
            n(a.env_steps),
            n(a.weight_version),
            n(a.staleness_versions),
            opt(a.last_return, 2)
        );
    }
    out
}
