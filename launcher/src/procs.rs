//! One supervised process: its placement (CPU, nice level), its lives (restarted with
//! `--life N` after a backoff), its log, and how each life ended.

use crate::progress::Progress;
use anyhow::{bail, Context, Result};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// Where a process runs: the CPU it is pinned to, and its nice level (a process that should
/// yield its core to the learner's second thread gets a positive one).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Placement {
    pub(crate) cpu: Option<usize>,
    pub(crate) nice: i32,
}

impl Placement {
    /// Actor `index`'s: pinned to `actors.cpus[index % len]` (none when empty), at `actors.nice`.
    pub(crate) fn actor(topology: &shmrl_proto::Topology, index: usize) -> Placement {
        let cpus = &topology.actors.cpus;
        Placement {
            cpu: (!cpus.is_empty()).then(|| cpus[index % cpus.len()]),
            nice: topology.actors.nice,
        }
    }
}

pub(crate) struct Proc {
    pub(crate) role: String,
    pub(crate) args: Vec<String>,
    pub(crate) binary: PathBuf,
    pub(crate) placement: Placement,
    pub(crate) log: PathBuf,
    pub(crate) child: Child,
    /// The life this session's first start has: 0, or the lives of earlier sessions of a
    /// resumed run.
    pub(crate) first_life: u32,
    pub(crate) restarts: u32,
    pub(crate) status: Option<ExitStatus>,
    /// How each life ended, in life order, earlier sessions' lives first (the running life is
    /// not in it yet).
    pub(crate) ended: Vec<String>,
    /// When the exited process starts its next life.
    pub(crate) restart_due: Option<Instant>,
}

pub(crate) const MAX_ACTOR_RESTARTS: u32 = 3;

/// The wait before an actor's next life: 0.25 s, then doubling (0.5 s, 1 s), so a crash loop
/// does not spin while one crash is back within well under 2 s.
pub(crate) fn restart_backoff(restarts: u32) -> Duration {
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

    pub(crate) fn life(&self) -> u32 {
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
    pub(crate) fn note_end(&mut self, status: ExitStatus) {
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
    pub(crate) fn restart(&mut self) -> Result<()> {
        self.restart_with(&[])
    }

    /// [`Self::restart`] with `extra` arguments for this life.
    pub(crate) fn restart_with(&mut self, extra: &[String]) -> Result<()> {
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
