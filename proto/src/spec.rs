//! The run spec: what every process of a run must agree on. Its hash travels in every header,
//! so a process started with a different spec is refused instead of silently mixing data.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunSpec {
    pub env_id: String,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub algorithm: String,
    /// Hidden sizes of the policy network the actors run.
    pub policy_hidden: Vec<usize>,
}

impl RunSpec {
    /// FNV-1a over the canonical JSON encoding: stable across processes and builds.
    pub fn hash(&self) -> u64 {
        let text = serde_json::to_string(self).expect("run spec serialises");
        fnv1a(text.as_bytes())
    }

    pub fn describe(&self) -> String {
        format!(
            "env={} obs_dim={} action_dim={} algorithm={} policy_hidden={:?} (hash {:#018x})",
            self.env_id,
            self.obs_dim,
            self.action_dim,
            self.algorithm,
            self.policy_hidden,
            self.hash()
        )
    }
}

pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        hash ^= b as u64;
        hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
    }
    hash
}

/// Layout hash of a flat MLP parameter vector: layer sizes in order.
pub fn layout_hash(layer_sizes: &[usize]) -> u64 {
    let text: Vec<String> = layer_sizes.iter().map(|s| s.to_string()).collect();
    fnv1a(text.join("-").as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> RunSpec {
        RunSpec {
            env_id: "quadrotor".into(),
            obs_dim: 9,
            action_dim: 2,
            algorithm: "td3".into(),
            policy_hidden: vec![256, 256],
        }
    }

    #[test]
    fn hash_is_stable_and_sensitive() {
        let a = spec();
        assert_eq!(a.hash(), spec().hash());
        let mut b = spec();
        b.obs_dim = 10;
        assert_ne!(a.hash(), b.hash());
        let mut c = spec();
        c.policy_hidden = vec![256];
        assert_ne!(a.hash(), c.hash());
    }

    #[test]
    fn fnv1a_known_value() {
        // FNV-1a 64 of "a" (published test vector).
        assert_eq!(fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
    }
}
