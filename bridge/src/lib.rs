//! Across hosts: see `bridge.rs`.
pub mod bridge;
