//! The tooling around runs (the `shmrl` binary's other commands): the benchmarks
//! (`shmrl bench`, `deploy/bench`), the multi-seed experiments with their baselines
//! (`shmrl experiment`, `deploy/experiment`) and the env and evaluation tools (`shmrl env
//! trace|rollout`, `shmrl eval`). Launching a run is the `shmrl-launcher` crate's.
//!
//! - [`bench`]: every benchmark stage, each against a baseline measured in the same run.
//! - [`experiment`]: train on seeds, test on unseen seeds, compare with baselines, write tables.
//! - [`compare`]: two experiments' runs against each other (Welch's test over runs).
//! - [`envtools`]: traces against Gymnasium, rollouts, `shmrl eval`, baseline policies.
//! - [`oracle`], [`planner`]: intersection with perfect foresight, and planned on the present alone.

pub mod bench;
pub mod compare;
pub mod envtools;
pub mod experiment;
pub mod oracle;
pub mod planner;
pub mod plot;
