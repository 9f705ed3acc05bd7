//! Starting, supervising and stopping the processes of one run.
//!
//! Children get their own process group, so a Ctrl-C in the terminal reaches only the
//! launcher, which then stops them in the order that loses nothing: the learner first (it
//! saves its last checkpoint), then the actors (each waits until the replay server has counted
//! every chunk it sent), then the replay server.

use crate::hosts::Part;
use crate::progress::Progress;
use crate::resume::EarlierSessions;
use crate::summary;
use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::port::subscriber::Subscriber;
use shmrl_proto::channels::{latest, Ipc, RunNode};
use shmrl_proto::shape::RunShape;
use shmrl_proto::wire::{EpisodeRecord, LearnerStatus, ReplayStats};
use shmrl_proto::Topology;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

pub struct LaunchOptions {
    pub topology_path: PathBuf,
    pub overrides: Vec<String>,
    pub runs_dir: PathBuf,
    pub run_id: Option<String>,
    /// Folder holding the `actor`, `replay-server` and `learner` binaries.
    pub bin_dir: PathBuf,
    /// Extra arguments per actor index (fault injection in tests).
    pub actor_extra_args: Vec<(usize, Vec<String>)>,
    pub show_progress: bool,
    /// Make the plots through the project's Python (skipped when it is missing).
    pub plots: bool,
    /// Continue this stopped or crashed run (its folder) instead of starting one; the topology
    /// is the one it stored, with `overrides` on top.
    pub resume: Option<PathBuf>,
    /// The host of a topology with `[hosts]` this launcher runs (`shmrl host --name`); None:
    /// every host, each in a network namespace of this machine (`shmrl run`).
    pub host: Option<String>,
}

pub struct RunOutcome {
    pub run_dir: PathBuf,
    pub summary: serde_json::Value,
}

/// Where a process runs: the CPU it is pinned to, and its nice level (a process that should
/// yield its core to the learner's second thread gets a positive one).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Placement {
    pub(crate) cpu: Option<usize>,
    pub(crate) nice: i32,
}

pub(crate) struct Proc {
    pub(crate) role: String,
    args: Vec<String>,
    binary: PathBuf,
    placement: Placement,
    log: PathBuf,
    child: Child,
    /// The life this session's first start has: 0, or the lives of earlier sessions of a
    /// resumed run.
    first_life: u32,
    restarts: u32,
    status: Option<ExitStatus>,
    /// How each life ended, in life order, earlier sessions' lives first (the running life is
    /// not in it yet).
    pub(crate) ended: Vec<String>,
    /// When the exited process starts its next life.
    restart_due: Option<Instant>,
}

const MAX_ACTOR_RESTARTS: u32 = 3;
/// A learner killed by a signal is restarted from its last checkpoint at most this often.
const MAX_LEARNER_RESTARTS: u32 = 3;
/// A replay server killed by a signal is restarted from its latest snapshot at most this often.
const MAX_REPLAY_RESTARTS: u32 = 3;

/// The wait before an actor's next life: 0.25 s, then doubling (0.5 s, 1 s), so a crash loop
/// does not spin while one crash is back within well under 2 s.
fn restart_backoff(restarts: u32) -> Duration {
    Duration::from_millis(250 << restarts.min(3))
}

impl Proc {
    /// Starts life `earlier.len()`: `earlier` says how the lives of earlier sessions ended.
    pub(crate) fn spawn(
        role: &str,
        binary: &Path,
        args: Vec<String>,
        placement: Placement,
        log: PathBuf,
        earlier: Vec<String>,
    ) -> Result<Proc> {
        let first_life = earlier.len() as u32;
        let child = spawn_child(binary, &with_life(&args, first_life), placement, &log)?;
        Ok(Proc {
            role: role.to_string(),
            args,
            binary: binary.to_path_buf(),
            placement,
            log,
            child,
            first_life,
            restarts: 0,
            status: None,
            ended: earlier,
            restart_due: None,
        })
    }

    fn life(&self) -> u32 {
        self.first_life + self.restarts
    }

    pub(crate) fn poll(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            if let Ok(Some(status)) = self.child.try_wait() {
                self.status = Some(status);
            }
        }
        if let Some(status) = self.status {
            self.note_end(status);
        }
        self.status
    }

    /// Records how the running life ended, once.
    fn note_end(&mut self, status: ExitStatus) {
        if self.ended.len() == self.life() as usize {
            self.ended.push(status.to_string());
        }
    }

    pub(crate) fn signal(&self, signal: i32) {
        if self.status.is_none() {
            // SAFETY: kill(2) on our own child's pid.
            unsafe {
                libc::kill(self.child.id() as i32, signal);
            }
        }
    }

    /// SIGINT, then wait; SIGKILL after `grace`.
    pub(crate) fn stop(&mut self, grace: Duration) -> ExitStatus {
        if let Some(s) = self.poll() {
            return s;
        }
        self.signal(libc::SIGINT);
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline {
            if let Some(s) = self.poll() {
                return s;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        tracing::warn!("{} did not stop within {:?}; killing it", self.role, grace);
        let _ = self.child.kill();
        let s = self.child.wait().expect("wait on killed child");
        self.status = Some(s);
        self.note_end(s);
        s
    }

    /// Starts the next life, which knows its number (`--life`).
    fn restart(&mut self) -> Result<()> {
        self.restart_with(&[])
    }

    /// [`Self::restart`] with `extra` arguments for this life.
    fn restart_with(&mut self, extra: &[String]) -> Result<()> {
        self.restarts += 1;
        let args = with_life(&[self.args.as_slice(), extra].concat(), self.life());
        self.child = spawn_child(&self.binary, &args, self.placement, &self.log)?;
        self.status = None;
        self.restart_due = None;
        Ok(())
    }

    /// The process's last error (`Error: …` up to its backtrace, which RUST_BACKTRACE adds),
    /// or else the last 8 lines of its log.
    pub(crate) fn log_tail(&self) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        if let Some(start) = lines.iter().rposition(|l| l.starts_with("Error: ")) {
            let error: Vec<&str> = lines[start..]
                .iter()
                .take_while(|l| !l.starts_with("Stack backtrace:"))
                .take(12)
                .copied()
                .collect();
            return error.join("\n");
        }
        lines[lines.len().saturating_sub(8)..].join("\n")
    }
}

/// `args`, plus `--life N` after the first life.
fn with_life(args: &[String], life: u32) -> Vec<String> {
    let mut args = args.to_vec();
    if life > 0 {
        args.extend(["--life".to_string(), life.to_string()]);
    }
    args
}

fn spawn_child(binary: &Path, args: &[String], placement: Placement, log: &Path) -> Result<Child> {
    if !binary.exists() {
        bail!(
            "{} not found: build it with `cargo build --release` (deploy/run does)",
            binary.display()
        );
    }
    let out = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    let mut cmd = Command::new(binary);
    cmd.args(args)
        .stdin(Stdio::null())
        .stdout(out.try_clone()?)
        .stderr(out)
        .process_group(0);
    let launcher = std::process::id() as libc::pid_t;
    // SAFETY: only async-signal-safe libc calls between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            // A launcher that dies (kill -9 included) takes its run down cleanly: each process
            // gets the SIGINT of Ctrl-C, so the learner still writes its last checkpoint.
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGINT) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if libc::getppid() != launcher {
                libc::raise(libc::SIGINT);
            }
            if placement.nice != 0 && libc::setpriority(libc::PRIO_PROCESS, 0, placement.nice) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            if let Some(cpu) = placement.cpu {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                libc::CPU_SET(cpu, &mut set);
                if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
            }
            Ok(())
        });
    }
    cmd.spawn()
        .with_context(|| format!("starting {} ({placement:?})", binary.display()))
}

/// One look at a host's actors: an actor that exits is restarted after a backoff, up to
/// MAX_ACTOR_RESTARTS times; Some(failure) past that.
pub(crate) fn check_actors(actors: &mut [Proc], progress: &mut Progress) -> Result<Option<String>> {
    for actor in actors.iter_mut() {
        if let Some(due) = actor.restart_due {
            if Instant::now() >= due {
                actor.restart()?;
            }
            continue;
        }
        let Some(status) = actor.poll() else {
            continue;
        };
        if actor.restarts >= MAX_ACTOR_RESTARTS {
            return Ok(Some(format!(
                "{} failed {} times; last ({status}):\n{}",
                actor.role,
                actor.restarts + 1,
                actor.log_tail()
            )));
        }
        let wait = restart_backoff(actor.restarts);
        progress.note(&format!(
            "{} exited ({status}); restarting it in {wait:?} ({} of {MAX_ACTOR_RESTARTS})",
            actor.role,
            actor.restarts + 1
        ));
        actor.restart_due = Some(Instant::now() + wait);
    }
    Ok(None)
}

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

/// Seconds since the epoch as `YYYYMMDD-HHMMSS` (UTC).
pub fn timestamp() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + (m <= 2) as i64;
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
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

/// The channels the launcher watches: readiness, progress and the episode stream.
struct Watch {
    node: RunNode,
    replay_stats: Subscriber<Ipc, ReplayStats, ()>,
    learner_status: Subscriber<Ipc, LearnerStatus, ()>,
    episodes: Subscriber<Ipc, EpisodeRecord, ()>,
}

impl Watch {
    fn connect(run_id: &str) -> Result<Watch> {
        let node = RunNode::create(run_id, "launcher")?;
        let replay_stats = node
            .replay_stats()?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("replay stats subscriber: {e:?}"))?;
        let learner_status = node
            .learner_status()?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("learner status subscriber: {e:?}"))?;
        let episodes = node
            .episodes()?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("episode subscriber: {e:?}"))?;
        Ok(Watch {
            node,
            replay_stats,
            learner_status,
            episodes,
        })
    }

    /// Hands what arrived to the progress line.
    fn report_to(&self, progress: &mut Progress) {
        while let Ok(Some(ep)) = self.episodes.receive() {
            progress.episode(ep.payload());
        }
        if let Some(s) = latest(&self.replay_stats) {
            progress.replay(&s);
        }
        if let Some(s) = latest(&self.learner_status) {
            progress.learner(&s);
        }
        progress.tick();
    }
}

/// The run's folder, its resolved topology and shape, and the arguments every process gets.
pub(crate) struct RunFolder {
    pub(crate) run_id: String,
    pub(crate) dir: PathBuf,
    pub(crate) logs: PathBuf,
    common_args: Vec<String>,
}

impl RunFolder {
    fn create(opts: &LaunchOptions, topology: &Topology, shape: &RunShape) -> Result<RunFolder> {
        let run_id = opts.run_id.clone().unwrap_or_else(|| {
            format!(
                "{}-s{}-{}",
                topology.run.name,
                topology.run.seed,
                timestamp()
            )
        });
        RunFolder::at(opts.runs_dir.join(&run_id), run_id, topology, shape)
    }

    /// The folder of a run to resume: its id is the folder's name; the topology (with this
    /// session's overrides) and the shape are written again.
    fn reopen(dir: &Path, topology: &Topology, shape: &RunShape) -> Result<RunFolder> {
        let run_id = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .ok_or_else(|| anyhow!("--resume {}: not a run folder", dir.display()))?;
        RunFolder::at(dir.to_path_buf(), run_id, topology, shape)
    }

    pub(crate) fn at(
        dir: PathBuf,
        run_id: String,
        topology: &Topology,
        shape: &RunShape,
    ) -> Result<RunFolder> {
        let logs = dir.join("logs");
        std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
        let resolved = dir.join("topology.toml");
        std::fs::write(&resolved, toml::to_string(topology)?)
            .with_context(|| format!("writing {}", resolved.display()))?;
        let shape_path = dir.join("shape.json");
        shape
            .save(&shape_path)
            .with_context(|| format!("writing {}", shape_path.display()))?;
        let common_args = [
            "--run-id",
            &run_id,
            "--topology",
            &resolved.display().to_string(),
            "--run-dir",
            &dir.display().to_string(),
            "--shape",
            &shape_path.display().to_string(),
        ]
        .map(String::from)
        .to_vec();
        Ok(RunFolder {
            run_id,
            dir,
            logs,
            common_args,
        })
    }

    pub(crate) fn spawn(
        &self,
        opts: &LaunchOptions,
        (role, binary): (&str, &str),
        extra: &[String],
        placement: Placement,
        earlier_lives: Vec<String>,
    ) -> Result<Proc> {
        let args = [self.common_args.as_slice(), extra].concat();
        Proc::spawn(
            role,
            &opts.bin_dir.join(binary),
            args,
            placement,
            self.logs.join(format!("{role}.log")),
            earlier_lives,
        )
    }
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
            Some((args, remote_hosts)) => {
                let bridge = Proc::spawn(
                    "bridge",
                    &opts.bin_dir.join("bridge"),
                    args,
                    Placement::default(),
                    folder.logs.join("bridge.log"),
                    Vec::new(),
                )?;
                (Some(bridge), remote_hosts)
            }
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
            let cpus = &topology.actors.cpus;
            let placement = Placement {
                cpu: (!cpus.is_empty()).then(|| cpus[i % cpus.len()]),
                nice: topology.actors.nice,
            };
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
            failure = Some(format!(
                "replay-server failed ({replay_status}):\n{}",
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
                Part::AllInNamespaces => return crate::hosts::run_in_namespaces(&opts, &topology),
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
    let watch = Watch::connect(&folder.run_id)?;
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

    /// Field 19 of /proc/self/stat is the nice level; field 39 the CPU the process last ran on.
    fn stat_fields_of_a_child(placement: Placement) -> (String, String) {
        let log = std::env::temp_dir().join(format!("shmrl-placement-{}.log", std::process::id()));
        let _ = std::fs::remove_file(&log);
        let script = "read -r line < /proc/self/stat; set -- ${line##*) }; shift 16; \
                      nice=$1; shift 20; echo \"$nice $1\"";
        let mut child = spawn_child(
            Path::new("/bin/sh"),
            &["-c".into(), script.into()],
            placement,
            &log,
        )
        .unwrap();
        assert!(child.wait().unwrap().success());
        let text = std::fs::read_to_string(&log).unwrap();
        std::fs::remove_file(&log).unwrap();
        let mut fields = text.split_whitespace().map(str::to_string);
        (fields.next().unwrap(), fields.next().unwrap())
    }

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

    #[test]
    fn a_child_starts_with_its_nice_level_and_on_its_cpu() {
        // SAFETY: getpriority only reads this process's nice level.
        let own = unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) };
        let (nice, _) = stat_fields_of_a_child(Placement::default());
        assert_eq!(nice, own.to_string(), "nice 0 leaves the launcher's level");
        let (nice, cpu) = stat_fields_of_a_child(Placement {
            cpu: Some(0),
            nice: 7,
        });
        assert_eq!((nice.as_str(), cpu.as_str()), ("7", "0"));
    }
}
