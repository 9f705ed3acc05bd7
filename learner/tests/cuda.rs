//! The learner on a CUDA device computes what it computes on the CPU. Ignored here (this
//! project's machines have no GPU); `deploy/gpu-check` runs it on one:
//! `cargo test --release -p shmrl-learner --test cuda -- --ignored --nocapture`.

use rand::{Rng, SeedableRng};
use shmrl_learner::algorithms::{self, Algorithm};
use shmrl_learner::batch::Batch;
use shmrl_learner::device;
use shmrl_proto::config::AlgorithmConfig;
use shmrl_proto::wire::{RowLayout, Transition};
use tch::{Device, Kind};

fn random_flat(rows: usize, obs: usize, act: usize, seed: u64) -> Vec<f32> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let layout = RowLayout::new(obs, act);
    let mut flat = Vec::new();
    for _ in 0..rows {
        let o: Vec<f32> = (0..obs).map(|_| rng.gen_range(-2.0f32..2.0)).collect();
        let a: Vec<f32> = (0..act).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
        let n: Vec<f32> = (0..obs).map(|_| rng.gen_range(-2.0f32..2.0)).collect();
        let t = Transition {
            obs: &o,
            action: &a,
            reward: rng.gen_range(-1.0f32..1.0),
            next_obs: &n,
            terminated: rng.gen_bool(0.05),
            truncated: false,
            discount: 0.99,
        };
        layout.push(&t, &mut flat);
    }
    flat.extend(std::iter::repeat_n(1.0f32, rows));
    flat
}

/// DDPG has no noise in its update, so from the same weights and batches the two devices must
/// stay together up to float reassociation (cuBLAS sums in another order; TF32 is off).
#[test]
#[ignore]
fn ddpg_updates_on_cuda_follow_the_cpu() {
    let cuda = device::resolve("cuda").expect("a CUDA device (deploy/gpu-check runs this)");
    let config: AlgorithmConfig = serde_json::from_value(serde_json::json!({
        "name": "ddpg",
        "actor_hidden": [256, 256],
        "critic": { "kind": "concat", "hidden": [256, 256] },
        "actor_lr": 1e-3,
        "critic_lr": 1e-3,
        "gamma": 0.99,
        "tau": 0.005,
    }))
    .unwrap();
    let (obs, act, rows) = (17, 6, 256);
    let mut on_cpu = algorithms::build(&config, obs, act, Device::Cpu, 7);
    let mut on_cuda = algorithms::build(&config, obs, act, cuda, 7);
    copy_weights(on_cpu.as_ref(), on_cuda.as_mut());
    for step in 0..20u64 {
        let flat = random_flat(rows, obs, act, step);
        let cpu_out = on_cpu.update(&Batch::from_flat(&flat, rows, obs, act, Device::Cpu));
        let cuda_out = on_cuda.update(&Batch::from_flat(&flat, rows, obs, act, cuda));
        let (a, b) = (
            cpu_out.metric("losses/qf1_loss").unwrap(),
            cuda_out.metric("losses/qf1_loss").unwrap(),
        );
        assert!(
            (a - b).abs() <= 1e-3 * a.abs().max(1.0),
            "update {step}: critic loss {a} vs {b}"
        );
    }
    let cuda_stores = on_cuda.var_stores();
    for (name, cpu_vs) in on_cpu.var_stores() {
        let cuda_vs = &cuda_stores.iter().find(|(n, _)| *n == name).unwrap().1;
        let cuda_vars = cuda_vs.variables();
        for (var, t) in cpu_vs.variables() {
            let other = cuda_vars[&var].to_device(Device::Cpu);
            let diff = (&t - &other).abs().max().double_value(&[]);
            assert!(
                diff < 1e-4,
                "{name}.{var}: CPU and CUDA weights differ by {diff}"
            );
        }
    }
    println!("DDPG [256, 256]: 20 updates on CUDA within 1e-4 of the CPU's");
}

fn copy_weights(from: &dyn Algorithm, to: &mut dyn Algorithm) {
    let sources = from.var_stores();
    for (name, vs) in to.var_stores_mut() {
        let source = &sources.iter().find(|(n, _)| *n == name).unwrap().1;
        let source_vars = source.variables();
        tch::no_grad(|| {
            for (var, mut t) in vs.variables() {
                t.copy_(&source_vars[&var].to_device(t.device()).to_kind(Kind::Float));
            }
        });
    }
}
