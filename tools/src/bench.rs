//! Throughput benchmarks. `deploy/bench [SUITE]` builds the binaries and calls
//! `shmrl bench suite SUITE`; every figure is printed beside a baseline measured in the same run,
//! and the ratio. Stages:
//!
//! - **env**: `quadrotor-lqr` and `quadrotor` steps per CPU-second (one thread, fixed action,
//!   reset on episode end) against the same step written in numpy
//!   (`deploy/benchmarks/quadrotor_numpy.py`, which rebuilds the LQR matrices every step as the
//!   notebook does). Both sides step in rounds of the same number of steps.
//! - **env_intersection**: `intersection` steps per CPU-second against highway-env 1.12.1's
//!   `intersection-v0` (`bench/intersection.rs`).
//! - **transport**: transitions/s from 1 and 2 synthetic publisher processes (`shmrl bench
//!   publish`, the actor's publishing path with pre-filled chunks) to a real `replay-server`
//!   over iceoryx2 shared memory, against an in-process copy of the same chunks into a ring of
//!   the same capacity (the memory-bandwidth bound). Published = received + refused is
//!   reconciled from the processes' JSON reports; the difference is printed as lost.
//! - **actor_env_steps**: the same with real `actor` processes stepping `quadrotor` (random
//!   actions: no learner runs), against in-process `quadrotor` steps with random actions.
//! - **learner**: DDPG / TD3 updates/s (`bench_updates`, tch) against the same update in
//!   PyTorch (`deploy/benchmarks/torch_updates.py`), one intra-op thread each, one after the
//!   other.
//! - **replay**: batch sampling, priority updates and inserts of the replay buffer in this
//!   process, uniform and prioritized, at 10 k / 100 k / 1 M (`bench/replay.rs`).
//!
//! Results: `<out>/<suite>-<timestamp>.json` (and `latest-<suite>.json`), a list of
//! `{"stage", "figure", "unit", "baseline", "baseline_figure", "ratio"}`, plus
//! `<out>/<suite>-<timestamp>.md` with the table and the details.

mod half_cheetah;
mod hosts;
mod intersection;
mod replay;
mod soak;

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use shmrl_actor::transition_publisher::TransitionPublisher;
use shmrl_proto::channels::{latest, Ipc, RunNode};
use shmrl_proto::wire::{ReplayStats, RowLayout, Transition};
use shmrl_proto::Topology;
use std::fs::File;
use std::io::Write;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// `shmrl bench`: throughput benchmarks, each figure beside a baseline measured in the same run.
#[derive(Parser)]
#[command(name = "shmrl bench")]
struct BenchCli {
    #[command(subcommand)]
    command: BenchCmd,
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Run a suite (all, env, transport, learner, replay, e2e; hosts, as root, apart): table on
    /// stdout, JSON + markdown in --out.
    Suite(SuiteArgs),
    /// Time one env's step in this process (one thread); prints JSON.
    EnvSteps(EnvStepsArgs),
    /// A synthetic transition publisher process (the actor's publishing path, pre-filled chunks).
    Publish(PublishArgs),
    /// A long run of many actors: each process's memory growth, rows lost, learner stalls.
    Soak(soak::SoakArgs),
}

#[derive(Args)]
struct SuiteArgs {
    /// all, env, transport, learner, replay, e2e or hosts (root; not in all).
    #[arg(default_value = "all")]
    suite: String,
    /// Results folder.
    #[arg(long, default_value = "bench/results")]
    out: PathBuf,
    /// Folder of replay-server, actor and bench_updates (default: beside this binary).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Python with numpy for the env baseline (default: $SHMRL_PYTHON, else python3).
    #[arg(long)]
    python: Option<String>,
    /// Python with the full torch==2.11.0 for the learner baseline.
    #[arg(long, default_value = ".venv-bench/bin/python")]
    torch_python: PathBuf,
    /// Folder of quadrotor_numpy.py and torch_updates.py.
    #[arg(long, default_value = "deploy/benchmarks")]
    scripts: PathBuf,
    /// Length of every timed section, seconds.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Steps per round of the env stage (both sides step whole rounds).
    #[arg(long, default_value_t = 20_000)]
    env_round: u64,
    /// Transitions per chunk of the transport stage.
    #[arg(long, default_value_t = 1024)]
    chunk_size: usize,
    /// Replay capacity (transitions) of the transport stages and of the copy baseline.
    #[arg(long, default_value_t = 1 << 20)]
    capacity: usize,
    /// Envs per actor process in the actor_env_steps stage (local-2core.toml has 4).
    #[arg(long, default_value_t = 4)]
    actor_envs: usize,
    /// Transitions per chunk in the actor_env_steps stage (local-2core.toml has 32).
    #[arg(long, default_value_t = 32)]
    actor_chunk_size: usize,
    /// Learner stage: runs of each side, interleaved; the median of each is tabled, with the
    /// spread of the run-by-run ratios.
    #[arg(long, default_value_t = 3)]
    repeats: usize,
}

#[derive(Args)]
struct EnvStepsArgs {
    #[arg(long, default_value = "quadrotor-lqr")]
    env: String,
    /// Fixed action, comma-separated (default: zeros).
    #[arg(long)]
    action: Option<String>,
    /// Uniformly random actions in [-1, 1] instead of a fixed one.
    #[arg(long)]
    random_actions: bool,
    #[arg(long, default_value_t = 20_000)]
    round: u64,
    #[arg(long, default_value_t = 2.0)]
    min_seconds: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Args)]
struct PublishArgs {
    #[arg(long)]
    run_id: String,
    #[arg(long)]
    topology: PathBuf,
    /// Actor id used in the headers (0-based).
    #[arg(long)]
    index: usize,
    /// Folder for actor-<index>.json at exit.
    #[arg(long)]
    run_dir: PathBuf,
    /// The run's shape.json, as every process of a run gets it.
    #[arg(long)]
    shape: PathBuf,
    /// Stop by itself after this long even without SIGINT.
    #[arg(long, default_value_t = 300.0)]
    max_seconds: f64,
}

pub fn main(args: Vec<String>) -> Result<()> {
    let cli = match BenchCli::try_parse_from(std::iter::once("shmrl bench".to_string()).chain(args))
    {
        Ok(cli) => cli,
        Err(e)
            if matches!(
                e.kind(),
                clap::error::ErrorKind::DisplayHelp | clap::error::ErrorKind::DisplayVersion
            ) =>
        {
            print!("{e}");
            return Ok(());
        }
        Err(e) => bail!("{e}"),
    };
    match cli.command {
        BenchCmd::Suite(a) => suite(a),
        BenchCmd::EnvSteps(a) => {
            let action = match &a.action {
                Some(s) => Some(parse_floats(s).with_context(|| format!("--action {s:?}"))?),
                None => None,
            };
            let t = time_env(
                &a.env,
                action.as_deref(),
                a.random_actions,
                a.round,
                a.min_seconds,
                a.seed,
            )?;
            println!("{}", serde_json::to_string(&t)?);
            Ok(())
        }
        BenchCmd::Publish(a) => publish(a),
        BenchCmd::Soak(a) => soak::soak(a, &std::env::current_exe()?),
    }
}

fn parse_floats(s: &str) -> Result<Vec<f32>> {
    s.split(',')
        .map(|v| v.trim().parse::<f32>().map_err(|e| anyhow!("{v:?}: {e}")))
        .collect()
}

// ---------------------------------------------------------------------------------------------
// results

#[derive(Debug, Clone, Serialize)]
struct Row {
    stage: String,
    figure: f64,
    unit: String,
    baseline: String,
    baseline_figure: Option<f64>,
    ratio: Option<f64>,
}

impl Row {
    fn new(
        stage: &str,
        figure: f64,
        unit: &str,
        baseline: &str,
        baseline_figure: Option<f64>,
    ) -> Row {
        Row {
            stage: stage.to_string(),
            figure,
            unit: unit.to_string(),
            baseline: baseline.to_string(),
            baseline_figure,
            ratio: baseline_figure.filter(|b| *b > 0.0).map(|b| figure / b),
        }
    }
}

struct Report {
    rows: Vec<Row>,
    notes: Vec<String>,
}

impl Report {
    fn note(&mut self, line: String) {
        eprintln!("[bench]   {line}");
        self.notes.push(line);
    }
    fn push(&mut self, row: Row) {
        eprintln!(
            "[bench] {}: {} {} (baseline {}: {}; ratio {})",
            row.stage,
            fmt_num(row.figure),
            row.unit,
            row.baseline,
            row.baseline_figure
                .map(fmt_num)
                .unwrap_or_else(|| "n/a".into()),
            row.ratio.map(fmt_ratio).unwrap_or_else(|| "n/a".into()),
        );
        self.rows.push(row);
    }
}

fn fmt_num(x: f64) -> String {
    if x >= 1e6 {
        format!("{:.2} M", x / 1e6)
    } else if x >= 1e4 {
        format!("{:.1} k", x / 1e3)
    } else {
        format!("{x:.1}")
    }
}

fn fmt_ratio(r: f64) -> String {
    if r >= 100.0 {
        format!("{r:.0}×")
    } else {
        format!("{r:.2}×")
    }
}

fn markdown_table(rows: &[Row]) -> String {
    let mut s = String::from(
        "| stage | figure | unit | baseline | baseline figure | ratio |\n| --- | ---: | --- | --- | ---: | ---: |\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} |\n",
            r.stage,
            fmt_num(r.figure),
            r.unit,
            r.baseline,
            r.baseline_figure
                .map(fmt_num)
                .unwrap_or_else(|| "n/a".into()),
            r.ratio.map(fmt_ratio).unwrap_or_else(|| "n/a".into()),
        );
    }
    s
}

/// The goals of the suite, one line each, checked against this run's rows.
fn goal_lines(rows: &[Row]) -> Vec<String> {
    let mut out = Vec::new();
    let verdict = |ok: bool| if ok { "met" } else { "NOT met" };
    for r in rows {
        let line = match r.stage.as_str() {
            "env_half_cheetah" => r.ratio.map(|x| {
                format!(
                    "{}: ≥ 0.95 of the raw MuJoCo bound — {} ({})",
                    r.stage,
                    verdict(x >= 0.95),
                    fmt_ratio(x)
                )
            }),
            "env_quadrotor_lqr" => r.ratio.map(|x| {
                format!(
                    "{}: ≥ 500× the numpy notebook step — {} ({})",
                    r.stage,
                    verdict(x >= 500.0),
                    fmt_ratio(x)
                )
            }),
            intersection::STAGE => intersection::goal_line(r),
            s if s.starts_with("transport_") => Some(format!(
                "{}: ≥ 5 M transitions/s — {} ({} /s)",
                r.stage,
                verdict(r.figure >= 5e6),
                fmt_num(r.figure)
            )),
            s if s.starts_with("learner_") && s.ends_with("_bf16") => None,
            s if s.starts_with("learner_") => r.ratio.map(|x| {
                format!(
                    "{}: ≥ 1.5× PyTorch — {} ({})",
                    r.stage,
                    verdict(x >= 1.5),
                    fmt_ratio(x)
                )
            }),
            "e2e_half_cheetah_td3" => r.ratio.map(|x| {
                format!(
                    "{}: ≥ 2.0× the CleanRL-structured loop at PyTorch's default threads — {} ({})",
                    r.stage,
                    verdict(x >= 2.0),
                    fmt_ratio(x)
                )
            }),
            s if s.starts_with("replay_") => replay::goal_line(r),
            "hosts_halfcheetah_actor" => r.ratio.map(|x| {
                format!(
                    "a HalfCheetah actor on another host ≥ 0.8× its throughput on the learner's: \
                     {x:.2}× ({})",
                    verdict(x >= 0.8)
                )
            }),
            _ => None,
        };
        out.extend(line);
    }
    out
}

/// `YYYYmmdd-HHMMSS` (UTC) of a Unix time.
fn utc_stamp(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // civil-from-days (H. Hinnant)
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}{month:02}{day:02}-{:02}{:02}{:02}",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

// ---------------------------------------------------------------------------------------------
// the suite

struct Ctx {
    bin_dir: PathBuf,
    /// This binary (for `shmrl bench publish`), resolved once at the start.
    shmrl_exe: PathBuf,
    python: String,
    torch_python: PathBuf,
    scripts: PathBuf,
    scratch: PathBuf,
    seconds: f64,
    env_round: u64,
    chunk_size: usize,
    capacity: usize,
    actor_envs: usize,
    actor_chunk_size: usize,
    repeats: usize,
}

fn suite(a: SuiteArgs) -> Result<()> {
    let stages: &[&str] = match a.suite.as_str() {
        "all" => &["env", "transport", "learner", "replay", "e2e"],
        "env" => &["env"],
        "transport" => &["transport"],
        "learner" => &["learner"],
        "replay" => &["replay"],
        "e2e" => &["e2e"],
        "hosts" => &["hosts"],
        other => {
            bail!("suite {other:?}: expected all, env, transport, learner, replay, e2e or hosts")
        }
    };
    if !(a.seconds >= 0.5 && a.seconds.is_finite()) {
        bail!("--seconds {}: expected ≥ 0.5", a.seconds);
    }
    if a.chunk_size == 0 || a.capacity < a.chunk_size || a.env_round == 0 || a.repeats == 0 {
        bail!("--chunk-size, --capacity (≥ chunk size), --env-round and --repeats must be ≥ 1");
    }
    let bin_dir = match a.bin_dir {
        Some(d) => d,
        None => std::env::current_exe()?
            .parent()
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(".")),
    };
    let started = SystemTime::now().duration_since(UNIX_EPOCH)?.as_secs();
    let stamp = utc_stamp(started);
    let scratch = std::env::temp_dir().join(format!("shmrl-bench-{}-{stamp}", std::process::id()));
    std::fs::create_dir_all(&scratch).with_context(|| format!("creating {}", scratch.display()))?;
    // If the binary was rebuilt while this runs, /proc/self/exe names "… (deleted)": the path
    // without that suffix holds the new build.
    let exe = std::env::current_exe().context("locating the shmrl binary")?;
    let shmrl_exe = match exe.to_str().and_then(|s| s.strip_suffix(" (deleted)")) {
        Some(s) => PathBuf::from(s),
        None => exe,
    };
    let ctx = Ctx {
        bin_dir,
        shmrl_exe,
        python: a
            .python
            .or_else(|| std::env::var("SHMRL_PYTHON").ok())
            .unwrap_or_else(|| "python3".into()),
        torch_python: a.torch_python,
        scripts: a.scripts,
        scratch: scratch.clone(),
        seconds: a.seconds,
        env_round: a.env_round,
        chunk_size: a.chunk_size,
        capacity: a.capacity,
        actor_envs: a.actor_envs,
        actor_chunk_size: a.actor_chunk_size,
        repeats: a.repeats,
    };
    let mut report = Report {
        rows: Vec::new(),
        notes: Vec::new(),
    };
    let t0 = Instant::now();
    for stage in stages {
        eprintln!("[bench] stage {stage}");
        let result = match *stage {
            "env" => env_stage(&ctx, &mut report)
                .and_then(|_| half_cheetah::env_stage(&ctx, &mut report)),
            "transport" => transport_stage(&ctx, &mut report),
            "e2e" => half_cheetah::end_to_end_stage(&ctx, &mut report),
            "hosts" => hosts::hosts_stage(&ctx, &mut report),
            "replay" => replay::replay_stage(ctx.seconds, &mut report),
            _ => learner_stage(&ctx, &mut report),
        };
        if let Err(e) = result {
            eprintln!(
                "[bench] stage {stage} failed; logs kept in {}",
                scratch.display()
            );
            return Err(e.context(format!("bench stage {stage}")));
        }
    }
    let elapsed = t0.elapsed().as_secs_f64();

    let table = markdown_table(&report.rows);
    let goals = goal_lines(&report.rows);
    println!("{table}");
    for g in &goals {
        println!("goal {g}");
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let json = serde_json::to_string_pretty(&report.rows)?;
    let base = a.out.join(format!("{}-{stamp}", a.suite));
    let json_path = base.with_extension("json");
    std::fs::write(&json_path, &json)
        .with_context(|| format!("writing {}", json_path.display()))?;
    let latest_path = a.out.join(format!("latest-{}.json", a.suite));
    std::fs::write(&latest_path, &json)
        .with_context(|| format!("writing {}", latest_path.display()))?;
    let mut md = format!(
        "# shmrl bench `{}` — {stamp} UTC\n\n{table}\n## Goals\n\n",
        a.suite
    );
    for g in &goals {
        md += &format!("- {g}\n");
    }
    md += "\n## Details\n\n";
    for n in &report.notes {
        md += &format!("- {n}\n");
    }
    md += &format!("\nSuite time: {elapsed:.0} s (installs and builds excluded).\n");
    let md_path = base.with_extension("md");
    std::fs::write(&md_path, md).with_context(|| format!("writing {}", md_path.display()))?;
    eprintln!(
        "[bench] wrote {}, {} and {} ({elapsed:.0} s)",
        json_path.display(),
        latest_path.display(),
        md_path.display()
    );
    let _ = std::fs::remove_dir_all(&scratch);
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// child processes

/// Children of this bench: stdout/stderr go to files in `dir`; whatever is still running when
/// this is dropped gets SIGINT, then SIGKILL.
struct Procs {
    dir: PathBuf,
    children: Vec<(String, Child)>,
}

impl Procs {
    fn new(dir: &Path) -> Procs {
        Procs {
            dir: dir.to_path_buf(),
            children: Vec::new(),
        }
    }

    fn log_path(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.log"))
    }

    fn stdout_path(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.out"))
    }

    fn spawn(&mut self, name: &str, mut cmd: Command) -> Result<()> {
        let out = File::create(self.stdout_path(name))?;
        let err = File::create(self.log_path(name))?;
        cmd.stdin(Stdio::null()).stdout(out).stderr(err);
        // SAFETY: prctl is async-signal-safe; the child gets SIGINT if this process dies first.
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGINT);
                Ok(())
            });
        }
        let child = cmd
            .spawn()
            .with_context(|| format!("starting {name} ({:?})", cmd.get_program()))?;
        self.children.push((name.to_string(), child));
        Ok(())
    }

    fn tail(&self, name: &str) -> String {
        let text = std::fs::read_to_string(self.log_path(name)).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(15)..].join("\n")
    }

    /// Fails if any child has exited.
    fn check_alive(&mut self) -> Result<()> {
        for (name, child) in &mut self.children {
            if let Some(status) = child.try_wait()? {
                let name = name.clone();
                bail!(
                    "{name} exited early ({status}); its log:\n{}",
                    self.tail(&name)
                );
            }
        }
        Ok(())
    }

    /// Waits for `name` to exit by itself (up to `timeout`, then SIGKILL) and returns its status.
    fn wait(&mut self, name: &str, timeout: Duration) -> Result<ExitStatus> {
        self.finish(name, None, timeout)
    }

    /// SIGINT to `name`, wait up to `grace`, then SIGKILL.
    fn stop(&mut self, name: &str, grace: Duration) -> Result<ExitStatus> {
        self.finish(name, Some(libc::SIGINT), grace)
    }

    fn finish(&mut self, name: &str, signal: Option<i32>, grace: Duration) -> Result<ExitStatus> {
        let i = self
            .children
            .iter()
            .position(|(n, _)| n == name)
            .ok_or_else(|| anyhow!("no child named {name}"))?;
        let (_, mut child) = self.children.remove(i);
        if let Some(sig) = signal {
            // SAFETY: plain kill(2) on our own child's pid.
            unsafe { libc::kill(child.id() as i32, sig) };
        }
        let deadline = Instant::now() + grace;
        loop {
            if let Some(status) = child.try_wait()? {
                return Ok(status);
            }
            if Instant::now() >= deadline {
                let _ = child.kill();
                let _ = child.wait();
                bail!(
                    "{name} did not exit within {:.0} s and was killed; its log:\n{}",
                    grace.as_secs_f64(),
                    self.tail(name)
                );
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Runs `cmd` to completion (killed after `timeout`) and parses its stdout as JSON.
    fn run_json(
        &mut self,
        name: &str,
        cmd: Command,
        timeout: Duration,
    ) -> Result<serde_json::Value> {
        self.spawn(name, cmd)?;
        let status = self.wait(name, timeout)?;
        if !status.success() {
            bail!("{name} failed ({status}); its log:\n{}", self.tail(name));
        }
        let out = std::fs::read_to_string(self.stdout_path(name))?;
        let line = out
            .lines()
            .rev()
            .find(|l| l.trim_start().starts_with('{'))
            .unwrap_or("");
        serde_json::from_str(line)
            .with_context(|| format!("{name}: stdout is not one JSON object: {out:?}"))
    }
}

impl Drop for Procs {
    fn drop(&mut self) {
        for (_, child) in &mut self.children {
            if let Ok(None) = child.try_wait() {
                // SAFETY: plain kill(2) on our own child's pid.
                unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
            }
        }
        let deadline = Instant::now() + Duration::from_secs(5);
        for (name, child) in &mut self.children {
            loop {
                match child.try_wait() {
                    Ok(Some(_)) | Err(_) => break,
                    Ok(None) if Instant::now() >= deadline => {
                        eprintln!("[bench] killing {name} (no exit after SIGINT)");
                        let _ = child.kill();
                        let _ = child.wait();
                        break;
                    }
                    Ok(None) => std::thread::sleep(Duration::from_millis(5)),
                }
            }
        }
    }
}

fn num(v: &serde_json::Value, key: &str) -> Result<f64> {
    v.get(key)
        .and_then(|x| x.as_f64())
        .ok_or_else(|| anyhow!("field {key:?} missing or not a number in {v}"))
}

/// `python script` with one BLAS / OpenMP thread (no pools): every baseline but one.
fn python_cmd(python: &Path, script: &Path) -> Command {
    let mut cmd = python_cmd_with_its_own_threads(python, script);
    for var in ["OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"] {
        cmd.env(var, "1");
    }
    cmd
}

/// `python script` with the thread pools its libraries choose (CleanRL's loop as users run it).
fn python_cmd_with_its_own_threads(python: &Path, script: &Path) -> Command {
    let mut cmd = Command::new(python);
    cmd.arg(script);
    cmd
}

// ---------------------------------------------------------------------------------------------
// env stage

#[derive(Debug, Serialize)]
struct EnvTiming {
    env: String,
    steps: u64,
    episodes: u64,
    seconds: f64,
    cpu_seconds: f64,
    steps_per_s: f64,
    steps_per_cpu_s: f64,
}

fn thread_cpu_seconds() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into the pointer it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Steps `env_id` in rounds of `round` steps until `min_seconds` passed: a fixed action (zeros
/// unless given) or uniform random actions; reset (continuing the seeded stream) on episode end.
fn time_env(
    env_id: &str,
    action: Option<&[f32]>,
    random_actions: bool,
    round: u64,
    min_seconds: f64,
    seed: u64,
) -> Result<EnvTiming> {
    let mut env = shmrl_envs::make(env_id, &toml::Table::new())?;
    let act_dim = env.action_space().dim();
    let mut act = match action {
        Some(a) if a.len() != act_dim => {
            bail!("action {a:?}: env {env_id} expects {act_dim} values")
        }
        Some(a) => a.to_vec(),
        None => vec![0.0; act_dim],
    };
    let mut obs = vec![0.0f32; env.observation_space().dim()];
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut run = |env: &mut Box<dyn shmrl_envs::Env>,
                   n: u64,
                   act: &mut [f32],
                   obs: &mut [f32]|
     -> Result<u64> {
        let mut episodes = 0;
        for _ in 0..n {
            if random_actions {
                for a in act.iter_mut() {
                    *a = rng.gen_range(-1.0f32..=1.0);
                }
            }
            let step = env.step(act, obs)?;
            if step.terminated || step.truncated {
                env.reset(None, obs);
                episodes += 1;
            }
        }
        std::hint::black_box(&obs);
        Ok(episodes)
    };
    run(&mut env, round.min(10_000), &mut act, &mut obs)?; // warm-up
    env.reset(Some(seed), &mut obs);
    let (mut steps, mut episodes) = (0u64, 0u64);
    let cpu0 = thread_cpu_seconds();
    let t0 = Instant::now();
    loop {
        episodes += run(&mut env, round, &mut act, &mut obs)?;
        steps += round;
        if t0.elapsed().as_secs_f64() >= min_seconds {
            break;
        }
    }
    let seconds = t0.elapsed().as_secs_f64();
    let cpu_seconds = (thread_cpu_seconds() - cpu0).max(1e-9);
    Ok(EnvTiming {
        env: env_id.to_string(),
        steps,
        episodes,
        seconds,
        cpu_seconds,
        steps_per_s: steps as f64 / seconds,
        steps_per_cpu_s: steps as f64 / cpu_seconds,
    })
}

fn env_stage(ctx: &Ctx, report: &mut Report) -> Result<()> {
    let dir = ctx.scratch.join("env");
    std::fs::create_dir_all(&dir)?;
    let mut procs = Procs::new(&dir);
    let script = ctx.scripts.join("quadrotor_numpy.py");
    for (stage, env_id, action) in [
        ("env_quadrotor_lqr", "quadrotor-lqr", "0"),
        ("env_quadrotor", "quadrotor", "0,0"),
    ] {
        let fixed = parse_floats(action)?;
        let rust = time_env(env_id, Some(&fixed), false, ctx.env_round, ctx.seconds, 0)?;
        let mut cmd = python_cmd(Path::new(&ctx.python), &script);
        cmd.args(["--env", env_id, "--action", action])
            .args(["--steps", &ctx.env_round.to_string()])
            .args(["--min-seconds", &ctx.seconds.to_string()]);
        let numpy = procs.run_json(&format!("numpy-{env_id}"), cmd, Duration::from_secs(300));
        let (baseline_figure, baseline) = match &numpy {
            Ok(v) => (
                Some(num(v, "steps_per_cpu_s")?),
                format!(
                    "{} step ({})",
                    v.get("impl").and_then(|s| s.as_str()).unwrap_or("numpy"),
                    if env_id == "quadrotor-lqr" {
                        "notebook: K, A_cl, N with 2 inverses per step"
                    } else {
                        "thrust/torque dynamics"
                    }
                ),
            ),
            Err(e) => {
                report.note(format!("{stage}: numpy baseline failed: {e:#}"));
                (None, "numpy (failed)".to_string())
            }
        };
        report.note(format!(
            "{stage}: Rust {} steps in {:.2} s wall / {:.2} s CPU ({} episodes, fixed action [{action}], rounds of {}) = {} steps/s wall{}",
            rust.steps,
            rust.seconds,
            rust.cpu_seconds,
            rust.episodes,
            ctx.env_round,
            fmt_num(rust.steps_per_s),
            match &numpy {
                Ok(v) => format!(
                    "; numpy {} steps in {:.2} s wall / {:.2} s CPU = {} steps/s wall",
                    num(v, "steps")?,
                    num(v, "seconds")?,
                    num(v, "cpu_seconds")?,
                    fmt_num(num(v, "steps_per_s")?)
                ),
                Err(_) => String::new(),
            }
        ));
        report.push(Row::new(
            stage,
            rust.steps_per_cpu_s,
            "steps/CPU-s",
            &baseline,
            baseline_figure,
        ));
    }
    intersection::env_stage(ctx, report, &mut procs)
}

// ---------------------------------------------------------------------------------------------
// transport stage

/// `count` valid transition rows (finite values, flags 0, discount 0.99), as an actor would
/// publish them.
fn synthetic_chunk(count: usize, obs_dim: usize, act_dim: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let layout = RowLayout::new(obs_dim, act_dim);
    let mut chunk = Vec::with_capacity(count * layout.row_len());
    for _ in 0..count {
        let obs: Vec<f32> = (0..obs_dim).map(|_| rng.gen_range(-2.0f32..2.0)).collect();
        let action: Vec<f32> = (0..act_dim).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
        let reward = rng.gen_range(-2.0f32..0.0);
        let next_obs: Vec<f32> = (0..obs_dim).map(|_| rng.gen_range(-2.0f32..2.0)).collect();
        let t = Transition {
            obs: &obs,
            action: &action,
            reward,
            next_obs: &next_obs,
            terminated: false,
            truncated: false,
            discount: 0.99,
        };
        layout.push(&t, &mut chunk);
    }
    chunk
}

/// The memory-bandwidth bound: one thread copies the same chunk, again and again, into a ring of
/// `capacity` rows (wrapping like the replay buffer). Returns transitions/s.
fn copy_baseline(chunk: &[f32], row_len: usize, capacity: usize, seconds: f64) -> f64 {
    let rows = chunk.len() / row_len;
    let mut ring = vec![0.0f32; capacity * row_len];
    let mut next = 0usize; // row index
    let copy = |ring: &mut [f32], next: &mut usize| {
        let mut src = chunk;
        while !src.is_empty() {
            let room = (capacity - *next).min(src.len() / row_len);
            let (now, rest) = src.split_at(room * row_len);
            ring[*next * row_len..(*next + room) * row_len].copy_from_slice(now);
            *next = (*next + room) % capacity;
            src = rest;
        }
    };
    // untimed: one pass over the whole ring, so its pages are mapped (the replay server's ring
    // is mapped during the transport warm-up too)
    for _ in 0..capacity.div_ceil(rows) {
        copy(&mut ring, &mut next);
    }
    let mut copied = 0u64;
    let t0 = Instant::now();
    loop {
        for _ in 0..16 {
            copy(&mut ring, &mut next);
        }
        copied += 16 * rows as u64;
        std::hint::black_box(&ring);
        if t0.elapsed().as_secs_f64() >= seconds {
            break;
        }
    }
    copied as f64 / t0.elapsed().as_secs_f64()
}

fn bench_topology(
    name: &str,
    count: usize,
    envs_per_actor: usize,
    chunk_size: usize,
    capacity: usize,
) -> String {
    format!(
        r#"# written by `shmrl bench`: no learner runs, so the actors must not throttle themselves
[run]
name = "{name}"
seed = 1
env_steps = 1000000000000

[env]
id = "quadrotor"

[algorithm]
name = "td3"
actor_hidden = [128, 128]
critic = {{ kind = "concat", hidden = [128, 128] }}

[actors]
count = {count}
envs_per_actor = {envs_per_actor}
chunk_size = {chunk_size}
max_steps_ahead = 0

[replay]
capacity = {capacity}

[learner]
learning_starts = 5000
"#
    )
}

#[derive(Clone, Copy)]
enum FleetKind {
    /// `shmrl bench publish` processes.
    Synthetic,
    /// `actor` processes.
    Actors,
}

struct FleetOutcome {
    rate: f64,
    window_s: f64,
    published: u64,
    received: u64,
    refused: u64,
    gap_chunks: u64,
    /// None when a publisher failed to report what it published.
    lost: Option<i64>,
    acknowledged: bool,
    /// Publishers that exited with an error (their reports are missing).
    failures: Vec<String>,
    /// Transitions the replay server took from each publisher during the window.
    window_counts: Vec<u64>,
    /// Across hosts: the bytes a transition took on the wire (Zenoh values' payload).
    wire_bytes: Option<f64>,
}

fn wait_stats(
    sub: &iceoryx2::port::subscriber::Subscriber<Ipc, ReplayStats, ()>,
    node: &RunNode,
    procs: &mut Procs,
    timeout: Duration,
    what: &str,
    ok: impl Fn(&ReplayStats) -> bool,
) -> Result<(Instant, ReplayStats)> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(s) = latest(sub) {
            if ok(&s) {
                return Ok((Instant::now(), s));
            }
        }
        procs.check_alive()?;
        if Instant::now() >= deadline {
            bail!(
                "timed out after {:.0} s waiting for {what}",
                timeout.as_secs_f64()
            );
        }
        if !node.wait(Duration::from_micros(250)) {
            bail!("interrupted");
        }
    }
}

/// Sleeps `d` while watching the children and for SIGINT.
fn watch(node: &RunNode, procs: &mut Procs, d: Duration) -> Result<()> {
    let end = Instant::now() + d;
    while Instant::now() < end {
        procs.check_alive()?;
        let left = end.saturating_duration_since(Instant::now());
        if !node.wait(left.min(Duration::from_millis(50))) {
            bail!("interrupted");
        }
    }
    Ok(())
}

/// Starts a replay server and `count` publishers on a fresh run, measures the replay server's
/// insert rate over `ctx.seconds` after a warm-up, stops everything and reconciles the reports.
fn run_fleet(
    ctx: &Ctx,
    name: &str,
    kind: FleetKind,
    count: usize,
    topology_text: &str,
) -> Result<FleetOutcome> {
    run_fleet_on(ctx, name, kind, count, topology_text, None)
}

/// [`run_fleet`]; with `link`, the replay server runs in the learner host's namespace and the
/// publishers in the actor host `a1`'s (the topology's `[hosts]`), each host with its bridge,
/// so every row crosses Zenoh over the veth link.
fn run_fleet_on(
    ctx: &Ctx,
    name: &str,
    kind: FleetKind,
    count: usize,
    topology_text: &str,
    link: Option<&shmrl_launcher::namespaces::Namespaces>,
) -> Result<FleetOutcome> {
    let dir = ctx.scratch.join(name);
    std::fs::create_dir_all(&dir)?;
    let topo_path = dir.join("topology.toml");
    std::fs::write(&topo_path, topology_text)?;
    let topology = Topology::parse(topology_text, &topo_path.display().to_string(), &[])?;
    let shape_path = dir.join("shape.json");
    shmrl_launcher::launch::resolve_shape(&topology)?.save(&shape_path)?;
    let run_id = format!("bench-{name}-{}", std::process::id());
    let node = RunNode::create(&run_id, "bench")?;
    let stats = node
        .replay_stats()?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("replay stats subscriber: {e:?}"))?;
    let mut procs = Procs::new(&dir);
    let run_args = |cmd: &mut Command, run_id: &str, run_dir: &Path| {
        cmd.arg("--run-id")
            .arg(run_id)
            .arg("--topology")
            .arg(&topo_path)
            .arg("--run-dir")
            .arg(run_dir)
            .arg("--shape")
            .arg(&shape_path)
            .env("RUST_LOG", "warn");
    };
    // A program started in a host's namespace, or here.
    let command = |host: &str, program: &Path| -> Command {
        match link {
            Some(n) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", n.namespace(host)]).arg(program);
                c
            }
            None => Command::new(program),
        }
    };
    let actor_dir = match link {
        Some(_) => dir.join("a1"),
        None => dir.clone(),
    };
    std::fs::create_dir_all(&actor_dir)?;
    let actor_run = match link {
        Some(_) => shmrl_proto::hosts::host_run_id(&run_id, "a1"),
        None => run_id.clone(),
    };

    let mut replay = command("learner", &ctx.bin_dir.join("replay-server"));
    run_args(&mut replay, &run_id, &dir);
    procs.spawn("replay-server", replay)?;
    wait_stats(
        &stats,
        &node,
        &mut procs,
        Duration::from_secs(30),
        "the replay server",
        |_| true,
    )?;
    if let Some(n) = link {
        let actors: Vec<String> = (0..count).map(|i| i.to_string()).collect();
        for (name, bridge) in
            bridge_commands(ctx, n, &run_id, &actors.join(","), [&dir, &actor_dir])
        {
            procs.spawn(&name, bridge)?;
        }
    }

    let names: Vec<String> = (0..count).map(|i| format!("publisher-{i}")).collect();
    for (i, pname) in names.iter().enumerate() {
        let mut cmd = match kind {
            FleetKind::Synthetic => {
                let mut c = command("a1", &ctx.shmrl_exe);
                c.args(["bench", "publish"]);
                c
            }
            FleetKind::Actors => command("a1", &ctx.bin_dir.join("actor")),
        };
        run_args(&mut cmd, &actor_run, &actor_dir);
        cmd.arg("--index").arg(i.to_string());
        procs.spawn(pname, cmd)?;
    }
    let (rate, window_s, window_counts) = measure_window(ctx, &node, &stats, &mut procs, count)?;

    // Stop the publishers first (they wait for the replay server to confirm every chunk), then
    // the replay server (which writes replay.json).
    let publishers = stop_publishers(&mut procs, &names, &actor_dir)?;
    let (published, acknowledged, failures) = (
        publishers.published,
        publishers.acknowledged,
        publishers.failures,
    );
    let wire_bytes = match link {
        Some(_) => stop_bridges(&mut procs, &actor_dir)?,
        None => None,
    };
    let status = procs.stop("replay-server", Duration::from_secs(20))?;
    if !status.success() {
        bail!(
            "replay-server failed ({status}); its log:\n{}",
            procs.tail("replay-server")
        );
    }
    let (received, refused, gap_chunks) = replay_totals(&dir.join("replay.json"))?;
    Ok(FleetOutcome {
        rate,
        window_s,
        published,
        received,
        refused,
        gap_chunks,
        lost: failures
            .is_empty()
            .then(|| published as i64 - received as i64 - refused as i64),
        acknowledged,
        failures,
        window_counts,
        wire_bytes,
    })
}

/// The bridges of run `run_id` across `link`, as (name, command): the learner host's, listening,
/// and the actor host `a1`'s, connecting; each writes its report into its entry of `run_dirs`.
fn bridge_commands(
    ctx: &Ctx,
    link: &shmrl_launcher::namespaces::Namespaces,
    run_id: &str,
    actors: &str,
    run_dirs: [&Path; 2],
) -> Vec<(String, Command)> {
    [
        ("learner", "learner", "--listen"),
        ("a1", "actors", "--connect"),
    ]
    .into_iter()
    .zip(run_dirs)
    .map(|((host, side, flag), run_dir)| {
        let mut bridge = Command::new("ip");
        bridge
            .args(["netns", "exec", link.namespace(host)])
            .arg(ctx.bin_dir.join("bridge"))
            .args(["--run-id", run_id, "--host", host, "--side", side])
            .args(["--actors", actors, flag, link.endpoint()])
            .arg("--run-dir")
            .arg(run_dir)
            .env("RUST_LOG", "warn");
        (format!("bridge-{host}"), bridge)
    })
    .collect()
}

/// Stops both bridges (the actor host's first) and returns the bytes a transition took on the
/// wire, from the actor host's bridge report in `actor_dir`.
fn stop_bridges(procs: &mut Procs, actor_dir: &Path) -> Result<Option<f64>> {
    for host in ["a1", "learner"] {
        procs.stop(&format!("bridge-{host}"), Duration::from_secs(30))?;
    }
    let carried = read_json_file(&actor_dir.join("bridge-a1.json"))?;
    let (mut rows, mut bytes) = (0.0, 0.0);
    for t in carried["transitions"].as_array().into_iter().flatten() {
        rows += num(t, "rows")?;
        bytes += num(t, "bytes")?;
    }
    Ok((rows > 0.0).then(|| bytes / rows))
}

fn read_json_file(path: &Path) -> Result<serde_json::Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// Once the first chunk is in and after a second's warm-up: the replay server's insert rate over
/// a window of `ctx.seconds`, the window's length, and each publisher's rows in it.
fn measure_window(
    ctx: &Ctx,
    node: &RunNode,
    stats: &iceoryx2::port::subscriber::Subscriber<Ipc, ReplayStats, ()>,
    procs: &mut Procs,
    count: usize,
) -> Result<(f64, f64, Vec<u64>)> {
    wait_stats(
        stats,
        node,
        procs,
        Duration::from_secs(30),
        "the first chunk",
        |s| s.total_inserted > 0,
    )?;
    // Not "every publisher's first chunk": iceoryx2 0.10's Subscriber::receive scans its
    // publishers in connection order, so a saturated replay server may take nothing from a
    // later publisher for as long as an earlier one keeps its queue non-empty. The per-publisher
    // shares of the window are reported instead.
    // warm-up: the replay ring's pages get mapped, the processes reach their steady state
    watch(node, procs, Duration::from_secs_f64(1.0))?;
    let _ = latest(stats);
    let (t0, s0) = wait_stats(
        stats,
        node,
        procs,
        Duration::from_secs(10),
        "fresh replay stats",
        |_| true,
    )?;
    watch(node, procs, Duration::from_secs_f64(ctx.seconds))?;
    let _ = latest(stats);
    let (t1, s1) = wait_stats(
        stats,
        node,
        procs,
        Duration::from_secs(10),
        "fresh replay stats",
        |_| true,
    )?;
    let window_s = (t1 - t0).as_secs_f64();
    let rate = (s1.total_inserted - s0.total_inserted) as f64 / window_s;
    let window_counts: Vec<u64> = (0..count)
        .map(|i| s1.actors[i].transitions - s0.actors[i].transitions)
        .collect();
    Ok((rate, window_s, window_counts))
}

/// What the publishers of a fleet reported once stopped.
struct PublisherTotals {
    published: u64,
    acknowledged: bool,
    failures: Vec<String>,
}

/// SIGINT to every publisher, then their reports (`actor-<i>.json` in `dir`). A publisher that
/// failed is reported, not fatal: the window's rate is still measured; the loss count is not.
fn stop_publishers(procs: &mut Procs, names: &[String], dir: &Path) -> Result<PublisherTotals> {
    for (_, c) in procs.children.iter().filter(|(n, _)| names.contains(n)) {
        // SAFETY: plain kill(2) on our own child's pid.
        unsafe { libc::kill(c.id() as i32, libc::SIGINT) };
    }
    let mut totals = PublisherTotals {
        published: 0,
        acknowledged: true,
        failures: Vec::new(),
    };
    for (i, pname) in names.iter().enumerate() {
        let status = procs.wait(pname, Duration::from_secs(20))?;
        if !status.success() {
            let log = std::fs::read_to_string(procs.log_path(pname)).unwrap_or_default();
            let why = log
                .lines()
                .find(|l| l.starts_with("Error:"))
                .or_else(|| log.lines().rev().find(|l| !l.trim().is_empty()))
                .unwrap_or("(empty log)");
            totals
                .failures
                .push(format!("{pname} exited with {status} on SIGINT: {why}"));
            totals.acknowledged = false;
            continue;
        }
        let path = dir.join(format!("actor-{i}.json"));
        let v: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(&path)
                .with_context(|| format!("reading {}", path.display()))?,
        )?;
        totals.published += num(&v, "published")? as u64;
        totals.acknowledged &= v
            .get("acknowledged")
            .and_then(|a| a.as_bool())
            .unwrap_or(false);
    }
    Ok(totals)
}

/// Received, refused and gap-chunk totals over the actors of a replay report.
fn replay_totals(path: &Path) -> Result<(u64, u64, u64)> {
    let report: shmrl_proto::reports::ServerReport = shmrl_proto::reports::read(path)?
        .ok_or_else(|| anyhow!("{}: the replay server wrote no report", path.display()))?;
    Ok(report.actors.iter().fold((0, 0, 0), |(r, f, g), a| {
        (r + a.received, f + a.refused, g + a.gap_chunks)
    }))
}

fn fleet_note(report: &mut Report, stage: &str, f: &FleetOutcome) {
    let lost = match f.lost {
        Some(l) => l.to_string(),
        None => "unknown".to_string(),
    };
    report.note(format!(
        "{stage}: {} over a {:.2} s window; reconciled at exit: published {} = received {} + refused {} + lost {lost} (sequence gaps: {} chunks; every publisher acknowledged: {})",
        fmt_num(f.rate),
        f.window_s,
        f.published,
        f.received,
        f.refused,
        f.gap_chunks,
        f.acknowledged
    ));
    let total: u64 = f.window_counts.iter().sum();
    if f.window_counts.len() > 1 && total > 0 {
        let shares: Vec<String> = f
            .window_counts
            .iter()
            .map(|&c| format!("{:.1} %", 100.0 * c as f64 / total as f64))
            .collect();
        report.note(format!(
            "{stage}: share of the window per publisher: [{}]",
            shares.join(", ")
        ));
        let fair = total as f64 / f.window_counts.len() as f64;
        if f.window_counts.iter().any(|&c| (c as f64) < 0.1 * fair) {
            report.note(format!(
                "WARNING {stage}: a publisher got under 10 % of its fair share (the replay server's single subscriber drains its publishers in connection order; a saturated server starves the later ones — nothing is lost, they block under back-pressure)"
            ));
        }
    }
    for failure in &f.failures {
        report.note(format!("WARNING {stage}: {failure}"));
    }
    if f.lost.is_some_and(|l| l != 0) || f.gap_chunks != 0 {
        report.note(format!(
            "WARNING {stage}: {lost} transitions lost, {} chunks missing",
            f.gap_chunks
        ));
    }
}

fn transport_stage(ctx: &Ctx, report: &mut Report) -> Result<()> {
    let env = shmrl_envs::make("quadrotor", &toml::Table::new())?;
    let (obs_dim, act_dim) = (env.observation_space().dim(), env.action_space().dim());
    let row_len = RowLayout::new(obs_dim, act_dim).row_len();

    let chunk = synthetic_chunk(ctx.chunk_size, obs_dim, act_dim, 0);
    let copy_rate = copy_baseline(&chunk, row_len, ctx.capacity, ctx.seconds);
    let copy_label = format!(
        "in-process copy of the same {}-transition chunks into a {}-row ring (1 thread)",
        ctx.chunk_size, ctx.capacity
    );
    report.note(format!(
        "transport: chunks of {} transitions × {} B (obs {obs_dim}, act {act_dim}) = {} KiB; copy baseline {} transitions/s = {:.2} GB/s",
        ctx.chunk_size,
        row_len * 4,
        chunk.len() * 4 / 1024,
        fmt_num(copy_rate),
        copy_rate * (row_len * 4) as f64 / 1e9
    ));
    for p in [1usize, 2] {
        let stage = format!("transport_{p}pub");
        let text = bench_topology("bench-transport", p, 1, ctx.chunk_size, ctx.capacity);
        let f = run_fleet(ctx, &stage, FleetKind::Synthetic, p, &text)?;
        fleet_note(report, &stage, &f);
        report.push(Row::new(
            &stage,
            f.rate,
            "transitions/s",
            &copy_label,
            Some(copy_rate),
        ));
    }

    let step_rate = time_env("quadrotor", None, true, 10_000, ctx.seconds, 1)?.steps_per_s;
    let step_label = "in-process `quadrotor` env.step, random actions (1 thread, no IPC)";
    for p in [1usize, 2] {
        let stage = format!("actor_env_steps_{p}actor");
        let text = bench_topology(
            "bench-actors",
            p,
            ctx.actor_envs,
            ctx.actor_chunk_size,
            ctx.capacity,
        );
        let f = run_fleet(ctx, &stage, FleetKind::Actors, p, &text)?;
        fleet_note(report, &stage, &f);
        report.push(Row::new(
            &stage,
            f.rate,
            "transitions/s",
            step_label,
            Some(step_rate),
        ));
    }
    report.note(format!(
        "actor_env_steps: `actor` processes, {} envs each, chunks of {}, random actions (no learner, max_steps_ahead = 0)",
        ctx.actor_envs, ctx.actor_chunk_size
    ));
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// learner stage

/// The run with the median `updates_per_s` (the lower middle one of an even count).
fn median_run(runs: &[serde_json::Value]) -> Result<Option<serde_json::Value>> {
    let mut ranked = runs
        .iter()
        .map(|v| Ok((num(v, "updates_per_s")?, v)))
        .collect::<Result<Vec<_>>>()?;
    ranked.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(ranked
        .get(ranked.len().saturating_sub(1) / 2)
        .map(|(_, v)| (*v).clone()))
}

fn learner_stage(ctx: &Ctx, report: &mut Report) -> Result<()> {
    let dir = ctx.scratch.join("learner");
    std::fs::create_dir_all(&dir)?;
    let mut procs = Procs::new(&dir);
    let script = ctx.scripts.join("torch_updates.py");
    let cases = [
        ("ddpg", "halfcheetah", 17, 6, "256,256"),
        ("td3", "halfcheetah", 17, 6, "256,256"),
        ("ddpg", "quadrotor", 9, 2, "128,128"),
        ("td3", "quadrotor", 9, 2, "128,128"),
    ];
    let timeout = Duration::from_secs_f64(120.0 + 4.0 * ctx.seconds);
    for (algo, preset, obs, act, hidden) in cases {
        let stage = format!("learner_{algo}_{preset}");
        let args = [
            "--algo".to_string(),
            algo.to_string(),
            "--obs".into(),
            obs.to_string(),
            "--act".into(),
            act.to_string(),
            "--hidden".into(),
            hidden.to_string(),
            "--batch".into(),
            "256".into(),
            "--warmup".into(),
            "50".into(),
            "--seconds".into(),
            ctx.seconds.to_string(),
            "--threads".into(),
            "1".into(),
        ];
        // The two sides are interleaved (tch, PyTorch, tch, …), never concurrent; each side's
        // median run is tabled and the ratios of the runs side by side give the spread, so one
        // run disturbed by a neighbour on the shared cores decides nothing.
        let mut rust_runs = Vec::new();
        let mut torch_runs = Vec::new();
        let mut blas_runs = Vec::new();
        // BLAS runs only where `learner.fp32_matmul = "auto"` sends a layer to oneDNN: on other
        // CPUs, and for nets without a hidden pair that wide, `auto` is BLAS itself
        let widths: Vec<i64> = hidden.split(',').filter_map(|w| w.parse().ok()).collect();
        let onednn = shmrl_proto::config::Fp32Matmul::Auto
            .onednn_min_width()
            .is_some_and(|min| widths.windows(2).any(|pair| pair[0].min(pair[1]) >= min));
        let mut bf16_runs = Vec::new();
        // bf16 only where the CPU multiplies it; emulated it is many times slower than fp32
        let bf16 = shmrl_proto::process::cpu_multiplies_bf16();
        let mut torch_error = None;
        for rep in 0..ctx.repeats {
            let mut rust_cmd = Command::new(ctx.bin_dir.join("bench_updates"));
            rust_cmd.args(&args);
            rust_runs.push(procs.run_json(&format!("tch-{stage}-{rep}"), rust_cmd, timeout)?);
            if onednn {
                let mut blas_cmd = Command::new(ctx.bin_dir.join("bench_updates"));
                blas_cmd.args(&args).args(["--fp32-matmul", "blas"]);
                let name = format!("tch-blas-{stage}-{rep}");
                blas_runs.push(procs.run_json(&name, blas_cmd, timeout)?);
            }
            if bf16 {
                let mut bf16_cmd = Command::new(ctx.bin_dir.join("bench_updates"));
                bf16_cmd.args(&args).args(["--precision", "bf16"]);
                let name = format!("tch-bf16-{stage}-{rep}");
                bf16_runs.push(procs.run_json(&name, bf16_cmd, timeout)?);
            }
            if torch_error.is_none() {
                let mut torch_cmd = python_cmd(&ctx.torch_python, &script);
                torch_cmd.args(&args);
                match procs.run_json(&format!("torch-{stage}-{rep}"), torch_cmd, timeout) {
                    Ok(v) => torch_runs.push(v),
                    Err(e) => torch_error = Some(e),
                }
            }
        }
        let rust = median_run(&rust_runs)?.ok_or_else(|| anyhow!("no tch run"))?;
        let torch = match (median_run(&torch_runs)?, torch_error) {
            (Some(v), _) => Ok(v),
            (None, Some(e)) => Err(e),
            (None, None) => Err(anyhow!("no PyTorch run")),
        };
        let mut ratios = rust_runs
            .iter()
            .zip(&torch_runs)
            .map(|(r, t)| Ok(num(r, "updates_per_s")? / num(t, "updates_per_s")?))
            .collect::<Result<Vec<f64>>>()?;
        ratios.sort_by(f64::total_cmp);
        let spread = match (ratios.first(), ratios.last()) {
            (Some(lo), Some(hi)) => format!("; run-by-run ratios {lo:.2}× to {hi:.2}×"),
            _ => String::new(),
        };
        report.note(format!(
            "{stage}: updates/s of each run in order — tch [{}], PyTorch [{}]; the median of each is tabled{spread}",
            run_figures(&rust_runs)?,
            run_figures(&torch_runs)?
        ));
        let figure = num(&rust, "updates_per_s")?;
        if let Some(blas) = median_run(&blas_runs)? {
            let blas = num(&blas, "updates_per_s")?;
            report.note(format!(
                "{stage}: tch with every fp32 product on BLAS (`bench_updates --fp32-matmul blas`) [{}], median {blas:.1} updates/s: `learner.fp32_matmul = \"auto\"` (oneDNN for the layers ≥ {} wide) buys {}",
                run_figures(&blas_runs)?,
                num(&rust, "fp32_onednn_min_width")?,
                fmt_ratio(figure / blas)
            ));
        }
        let label = format!("PyTorch (torch_updates.py, same update, 1 thread), obs {obs}, act {act}, [{hidden}], batch 256");
        let (baseline_figure, baseline) = match &torch {
            Ok(v) => (
                Some(num(v, "updates_per_s")?),
                label.replace(
                    "PyTorch",
                    v.get("impl").and_then(|s| s.as_str()).unwrap_or("PyTorch"),
                ),
            ),
            Err(e) => {
                report.note(format!("{stage}: PyTorch baseline failed: {e:#}"));
                (None, format!("{label} (failed)"))
            }
        };
        let cpu_ratio = match &torch {
            Ok(v) => format!(
                "; per CPU-second {} vs {} ({})",
                fmt_num(num(&rust, "updates_per_cpu_s")?),
                fmt_num(num(v, "updates_per_cpu_s")?),
                fmt_ratio(num(&rust, "updates_per_cpu_s")? / num(v, "updates_per_cpu_s")?)
            ),
            Err(_) => String::new(),
        };
        report.note(format!(
            "{stage}: median tch run {} updates in {:.2} s{cpu_ratio}",
            num(&rust, "updates")?,
            num(&rust, "seconds")?
        ));
        report.push(Row::new(
            &stage,
            figure,
            "updates/s",
            &baseline,
            baseline_figure,
        ));
        push_bf16_row(report, &stage, &bf16_runs, figure)?;
    }
    Ok(())
}

/// Each run's updates/s, in order, for a note.
fn run_figures(runs: &[serde_json::Value]) -> Result<String> {
    runs.iter()
        .map(|v| num(v, "updates_per_s").map(|x| format!("{x:.1}")))
        .collect::<Result<Vec<_>>>()
        .map(|v| v.join(", "))
}

/// `{stage}_bf16`: the median bf16 run against the stage's fp32 tch median (nothing when the
/// CPU has no bf16 instructions, so no bf16 runs were made).
fn push_bf16_row(
    report: &mut Report,
    stage: &str,
    bf16_runs: &[serde_json::Value],
    fp32_figure: f64,
) -> Result<()> {
    let Some(median) = median_run(bf16_runs)? else {
        return Ok(());
    };
    report.note(format!(
        "{stage}_bf16: tch with bf16 products (`--precision bf16`) [{}]",
        run_figures(bf16_runs)?
    ));
    report.push(Row::new(
        &format!("{stage}_bf16"),
        num(&median, "updates_per_s")?,
        "updates/s",
        "the same update in fp32 (this stage's tch median)",
        Some(fp32_figure),
    ));
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// synthetic publisher process

#[derive(Serialize)]
struct PublisherReport {
    id: usize,
    published_chunks: u64,
    published: u64,
    seconds: f64,
    acknowledged: bool,
}

fn publish(args: PublishArgs) -> Result<()> {
    let topo = Topology::load(&args.topology, &[])?;
    let rows = shmrl_proto::shape::RunShape::load(&args.shape, &topo)?.rows();
    let spec = topo.run_spec(rows.obs_dim, rows.action_dim);
    let chunk_size = topo.actors.chunk_size;
    let chunk = synthetic_chunk(
        chunk_size,
        rows.obs_dim,
        rows.action_dim,
        args.index as u64 + 1,
    );

    let node = RunNode::create(&args.run_id, &format!("bench-publisher-{}", args.index))?;
    let mut publisher =
        TransitionPublisher::connect(&node, args.index, 0, None, &spec, rows, chunk_size)?;
    let stats_sub = node
        .replay_stats()?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("replay stats subscriber: {e:?}"))?;
    // As the actor: nothing is sent before the replay server is subscribed and its spec matches.
    if publisher
        .await_replay_server(&node, &stats_sub, &spec)?
        .is_none()
    {
        return Ok(());
    }
    let t0 = Instant::now();
    loop {
        if publisher.published_chunks.is_multiple_of(8)
            && (!node.keep_running() || t0.elapsed().as_secs_f64() > args.max_seconds)
        {
            break;
        }
        publisher.send(&chunk)?;
    }
    let seconds = t0.elapsed().as_secs_f64();
    let acknowledged = publisher.await_acknowledgement(&stats_sub, Duration::from_secs(10));
    let report = PublisherReport {
        id: args.index,
        published_chunks: publisher.published_chunks,
        published: publisher.published,
        seconds,
        acknowledged,
    };
    let path = args.run_dir.join(format!("actor-{}.json", args.index));
    let mut f = File::create(&path).with_context(|| format!("writing {}", path.display()))?;
    writeln!(f, "{}", serde_json::to_string_pretty(&report)?)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_stamp_matches_known_dates() {
        assert_eq!(utc_stamp(0), "19700101-000000");
        assert_eq!(utc_stamp(951_782_400), "20000229-000000");
        assert_eq!(utc_stamp(1_700_000_000), "20231114-221320");
    }

    #[test]
    fn ratio_is_figure_over_baseline() {
        let r = Row::new("s", 10.0, "u", "b", Some(4.0));
        assert_eq!(r.ratio, Some(2.5));
        assert_eq!(Row::new("s", 10.0, "u", "b", None).ratio, None);
    }

    #[test]
    fn bench_topologies_parse() {
        for (count, envs, chunk) in [(1, 1, 1024), (2, 4, 32)] {
            let text = bench_topology("bench-t", count, envs, chunk, 1 << 20);
            let t = Topology::parse(&text, "bench", &[]).unwrap();
            assert_eq!(t.actors.max_steps_ahead, 0);
            assert_eq!(t.actors.count, count);
        }
    }

    #[test]
    fn synthetic_chunk_rows_are_valid() {
        let c = synthetic_chunk(8, 9, 2, 0);
        assert_eq!(c.len(), 8 * RowLayout::new(9, 2).row_len());
        assert!(c.iter().all(|v| v.is_finite()));
    }
}
