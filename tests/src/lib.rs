//! Helpers of the cross-process tests: find the release binaries, run the launcher, read JSON.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// A release binary; the tests start real processes, so they need `cargo build --release --bins`
/// first (deploy/test does it).
pub fn binary(name: &str) -> PathBuf {
    let path = root().join("target").join("release").join(name);
    assert!(
        path.exists(),
        "{} missing: run `cargo build --release --bins` (deploy/test does) before the tests",
        path.display()
    );
    path
}

/// A fresh scratch folder under target/ (kept after the test for inspection).
pub fn scratch(name: &str) -> PathBuf {
    let dir = root().join("target").join("test-runs").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

pub fn shmrl(args: &[&str]) -> Output {
    Command::new(binary("shmrl"))
        .args(args)
        .current_dir(root())
        .output()
        .expect("start shmrl")
}

pub fn read_json(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

/// Runs a topology to the end and returns (summary, run folder).
pub fn run_topology(name: &str, topology: &str, extra: &[&str]) -> (Value, PathBuf) {
    let dir = scratch(name);
    let runs = dir.join("runs");
    let runs_s = runs.display().to_string();
    let mut args = vec![
        "run",
        topology,
        "--runs-dir",
        &runs_s,
        "--run-id",
        name,
        "--quiet",
        "--no-plots",
    ];
    args.extend_from_slice(extra);
    let out = shmrl(&args);
    let run_dir = runs.join(name);
    assert!(
        out.status.success(),
        "shmrl run failed ({}):\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (read_json(&run_dir.join("summary.json")), run_dir)
}

pub fn u(v: &Value, key: &str) -> u64 {
    v[key]
        .as_u64()
        .unwrap_or_else(|| panic!("{key} missing in {v}"))
}

/// The project venv's python, checked to import `imports` (from a folder outside the sources,
/// so an installed package is what is imported); `installs` says what `deploy/setup` puts there,
/// for the failure message.
pub fn venv_python(imports: &str, installs: &str) -> PathBuf {
    let python = root().join(".venv").join("bin").join("python");
    assert!(
        python.exists(),
        "{} missing: run deploy/setup (it creates .venv and {installs})",
        python.display()
    );
    let out = Command::new(&python)
        .args(["-c", &format!("import {imports}")])
        .current_dir(std::env::temp_dir())
        .output()
        .expect("start the venv's python");
    assert!(
        out.status.success(),
        "{imports} not importable from {}: run deploy/setup (it {installs})\n{}",
        python.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    python
}

/// The success rate of a fixed policy (`random`, `zero`, …) on 200 quadrotor episodes.
fn rollout_success(policy: &str, extra: &[&str]) -> f64 {
    let mut args = vec!["env", "rollout", "--env", "quadrotor", "--policy", policy];
    args.extend_from_slice(&["--episodes", "200", "--seed", "0"]);
    args.extend_from_slice(extra);
    let out = shmrl(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    v["success_rate"].as_f64().unwrap()
}

/// The random and zero policies' success rates on the env of tests/topologies/learn.toml (and
/// learn-two-hosts.toml), measured now; both must stay below 0.2 for the learning checks to
/// mean anything.
pub fn learn_baselines() -> (f64, f64) {
    let env = [
        "target_box_m=0.3",
        "reward=arrival",
        "observation=box-error",
        "action_repeat=4",
        "attitude_penalty=1.0",
        "angular_rate_penalty=0.01",
    ];
    let env_args: Vec<&str> = env.iter().flat_map(|kv| ["--set", *kv]).collect();
    let random = rollout_success("random", &env_args);
    let zero = rollout_success("zero", &env_args);
    assert!(
        random < 0.2 && zero < 0.2,
        "baselines moved: random {random}, zero {zero}"
    );
    (random, zero)
}
