//! The float32 products' kernels a CPU training binary sets: oneDNN's matmul where it computes
//! in float32, MKL's sgemm elsewhere.
//!
//! libtorch sends float32 products to MKL's sgemm, which on AMD CPUs runs a generic kernel
//! (about 85 GFLOP/s at 256x256x256, one thread, on the 2-core AMD EPYC); oneDNN's matmul runs
//! the same product in about half the time. ATen sends float32 products to oneDNN only when its
//! oneDNN matmul precision is "bf16" (PyTorch's `torch.backends.mkldnn.matmul.fp32_precision`),
//! which lets oneDNN compute them in bfloat16 where the CPU has a kernel for that (AMX). So
//! [`onednn_fp32_matmul`] sets it, then checks on this CPU that the products, in the three forms a
//! Linear layer's forward and backward take, keep float32's accuracy, and sets it back where they
//! do not (docs/benchmarks.md, "The `dmc-states` update").
use std::ffi::{c_char, c_int, CStr, CString};

use tch::{Device, Kind, Tensor};

mod ffi {
    use std::ffi::{c_char, c_int};
    extern "C" {
        pub fn cp3er_set_onednn_matmul_precision(precision: *const c_char) -> *const c_char;
        pub fn cp3er_has_onednn() -> c_int;
    }
}

/// The environment variable that overrides the choice: `mkl` keeps libtorch's default.
pub const ENV: &str = "CP3ER_MATMUL";

/// Which kernels the float32 products run on, and why.
#[derive(Clone, Debug, PartialEq)]
pub enum MatmulKernels {
    /// oneDNN's matmul; `error` is its largest relative error in the check, `mkl_error` MKL's.
    OneDnn { error: f64, mkl_error: f64 },
    /// libtorch's default (MKL's sgemm), for the reason given.
    Default(String),
}

/// Whether oneDNN's products are as accurate as float32 products: within 4x the default
/// kernel's error on the same products (or 1e-6 of the result's scale). bfloat16 inputs would
/// give about 1e-3, three orders above either.
pub fn fp32_accurate(onednn_error: f64, mkl_error: f64) -> bool {
    onednn_error <= (4.0 * mkl_error).max(1e-6)
}

fn set_precision(p: &str) -> Result<(), String> {
    let c = CString::new(p).map_err(|e| e.to_string())?;
    // SAFETY: `c` is a NUL-terminated string that outlives the call; a non-null status is a
    // thread-local message of fused.cpp, valid until the next failing call on this thread.
    let st: *const c_char = unsafe { ffi::cp3er_set_onednn_matmul_precision(c.as_ptr()) };
    if st.is_null() {
        Ok(())
    } else {
        Err(unsafe { CStr::from_ptr(st) }.to_string_lossy().into_owned())
    }
}

/// Sets libtorch's default back: float32 products on MKL's sgemm.
pub fn use_default_kernels() -> Result<(), String> {
    set_precision("none")
}

/// A [rows, cols] matrix of values in [-1, 1] from a formula (no random generator is drawn).
fn matrix(rows: i64, cols: i64, phase: f64) -> Tensor {
    (Tensor::arange(rows * cols, (Kind::Double, Device::Cpu)) * 0.7548776662 + phase)
        .sin()
        .view([rows, cols])
}

/// The largest error, relative to the result's largest entry, of the float32 products of a
/// Linear layer's three forms (x W^T, g W, g^T x) at the shapes the presets' updates use.
pub fn product_error() -> f64 {
    // (batch rows, in, out): the dmc-states MLPs, the target critic's 20 samples per state, the
    // pixel trunk's 10000 -> 50.
    let shapes = [(256, 256, 256), (5120, 256, 256), (128, 10000, 50)];
    let mut worst = 0.0f64;
    tch::no_grad(|| {
        for (rows, din, dout) in shapes {
            let (x, w, g) = (
                matrix(rows, din, 0.1),
                matrix(dout, din, 0.2),
                matrix(rows, dout, 0.3),
            );
            let (x32, w32, g32) = (
                x.to_kind(Kind::Float),
                w.to_kind(Kind::Float),
                g.to_kind(Kind::Float),
            );
            let pairs = [
                (x32.mm(&w32.tr()), x.mm(&w.tr())),
                (g32.mm(&w32), g.mm(&w)),
                (g32.tr().mm(&x32), g.tr().mm(&x)),
            ];
            for (got, want) in pairs {
                let scale = want.abs().max().double_value(&[]).max(f64::MIN_POSITIVE);
                let err = (got.to_kind(Kind::Double) - &want)
                    .abs()
                    .max()
                    .double_value(&[]);
                worst = worst.max(err / scale);
            }
        }
    });
    worst
}

/// Sends float32 products to oneDNN's matmul where this libtorch has oneDNN and its products
/// keep float32's accuracy on this CPU ([`fp32_accurate`]); elsewhere, or with `CP3ER_MATMUL=mkl`,
/// leaves libtorch's default. Process-wide (ATen's global context), so binaries call it once
/// before training, the library never does.
pub fn onednn_fp32_matmul() -> MatmulKernels {
    match std::env::var(ENV).as_deref() {
        Ok("mkl") => return MatmulKernels::Default(format!("{ENV}=mkl")),
        Ok("") | Ok("auto") | Err(_) => {}
        Ok(other) => {
            let why = format!("{ENV}={other:?} is not one of auto, mkl: libtorch's default kept");
            tracing::warn!("{why}");
            return MatmulKernels::Default(why);
        }
    }
    // SAFETY: reads a constant of the linked libtorch.
    if unsafe { ffi::cp3er_has_onednn() } == 0 as c_int {
        return MatmulKernels::Default("this libtorch has no oneDNN".into());
    }
    let mkl_error = product_error();
    if let Err(e) = set_precision("bf16") {
        return MatmulKernels::Default(format!("ATen refused oneDNN's matmul: {e}"));
    }
    let error = product_error();
    if fp32_accurate(error, mkl_error) {
        MatmulKernels::OneDnn { error, mkl_error }
    } else {
        let back = use_default_kernels();
        MatmulKernels::Default(format!(
            "oneDNN's float32 products here are less accurate than float32 ({error:.1e} \
             against {mkl_error:.1e}: computed in bfloat16){}",
            back.err()
                .map(|e| format!("; setting it back failed: {e}"))
                .unwrap_or_default()
        ))
    }
}
