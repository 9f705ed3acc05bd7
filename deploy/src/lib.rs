//! The launcher: reads a topology, starts and supervises the processes of a run, shows live
//! progress, evaluates the best checkpoint and writes the run's summary. Also the env and
//! evaluation tools (`shmrl env trace|rollout`, `shmrl eval`).

pub mod bench;
pub mod envtools;
pub mod experiment;
pub mod launch;
pub mod metrics;
pub mod progress;
pub mod summary;
