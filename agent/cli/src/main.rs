fn main() {
    println!("cp3er {}", env!("CARGO_PKG_VERSION"));
    let device = if tch::Cuda::is_available() {
        "cuda"
    } else {
        "cpu"
    };
    println!("device: {device}");
}
