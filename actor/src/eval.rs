//! Deterministic evaluation: one env per seed, stepped together so the policy runs batched.
//! Used by the learner (periodic greedy evaluation), the launcher (final evaluation of the best
//! checkpoint) and `shmrl eval` / `shmrl env rollout`.

use crate::policy::Policy;
use serde::Serialize;
use shmrl_envs::{Env, EnvError, Space};

#[derive(Debug, Clone, Serialize, Default)]
pub struct EvalStats {
    pub episodes: usize,
    pub mean_return: f64,
    pub std_return: f64,
    pub success_rate: f64,
    pub crash_rate: f64,
    pub timeout_rate: f64,
    pub mean_length: f64,
    #[serde(skip)]
    pub returns: Vec<f64>,
    /// Observations per step of the first recorded episodes (the start observation included).
    #[serde(skip)]
    pub trajectories: Vec<Vec<Vec<f32>>>,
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
                timeouts += (step.truncated && !step.terminated) as usize;
            } else {
                still.push(i);
            }
        }
        active = still;
    }
    let mean = returns.iter().sum::<f64>() / n as f64;
    let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n as f64;
    Ok(EvalStats {
        episodes: n,
        mean_return: mean,
        std_return: var.sqrt(),
        success_rate: successes as f64 / n as f64,
        crash_rate: crashes as f64 / n as f64,
        timeout_rate: timeouts as f64 / n as f64,
        mean_length: lengths.iter().map(|&l| l as f64).sum::<f64>() / n as f64,
        returns,
        trajectories,
    })
}

/// Seeds of an evaluation set: disjoint per `role` ("eval" during training, "final-eval").
pub fn eval_seeds(run_seed: u64, role: &str, episodes: usize) -> Vec<u64> {
    (0..episodes as u64)
        .map(|k| shmrl_proto::spec::derive_seed(run_seed, role, k))
        .collect()
}
