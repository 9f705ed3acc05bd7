//! The end of a run: reconcile what every actor published with what the replay server received
//! or refused, evaluate the best checkpoint on seeds never used in training, write
//! `summary.json` and `trajectories.json`, and draw the plots.

use crate::reconcile::{reconcile_actor, ActorLine};
use anyhow::{Context, Result};
use serde_json::{json, Value};
use shmrl_policy::eval::{eval_seeds, evaluate};
use shmrl_policy::load_checkpoint;
use shmrl_proto::ledger::read_lives;
use shmrl_proto::reports::{self, ActorReport, LearnerReport, ServerReport};
use shmrl_proto::spec::SeedUse;
use shmrl_proto::Topology;
use std::path::Path;
use std::time::Instant;

pub struct SummaryInput<'a> {
    pub run_id: &'a str,
    pub run_dir: &'a Path,
    pub topology: &'a Topology,
    /// How each life of each actor ended, as the launcher saw it.
    pub lives_ended: &'a [Vec<String>],
    /// How each life of the learner ended (the last one included once it has stopped).
    pub learner_lives_ended: &'a [String],
    /// How each life of the replay server ended (restarted from its snapshot after a kill).
    pub replay_lives_ended: &'a [String],
    pub interrupted: bool,
    pub failure: Option<&'a str>,
    pub train_seconds: f64,
    pub started: Instant,
    pub plots: bool,
    /// A resumed run's earlier sessions, one line each (None: a run started afresh).
    pub earlier_sessions: Option<&'a [Value]>,
}

fn read_json(path: &Path) -> Option<Value> {
    let text = std::fs::read_to_string(path).ok()?;
    serde_json::from_str(&text).ok()
}

fn u(v: &Value, key: &str) -> u64 {
    v.get(key).and_then(Value::as_u64).unwrap_or(0)
}

pub fn write(input: &SummaryInput) -> Result<Value> {
    let dir = input.run_dir;
    let topo = input.topology;
    let learner: Option<LearnerReport> = reports::read(&dir.join("learner.json"))?;
    let replay: Option<ServerReport> = reports::read(&dir.join("replay.json"))?;
    let (actors, env_steps) = reconcile_actors(input, replay.as_ref())?;
    let reconciled = actors.iter().all(|a| a.reconciled);
    let lost: i64 = actors.iter().filter_map(|a| a.lost).sum();

    let (eval, eval_last) = final_evaluations(topo, dir)?;

    let learner_stop = learner.as_ref().map(|l| l.stop_reason.as_str());
    // Only a budget in env steps or updates is a finished run; the wall-clock cap is a safety
    // stop, and a run it ended is reported as short of its budget.
    let budget_reached = input.failure.is_none()
        && !input.interrupted
        && learner_stop
            .is_some_and(|r| r.starts_with("env_steps") || r.starts_with("learner_updates"));
    let stop_reason = match (input.failure, input.interrupted) {
        (Some(f), _) => format!("failed: {}", f.lines().next().unwrap_or(f)),
        (None, true) => "interrupted (Ctrl-C)".to_string(),
        (None, false) => learner_stop
            .unwrap_or("unknown (no learner report)")
            .to_string(),
    };
    let summary = json!({
        "run_id": input.run_id,
        "env": topo.env.id,
        "algorithm": topo.algorithm.name(),
        "seed": topo.run.seed,
        "env_steps": env_steps,
        "learner_updates": learner.as_ref().map(|l| l.updates),
        // A learner killed mid-run is restarted: each life's end, and where the last resumed.
        "learner_lives_ended": input.learner_lives_ended,
        "learner_life": learner.as_ref().map(|l| l.life),
        "replay_lives_ended": input.replay_lives_ended,
        "learner_resumed_from_updates": learner.as_ref().and_then(|l| l.resumed_from_updates),
        "learner_updates_per_second": learner.as_ref().map(|l| l.updates_per_second),
        "learner_precision": learner.as_ref().map(|l| l.precision),
        // Where the learner's loop spent its time, and the share outside the update's math.
        "learner_loop_seconds": learner.as_ref().map(|l| l.loop_seconds),
        "learner_outside_update_share": learner
            .as_ref()
            .map(|l| l.loop_seconds.outside_update_share()),
        "wall_seconds": input.started.elapsed().as_secs_f64(),
        "train_seconds": input.train_seconds,
        "stop_reason": stop_reason,
        "budget_reached": budget_reached,
        // Every actor's lives reconcile (published = received + refused + lost, counted apart),
        // and the rows lost in all (in flight when a process was killed).
        "reconciled": reconciled,
        "lost": lost,
        "actors": actors,
        "hosts": crate::hosts::hosts_summary(dir, topo)?,
        "replay": replay.as_ref().map(|r| json!({
            "total_inserted": r.total_inserted,
            "buffer_len": r.buffer_len,
            "batches_served": r.batches_served,
            "refused_wrong_spec": r.refused_wrong_spec,
            "sampler": r.sampler,
            "priority_updates": r.priority_updates,
            "restored": r.restored,
            "snapshots": r.snapshots,
        })),
        "eval": eval,
        "eval_last": eval_last,
        "best_training_eval": learner.as_ref().and_then(|l| l.best.clone()),
    });
    let mut summary = summary;
    if let Some(earlier) = input.earlier_sessions {
        // What this session went on from: the checkpoint's updates and the rows the replay
        // server put back from its snapshot.
        let restored = replay.as_ref().and_then(|r| r.restored.as_ref());
        summary["resumed"] = json!({
            "session": earlier.len() + 1,
            "checkpoint_updates": learner.as_ref().and_then(|l| l.resumed_from_updates),
            "transitions_restored": restored.map_or(0, |r| r.rows),
            "inserted_before": restored.map_or(0, |r| r.total_inserted),
            "snapshot": restored.map(|r| r.path.clone()),
        });
        let mut sessions = earlier.to_vec();
        sessions.push(crate::resume::session_line(&summary));
        summary["sessions"] = json!(sessions);
    }
    let path = dir.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary)?)
        .with_context(|| format!("writing {}", path.display()))?;
    if input.plots {
        plot(dir);
    }
    Ok(summary)
}

/// Every actor's line — its lives reconciled between its own counts and the replay server's —
/// and the env steps all of them took.
fn reconcile_actors(
    input: &SummaryInput,
    replay: Option<&ServerReport>,
) -> Result<(Vec<ActorLine>, u64)> {
    let (dir, topo) = (input.run_dir, input.topology);
    let mut actors = Vec::new();
    let mut env_steps = 0u64;
    let hosts = crate::hosts::host_names(topo);
    for (i, host) in hosts.into_iter().enumerate() {
        let ingest = replay.and_then(|r| r.actors.iter().find(|a| a.id == i));
        // A remote actor's own counts come from its host's report, carried over the link.
        let (report, ledgers, ended) = if crate::hosts::is_remote(topo, i) {
            match crate::hosts::remote_actor(dir, topo, i)? {
                Some(remote) => (remote.report, remote.ledgers, remote.ended),
                None => (None, Vec::new(), Vec::new()),
            }
        } else {
            let report: Option<ActorReport> = reports::read(&dir.join(format!("actor-{i}.json")))?;
            let ended = input.lives_ended.get(i).cloned().unwrap_or_default();
            (report, read_lives(dir, i)?, ended)
        };
        let mut line = reconcile_actor(i, &ledgers, &ended, report.as_ref(), ingest);
        line.host = host;
        // The ledgers cover every life; a run without them has only the last life's report.
        env_steps += if ledgers.is_empty() {
            report.as_ref().map_or(0, |r| r.env_steps)
        } else {
            line.env_steps
        };
        actors.push(line);
    }
    Ok((actors, env_steps))
}

/// The best checkpoint's and the last policy's final evaluations (JSON, `null` where none was
/// saved); the best one's first episodes go to `trajectories.json`.
fn final_evaluations(topo: &Topology, dir: &Path) -> Result<(Value, Value)> {
    let best = dir.join("checkpoints").join("best");
    let eval = match final_eval(topo, &best, 5)? {
        Some((mut json, stats)) => {
            let seeds = eval_seeds(
                topo.run.seed,
                SeedUse::FinalEval,
                topo.run.final_eval_episodes as usize,
            );
            let trajectories = json!({
                "env": topo.env.id,
                "checkpoint": best.display().to_string(),
                "seeds": &seeds[..seeds.len().min(5)],
                "episodes": stats.trajectories,
            });
            std::fs::write(
                dir.join("trajectories.json"),
                serde_json::to_string(&trajectories)?,
            )?;
            json["checkpoint"] = json!("checkpoints/best");
            json
        }
        None => Value::Null,
    };
    // The last policy on the same seeds: a run is only as good as what it ends with, not as
    // the luckiest of its evaluations.
    let last = dir.join("checkpoints").join("last");
    let eval_last = match final_eval(topo, &last, 0)? {
        Some((mut json, _)) => {
            json["checkpoint"] = json!("checkpoints/last");
            json
        }
        None => Value::Null,
    };
    Ok((eval, eval_last))
}

/// The checkpoint `stem` (if saved) on the run's final-evaluation seeds, which neither training
/// nor the periodic evaluations used; its statistics as JSON (with the checkpoint's update count)
/// and as numbers.
fn final_eval(
    topo: &Topology,
    stem: &Path,
    record_episodes: usize,
) -> Result<Option<(Value, shmrl_policy::eval::EvalStats)>> {
    if !stem.with_extension("safetensors").exists() {
        return Ok(None);
    }
    let mut policy = load_checkpoint(stem)?;
    let seeds = eval_seeds(
        topo.run.seed,
        SeedUse::FinalEval,
        topo.run.final_eval_episodes as usize,
    );
    let make_env = || shmrl_envs::make(&topo.env.id, &topo.env.params);
    let stats = evaluate(&make_env, policy.as_mut(), &seeds, record_episodes)?;
    let mut json = stats.to_json();
    json["checkpoint_updates"] =
        json!(read_json(&stem.with_extension("json")).map_or(0, |m| u(&m, "updates")));
    Ok(Some((json, stats)))
}

/// learning_curve.png and trajectories.png through the project's Python (matplotlib).
fn plot(dir: &Path) {
    plot_script("plot_run.py", &[dir.to_path_buf()], "");
}

/// Runs `deploy/<script> ARGS… [TITLE]` with the project's Python (matplotlib); a failure only
/// skips the plot, with the reason on stderr.
pub fn plot_script(script: &str, args: &[std::path::PathBuf], title: &str) {
    // deploy/env.sh names the project's venv; without it, use the venv beside the sources.
    let venv = concat!(env!("CARGO_MANIFEST_DIR"), "/../.venv/bin/python");
    let deploy = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy");
    let python = std::env::var("SHMRL_PYTHON").unwrap_or_else(|_| {
        if Path::new(venv).exists() {
            venv.to_string()
        } else {
            "python3".to_string()
        }
    });
    let script = Path::new(deploy).join(script);
    let mut cmd = std::process::Command::new(&python);
    cmd.arg(&script).args(args);
    if !title.is_empty() {
        cmd.arg(title);
    }
    match cmd.output() {
        Ok(out) if out.status.success() => {}
        Ok(out) => eprintln!(
            "plots skipped: {python} {} failed:\n{}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
        ),
        Err(e) => eprintln!("plots skipped: cannot run {python}: {e} (deploy/setup installs it)"),
    }
}
