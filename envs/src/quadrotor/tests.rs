//! Expected values are computed by hand from the equations in reference/quadrotor.md.

use super::*;

const G: f64 = 9.8;
const M: f64 = 0.468;
const IXX: f64 = 4.856e-3;
const DT: f64 = 0.01;

fn quad(config: QuadrotorConfig) -> Quadrotor {
    Quadrotor::new(config).unwrap()
}

fn obs() -> [f32; STATE_DIM] {
    [0.0; STATE_DIM]
}

/// Sets `state` (target (0, 10, 0)) and takes one step with `action`.
fn step_from(env: &mut dyn Env, state: [f64; 6], action: &[f32]) -> Step {
    let mut o = obs();
    let mut full = [0.0, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0];
    full[..6].copy_from_slice(&state);
    env.set_state(&full, &mut o).unwrap();
    env.step(action, &mut o).unwrap()
}

fn value(info: &Info, name: &str) -> f64 {
    info.values
        .iter()
        .find(|(n, _)| *n == name)
        .unwrap_or_else(|| panic!("no info value {name}"))
        .1
}

#[test]
fn euler_step_matches_hand_computation() {
    let mut env = Quadrotor::default();
    let (y, z, phi, vy, vz, omega) = (0.5, 9.0, 0.1, 0.2, -0.3, 0.05);
    let step = step_from(&mut env, [y, z, phi, vy, vz, omega], &[0.5, -0.25]);

    // a0 = 0.5 → T = 0.75·2·m·g; a1 = −0.25 → τ = −0.25·(2·0.5·Ixx/0.1²) = −0.25·100·Ixx
    let thrust_n = 0.75 * 2.0 * M * G;
    let torque_nm = -0.25 * (IXX / 0.01);
    let ay = -(thrust_n / M) * phi.sin();
    let az = (thrust_n / M) * phi.cos() - G;
    let alpha = torque_nm / IXX; // −25 rad/s²
    let expected = [
        y + DT * vy,
        z + DT * vz,
        phi + DT * omega,
        vy + DT * ay,
        vz + DT * az,
        omega + DT * alpha,
    ];
    let s = env.state();
    for i in 0..6 {
        assert!(
            (s[i] - expected[i]).abs() < 1e-12,
            "state[{i}] = {}, expected {}",
            s[i],
            expected[i]
        );
    }
    // concrete numbers, in case the formulas above and the env share a mistake
    assert!((s[0] - 0.502).abs() < 1e-12);
    assert!((s[1] - 8.997).abs() < 1e-12);
    assert!((s[2] - 0.1005).abs() < 1e-12);
    assert!((s[5] - (0.05 - 0.25)).abs() < 1e-12);
    assert!((s[3] - (0.2 - 0.01 * 14.7 * 0.1f64.sin())).abs() < 1e-12);
    assert!((s[4] - (-0.3 + 0.01 * (14.7 * 0.1f64.cos() - 9.8))).abs() < 1e-12);
    assert_eq!(&s[6..], &[0.0, 10.0, 0.0]);

    assert!((value(&step.info, "thrust_n") - thrust_n).abs() < 1e-12);
    assert!((value(&step.info, "torque_nm") - torque_nm).abs() < 1e-12);
    let distance = (0.502f64.powi(2) + 1.003f64.powi(2)).sqrt();
    assert!((value(&step.info, "distance_m") - distance).abs() < 1e-12);
    assert!(!step.terminated && !step.truncated);
}

#[test]
fn hover_action_keeps_vertical_acceleration_zero() {
    let mut env = Quadrotor::default();
    let step = step_from(&mut env, [0.0, 10.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    let s = env.state();
    assert!(s[4].abs() < 1e-12, "ż after one step = {}", s[4]);
    assert_eq!(s[3], 0.0);
    assert_eq!(s[5], 0.0);
    assert!((value(&step.info, "thrust_n") - M * G).abs() < 1e-12);
    // starting on the target is success
    assert!(step.terminated && step.info.success && !step.info.crashed);
}

#[test]
fn out_of_bounds_actions_are_clipped() {
    let mut a = Quadrotor::default();
    let mut b = Quadrotor::default();
    let start = [0.3, 9.5, 0.05, 0.1, 0.1, 0.0];
    let sa = step_from(&mut a, start, &[5.0, -7.0]);
    let sb = step_from(&mut b, start, &[1.0, -1.0]);
    assert_eq!(a.state(), b.state());
    assert_eq!(sa, sb);
    assert!((value(&sa.info, "thrust_n") - 2.0 * M * G).abs() < 1e-12);
}

#[test]
fn success_box() {
    let mut env = Quadrotor::default();
    // exactly on the box edge counts as inside (|y − y_t| ≤ eps)
    let step = step_from(&mut env, [0.1, 10.05, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(step.terminated && !step.truncated);
    assert!(step.info.success && !step.info.crashed);
    // just outside in y
    let step = step_from(&mut env, [0.1001, 10.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(!step.terminated && !step.info.success);
    // just outside in z
    let step = step_from(&mut env, [0.0, 9.899, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(!step.terminated && !step.info.success);
    // the check is on the updated state: moving into the box this step counts
    let step = step_from(&mut env, [0.15, 10.0, 0.0, -10.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(step.info.success, "{:?}", env.state());
}

#[test]
fn success_wins_over_failure() {
    let mut env = Quadrotor::default();
    // inside the box but tilted beyond 1 rad
    let step = step_from(&mut env, [0.0, 10.0, 1.2, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(step.terminated && step.info.success && !step.info.crashed);
}

#[test]
fn fly_off_distance() {
    let mut env = Quadrotor::default();
    let step = step_from(&mut env, [100.5, 10.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(step.terminated && step.info.crashed && !step.info.success);
    let step = step_from(&mut env, [99.5, 10.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(!step.terminated && !step.info.crashed);
    // distance, not per-axis: (80, 70) is 106.3 m away
    let step = step_from(&mut env, [80.0, 80.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(step.info.crashed);
}

#[test]
fn floor() {
    let mut env = Quadrotor::default();
    // z = 0.004 − 0.01·0.5 = −0.001 after the update
    let step = step_from(&mut env, [0.0, 0.004, 0.0, 0.0, -0.5, 0.0], &[0.0, 0.0]);
    assert!(step.terminated && step.info.crashed);
    // z = 0 exactly is a crash (z ≤ 0)
    let step = step_from(&mut env, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(step.info.crashed);
    let step = step_from(&mut env, [0.0, 0.01, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(!step.terminated);
}

#[test]
fn tilt() {
    let mut env = Quadrotor::default();
    for phi in [1.05, -1.05] {
        let step = step_from(&mut env, [1.0, 10.0, phi, 0.0, 0.0, 0.0], &[0.0, 0.0]);
        assert!(step.terminated && step.info.crashed, "phi {phi}");
    }
    // rolling past the limit during this step: 0.995 + 0.01·1 = 1.005
    let step = step_from(&mut env, [1.0, 10.0, 0.995, 0.0, 0.0, 1.0], &[0.0, 0.0]);
    assert!(step.info.crashed);
    let step = step_from(&mut env, [1.0, 10.0, 0.95, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(!step.terminated);
}

fn with_velocity_check(check: VelocityCheck) -> Quadrotor {
    quad(QuadrotorConfig {
        velocity_check: check,
        ..QuadrotorConfig::default()
    })
}

#[test]
fn velocity_limit_abs_catches_negative_velocities() {
    let mut env = with_velocity_check(VelocityCheck::Abs);
    for (vy, vz) in [
        (-10.5, 0.0),
        (0.0, -10.5),
        (10.5, 0.0),
        (0.0, 10.5),
        (0.5, 20.0),
    ] {
        let step = step_from(&mut env, [1.0, 10.0, 0.0, vy, vz, 0.0], &[0.0, 0.0]);
        assert!(step.terminated && step.info.crashed, "ẏ {vy} ż {vz}");
    }
    let step = step_from(&mut env, [1.0, 10.0, 0.0, -9.5, 9.5, 0.0], &[0.0, 0.0]);
    assert!(!step.terminated);
}

#[test]
fn velocity_limit_notebook_bug_form() {
    let mut env = with_velocity_check(VelocityCheck::Notebook);
    // `(ẏ or ż) > 10`: the first non-zero of ẏ, ż, signed
    let cases = [
        ((-10.5, 0.0), false), // negative: never caught
        ((0.0, -10.5), false),
        ((10.5, 0.0), true),
        ((0.0, 10.5), true),  // ẏ = 0 → ż is tested
        ((0.5, 20.0), false), // ẏ ≠ 0 hides ż
    ];
    for ((vy, vz), crashed) in cases {
        let step = step_from(&mut env, [1.0, 10.0, 0.0, vy, vz, 0.0], &[0.0, 0.0]);
        assert_eq!(step.info.crashed, crashed, "ẏ {vy} ż {vz}");
        assert_eq!(step.terminated, crashed);
    }
}

#[test]
fn truncation_at_max_steps() {
    let mut env = quad(QuadrotorConfig {
        max_steps: 3,
        ..QuadrotorConfig::default()
    });
    assert_eq!(env.max_episode_steps(), 3);
    let mut o = obs();
    env.set_state(&[1.0, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0], &mut o)
        .unwrap();
    for k in 1..=3 {
        let step = env.step(&[0.0, 0.0], &mut o).unwrap();
        assert!(!step.terminated, "step {k}");
        assert_eq!(step.truncated, k == 3, "step {k}");
    }
    // set_state restarts the count
    env.set_state(&[1.0, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0], &mut o)
        .unwrap();
    assert!(!env.step(&[0.0, 0.0], &mut o).unwrap().truncated);
    // so does reset
    env.reset(Some(1), &mut o);
    assert!(!env.step(&[0.0, 0.0], &mut o).unwrap().truncated);
}

fn with_reward(reward: RewardPreset) -> Quadrotor {
    quad(QuadrotorConfig {
        reward,
        ..QuadrotorConfig::default()
    })
}

#[test]
fn reward_notebook_preset() {
    let mut env = with_reward(RewardPreset::Notebook);
    // 50 m from the target: d = 0.5
    let step = step_from(&mut env, [50.0, 10.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    let expected = 1.0 - 0.5f64.powf(0.4) - 0.25;
    assert!((step.reward - expected).abs() < 1e-12);
    assert!((step.reward - -0.00785828).abs() < 1e-6); // 1 − 0.757858 − 0.25
                                                       // 3-4-5 m from the target: d = 0.05
    let step = step_from(&mut env, [3.0, 14.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!((step.reward - (1.0 - 0.05f64.powf(0.4) - 0.25)).abs() < 1e-12);
    // at the target, 0.1 m away (0.06, 0.08): d = 0.001, no 0.25 penalty
    let step = step_from(&mut env, [0.06, 10.08, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(step.info.success);
    assert!((step.reward - (1.0 - 0.001f64.powf(0.4))).abs() < 1e-12);
    // failure
    let step = step_from(&mut env, [1.0, 10.0, 1.5, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(step.info.crashed);
    assert_eq!(step.reward, -50.0);
}

#[test]
fn reward_arrival_preset_is_default_and_adds_the_bonus_only_on_arrival() {
    assert_eq!(QuadrotorConfig::default().reward, RewardPreset::Arrival);
    let mut env = Quadrotor::default();
    let step = step_from(&mut env, [50.0, 10.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!((step.reward - (-(0.5f64.powf(0.4)) - 0.25)).abs() < 1e-12);
    let step = step_from(&mut env, [0.06, 10.08, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(step.info.success);
    assert!((step.reward - (50.0 - 0.001f64.powf(0.4))).abs() < 1e-12);
    // With shaping on, hovering at rest 50 m off costs k·(d − γ·d) = 10·50·0.01 = 5 less…
    let shaped = || {
        quad(QuadrotorConfig {
            shaping_per_m: 10.0,
            ..QuadrotorConfig::default()
        })
    };
    let step = step_from(&mut shaped(), [50.0, 10.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!((step.reward - (-(0.5f64.powf(0.4)) - 0.25 + 5.0)).abs() < 1e-9);
    // …and closing at 1 m/s from 2 m off pays k·(2 − γ·1.99).
    let closer = step_from(&mut shaped(), [2.0, 10.0, 0.0, -1.0, 0.0, 0.0], &[0.0, 0.0]);
    let d_after = 2.0 - 0.01;
    let expected = -((d_after / 100.0f64).powf(0.4)) - 0.25 + 10.0 * (2.0 - 0.99 * d_after);
    assert!((closer.reward - expected).abs() < 1e-9, "{}", closer.reward);
    let mut unshaped = quad(QuadrotorConfig {
        shaping_per_m: 0.0,
        ..QuadrotorConfig::default()
    });
    let step = step_from(&mut unshaped, [50.0, 10.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!((step.reward - (-(0.5f64.powf(0.4)) - 0.25)).abs() < 1e-12);
    let step = step_from(&mut env, [1.0, -1.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(step.info.crashed);
    assert_eq!(step.reward, -51.0);
    // success_bonus adds on top of any preset, only on arrival
    let mut env = quad(QuadrotorConfig {
        reward: RewardPreset::Notebook,
        success_bonus: 10.0,
        ..QuadrotorConfig::default()
    });
    let step = step_from(&mut env, [0.06, 10.08, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!((step.reward - (11.0 - 0.001f64.powf(0.4))).abs() < 1e-12);
    let step = step_from(&mut env, [50.0, 10.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!((step.reward - (1.0 - 0.5f64.powf(0.4) - 0.25)).abs() < 1e-12);
}

#[test]
fn reward_shifted_preset() {
    let mut env = with_reward(RewardPreset::Shifted);
    let step = step_from(&mut env, [50.0, 10.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!((step.reward - (-(0.5f64.powf(0.4)) - 0.25)).abs() < 1e-12);
    let step = step_from(&mut env, [0.06, 10.08, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!((step.reward - (-(0.001f64.powf(0.4)))).abs() < 1e-12);
    let step = step_from(&mut env, [1.0, -1.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(step.info.crashed);
    assert_eq!(step.reward, -51.0);
}

#[test]
fn seeded_reset_is_reproducible() {
    let mut env = Quadrotor::default();
    let (mut a, mut b, mut c) = (obs(), obs(), obs());
    env.reset(Some(42), &mut a);
    env.reset(Some(7), &mut c);
    env.reset(Some(42), &mut b);
    assert_eq!(a, b);
    assert_ne!(a, c);
    // None continues the stream
    env.reset(None, &mut c);
    assert_ne!(a, c);
    // a fresh env starts as reset with seed 0
    let fresh = Quadrotor::default();
    let mut env = Quadrotor::default();
    env.reset(Some(0), &mut a);
    assert_eq!(fresh.state(), env.state());
    // obs is the state as f32; velocities zero; target from the config
    assert_eq!(&a[3..], &[0.0, 0.0, 0.0, 0.0, 10.0, 0.0]);
    let s = env.state();
    for i in 0..STATE_DIM {
        assert_eq!(a[i], s[i] as f32);
    }
}

#[test]
fn start_distribution_statistics() {
    let mut env = Quadrotor::default();
    let mut o = obs();
    let n = 2000;
    let mut samples: Vec<Vec<f64>> = (0..3).map(|_| Vec::with_capacity(n)).collect();
    for seed in 0..n as u64 {
        env.reset(Some(seed), &mut o);
        for (i, s) in samples.iter_mut().enumerate() {
            s.push(f64::from(o[i]));
        }
    }
    let mean_std = |v: &[f64]| {
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64;
        (mean, var.sqrt())
    };
    let (my, sy) = mean_std(&samples[0]);
    let (mz, sz) = mean_std(&samples[1]);
    let (mp, sp) = mean_std(&samples[2]);
    assert!(my.abs() < 0.1 && (sy - 1.0).abs() < 0.1, "y {my} {sy}");
    assert!(
        (mz - 10.0).abs() < 0.1 && (sz - 1.0).abs() < 0.1,
        "z {mz} {sz}"
    );
    // σ = 0.01, not variance 0.01 (which would give σ = 0.1)
    assert!(
        mp.abs() < 0.002 && (sp - 0.01).abs() < 0.001,
        "phi {mp} {sp}"
    );
}

#[test]
fn random_target_draws_within_ranges() {
    let mut env = quad(QuadrotorConfig {
        random_target: true,
        ..QuadrotorConfig::default()
    });
    let mut o = obs();
    let mut ys = Vec::new();
    for seed in 0..200 {
        env.reset(Some(seed), &mut o);
        let s = env.state();
        assert!((-2.0..=2.0).contains(&s[6]) && (8.0..=12.0).contains(&s[7]));
        assert_eq!(s[8], 0.0);
        ys.push(s[6]);
    }
    assert!(ys.iter().any(|y| *y > 1.0) && ys.iter().any(|y| *y < -1.0));
}

#[test]
fn bad_actions_are_refused_and_leave_state_unchanged() {
    let mut env = Quadrotor::default();
    let mut o = obs();
    env.reset(Some(3), &mut o);
    let before = env.state();
    let before_obs = o;

    let err = env.step(&[0.0, 0.0, 0.0], &mut o).unwrap_err();
    assert!(matches!(err, EnvError::Action(_)));
    assert!(err.to_string().contains("length 3, expected 2"), "{err}");
    let err = env.step(&[0.0, f32::NAN], &mut o).unwrap_err();
    assert!(
        err.to_string()
            .contains("element 1 is NaN, expected a finite number"),
        "{err}"
    );
    let err = env.step(&[f32::INFINITY, 0.0], &mut o).unwrap_err();
    assert!(err.to_string().contains("element 0 is inf"), "{err}");
    assert_eq!(env.state(), before);
    assert_eq!(o, before_obs);

    // the step counter did not move either: with max_steps = 1 the next good step truncates
    let mut env = quad(QuadrotorConfig {
        max_steps: 1,
        ..QuadrotorConfig::default()
    });
    env.set_state(&[1.0, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0], &mut o)
        .unwrap();
    assert!(env.step(&[f32::NAN, 0.0], &mut o).is_err());
    assert!(env.step(&[0.0, 0.0], &mut o).unwrap().truncated);
}

#[test]
fn set_state_validates() {
    let mut env = Quadrotor::default();
    let mut o = obs();
    let before = env.state();
    let err = env.set_state(&[0.0; 6], &mut o).unwrap_err();
    assert!(matches!(err, EnvError::State(_)));
    assert!(err.to_string().contains("length 6, expected 9"), "{err}");
    let mut bad = [0.0; 9];
    bad[4] = f64::NAN;
    let err = env.set_state(&bad, &mut o).unwrap_err();
    assert!(err.to_string().contains("element 4 is NaN"), "{err}");
    assert_eq!(env.state(), before);

    let s = [1.0, 2.0, 0.1, 0.2, 0.3, 0.4, 1.5, 9.0, 0.0];
    env.set_state(&s, &mut o).unwrap();
    assert_eq!(env.state(), s.to_vec());
    assert_eq!(o, s.map(|v| v as f32));
}

#[test]
fn config_defaults_and_resolution() {
    let c = QuadrotorConfig::default();
    assert!((c.resolved_thrust_max_n() - 9.1728).abs() < 1e-9); // 2·0.468·9.8
    assert!((c.resolved_torque_max_nm() - 0.4856).abs() < 1e-12);
    let c = QuadrotorConfig {
        thrust_max_n: Some(12.0),
        torque_max_nm: Some(0.1),
        ..c
    };
    assert_eq!(c.resolved_thrust_max_n(), 12.0);
    assert_eq!(c.resolved_torque_max_nm(), 0.1);

    let parsed = QuadrotorConfig::from_table(&toml::Table::new()).unwrap();
    assert_eq!(parsed, QuadrotorConfig::default());
    let lqr = QuadrotorConfig::lqr_from_table(&toml::Table::new()).unwrap();
    assert_eq!(lqr, QuadrotorConfig::lqr_default());
    assert_eq!(lqr.mass_kg, 20.0);
    // an explicit mass overrides the notebook's for the LQR env
    let t: toml::Table = "mass_kg = 2\nreward = \"notebook\"\nvelocity_check = \"notebook\""
        .parse()
        .unwrap();
    let lqr = QuadrotorConfig::lqr_from_table(&t).unwrap();
    assert_eq!(lqr.mass_kg, 2.0);
    assert_eq!(lqr.reward, RewardPreset::Notebook);
    assert_eq!(lqr.velocity_check, VelocityCheck::Notebook);
}

#[test]
fn config_errors_name_the_field() {
    let t: toml::Table = "mass = 20".parse().unwrap();
    match QuadrotorConfig::from_table(&t).unwrap_err() {
        EnvError::Config {
            field, expected, ..
        } => {
            assert_eq!(field, "mass");
            assert!(expected.contains("mass_kg"), "{expected}"); // serde lists known fields
        }
        e => panic!("{e}"),
    }
    for (text, field) in [
        ("ixx_kg_m2 = 0.0", "ixx_kg_m2"),
        ("target_box_m = -0.1", "target_box_m"),
        ("start_z_std = -1.0", "start_z_std"),
        ("thrust_max_n = 0.0", "thrust_max_n"),
        ("max_tilt_rad = nan", "max_tilt_rad"),
        ("target = [0.0, inf, 0.0]", "target"),
    ] {
        let t: toml::Table = text.parse().unwrap();
        match QuadrotorConfig::from_table(&t).unwrap_err() {
            EnvError::Config { field: f, .. } => assert_eq!(f, field, "{text}"),
            e => panic!("{text}: {e}"),
        }
    }
    let t: toml::Table = "target = [0.0, 10.0]".parse().unwrap();
    let err = QuadrotorConfig::from_table(&t).unwrap_err();
    assert!(matches!(err, EnvError::Config { .. }), "{err}");
}

// ---- quadrotor-lqr ----

fn lqr(config: QuadrotorConfig) -> QuadrotorLqr {
    QuadrotorLqr::new(config).unwrap()
}

#[test]
fn lqr_step_matches_hand_computation() {
    let mut env = QuadrotorLqr::default();
    let m = 20.0;
    let x = [0.5, 9.0, 0.02, 0.1, -0.2, 0.03];
    let (y_t, z_t) = (0.0, 10.0);
    let step = step_from(&mut env, x, &[0.0]); // a = 0 → a0 = 1000
    assert_eq!(value(&step.info, "a0"), 1000.0);

    // A_cl = A − B·K with K = 1000·K0: rows 0–2 pass the velocities, row 3 is −g·φ,
    // row 4 is +K[0]·x/m (B[4][0] = −1/m), row 5 is −K[1]·x/Ixx.
    // (−A_cl)⁻¹·B then solves K_p·X = I for the position gains K_p = K[.., 0..2], so
    // N = (C·(−A_cl)⁻¹·B)⁻¹ = K_p and B·N·r = [0, 0, 0, 0, −K_p[0]·r/m, K_p[1]·r/Ixx].
    let a0 = 1000.0;
    let k0 = [-0.1171, -0.147, 1.5507, -0.2707, -0.1263, 0.2099];
    let k1 = [
        -0.0031e-3, -0.0013e-3, 0.1065e-3, -0.0103e-3, -8.4749e-7, 0.0424e-3,
    ];
    let dot = |k: &[f64; 6]| k.iter().zip(x.iter()).map(|(a, b)| a * b).sum::<f64>();
    let x_dot = [
        x[3],
        x[4],
        x[5],
        -G * x[2],
        a0 * dot(&k0) / m - a0 * (k0[0] * y_t + k0[1] * z_t) / m,
        -a0 * dot(&k1) / IXX + a0 * (k1[0] * y_t + k1[1] * z_t) / IXX,
    ];
    let s = env.state();
    for i in 0..6 {
        let expected = x[i] + DT * x_dot[i];
        let tol = 1e-9 * (1.0 + expected.abs());
        assert!(
            (s[i] - expected).abs() < tol,
            "state[{i}] = {}, expected {expected}",
            s[i]
        );
    }
    assert!((s[3] - (0.1 - 0.01 * 9.8 * 0.02)).abs() < 1e-12);
    assert_eq!(&s[6..], &[0.0, 10.0, 0.0]);
}

#[test]
fn lqr_feedforward_makes_the_target_a_fixed_point() {
    // N is chosen so that the closed loop settles at (y_t, z_t): from rest at the target, ẋ = 0
    let mut env = lqr(QuadrotorConfig {
        target: [1.5, 9.0, 0.0],
        target_box_m: 1e-6,
        ..QuadrotorConfig::lqr_default()
    });
    for a in [-1.0, 0.0, 0.7] {
        let mut o = obs();
        let start = [1.5, 9.0, 0.0, 0.0, 0.0, 0.0, 1.5, 9.0, 0.0];
        env.set_state(&start, &mut o).unwrap();
        env.step(&[a], &mut o).unwrap();
        let s = env.state();
        for i in 0..6 {
            assert!(
                (s[i] - start[i]).abs() < 1e-9,
                "a {a}: state[{i}] = {}",
                s[i]
            );
        }
    }
}

#[test]
fn lqr_notebook_action_equals_1d_action() {
    // notebook 12-vector: a0 first, the rest the notebook's fixed low bounds (ignored)
    let rest: [f32; 11] = [
        -1000.0, 1550.7, -1000.0, -1000.0, 209.9, -1.0, -1.0, 0.1065, -1.0, -1.0, 0.0424,
    ];
    let notebook = |a0: f32| {
        let mut a = [0.0f32; 12];
        a[0] = a0;
        a[1..].copy_from_slice(&rest);
        a
    };
    let start = [0.5, 9.0, 0.02, 0.1, -0.2, 0.03];
    for (a1d, a0) in [
        (0.5f32, 1250.0f32),
        (-1.0, 500.0),
        (1.0, 2000.0),
        (-1.0, 0.0),
    ] {
        let mut e1 = QuadrotorLqr::default();
        let mut e12 = QuadrotorLqr::default();
        let s1 = step_from(&mut e1, start, &[a1d]);
        let s12 = step_from(&mut e12, start, &notebook(a0));
        assert_eq!(e1.state(), e12.state(), "a {a1d} vs a0 {a0}");
        assert_eq!(s1, s12);
    }
    assert_eq!(QuadrotorLqr::action_to_a0(&[0.5]).unwrap(), 1250.0);
    assert_eq!(QuadrotorLqr::action_to_a0(&[3.0]).unwrap(), 1500.0);
    assert_eq!(QuadrotorLqr::action_to_a0(&notebook(700.0)).unwrap(), 700.0);
}

#[test]
fn lqr_gains_are_cached_per_a0() {
    let mut env = QuadrotorLqr::default();
    let mut o = obs();
    env.step(&[0.5], &mut o).unwrap();
    assert_eq!(env.gains.a0, 1250.0);
    let fresh = LqrGains::new(1250.0, 20.0, IXX, G).unwrap();
    assert_eq!(env.gains.a_cl, fresh.a_cl);
    // N = K_p (see lqr_step_matches_hand_computation): B·N row 4 = −1250·K0[0][0..2]/m
    assert!((env.gains.b_n[(4, 0)] - 1250.0 * 0.1171 / 20.0).abs() < 1e-9);
    assert!((env.gains.b_n[(4, 1)] - 1250.0 * 0.147 / 20.0).abs() < 1e-9);
    assert!((env.gains.b_n[(5, 1)] - 1250.0 * -0.0013e-3 / IXX).abs() < 1e-9);
}

#[test]
fn lqr_bad_actions_are_refused() {
    let mut env = QuadrotorLqr::default();
    let mut o = obs();
    let before = env.state();
    let err = env.step(&[0.0, 0.0], &mut o).unwrap_err();
    assert!(err.to_string().contains("length 2, expected 1"), "{err}");
    let err = env.step(&[f32::NAN], &mut o).unwrap_err();
    assert!(err.to_string().contains("element 0 is NaN"), "{err}");
    let mut a = [0.0f32; 12];
    a[5] = f32::NEG_INFINITY;
    let err = env.step(&a, &mut o).unwrap_err();
    assert!(err.to_string().contains("element 5 is -inf"), "{err}");
    assert_eq!(env.state(), before);
}

#[test]
fn lqr_spaces_and_defaults() {
    let env = QuadrotorLqr::default();
    assert_eq!(env.id(), "quadrotor-lqr");
    assert_eq!(
        env.action_space(),
        Space::Box {
            low: vec![-1.0],
            high: vec![1.0]
        }
    );
    assert_eq!(env.observation_space().dim(), 9);
    assert_eq!(env.config().mass_kg, 20.0);
    let q = Quadrotor::default();
    assert_eq!(q.action_space().dim(), 2);
    assert_eq!(q.config().mass_kg, 0.468);
}

#[test]
fn lqr_shares_terminal_conditions_and_reward() {
    let mut env = lqr(QuadrotorConfig {
        reward: RewardPreset::Notebook,
        ..QuadrotorConfig::lqr_default()
    });
    let step = step_from(&mut env, [1.0, 10.0, 1.5, 0.0, 0.0, 0.0], &[0.0]);
    assert!(step.info.crashed && step.terminated);
    assert_eq!(step.reward, -50.0);
    let step = step_from(&mut env, [0.0, 10.0, 0.0, 0.0, 0.0, 0.0], &[0.0]);
    assert!(step.info.success);
}

/// Rough speed check of the LQR step; run with
/// `cargo test --release -p shmrl-envs -- --ignored --nocapture lqr_step_speed`.
#[test]
#[ignore]
fn lqr_step_speed() {
    let mut env = QuadrotorLqr::default();
    let mut o = obs();
    env.reset(Some(0), &mut o);
    let n = 2_000_000;
    let mut episodes = 0;
    let t = std::time::Instant::now();
    for _ in 0..n {
        let step = env.step(&[0.2], &mut o).unwrap();
        if step.terminated || step.truncated {
            env.reset(None, &mut o);
            episodes += 1;
        }
    }
    let ns = t.elapsed().as_nanos() as f64 / n as f64;
    println!("quadrotor-lqr: {ns:.1} ns/step including resets ({episodes} episodes)");
    let t = std::time::Instant::now();
    for _ in 0..n {
        env.reset(None, &mut o);
    }
    let ns = t.elapsed().as_nanos() as f64 / n as f64;
    println!("quadrotor-lqr: {ns:.1} ns/reset");
}

#[test]
fn error_frame_observes_the_pose_relative_to_the_target() {
    let config = QuadrotorConfig {
        observation: ObservationFrame::Error,
        ..QuadrotorConfig::default()
    };
    let mut env = quad(config);
    let mut o = obs();
    let state = [0.5, 9.0, 0.1, 0.2, -0.3, 0.05, 1.0, 12.0, 0.25];
    env.set_state(&state, &mut o).unwrap();
    let expected = [-0.5, -3.0, -0.15, 0.2, -0.3, 0.05, 1.0, 12.0, 0.25];
    for (i, (got, want)) in o.iter().zip(expected).enumerate() {
        assert_eq!(*got, want as f32, "element {i}");
    }
    // The state itself (what `env trace` and the success test read) stays absolute.
    assert_eq!(env.state(), state.to_vec());
    let mut plain = Quadrotor::default();
    let mut p = obs();
    plain.set_state(&state, &mut p).unwrap();
    assert_eq!(p[1], 9.0);
}

#[test]
fn unknown_observation_frame_is_refused_by_name() {
    let table: toml::Table = toml::from_str("observation = \"relative\"").unwrap();
    let err = QuadrotorConfig::from_table(&table).unwrap_err().to_string();
    assert!(
        err.contains("observation") && err.contains("relative"),
        "{err}"
    );
}

#[test]
fn attitude_costs_charge_roll_and_roll_rate_after_the_step() {
    let mut env = quad(QuadrotorConfig {
        attitude_penalty: 1.0,
        angular_rate_penalty: 0.01,
        ..QuadrotorConfig::default()
    });
    // φ = 0.3 rad turning at 2 rad/s with no torque: after the step φ = 0.32, φ̇ = 2.
    let step = step_from(&mut env, [50.0, 10.0, 0.3, 0.0, 0.0, 2.0], &[0.0, 0.0]);
    let expected = -(0.5f64.powf(0.4)) - 0.25 - 0.32 * 0.32 - 0.01 * 4.0;
    assert!((step.reward - expected).abs() < 1e-12, "{}", step.reward);
    // A failure is −51 whatever the attitude; an arrival keeps its bonus minus the costs.
    let step = step_from(&mut env, [1.0, 10.0, 1.5, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert_eq!(step.reward, -51.0);
    let step = step_from(&mut env, [0.06, 10.08, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert!(step.info.success);
    assert!((step.reward - (50.0 - 0.001f64.powf(0.4))).abs() < 1e-12);
    let bad: toml::Table = toml::from_str("attitude_penalty = -1.0").unwrap();
    let err = QuadrotorConfig::from_table(&bad).unwrap_err().to_string();
    assert!(
        err.contains("attitude_penalty") && err.contains("-1"),
        "{err}"
    );
}

#[test]
fn box_error_frame_measures_the_position_error_in_box_half_widths() {
    let config = QuadrotorConfig {
        observation: ObservationFrame::BoxError,
        target_box_m: 0.1,
        ..QuadrotorConfig::default()
    };
    let mut env = quad(config);
    let mut o = obs();
    env.set_state(&[0.5, 9.0, 0.1, 0.2, -0.3, 0.05, 1.0, 12.0, 0.25], &mut o)
        .unwrap();
    assert_eq!(o[0], ((0.5f64 - 1.0) / 0.1) as f32);
    assert_eq!(o[1], ((9.0f64 - 12.0) / 0.1) as f32);
    assert_eq!(o[2], (0.1f64 - 0.25) as f32);
    assert_eq!(&o[3..], &[0.2, -0.3, 0.05, 1.0, 12.0, 0.25]);
}

#[test]
fn an_action_held_for_four_physics_steps_equals_four_single_steps_with_rewards_summed() {
    let start = [0.9, 9.5, 0.05, 0.3, 0.2, -0.1, 0.0, 10.0, 0.0];
    let action = [0.2f32, -0.1];
    let mut single = quad(QuadrotorConfig {
        observation: ObservationFrame::BoxError,
        ..Default::default()
    });
    let mut held = quad(QuadrotorConfig {
        observation: ObservationFrame::BoxError,
        action_repeat: 4,
        ..Default::default()
    });
    let (mut o1, mut o4) = (obs(), obs());
    single.set_state(&start, &mut o1).unwrap();
    held.set_state(&start, &mut o4).unwrap();
    let mut reward = 0.0;
    for _ in 0..4 {
        reward += single.step(&action, &mut o1).unwrap().reward;
    }
    let step = held.step(&action, &mut o4).unwrap();
    assert_eq!(held.state(), single.state(), "same physics");
    assert_eq!(o4, o1, "same observation");
    assert!(
        (step.reward - reward).abs() < 1e-12,
        "{} vs {reward}",
        step.reward
    );
    assert!(!step.terminated && !step.truncated);
}

#[test]
fn a_held_action_stops_at_the_terminal_state_and_at_the_step_limit() {
    // 0.05 m below the box edge, rising at 2 m/s: inside the box after 3 of the 8 steps.
    let mut env = quad(QuadrotorConfig {
        action_repeat: 8,
        ..Default::default()
    });
    let mut o = obs();
    env.set_state(&[0.0, 9.85, 0.0, 0.0, 2.0, 0.0, 0.0, 10.0, 0.0], &mut o)
        .unwrap();
    let step = env.step(&[0.0, 0.0], &mut o).unwrap();
    assert!(step.terminated && step.info.success, "{step:?}");
    let z = env.state()[1];
    assert!((9.9..9.93).contains(&z), "stopped on entering, z = {z}");

    // The limit counts physics steps: 10 of them end a held episode after 3 env steps.
    let mut env = quad(QuadrotorConfig {
        action_repeat: 4,
        max_steps: 10,
        ..Default::default()
    });
    env.set_state(&[3.0, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0], &mut o)
        .unwrap();
    let ends: Vec<bool> = (0..3)
        .map(|_| env.step(&[0.0, 0.0], &mut o).unwrap().truncated)
        .collect();
    assert_eq!(ends, [false, false, true]);
}

#[test]
fn an_action_repeat_beyond_the_step_limit_is_refused_by_name() {
    let err = Quadrotor::new(QuadrotorConfig {
        action_repeat: 0,
        ..Default::default()
    })
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("action_repeat") && err.contains("1..=500"),
        "{err}"
    );
}
