//! The launcher role (`shmrl run`): reads a topology, resolves the run's shape once, starts the
//! replay server, the learner and the actors pinned to their CPUs, supervises them, shows live
//! progress, evaluates the `best` and `last` checkpoints on unseen seeds and writes the run's
//! reconciled `summary.json`.
//!
//! - [`launch`]: `Watch` (the statistics channels the launcher reads), `Fleet` (start, check,
//!   stop); `folder`: `RunFolder` (the run's folder, topology and shape) and the launch options;
//!   `procs`: one `Proc` per supervised process and its lives.
//! - [`hosts`]: a run across hosts: an actor host's launcher (`shmrl host`), the learner
//!   host's bridge and the actor hosts' reports; [`namespaces`]: one machine's hosts, each in
//!   a network namespace.
//! - [`progress`]: the live progress line.
//! - [`reconcile`]: each actor's lives, its ledgers against the replay server's counts.
//! - [`resume`]: what `shmrl run --resume` continues from (earlier sessions' lives, the replay
//!   snapshot).
//! - [`status`]: `shmrl status`, a running topology's live counters from its channels.
//! - [`summary`]: final evaluations, `summary.json`, plots.
//! - [`metrics`]: reading a run's `metrics.csv`.

mod folder;
pub mod hosts;
pub mod launch;
pub mod metrics;
pub mod namespaces;
mod procs;
pub mod progress;
pub mod reconcile;
pub mod resume;
pub mod status;
pub mod summary;
mod watch;
