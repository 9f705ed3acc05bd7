// Build script of every crate whose binaries or tests load libtorch or libmujoco: embeds their
// folders as rpaths so that binaries and tests run without LD_LIBRARY_PATH. libtorch's comes from
// torch-sys (DEP_TCH_LIBTORCH_LIB, set only for crates that depend on it: the learner); MuJoCo's
// is the folder mujoco-rs links from (MUJOCO_DYNAMIC_LINK_DIR, exported by deploy/setup).
fn main() {
    for var in ["DEP_TCH_LIBTORCH_LIB", "MUJOCO_DYNAMIC_LINK_DIR"] {
        println!("cargo:rerun-if-env-changed={var}");
        if let Some(dir) = std::env::var_os(var) {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.to_string_lossy());
        }
    }
}
