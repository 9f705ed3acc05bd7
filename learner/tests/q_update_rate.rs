//! Updates per second of the DQN-family networks at the intersection's sizes (15 × 7
//! observations, 3 actions), batch 64, one libtorch thread as the experiments' learner runs.
//! A measurement, not a check: `cargo test --release -p shmrl-learner --test q_update_rate --
//! --ignored --nocapture`. Besides wall time it reports the rate per second of CPU time the
//! thread got, which is what an idle core would give when the machine is shared.

use shmrl_learner::algorithms::build;
use shmrl_learner::allocator::{self, MallocPolicy};
use shmrl_learner::batch::Batch;
use shmrl_learner::nets::set_precision;
use shmrl_proto::config::{AlgorithmConfig, Precision};
use std::time::Instant;
use tch::{Device, Kind, Tensor};

const OBS: i64 = 105;
/// The batch size: 64 (rl-agents' and the shipped experiments'), or `Q_UPDATE_BATCH`.
fn batch_size() -> i64 {
    std::env::var("Q_UPDATE_BATCH")
        .ok()
        .and_then(|b| b.parse().ok())
        .unwrap_or(64)
}

/// A batch of intersection-like rows: features in [−1, 1], presence 0 or 1 per vehicle.
fn batch() -> Batch {
    let batch = batch_size();
    let opts = (Kind::Float, Device::Cpu);
    let obs = |_| {
        let x = Tensor::rand([batch, 15, 7], opts) * 2.0 - 1.0;
        let present = Tensor::rand([batch, 15], opts).lt(0.6).to_kind(Kind::Float);
        x.select(2, 0).copy_(&present);
        x.view([batch, OBS])
    };
    let parts = [
        obs(0),
        Tensor::randint(3, [batch, 1], opts),
        Tensor::randn([batch, 1], opts),
        obs(1),
        Tensor::zeros([batch, 2], opts),
        Tensor::full([batch, 1], 0.99, opts), // discount γ^1
    ];
    let mut flat: Vec<f32> = Vec::try_from(Tensor::cat(&parts, 1).flatten(0, -1)).unwrap();
    flat.extend(std::iter::repeat_n(1.0, batch as usize));
    Batch::from_flat(&flat, batch as usize, OBS as usize, 1, Device::Cpu)
}

/// Seconds this thread has run on a CPU (the first field of `/proc/thread-self/schedstat`, in
/// ns); with one libtorch thread the ops run on the calling thread.
fn cpu_seconds() -> f64 {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").expect("schedstat");
    let ns: f64 = text.split_whitespace().next().unwrap().parse().unwrap();
    ns * 1e-9
}

#[test]
#[ignore]
fn q_update_rate_at_batch_64() {
    // Intra-op threads (default 1, the shipped setting): `Q_UPDATE_THREADS=2` measures both
    // cores doing the math.
    let threads: i32 = std::env::var("Q_UPDATE_THREADS")
        .ok()
        .and_then(|t| t.parse().ok())
        .unwrap_or(1);
    // The learner's malloc setting, or glibc's with `Q_UPDATE_MALLOC=default`.
    let malloc: MallocPolicy = std::env::var("Q_UPDATE_MALLOC")
        .unwrap_or_else(|_| "keep".into())
        .parse()
        .unwrap();
    allocator::apply(malloc);
    eprintln!("malloc: {malloc:?}");
    tch::set_num_threads(threads);
    eprintln!("libtorch intra-op threads: {threads}");
    let b = batch();
    eprintln!("batch size: {}", batch_size());
    // `Q_UPDATE_PRECISION=bf16` (or auto) measures the products in bf16, as `learner.precision`.
    let precision = match std::env::var("Q_UPDATE_PRECISION").as_deref() {
        Ok("bf16") => Precision::Bf16,
        Ok("auto") => Precision::Auto,
        _ => Precision::Fp32,
    };
    set_precision(precision);
    eprintln!("precision: {:?}", shmrl_learner::nets::precision());
    for (label, text) in [
        (
            "mlp 1024-512",
            "name = \"double-dqn\"\nnetwork = \"mlp\"\nhidden = [1024, 512]",
        ),
        (
            "ego-attention 64-64 / 2 heads / 64-64",
            "name = \"double-dqn\"\nnetwork = \"ego-attention\"\nhidden = [64, 64]",
        ),
        (
            "ego-attention 128-128 / 4 heads / 128-128",
            "name = \"double-dqn\"\nnetwork = \"ego-attention\"\nhidden = [128, 128]\n\
             attention_embedding = [128, 128]\nattention_heads = 4",
        ),
    ] {
        // `Q_UPDATE_ONLY=ego` measures only the networks whose label contains it (for a profiler).
        if let Ok(only) = std::env::var("Q_UPDATE_ONLY") {
            if !label.contains(only.as_str()) {
                continue;
            }
        }
        let config: AlgorithmConfig = toml::from_str(text).unwrap();
        let mut algorithm = build(&config, OBS as usize, 3, Device::Cpu, 1);
        for _ in 0..10 {
            algorithm.update(&b);
        }
        let n: usize = std::env::var("Q_UPDATE_COUNT")
            .ok()
            .and_then(|n| n.parse().ok())
            .unwrap_or(200);
        let (start, cpu_start) = (Instant::now(), cpu_seconds());
        for _ in 0..n {
            algorithm.update(&b);
        }
        let wall = start.elapsed().as_secs_f64();
        let cpu = cpu_seconds() - cpu_start;
        eprintln!(
            "{label}: {:.0} updates per CPU second ({:.2} ms of CPU each), {:.0} per wall \
             second; {} parameters",
            n as f64 / cpu,
            1e3 * cpu / n as f64,
            n as f64 / wall,
            algorithm.policy_flat().len()
        );
    }
}
