//! Embeds libtorch's folder as an rpath in this crate's tests, benches and examples, so they run
//! without LD_LIBRARY_PATH (tch's own rpath does not reach downstream binaries).
fn main() {
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
        // Forward the folder to dependents (the cp3er binary) as DEP_CP3ER_AGENT_RPATH_LIB.
        println!("cargo:lib={lib}");
    }
}
