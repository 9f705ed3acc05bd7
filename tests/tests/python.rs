//! The `shmrl` Python module (python/, built and installed into .venv by deploy/setup): the
//! Gymnasium envs pass Gymnasium's own checker, replay the Rust envs bit for bit, `make_vec`
//! steps like single envs, and a bad config key or value is a `ValueError` naming the field.

use serde_json::{json, Value};
use std::path::PathBuf;
use std::process::{Command, Output};

fn venv_python() -> PathBuf {
    shmrl_tests::venv_python(
        "shmrl, gymnasium",
        "builds the shmrl wheel from python/ and installs it into .venv",
    )
}

/// Runs `script` with `args` (from a folder outside the sources, so that `import shmrl` is the
/// installed wheel and not python/shmrl) and returns its output.
fn python(script: &str, args: &[&str]) -> Output {
    Command::new(venv_python())
        .arg("-c")
        .arg(script)
        .args(args)
        .current_dir(std::env::temp_dir())
        .output()
        .expect("start the venv's python")
}

/// Runs `script` and parses its stdout as JSON; panics with its stderr when it fails.
fn python_json(script: &str, args: &[&str]) -> Value {
    let out = python(script, args);
    assert!(
        out.status.success(),
        "python failed ({}):\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{e}: stdout:\n{}\nstderr:\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    })
}

/// (Gymnasium id, Rust id, config as TOML, step cap per episode).
const CASES: &[(&str, &str, &str, usize)] = &[
    ("shmrl/Quadrotor-v0", "quadrotor", "", 600),
    ("shmrl/QuadrotorLqr-v0", "quadrotor-lqr", "", 600),
    (
        "shmrl/Intersection-v0",
        "intersection",
        "preset = \"tutorial\"",
        600,
    ),
    // truncates itself at 150 steps (passed to Python as env_config, since gymnasium.make
    // keeps `max_episode_steps` for its own TimeLimit)
    (
        "shmrl/HalfCheetah-v5",
        "half-cheetah",
        "max_episode_steps = 150",
        200,
    ),
];

/// The seeds of the episodes replayed: seeded, then unseeded (the stream goes on), then seeded.
const SEEDS: [Option<u64>; 3] = [Some(11), None, Some(12)];

/// The action formula both sides use: a pseudo-random integer in [0, 2^32) from the episode,
/// the step and the action element (integer arithmetic, the same in Rust and Python).
fn action_word(episode: u64, step: u64, j: u64) -> u64 {
    episode
        .wrapping_mul(1_000_003)
        .wrapping_add(step.wrapping_mul(7919))
        .wrapping_add(j.wrapping_mul(104_729))
        .wrapping_add(17)
        .wrapping_mul(2_654_435_761)
        % (1 << 32)
}

/// Shared by the Python scripts: the same formula as [`action_word`], the actions it gives (a
/// Box element in [-1.2, 1.2] so that clipping is exercised; a Discrete index `word % n`), and
/// the record format of an obs, a reward and an info (as bits, compared exactly).
const PY_COMMON: &str = r#"
import json, struct, sys, warnings
import numpy as np
import gymnasium
import shmrl
from gymnasium import spaces

def action_word(episode, step, j):
    return ((episode * 1_000_003 + step * 7919 + j * 104_729 + 17) * 2_654_435_761) % (1 << 32)

def action(space, episode, step):
    if isinstance(space, spaces.Discrete):
        return action_word(episode, step, 0) % int(space.n)
    dim = space.shape[0]
    return np.array(
        [np.float32(action_word(episode, step, j) / 4294967296 * 2.4 - 1.2) for j in range(dim)],
        dtype=np.float32,
    )

def f64_bits(x):
    return struct.unpack("<Q", struct.pack("<d", float(x)))[0]

def obs_bits(obs):
    assert obs.dtype == np.float32, obs.dtype
    return np.ascontiguousarray(obs).view(np.uint32).tolist()

def info_record(info):
    assert type(info["success"]) is bool and type(info["crashed"]) is bool, info
    values = [[k, f64_bits(v)] for k, v in info.items() if k not in ("success", "crashed")]
    return {"success": info["success"], "crashed": info["crashed"], "values": values}

def make(gym_id, config):
    config = dict(config)
    limit = config.pop("max_episode_steps", None)
    if limit is not None:
        return gymnasium.make(gym_id, env_config={"max_episode_steps": limit}, **config)
    return gymnasium.make(gym_id, **config)
"#;

const PY_EPISODES: &str = r#"
spec = json.loads(sys.argv[1])
env = make(spec["gym_id"], spec["config"])
episodes = []
for e, seed in enumerate(spec["seeds"]):
    obs, info = env.reset(seed=seed)
    episode = {"reset": {"obs": obs_bits(obs), "info": info_record(info)}, "steps": []}
    for t in range(spec["cap"]):
        obs, reward, terminated, truncated, info = env.step(action(env.action_space, e, t))
        assert type(reward) is float and type(terminated) is bool and type(truncated) is bool
        episode["steps"].append({
            "obs": obs_bits(obs), "reward": f64_bits(reward),
            "terminated": terminated, "truncated": truncated, "info": info_record(info),
        })
        if terminated or truncated:
            break
    episodes.append(episode)
print(json.dumps(episodes))
"#;

fn info_record(info: &shmrl_envs::Info) -> Value {
    let values: Vec<Value> = info
        .values
        .iter()
        .map(|(k, v)| json!([k, v.to_bits()]))
        .collect();
    json!({"success": info.success, "crashed": info.crashed, "values": values})
}

fn obs_bits(obs: &[f32]) -> Value {
    obs.iter().map(|x| x.to_bits()).collect::<Vec<u32>>().into()
}

/// The Rust side: the same episodes through `shmrl_envs::make`.
fn rust_episodes(id: &str, config: &toml::Table, cap: usize) -> Value {
    let mut env = shmrl_envs::make(id, config).unwrap();
    let space = env.action_space();
    let mut obs = vec![0.0f32; env.observation_space().dim()];
    let mut episodes = Vec::new();
    for (e, seed) in SEEDS.iter().enumerate() {
        let info = env.reset(*seed, &mut obs);
        let reset = json!({"obs": obs_bits(&obs), "info": info_record(&info)});
        let mut steps = Vec::new();
        for t in 0..cap {
            let action: Vec<f32> = match &space {
                shmrl_envs::Space::Discrete(n) => {
                    vec![(action_word(e as u64, t as u64, 0) % *n as u64) as f32]
                }
                shmrl_envs::Space::Box { low, .. } => (0..low.len())
                    .map(|j| {
                        (action_word(e as u64, t as u64, j as u64) as f64 / 4294967296.0 * 2.4
                            - 1.2) as f32
                    })
                    .collect(),
            };
            let step = env.step(&action, &mut obs).unwrap();
            steps.push(json!({
                "obs": obs_bits(&obs), "reward": step.reward.to_bits(),
                "terminated": step.terminated, "truncated": step.truncated,
                "info": info_record(&step.info),
            }));
            if step.terminated || step.truncated {
                break;
            }
        }
        episodes.push(json!({"reset": reset, "steps": steps}));
    }
    Value::Array(episodes)
}

#[test]
fn gymnasium_check_env_passes_for_every_id() {
    let script = format!(
        "{PY_COMMON}{}",
        r#"
from gymnasium.utils.env_checker import check_env
assert sorted(shmrl.GYM_IDS) == sorted(gymnasium.registry.keys() & set(shmrl.GYM_IDS))
report = {}
for gym_id in shmrl.GYM_IDS:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gymnasium.make(gym_id)
        assert env.spec.max_episode_steps is None, env.spec  # no TimeLimit over the env's own
        check_env(env.unwrapped)
        env.close()
    report[gym_id] = [str(w.message) for w in caught]
print(json.dumps(report))
"#
    );
    let report = python_json(&script, &[]);
    for (gym_id, ..) in CASES {
        let warnings = report[gym_id]
            .as_array()
            .unwrap_or_else(|| panic!("{gym_id} not checked: {report}"));
        // The observation Boxes are unbounded, which the checker reports; nothing else may be.
        for w in warnings {
            let w = w.as_str().unwrap();
            assert!(
                w.contains("Box observation space minimum value is -infinity")
                    || w.contains("Box observation space maximum value is infinity"),
                "{gym_id}: check_env warned: {w}"
            );
        }
    }
}

#[test]
fn seeded_episodes_equal_the_rust_env_bit_for_bit() {
    let script = format!("{PY_COMMON}{PY_EPISODES}");
    for (gym_id, id, config, cap) in CASES {
        let table: toml::Table = config.parse().unwrap();
        let spec = json!({"gym_id": gym_id, "config": table, "seeds": SEEDS, "cap": cap});
        let py = python_json(&script, &[&spec.to_string()]);
        let rust = rust_episodes(id, &table, *cap);
        let (py, rust) = (py.as_array().unwrap(), rust.as_array().unwrap());
        assert_eq!(py.len(), rust.len(), "{gym_id}");
        let mut steps = 0;
        for (e, (p, r)) in py.iter().zip(rust).enumerate() {
            assert_eq!(p["reset"], r["reset"], "{gym_id}: episode {e}, reset");
            let (ps, rs) = (
                p["steps"].as_array().unwrap(),
                r["steps"].as_array().unwrap(),
            );
            for (t, (a, b)) in ps.iter().zip(rs).enumerate() {
                assert_eq!(a, b, "{gym_id}: episode {e}, step {t}");
            }
            assert_eq!(ps.len(), rs.len(), "{gym_id}: episode {e} length");
            steps += ps.len();
        }
        // the episodes really ran (and the two seeds differ)
        assert!(steps >= 3, "{gym_id}: {steps} steps");
        assert_ne!(py[0]["reset"], py[2]["reset"], "{gym_id}");
        if *id == "half-cheetah" {
            let last = &py[0]["steps"].as_array().unwrap()[149];
            assert_eq!(
                last["truncated"], true,
                "{gym_id}: the env's own limit of 150"
            );
        }
    }
}

#[test]
fn make_vec_steps_like_single_envs_with_next_step_autoreset() {
    let script = format!(
        "{PY_COMMON}{}",
        r#"
N = 4
cases = json.loads(sys.argv[1])
report = {}
for gym_id, config, steps in cases:
    rust_id = shmrl.rust_id_of(gym_id)
    for threads in (1, 3, 4):
        vec = shmrl.make_vec(gym_id, N, seed=5, num_threads=threads, **config)
        assert vec.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
        assert vec.num_threads == threads, vec.num_threads
        cls = {c.rust_id: c for c in shmrl.envs.ShmrlEnv.__subclasses__()}[rust_id]
        singles = [cls(**config) for _ in range(N)]
        obs, infos = vec.reset()  # the first reset uses make_vec's seed: env i gets 5 + i
        assert obs.dtype == np.float32 and obs.shape == (N, singles[0].observation_space.shape[0])
        for i, env in enumerate(singles):
            o, info = env.reset(seed=5 + i)
            assert obs_bits(obs[i]) == obs_bits(o), (gym_id, "reset", i)
            for k, v in info.items():
                assert infos["_" + k][i] and f64_bits(infos[k][i]) == f64_bits(v), (k, i)
        done = [False] * N
        ends = 0
        for t in range(steps):
            actions = [action(singles[0].action_space, i, t) for i in range(N)]
            batch = np.stack([np.asarray(a) for a in actions])
            obs, rewards, terminated, truncated, infos = vec.step(batch)
            assert obs.shape[0] == N and rewards.dtype == np.float64
            assert terminated.dtype == bool and truncated.dtype == bool
            for i, env in enumerate(singles):
                if done[i]:  # next-step autoreset: the env resets, its action is ignored
                    o, info = env.reset()
                    r, te, tr = 0.0, False, False
                else:
                    o, r, te, tr, info = env.step(actions[i])
                done[i] = te or tr
                ends += done[i]
                where = (gym_id, threads, t, i)
                assert obs_bits(obs[i]) == obs_bits(o), where
                assert f64_bits(rewards[i]) == f64_bits(r), where
                assert bool(terminated[i]) == te and bool(truncated[i]) == tr, where
                for k, v in info.items():
                    assert infos["_" + k][i], (where, k)
                    assert f64_bits(infos[k][i]) == f64_bits(v), (where, k)
                reported = {k for k in infos if not k.startswith("_") and infos["_" + k][i]}
                assert reported == set(info), (where, reported, set(info))
        report.setdefault(gym_id, []).append(ends)
        vec.close()
print(json.dumps(report))
"#
    );
    // long enough for every env to end an episode (and be autoreset) at least once
    let cases = json!([
        ["shmrl/Quadrotor-v0", {}, 700],
        ["shmrl/QuadrotorLqr-v0", {}, 700],
        ["shmrl/Intersection-v0", {"preset": "tutorial"}, 40],
        ["shmrl/HalfCheetah-v5", {"env_config": {"max_episode_steps": 30}}, 70],
    ]);
    let report = python_json(&script, &[&cases.to_string()]);
    for (gym_id, ..) in CASES {
        let ends = report[gym_id]
            .as_array()
            .unwrap_or_else(|| panic!("{gym_id} not run: {report}"));
        assert_eq!(ends.len(), 3, "{gym_id}: {report}");
        for n in ends {
            assert!(
                n.as_u64().unwrap() >= 4,
                "{gym_id}: too few episode ends: {report}"
            );
        }
    }
}

#[test]
fn a_bad_config_key_or_value_raises_value_error_naming_the_field() {
    let script = r#"
import json, gymnasium, shmrl
cases = [
    ("shmrl/Quadrotor-v0", {"mass": 3.0}),
    ("shmrl/Quadrotor-v0", {"mass_kg": -1.0}),
    ("shmrl/Intersection-v0", {"preset": "nope"}),
    ("shmrl/Intersection-v0", {"duration": "long"}),
    ("shmrl/Intersection-v0", {"observation": {"vehicles_count": -1}}),
    ("shmrl/Intersection-v0", {"observation": {"bogus": 1}}),
    ("shmrl/Intersection-v0", {"duration": object()}),
    ("shmrl/HalfCheetah-v5", {"frame_skip": 0}),
    ("vec:intersection", {"spawn_probability": 7.0}),
]
out = []
for gym_id, config in cases:
    try:
        if gym_id.startswith("vec:"):
            shmrl.make_vec(gym_id[4:], 2, **config)
        else:
            gymnasium.make(gym_id, **config)
        out.append([gym_id, None, None])
    except ValueError as e:
        out.append([gym_id, type(e).__name__, str(e)])
    except Exception as e:
        out.append([gym_id, type(e).__name__, str(e)])
print(json.dumps(out))
"#;
    let out = python_json(script, &[]);
    let expected = [
        ("`mass`", "unknown field `mass`"),
        ("`mass_kg`", "-1"),
        ("`preset`", "\"nope\""),
        ("`duration`", "\"long\""),
        ("`observation.vehicles_count`", "-1"),
        ("`observation.bogus`", "unknown field `bogus`"),
        (
            "`duration`",
            "expected a bool, int, float, str, path, list or dict",
        ),
        ("`frame_skip`", "value 0"),
        ("`spawn_probability`", "7"),
    ];
    let out = out.as_array().unwrap();
    assert_eq!(out.len(), expected.len());
    for (row, (field, detail)) in out.iter().zip(expected) {
        let (id, kind, message) = (&row[0], &row[1], row[2].as_str().unwrap_or(""));
        assert_eq!(kind, "ValueError", "{id}: {row}");
        assert!(
            message.starts_with(&format!("env config field {field}: value")),
            "{id}: {message}"
        );
        assert!(
            message.contains(detail),
            "{id}: {message} (wanted {detail})"
        );
    }
}

#[test]
fn numpy_and_pathlib_config_values_act_as_plain_ones() {
    let script = format!(
        "{PY_COMMON}{}",
        r#"
import os, pathlib
def episode(env):
    obs, _ = env.reset(seed=4)
    out = [obs_bits(obs)]
    for t in range(20):
        obs, r, te, tr, _ = env.step(action(env.action_space, 0, t))
        out.append([obs_bits(obs), f64_bits(r), te, tr])
        if te or tr:
            break
    return out
plain = gymnasium.make("shmrl/Intersection-v0", observation={"vehicles_count": 10},
                       reward_speed_range=[7.0, 10.0], spawn_probability=0.5, duration=None)
numpy = gymnasium.make("shmrl/Intersection-v0", observation={"vehicles_count": np.int64(10)},
                       reward_speed_range=np.array([7.0, 10.0]), spawn_probability=np.float64(0.5))
assert plain.observation_space.shape == (70,), plain.observation_space
assert episode(plain) == episode(numpy)
xml = pathlib.Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets" / "half_cheetah.xml"
by_path = gymnasium.make("shmrl/HalfCheetah-v5", model_path=xml)
by_str = gymnasium.make("shmrl/HalfCheetah-v5", model_path=str(xml))
assert episode(by_path) == episode(by_str)
print(json.dumps("ok"))
"#
    );
    assert_eq!(python_json(&script, &[]), "ok");
}

#[test]
fn half_cheetah_runs_in_a_fresh_shell_without_env_sh() {
    // only what a user's shell has: no MUJOCO_DYNAMIC_LINK_DIR, no SHMRL_HALF_CHEETAH_XML,
    // no LD_LIBRARY_PATH; libmujoco is found through the module's rpath
    let out = Command::new(venv_python())
        .env_clear()
        .env("PATH", "/usr/bin:/bin")
        .args([
            "-c",
            "import gymnasium, shmrl\n\
             env = gymnasium.make('shmrl/HalfCheetah-v5')\n\
             obs, _ = env.reset(seed=1)\n\
             print(obs.shape, env.step(env.action_space.sample())[0].shape)",
        ])
        .current_dir(std::env::temp_dir())
        .output()
        .expect("start the venv's python");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "(17,) (17,)");
}
