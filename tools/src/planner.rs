//! `shmrl env plan`: intersection episodes played by planning at every decision with the env's
//! own model of the present and no knowledge of the future.
//!
//! The oracle ([`crate::oracle`]) sees each episode's own future spawns. This planner sees the
//! whole present instead — every vehicle, those outside the observation too, with the IDM's
//! hidden parameters and yielding flags — and simulates `samples` futures whose spawns are drawn
//! afresh ([`Intersection::redraw_future`]). At each step it scores every open-loop plan
//! (`depth` actions chosen, then one more action held to the end) by the futures it wins
//! without a crash, fewer crashes breaking ties and faster plans breaking the rest, plays the
//! best plan's first action, and plans again at the next step. Every plan is scored on the same
//! futures, so plans are compared on equal traffic.
//!
//! With `observed_only` the simulated copy first forgets what the policy's observation does not
//! show ([`Intersection::forget_unobserved`]): the cars out of its sight and those spawned
//! since, and every driver's hidden IDM exponent.
//!
//! What it measures: how often acting on the present alone wins, with a perfect model of the
//! cars and an honest ignorance of the spawns to come. A learned policy sees less (its
//! observation) and must learn its model; the oracle sees more (the spawns). The planner is not
//! a bound either way — a closed-loop policy can beat re-planned open-loop plans — but it
//! splits the oracle's lead into what foresight buys and what knowing the present buys.

use crate::oracle::{fastest_first, rate_with_se};
use anyhow::{bail, Result};
use serde_json::{json, Value};
use shmrl_envs::intersection::Intersection;
use shmrl_envs::Env;
use shmrl_policy::eval::eval_seeds;
use shmrl_proto::demonstrations::DemoHeader;
use shmrl_proto::spec::{episode_seed, SeedUse};
use shmrl_proto::wire::{RowLayout, Transition};
use std::path::Path;

/// Where the recorded episodes' seeds start among a run seed's training seeds: far past any
/// actor's first resets (`stream · 4096 + env`), and never an evaluation seed, whose use differs.
const RECORD_SEED_INDEX: u64 = 1 << 40;

/// How hard the planner looks at each decision.
#[derive(Debug, Clone, Copy)]
pub struct PlanSettings {
    /// Futures simulated per decision.
    pub samples: usize,
    /// Actions chosen freely before the held one.
    pub depth: usize,
    /// Threads sharing the episodes.
    pub threads: usize,
    /// Simulate only what the observation shows ([`Intersection::forget_unobserved`]).
    pub observed_only: bool,
}

impl PlanSettings {
    fn check(&self) -> Result<()> {
        if self.samples == 0 {
            bail!("--samples 0: expected at least 1 simulated future per decision");
        }
        if self.threads == 0 {
            bail!("--threads 0: expected at least 1 thread");
        }
        Ok(())
    }
}

/// How one simulated or real episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    Arrived,
    Crashed,
    Deadline,
}

impl Ending {
    pub fn name(self) -> &'static str {
        match self {
            Ending::Arrived => "arrived",
            Ending::Crashed => "crashed",
            Ending::Deadline => "deadline",
        }
    }
}

/// Every plan of `depth + 1` actions, in the order ties go: the fastest first. The last action
/// is held until the episode ends.
pub fn candidate_plans(order: &[u8], depth: usize) -> Vec<Vec<u8>> {
    let mut plans = vec![Vec::new()];
    for _ in 0..=depth {
        plans = plans
            .iter()
            .flat_map(|p| {
                order.iter().map(move |&a| {
                    let mut next = p.clone();
                    next.push(a);
                    next
                })
            })
            .collect();
    }
    plans
}

/// SplitMix64: well-mixed seeds for the simulated futures from (episode seed, step, sample).
fn mix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// A future's seed: distinct for every episode, step and sample, and never the episode's own
/// stream (which is seeded with the episode seed itself and drawn from since the reset).
fn future_seed(episode_seed: u64, step: u32, sample: usize) -> u64 {
    mix(mix(mix(episode_seed ^ 0x504C_414E) ^ u64::from(step)) ^ sample as u64)
}

/// Plays `plan` (its last action held) on a copy of `env` in the future of `seed`.
fn simulate(env: &Intersection, plan: &[u8], seed: u64, obs: &mut [f32]) -> Result<(Ending, u64)> {
    let mut sim = env.clone();
    sim.redraw_future(seed);
    let mut steps = 0;
    loop {
        let action = plan[steps.min(plan.len() - 1)];
        let step = sim.step(&[f32::from(action)], obs)?;
        steps += 1;
        if step.info.crashed {
            return Ok((Ending::Crashed, steps as u64));
        }
        if step.info.success {
            return Ok((Ending::Arrived, steps as u64));
        }
        if step.terminated || step.truncated {
            return Ok((Ending::Deadline, steps as u64));
        }
    }
}

/// The first action of the best plan from `env` now, and the env steps simulated to find it.
pub fn choose(
    env: &Intersection,
    plans: &[Vec<u8>],
    settings: &PlanSettings,
    episode_seed: u64,
    obs: &mut [f32],
) -> Result<(u8, u64)> {
    let seeds: Vec<u64> = (0..settings.samples)
        .map(|k| future_seed(episode_seed, env.steps(), k))
        .collect();
    let known = settings.observed_only.then(|| {
        let mut known = env.clone();
        known.forget_unobserved();
        known
    });
    let start = known.as_ref().unwrap_or(env);
    let mut best = (plans[0][0], 0usize, usize::MAX);
    let mut simulated = 0;
    for plan in plans {
        let (mut wins, mut crashes) = (0, 0);
        for &seed in &seeds {
            let (ending, steps) = simulate(start, plan, seed, obs)?;
            simulated += steps;
            match ending {
                Ending::Arrived => wins += 1,
                Ending::Crashed => crashes += 1,
                Ending::Deadline => {}
            }
        }
        if wins > best.1 || (wins == best.1 && crashes < best.2) {
            best = (plan[0], wins, crashes);
        }
    }
    Ok((best.0, simulated))
}

/// One real episode of `seed` played by the planner: how it ended and the env steps simulated.
/// With `rows`, each step is appended to it as a transition row (the discount column holding
/// the steps, 1; see `shmrl_proto::demonstrations`).
pub fn play(
    env: &mut Intersection,
    plans: &[Vec<u8>],
    settings: &PlanSettings,
    seed: u64,
    mut rows: Option<&mut Vec<f32>>,
) -> Result<(Ending, u64)> {
    let dim = env.observation_space().dim();
    let layout = RowLayout::new(dim, 1);
    let mut obs = vec![0.0; dim];
    let mut next_obs = obs.clone();
    let mut scratch = obs.clone();
    env.reset(Some(seed), &mut obs);
    let mut simulated = 0;
    loop {
        let (action, steps) = choose(env, plans, settings, seed, &mut scratch)?;
        simulated += steps;
        let action = [f32::from(action)];
        let step = env.step(&action, &mut next_obs)?;
        if let Some(rows) = rows.as_deref_mut() {
            let transition = Transition {
                obs: &obs,
                action: &action,
                reward: step.reward as f32,
                next_obs: &next_obs,
                terminated: step.terminated,
                truncated: step.truncated,
                discount: 1.0,
            };
            layout.push(&transition, rows);
        }
        std::mem::swap(&mut obs, &mut next_obs);
        if step.info.crashed {
            return Ok((Ending::Crashed, simulated));
        }
        if step.info.success {
            return Ok((Ending::Arrived, simulated));
        }
        if step.terminated || step.truncated {
            return Ok((Ending::Deadline, simulated));
        }
    }
}

/// One episode's seed, ending, env steps simulated, and its rows when recorded.
type Played = (u64, Ending, u64, Vec<f32>);

/// The planner's episodes of `seeds`, split over `settings.threads` threads, in seed order.
fn play_all(
    env: &Intersection,
    plans: &[Vec<u8>],
    settings: &PlanSettings,
    seeds: &[u64],
    record: bool,
) -> Result<Vec<Played>> {
    let chunk = seeds.len().div_ceil(settings.threads);
    let parts: Vec<Result<Vec<Played>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = seeds
            .chunks(chunk)
            .map(|part| {
                let mut env = env.clone();
                scope.spawn(move || {
                    part.iter()
                        .map(|&seed| {
                            let mut rows = Vec::new();
                            let recorder = record.then_some(&mut rows);
                            let (ending, steps) = play(&mut env, plans, settings, seed, recorder)?;
                            Ok((seed, ending, steps, rows))
                        })
                        .collect()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a planner thread panicked"))
            .collect()
    });
    let mut played = Vec::with_capacity(seeds.len());
    for part in parts {
        played.extend(part?);
    }
    Ok(played)
}

/// The planner over the `episodes` experiment test seeds of run seed `run_seed` (the seeds the
/// oracle and `shmrl experiment` use), as JSON.
pub fn plan(
    params: &toml::Table,
    run_seed: u64,
    episodes: usize,
    settings: PlanSettings,
) -> Result<Value> {
    if episodes == 0 {
        bail!("--episodes 0: expected at least 1 episode");
    }
    settings.check()?;
    let env = Intersection::from_table(params)?;
    let plans = candidate_plans(&fastest_first(env.action_names()), settings.depth);
    let seeds = eval_seeds(run_seed, SeedUse::ExperimentTest, episodes);
    let results = play_all(&env, &plans, &settings, &seeds, false)?;
    let mut per_seed = Vec::with_capacity(seeds.len());
    let (mut arrived, mut crashed, mut deadline, mut simulated) = (0, 0, 0, 0);
    for (seed, ending, steps, _) in results {
        match ending {
            Ending::Arrived => arrived += 1,
            Ending::Crashed => crashed += 1,
            Ending::Deadline => deadline += 1,
        }
        simulated += steps;
        per_seed.push(json!({ "seed": seed, "outcome": ending.name(), "env_steps": steps }));
    }
    let n = seeds.len();
    let (rate, rate_se) = rate_with_se(arrived, n);
    let (crash, crash_se) = rate_with_se(crashed, n);
    Ok(json!({
        "episodes": n,
        "run_seed": run_seed,
        "seeds": "experiment test seeds",
        "samples": settings.samples,
        "depth": settings.depth,
        "plans_per_decision": plans.len(),
        "observed_only": settings.observed_only,
        "arrived_without_crash_rate": rate,
        "arrived_without_crash_se": rate_se,
        "crash_rate": crash,
        "crash_se": crash_se,
        "timeout_rate": deadline as f64 / n as f64,
        "env_steps_simulated": simulated,
        "per_seed": per_seed,
    }))
}

/// Records the planner's episodes on `episodes` training seeds of `run_seed` as a
/// demonstration file (`STEM.json`, `STEM.rows`) for `algorithm.demonstrations`, with the
/// `[env]` section `env` (`id` and every setting, as the run's topology will hold it).
pub fn record(
    env_section: &toml::Table,
    run_seed: u64,
    episodes: usize,
    settings: PlanSettings,
    stem: &Path,
) -> Result<Value> {
    if episodes == 0 {
        bail!("--episodes 0: expected at least 1 episode");
    }
    let mut params = env_section.clone();
    match params.remove("id") {
        Some(toml::Value::String(id)) if id == shmrl_envs::intersection::INTERSECTION_ID => {}
        other => bail!(
            "field `env.id`: value {}, expected \"{}\" (the planner plays intersection only)",
            other.map_or("missing".to_string(), |v| v.to_string()),
            shmrl_envs::intersection::INTERSECTION_ID
        ),
    }
    settings.check()?;
    let env = Intersection::from_table(&params)?;
    let plans = candidate_plans(&fastest_first(env.action_names()), settings.depth);
    let seeds: Vec<u64> = (0..episodes as u64)
        .map(|i| episode_seed(run_seed, SeedUse::Training, RECORD_SEED_INDEX + i))
        .collect();
    let (mut rows, mut endings) = (Vec::new(), [0usize; 3]);
    for (_, ending, _, episode_rows) in play_all(&env, &plans, &settings, &seeds, true)? {
        endings[ending as usize] += 1;
        rows.extend(episode_rows);
    }
    let header = DemoHeader {
        format: String::new(),
        env: serde_json::to_value(env_section)?,
        obs_dim: env.observation_space().dim(),
        action_dim: 1,
        rows: 0,
        crc32c: 0,
        made_by: json!({
            "teacher": "shmrl env plan (the present state, futures with redrawn spawns)",
            "samples": settings.samples,
            "depth": settings.depth,
            "observed_only": settings.observed_only,
            "episodes": episodes,
            "seeds": format!("training seeds {RECORD_SEED_INDEX}.. of run seed {run_seed}"),
            "arrived_without_crash": endings[Ending::Arrived as usize],
            "crashed": endings[Ending::Crashed as usize],
            "deadline": endings[Ending::Deadline as usize],
        }),
    };
    let header = shmrl_proto::demonstrations::write(stem, header, &rows)?;
    Ok(serde_json::to_value(header)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tutorial() -> Intersection {
        let params = toml::from_str("preset = \"tutorial\"\ntime_limit_terminal = true").unwrap();
        Intersection::from_table(&params).unwrap()
    }

    #[test]
    fn a_recording_is_the_same_on_one_thread_or_two_and_refuses_another_env() {
        let section: toml::Table =
            toml::from_str("id = \"intersection\"\npreset = \"tutorial\"").unwrap();
        let dir = std::env::temp_dir().join(format!("shmrl-record-{}", std::process::id()));
        let on_threads = |threads| PlanSettings {
            samples: 2,
            depth: 0,
            threads,
            observed_only: false,
        };
        let mut crcs = Vec::new();
        for threads in [1, 2] {
            let stem = dir.join(format!("t{threads}"));
            let header = record(&section, 4, 3, on_threads(threads), &stem).unwrap();
            crcs.push((header["crc32c"].clone(), header["rows"].clone()));
        }
        assert_eq!(crcs[0], crcs[1]);
        let quadrotor: toml::Table = toml::from_str("id = \"quadrotor\"").unwrap();
        let e = record(&quadrotor, 4, 1, on_threads(1), &dir.join("q")).unwrap_err();
        assert!(
            e.to_string()
                .contains("field `env.id`: value \"quadrotor\", expected \"intersection\""),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn plans_enumerate_every_sequence_fastest_first() {
        let plans = candidate_plans(&[2, 1, 0], 1);
        assert_eq!(plans.len(), 9);
        assert_eq!(plans[0], vec![2, 2]);
        assert_eq!(plans[1], vec![2, 1]);
        assert_eq!(plans[8], vec![0, 0]);
        let mut unique = plans.clone();
        unique.dedup();
        assert_eq!(unique.len(), 9);
    }

    #[test]
    fn a_redrawn_future_keeps_the_present_and_changes_the_spawns() {
        let mut env = tutorial();
        let mut obs = vec![0.0; env.observation_space().dim()];
        env.reset(Some(3), &mut obs);
        let present = env.state();
        let mut a = env.clone();
        a.redraw_future(11);
        assert_eq!(
            a.state(),
            present,
            "redrawing the future must not move the present"
        );
        let mut b = env.clone();
        b.redraw_future(11);
        let mut c = env.clone();
        c.redraw_future(12);
        let (mut same, mut differ) = (true, false);
        for _ in 0..12 {
            let (sa, sb, sc) = (
                a.step(&[1.0], &mut obs).unwrap(),
                b.step(&[1.0], &mut obs).unwrap(),
                c.step(&[1.0], &mut obs).unwrap(),
            );
            same &= a.state() == b.state();
            differ |= a.state() != c.state();
            if sa.terminated || sb.terminated || sc.terminated || sa.truncated {
                break;
            }
        }
        assert!(same, "one future seed must give one future");
        assert!(differ, "another future seed must spawn other cars");
    }

    #[test]
    fn the_planner_beats_always_idle_and_never_sees_the_real_future() {
        let mut env = tutorial();
        let settings = PlanSettings {
            samples: 4,
            depth: 1,
            threads: 1,
            observed_only: false,
        };
        let plans = candidate_plans(&fastest_first(env.action_names()), settings.depth);
        let idle = env
            .action_names()
            .iter()
            .position(|&n| n == "IDLE")
            .unwrap() as u8;
        let (mut planner_wins, mut idle_wins) = (0, 0);
        let mut obs = vec![0.0; env.observation_space().dim()];
        for seed in 0..30 {
            let (ending, simulated) = play(&mut env, &plans, &settings, seed, None).unwrap();
            assert!(simulated > 0);
            planner_wins += usize::from(ending == Ending::Arrived);
            env.reset(Some(seed), &mut obs);
            loop {
                let step = env.step(&[f32::from(idle)], &mut obs).unwrap();
                if step.info.crashed {
                    break;
                }
                if step.info.success {
                    idle_wins += 1;
                    break;
                }
                if step.terminated || step.truncated {
                    break;
                }
            }
        }
        assert!(
            planner_wins >= idle_wins + 5,
            "planner {planner_wins} / 30 against IDLE {idle_wins} / 30"
        );
        // The futures it simulates are seeded apart from the episode's own stream.
        for seed in 0..100u64 {
            for step in 0..13 {
                for k in 0..8 {
                    assert_ne!(future_seed(seed, step, k), seed);
                }
            }
        }
    }
}
