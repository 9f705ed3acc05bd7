//! The actors run the policy in nalgebra from broadcast weights; the learner trains it in tch.
//! Both must compute the same function, and a checkpoint must carry the same policy.

use shmrl_actor::{MlpPolicy, Policy};
use shmrl_learner::algorithms::build;
use shmrl_learner::checkpoint;
use shmrl_proto::config::AlgorithmConfig;
use tch::{Device, Kind, Tensor};

fn config(text: &str) -> AlgorithmConfig {
    toml::from_str(text).unwrap()
}

fn max_difference(
    algorithm: &dyn shmrl_learner::algorithms::Algorithm,
    policy: &mut MlpPolicy,
    obs_dim: usize,
    act_dim: usize,
) -> f32 {
    let batch = 64;
    tch::manual_seed(11);
    // Large inputs drive the hidden units well past zero and the tanh into saturation.
    let obs = Tensor::randn([batch as i64, obs_dim as i64], (Kind::Float, Device::Cpu)) * 5.0;
    let expected: Vec<f32> = Vec::try_from(algorithm.act(&obs).flatten(0, -1)).unwrap();
    let flat_obs: Vec<f32> = Vec::try_from(obs.flatten(0, -1)).unwrap();
    let mut actions = vec![0.0f32; batch * act_dim];
    policy.act(&flat_obs, batch, &mut actions);
    expected
        .iter()
        .zip(&actions)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
}

#[test]
fn nalgebra_forward_equals_tch_forward() {
    for (text, obs_dim, act_dim) in [
        (
            "name = \"td3\"\nactor_hidden = [128, 128]\nactor_output_init = 0.5",
            9,
            2,
        ),
        (
            "name = \"ddpg\"\nactor_hidden = [400, 300]\nactor_output_init = 0.5",
            17,
            6,
        ),
        (
            "name = \"ddpg\"\nactor_hidden = [128, 128, 256, 256, 512, 512, 512]",
            9,
            1,
        ),
    ] {
        let algorithm = build(&config(text), obs_dim, act_dim, Device::Cpu, 5);
        let sizes = algorithm.policy_layer_sizes();
        let mut policy = MlpPolicy::from_flat(&sizes, &algorithm.policy_flat(), true).unwrap();
        let diff = max_difference(algorithm.as_ref(), &mut policy, obs_dim, act_dim);
        assert!(diff < 1e-5, "{text}: max |tch − nalgebra| = {diff}");
    }
}

#[test]
fn checkpoint_policy_read_without_libtorch_matches() {
    let algorithm = build(
        &config("name = \"td3\"\nactor_hidden = [32, 16]\nactor_output_init = 0.5"),
        9,
        2,
        Device::Cpu,
        9,
    );
    let dir = std::env::temp_dir().join(format!("shmrl-parity-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let stem = dir.join("best");
    checkpoint::save(
        algorithm.as_ref(),
        &stem,
        &serde_json::json!({"updates": 0}),
    )
    .unwrap();
    let mut policy = MlpPolicy::from_checkpoint(&stem).unwrap();
    assert_eq!(policy.layer_sizes(), &[9, 32, 16, 2]);
    let diff = max_difference(algorithm.as_ref(), &mut policy, 9, 2);
    assert!(diff < 1e-5, "max |tch − checkpoint policy| = {diff}");
    let _ = std::fs::remove_dir_all(dir);
}
