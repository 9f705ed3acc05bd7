//! `learner.device`: the CPU, or a CUDA device whose backend is loaded on demand.
//!
//! The binaries link libtorch_cpu only: the linker drops libtorch_cuda, whose symbols nothing
//! names, so a CPU machine runs without CUDA's libraries. Asking for `cuda` loads
//! libtorch_cuda.so at that moment (found through the binary's run path, the venv's torch/lib);
//! its static initialisers register the CUDA backend with libtorch, and its missing
//! dependencies (cuBLAS, cuDNN: `deploy/setup --cuda` installs them) are named in the error.

use anyhow::{anyhow, bail, Result};
use std::ffi::{CStr, CString};
use tch::Device;

/// `"cpu"`, `"cuda"` (device 0) or `"cuda:N"`; a CUDA device must exist on this machine.
pub fn resolve(name: &str) -> Result<Device> {
    let device = match name {
        "cpu" => Device::Cpu,
        "cuda" => Device::Cuda(0),
        other => Device::Cuda(
            other
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .ok_or_else(|| {
                    anyhow!("learner.device {other:?}: expected \"cpu\", \"cuda\" or \"cuda:N\"")
                })?,
        ),
    };
    if let Device::Cuda(n) = device {
        load_cuda_backend().map_err(|e| anyhow!("learner.device {name:?}: {e}"))?;
        let count = tch::Cuda::device_count();
        if !tch::Cuda::is_available() || n >= count as usize {
            bail!("learner.device {name:?}: no such CUDA device on this machine ({count} visible)");
        }
    }
    Ok(device)
}

fn load_cuda_backend() -> Result<()> {
    let file = CString::new("libtorch_cuda.so").expect("no NUL in a literal");
    // SAFETY: dlopen takes a NUL-terminated name; the handle is kept for the process's life
    // (never closed), as the backend it registers is.
    let handle = unsafe { libc::dlopen(file.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
    if handle.is_null() {
        // SAFETY: dlerror returns NULL or a NUL-terminated message owned by libc.
        let why = unsafe {
            let msg = libc::dlerror();
            if msg.is_null() {
                "unknown error".to_string()
            } else {
                CStr::from_ptr(msg).to_string_lossy().into_owned()
            }
        };
        bail!(
            "could not load libtorch's CUDA backend ({why}); on a machine with an NVIDIA GPU, \
             `deploy/setup --cuda` installs the CUDA libraries it needs"
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_resolves_and_a_bad_name_is_refused_with_the_choices() {
        assert_eq!(resolve("cpu").unwrap(), Device::Cpu);
        let err = resolve("gpu").unwrap_err().to_string();
        assert!(
            err.contains("learner.device \"gpu\"") && err.contains("cuda:N"),
            "{err}"
        );
    }

    /// On this project's CPU machines the CUDA backend cannot load (its cuBLAS is not
    /// installed) or finds no device; either way the error names the device asked for.
    /// `deploy/gpu-check` runs the learner on a real GPU.
    #[test]
    fn cuda_without_a_gpu_is_an_error_naming_the_device() {
        if tch::Cuda::is_available() {
            return;
        }
        let err = resolve("cuda:0").unwrap_err().to_string();
        assert!(err.contains("learner.device \"cuda:0\""), "{err}");
    }
}
