//! Adam (Kingma & Ba) with its state in plain tensors so that it can be checkpointed, stepped by
//! ATen's fused kernel (the one `torch.optim.Adam(fused=True)` runs: one pass over parameter,
//! gradient and both moments, no temporaries), and the multi-tensor lerp of the soft updates.
//! The arithmetic is torch.optim.Adam's without weight decay or amsgrad.
//!
//! tch 0.24 does not bind ATen's in-place tensor-list ops, so `csrc/fused.cpp` (compiled by
//! build.rs against the same libtorch) wraps them; a `tch::Tensor` holds an `at::Tensor*`.
use std::ffi::{c_char, c_int, CStr};

use tch::{nn, Device, Kind, Tensor};

mod ffi {
    use std::ffi::{c_char, c_int};
    use torch_sys::C_tensor;
    extern "C" {
        pub fn cp3er_fused_adam(
            params: *mut *mut C_tensor,
            grads: *mut *mut C_tensor,
            exp_avgs: *mut *mut C_tensor,
            exp_avg_sqs: *mut *mut C_tensor,
            n: c_int,
            step: *mut C_tensor,
            lr: f64,
            beta1: f64,
            beta2: f64,
            eps: f64,
            found_inf: *mut C_tensor,
        ) -> *const c_char;
        pub fn cp3er_foreach_lerp(
            targets: *mut *mut C_tensor,
            sources: *mut *mut C_tensor,
            n: c_int,
            weight: f64,
        ) -> *const c_char;
        pub fn cp3er_channels_last(x: *mut C_tensor, out: *mut *mut C_tensor) -> *const c_char;
        pub fn cp3er_is_channels_last(x: *mut C_tensor) -> c_int;
    }
}

/// Panics with ATen's message: the kernels fail only on a programming error (mismatched
/// shapes, kinds or devices of tensors this crate made), never on user input.
fn check(status: *const c_char, what: &str) {
    if !status.is_null() {
        // SAFETY: a non-null status is a NUL-terminated thread-local string of fused.cpp that
        // stays valid until the next failing call on this thread.
        let msg = unsafe { CStr::from_ptr(status) }.to_string_lossy();
        panic!("{what}: {msg}");
    }
}

fn ptrs(ts: &[Tensor]) -> Vec<*mut torch_sys::C_tensor> {
    // The kernels take `at::Tensor*` and write through the tensors' storage, never the handles.
    ts.iter().map(|t| t.as_ptr() as *mut _).collect()
}

/// `targets[i] <- targets[i] + weight * (sources[i] - targets[i])` for every i, in one
/// multi-tensor op (no gradient is recorded).
pub fn foreach_lerp_(targets: &[Tensor], sources: &[Tensor], weight: f64) {
    assert_eq!(targets.len(), sources.len(), "foreach_lerp_: list lengths");
    if targets.is_empty() {
        return;
    }
    let (mut t, mut s) = (ptrs(targets), ptrs(sources));
    tch::no_grad(|| {
        // SAFETY: both vectors hold live tensor handles borrowed for the call's duration.
        let st = unsafe {
            ffi::cp3er_foreach_lerp(t.as_mut_ptr(), s.as_mut_ptr(), t.len() as c_int, weight)
        };
        check(st, "foreach_lerp_");
    });
}

/// A channels-last copy of a 4-d tensor (the same values; only the strides differ).
pub fn channels_last(x: &Tensor) -> Tensor {
    let mut out: *mut torch_sys::C_tensor = std::ptr::null_mut();
    // SAFETY: `x` is a live handle; on success `out` is a new at::Tensor that the returned
    // Tensor owns (tch frees it on drop).
    let st = unsafe { ffi::cp3er_channels_last(x.as_ptr() as *mut _, &mut out) };
    check(st, "channels_last");
    unsafe { Tensor::from_ptr(out) }
}

/// True when `x` is laid out channels-last.
pub fn is_channels_last(x: &Tensor) -> bool {
    // SAFETY: `x` is a live handle, only read.
    unsafe { ffi::cp3er_is_channels_last(x.as_ptr() as *mut _) != 0 }
}

/// Adam over the trainable variables of one var store, named so its state can be saved.
#[derive(Debug)]
pub struct Adam {
    /// (name, parameter) sorted by name.
    pub params: Vec<(String, Tensor)>,
    /// First moments, one per parameter.
    pub m: Vec<Tensor>,
    /// Second moments, one per parameter.
    pub v: Vec<Tensor>,
    /// Number of steps taken.
    pub step: u64,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// The step number the kernel's bias corrections use, a float scalar on the parameters'
    /// device (written from `step` before each kernel call; never read back).
    step_t: Tensor,
}

impl Adam {
    /// Adam on every variable of `vs`.
    pub fn new(vs: &nn::VarStore, lr: f64, beta1: f64, beta2: f64, eps: f64) -> Adam {
        let mut params: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let device = params
            .first()
            .map(|(_, p)| p.device())
            .unwrap_or(Device::Cpu);
        Adam {
            params,
            m,
            v,
            step: 0,
            lr,
            beta1,
            beta2,
            eps,
            step_t: Tensor::zeros([], (Kind::Float, device)),
        }
    }

    /// The parameters, in order, for `Tensor::run_backward`.
    pub fn tensors(&self) -> Vec<Tensor> {
        self.params.iter().map(|(_, p)| p.shallow_clone()).collect()
    }

    /// One step with `grads` in the order of [`Adam::tensors`] (undefined gradients leave their
    /// parameter and moments untouched, as torch.optim.Adam does for `grad = None`).
    pub fn step(&mut self, grads: &[Tensor]) {
        self.launch(grads, None);
        self.step += 1;
    }

    /// One step unless `found_inf` (a float scalar on the device) is non-zero, decided on the
    /// device: nothing is read back. The step counter is not advanced; call
    /// [`Adam::commit`] with whether the step was taken once `found_inf` has been read.
    pub fn step_unless(&mut self, grads: &[Tensor], found_inf: &Tensor) {
        self.launch(grads, Some(found_inf));
    }

    /// Advances the step counter when the step of [`Adam::step_unless`] was taken.
    pub fn commit(&mut self, taken: bool) {
        if taken {
            self.step += 1;
        }
    }

    /// A float scalar on the parameters' device: 1 when the loss or any gradient is not
    /// finite, else 0 (the sums are accumulated in f64, so finite f32 gradients cannot
    /// overflow them).
    pub fn found_inf(loss: &Tensor, grads: &[Tensor]) -> Tensor {
        let mut sums = vec![loss.detach().to_kind(Kind::Double).reshape([1])];
        for g in grads.iter().filter(|g| g.defined()) {
            sums.push(g.sum(Kind::Double).reshape([1]));
        }
        Tensor::cat(&sums, 0)
            .isfinite()
            .all()
            .logical_not()
            .to_kind(Kind::Float)
    }

    fn launch(&mut self, grads: &[Tensor], found_inf: Option<&Tensor>) {
        assert_eq!(
            grads.len(),
            self.params.len(),
            "Adam::step: one gradient per parameter"
        );
        // The CPU kernel walks parameter, gradient and moments in step, so each must have the
        // parameter's (contiguous) layout: a conv on channels-last input gives channels-last
        // weight gradients.
        let dense: Vec<Option<Tensor>> = grads
            .iter()
            .map(|g| (g.defined() && !g.is_contiguous()).then(|| g.contiguous()))
            .collect();
        let (mut p, mut g, mut m, mut v) = (vec![], vec![], vec![], vec![]);
        for (i, grad) in grads.iter().enumerate() {
            if grad.defined() {
                let grad = dense[i].as_ref().unwrap_or(grad);
                p.push(self.params[i].1.as_ptr() as *mut _);
                g.push(grad.as_ptr() as *mut _);
                m.push(self.m[i].as_ptr() as *mut _);
                v.push(self.v[i].as_ptr() as *mut _);
            }
        }
        if p.is_empty() {
            return;
        }
        tch::no_grad(|| {
            let _ = self.step_t.fill_((self.step + 1) as f64);
            let fi = found_inf.map_or(std::ptr::null_mut(), |t| t.as_ptr() as *mut _);
            // SAFETY: every pointer is a live tensor handle owned by `self`, `grads` or
            // `found_inf`, all borrowed for the call; the kernel writes the storages of the
            // parameters and moments only.
            let st = unsafe {
                ffi::cp3er_fused_adam(
                    p.as_mut_ptr(),
                    g.as_mut_ptr(),
                    m.as_mut_ptr(),
                    v.as_mut_ptr(),
                    p.len() as c_int,
                    self.step_t.as_ptr() as *mut _,
                    self.lr,
                    self.beta1,
                    self.beta2,
                    self.eps,
                    fi,
                )
            };
            check(st, "fused Adam step");
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn store(init: &[f64]) -> (nn::VarStore, Tensor) {
        let vs = nn::VarStore::new(Device::Cpu);
        let w = vs
            .root()
            .var_copy("w", &Tensor::from_slice(init).to_kind(Kind::Float));
        (vs, w)
    }

    #[test]
    fn fused_steps_follow_the_textbook_formula_and_skip_on_found_inf() {
        let init = [0.5, -1.0, 2.0];
        let (vs, w) = store(&init);
        let (lr, b1, b2, eps) = (0.1, 0.9, 0.999, 1e-8);
        let mut opt = Adam::new(&vs, lr, b1, b2, eps);
        let grads = [[1.0, -2.0, 0.5], [0.3, 0.1, -4.0]];
        let (mut p, mut m, mut v) = (init.to_vec(), [0.0; 3], [0.0; 3]);
        for (t, g) in grads.iter().enumerate() {
            opt.step(&[Tensor::from_slice(g).to_kind(Kind::Float)]);
            let t = (t + 1) as i32;
            for i in 0..3 {
                m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                let (mh, vh) = (m[i] / (1.0 - b1.powi(t)), v[i] / (1.0 - b2.powi(t)));
                p[i] -= lr * mh / (vh.sqrt() + eps);
            }
        }
        let got = Vec::<f64>::try_from(w.to_kind(Kind::Double)).unwrap();
        for (g, want) in got.iter().zip(&p) {
            assert!((g - want).abs() < 1e-6, "{got:?} vs {p:?}");
        }
        assert_eq!(opt.step, 2);
        // A non-zero found_inf leaves weights and moments as they were, and the counter too.
        let before = w.copy();
        let m_before = opt.m[0].copy();
        let g = Tensor::from_slice(&[f32::NAN, 1.0, 1.0]);
        let inf = Adam::found_inf(&Tensor::from(1.0f32), &[g.shallow_clone()]);
        assert_eq!(f64::try_from(&inf).unwrap(), 1.0);
        opt.step_unless(&[g], &inf);
        opt.commit(false);
        assert!(w.equal(&before) && opt.m[0].equal(&m_before));
        assert_eq!(opt.step, 2);
        // A finite step through step_unless takes the third step.
        let g = Tensor::from_slice(&[1.0f32, 1.0, 1.0]);
        let ok = Adam::found_inf(&Tensor::from(1.0f32), &[g.shallow_clone()]);
        assert_eq!(f64::try_from(&ok).unwrap(), 0.0);
        opt.step_unless(&[g], &ok);
        opt.commit(true);
        assert!(!w.equal(&before));
        assert_eq!(opt.step, 3);
    }

    #[test]
    fn a_channels_last_gradient_steps_like_a_contiguous_one() {
        let x = Tensor::randn([2, 3, 4, 5], (Kind::Float, Device::Cpu));
        let cl = channels_last(&x);
        assert!(is_channels_last(&cl) && !cl.is_contiguous() && cl.equal(&x));
        let (vs_a, a) = store(&[0.0; 120]);
        let (vs_b, b) = store(&[0.0; 120]);
        let (mut oa, mut ob) = (
            Adam::new(&vs_a, 0.1, 0.9, 0.999, 1e-8),
            Adam::new(&vs_b, 0.1, 0.9, 0.999, 1e-8),
        );
        // The same values in two layouts, as a [120] view of a 4-d gradient of each layout.
        let (pa, pb) = (a.view([2, 3, 4, 5]), b.view([2, 3, 4, 5]));
        oa.params[0].1 = pa;
        oa.m[0] = oa.m[0].view([2, 3, 4, 5]);
        oa.v[0] = oa.v[0].view([2, 3, 4, 5]);
        ob.params[0].1 = pb;
        ob.m[0] = ob.m[0].view([2, 3, 4, 5]);
        ob.v[0] = ob.v[0].view([2, 3, 4, 5]);
        oa.step(&[x.shallow_clone()]);
        ob.step(&[cl]);
        assert!(a.allclose(&b, 0.0, 0.0, false), "{a} vs {b}");
    }
}
