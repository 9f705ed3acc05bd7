//! `shmrl env trace`, `shmrl env rollout`, `shmrl env render` and `shmrl eval`: check an env
//! against a reference, measure baselines or trained policies (JSON), draw an episode.

use anyhow::{anyhow, bail, Context, Result};
use rand::SeedableRng;
use serde_json::{json, Value};
use shmrl_envs::{Env, Space};
use shmrl_policy::eval::{eval_seeds, evaluate};
use shmrl_policy::{
    checkpoint_layout, load_checkpoint, ConstantPolicy, DiscreteRandomPolicy, Policy, RandomPolicy,
};
use shmrl_policy::{MlpPolicy, QEnsemble, QPolicy};
use shmrl_proto::layout::PolicyLayout;
use shmrl_proto::spec::SeedUse;
use shmrl_proto::Topology;
use std::path::{Path, PathBuf};

/// `key=value` assignments into an env parameter table.
pub fn env_params(assignments: &[String]) -> Result<toml::Table> {
    with_assignments(toml::Table::new(), assignments)
}

/// `table` with each `--set` assignment applied over it, in order.
fn with_assignments(mut table: toml::Table, assignments: &[String]) -> Result<toml::Table> {
    for a in assignments {
        shmrl_proto::config::apply_override(&mut table, a)?;
    }
    Ok(table)
}

/// An `[env]` section with its `id`: the one of the topology or experiment file `from` (when
/// given, else intersection's defaults), with `assignments` over it.
pub fn env_section(from: Option<&Path>, assignments: &[String]) -> Result<toml::Table> {
    let table = match from {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            let file: toml::Table = toml::from_str(&text)
                .with_context(|| format!("{}: not valid TOML", path.display()))?;
            match file.get("env") {
                Some(toml::Value::Table(env)) => env.clone(),
                _ => bail!("{}: expected an [env] section", path.display()),
            }
        }
        None => toml::Table::from_iter([(
            "id".to_string(),
            toml::Value::String(shmrl_envs::intersection::INTERSECTION_ID.into()),
        )]),
    };
    with_assignments(table, assignments)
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

/// How `env trace` reads the numbers of `--actions`: float64 as written, or rounded to float32
/// (to nearest, ties to even, as NumPy's `astype(np.float32)`) and stepped with the env's f32
/// arithmetic, which is what Gymnasium does with a float32 action array.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ActionDtype {
    #[default]
    F64,
    F32,
}

impl std::str::FromStr for ActionDtype {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "f64" => Ok(ActionDtype::F64),
            "f32" => Ok(ActionDtype::F32),
            // clap puts the flag and the value in front of this
            _ => Err("expected f64 (float64 actions, the default) or f32 (float32 actions)".into()),
        }
    }
}

/// Replays `actions` from the state in `init` and returns one record per step.
///
/// `init` is the env's own state vector, as `{"state": [...]}` or a bare list (quadrotor:
/// `[y, z, φ, ẏ, ż, φ̇, y_t, z_t, φ_t]`); MuJoCo envs take `{"qpos": [...], "qvel": [...]}`.
pub fn trace(
    env_id: &str,
    params: &toml::Table,
    init: &Path,
    actions: &Path,
    dtype: ActionDtype,
) -> Result<Value> {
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
    // Gymnasium returns float64 observations whatever the action's dtype
    let mut obs_f64 = vec![0.0f64; obs.len()];
    let actions = read_json_file(actions, "--actions")?;
    let list = actions
        .as_array()
        .ok_or_else(|| anyhow!("--actions: expected a list of action lists"))?;
    let mut out = Vec::with_capacity(list.len());
    for (t, a) in list.iter().enumerate() {
        let action = numbers(a, &format!("--actions[{t}]"))?;
        let step = match dtype {
            ActionDtype::F64 => env.step_f64(&action, &mut obs_f64),
            ActionDtype::F32 => {
                let action: Vec<f32> = action.iter().map(|&x| x as f32).collect();
                env.step_f32_action(&action, &mut obs_f64)
            }
        }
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

/// A baseline or trained policy for an env: `random`, `zero`, `constant:a,b,…`, the name of a
/// discrete action (`idle`, `slower`, `faster`, `lane_left`, … as the env names them: always that
/// action), a checkpoint, or `ensemble:A,B,…` (Q-network checkpoints whose mean Q-values the
/// greedy action maximises).
pub fn make_policy(spec: &str, env: &dyn Env, seed: u64) -> Result<Box<dyn Policy>> {
    let space = env.action_space();
    let (low, high) = match &space {
        Space::Box { low, high } => (low.clone(), high.clone()),
        Space::Discrete(n) => (vec![0.0], vec![(*n - 1) as f32]),
    };
    if let Space::Discrete(n) = space {
        if spec == "random" {
            return Ok(Box::new(DiscreteRandomPolicy {
                n,
                rng: rand_chacha::ChaCha8Rng::seed_from_u64(seed),
            }));
        }
        if let Some(index) = env
            .action_names()
            .iter()
            .position(|name| name.eq_ignore_ascii_case(spec))
        {
            return Ok(Box::new(ConstantPolicy(vec![index as f32])));
        }
    }
    match spec {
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
        s if s.starts_with(ENSEMBLE_PREFIX) => {
            let mut members = Vec::new();
            let mut first_member: Option<(String, Value)> = None;
            for path in s[ENSEMBLE_PREFIX.len()..].split(',') {
                let not_q = || {
                    anyhow!(
                        "--policy {s:?}: member {path:?} is not a Q-network checkpoint or run folder; an ensemble averages Q-values"
                    )
                };
                let stem = checkpoint_stem(Path::new(path)).map_err(|_| not_q())?;
                if !matches!(checkpoint_layout(&stem)?, Some(PolicyLayout::QNetwork(_))) {
                    return Err(not_q());
                }
                let trained_on = trained_env(&stem)?;
                if let Some((first, first_env)) = &first_member {
                    if !same_settings(&trained_on, first_env) {
                        bail!(
                            "--policy {s:?}: member {path:?} was trained on env {}, member {first:?} on {}; an ensemble's members must read the same observation",
                            trained_on,
                            first_env
                        );
                    }
                } else {
                    first_member = Some((path.to_string(), trained_on));
                }
                members.push(q_checkpoint_for(&stem, env)?);
            }
            let ensemble = QEnsemble::new(members).map_err(|e| anyhow!("--policy {s:?}: {e}"))?;
            Ok(Box::new(ensemble))
        }
        path => {
            let stem = checkpoint_stem_for(Path::new(path), env.action_names())?;
            let obs_dim = env.observation_space().dim();
            if let Some(PolicyLayout::QNetwork(_)) = checkpoint_layout(&stem)? {
                return Ok(Box::new(q_checkpoint_for(&stem, env)?));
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

/// `--policy ensemble:A,B,…`: the greedy policy of the members' mean Q-values.
pub const ENSEMBLE_PREFIX: &str = "ensemble:";

/// The env parameters of `shmrl env rollout`, `render` and `oracle`: for a checkpoint policy (an ensemble's first
/// member), the `[env]` it was trained with, which its JSON records, with `assignments` over
/// it, so the policy reads the observation it learned on; otherwise the assignments alone.
/// Returns the checkpoint whose settings were used, if one was.
pub fn policy_env_params(
    env_id: &str,
    policy_spec: &str,
    assignments: &[String],
) -> Result<(toml::Table, Option<PathBuf>)> {
    let first = policy_spec
        .strip_prefix(ENSEMBLE_PREFIX)
        .map_or(policy_spec, |members| {
            members.split(',').next().unwrap_or("")
        });
    let recorded = match checkpoint_stem(Path::new(first)) {
        Ok(stem) => match trained_env(&stem)? {
            Value::Null => None,
            env => Some((stem, env)),
        },
        // A named policy (random, idle, …): no settings to start from.
        Err(_) => None,
    };
    let Some((stem, env)) = recorded else {
        return Ok((env_params(assignments)?, None));
    };
    let mut table: toml::Table = toml::Table::try_from(&env).with_context(|| {
        format!(
            "{}: the recorded topology.env is not a table",
            stem.display()
        )
    })?;
    match table.remove("id") {
        Some(toml::Value::String(id)) if id == env_id => {}
        Some(other) => bail!(
            "--env {env_id:?}: checkpoint {} was trained on env {other}",
            stem.display()
        ),
        None => {}
    }
    for a in assignments {
        shmrl_proto::config::apply_override(&mut table, a)?;
    }
    Ok((table, Some(stem)))
}

/// The `[env]` section of the topology checkpoint `stem` was trained with (`null` when its JSON
/// does not record one).
fn trained_env(stem: &Path) -> Result<Value> {
    let meta = read_json_file(&stem.with_extension("json"), "checkpoint")?;
    Ok(meta["topology"]["env"].clone())
}

/// Whether two recorded settings are the same values: a number is compared by its value, as
/// a run given `arrived_reward = 1` by `--set` records `1` where a file's `1.0` records `1.0`.
fn same_settings(a: &Value, b: &Value) -> bool {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => x.as_f64() == y.as_f64(),
        (Value::Array(x), Value::Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(x, y)| same_settings(x, y))
        }
        (Value::Object(x), Value::Object(y)) => {
            x.len() == y.len()
                && x.iter()
                    .all(|(key, x)| y.get(key).is_some_and(|y| same_settings(x, y)))
        }
        _ => a == b,
    }
}

/// The Q-network of checkpoint `stem`, refused when its observation or action count is not
/// `env`'s.
fn q_checkpoint_for(stem: &Path, env: &dyn Env) -> Result<QPolicy> {
    let policy = QPolicy::from_checkpoint(stem)?;
    let q = policy.layout();
    let obs_dim = env.observation_space().dim();
    let space = env.action_space();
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
    Ok(policy)
}

/// A run folder (its best checkpoint), a checkpoint stem, or a `.safetensors`/`.json` file.
pub fn checkpoint_stem(path: &Path) -> Result<PathBuf> {
    checkpoint_stem_for(path, &[])
}

/// As [`checkpoint_stem`]; `action_names` lists the env's named actions for the error message.
fn checkpoint_stem_for(path: &Path, action_names: &[&str]) -> Result<PathBuf> {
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
        let names: Vec<String> = action_names.iter().map(|n| n.to_lowercase()).collect();
        let named = if names.is_empty() {
            String::new()
        } else {
            format!(", an action name ({})", names.join(", "))
        };
        bail!(
            "--policy {}: not random, zero, constant:…{named}, a run folder or a checkpoint",
            path.display()
        );
    }
    Ok(stem)
}

pub fn rollout(
    env_id: &str,
    params: &toml::Table,
    policy_spec: &str,
    episodes: usize,
    seed: u64,
) -> Result<Value> {
    let make_env = || shmrl_envs::make(env_id, params);
    let probe = make_env()?;
    let mut policy = make_policy(policy_spec, probe.as_ref(), seed)?;
    let seeds = eval_seeds(seed, SeedUse::Rollout, episodes);
    let stats = evaluate(&make_env, policy.as_mut(), &seeds, 0)?;
    let mut out = stats.to_json();
    if env_id == shmrl_envs::intersection::INTERSECTION_ID {
        out["arrived_rate"] = json!(stats.success_rate);
        out["arrived_without_crash_rate"] = json!(stats.success_without_crash_rate);
        // what the resets drew, averaged: the same seeds give the same starts as above
        let mut env = make_env()?;
        let mut obs = vec![0.0f32; env.observation_space().dim()];
        let mut sums = [0.0; shmrl_envs::intersection::RESET_VALUES.len()];
        for &s in &seeds {
            let info = env.reset(Some(s), &mut obs);
            for (sum, name) in sums.iter_mut().zip(shmrl_envs::intersection::RESET_VALUES) {
                *sum += info
                    .values
                    .iter()
                    .find(|(n, _)| *n == name)
                    .map_or(0.0, |v| v.1);
            }
        }
        for (sum, name) in sums.iter().zip(shmrl_envs::intersection::RESET_VALUES) {
            out[format!("{name}_mean")] = json!(sum / seeds.len().max(1) as f64);
        }
    }
    out["env"] = json!(env_id);
    out["policy"] = json!(policy_spec);
    out["seed"] = json!(seed);
    Ok(out)
}

/// `shmrl env render`: one episode of the intersection from `seed` under `policy`, one image per
/// simulation frame (the reset's first, then `simulation_frequency / policy_frequency` per step)
/// as `DIR/frame_NNNN.png`, and all of them as `DIR/episode.gif` at the simulation's rate.
/// Returns a JSON summary (frames, steps, return, outcome, files).
pub fn render(
    env_id: &str,
    params: &toml::Table,
    policy_spec: &str,
    seed: u64,
    out_dir: &Path,
) -> Result<Value> {
    use shmrl_envs::intersection::{render as raster, Intersection, INTERSECTION_ID};
    if env_id != INTERSECTION_ID {
        bail!("--env {env_id:?}: render draws {INTERSECTION_ID:?} only");
    }
    let mut env = Intersection::from_table(params)?;
    let mut policy = make_policy(policy_spec, &env, seed)?;
    std::fs::create_dir_all(out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let mut obs = vec![0.0f32; env.observation_space().dim()];
    env.reset(Some(seed), &mut obs);
    let renderer = raster::Renderer::new(&env);
    let (width, height) = (renderer.width(), renderer.height());
    let palette: Vec<u8> = raster::PALETTE.iter().flatten().copied().collect();
    let gif_path = out_dir.join("episode.gif");
    let gif_file = std::fs::File::create(&gif_path)
        .with_context(|| format!("creating {}", gif_path.display()))?;
    let mut gif = gif::Encoder::new(
        std::io::BufWriter::new(gif_file),
        width as u16,
        height as u16,
        &palette,
    )?;
    gif.set_repeat(gif::Repeat::Infinite)?;
    // GIF delays are in 1/100 s
    let delay = (100.0 / env.config().simulation_frequency as f64).round() as u16;
    let mut pixels = Vec::new();
    let mut frames = 0usize;
    let mut write_frame = |env: &Intersection, frames: &mut usize| -> Result<()> {
        renderer.render(env, &mut pixels);
        let path = out_dir.join(format!("frame_{:04}.png", *frames));
        let file =
            std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        let mut png = png::Encoder::new(std::io::BufWriter::new(file), width as u32, height as u32);
        png.set_color(png::ColorType::Rgb);
        png.set_depth(png::BitDepth::Eight);
        png.write_header()?
            .write_image_data(&raster::to_rgb(&pixels))?;
        let mut frame =
            gif::Frame::from_indexed_pixels(width as u16, height as u16, pixels.clone(), None);
        frame.delay = delay;
        gif.write_frame(&frame)?;
        *frames += 1;
        Ok(())
    };
    write_frame(&env, &mut frames)?;
    let act_dim = env.action_space().dim();
    let mut action = vec![0.0f32; act_dim];
    let (mut steps, mut ret) = (0usize, 0.0);
    let mut failure = None;
    let outcome = loop {
        policy.act(&obs, 1, &mut action);
        let step = env.step_with_frames(&action, &mut obs, |e| {
            if failure.is_none() {
                if let Err(e) = write_frame(e, &mut frames) {
                    failure = Some(e);
                }
            }
        })?;
        if let Some(e) = failure.take() {
            return Err(e);
        }
        steps += 1;
        ret += step.reward;
        if step.terminated || step.truncated {
            break if step.info.crashed {
                "crashed"
            } else if step.info.success {
                "arrived"
            } else {
                "timeout"
            };
        }
    };
    drop(gif);
    Ok(json!({
        "env": env_id,
        "policy": policy_spec,
        "seed": seed,
        "steps": steps,
        "frames": frames,
        "frame_size": [width, height],
        "return": ret,
        "outcome": outcome,
        "gif": gif_path.display().to_string(),
        "pngs": out_dir.join("frame_NNNN.png").display().to_string(),
    }))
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
    let seeds = eval_seeds(seed, SeedUse::FinalEval, episodes);
    let stats = evaluate(&make_env, policy.as_mut(), &seeds, 0)?;
    let mut out = stats.to_json();
    out["checkpoint"] = json!(stem.display().to_string());
    out["env"] = json!(topology.env.id);
    out["updates"] = meta["updates"].clone();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(assignments: &[&str]) -> toml::Table {
        env_params(
            &assignments
                .iter()
                .map(|s| s.to_string())
                .collect::<Vec<_>>(),
        )
        .unwrap()
    }

    /// serde_json's default parser reads both one ULP off (0x3feed68280000001, 0xbff7bf4cc8b431af;
    /// so it does about one number in nine of the HalfCheetah traces, which hold them); with
    /// `float_roundtrip` (workspace Cargo.toml) a file reads to the nearest doubles, as Python's
    /// json does, and prints back in the shortest form that reads back to the same bits.
    #[test]
    fn json_files_parse_to_the_nearest_double_and_print_back_the_same_bits() {
        let path = std::env::temp_dir().join(format!("shmrl-exact-{}.json", std::process::id()));
        let text = "[0.9636852741241455, -1.4842040863032757]";
        std::fs::write(&path, text).unwrap();
        let v = read_json_file(&path, "--actions").unwrap();
        std::fs::remove_file(&path).unwrap();
        let x = numbers(&v, "--actions").unwrap();
        assert_eq!(x[0].to_bits(), 0x3feed68280000000);
        assert_eq!(x[1].to_bits(), 0xbff7bf4cc8b431b0);
        // the first is a float32 value, as `--action-dtype f32` expects; the misread one is not
        assert_eq!(f64::from(x[0] as f32), x[0]);
        assert_eq!(serde_json::to_string(&v).unwrap(), text.replace(' ', ""));

        use rand::Rng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for i in 0..200_000 {
            let x = if i % 2 == 0 {
                f64::from_bits(rng.gen::<u64>())
            } else {
                rng.gen_range(-2.0..2.0)
            };
            if !x.is_finite() {
                continue;
            }
            let printed = serde_json::to_string(&x).unwrap();
            let back: f64 = serde_json::from_str(&printed).unwrap();
            assert_eq!(back.to_bits(), x.to_bits(), "{x:e} printed as {printed}");
            assert_eq!(printed.parse::<f64>().unwrap().to_bits(), x.to_bits());
        }
    }

    #[test]
    fn action_dtypes_are_f32_and_f64() {
        assert_eq!("f64".parse::<ActionDtype>(), Ok(ActionDtype::F64));
        assert_eq!("f32".parse::<ActionDtype>(), Ok(ActionDtype::F32));
        assert_eq!(ActionDtype::default(), ActionDtype::F64);
        let e = "float32".parse::<ActionDtype>().unwrap_err();
        assert!(e.contains("expected f64") && e.contains("or f32"), "{e}");
    }

    #[test]
    fn render_writes_decodable_pngs_and_a_gif_with_one_frame_per_simulation_frame() {
        let dir = std::env::temp_dir().join(format!("shmrl-render-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let p = params(&[
            "duration=2",
            "screen_width=160",
            "screen_height=120",
            "scaling=3",
        ]);
        let summary = render("intersection", &p, "idle", 5, &dir).unwrap();
        let steps = summary["steps"].as_u64().unwrap() as usize;
        let frames = summary["frames"].as_u64().unwrap() as usize;
        assert!((1..=2).contains(&steps), "{summary}");
        // the reset's frame, then 15 per step
        assert_eq!(frames, 1 + 15 * steps);
        let pngs: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().ends_with(".png"))
            .collect();
        assert_eq!(pngs.len(), frames);
        for k in [0, frames - 1] {
            let file = std::fs::File::open(dir.join(format!("frame_{k:04}.png"))).unwrap();
            let mut reader = png::Decoder::new(std::io::BufReader::new(file))
                .read_info()
                .unwrap();
            let mut buf = vec![0; reader.output_buffer_size()];
            let info = reader.next_frame(&mut buf).unwrap();
            assert_eq!((info.width, info.height), (160, 120));
            assert_eq!(info.color_type, png::ColorType::Rgb);
            // the ego's green (palette entry 3) is in the picture
            let rgb = &buf[..info.buffer_size()];
            assert!(
                rgb.chunks(3).any(|p| p == [50, 200, 0]),
                "frame {k}: no ego pixel"
            );
        }
        let mut options = gif::DecodeOptions::new();
        options.set_color_output(gif::ColorOutput::Indexed);
        let mut decoder = options
            .read_info(std::fs::File::open(dir.join("episode.gif")).unwrap())
            .unwrap();
        assert_eq!((decoder.width(), decoder.height()), (160, 120));
        let mut gif_frames = 0;
        while let Some(frame) = decoder.read_next_frame().unwrap() {
            assert_eq!(frame.delay, 7);
            gif_frames += 1;
        }
        assert_eq!(gif_frames, frames);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn rollout_reports_the_intersection_rates() {
        let out = rollout("intersection", &toml::Table::new(), "idle", 40, 0).unwrap();
        for key in [
            "episodes",
            "mean_return",
            "std_return",
            "mean_length",
            "success_rate",
            "crash_rate",
            "arrived_rate",
            "timeout_rate",
            "others_after_reset_mean",
            "ego_start_s_mean",
        ] {
            assert!(out[key].is_number(), "{key} missing in {out}");
        }
        let rate = |k: &str| out[k].as_f64().unwrap();
        assert_eq!(rate("arrived_rate"), rate("success_rate"));
        // IDLE never times out: the ego arrives or crashes within 13 s
        assert_eq!(rate("timeout_rate"), 0.0);
        assert!(rate("crash_rate") + rate("arrived_rate") >= 1.0);
        assert!((rate("ego_start_s_mean") - 65.0).abs() < 3.0);
    }

    #[test]
    fn a_checkpoints_rollout_starts_from_the_env_it_was_trained_with() {
        let stem = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../docs/results/intersection/policy/intersection-best-tf-avg-seed1-last"
        );
        // Nothing set: the recorded tutorial preset, terminal time-out and nine features.
        let (table, from) = policy_env_params("intersection", stem, &[]).unwrap();
        assert_eq!(from.unwrap(), Path::new(stem));
        assert_eq!(table["preset"].as_str(), Some("tutorial"));
        assert_eq!(table["time_limit_terminal"].as_bool(), Some(true));
        assert_eq!(
            table["observation"]["features"].as_array().unwrap().len(),
            9
        );
        assert!(table.get("id").is_none());
        // What is set goes over it, and the rollout equals one with every setting spelt out.
        let set = ["preset=\"default\"".to_string()];
        let (over, _) = policy_env_params("intersection", stem, &set).unwrap();
        assert_eq!(over["preset"].as_str(), Some("default"));
        assert_eq!(over["observation"], table["observation"]);
        let spelt_out = params(&[
            "preset=tutorial",
            "time_limit_terminal=true",
            "observation.observe_intentions=true",
            "observation.time_feature=true",
            "observation.features=[\"presence\", \"x\", \"y\", \"vx\", \"vy\", \"cos_h\", \"sin_h\", \"cos_d\", \"sin_d\"]",
        ]);
        let a = rollout("intersection", &table, stem, 20, 3).unwrap();
        let b = rollout("intersection", &spelt_out, stem, 20, 3).unwrap();
        assert_eq!(a["mean_return"], b["mean_return"]);
        // Another env's id, and named policies (no checkpoint: the assignments alone).
        let err = policy_env_params("quadrotor", stem, &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("was trained on env \"intersection\""), "{err}");
        let (idle, from) = policy_env_params("intersection", "idle", &set).unwrap();
        assert!(from.is_none());
        assert_eq!(idle, params(&["preset=\"default\""]));
    }

    #[test]
    fn settings_that_differ_only_in_how_a_number_is_written_are_the_same() {
        let file: Value = serde_json::from_str(
            r#"{"arrived_reward": 1.0, "collision_reward": -1.0, "observation": {"features": ["x"], "time_feature": true}}"#,
        )
        .unwrap();
        let set: Value = serde_json::from_str(
            r#"{"collision_reward": -1, "arrived_reward": 1, "observation": {"time_feature": true, "features": ["x"]}}"#,
        )
        .unwrap();
        assert!(same_settings(&file, &set));
        for other in [
            r#"{"arrived_reward": 1.5, "collision_reward": -1, "observation": {"features": ["x"], "time_feature": true}}"#,
            r#"{"arrived_reward": 1, "collision_reward": -1, "observation": {"features": ["x", "y"], "time_feature": true}}"#,
            r#"{"arrived_reward": 1, "collision_reward": -1, "observation": {"features": ["x"], "time_feature": false}}"#,
            r#"{"arrived_reward": 1, "observation": {"features": ["x"], "time_feature": true}}"#,
            r#"{"arrived_reward": "1", "collision_reward": -1, "observation": {"features": ["x"], "time_feature": true}}"#,
        ] {
            let other: Value = serde_json::from_str(other).unwrap();
            assert!(!same_settings(&file, &other), "{other}");
            assert!(!same_settings(&other, &file), "{other}");
        }
    }

    #[test]
    fn an_ensemble_of_one_checkpoint_twice_plays_as_the_checkpoint() {
        let stem = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../docs/results/intersection/policy/intersection-best-tf-avg-seed1-last"
        );
        let env = params(&[
            "preset=tutorial",
            "time_limit_terminal=true",
            "observation.observe_intentions=true",
            "observation.time_feature=true",
            "observation.features=[\"presence\", \"x\", \"y\", \"vx\", \"vy\", \"cos_h\", \"sin_h\", \"cos_d\", \"sin_d\"]",
        ]);
        let single = rollout("intersection", &env, stem, 30, 5).unwrap();
        let twice = format!("{ENSEMBLE_PREFIX}{stem},{stem}");
        let doubled = rollout("intersection", &env, &twice, 30, 5).unwrap();
        for key in ["mean_return", "arrived_rate", "crash_rate", "timeout_rate"] {
            assert_eq!(single[key], doubled[key], "{key}");
        }
        // A member trained on other observation settings (here with the accelerations) is refused.
        let accel = stem.replace("tf-avg", "accel");
        let mixed = format!("{ENSEMBLE_PREFIX}{stem},{accel}");
        let err = rollout("intersection", &env, &mixed, 30, 5)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("was trained on env")
                && err.contains("\"acceleration\"")
                && err.ends_with("an ensemble's members must read the same observation"),
            "{err}"
        );
        // IDLE is not a Q-network checkpoint, so it cannot be averaged.
        let with_idle = format!("{ENSEMBLE_PREFIX}{stem},idle");
        let err = rollout("intersection", &env, &with_idle, 30, 5).unwrap_err();
        assert!(
            err.to_string()
                .ends_with("member \"idle\" is not a Q-network checkpoint or run folder; an ensemble averages Q-values"),
            "{err}"
        );
    }

    #[test]
    fn named_actions_follow_the_action_map() {
        let three = shmrl_envs::make("intersection", &toml::Table::new()).unwrap();
        let five = shmrl_envs::make("intersection", &params(&["preset=five-action"])).unwrap();
        let act = |spec: &str, env: &dyn Env| {
            let mut policy = make_policy(spec, env, 0).unwrap();
            let mut a = [0.0f32];
            policy.act(&[0.0; 105], 1, &mut a);
            a[0]
        };
        assert_eq!(
            [
                act("slower", three.as_ref()),
                act("idle", three.as_ref()),
                act("faster", three.as_ref())
            ],
            [0.0, 1.0, 2.0]
        );
        assert_eq!(
            [
                act("slower", five.as_ref()),
                act("idle", five.as_ref()),
                act("faster", five.as_ref())
            ],
            [4.0, 1.0, 3.0]
        );
        // random discrete actions are integers in range, all of them drawn
        let mut policy = make_policy("random", five.as_ref(), 1).unwrap();
        let mut actions = [0.0f32; 200];
        policy.act(&[0.0; 200 * 105], 200, &mut actions);
        assert!(actions
            .iter()
            .all(|a| a.fract() == 0.0 && (0.0..5.0).contains(a)));
        for k in 0..5 {
            assert!(actions.contains(&(k as f32)));
        }
        let e = make_policy("idel", three.as_ref(), 0)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("slower, idle, faster"), "{e}");
        // continuous envs have no named actions
        let quad = shmrl_envs::make("quadrotor", &toml::Table::new()).unwrap();
        assert!(make_policy("idle", quad.as_ref(), 0).is_err());
    }
}
