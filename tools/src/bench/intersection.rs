//! The env stage's intersection figure: `intersection` env steps per CPU-second in Rust (one
//! thread, uniform random discrete actions, resets included) against highway-env 1.12.1's
//! `intersection-v0` measured the same way in the same run
//! (`deploy/benchmarks/intersection_highway_env.py`; `deploy/bench` installs highway-env into
//! `.venv`). Goal: ≥ 1000×.

use super::{fmt_num, fmt_ratio, num, python_cmd, thread_cpu_seconds, Ctx, Procs, Report, Row};
use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use shmrl_envs::{Env, Space};
use std::path::Path;
use std::time::{Duration, Instant};

pub const STAGE: &str = "env_intersection";
const GOAL_RATIO: f64 = 1000.0;
/// highway-env steps only ≈ 30 times a second: a longer window than the other stages'.
const PYTHON_MIN_SECONDS: f64 = 10.0;

struct Timing {
    steps: u64,
    episodes: u64,
    seconds: f64,
    cpu_seconds: f64,
}

fn time_rust(min_seconds: f64, seed: u64) -> Result<Timing> {
    let mut env = shmrl_envs::intersection::Intersection::default();
    let Space::Discrete(n) = env.action_space() else {
        bail!("intersection: expected a discrete action space");
    };
    let mut obs = vec![0.0f32; env.observation_space().dim()];
    env.reset(Some(seed), &mut obs);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut run = |env: &mut shmrl_envs::intersection::Intersection, steps: u64| -> Result<u64> {
        let mut episodes = 0;
        for _ in 0..steps {
            let step = env.step(&[rng.gen_range(0..n) as f32], &mut obs)?;
            if step.terminated || step.truncated {
                env.reset(None, &mut obs);
                episodes += 1;
            }
        }
        Ok(episodes)
    };
    run(&mut env, 2_000)?; // warm-up
    let (mut steps, mut episodes) = (0, 0);
    let cpu0 = thread_cpu_seconds();
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < min_seconds {
        episodes += run(&mut env, 2_000)?;
        steps += 2_000;
    }
    Ok(Timing {
        steps,
        episodes,
        seconds: t0.elapsed().as_secs_f64(),
        cpu_seconds: (thread_cpu_seconds() - cpu0).max(1e-9),
    })
}

/// Adds the `env_intersection` row (and its details) to the report.
pub fn env_stage(ctx: &Ctx, report: &mut Report, procs: &mut Procs) -> Result<()> {
    let rust = time_rust(ctx.seconds, 0)?;
    let rust_rate = rust.steps as f64 / rust.cpu_seconds;
    let script = ctx.scripts.join("intersection_highway_env.py");
    let mut cmd = python_cmd(Path::new(&ctx.python), &script);
    cmd.args(["--min-seconds", &PYTHON_MIN_SECONDS.to_string()]);
    let python = procs.run_json("highway-env-intersection", cmd, Duration::from_secs(300));
    let (baseline_figure, baseline) = match &python {
        Ok(v) => (
            Some(num(v, "steps_per_cpu_s")?),
            format!(
                "{} intersection-v0 step",
                v.get("impl")
                    .and_then(|s| s.as_str())
                    .unwrap_or("highway-env")
            ),
        ),
        Err(e) => {
            report.note(format!("{STAGE}: highway-env baseline failed: {e:#}"));
            (None, "highway-env (failed)".to_string())
        }
    };
    report.note(format!(
        "{STAGE}: Rust {} steps in {:.2} s wall / {:.2} s CPU ({} episodes, uniform random actions, resets included) = {} steps/CPU-s{}",
        rust.steps,
        rust.seconds,
        rust.cpu_seconds,
        rust.episodes,
        fmt_num(rust_rate),
        match &python {
            Ok(v) => format!(
                "; highway-env {} steps in {:.2} s wall / {:.2} s CPU ({} episodes) = {} steps/CPU-s",
                num(v, "steps")?,
                num(v, "seconds")?,
                num(v, "cpu_seconds")?,
                num(v, "episodes")?,
                fmt_num(num(v, "steps_per_cpu_s")?)
            ),
            Err(_) => String::new(),
        }
    ));
    report.push(Row::new(
        STAGE,
        rust_rate,
        "steps/CPU-s",
        &baseline,
        baseline_figure,
    ));
    Ok(())
}

/// The goal line of the `env_intersection` row.
pub fn goal_line(row: &Row) -> Option<String> {
    row.ratio.map(|x| {
        format!(
            "{STAGE}: ≥ {GOAL_RATIO:.0}× highway-env's intersection-v0 step — {} ({})",
            if x >= GOAL_RATIO { "met" } else { "NOT met" },
            fmt_ratio(x)
        )
    })
}
