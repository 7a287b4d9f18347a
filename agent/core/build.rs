//! Embeds libtorch's folder as an rpath in this crate's tests, benches and examples, so they run
//! without LD_LIBRARY_PATH (tch's own rpath does not reach downstream binaries), and compiles
//! csrc/fused.cpp (ATen's fused Adam and foreach kernels, which tch does not bind) against the
//! same libtorch headers as torch-sys.
use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=csrc/fused.cpp");
    let lib = std::env::var("DEP_TCH_LIBTORCH_LIB")
        .expect("torch-sys did not report its libtorch folder (DEP_TCH_LIBTORCH_LIB)");
    println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    // Forward the folder to dependents (the cp3er binary) as DEP_CP3ER_AGENT_RPATH_LIB.
    println!("cargo:lib={lib}");
    // libtorch keeps its headers beside lib/ (the pip wheel and the zip alike).
    let include = PathBuf::from(&lib).join("../include");
    // The wheel and libtorch 2.x builds use the C++11 ABI; torch-sys builds its shim the same way.
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".into());
    cc::Build::new()
        .cpp(true)
        .pic(true)
        .warnings(false)
        .include(&include)
        .flag("-std=c++17")
        .flag(format!("-D_GLIBCXX_USE_CXX11_ABI={abi}"))
        .flag("-DGLOG_USE_GLOG_EXPORT")
        .file("csrc/fused.cpp")
        .compile("cp3er_fused");
}
