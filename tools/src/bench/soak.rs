//! `shmrl bench soak`: a long run of many actors, watched from outside. It launches a topology
//! (default: the local one with 8 actors) under `shmrl run` for `--minutes`, and meanwhile
//!
//! - samples every process's resident memory (`VmRSS`) every 10 s;
//! - reads the learner's status channel every 250 ms and keeps the longest time its update count
//!   stood still once it had started (a stall);
//!
//! then reads the run's `summary.json`. It reports, per process, the RSS growth from the end of
//! the warm-up (a fifth of the run, at least a minute; the replay buffer, 50 000 rows unless
//! `--set` says otherwise, is full by then) to the end against the 5 % allowed, the
//! rows lost (goal 0) and the longest stall (goal ≤ 1 s). A benchmark, not a test: it takes as
//! long as asked.

use super::utc_stamp;
use anyhow::{bail, Context, Result};
use serde_json::{json, Value};
use shmrl_launcher::status::StatusReader;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

#[derive(clap::Args)]
pub(super) struct SoakArgs {
    #[arg(long, default_value = "deploy/topologies/local-2core.toml")]
    topology: PathBuf,
    #[arg(long, default_value_t = 30.0)]
    minutes: f64,
    #[arg(long, default_value_t = 8)]
    actors: usize,
    /// More overrides of the topology.
    #[arg(long = "set")]
    overrides: Vec<String>,
    /// Where soak-<time>.json and .md go.
    #[arg(long, default_value = "deploy/benchmarks/results")]
    out: PathBuf,
}

const RSS_EVERY: Duration = Duration::from_secs(10);
const STATUS_EVERY: Duration = Duration::from_millis(250);

/// Resident memory of `pid` in kB, if it still runs.
fn rss_kb(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// The children of `pid` named by role: the program's name, and `actor-<i>` for actors.
fn processes(pid: u32) -> BTreeMap<String, u32> {
    let mut out = BTreeMap::new();
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return out;
    };
    for task in tasks.flatten() {
        let children = std::fs::read_to_string(task.path().join("children")).unwrap_or_default();
        for child in children
            .split_whitespace()
            .filter_map(|c| c.parse::<u32>().ok())
        {
            let cmdline = std::fs::read(format!("/proc/{child}/cmdline")).unwrap_or_default();
            let args: Vec<String> = cmdline
                .split(|&b| b == 0)
                .map(|a| String::from_utf8_lossy(a).into_owned())
                .collect();
            let program = Path::new(args.first().map_or("", String::as_str))
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let role = match args.iter().position(|a| a == "--index") {
                Some(i) => format!("actor-{}", args.get(i + 1).map_or("?", String::as_str)),
                None => program,
            };
            out.insert(role, child);
        }
    }
    out
}

pub(super) fn soak(a: SoakArgs, shmrl_exe: &Path) -> Result<()> {
    if !(a.minutes > 0.0 && a.minutes.is_finite()) || a.actors == 0 {
        bail!(
            "--minutes {} and --actors {}: expected > 0",
            a.minutes,
            a.actors
        );
    }
    let seconds = (a.minutes * 60.0).ceil() as u64;
    let started_at = SystemTime::now().duration_since(UNIX_EPOCH)?.as_secs();
    let stamp = utc_stamp(started_at);
    let run_id = format!("soak-{stamp}");
    let runs = std::env::temp_dir().join(format!("shmrl-soak-{}", std::process::id()));
    let mut command = Command::new(shmrl_exe);
    command
        .args([
            "run",
            &a.topology.display().to_string(),
            "--quiet",
            "--no-plots",
        ])
        .args([
            "--run-id",
            &run_id,
            "--runs-dir",
            &runs.display().to_string(),
        ])
        .args(["--set", &format!("actors.count={}", a.actors)])
        .args([
            "--set",
            "run.env_steps=0",
            "--set",
            "run.learner_updates=1000000000000",
        ])
        .args(["--set", &format!("run.max_train_seconds={seconds}")])
        // A buffer that fills during the warm-up: a filling ring is growth, but not a leak.
        .args(["--set", "replay.capacity=50000"]);
    for set in &a.overrides {
        command.args(["--set", set]);
    }
    let mut launcher = command
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .context("starting shmrl run")?;
    eprintln!(
        "[soak] {run_id}: {} actors for {} min, folder {}",
        a.actors,
        a.minutes,
        runs.join(&run_id).display()
    );
    let t0 = Instant::now();
    let mut reader = None;
    let mut rss: BTreeMap<String, Vec<(f64, u64)>> = BTreeMap::new();
    let mut next_rss = Instant::now();
    let (mut last_updates, mut last_move, mut longest_stall) = (0u64, Instant::now(), 0.0f64);
    let mut stall_at = 0.0;
    while launcher.try_wait()?.is_none() {
        if Instant::now() >= next_rss {
            next_rss += RSS_EVERY;
            let t = t0.elapsed().as_secs_f64();
            for (role, pid) in processes(launcher.id()) {
                if let Some(kb) = rss_kb(pid) {
                    rss.entry(role).or_default().push((t, kb));
                }
            }
        }
        if reader.is_none() {
            reader = StatusReader::connect(&run_id).ok();
        }
        // Stalls count while training: from the first update until the cap is near.
        let training = t0.elapsed().as_secs() + 5 < seconds;
        match reader.as_ref().map(|r| r.sample(STATUS_EVERY)) {
            Some(Ok(status)) if training => {
                if status.updates != last_updates {
                    last_updates = status.updates;
                    last_move = Instant::now();
                } else if last_updates > 0 {
                    let stood = last_move.elapsed().as_secs_f64();
                    if stood > longest_stall {
                        longest_stall = stood;
                        stall_at = t0.elapsed().as_secs_f64();
                    }
                }
            }
            _ => std::thread::sleep(STATUS_EVERY),
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    let summary: Value = serde_json::from_str(
        &std::fs::read_to_string(runs.join(&run_id).join("summary.json"))
            .context("the soak run left no summary.json")?,
    )?;
    let watched = Watched {
        wall,
        rss,
        longest_stall,
        stall_at,
    };
    report(&a, &stamp, &run_id, &watched, &summary)
}

/// What the soak saw from outside the run.
struct Watched {
    wall: f64,
    rss: BTreeMap<String, Vec<(f64, u64)>>,
    longest_stall: f64,
    stall_at: f64,
}

/// The growth per process after the warm-up, the goals, and the JSON and markdown reports.
fn report(
    a: &SoakArgs,
    stamp: &str,
    run_id: &str,
    watched: &Watched,
    summary: &Value,
) -> Result<()> {
    let Watched {
        wall,
        rss,
        longest_stall,
        stall_at,
    } = watched;
    let (wall, longest_stall, stall_at) = (*wall, *longest_stall, *stall_at);
    let warm_up = (wall / 5.0).max(60.0);
    let mut growth = BTreeMap::new();
    for (role, samples) in rss {
        let after: Vec<&(f64, u64)> = samples.iter().filter(|(t, _)| *t >= warm_up).collect();
        if let (Some(first), Some(last)) = (after.first(), after.last()) {
            let pct = 100.0 * (last.1 as f64 - first.1 as f64) / first.1 as f64;
            growth.insert(
                role.clone(),
                json!({"rss_kb_after_warm_up": first.1, "rss_kb_end": last.1, "growth_pct": pct}),
            );
        }
    }
    let worst = growth
        .values()
        .map(|g| g["growth_pct"].as_f64().unwrap_or(f64::NAN))
        .fold(f64::MIN, f64::max);
    let report = json!({
        "run_id": run_id,
        "topology": a.topology.display().to_string(),
        "actors": a.actors,
        "minutes": a.minutes,
        "wall_seconds": wall,
        "warm_up_seconds": warm_up,
        "env_steps": summary["env_steps"],
        "learner_updates": summary["learner_updates"],
        "lost": summary["lost"],
        "reconciled": summary["reconciled"],
        "stop_reason": summary["stop_reason"],
        "longest_learner_stall_seconds": longest_stall,
        "longest_stall_at_seconds": stall_at,
        "rss": growth,
        "goals": {
            "rss_growth_below_5_pct": worst < 5.0,
            "nothing_lost": summary["lost"] == 0 && summary["reconciled"] == true,
            "no_stall_over_1_s": longest_stall <= 1.0,
        },
    });
    let mut md = format!(
        "# shmrl bench soak — {stamp} UTC\n\n{} actors, {:.0} s, `{}`: {} env steps, {} updates, \
         lost {}, reconciled {}, longest learner stall {longest_stall:.2} s (at {stall_at:.0} s).\n\n\
         | process | RSS after warm-up (kB) | at the end (kB) | growth |\n| --- | ---: | ---: | ---: |\n",
        a.actors, wall, a.topology.display(), summary["env_steps"], summary["learner_updates"],
        summary["lost"], summary["reconciled"]
    );
    for (role, g) in &growth {
        md.push_str(&format!(
            "| {role} | {} | {} | {:+.2} % |\n",
            g["rss_kb_after_warm_up"],
            g["rss_kb_end"],
            g["growth_pct"].as_f64().unwrap_or(f64::NAN)
        ));
    }
    md.push_str(&format!("\nGoals: {}\n", report["goals"]));
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let base = a.out.join(format!("soak-{stamp}"));
    std::fs::write(
        base.with_extension("json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    std::fs::write(base.with_extension("md"), &md)?;
    print!("{md}");
    eprintln!("[soak] written {}", base.with_extension("md").display());
    Ok(())
}
