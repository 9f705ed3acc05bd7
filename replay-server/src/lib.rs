//! The replay-server role: a ring buffer of transitions, ingestion checks, uniform or
//! prioritized sampling (a sum tree), and batches served over the sample-request / batch
//! publish–subscribe pair; priority updates come back from the learner.

pub mod batch_service;
pub mod buffer;
pub mod ingest;
pub mod intake;
pub mod priorities;
pub mod sampler;
pub mod server;
pub mod snapshot;
pub mod snapshotter;
pub mod sum_tree;
