//! `shmrl env trace`, `shmrl env rollout` and `shmrl eval`: check an env against a reference
//! and measure baselines or trained policies, all printing JSON.

use anyhow::{anyhow, bail, Context, Result};
use rand::SeedableRng;
use serde_json::{json, Value};
use shmrl_actor::eval::{eval_seeds, evaluate, EvalStats};
use shmrl_actor::policy::{
    checkpoint_layout, load_checkpoint, ConstantPolicy, DiscreteRandomPolicy, Policy, RandomPolicy,
};
use shmrl_actor::{MlpPolicy, QPolicy};
use shmrl_envs::{Env, Space};
use shmrl_proto::layout::PolicyLayout;
use shmrl_proto::Topology;
use std::path::{Path, PathBuf};

/// `key=value` assignments into an env parameter table.
pub fn env_params(assignments: &[String]) -> Result<toml::Table> {
    let mut table = toml::Table::new();
    for a in assignments {
        shmrl_proto::config::apply_override(&mut table, a)?;
    }
    Ok(table)
}

fn read_json_file(path: &Path, what: &str) -> Result<Value> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading {what} {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{what} {}: not valid JSON", path.display()))
}

fn numbers(v: &Value, what: &str) -> Result<Vec<f64>> {
    v.as_array()
        .ok_or_else(|| anyhow!("{what}: expected a list of numbers, got {v}"))?
        .iter()
        .enumerate()
        .map(|(i, x)| {
            x.as_f64()
                .ok_or_else(|| anyhow!("{what}[{i}]: {x} is not a number"))
        })
        .collect()
}

fn info_json(info: &shmrl_envs::Info) -> Value {
    let mut m = serde_json::Map::new();
    m.insert("success".into(), json!(info.success));
    m.insert("crashed".into(), json!(info.crashed));
    for (k, v) in &info.values {
        m.insert((*k).into(), json!(v));
    }
    Value::Object(m)
}

/// Replays `actions` from the state in `init` and returns one record per step.
///
/// `init` is the env's own state vector, as `{"state": [...]}` or a bare list (quadrotor:
/// `[y, z, φ, ẏ, ż, φ̇, y_t, z_t, φ_t]`); MuJoCo envs take `{"qpos": [...], "qvel": [...]}`.
pub fn trace(env_id: &str, params: &toml::Table, init: &Path, actions: &Path) -> Result<Value> {
    let mut env = shmrl_envs::make(env_id, params)?;
    let init = read_json_file(init, "--init")?;
    let state = match &init {
        Value::Array(_) => numbers(&init, "--init")?,
        Value::Object(o) if o.contains_key("state") => numbers(&o["state"], "--init.state")?,
        Value::Object(o) if o.contains_key("qpos") => {
            let mut s = numbers(&o["qpos"], "--init.qpos")?;
            s.extend(numbers(o.get("qvel").unwrap_or(&json!([])), "--init.qvel")?);
            s
        }
        other => bail!(
            "--init: expected a list, {{\"state\": [...]}} or {{\"qpos\", \"qvel\"}}, got {other}"
        ),
    };
    let mut obs = vec![0.0f32; env.observation_space().dim()];
    env.set_state(&state, &mut obs)?;
    // the f64 path: Gymnasium takes float64 actions and returns float64 observations
    let mut obs_f64 = vec![0.0f64; obs.len()];
    let actions = read_json_file(actions, "--actions")?;
    let list = actions
        .as_array()
        .ok_or_else(|| anyhow!("--actions: expected a list of action lists"))?;
    let mut out = Vec::with_capacity(list.len());
    for (t, a) in list.iter().enumerate() {
        let action = numbers(a, &format!("--actions[{t}]"))?;
        let step = env
            .step_f64(&action, &mut obs_f64)
            .map_err(|e| anyhow!("--actions[{t}]: {e}"))?;
        out.push(json!({
            "obs": obs_f64,
            "reward": step.reward,
            "terminated": step.terminated,
            "truncated": step.truncated,
            "info": info_json(&step.info),
        }));
        if step.terminated || step.truncated {
            break;
        }
    }
    Ok(Value::Array(out))
}

pub fn stats_json(stats: &EvalStats) -> Value {
    json!({
        "episodes": stats.episodes,
        "mean_return": stats.mean_return,
        "std_return": stats.std_return,
        "mean_length": stats.mean_length,
        "success_rate": stats.success_rate,
        "crash_rate": stats.crash_rate,
        "timeout_rate": stats.timeout_rate,
    })
}

/// A baseline or trained policy for an env: `random`, `zero`, `constant:a,b,…` or a checkpoint.
pub fn make_policy(spec: &str, env: &dyn Env, seed: u64) -> Result<Box<dyn Policy>> {
    let space = env.action_space();
    let (low, high) = match &space {
        Space::Box { low, high } => (low.clone(), high.clone()),
        Space::Discrete(n) => (vec![0.0], vec![(*n - 1) as f32]),
    };
    match spec {
        "random" if matches!(space, Space::Discrete(_)) => Ok(Box::new(DiscreteRandomPolicy {
            n: high[0] as usize + 1,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(seed),
        })),
        "random" => Ok(Box::new(RandomPolicy {
            low,
            high,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(seed),
        })),
        "zero" => Ok(Box::new(ConstantPolicy(vec![0.0; space.dim()]))),
        s if s.starts_with("constant:") => {
            let values: Result<Vec<f32>, _> =
                s["constant:".len()..].split(',').map(str::parse).collect();
            let values =
                values.map_err(|e| anyhow!("--policy {s:?}: {e}; expected constant:a,b,…"))?;
            if values.len() != space.dim() {
                bail!(
                    "--policy {s:?}: {} values, expected {} (the action dimension)",
                    values.len(),
                    space.dim()
                );
            }
            Ok(Box::new(ConstantPolicy(values)))
        }
        path => {
            let stem = checkpoint_stem(Path::new(path))?;
            let obs_dim = env.observation_space().dim();
            if let Some(PolicyLayout::QNetwork(_)) = checkpoint_layout(&stem)? {
                let policy = QPolicy::from_checkpoint(&stem)?;
                let q = policy.layout();
                if q.obs_dim != obs_dim || space != Space::Discrete(q.actions) {
                    bail!(
                        "checkpoint {}: Q-network over {} observations and {} actions, env {} has {} observations and {space:?}",
                        stem.display(),
                        q.obs_dim,
                        q.actions,
                        env.id(),
                        obs_dim
                    );
                }
                return Ok(Box::new(policy));
            }
            let policy = MlpPolicy::from_checkpoint(&stem)?;
            if policy.input_dim() != obs_dim || policy.output_dim() != space.dim() {
                bail!(
                    "checkpoint {}: policy {:?}, expected input {obs_dim} and output {} for env {}",
                    stem.display(),
                    policy.layer_sizes(),
                    space.dim(),
                    env.id()
                );
            }
            Ok(Box::new(policy))
        }
    }
}

/// A run folder (its best checkpoint), a checkpoint stem, or a `.safetensors`/`.json` file.
pub fn checkpoint_stem(path: &Path) -> Result<PathBuf> {
    if path.is_dir() {
        let best = path.join("checkpoints").join("best");
        if best.with_extension("safetensors").exists() {
            return Ok(best);
        }
        bail!(
            "{}: a folder without checkpoints/best.safetensors",
            path.display()
        );
    }
    let stem = match path.extension().and_then(|e| e.to_str()) {
        Some("safetensors") | Some("json") => path.with_extension(""),
        _ => path.to_path_buf(),
    };
    if !stem.with_extension("safetensors").exists() {
        bail!(
            "--policy {}: not random, zero, constant:…, a run folder or a checkpoint",
            path.display()
        );
    }
    Ok(stem)
}

pub fn rollout(
    env_id: &str,
    params: &toml::Table,
    policy: &str,
    episodes: usize,
    seed: u64,
) -> Result<Value> {
    let make_env = || shmrl_envs::make(env_id, params);
    let probe = make_env()?;
    let mut policy = make_policy(policy, probe.as_ref(), seed)?;
    let seeds = eval_seeds(seed, "rollout", episodes);
    let stats = evaluate(&make_env, policy.as_mut(), &seeds, 0)?;
    let mut out = stats_json(&stats);
    out["env"] = json!(env_id);
    out["seed"] = json!(seed);
    Ok(out)
}

/// Greedy evaluation of a run's best checkpoint (or a given checkpoint) on its own env config.
pub fn eval(target: &Path, episodes: usize, seed: Option<u64>) -> Result<Value> {
    let stem = checkpoint_stem(target)?;
    let meta_path = stem.with_extension("json");
    let meta = read_json_file(&meta_path, "checkpoint metadata")?;
    let topology: Topology = serde_json::from_value(meta["topology"].clone())
        .with_context(|| format!("{}: field topology", meta_path.display()))?;
    let make_env = || shmrl_envs::make(&topology.env.id, &topology.env.params);
    let mut policy = load_checkpoint(&stem)?;
    let seed = seed.unwrap_or(topology.run.seed);
    let seeds = eval_seeds(seed, "final-eval", episodes);
    let stats = evaluate(&make_env, policy.as_mut(), &seeds, 0)?;
    let mut out = stats_json(&stats);
    out["checkpoint"] = json!(stem.display().to_string());
    out["env"] = json!(topology.env.id);
    out["updates"] = meta["updates"].clone();
    Ok(out)
}
