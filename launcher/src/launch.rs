//! Starting, supervising and stopping the processes of one run.
//!
//! Children get their own process group, so a Ctrl-C in the terminal reaches only the
//! launcher, which then stops them in the order that loses nothing: the learner first (it
//! saves its last checkpoint), then the actors (each waits until the replay server has counted
//! every chunk it sent), then the replay server.

use crate::folder::RunFolder;
pub use crate::folder::{timestamp, LaunchOptions, RunOutcome};
use crate::hosts::Part;
use crate::procs::{check_actors, restart_backoff, Placement, Proc};
use crate::progress::Progress;
use crate::resume::EarlierSessions;
use crate::summary;
use crate::watch::Watch;
use anyhow::{anyhow, bail, Result};
use shmrl_proto::channels::latest;
use shmrl_proto::shape::RunShape;
use shmrl_proto::Topology;
use std::path::Path;
use std::time::{Duration, Instant};

/// A learner killed by a signal is restarted from its last checkpoint at most this often.
const MAX_LEARNER_RESTARTS: u32 = 3;
/// A replay server killed by a signal is restarted from its latest snapshot at most this often.
const MAX_REPLAY_RESTARTS: u32 = 3;

/// What the progress display says first when a run goes on from an earlier session (the
/// counters it shows then start from the restored ones).
fn resume_note(run_id: &str, earlier: &EarlierSessions) -> String {
    let buffer = match &earlier.snapshot {
        Some(path) => format!("the replay buffer from {}", path.display()),
        None => "an empty replay buffer (no snapshot was written)".to_string(),
    };
    let learner = match earlier.cut {
        Some(rows) => format!(
            "the learner from the consistent cut at {rows} env steps (the actors step back to it)"
        ),
        None => "the learner from its last checkpoint".to_string(),
    };
    format!(
        "resuming run {run_id} as its session {}: {learner}, {buffer}",
        earlier.sessions.len() + 1
    )
}

/// The run's shape, read from one env built from the topology's env section.
pub fn resolve_shape(topology: &Topology) -> Result<RunShape, shmrl_envs::EnvError> {
    let env = shmrl_envs::make(&topology.env.id, &topology.env.params)?;
    let action_space = env.action_space();
    Ok(RunShape {
        env_id: topology.env.id.clone(),
        obs_dim: env.observation_space().dim(),
        action_dim: action_space.dim(),
        discrete_actions: match action_space {
            shmrl_envs::Space::Discrete(n) => Some(n),
            shmrl_envs::Space::Box { .. } => None,
        },
    })
}

/// Loads and validates a topology, including its env section (which only the env crate knows).
pub fn load_topology(path: &Path, overrides: &[String]) -> Result<(Topology, RunShape)> {
    let topology = Topology::load(path, overrides)?;
    let shape =
        resolve_shape(&topology).map_err(|e| anyhow!("topology {}: [env] {e}", path.display()))?;
    Ok((topology, shape))
}

/// The run's processes on this host.
struct Fleet {
    replay: Proc,
    learner: Proc,
    /// This host's actors, and their indices.
    actors: Vec<Proc>,
    actor_ids: Vec<usize>,
    /// A run across hosts: this host's bridge, and the actor hosts whose reports it awaits.
    bridge: Option<Proc>,
    remote_hosts: Vec<String>,
}

impl Fleet {
    /// The replay server first (until it publishes its statistics, i.e. is subscribed and
    /// ready), then the learner and the actors; a resumed run's processes go on from the
    /// `earlier` sessions' lives and the replay snapshot.
    fn start(
        opts: &LaunchOptions,
        folder: &RunFolder,
        topology: &Topology,
        watch: &Watch,
        earlier: &EarlierSessions,
    ) -> Result<Fleet> {
        let restore: Vec<String> = match &earlier.snapshot {
            Some(path) => vec!["--restore".into(), path.display().to_string()],
            None => Vec::new(),
        };
        let mut replay = folder.spawn(
            opts,
            ("replay-server", "replay-server"),
            &restore,
            Placement {
                cpu: topology.replay.cpu,
                nice: topology.replay.nice,
            },
            Vec::new(),
        )?;
        let waited = Instant::now();
        while latest(&watch.replay_stats).is_none() {
            if let Some(status) = replay.poll() {
                bail!(
                    "replay-server exited during start-up ({status}):\n{}",
                    replay.log_tail()
                );
            }
            if waited.elapsed() > Duration::from_secs(60)
                || !watch.node.wait(Duration::from_millis(5))
            {
                replay.stop(Duration::from_secs(5));
                bail!(
                    "replay-server not ready within 60 s:\n{}",
                    replay.log_tail()
                );
            }
        }
        let resume_cut: Vec<String> = match earlier.cut {
            Some(rows) => vec!["--resume-cut".into(), rows.to_string()],
            None => Vec::new(),
        };
        let learner = folder.spawn(
            opts,
            ("learner", "learner"),
            &resume_cut,
            Placement {
                cpu: topology.learner.cpu,
                nice: 0,
            },
            earlier.learner_lives_ended.clone(),
        )?;
        let (bridge, remote_hosts) = match crate::hosts::learner_bridge_args(topology, folder) {
            Some((args, remote_hosts)) => (Some(folder.spawn_bridge(opts, args)?), remote_hosts),
            None => (None, Vec::new()),
        };
        let actor_ids = crate::hosts::local_actors(topology);
        let mut actors = Vec::new();
        for &i in &actor_ids {
            let mut extra = vec!["--index".to_string(), i.to_string()];
            for (idx, args) in &opts.actor_extra_args {
                if *idx == i {
                    extra.extend(args.iter().cloned());
                }
            }
            let placement = Placement::actor(topology, i);
            let role = format!("actor-{i}");
            actors.push(folder.spawn(
                opts,
                (&role, "actor"),
                &extra,
                placement,
                earlier.actor(i),
            )?);
        }
        Ok(Fleet {
            replay,
            learner,
            actors,
            actor_ids,
            bridge,
            remote_hosts,
        })
    }

    /// A replay server killed by a signal starts again from the latest snapshot (`snapshot`,
    /// when one was written; else empty), while the learner waits for batches and the actors
    /// go on sending: rows that arrive at no server, or only at the dead one after its last
    /// snapshot, are counted lost by the new one from the sequence gaps.
    fn check_replay(&mut self, progress: &mut Progress, snapshot: &Path) -> Result<Option<String>> {
        let replay = &mut self.replay;
        if let Some(due) = replay.restart_due {
            if Instant::now() >= due {
                let restore = replay.args.iter().any(|a| a == "--restore");
                let extra = match snapshot.exists() && !restore {
                    true => vec!["--restore".to_string(), snapshot.display().to_string()],
                    false => Vec::new(),
                };
                replay.restart_with(&extra)?;
            }
            return Ok(None);
        }
        let Some(status) = replay.poll() else {
            return Ok(None);
        };
        use std::os::unix::process::ExitStatusExt;
        if status.signal().is_none() || replay.restarts >= MAX_REPLAY_RESTARTS {
            return Ok(Some(format!(
                "replay-server failed ({status}):\n{}",
                replay.log_tail()
            )));
        }
        let wait = restart_backoff(replay.restarts);
        progress.note(&format!(
            "replay-server exited ({status}); restarting it from {} in {wait:?} ({} of {MAX_REPLAY_RESTARTS})",
            if snapshot.exists() { "its latest snapshot" } else { "empty (no snapshot yet)" },
            replay.restarts + 1
        ));
        replay.restart_due = Some(Instant::now() + wait);
        Ok(None)
    }

    /// One look at every process: None while the run goes on, Some(failure or None) once it
    /// ends. An actor that exits is restarted up to MAX_ACTOR_RESTARTS times; a learner or a
    /// replay server killed by a signal up to MAX_LEARNER_RESTARTS and MAX_REPLAY_RESTARTS.
    fn check(
        &mut self,
        progress: &mut Progress,
        snapshot: &Path,
    ) -> Result<Option<Option<String>>> {
        if let Some(due) = self.learner.restart_due {
            if Instant::now() >= due {
                self.learner.restart()?;
            }
        } else if let Some(status) = self.learner.poll() {
            if status.success() {
                return Ok(Some(None));
            }
            // Killed (a signal): the next life resumes from `checkpoints/last` while the actors
            // act on the weights they hold. An error exit would only repeat itself.
            use std::os::unix::process::ExitStatusExt;
            if status.signal().is_none() || self.learner.restarts >= MAX_LEARNER_RESTARTS {
                return Ok(Some(Some(format!(
                    "learner failed ({status}):\n{}",
                    self.learner.log_tail()
                ))));
            }
            let wait = restart_backoff(self.learner.restarts);
            progress.note(&format!(
                "learner exited ({status}); restarting it from its last checkpoint in {wait:?} ({} of {MAX_LEARNER_RESTARTS})",
                self.learner.restarts + 1
            ));
            self.learner.restart_due = Some(Instant::now() + wait);
        }
        if let Some(failure) = self.check_replay(progress, snapshot)? {
            return Ok(Some(Some(failure)));
        }
        if let Some(bridge) = &mut self.bridge {
            if let Some(status) = bridge.poll() {
                return Ok(Some(Some(format!(
                    "the bridge to the actor hosts failed ({status}):\n{}",
                    bridge.log_tail()
                ))));
            }
        }
        Ok(check_actors(&mut self.actors, progress)?.map(Some))
    }

    /// Stops the learner first (it writes the last checkpoint), then the actors, then the
    /// replay server; returns the first failure among `failure` and their exits.
    fn stop(&mut self, folder_dir: &Path, mut failure: Option<String>) -> Option<String> {
        let learner_status = self.learner.stop(Duration::from_secs(120));
        for actor in self.actors.iter_mut() {
            actor.signal(libc::SIGINT);
        }
        for actor in self.actors.iter_mut() {
            actor.stop(Duration::from_secs(20));
        }
        if let Some(bridge) = &mut self.bridge {
            // The remote actors stop when the learner's final status reaches them, once the
            // replay server has counted their last chunks; their hosts' reports come last.
            let patience = match failure {
                None => crate::hosts::HOST_REPORTS_PATIENCE,
                Some(_) => Duration::from_secs(5),
            };
            crate::hosts::await_host_reports(folder_dir, &self.remote_hosts, patience);
            bridge.stop(Duration::from_secs(10));
        }
        let replay_status = self.replay.stop(Duration::from_secs(20));
        if failure.is_none() && !learner_status.success() {
            failure = Some(format!(
                "learner failed ({learner_status}):\n{}",
                self.learner.log_tail()
            ));
        }
        if failure.is_none() && !replay_status.success() {
            // Killed inside its restart's backoff, as the learner reached the budget: what it
            // got after its last snapshot was never counted, so the run cannot reconcile.
            let when = if self.replay.restart_due.is_some() {
                " and the run ended before its restart was due"
            } else {
                ""
            };
            failure = Some(format!(
                "replay-server failed ({replay_status}){when}:\n{}",
                self.replay.log_tail()
            ));
        }
        failure
    }
}

pub fn launch(opts: LaunchOptions) -> Result<RunOutcome> {
    let started = Instant::now();
    if opts.resume.is_none() {
        let (topology, shape) = load_topology(&opts.topology_path, &opts.overrides)?;
        if !topology.hosts.is_empty() {
            match crate::hosts::part(&opts, &topology)? {
                Part::AllInNamespaces => {
                    return crate::namespaces::run_in_namespaces(&opts, &topology)
                }
                Part::ActorHost(name) => {
                    return crate::hosts::run_actor_host(&opts, &topology, &shape, &name)
                }
                Part::LearnerHost => {}
            }
        }
    }
    let (topology, shape, folder, earlier) = match &opts.resume {
        Some(dir) => {
            let stored = dir.join("topology.toml");
            if !stored.exists() {
                bail!(
                    "--resume {}: no topology.toml there (not a run folder?)",
                    dir.display()
                );
            }
            let (before, _) = load_topology(&stored, &[])?;
            if !before.hosts.is_empty() {
                bail!(
                    "--resume {}: a run across hosts cannot be resumed yet (docs/hosts.md)",
                    dir.display()
                );
            }
            let (topology, shape) = load_topology(&stored, &opts.overrides)?;
            let (was, now) = (
                before.run_spec(shape.obs_dim, shape.action_dim),
                topology.run_spec(shape.obs_dim, shape.action_dim),
            );
            if was.hash() != now.hash() || before.actors.count != topology.actors.count {
                bail!(
                    "--resume {}: the overrides change the run ({} with {} actors, was {} with \
                     {} actors); a resumed run keeps its spec and its actors (budgets, \
                     evaluation and learner settings may change)",
                    dir.display(),
                    now.describe(),
                    topology.actors.count,
                    was.describe(),
                    before.actors.count
                );
            }
            let mut earlier = EarlierSessions::read(dir, topology.actors.count)?;
            if topology.run.deterministic {
                earlier.from_cut(dir)?;
            }
            let folder = RunFolder::reopen(dir, &topology, &shape)?;
            (topology, shape, folder, earlier)
        }
        None => {
            let (topology, shape) = load_topology(&opts.topology_path, &opts.overrides)?;
            let folder = RunFolder::create(&opts, &topology, &shape)?;
            (topology, shape, folder, EarlierSessions::default())
        }
    };
    let spec = topology.run_spec(shape.obs_dim, shape.action_dim);
    tracing::info!("run {}: {}", folder.run_id, spec.describe());
    let watch = Watch::connect(&folder.run_id, "launcher")?;
    if opts.resume.is_some() {
        tracing::info!(
            "resuming run {} after {} earlier session(s); replay snapshot: {:?}",
            folder.run_id,
            earlier.sessions.len(),
            earlier.snapshot
        );
    }
    let mut fleet = Fleet::start(&opts, &folder, &topology, &watch, &earlier)?;

    let mut progress = Progress::new(&topology, opts.show_progress);
    if opts.resume.is_some() {
        progress.note(&resume_note(&folder.run_id, &earlier));
    }
    let mut interrupted = false;
    let failure = loop {
        if !watch.node.wait(Duration::from_millis(50)) {
            interrupted = true;
            progress.note("Ctrl-C: stopping the run cleanly (learner, actors, replay server)");
            break None;
        }
        watch.report_to(&mut progress);
        let snapshot = folder.dir.join(shmrl_proto::reports::REPLAY_SNAPSHOT);
        if let Some(failure) = fleet.check(&mut progress, &snapshot)? {
            break failure;
        }
    };
    progress.finish();
    let failure = fleet.stop(&folder.dir, failure);
    let train_end = Instant::now();

    let mut lives_ended: Vec<Vec<String>> = vec![Vec::new(); topology.actors.count];
    for (&id, actor) in fleet.actor_ids.iter().zip(&fleet.actors) {
        lives_ended[id] = actor.ended.clone();
    }
    let summary = summary::write(&summary::SummaryInput {
        run_id: &folder.run_id,
        run_dir: &folder.dir,
        topology: &topology,
        lives_ended: &lives_ended,
        learner_lives_ended: &fleet.learner.ended,
        replay_lives_ended: &fleet.replay.ended,
        interrupted,
        failure: failure.as_deref(),
        train_seconds: train_end.duration_since(started).as_secs_f64(),
        started,
        plots: opts.plots,
        earlier_sessions: opts.resume.as_ref().map(|_| earlier.sessions.as_slice()),
    })?;
    if let Some(f) = failure {
        bail!(
            "run {} failed: {f}\n(summary: {})",
            folder.run_id,
            folder.dir.join("summary.json").display()
        );
    }
    Ok(RunOutcome {
        run_dir: folder.dir,
        summary,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    #[test]
    fn a_resumed_run_says_which_session_it_is_and_where_its_buffer_comes_from() {
        let mut earlier = EarlierSessions {
            actor_lives_ended: vec![vec!["exited 0".into()]],
            learner_lives_ended: vec!["exited 0".into()],
            snapshot: Some(PathBuf::from("runs/r/replay/snapshot.bin")),
            cut: None,
            sessions: vec![serde_json::json!({"stop_reason": "interrupted"})],
        };
        assert_eq!(
            resume_note("r", &earlier),
            "resuming run r as its session 2: the learner from its last checkpoint, \
             the replay buffer from runs/r/replay/snapshot.bin"
        );
        earlier.snapshot = None;
        assert!(resume_note("r", &earlier)
            .ends_with("an empty replay buffer (no snapshot was written)"));
        earlier.snapshot = Some(PathBuf::from("runs/r/replay/cut-2048.bin"));
        earlier.cut = Some(2048);
        assert_eq!(
            resume_note("r", &earlier),
            "resuming run r as its session 2: the learner from the consistent cut at 2048 env \
             steps (the actors step back to it), the replay buffer from runs/r/replay/cut-2048.bin"
        );
    }
}
