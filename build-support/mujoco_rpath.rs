// Build script of every crate whose binaries or tests link shmrl-envs: embeds MuJoCo's directory
// (deploy/setup exports it as MUJOCO_DYNAMIC_LINK_DIR, the directory mujoco-rs links from) as an
// rpath, so binaries and tests load libmujoco without LD_LIBRARY_PATH.
fn main() {
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Some(dir) = std::env::var_os("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.to_string_lossy());
    }
}
