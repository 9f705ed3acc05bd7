//! Denormal floats flushed to zero on the learner's threads.
//!
//! A ReLU unit that no input activates gets exactly zero gradients, and Adam's moments for its
//! weights then decay geometrically (× 0.9 and × 0.999 a step) through the denormal range,
//! below 1.2e-38, where each arithmetic operation costs the CPU a slow microcode path. At the
//! end of a 500 k-update HalfCheetah DDPG run, 45 % of the Adam moments were denormal
//! (docs/benchmarks.md), so every optimiser step of a long run pays for them, while a short
//! bench on fresh nets never does. Flushing them changes nothing that matters: a moment that
//! small moves its weight by lr · 1e-38 / ε ≈ 1e-33.
//!
//! The mode is a bit of the calling thread's floating-point control register (x86-64: MXCSR's
//! flush-to-zero and denormals-are-zero bits, as `torch.set_flush_denormal(True)` sets them;
//! AArch64: FPCR.FZ). Threads inherit it from the thread that creates them, so the learner
//! sets it first thing in `main`, before libtorch starts its thread pool.

use anyhow::{bail, Result};
use std::str::FromStr;

/// Flush denormals to zero (the learner's setting), or `keep` IEEE gradual underflow.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DenormalMode {
    Flush,
    Keep,
}

impl FromStr for DenormalMode {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<DenormalMode> {
        match s {
            "flush" => Ok(DenormalMode::Flush),
            "keep" => Ok(DenormalMode::Keep),
            other => bail!("denormals {other:?}: expected \"flush\" or \"keep\""),
        }
    }
}

/// Sets the calling thread's mode (and so that of the threads it creates from now on).
/// Returns whether this CPU architecture has the mode; where it has not, nothing changes.
pub fn apply(mode: DenormalMode) -> bool {
    set_flush(mode == DenormalMode::Flush)
}

/// Whether the calling thread flushes denormals to zero now.
pub fn flushing() -> bool {
    get_flush()
}

#[cfg(target_arch = "x86_64")]
const MXCSR_FLUSH: u32 = (1 << 15) | (1 << 6); // FTZ: results; DAZ: inputs

#[cfg(target_arch = "x86_64")]
fn mxcsr() -> u32 {
    let mut csr = 0u32;
    // SAFETY: stmxcsr stores the 32-bit MXCSR register into the u32 it is given.
    unsafe {
        std::arch::asm!("stmxcsr [{p}]", p = in(reg) &mut csr as *mut u32, options(nostack, preserves_flags));
    }
    csr
}

#[cfg(target_arch = "x86_64")]
fn set_flush(on: bool) -> bool {
    let csr = if on {
        mxcsr() | MXCSR_FLUSH
    } else {
        mxcsr() & !MXCSR_FLUSH
    };
    // SAFETY: ldmxcsr loads MXCSR from the u32 it is given; only the two flush bits change,
    // and no reserved bit is set (they were read back as they are).
    unsafe {
        std::arch::asm!("ldmxcsr [{p}]", p = in(reg) &csr as *const u32, options(nostack, preserves_flags, readonly));
    }
    true
}

#[cfg(target_arch = "x86_64")]
fn get_flush() -> bool {
    mxcsr() & MXCSR_FLUSH == MXCSR_FLUSH
}

#[cfg(target_arch = "aarch64")]
const FPCR_FZ: u64 = 1 << 24;

#[cfg(target_arch = "aarch64")]
fn fpcr() -> u64 {
    let v: u64;
    // SAFETY: reading FPCR has no side effect.
    unsafe {
        std::arch::asm!("mrs {v}, fpcr", v = out(reg) v, options(nomem, nostack, preserves_flags))
    };
    v
}

#[cfg(target_arch = "aarch64")]
fn set_flush(on: bool) -> bool {
    let v = if on {
        fpcr() | FPCR_FZ
    } else {
        fpcr() & !FPCR_FZ
    };
    // SAFETY: only FPCR.FZ changes; the other bits are written back as read.
    unsafe {
        std::arch::asm!("msr fpcr, {v}", v = in(reg) v, options(nomem, nostack, preserves_flags))
    };
    true
}

#[cfg(target_arch = "aarch64")]
fn get_flush() -> bool {
    fpcr() & FPCR_FZ != 0
}

#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
fn set_flush(_on: bool) -> bool {
    false
}

#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
fn get_flush() -> bool {
    false
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::hint::black_box;
    use tch::{Device, Kind, Tensor};

    /// 1e-30 · 1e-10 = 1e-40: a denormal under IEEE rules, zero when flushed.
    fn product() -> f32 {
        black_box(1e-30f32) * black_box(1e-10f32)
    }

    fn torch_product() -> f64 {
        let t = Tensor::from_slice(&[1e-30f32]).to_kind(Kind::Float);
        (t * 1e-10).double_value(&[0])
    }

    // Each test runs on a thread of its own, and the mode is per thread, so no other test's
    // arithmetic changes.
    #[test]
    fn flushed_denormals_are_zero_here_in_libtorch_and_in_threads_started_after() {
        assert!(!flushing(), "a fresh thread keeps denormals");
        assert!(product() > 0.0 && product() < f32::MIN_POSITIVE);
        assert!(apply(DenormalMode::Flush));
        assert!(flushing());
        assert_eq!(product(), 0.0);
        assert_eq!(torch_product(), 0.0);
        let child = std::thread::spawn(|| (flushing(), product()))
            .join()
            .unwrap();
        assert_eq!(
            child,
            (true, 0.0),
            "a thread started after inherits the mode"
        );
        // a denormal input counts as zero too (x86-64's DAZ)
        let denormal = f32::from_bits(1);
        let t = Tensor::from_slice(&[denormal]).to_device(Device::Cpu);
        if cfg!(target_arch = "x86_64") {
            assert_eq!((t * 1e30).double_value(&[0]), 0.0);
        }
        assert!(apply(DenormalMode::Keep));
        assert!(!flushing());
        assert!(product() > 0.0);
    }

    #[test]
    fn the_mode_parses_and_names_what_it_expected() {
        assert_eq!(
            "flush".parse::<DenormalMode>().unwrap(),
            DenormalMode::Flush
        );
        assert_eq!("keep".parse::<DenormalMode>().unwrap(), DenormalMode::Keep);
        let err = "ftz".parse::<DenormalMode>().unwrap_err().to_string();
        assert_eq!(err, "denormals \"ftz\": expected \"flush\" or \"keep\"");
    }
}
