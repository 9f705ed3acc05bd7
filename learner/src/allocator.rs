//! How the learner's process asks glibc's malloc to keep freed memory.
//!
//! Every tensor op allocates its output and frees it a few ops later, so an update allocates
//! and frees the same sizes thousands of times. With glibc's defaults, blocks from 128 KiB up
//! come from fresh `mmap`s (the threshold then follows the largest block freed) and the heap's
//! free top is given back above 128 KiB: each update then faults its pages in again and has
//! the kernel zero them. Measured in `bench_updates --malloc default` against `keep` (the
//! learner's setting; figures in docs/benchmarks.md).

use anyhow::{bail, Result};
use std::str::FromStr;

/// Blocks below this size are served from the heap and reused (glibc refuses more than 32 MiB,
/// its `HEAP_MAX_SIZE / 2` on 64-bit).
const MMAP_THRESHOLD: i32 = 32 << 20;
/// The heap's free top is given back to the kernel only above this.
const TRIM_THRESHOLD: i32 = 1 << 30;

/// `glibc`'s own settings, or `keep` freed memory for reuse.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MallocPolicy {
    Default,
    Keep,
}

impl FromStr for MallocPolicy {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<MallocPolicy> {
        match s {
            "default" => Ok(MallocPolicy::Default),
            "keep" => Ok(MallocPolicy::Keep),
            other => bail!("malloc policy {other:?}: expected \"default\" or \"keep\""),
        }
    }
}

/// Applies `policy` to this process; call it before the first tensor exists. A failure is
/// reported, not fatal: the learner is then only slower.
pub fn apply(policy: MallocPolicy) {
    if policy == MallocPolicy::Default {
        return;
    }
    // SAFETY: mallopt only changes malloc's parameters; called before other threads allocate.
    let ok = unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    };
    if !ok {
        tracing::warn!("mallopt refused the learner's malloc settings; glibc's defaults stay");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn policies_parse_and_a_wrong_one_names_the_choices() {
        assert_eq!("keep".parse::<MallocPolicy>().unwrap(), MallocPolicy::Keep);
        assert_eq!(
            "default".parse::<MallocPolicy>().unwrap(),
            MallocPolicy::Default
        );
        let err = "jemalloc".parse::<MallocPolicy>().unwrap_err().to_string();
        assert_eq!(
            err,
            "malloc policy \"jemalloc\": expected \"default\" or \"keep\""
        );
    }
}
