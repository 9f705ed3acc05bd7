use super::*;
use serde_json::Value;

const TRACE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    // a copy of ../shared/reference/half_cheetah_v5_trace_mj3.17.0.json (Gymnasium 1.4.0,
    // MuJoCo 3.17.0), so that a clone tests without the shared folder beside it
    "/src/half_cheetah/testdata/half_cheetah_v5_trace_mj3.17.0.json"
);

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn env_with(params: &str) -> HalfCheetah {
    HalfCheetah::new(HalfCheetahConfig::from_table(&params.parse().unwrap()).unwrap()).unwrap()
}

fn reference() -> Value {
    let text = std::fs::read_to_string(TRACE).expect("reading the HalfCheetah reference trace");
    serde_json::from_str(&text).unwrap()
}

#[test]
fn reproduces_gymnasium_trace_to_1e9() {
    let trace = reference();
    let mut env = env_with("");
    let mut state = floats(&trace["qpos0"]);
    state.extend(floats(&trace["qvel0"]));
    let mut obs32 = vec![0.0f32; 17];
    env.set_state(&state, &mut obs32).unwrap();
    let obs0 = floats(&trace["obs0"]);
    for (a, b) in obs32.iter().zip(&obs0) {
        assert!((f64::from(*a) - b).abs() < 1e-6);
    }
    let actions = trace["actions"].as_array().unwrap();
    let mut obs = vec![0.0f64; 17];
    let mut worst_obs = 0.0f64;
    let mut worst_reward = 0.0f64;
    for (t, a) in actions.iter().enumerate() {
        let step = env.step_f64(&floats(a), &mut obs).unwrap();
        let want_obs = floats(&trace["obs"][t]);
        for (j, (got, want)) in obs.iter().zip(&want_obs).enumerate() {
            let err = (got - want).abs();
            worst_obs = worst_obs.max(err);
            assert!(err <= 1e-9, "step {t} obs[{j}]: {got} vs Gymnasium {want}");
        }
        let want_reward = trace["reward"][t].as_f64().unwrap();
        let err = (step.reward - want_reward).abs();
        worst_reward = worst_reward.max(err);
        assert!(
            err <= 1e-9,
            "step {t} reward: {} vs Gymnasium {want_reward}",
            step.reward
        );
        let x = step.info.values.iter().find(|(k, _)| *k == "x_position");
        let want_x = trace["x_position"][t].as_f64().unwrap();
        assert!((x.unwrap().1 - want_x).abs() <= 1e-9, "step {t} x_position");
        assert!(!step.terminated && !step.truncated, "step {t}");
    }
    let end = env.state();
    let mut want_end = floats(&trace["qpos_final"]);
    want_end.extend(floats(&trace["qvel_final"]));
    for (got, want) in end.iter().zip(&want_end) {
        assert!((got - want).abs() <= 1e-9, "final state {got} vs {want}");
    }
    eprintln!("worst |Δobs| {worst_obs:.2e}, worst |Δreward| {worst_reward:.2e}");
}

#[test]
fn f32_path_follows_the_f64_path_within_float_precision() {
    let trace = reference();
    let mut state = floats(&trace["qpos0"]);
    state.extend(floats(&trace["qvel0"]));
    let mut exact = env_with("");
    let mut fast = env_with("");
    let mut obs32 = vec![0.0f32; 17];
    exact.set_state(&state, &mut obs32).unwrap();
    fast.set_state(&state, &mut obs32).unwrap();
    let mut obs64 = vec![0.0f64; 17];
    for a in trace["actions"].as_array().unwrap().iter().take(20) {
        let a64: Vec<f64> = floats(a).iter().map(|&x| f64::from(x as f32)).collect();
        let a32: Vec<f32> = a64.iter().map(|&x| x as f32).collect();
        let r64 = exact.step_f64(&a64, &mut obs64).unwrap().reward;
        let r32 = fast.step(&a32, &mut obs32).unwrap().reward;
        assert!((r64 - r32).abs() < 1e-6, "{r64} vs {r32}");
        for (x, y) in obs32.iter().zip(&obs64) {
            assert!((f64::from(*x) - y).abs() <= 1e-6 * y.abs().max(1.0));
        }
    }
}

#[test]
fn every_episode_end_is_a_truncation_at_1000_steps() {
    let mut env = env_with("");
    let mut obs = vec![0.0f32; 17];
    env.reset(Some(3), &mut obs);
    let action = [1.0f32, -1.0, 1.0, -1.0, 1.0, -1.0];
    for t in 1..=1000 {
        let step = env.step(&action, &mut obs).unwrap();
        assert!(!step.terminated, "HalfCheetah never terminates (step {t})");
        assert_eq!(step.truncated, t == 1000, "step {t}");
    }
    let short = &mut env_with("max_episode_steps = 3");
    short.reset(Some(0), &mut obs);
    let ends: Vec<bool> = (0..3)
        .map(|_| short.step(&[0.0; 6], &mut obs).unwrap().truncated)
        .collect();
    assert_eq!(ends, [false, false, true]);
}

#[test]
fn reward_is_forward_velocity_minus_control_cost() {
    let mut env = env_with("forward_reward_weight = 2.0\nctrl_cost_weight = 0.5");
    let mut obs = vec![0.0f32; 17];
    env.reset(Some(1), &mut obs);
    let action = [0.5f32, -0.25, 1.5, 0.0, 0.1, -1.0];
    let x_before = env.state()[0];
    let step = env.step(&action, &mut obs).unwrap();
    let x_after = env.state()[0];
    let value = |k: &str| step.info.values.iter().find(|(n, _)| *n == k).unwrap().1;
    let forward = 2.0 * (x_after - x_before) / 0.05;
    // the cost is on the unclipped action (1.5 counts as 2.25), as Gymnasium computes it
    let ctrl: f64 = 0.5 * (0.25 + 0.0625 + 2.25 + 0.0 + 0.01 + 1.0);
    assert!((value("x_velocity") - (x_after - x_before) / 0.05).abs() < 1e-12);
    assert!((value("reward_forward") - forward).abs() < 1e-12);
    assert!((value("reward_ctrl") + ctrl).abs() < 1e-6);
    assert!((step.reward - (forward - ctrl)).abs() < 1e-6);
    assert_eq!(value("x_position"), x_after);
}

#[test]
fn seeded_resets_reproduce_and_stay_within_the_noise() {
    let mut a = env_with("");
    let mut b = env_with("");
    let (mut oa, mut ob) = (vec![0.0f32; 17], vec![0.0f32; 17]);
    a.reset(Some(42), &mut oa);
    b.reset(Some(42), &mut ob);
    assert_eq!(oa, ob);
    assert_eq!(a.state(), b.state());
    b.reset(Some(43), &mut ob);
    assert_ne!(oa, ob);
    let qpos0 = a.init_qpos.clone();
    for s in 0..50 {
        a.reset(Some(s), &mut oa);
        let state = a.state();
        for (q, q0) in state[..9].iter().zip(&qpos0) {
            assert!((q - q0).abs() <= 0.1 + 1e-12);
        }
    }
    let quiet = &mut env_with("reset_noise_scale = 0.0");
    quiet.reset(Some(5), &mut oa);
    assert_eq!(&quiet.state()[..9], qpos0.as_slice());
    assert!(quiet.state()[9..].iter().all(|&v| v == 0.0));
}

#[test]
fn observation_can_include_the_root_x() {
    let mut env = env_with("exclude_current_positions_from_observation = false");
    assert_eq!(env.observation_space().dim(), 18);
    let mut obs = vec![0.0f32; 18];
    env.reset(Some(0), &mut obs);
    let state = env.state();
    assert_eq!(obs[0], state[0] as f32);
    assert_eq!(obs[9], state[9] as f32);
}

#[test]
fn bad_actions_and_config_are_named() {
    let mut env = env_with("");
    let mut obs = vec![0.0f32; 17];
    let before = env.state();
    let err = env.step(&[0.0; 5], &mut obs).unwrap_err().to_string();
    assert!(err.contains("length 5, expected 6"), "{err}");
    let err = env
        .step(&[0.0, f32::NAN, 0.0, 0.0, 0.0, 0.0], &mut obs)
        .unwrap_err()
        .to_string();
    assert!(err.contains("element 1 is NaN"), "{err}");
    assert_eq!(
        env.state(),
        before,
        "a refused action leaves the state unchanged"
    );

    let err = HalfCheetahConfig::from_table(&"frame_skip = 0".parse().unwrap())
        .unwrap_err()
        .to_string();
    assert!(err.contains("`frame_skip`: value 0"), "{err}");
    let err = HalfCheetahConfig::from_table(&"ctrl_cost = 0.1".parse().unwrap())
        .unwrap_err()
        .to_string();
    assert!(err.contains("`ctrl_cost`"), "{err}");
    let cfg = HalfCheetahConfig::from_table(
        &"model_path = \"/nonexistent/cheetah.xml\"".parse().unwrap(),
    )
    .unwrap();
    let err = HalfCheetah::new(cfg).err().unwrap().to_string();
    assert!(
        err.contains("`model_path`: value /nonexistent/cheetah.xml"),
        "{err}"
    );
}

#[test]
fn envs_of_a_process_share_one_model_and_leave_no_mujoco_log() {
    let a = env_with("");
    let b = env_with("");
    assert!(Arc::ptr_eq(&a.data.model_clone(), &b.data.model_clone()));
    assert!(
        !Path::new("MUJOCO_LOG.TXT").exists(),
        "MuJoCo wrote MUJOCO_LOG.TXT into the working directory"
    );
}
