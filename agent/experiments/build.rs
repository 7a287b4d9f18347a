//! Makes the experiment binaries and tests find libtorch without LD_LIBRARY_PATH: embeds torch's lib folder as
//! an rpath, and keeps libtorch_cuda linked (the linker's --as-needed would drop it, since no
//! symbol of it is referenced directly, and CUDA would then silently never be used).
fn main() {
    let Ok(lib) = std::env::var("DEP_CP3ER_AGENT_RPATH_LIB") else {
        return;
    };
    println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    let cuda = std::path::Path::new(&lib).join("libtorch_cuda.so");
    if cuda.exists() {
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}
