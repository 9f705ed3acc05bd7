//! DDPG / TD3 updates per second of shmrl's learner (tch), for `deploy/bench learner`.
//!
//! Builds the algorithm exactly as the learner does (`algorithms::build` from an
//! `AlgorithmConfig`), pre-generates random batches through `Batch::from_flat`, runs untimed
//! warm-up updates, then times `Algorithm::update` (metrics and |TD| read-back included) on one
//! intra-op thread for at least `--seconds`. One JSON object goes to stdout; the PyTorch side is
//! deploy/benchmarks/torch_updates.py with the same arguments.

use anyhow::{anyhow, bail, Context, Result};
use clap::Parser;
use rand::{Rng, SeedableRng};
use shmrl_learner::algorithms;
use shmrl_learner::allocator::{self, MallocPolicy};
use shmrl_learner::backprop;
use shmrl_learner::batch::Batch;
use shmrl_learner::checkpoint;
use shmrl_learner::denormals::{self, DenormalMode};
use shmrl_learner::nets;
use shmrl_proto::config::{AlgorithmConfig, Fp32Matmul, Precision};
use shmrl_proto::wire::{RowLayout, Transition};
use std::time::Instant;

#[derive(Parser)]
#[command(about = "Times DDPG / TD3 updates of the shmrl learner on random batches")]
struct Cli {
    /// "ddpg" or "td3".
    #[arg(long)]
    algo: String,
    #[arg(long)]
    obs: usize,
    #[arg(long)]
    act: usize,
    /// Hidden sizes of the actor and of the (concat) critic, comma-separated.
    #[arg(long, default_value = "256,256")]
    hidden: String,
    #[arg(long, default_value_t = 256)]
    batch: usize,
    /// Pre-generated batches, used in turn.
    #[arg(long, default_value_t = 16)]
    batches: usize,
    /// Untimed updates first.
    #[arg(long, default_value_t = 50)]
    warmup: usize,
    /// Timed for at least this long.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// libtorch intra-op threads.
    #[arg(long, default_value_t = 1)]
    threads: i32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// "keep" (the learner's setting: freed memory stays for reuse) or "default" (glibc's).
    #[arg(long, default_value = "keep")]
    malloc: MallocPolicy,
    /// "flush" (the learner's setting: denormal floats are zero) or "keep" (IEEE's).
    #[arg(long, default_value = "flush")]
    denormals: DenormalMode,
    /// TD3: step the two critics at once on two threads (`learner.parallel_critics`).
    #[arg(long)]
    parallel_critics: bool,
    /// "fp32" or "bf16" (`learner.precision`).
    #[arg(long, default_value = "fp32")]
    precision: String,
    /// A run's checkpoint stem (`runs/<id>/checkpoints/last`): start from its weights and
    /// optimiser state — the nets and Adam moments of a long run — instead of fresh nets.
    /// Its shapes must be those of --algo, --obs, --act and --hidden.
    #[arg(long)]
    checkpoint: Option<std::path::PathBuf>,
    /// "hand" (the learner's: the MLPs' backward written out where it applies) or
    /// "autograd" (libtorch's autograd everywhere).
    #[arg(long, default_value = "hand")]
    backward: String,
    /// "auto" (the learner's default), "blas" or "onednn" (`learner.fp32_matmul`).
    #[arg(long, default_value = "auto")]
    fp32_matmul: String,
    /// "cpu", "cuda" or "cuda:N" (`learner.device`).
    #[arg(long, default_value = "cpu")]
    device: String,
}

/// CPU time of this process, in seconds.
fn process_cpu_seconds() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into the pointer it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// The share of all Adam moment elements that are denormal (nonzero, below f32's smallest
/// normal): what flushing saves grows with it.
fn denormal_moment_share(algo: &dyn algorithms::Algorithm) -> f64 {
    let (mut denormal, mut total) = (0.0, 0.0);
    for (_, adam) in algo.optimizers() {
        for (_, t) in adam.state() {
            // by the bits: with denormals flushed, float compares would read them as zero
            let values = Vec::<f32>::try_from(&t.flatten(0, -1)).expect("f32 moments");
            denormal += values
                .iter()
                .filter(|v| {
                    let magnitude = v.to_bits() & 0x7fff_ffff;
                    magnitude != 0 && magnitude < 0x0080_0000
                })
                .count() as f64;
            total += values.len() as f64;
        }
    }
    if total > 0.0 {
        denormal / total
    } else {
        0.0
    }
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    allocator::apply(cli.malloc);
    denormals::apply(cli.denormals);
    if cli.batch == 0 || cli.batches == 0 || cli.obs == 0 || cli.act == 0 {
        bail!("--batch, --batches, --obs and --act must be ≥ 1");
    }
    let hidden: Vec<usize> = cli
        .hidden
        .split(',')
        .map(|h| h.trim().parse::<usize>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--hidden {:?}: expected sizes like 256,256", cli.hidden))?;
    let config_json = match cli.algo.as_str() {
        "ddpg" | "td3" => serde_json::json!({
            "name": cli.algo,
            "actor_hidden": hidden,
            "critic": { "kind": "concat", "hidden": hidden },
            "actor_lr": 1e-3,
            "critic_lr": 1e-3,
            "gamma": 0.99,
            "tau": 0.005,
        }),
        other => bail!("--algo {other:?}: expected \"ddpg\" or \"td3\""),
    };
    let config: AlgorithmConfig =
        serde_json::from_value(config_json).context("building the algorithm config")?;

    let precision: Precision =
        serde_json::from_value(serde_json::json!(cli.precision)).map_err(|_| {
            anyhow!(
                "--precision {:?}: expected \"fp32\" or \"bf16\"",
                cli.precision
            )
        })?;
    let fp32_matmul: Fp32Matmul = serde_json::from_value(serde_json::json!(cli.fp32_matmul))
        .map_err(|_| {
            anyhow!(
                "--fp32-matmul {:?}: expected \"auto\", \"blas\" or \"onednn\"",
                cli.fp32_matmul
            )
        })?;
    let device = shmrl_learner::device::resolve(&cli.device)?;
    let backward = match cli.backward.as_str() {
        "hand" => backprop::Backward::HandWritten,
        "autograd" => backprop::Backward::Autograd,
        other => bail!("--backward {other:?}: expected \"hand\" or \"autograd\""),
    };

    tch::set_num_threads(cli.threads);
    tch::set_num_interop_threads(1);
    nets::set_precision(precision);
    backprop::set_backward(backward);
    nets::set_fp32_matmul(fp32_matmul);
    let mut algo = algorithms::build(&config, cli.obs, cli.act, device, cli.seed);
    algo.set_parallel_critics(cli.parallel_critics);
    if let Some(stem) = &cli.checkpoint {
        checkpoint::load_training_state(algo.as_mut(), stem)?;
    }

    // Random batches: obs/next_obs ~ U(−2, 2), actions ~ U(−1, 1), rewards ~ U(−1, 1),
    // terminated with probability 0.02, discount 0.99, IS weights 1.
    let mut rng = rand::rngs::StdRng::seed_from_u64(cli.seed + 1);
    let layout = RowLayout::new(cli.obs, cli.act);
    let batches: Vec<Batch> = (0..cli.batches)
        .map(|_| {
            let mut flat = Vec::with_capacity(cli.batch * (layout.row_len() + 1));
            for _ in 0..cli.batch {
                let obs: Vec<f32> = (0..cli.obs).map(|_| rng.gen_range(-2.0f32..2.0)).collect();
                let action: Vec<f32> = (0..cli.act).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
                let reward = rng.gen_range(-1.0f32..1.0);
                let next_obs: Vec<f32> =
                    (0..cli.obs).map(|_| rng.gen_range(-2.0f32..2.0)).collect();
                let t = Transition {
                    obs: &obs,
                    action: &action,
                    reward,
                    next_obs: &next_obs,
                    terminated: rng.gen_bool(0.02),
                    truncated: false,
                    discount: 0.99,
                };
                layout.push(&t, &mut flat);
            }
            flat.extend(std::iter::repeat_n(1.0f32, cli.batch));
            Batch::from_flat(&flat, cli.batch, cli.obs, cli.act, device)
        })
        .collect();

    let before = denormal_moment_share(algo.as_ref());
    for i in 0..cli.warmup {
        algo.update(&batches[i % batches.len()]);
    }
    // CUDA runs asynchronously; every timed update reads its |TD| back, which synchronises.
    let mut updates = 0usize;
    let cpu0 = process_cpu_seconds();
    let t0 = Instant::now();
    loop {
        let out = algo.update(&batches[updates % batches.len()]);
        std::hint::black_box(&out);
        updates += 1;
        if updates >= 10 && t0.elapsed().as_secs_f64() >= cli.seconds {
            break;
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    let cpu = process_cpu_seconds() - cpu0;
    let denormal_share = (before, denormal_moment_share(algo.as_ref()));
    let report = serde_json::json!({
        "impl": "tch 0.24 (libtorch 2.11.0)",
        "algo": cli.algo,
        "obs": cli.obs,
        "act": cli.act,
        "hidden": hidden,
        "batch": cli.batch,
        "threads": tch::get_num_threads(),
        "malloc": format!("{:?}", cli.malloc).to_lowercase(),
        "denormals": format!("{:?}", cli.denormals).to_lowercase(),
        "parallel_critics": cli.parallel_critics,
        "checkpoint": cli.checkpoint.as_ref().map(|p| p.display().to_string()),
        "denormal_moments_before": denormal_share.0,
        "denormal_moments_after": denormal_share.1,
        "precision": cli.precision,
        "cpu_multiplies_bf16": shmrl_proto::process::cpu_multiplies_bf16(),
        "backward": cli.backward,
        "fp32_matmul": cli.fp32_matmul,
        "fp32_onednn_min_width": nets::onednn_min_width(),
        "device": cli.device,
        "updates": updates,
        "seconds": wall,
        "cpu_seconds": cpu,
        "updates_per_s": updates as f64 / wall,
        "updates_per_cpu_s": if cpu > 0.0 { Some(updates as f64 / cpu) } else { None },
    });
    println!("{report}");
    Ok(())
}
