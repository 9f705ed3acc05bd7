//! `shmrl env oracle`: how often an intersection episode can be won at all.
//!
//! A policy sees only its observation; the oracle sees the future. From each episode's reset it
//! searches the env's own simulation depth-first over action sequences (cloning the env at each
//! step, so the other cars and their random spawns unfold exactly as they would), for one that
//! arrives without a crash. Every learned policy on the same seeds is bounded by its rate, so a
//! goal above it cannot be met by any amount of training.
//!
//! A seed is *reachable* (a sequence was found), *unreachable* (every sequence was tried) or
//! *undecided* (the node budget ran out first); the reachable rate is then a lower bound on the
//! perfect-foresight rate and reachable + undecided an upper bound.
//!
//! With a policy, each seed's greedy episode is also played and set beside the verdict: where
//! the policy loses the episodes that could be won, and whether it ever wins one the search
//! proved unwinnable (which would be a bug in the search).

use anyhow::{bail, Result};
use serde_json::{json, Value};
use shmrl_envs::intersection::Intersection;
use shmrl_envs::Env;
use shmrl_policy::eval::eval_seeds;
use shmrl_policy::mlp::Policy;
use shmrl_proto::spec::SeedUse;
use std::collections::HashSet;
use std::hash::{Hash, Hasher};

/// What the search concluded about one episode.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// The actions of a winning episode, in order.
    Reachable(Vec<u8>),
    Unreachable,
    Undecided,
}

/// One episode's search state.
struct Search {
    /// Actions in the order they are tried: the fastest first, as a win is usually found there.
    order: Vec<u8>,
    budget: u64,
    expanded: u64,
    /// States from which no win exists, so another action sequence reaching them stops there.
    dead: HashSet<u64>,
    obs: Vec<f32>,
}

/// Two env clones with equal keys evolve identically under equal actions: the same vehicles in
/// the same state, at the same step, with the random stream drawn equally far.
fn state_key(env: &Intersection) -> u64 {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    for x in env.state() {
        x.to_bits().hash(&mut h);
    }
    env.steps().hash(&mut h);
    env.rng_word_pos().hash(&mut h);
    h.finish()
}

impl Search {
    /// `Some(true)`: a win from `env` (its actions pushed onto `path`, last first);
    /// `Some(false)`: none exists; `None`: the budget ran out before either was known.
    fn from(&mut self, env: &Intersection, path: &mut Vec<u8>) -> Result<Option<bool>> {
        let mut undecided = false;
        for i in 0..self.order.len() {
            if self.expanded >= self.budget {
                return Ok(None);
            }
            self.expanded += 1;
            let action = self.order[i];
            let mut next = env.clone();
            let step = next.step(&[f32::from(action)], &mut self.obs)?;
            if step.info.crashed {
                continue;
            }
            if step.info.success {
                path.push(action);
                return Ok(Some(true));
            }
            if step.terminated || step.truncated {
                continue;
            }
            let key = state_key(&next);
            if self.dead.contains(&key) {
                continue;
            }
            match self.from(&next, path)? {
                Some(true) => {
                    path.push(action);
                    return Ok(Some(true));
                }
                Some(false) => {
                    self.dead.insert(key);
                }
                None => undecided = true,
            }
        }
        Ok(if undecided { None } else { Some(false) })
    }
}

/// The action indices ordered FASTER, IDLE, SLOWER, then the lateral ones: the order searches
/// try them in, as a win is usually found by going.
pub fn fastest_first(names: &[&str]) -> Vec<u8> {
    let rank = |n: &str| match n {
        "FASTER" => 0,
        "IDLE" => 1,
        "SLOWER" => 2,
        _ => 3,
    };
    let mut order: Vec<u8> = (0..names.len() as u8).collect();
    order.sort_by_key(|&a| rank(names[a as usize]));
    order
}

/// The verdict for the episode of `seed`, and how many env steps the search took.
pub fn solve(env: &mut Intersection, seed: u64, budget: u64) -> Result<(Verdict, u64)> {
    let order = fastest_first(env.action_names());
    let mut obs = vec![0.0; env.observation_space().dim()];
    env.reset(Some(seed), &mut obs);
    let mut search = Search {
        order,
        budget,
        expanded: 0,
        dead: HashSet::new(),
        obs,
    };
    let mut path = Vec::new();
    let verdict = match search.from(env, &mut path)? {
        Some(true) => {
            path.reverse();
            Verdict::Reachable(path)
        }
        Some(false) => Verdict::Unreachable,
        None => Verdict::Undecided,
    };
    Ok((verdict, search.expanded))
}

/// How one greedy episode of a policy ended.
fn play(env: &mut Intersection, policy: &mut dyn Policy, seed: u64) -> Result<&'static str> {
    let mut obs = vec![0.0; env.observation_space().dim()];
    let mut action = vec![0.0; env.action_space().dim()];
    env.reset(Some(seed), &mut obs);
    loop {
        policy.act(&obs, 1, &mut action);
        let step = env.step(&action, &mut obs)?;
        if step.info.crashed {
            return Ok("crashed");
        }
        if step.info.success {
            return Ok("arrived");
        }
        if step.terminated || step.truncated {
            return Ok("deadline");
        }
    }
}

/// A rate of `count` in `n` and its binomial standard error.
pub(crate) fn rate_with_se(count: usize, n: usize) -> (f64, f64) {
    let p = count as f64 / n as f64;
    (p, (p * (1.0 - p) / n as f64).sqrt())
}

/// The oracle over the `episodes` experiment test seeds of run seed `run_seed` (the seeds
/// `shmrl experiment` tests every run on), as JSON.
pub fn oracle(
    params: &toml::Table,
    run_seed: u64,
    episodes: usize,
    budget: u64,
    policy_spec: Option<&str>,
) -> Result<Value> {
    if episodes == 0 {
        bail!("--episodes 0: expected at least 1 episode");
    }
    let mut env = Intersection::from_table(params)?;
    let names = env.action_names();
    let seeds = eval_seeds(run_seed, SeedUse::ExperimentTest, episodes);
    let (mut reachable, mut unreachable, mut undecided) = (0, 0, 0);
    let mut per_seed = Vec::with_capacity(seeds.len());
    let mut total_expanded = 0;
    let mut policy = match policy_spec {
        Some(spec) => Some(crate::envtools::make_policy(spec, &env, run_seed)?),
        None => None,
    };
    // (verdict, policy outcome) → episodes
    let mut crossed = std::collections::BTreeMap::<(&str, &str), usize>::new();
    for &seed in &seeds {
        let (verdict, expanded) = solve(&mut env, seed, budget)?;
        total_expanded += expanded;
        let (name, actions) = match &verdict {
            Verdict::Reachable(a) => {
                reachable += 1;
                ("reachable", a.iter().map(|&i| names[i as usize]).collect())
            }
            Verdict::Unreachable => {
                unreachable += 1;
                ("unreachable", Vec::new())
            }
            Verdict::Undecided => {
                undecided += 1;
                ("undecided", Vec::new())
            }
        };
        let mut record = json!({
            "seed": seed, "verdict": name, "actions": actions, "env_steps": expanded,
        });
        if let Some(policy) = policy.as_mut() {
            let outcome = play(&mut env, policy.as_mut(), seed)?;
            *crossed.entry((name, outcome)).or_default() += 1;
            record["policy"] = json!(outcome);
        }
        per_seed.push(record);
    }
    let n = seeds.len();
    let (lower, lower_se) = rate_with_se(reachable, n);
    let (upper, upper_se) = rate_with_se(reachable + undecided, n);
    let mut out = json!({
        "episodes": n,
        "run_seed": run_seed,
        "seeds": "experiment test seeds",
        "budget_env_steps_per_episode": budget,
        "reachable": reachable,
        "unreachable": unreachable,
        "undecided": undecided,
        "arrived_without_crash_lower": lower,
        "arrived_without_crash_lower_se": lower_se,
        "arrived_without_crash_upper": upper,
        "arrived_without_crash_upper_se": upper_se,
        "env_steps": total_expanded,
        "per_seed": per_seed,
    });
    if let Some(spec) = policy_spec {
        let count = |v: &str, o: &str| crossed.get(&(v, o)).copied().unwrap_or(0);
        let mut table = serde_json::Map::new();
        for v in ["reachable", "unreachable", "undecided"] {
            table.insert(
                v.into(),
                json!({
                    "arrived": count(v, "arrived"),
                    "crashed": count(v, "crashed"),
                    "deadline": count(v, "deadline"),
                }),
            );
        }
        out["policy"] = json!({ "spec": spec, "outcomes_by_verdict": table });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tutorial() -> toml::Table {
        toml::from_str("preset = \"tutorial\"").unwrap()
    }

    #[test]
    fn a_found_sequence_replays_to_an_arrival_without_a_crash() {
        let mut env = Intersection::from_table(&tutorial()).unwrap();
        let mut checked = 0;
        for seed in 0..20 {
            let (verdict, expanded) = solve(&mut env, seed, 20_000).unwrap();
            assert!(expanded >= 1);
            let Verdict::Reachable(actions) = verdict else {
                continue;
            };
            let mut obs = vec![0.0; env.observation_space().dim()];
            env.reset(Some(seed), &mut obs);
            let mut last = None;
            for &a in &actions {
                last = Some(env.step(&[f32::from(a)], &mut obs).unwrap());
            }
            let last = last.expect("a win takes at least one step");
            assert!(
                last.info.success && !last.info.crashed,
                "seed {seed}: {actions:?}"
            );
            checked += 1;
        }
        assert!(checked >= 10, "only {checked} of 20 seeds reachable");
    }

    #[test]
    fn a_budget_of_one_step_decides_only_one_step_episodes() {
        let mut env = Intersection::from_table(&tutorial()).unwrap();
        let (verdict, expanded) = solve(&mut env, 3, 1).unwrap();
        assert_eq!(expanded, 1);
        assert_eq!(verdict, Verdict::Undecided);
    }

    #[test]
    fn an_episode_that_cannot_last_is_unreachable() {
        // one step to the deadline: no car arrives within a second of its start
        let params: toml::Table = toml::from_str("preset = \"tutorial\"\nduration = 1").unwrap();
        let mut env = Intersection::from_table(&params).unwrap();
        let (verdict, expanded) = solve(&mut env, 5, 1_000).unwrap();
        assert_eq!(verdict, Verdict::Unreachable);
        assert_eq!(expanded, 3, "each of the 3 actions tried once");
    }

    #[test]
    fn no_policy_wins_an_episode_the_search_proved_unwinnable() {
        // IDLE's action sequence is one of those searched, so each of its wins must be found
        let out = oracle(&tutorial(), 1, 30, 200_000, Some("idle")).unwrap();
        let table = &out["policy"]["outcomes_by_verdict"];
        assert_eq!(table["unreachable"]["arrived"], 0, "{table}");
        assert_eq!(table["undecided"]["arrived"], 0, "{table}");
        let idle_wins = table["reachable"]["arrived"].as_u64().unwrap();
        assert!(idle_wins >= 5, "{table}");
        assert!(out["reachable"].as_u64().unwrap() >= idle_wins);
        let played: u64 = ["reachable", "unreachable", "undecided"]
            .iter()
            .flat_map(|v| ["arrived", "crashed", "deadline"].map(|o| table[v][o].as_u64().unwrap()))
            .sum();
        assert_eq!(played, 30);
    }
}
