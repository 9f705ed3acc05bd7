//! The env tools of the launcher: JSON in, JSON out, errors that name what is wrong.

use shmrl_tests::{scratch, shmrl};

#[test]
fn env_trace_replays_actions_from_a_state() {
    let dir = scratch("trace");
    let init = dir.join("init.json");
    let actions = dir.join("actions.json");
    // 1 m beside the target, at rest, hover thrust and no torque: nothing moves but time.
    std::fs::write(
        &init,
        "{\"state\": [1.0, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0]}",
    )
    .unwrap();
    std::fs::write(&actions, "[[0.0, 0.0], [0.0, 0.0]]").unwrap();
    let out = shmrl(&[
        "env",
        "trace",
        "--env",
        "quadrotor",
        "--init",
        init.to_str().unwrap(),
        "--actions",
        actions.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let steps: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let steps = steps.as_array().unwrap();
    assert_eq!(steps.len(), 2);
    for step in steps {
        let obs: Vec<f64> = step["obs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(obs, vec![1.0, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0]);
        let expected = -(0.01f64.powf(0.4)) - 0.25;
        assert!(
            (step["reward"].as_f64().unwrap() - expected).abs() < 1e-9,
            "{step}"
        );
        assert_eq!(step["terminated"], false);
        assert_eq!(step["truncated"], false);
        assert!((step["info"]["distance_m"].as_f64().unwrap() - 1.0).abs() < 1e-12);
    }
}

#[test]
fn env_trace_refuses_a_wrong_action_naming_the_step() {
    let dir = scratch("trace-bad");
    let init = dir.join("init.json");
    let actions = dir.join("actions.json");
    std::fs::write(&init, "[1.0, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0]").unwrap();
    std::fs::write(&actions, "[[0.0, 0.0], [0.0, 0.0, 1.0]]").unwrap();
    let out = shmrl(&[
        "env",
        "trace",
        "--env",
        "quadrotor",
        "--init",
        init.to_str().unwrap(),
        "--actions",
        actions.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--actions[1]") && stderr.contains("length 3, expected 2"),
        "{stderr}"
    );
}

#[test]
fn env_rollout_reports_the_reference_baselines() {
    // reference/quadrotor.md: random actions ≈ 5 % success, 95 % break the tilt limit.
    let out = shmrl(&[
        "env",
        "rollout",
        "--env",
        "quadrotor",
        "--policy",
        "random",
        "--episodes",
        "100",
        "--seed",
        "0",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["episodes"], 100);
    let success = v["success_rate"].as_f64().unwrap();
    let crash = v["crash_rate"].as_f64().unwrap();
    assert!((0.0..=0.12).contains(&success), "{v}");
    assert!(crash >= 0.85, "{v}");
    // The notebook's reward pays hovering: the zero action scores ≈ 278 there.
    let out = shmrl(&[
        "env",
        "rollout",
        "--env",
        "quadrotor",
        "--policy",
        "zero",
        "--episodes",
        "100",
        "--seed",
        "0",
        "--set",
        "reward=notebook",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ret = v["mean_return"].as_f64().unwrap();
    assert!((240.0..=310.0).contains(&ret), "{v}");
    // A policy the env cannot take is refused by name.
    let out = shmrl(&[
        "env",
        "rollout",
        "--env",
        "quadrotor",
        "--policy",
        "constant:0.5",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("1 values, expected 2"));
}

/// Both numbers as the same double, bit for bit (stdout prints the shortest form that reads back
/// to the same bits; the reference was written by Python's json, which does the same).
fn same_bits(got: &serde_json::Value, want: &serde_json::Value, what: &str) {
    let (g, w) = (got.as_f64().unwrap(), want.as_f64().unwrap());
    assert_eq!(
        g.to_bits(),
        w.to_bits(),
        "{what}: {got} vs Gymnasium {want} (off by {:e})",
        g - w
    );
}

/// The parity check a user can run: Gymnasium's HalfCheetah-v5 trace replayed through the CLI
/// (float64 actions in, float64 observations out) matches bit for bit at every step.
#[test]
fn env_trace_reproduces_the_gymnasium_half_cheetah_trace() {
    let reference_path = shmrl_tests::root()
        .join("envs/src/half_cheetah/testdata/half_cheetah_v5_trace_mj3.17.0.json");
    let reference = shmrl_tests::read_json(&reference_path);
    let dir = scratch("trace-half-cheetah");
    let init = dir.join("init.json");
    let actions = dir.join("actions.json");
    let init_json = serde_json::json!({"qpos": reference["qpos0"], "qvel": reference["qvel0"]});
    std::fs::write(&init, init_json.to_string()).unwrap();
    std::fs::write(&actions, reference["actions"].to_string()).unwrap();
    // MuJoCo appends to this file unless its messages are routed elsewhere; another program
    // (a Python MuJoCo run) may have left one, so the test looks for a change, not for absence.
    let mujoco_log = shmrl_tests::root().join("MUJOCO_LOG.TXT");
    let log_stamp = || {
        std::fs::metadata(&mujoco_log)
            .map(|m| (m.len(), m.modified().ok()))
            .ok()
    };
    let log_before = log_stamp();
    let out = shmrl(&[
        "env",
        "trace",
        "--env",
        "half-cheetah",
        "--init",
        init.to_str().unwrap(),
        "--actions",
        actions.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let steps: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let steps = steps.as_array().unwrap();
    assert_eq!(steps.len(), 200);
    for (t, step) in steps.iter().enumerate() {
        let obs = step["obs"].as_array().unwrap();
        let want = reference["obs"][t].as_array().unwrap();
        assert_eq!(obs.len(), 17);
        for (j, (o, w)) in obs.iter().zip(want).enumerate() {
            same_bits(o, w, &format!("step {t} obs[{j}]"));
        }
        same_bits(
            &step["reward"],
            &reference["reward"][t],
            &format!("step {t} reward"),
        );
        same_bits(
            &step["info"]["x_position"],
            &reference["x_position"][t],
            &format!("step {t} x_position"),
        );
        assert_eq!(step["terminated"], false);
        assert_eq!(step["truncated"], false);
    }
    assert_eq!(
        log_stamp(),
        log_before,
        "MuJoCo wrote its log file into the working directory"
    );
}

/// The 1 000-step seed-2024 traces of `envs/src/half_cheetah/testdata/make_half_cheetah_traces.py`
/// through the binary: float64 actions with the default dtype, float32 actions with
/// `--action-dtype f32`, torques beyond [−1, 1] included; every observation element, reward and
/// info value bit for bit, and the truncation at step 1 000.
#[test]
fn env_trace_reproduces_1000_gymnasium_steps_bit_for_bit_for_either_action_dtype() {
    for (file_dtype, flag) in [("f64", None), ("f32", Some("f32"))] {
        let reference = shmrl_tests::read_json(&shmrl_tests::root().join(format!(
            "envs/src/half_cheetah/testdata/half_cheetah_v5_trace_seed2024_{file_dtype}_actions.json"
        )));
        let dir = scratch(&format!("trace-half-cheetah-{file_dtype}"));
        let init = dir.join("init.json");
        let actions = dir.join("actions.json");
        std::fs::write(&init, reference["init"].to_string()).unwrap();
        std::fs::write(&actions, reference["actions"].to_string()).unwrap();
        let mut args = vec![
            "env",
            "trace",
            "--env",
            "half-cheetah",
            "--init",
            init.to_str().unwrap(),
            "--actions",
            actions.to_str().unwrap(),
        ];
        if let Some(dtype) = flag {
            args.extend(["--action-dtype", dtype]);
        }
        let out = shmrl(&args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let steps: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let steps = steps.as_array().unwrap();
        let want_steps = reference["steps"].as_array().unwrap();
        assert_eq!(
            (steps.len(), want_steps.len()),
            (1000, 1000),
            "{file_dtype}"
        );
        for (t, (step, want)) in steps.iter().zip(want_steps).enumerate() {
            let what = |k: &str| format!("{file_dtype} step {t} {k}");
            let obs = step["obs"].as_array().unwrap();
            assert_eq!(obs.len(), 17);
            for (j, (o, w)) in obs.iter().zip(want["obs"].as_array().unwrap()).enumerate() {
                same_bits(o, w, &what(&format!("obs[{j}]")));
            }
            same_bits(&step["reward"], &want["reward"], &what("reward"));
            for k in ["x_position", "x_velocity", "reward_forward", "reward_ctrl"] {
                same_bits(&step["info"][k], &want["info"][k], &what(k));
            }
            assert_eq!(
                step["terminated"],
                want["terminated"],
                "{}",
                what("terminated")
            );
            assert_eq!(
                step["truncated"],
                want["truncated"],
                "{}",
                what("truncated")
            );
        }
        assert_eq!(steps[999]["truncated"], true);
    }
}

#[test]
fn env_trace_refuses_an_unknown_action_dtype_by_name() {
    let out = shmrl(&[
        "env",
        "trace",
        "--env",
        "half-cheetah",
        "--init",
        "init.json",
        "--actions",
        "actions.json",
        "--action-dtype",
        "float16",
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--action-dtype")
            && stderr.contains("float16")
            && stderr.contains("expected f64")
            && stderr.contains("or f32"),
        "{stderr}"
    );
}

#[test]
fn half_cheetah_needs_no_sourced_env_file_in_a_fresh_shell() {
    // Only the variables a fresh login shell has: none of deploy/env.sh's.
    let out = std::process::Command::new(shmrl_tests::binary("shmrl"))
        .args(["env", "rollout", "--env", "half-cheetah", "--episodes", "1"])
        .args(["--policy", "zero"])
        .env_clear()
        .env("PATH", "/usr/bin:/bin")
        .current_dir("/")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stats: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(stats["episodes"], 1);
    assert_eq!(
        stats["timeout_rate"], 1.0,
        "1000 steps, then truncated: {stats}"
    );
}

#[test]
fn plot_draws_several_runs_in_one_png_and_names_a_folder_without_metrics() {
    let dir = scratch("plot");
    let mut runs = Vec::new();
    for (k, slope) in [(1, 1.0), (2, 2.0)] {
        let run = dir.join(format!("run-{k}"));
        std::fs::create_dir_all(&run).unwrap();
        let mut csv = String::from("wall_s,updates,env_steps,name,value\n");
        for i in 0..60u64 {
            let ret = slope * i as f64;
            csv += &format!("0.0,{i},{},charts/episodic_return,{ret}\n", 100 * i);
            if i % 10 == 0 {
                csv += &format!(
                    "0.0,{i},{},eval/success_rate,{}\n",
                    100 * i,
                    i as f64 / 60.0
                );
            }
        }
        std::fs::write(run.join("metrics.csv"), csv).unwrap();
        runs.push(run.display().to_string());
    }
    let png = dir.join("curves.png");
    let png_arg = png.display().to_string();
    let out = shmrl(&[
        "plot", &runs[0], &runs[1], "--out", &png_arg, "--title", "two",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bytes = std::fs::read(&png).unwrap();
    assert!(
        bytes.starts_with(b"\x89PNG\r\n\x1a\n") && bytes.len() > 10_000,
        "{} bytes",
        bytes.len()
    );

    let missing = dir.join("not-a-run").display().to_string();
    let out = shmrl(&["plot", &runs[0], &missing, "--out", &png_arg]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not-a-run: no metrics.csv there"), "{err}");
}

#[test]
fn env_rollout_into_a_closed_pipe_ends_like_a_unix_filter_not_with_a_panic() {
    assert_ends_like_a_filter_on_a_closed_pipe(&[
        "env",
        "rollout",
        "--env",
        "quadrotor",
        "--episodes",
        "2",
    ]);
}

#[test]
fn shape_into_a_closed_pipe_ends_like_a_unix_filter_not_with_a_panic() {
    assert_ends_like_a_filter_on_a_closed_pipe(&["shape", "tests/topologies/quick.toml"]);
}

/// `shmrl ARGS` whose reader goes away before a byte is read, as `| head -0` would: it ends by
/// SIGPIPE, without a panic.
fn assert_ends_like_a_filter_on_a_closed_pipe(args: &[&str]) {
    use std::os::unix::process::ExitStatusExt;
    use std::process::{Command, Stdio};
    let (reader, writer) = std::io::pipe().expect("a pipe");
    drop(reader);
    let out = Command::new(shmrl_tests::binary("shmrl"))
        .args(args)
        .current_dir(shmrl_tests::root())
        .stdout(writer)
        .stderr(Stdio::piped())
        .output()
        .expect("run shmrl");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    assert_eq!(
        out.status.signal(),
        Some(libc::SIGPIPE),
        "{args:?}: {:?}: {stderr}",
        out.status
    );
}

#[test]
fn env_oracle_and_render_play_a_checkpoint_on_the_env_it_was_trained_with() {
    let stem = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../docs/results/intersection/policy/intersection-best-tf-avg-seed1-last"
    );
    let json = |args: &[&str]| -> serde_json::Value {
        let out = shmrl(args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let oracle = [
        "env",
        "oracle",
        "--episodes",
        "6",
        "--totals",
        "--policy",
        stem,
    ];
    let recorded = json(&oracle);
    assert_eq!(recorded["env_settings_from"], stem);
    // The same as with every recorded setting spelt out.
    let features = "observation.features=[\"presence\", \"x\", \"y\", \"vx\", \"vy\", \"cos_h\", \
                    \"sin_h\", \"cos_d\", \"sin_d\"]";
    let spelt: Vec<&str> = oracle
        .iter()
        .copied()
        .chain([
            "--set",
            "preset=tutorial",
            "--set",
            "time_limit_terminal=true",
            "--set",
            "observation.observe_intentions=true",
            "--set",
            "observation.time_feature=true",
            "--set",
            features,
        ])
        .collect();
    let explicit = json(&spelt);
    assert_eq!(recorded["policy"], explicit["policy"]);
    assert_eq!(recorded["reachable"], explicit["reachable"]);
    let dir = scratch("render-from-checkpoint");
    let out_dir = dir.to_str().unwrap();
    let render = json(&[
        "env",
        "render",
        "--env",
        "intersection",
        "--seed",
        "3",
        "--out",
        out_dir,
        "--policy",
        stem,
    ]);
    assert_eq!(render["env_settings_from"], stem);
    assert!(render["steps"].as_u64().unwrap() >= 1, "{render}");
}
