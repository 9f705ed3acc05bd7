// Where the extension module finds libmujoco.so.3.17.0 (a DT_NEEDED of mujoco-rs) at import time,
// with no LD_LIBRARY_PATH and no deploy/env.sh sourced: first beside itself in the same
// site-packages (`shmrl/_native.abi3.so` → `mujoco/`, the mujoco wheel's folder), then the folder
// it was linked from (MUJOCO_DYNAMIC_LINK_DIR, exported by deploy/env.sh), as the binaries do
// (build-support/rpath.rs).
fn main() {
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    println!("cargo:rustc-link-arg-cdylib=-Wl,-rpath,$ORIGIN/../mujoco");
    if let Some(dir) = std::env::var_os("MUJOCO_DYNAMIC_LINK_DIR") {
        println!(
            "cargo:rustc-link-arg-cdylib=-Wl,-rpath,{}",
            dir.to_string_lossy()
        );
    }
}
