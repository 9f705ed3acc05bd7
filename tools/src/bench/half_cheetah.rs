//! HalfCheetah stages of the suite: env steps against Gymnasium and against the raw MuJoCo bound
//! (the `env` suite), and the end-to-end comparison of a learning TD3 run (the `e2e` suite).

use super::{
    fmt_num, num, python_cmd, python_cmd_with_its_own_threads, thread_cpu_seconds, time_env, Ctx,
    Procs, Report, Row,
};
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

/// The TD3 topology the end-to-end stage trains, as shipped.
const E2E_TOPOLOGY: &str = "deploy/experiments/halfcheetah-td3-cleanrl.toml";

/// `e2e_half_cheetah_td3*`: env steps/s while learning at one update per env step — shmrl's
/// 2-core topology (as shipped: the critics side by side, the learner unpinned; and with one
/// learner thread pinned to core 1, as it shipped before) against one process running CleanRL's
/// TD3 loop in PyTorch + Gymnasium on this machine, with PyTorch's default thread count (as
/// CleanRL runs) and with one thread.
pub(super) fn end_to_end_stage(ctx: &Ctx, report: &mut Report) -> Result<()> {
    let dir = ctx.scratch.join("e2e");
    std::fs::create_dir_all(&dir)?;
    let mut procs = Procs::new(&dir);
    let phases = LearningPhases {
        learning_starts: 5_000,
        // four learning runs now (two per side): 2 000 steps a second of --seconds keeps the
        // stage near its earlier length and `all` under ten minutes
        learn_steps: (2_000.0 * ctx.seconds).round() as u64,
    };
    let shipped = shmrl_learning_rate(
        ctx,
        &mut procs,
        &dir,
        &ShmrlSide {
            run_id: "e2e",
            topology: Path::new(E2E_TOPOLOGY),
            sets: &[],
        },
        phases,
        report,
    )?;
    // The shipped file asks for `auto` precision: bf16 products where the CPU multiplies bf16,
    // so there the fp32 learner is measured beside it (elsewhere the shipped row is fp32, and
    // bf16 would measure libtorch's emulation).
    let fp32 = if shmrl_proto::process::cpu_multiplies_bf16() {
        Some(shmrl_learning_rate(
            ctx,
            &mut procs,
            &dir,
            &ShmrlSide {
                run_id: "e2e-fp32",
                topology: Path::new(E2E_TOPOLOGY),
                sets: &["learner.precision=fp32"],
            },
            phases,
            report,
        )?)
    } else {
        report.note(
            "e2e_half_cheetah_td3 is fp32 here: this CPU has no AVX512-BF16 or AMX-BF16".into(),
        );
        None
    };
    let one_learner_thread = one_learner_thread_topology(&dir)?;
    let pinned = shmrl_learning_rate(
        ctx,
        &mut procs,
        &dir,
        &ShmrlSide {
            run_id: "e2e-one-learner-thread",
            topology: &one_learner_thread,
            sets: &[],
        },
        phases,
        report,
    )?;
    let loop_rate = |threads, autocast_bf16, procs: &mut Procs, report: &mut Report| {
        let side = CleanRlSide {
            threads,
            autocast_bf16,
        };
        cleanrl_loop_rate(ctx, procs, &dir, side, phases, report)
    };
    let default_threads = loop_rate(None, false, &mut procs, report);
    let one_thread = loop_rate(Some(1), false, &mut procs, report);
    // Against bf16 products on our side, the fair PyTorch loop uses them too.
    let bf16_autocast = fp32
        .is_some()
        .then(|| loop_rate(None, true, &mut procs, report));
    for (stage, shmrl_rate, (label, figure)) in [
        ("e2e_half_cheetah_td3", shipped, &default_threads),
        ("e2e_half_cheetah_td3_vs_1_thread", shipped, &one_thread),
        (
            "e2e_half_cheetah_td3_one_learner_thread",
            pinned,
            &default_threads,
        ),
    ] {
        report.push(Row::new(stage, shmrl_rate, "env steps/s", label, *figure));
    }
    if let Some(rate) = fp32 {
        let (label, figure) = &default_threads;
        report.push(Row::new(
            "e2e_half_cheetah_td3_fp32",
            rate,
            "env steps/s",
            label,
            *figure,
        ));
    }
    if let Some((label, figure)) = &bf16_autocast {
        report.push(Row::new(
            "e2e_half_cheetah_td3_vs_bf16_autocast",
            shipped,
            "env steps/s",
            label,
            *figure,
        ));
    }
    Ok(())
}

/// How the CleanRL-structured loop runs: `threads` PyTorch threads (`None`: PyTorch's
/// default, as CleanRL runs) and, with `autocast_bf16`, its updates' forwards under
/// PyTorch's CPU autocast to bf16.
#[derive(Debug, Clone, Copy)]
struct CleanRlSide {
    threads: Option<u32>,
    autocast_bf16: bool,
}

/// Random steps before learning, then the timed learning steps: the same on both sides.
#[derive(Debug, Clone, Copy)]
struct LearningPhases {
    learning_starts: u64,
    learn_steps: u64,
}

/// What one shmrl row runs: `topology` with `sets` on top, as run `run_id`.
struct ShmrlSide<'a> {
    run_id: &'a str,
    topology: &'a Path,
    sets: &'a [&'a str],
}

/// One `shmrl run` of `topology` over `phases` (no periodic evaluation); its learning-phase
/// env steps/s.
fn shmrl_learning_rate(
    ctx: &Ctx,
    procs: &mut Procs,
    dir: &Path,
    side: &ShmrlSide,
    phases: LearningPhases,
    report: &mut Report,
) -> Result<f64> {
    let ShmrlSide {
        run_id,
        topology,
        sets: extra_sets,
    } = *side;
    let runs_dir = dir.join("runs");
    let mut sets = vec![
        format!("learner.learning_starts={}", phases.learning_starts),
        format!("actors.random_steps={}", phases.learning_starts),
        format!(
            "run.env_steps={}",
            phases.learning_starts + phases.learn_steps
        ),
        "learner.eval_every=100000000".into(),
        "learner.eval_episodes=1".into(),
        "run.final_eval_episodes=1".into(),
    ];
    sets.extend(extra_sets.iter().map(|set| set.to_string()));
    let mut cmd = Command::new(&ctx.shmrl_exe);
    cmd.arg("run")
        .arg(topology)
        .arg("--runs-dir")
        .arg(&runs_dir)
        .args(["--run-id", run_id, "--quiet", "--no-plots", "--bin-dir"])
        .arg(&ctx.bin_dir);
    for set in &sets {
        cmd.args(["--set", set]);
    }
    procs.spawn(run_id, cmd)?;
    let status = procs.wait(run_id, Duration::from_secs(900))?;
    if !status.success() {
        bail!(
            "shmrl run {run_id} failed ({status}); its log:\n{}",
            procs.tail(run_id)
        );
    }
    let (rate, steps, seconds) = learning_phase_rate(&runs_dir.join(run_id).join("metrics.csv"))?;
    if rate <= 0.0 {
        return Err(anyhow!("{run_id}: shmrl learning-phase rate {rate}"));
    }
    report.note(format!(
        "{run_id} ({}): {steps} env steps in {seconds:.1} s of learning phase",
        topology.display()
    ));
    Ok(rate)
}

/// The shipped TD3 topology as it shipped until 2026-12-22: one learner thread pinned to core 1
/// (no critics side by side), fp32, the actor and the replay server on core 0 at the default
/// nice level. Written into `dir`.
fn one_learner_thread_topology(dir: &Path) -> Result<std::path::PathBuf> {
    let text = std::fs::read_to_string(E2E_TOPOLOGY)?;
    let mut table: toml::Table = toml::from_str(&text)?;
    fn section<'t>(table: &'t mut toml::Table, name: &str) -> Result<&'t mut toml::Table> {
        table
            .get_mut(name)
            .and_then(toml::Value::as_table_mut)
            .ok_or_else(|| anyhow!("{E2E_TOPOLOGY}: no [{name}] table"))
    }
    let learner = section(&mut table, "learner")?;
    learner.insert("cpu".into(), toml::Value::Integer(1));
    learner.insert("threads".into(), toml::Value::Integer(1));
    learner.insert("parallel_critics".into(), toml::Value::Boolean(false));
    learner.insert("precision".into(), toml::Value::String("fp32".into()));
    section(&mut table, "actors")?.remove("nice");
    section(&mut table, "replay")?.remove("nice");
    let path = dir.join("halfcheetah-td3-cleanrl-one-learner-thread.toml");
    std::fs::write(&path, toml::to_string(&table)?)?;
    Ok(path)
}

/// The CleanRL-structured loop's learning-phase env steps/s as `side` runs it, labelled for
/// the table; `None` as the figure (and a note) when it failed.
fn cleanrl_loop_rate(
    ctx: &Ctx,
    procs: &mut Procs,
    dir: &Path,
    side: CleanRlSide,
    phases: LearningPhases,
    report: &mut Report,
) -> (String, Option<f64>) {
    let CleanRlSide {
        threads,
        autocast_bf16,
    } = side;
    let autocast = if autocast_bf16 { "bf16" } else { "off" };
    let mut run = || -> Result<(String, f64)> {
        let (python, script) = (
            std::path::absolute(&ctx.torch_python)?,
            std::path::absolute(ctx.scripts.join("cleanrl_td3_loop.py"))?,
        );
        let mut py = match threads {
            Some(_) => python_cmd(&python, &script),
            None => python_cmd_with_its_own_threads(&python, &script),
        };
        py.current_dir(dir).args([
            "--learning-starts".to_string(),
            phases.learning_starts.to_string(),
            "--learn-steps".into(),
            phases.learn_steps.to_string(),
            "--threads".into(),
            threads.unwrap_or(0).to_string(),
            "--autocast".into(),
            autocast.into(),
        ]);
        let name = format!(
            "cleanrl-td3-threads-{}{}",
            threads.map_or("default".into(), |t| t.to_string()),
            if autocast_bf16 { "-bf16-autocast" } else { "" }
        );
        let v = procs.run_json(&name, py, Duration::from_secs(1200))?;
        report.note(format!(
            "{name}: {} env steps in {:.1} s ({:.1} s CPU), {} PyTorch thread(s)",
            num(&v, "learn_steps")?,
            num(&v, "seconds")?,
            num(&v, "cpu_seconds")?,
            num(&v, "threads")?
        ));
        let label = format!(
            "CleanRL-structured TD3 loop, {}, {} thread(s){}{}",
            v["impl"].as_str().unwrap_or("pytorch"),
            num(&v, "threads")?,
            if threads.is_none() {
                " (PyTorch's default)"
            } else {
                ""
            },
            if autocast_bf16 { ", bf16 autocast" } else { "" }
        );
        Ok((label, num(&v, "steps_per_s")?))
    };
    match run() {
        Ok((label, figure)) => (label, Some(figure)),
        Err(e) => {
            report.note(format!(
                "e2e baseline with threads {threads:?}, autocast {autocast} failed: {e:#}"
            ));
            ("CleanRL-structured TD3 loop (failed)".into(), None)
        }
    }
}
