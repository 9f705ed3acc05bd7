//! The actors run the policy in nalgebra from broadcast weights; the learner trains it in tch.
//! Both must compute the same function, and a checkpoint must carry the same policy.

use shmrl_learner::algorithms::build;
use shmrl_learner::algorithms::q_learning::QNets;
use shmrl_learner::checkpoint;
use shmrl_policy::{MlpPolicy, Policy, QPolicy};
use shmrl_proto::config::{AlgorithmConfig, QNetworkKind};
use shmrl_proto::layout::{PolicyLayout, QNetworkLayout};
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
    // The generic loader reads the same actor (its JSON records a tanh-MLP layout).
    let mut loaded = shmrl_policy::load_checkpoint(&stem).unwrap();
    let obs = vec![0.3f32; 9 * 4];
    let (mut a, mut b) = (vec![0.0f32; 8], vec![0.0f32; 8]);
    policy.act(&obs, 4, &mut a);
    loaded.act(&obs, 4, &mut b);
    assert_eq!(a, b);
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn a_checkpoint_with_an_averaged_actor_serves_the_average_to_shmrl_eval() {
    let mut algorithm = build(
        &config("name = \"td3\"\nactor_hidden = [16]\nactor_average_tau = 0.5\npolicy_delay = 1"),
        5,
        2,
        Device::Cpu,
        4,
    );
    let batch = shmrl_learner::batch::Batch {
        obs: Tensor::randn([32, 5], (Kind::Float, Device::Cpu)),
        actions: Tensor::rand([32, 2], (Kind::Float, Device::Cpu)) * 2.0 - 1.0,
        rewards: Tensor::randn([32], (Kind::Float, Device::Cpu)),
        next_obs: Tensor::randn([32, 5], (Kind::Float, Device::Cpu)),
        terminated: Tensor::zeros([32], (Kind::Float, Device::Cpu)),
        truncated: Tensor::zeros([32], (Kind::Float, Device::Cpu)),
        discount: Tensor::full([32], 0.99, (Kind::Float, Device::Cpu)),
        weights: Tensor::ones([32], (Kind::Float, Device::Cpu)),
        demonstrations: 0,
    };
    for _ in 0..3 {
        algorithm.update(&batch);
    }
    let (online, averaged) = (algorithm.policy_flat(), algorithm.evaluated_policy_flat());
    assert_ne!(online, averaged);
    let dir = std::env::temp_dir().join(format!("shmrl-average-{}", std::process::id()));
    let stem = dir.join("last");
    checkpoint::save(algorithm.as_ref(), &stem, &serde_json::Value::Null).unwrap();
    let mut loaded = shmrl_policy::load_checkpoint(&stem).unwrap();
    let sizes = [5, 16, 2];
    let mut expected = MlpPolicy::from_flat(&sizes, &averaged, true).unwrap();
    let mut not_expected = MlpPolicy::from_flat(&sizes, &online, true).unwrap();
    let obs: Vec<f32> = (0..5 * 8).map(|i| (i as f32 * 0.37).sin() * 2.0).collect();
    let (mut a, mut b, mut c) = (vec![0.0f32; 16], vec![0.0f32; 16], vec![0.0f32; 16]);
    loaded.act(&obs, 8, &mut a);
    expected.act(&obs, 8, &mut b);
    not_expected.act(&obs, 8, &mut c);
    assert_eq!(a, b, "shmrl eval reads actor_average");
    assert_ne!(a, c);
    let _ = std::fs::remove_dir_all(dir);
}

fn q_layout(config: &AlgorithmConfig, obs_dim: usize, actions: usize) -> QNetworkLayout {
    match PolicyLayout::for_algorithm(config, obs_dim, actions).unwrap() {
        PolicyLayout::QNetwork(q) => q,
        other => panic!("not a Q-network: {other:?}"),
    }
}

/// Moves every batch-norm parameter and running statistic well away from its initial value:
/// train-mode passes first (as training does), then random γ, β, mean and variance.
fn perturb_batch_norm(nets: &QNets, obs_dim: usize) {
    tch::no_grad(|| {
        for _ in 0..5 {
            let obs = Tensor::randn([32, obs_dim as i64], (Kind::Float, Device::Cpu)) * 2.0 + 0.5;
            let _ = nets.online.forward_t(&obs, true);
        }
        for (name, mut t) in nets.online_vs.variables() {
            let noise = t.randn_like();
            if name.ends_with("running_var") {
                t.copy_(&(noise.abs() * 1.5 + 0.2));
            } else if name.ends_with("running_mean") {
                t += noise * 0.5;
            } else if name.starts_with("bn") && name.ends_with("weight") {
                t.copy_(&(noise * 0.3 + 1.0));
            } else if name.starts_with("bn") && name.ends_with("bias") {
                t.copy_(&(noise * 0.2));
            }
        }
    });
}

#[test]
fn q_network_forward_in_rust_equals_tch_for_mlp_dueling_and_cnn() {
    tch::manual_seed(3);
    for (text, obs_dim, actions) in [
        ("name = \"dqn\"", 105, 3),
        ("name = \"dueling-dqn\"\nhidden = [64, 32]", 17, 5),
        ("name = \"dueling-dqn\"\nhidden = []", 4, 2),
        ("name = \"qr-dqn\"\nhidden = [32]\nquantiles = 8", 9, 3),
        // The tutorial's CNN at full size: 3 blocks of 32-64-64 over 15×7, then 1024-512.
        ("name = \"double-dqn\"\nnetwork = \"cnn\"", 105, 5),
        ("name = \"dueling-dqn\"\nnetwork = \"cnn\"\ncnn_channels = [8, 16]\nhidden = [32]\nobs_shape = [6, 5]", 30, 4),
    ] {
        let config = config(text);
        let layout = q_layout(&config, obs_dim, actions);
        let nets = QNets::new(config.q_learning().unwrap(), &layout, Device::Cpu);
        if layout.conv.is_some() {
            perturb_batch_norm(&nets, obs_dim);
        }
        let batch = 64;
        let obs = Tensor::randn([batch, obs_dim as i64], (Kind::Float, Device::Cpu)) * 3.0;
        let expected: Vec<f32> = Vec::try_from(nets.q_values(&obs).flatten(0, -1)).unwrap();
        let flat_obs: Vec<f32> = Vec::try_from(obs.flatten(0, -1)).unwrap();
        let mut policy = QPolicy::from_flat(&layout, &nets.policy_flat()).unwrap();
        let mut q = vec![0.0f32; batch as usize * actions];
        policy.q_values(&flat_obs, batch as usize, &mut q);
        let diff = expected
            .iter()
            .zip(&q)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        let scale = expected.iter().map(|v| v.abs()).fold(0.0, f32::max);
        assert!(scale > 1e-2, "{text}: Q-values are not trivially zero ({scale})");
        assert!(diff < 1e-4, "{text}: max |tch − Rust| Q = {diff} (max |Q| {scale})");
        let greedy: Vec<f32> = Vec::try_from(nets.greedy(&obs).flatten(0, -1)).unwrap();
        let mut actions_out = vec![0.0f32; batch as usize];
        policy.act(&flat_obs, batch as usize, &mut actions_out);
        assert_eq!(greedy, actions_out, "{text}: greedy actions");
    }
}

/// `batch` observations of `rows × cols` in [−1, 1] whose presence column is 1 with
/// probability 0.6 and 0 otherwise (the ego's too: it is attended whatever its presence).
fn vehicle_rows(batch: i64, rows: i64, cols: i64, presence: i64) -> Tensor {
    let opts = (Kind::Float, Device::Cpu);
    let obs = Tensor::rand([batch, rows, cols], opts) * 2.0 - 1.0;
    let present = Tensor::rand([batch, rows], opts)
        .lt(0.6)
        .to_kind(Kind::Float);
    obs.select(2, presence).copy_(&present);
    obs.view([batch, rows * cols])
}

fn q_difference(expected: &[f32], got: &[f32]) -> f32 {
    expected
        .iter()
        .zip(got)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
}

#[test]
fn ego_attention_forward_in_rust_equals_tch() {
    tch::manual_seed(5);
    for (text, rows, cols, presence, actions) in [
        // rl-agents' ego_attention_2h over the intersection's 15 × 7 observation.
        ("name = \"double-dqn\"\nnetwork = \"ego-attention\"\nhidden = [64, 64]", 15, 7, 0, 3),
        (
            "name = \"dueling-dqn\"\nnetwork = \"ego-attention\"\nattention_embedding = [16, 32, 8]\n\
             attention_heads = 4\nhidden = [16]\nobs_shape = [5, 4]\nattention_presence_column = 2",
            5,
            4,
            2,
            4,
        ),
        (
            "name = \"dqn\"\nnetwork = \"ego-attention\"\nattention_embedding = [12]\n\
             attention_heads = 1\nhidden = []\nobs_shape = [3, 7]",
            3,
            7,
            0,
            5,
        ),
        // QR-DQN's 32 quantiles per action over intersection-best's 15 × 10 observation.
        (
            "name = \"qr-dqn\"\nnetwork = \"ego-attention\"\nhidden = [64, 64]\nobs_shape = [15, 10]",
            15,
            10,
            0,
            3,
        ),
        // Every row embedded with the ego's row after it.
        (
            "name = \"double-dqn\"\nnetwork = \"ego-attention\"\nhidden = [64, 64]\n\
             obs_shape = [15, 10]\nattention_ego_in_rows = true",
            15,
            10,
            0,
            3,
        ),
    ] {
        let config = config(text);
        let obs_dim = rows * cols;
        let layout = q_layout(&config, obs_dim as usize, actions);
        assert!(layout.attention.is_some(), "{text}");
        let nets = QNets::new(config.q_learning().unwrap(), &layout, Device::Cpu);
        // Larger weights than the initial ones sharpen the softmax, so the attention weights
        // (and the masking) matter to the Q-values.
        tch::no_grad(|| {
            for (_, mut t) in nets.online_vs.variables() {
                t *= 2.0;
            }
        });
        let batch = 64;
        let obs = vehicle_rows(batch, rows, cols, presence);
        let expected: Vec<f32> = Vec::try_from(nets.q_values(&obs).flatten(0, -1)).unwrap();
        let flat_obs: Vec<f32> = Vec::try_from(obs.flatten(0, -1)).unwrap();
        let mut policy = QPolicy::from_flat(&layout, &nets.policy_flat()).unwrap();
        let mut q = vec![0.0f32; batch as usize * actions];
        policy.q_values(&flat_obs, batch as usize, &mut q);
        let diff = q_difference(&expected, &q);
        let scale = expected.iter().map(|v| v.abs()).fold(0.0, f32::max);
        assert!(scale > 1e-2, "{text}: Q-values are not trivially zero ({scale})");
        assert!(diff < 1e-5, "{text}: max |tch − Rust| Q = {diff} (max |Q| {scale})");
        let greedy: Vec<f32> = Vec::try_from(nets.greedy(&obs).flatten(0, -1)).unwrap();
        let mut actions_out = vec![0.0f32; batch as usize];
        policy.act(&flat_obs, batch as usize, &mut actions_out);
        assert_eq!(greedy, actions_out, "{text}: greedy actions");

        // tch ignores the absent rows' features too: overwrite them (not the ego's) with junk.
        let view = obs.view([batch, rows, cols]);
        let absent = view.select(2, presence).lt(0.5);
        let _ = absent.narrow(1, 0, 1).fill_(0);
        let junk = Tensor::randn([batch, rows, cols], (Kind::Float, Device::Cpu)) * 50.0;
        let _ = junk.select(2, presence).fill_(0.0);
        let scrambled = view.where_self(&absent.unsqueeze(-1).logical_not(), &junk);
        assert!(
            f64::try_from(absent.sum(Kind::Float)).unwrap() > 10.0,
            "{text}: some rows absent"
        );
        let after: Vec<f32> =
            Vec::try_from(nets.q_values(&scrambled.view([batch, obs_dim])).flatten(0, -1)).unwrap();
        let moved = q_difference(&expected, &after);
        assert!(moved < 1e-6, "{text}: absent rows moved Q by {moved}");
    }
}

#[test]
fn ego_attention_trains_with_finite_gradients_when_rows_are_absent() {
    // −∞ scores feed the softmax; its backward must not turn them into NaN gradients.
    let config = config("name = \"double-dqn\"\nnetwork = \"ego-attention\"\nhidden = [64, 64]");
    let layout = q_layout(&config, 105, 3);
    let nets = QNets::new(config.q_learning().unwrap(), &layout, Device::Cpu);
    tch::manual_seed(8);
    let obs = vehicle_rows(32, 15, 7, 0);
    let loss = nets.online.forward_t(&obs, true).square().sum(Kind::Float);
    loss.backward();
    for (name, t) in nets.online_vs.variables() {
        let grad = t.grad();
        assert!(grad.defined(), "{name} has a gradient");
        let finite = bool::try_from(grad.isfinite().all()).unwrap();
        assert!(finite, "{name}: non-finite gradient");
        let norm = f64::try_from(grad.norm()).unwrap();
        assert!(norm > 0.0, "{name}: zero gradient");
    }
}

#[test]
fn q_checkpoint_policy_read_without_libtorch_matches() {
    for text in [
        "name = \"dueling-dqn\"\nnetwork = \"cnn\"\ncnn_channels = [4, 8]\nhidden = [16]",
        "name = \"double-dqn\"\nnetwork = \"ego-attention\"\nhidden = [64, 64]",
    ] {
        q_checkpoint_round_trip(&config(text));
    }
}

fn q_checkpoint_round_trip(config: &AlgorithmConfig) {
    let mut algorithm = build(config, 105, 5, Device::Cpu, 4);
    for _ in 0..4 {
        let opts = (Kind::Float, Device::Cpu);
        let obs = Tensor::randn([32, 105], opts);
        let flat = [
            obs.shallow_clone(),
            Tensor::randint(5, [32, 1], opts),
            Tensor::randn([32, 1], opts),
            Tensor::randn([32, 105], opts),
            Tensor::zeros([32, 2], opts),
            Tensor::full([32, 1], 0.99, opts),
        ];
        let rows: Vec<f32> = Vec::try_from(Tensor::cat(&flat, 1).flatten(0, -1)).unwrap();
        let mut with_weights = rows;
        with_weights.extend(std::iter::repeat_n(1.0, 32));
        let batch = shmrl_learner::batch::Batch::from_flat(&with_weights, 32, 105, 1, Device::Cpu);
        algorithm.update(&batch);
    }
    let dir = std::env::temp_dir().join(format!(
        "shmrl-q-parity-{:?}-{}",
        config.q_learning().unwrap().network,
        std::process::id()
    ));
    std::fs::create_dir_all(&dir).unwrap();
    let stem = dir.join("best");
    checkpoint::save(algorithm.as_ref(), &stem, &serde_json::json!({})).unwrap();
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(stem.with_extension("json")).unwrap())
            .unwrap();
    let names: Vec<&str> = meta["tensors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    if config.q_learning().unwrap().network == QNetworkKind::EgoAttention {
        for name in [
            "q.embedding.l1.bias",
            "q.attention.query.weight",
            "q.attention.output.weight",
            "q_target.attention.value.weight",
            "q.l1.weight",
            "q.out.bias",
        ] {
            assert!(names.contains(&name), "{name} in {names:?}");
        }
        assert!(
            !names.contains(&"q.attention.key.bias"),
            "projections have no bias"
        );
    }
    let policy = QPolicy::from_checkpoint(&stem).unwrap();
    assert_eq!(
        PolicyLayout::QNetwork(policy.layout().clone()),
        algorithm.policy_layout()
    );
    let mut loaded = shmrl_policy::load_checkpoint(&stem).unwrap();
    tch::manual_seed(12);
    let obs = Tensor::randn([64, 105], (Kind::Float, Device::Cpu)) * 2.0;
    let expected: Vec<f32> = Vec::try_from(algorithm.act(&obs).flatten(0, -1)).unwrap();
    let flat_obs: Vec<f32> = Vec::try_from(obs.flatten(0, -1)).unwrap();
    let mut actions = vec![0.0f32; 64];
    loaded.act(&flat_obs, 64, &mut actions);
    assert_eq!(expected, actions);
    let _ = std::fs::remove_dir_all(dir);
}
