//! The replay-server role: a ring buffer of transitions, ingestion checks, and batches served
//! over the sample-request / batch publish–subscribe pair.

pub mod buffer;
pub mod ingest;
pub mod sampler;
pub mod server;
