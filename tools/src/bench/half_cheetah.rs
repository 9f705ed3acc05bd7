//! HalfCheetah stages of the suite: env steps against Gymnasium and against the raw MuJoCo bound
//! (the `env` suite), and the end-to-end comparison of a learning TD3 run (the `e2e` suite).

use super::{fmt_num, num, python_cmd, thread_cpu_seconds, time_env, Ctx, Procs, Report, Row};
use anyhow::{anyhow, bail, Result};
use mujoco_rs::prelude::MjData;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use shmrl_envs::half_cheetah::{shared_model, HalfCheetahConfig, HALF_CHEETAH_ID};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

/// What no HalfCheetah env can beat: set 6 random controls, `frame_skip` × `mj_step`, nothing
/// else (no observation, reward or info); back to the default pose every 1000 env steps.
/// Returns (env steps, wall s, CPU s).
fn raw_mujoco_bound(round: u64, min_seconds: f64, seed: u64) -> Result<(u64, f64, f64)> {
    let config = HalfCheetahConfig::default();
    let model = shared_model(&config.resolved_model_path()?)?;
    let mut data = MjData::new(model);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut run = |data: &mut MjData<_>, n: u64| {
        for i in 0..n {
            for c in data.ctrl_mut() {
                *c = f64::from(rng.gen_range(-1.0f32..=1.0));
            }
            for _ in 0..config.frame_skip {
                data.step();
            }
            if (i + 1) % 1000 == 0 {
                data.reset();
            }
        }
    };
    run(&mut data, round.min(10_000));
    data.reset();
    let (cpu0, t0) = (thread_cpu_seconds(), Instant::now());
    let mut steps = 0;
    loop {
        run(&mut data, round);
        steps += round;
        if t0.elapsed().as_secs_f64() >= min_seconds {
            break;
        }
    }
    Ok((
        steps,
        t0.elapsed().as_secs_f64(),
        thread_cpu_seconds() - cpu0,
    ))
}

/// `env_half_cheetah` (shmrl's env against the raw bound, the ≥ 0.95 goal) and
/// `env_half_cheetah_vs_gymnasium`. Rounds of the two Rust sides alternate and each side's best
/// counts, so that a busy neighbour on the shared cores does not decide the ratio.
pub(super) fn env_stage(ctx: &Ctx, report: &mut Report) -> Result<()> {
    let dir = ctx.scratch.join("env-half-cheetah");
    std::fs::create_dir_all(&dir)?;
    let mut procs = Procs::new(&dir);
    let mut env_best = 0.0f64;
    let mut bound_best = 0.0f64;
    let mut notes = Vec::new();
    for rep in 0..ctx.repeats.max(2) {
        let env = time_env(HALF_CHEETAH_ID, None, true, 5_000, ctx.seconds, rep as u64)?;
        let (steps, wall, cpu) = raw_mujoco_bound(5_000, ctx.seconds, rep as u64)?;
        env_best = env_best.max(env.steps_per_cpu_s);
        bound_best = bound_best.max(steps as f64 / cpu);
        notes.push(format!(
            "env {} /CPU-s ({} steps, {:.2} s), bound {} /CPU-s ({steps} steps, {wall:.2} s)",
            fmt_num(env.steps_per_cpu_s),
            env.steps,
            env.seconds,
            fmt_num(steps as f64 / cpu)
        ));
    }
    report.note(format!(
        "env_half_cheetah: random actions, 5 × mj_step per env step; runs: {}",
        notes.join("; ")
    ));
    report.push(Row::new(
        "env_half_cheetah",
        env_best,
        "steps/CPU-s",
        "raw MuJoCo bound (6 random controls + 5 × mj_step in a Rust loop, same model)",
        Some(bound_best),
    ));

    let mut cmd = python_cmd(
        Path::new(&ctx.python),
        &std::path::absolute(ctx.scripts.join("half_cheetah_gymnasium.py"))?,
    );
    // Python's MuJoCo writes MUJOCO_LOG.TXT into its working directory
    cmd.current_dir(&dir)
        .args(["--steps", "5000", "--min-seconds", &ctx.seconds.to_string()]);
    let gymnasium = procs.run_json("gymnasium-half-cheetah", cmd, Duration::from_secs(300));
    let (figure, label) = match &gymnasium {
        Ok(v) => {
            report.note(format!(
                "env_half_cheetah_vs_gymnasium: Gymnasium {} steps in {:.2} s wall / {:.2} s CPU",
                num(v, "steps")?,
                num(v, "seconds")?,
                num(v, "cpu_seconds")?
            ));
            (
                Some(num(v, "steps_per_cpu_s")?),
                v["impl"].as_str().unwrap_or("gymnasium").to_string(),
            )
        }
        Err(e) => {
            report.note(format!(
                "env_half_cheetah_vs_gymnasium: baseline failed: {e:#}"
            ));
            (None, "gymnasium HalfCheetah-v5 (failed)".to_string())
        }
    };
    report.push(Row::new(
        "env_half_cheetah_vs_gymnasium",
        env_best,
        "steps/CPU-s",
        &label,
        figure,
    ));
    Ok(())
}

/// Env steps per second of the learning phase from a run's metrics.csv: from the first row
/// with an update to the last training row (evaluation rows excluded).
fn learning_phase_rate(metrics_csv: &Path) -> Result<(f64, u64, f64)> {
    let training: Vec<(f64, u64)> = shmrl_launcher::metrics::read(metrics_csv)?
        .into_iter()
        .filter(|r| r.updates > 0 && !r.name.starts_with("eval/"))
        .map(|r| (r.wall_s, r.env_steps))
        .collect();
    let (first, last) = (training.first().copied(), training.last().copied());
    match (first, last) {
        (Some((w0, s0)), Some((w1, s1))) if w1 > w0 && s1 > s0 => {
            Ok(((s1 - s0) as f64 / (w1 - w0), s1 - s0, w1 - w0))
        }
        _ => bail!(
            "{}: no learning phase in the metrics",
            metrics_csv.display()
        ),
    }
}

/// `e2e_half_cheetah_td3`: env steps/s while learning at one update per env step — shmrl's
/// 2-core topology (deploy/experiments/halfcheetah-td3-cleanrl.toml) against one process
/// running CleanRL's TD3 loop in PyTorch + Gymnasium on this machine.
pub(super) fn end_to_end_stage(ctx: &Ctx, report: &mut Report) -> Result<()> {
    let dir = ctx.scratch.join("e2e");
    std::fs::create_dir_all(&dir)?;
    let mut procs = Procs::new(&dir);
    let learning_starts = 5_000u64;
    let learn_steps = (3_000.0 * ctx.seconds).round() as u64;
    let runs_dir = dir.join("runs");
    let mut cmd = Command::new(&ctx.shmrl_exe);
    cmd.args(["run", "deploy/experiments/halfcheetah-td3-cleanrl.toml"])
        .arg("--runs-dir")
        .arg(&runs_dir)
        .args(["--run-id", "e2e", "--quiet", "--no-plots", "--bin-dir"])
        .arg(&ctx.bin_dir)
        .args([
            "--set".to_string(),
            format!("learner.learning_starts={learning_starts}"),
            "--set".into(),
            format!("actors.random_steps={learning_starts}"),
            "--set".into(),
            format!("run.env_steps={}", learning_starts + learn_steps),
            "--set".into(),
            "learner.eval_every=100000000".into(),
            "--set".into(),
            "learner.eval_episodes=1".into(),
            "--set".into(),
            "run.final_eval_episodes=1".into(),
        ]);
    procs.spawn("shmrl-e2e", cmd)?;
    let status = procs.wait("shmrl-e2e", Duration::from_secs(900))?;
    if !status.success() {
        bail!(
            "shmrl run failed ({status}); its log:\n{}",
            procs.tail("shmrl-e2e")
        );
    }
    let (shmrl_rate, steps, seconds) = learning_phase_rate(&runs_dir.join("e2e/metrics.csv"))?;
    report.note(format!(
        "e2e_half_cheetah_td3: shmrl (1 actor + replay on core 0, learner on core 1) {steps} env steps in {seconds:.1} s of learning phase"
    ));

    let mut py = python_cmd(
        &std::path::absolute(&ctx.torch_python)?,
        &std::path::absolute(ctx.scripts.join("cleanrl_td3_loop.py"))?,
    );
    py.current_dir(&dir).args([
        "--learning-starts",
        &learning_starts.to_string(),
        "--learn-steps",
        &learn_steps.to_string(),
    ]);
    let torch = procs.run_json("cleanrl-td3", py, Duration::from_secs(1200));
    let (figure, label) = match &torch {
        Ok(v) => {
            report.note(format!(
                "e2e_half_cheetah_td3: single-process loop {} env steps in {:.1} s ({:.1} s CPU)",
                num(v, "learn_steps")?,
                num(v, "seconds")?,
                num(v, "cpu_seconds")?
            ));
            (
                Some(num(v, "steps_per_s")?),
                format!(
                    "CleanRL-structured TD3 loop, {}",
                    v["impl"].as_str().unwrap_or("pytorch")
                ),
            )
        }
        Err(e) => {
            report.note(format!("e2e_half_cheetah_td3: baseline failed: {e:#}"));
            (None, "CleanRL-structured TD3 loop (failed)".into())
        }
    };
    if shmrl_rate <= 0.0 {
        return Err(anyhow!("shmrl learning-phase rate {shmrl_rate}"));
    }
    report.push(Row::new(
        "e2e_half_cheetah_td3",
        shmrl_rate,
        "env steps/s",
        &label,
        figure,
    ));
    Ok(())
}
