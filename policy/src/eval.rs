//! Deterministic evaluation: one env per seed, stepped together so the policy runs batched.
//! Used by the learner (periodic greedy evaluation), the launcher (final evaluation of the best
//! checkpoint) and `shmrl eval` / `shmrl env rollout`.

use crate::mlp::Policy;
use serde::Serialize;
use shmrl_envs::{Env, EnvError, Space};
use shmrl_proto::spec::{episode_seed, SeedUse};

#[derive(Debug, Clone, Serialize, Default)]
pub struct EvalStats {
    pub episodes: usize,
    pub mean_return: f64,
    pub std_return: f64,
    pub success_rate: f64,
    pub crash_rate: f64,
    /// Episodes that reached the time limit without an arrival or a crash (from
    /// `Info::time_limit`, so a terminal time-out counts too).
    pub timeout_rate: f64,
    /// Episodes that succeeded without crashing (intersection: arrived on a step with no
    /// collision; an episode can count in both `success_rate` and `crash_rate`).
    pub success_without_crash_rate: f64,
    pub mean_length: f64,
    /// Standard errors of the means above over the episodes (binomial √(p(1−p)/n) for rates,
    /// σ/√n for the return), so every reported rate carries its uncertainty.
    pub mean_return_se: f64,
    pub success_rate_se: f64,
    pub crash_rate_se: f64,
    pub success_without_crash_rate_se: f64,
    #[serde(skip)]
    pub returns: Vec<f64>,
    /// Observations per step of the first recorded episodes (the start observation included).
    #[serde(skip)]
    pub trajectories: Vec<Vec<Vec<f32>>>,
}

impl EvalStats {
    /// The statistics as JSON, as every report and CLI output writes them.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).expect("evaluation statistics are plain numbers")
    }
}

/// Runs one episode per seed with `policy` (actions clipped to the env's Box bounds).
pub fn evaluate(
    make_env: &dyn Fn() -> Result<Box<dyn Env>, EnvError>,
    policy: &mut dyn Policy,
    seeds: &[u64],
    record_episodes: usize,
) -> Result<EvalStats, EnvError> {
    let mut envs: Vec<Box<dyn Env>> = Vec::with_capacity(seeds.len());
    for _ in seeds {
        envs.push(make_env()?);
    }
    let Some(first) = envs.first() else {
        return Ok(EvalStats::default());
    };
    let obs_dim = first.observation_space().dim();
    let action_space = first.action_space();
    let act_dim = action_space.dim();
    let (low, high) = match &action_space {
        Space::Box { low, high } => (low.clone(), high.clone()),
        Space::Discrete(n) => (vec![0.0], vec![(*n - 1) as f32]),
    };
    let n = seeds.len();
    let mut obs = vec![0.0f32; n * obs_dim];
    for (i, env) in envs.iter_mut().enumerate() {
        env.reset(Some(seeds[i]), &mut obs[i * obs_dim..(i + 1) * obs_dim]);
    }
    let mut trajectories: Vec<Vec<Vec<f32>>> = (0..record_episodes.min(n))
        .map(|i| vec![obs[i * obs_dim..(i + 1) * obs_dim].to_vec()])
        .collect();
    let mut active: Vec<usize> = (0..n).collect();
    let mut returns = vec![0.0f64; n];
    let mut lengths = vec![0u32; n];
    let (mut successes, mut crashes, mut timeouts) = (0usize, 0usize, 0usize);
    let mut clean_successes = 0usize;
    let mut batch_obs = Vec::with_capacity(n * obs_dim);
    let mut actions = vec![0.0f32; n * act_dim];
    let mut next = vec![0.0f32; obs_dim];
    while !active.is_empty() {
        batch_obs.clear();
        for &i in &active {
            batch_obs.extend_from_slice(&obs[i * obs_dim..(i + 1) * obs_dim]);
        }
        let actions = &mut actions[..active.len() * act_dim];
        policy.act(&batch_obs, active.len(), actions);
        let mut still = Vec::with_capacity(active.len());
        for (row, &i) in active.iter().enumerate() {
            let action = &mut actions[row * act_dim..(row + 1) * act_dim];
            for (j, a) in action.iter_mut().enumerate() {
                *a = a.clamp(low[j], high[j]);
            }
            let step = envs[i].step(action, &mut next)?;
            returns[i] += step.reward;
            lengths[i] += 1;
            obs[i * obs_dim..(i + 1) * obs_dim].copy_from_slice(&next);
            if i < trajectories.len() {
                trajectories[i].push(next.clone());
            }
            if step.terminated || step.truncated {
                successes += step.info.success as usize;
                crashes += step.info.crashed as usize;
                // The deadline reached without an arrival or a crash, however the env flags it.
                timeouts +=
                    (step.info.time_limit && !step.info.success && !step.info.crashed) as usize;
                clean_successes += (step.info.success && !step.info.crashed) as usize;
            } else {
                still.push(i);
            }
        }
        active = still;
    }
    let mean = returns.iter().sum::<f64>() / n as f64;
    let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n as f64;
    let rate = |count: usize| count as f64 / n as f64;
    Ok(EvalStats {
        episodes: n,
        mean_return: mean,
        std_return: var.sqrt(),
        success_rate: rate(successes),
        crash_rate: rate(crashes),
        timeout_rate: rate(timeouts),
        success_without_crash_rate: rate(clean_successes),
        mean_return_se: mean_se(var.sqrt(), n),
        success_rate_se: proportion_se(rate(successes), n),
        crash_rate_se: proportion_se(rate(crashes), n),
        success_without_crash_rate_se: proportion_se(rate(clean_successes), n),
        mean_length: lengths.iter().map(|&l| l as f64).sum::<f64>() / n as f64,
        returns,
        trajectories,
    })
}

/// Standard error of a rate `p` measured on `n` independent episodes.
pub fn proportion_se(p: f64, n: usize) -> f64 {
    if n == 0 {
        return f64::NAN;
    }
    (p * (1.0 - p) / n as f64).sqrt()
}

/// Standard error of a mean of `n` samples with (population) standard deviation `std`; the
/// n − 1 correction is applied so one noisy episode set is not made to look tighter than it is.
pub fn mean_se(std: f64, n: usize) -> f64 {
    if n < 2 {
        return f64::NAN;
    }
    std * (n as f64 / (n as f64 - 1.0)).sqrt() / (n as f64).sqrt()
}

/// How two measured means compare: their difference, its standard error (independent sets) and
/// whether it lies beyond two standard errors.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Comparison {
    pub difference: f64,
    pub difference_se: f64,
    pub beyond_2se: bool,
}

pub fn compare(a: f64, a_se: f64, b: f64, b_se: f64) -> Comparison {
    let difference = a - b;
    let difference_se = a_se.hypot(b_se);
    Comparison {
        difference,
        difference_se,
        beyond_2se: difference.abs() > 2.0 * difference_se,
    }
}

/// Seeds of an evaluation set, disjoint from every other use's by construction
/// ([`SeedUse`]: training, periodic evaluation, final evaluation, experiment tests, rollouts).
pub fn eval_seeds(run_seed: u64, use_: SeedUse, episodes: usize) -> Vec<u64> {
    (0..episodes as u64)
        .map(|k| episode_seed(run_seed, use_, k))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standard_errors_by_hand() {
        // p = 0.5 on 100 episodes: √(0.25 / 100) = 0.05
        assert!((proportion_se(0.5, 100) - 0.05).abs() < 1e-15);
        assert_eq!(proportion_se(1.0, 100), 0.0);
        // returns 1, 3: population σ 1, sample σ √2, se √2/√2 = 1
        assert!((mean_se(1.0, 2) - 1.0).abs() < 1e-15);
        assert!(mean_se(1.0, 1).is_nan());
    }

    #[test]
    fn comparison_beyond_two_standard_errors() {
        let c = compare(0.80, 0.03, 0.46, 0.035);
        assert!((c.difference - 0.34).abs() < 1e-12);
        assert!((c.difference_se - 0.03f64.hypot(0.035)).abs() < 1e-15);
        assert!(c.beyond_2se);
        assert!(!compare(0.50, 0.035, 0.46, 0.035).beyond_2se);
    }

    #[test]
    fn time_outs_are_counted_alike_whether_the_env_truncates_or_terminates_them() {
        // Always SLOWER on the tutorial preset: the ego stops short of the junction, so the
        // episodes it is not hit in wait out the deadline.
        let seeds = eval_seeds(1, SeedUse::ExperimentTest, 40);
        let stats_with = |terminal: bool| {
            let mut params = toml::Table::new();
            params.insert("preset".into(), "tutorial".into());
            params.insert("time_limit_terminal".into(), terminal.into());
            let make = move || shmrl_envs::make("intersection", &params);
            evaluate(&make, &mut crate::ConstantPolicy(vec![0.0]), &seeds, 0).unwrap()
        };
        let (truncating, terminating) = (stats_with(false), stats_with(true));
        assert!(truncating.timeout_rate > 0.1, "{}", truncating.timeout_rate);
        assert_eq!(truncating.timeout_rate, terminating.timeout_rate);
        assert_eq!(truncating.crash_rate, terminating.crash_rate);
        // every episode ends in exactly one of: a crash, a clean arrival, the deadline
        let ended = terminating.timeout_rate
            + terminating.crash_rate
            + terminating.success_without_crash_rate;
        assert!((ended - 1.0).abs() < 1e-12, "{ended}");
    }

    #[test]
    fn evaluation_seeds_never_meet_training_seeds() {
        let eval = eval_seeds(1, SeedUse::PeriodicEval, 100);
        let fin = eval_seeds(1, SeedUse::FinalEval, 100);
        let train: Vec<u64> = (0..8)
            .map(|k| episode_seed(1, SeedUse::Training, k))
            .collect();
        for s in &eval {
            assert!(!fin.contains(s) && !train.contains(s));
        }
        assert!(fin
            .iter()
            .all(|s| SeedUse::of(*s) == Some(SeedUse::FinalEval)));
    }
}
