//! Adam (Kingma & Ba), written out so that its state can be checkpointed: the same arithmetic
//! as torch.optim.Adam without weight decay or amsgrad.
use tch::{nn, Tensor};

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
}

impl Adam {
    /// Adam on every variable of `vs`.
    pub fn new(vs: &nn::VarStore, lr: f64, beta1: f64, beta2: f64, eps: f64) -> Adam {
        let mut params: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect();
        Adam {
            params,
            m,
            v,
            step: 0,
            lr,
            beta1,
            beta2,
            eps,
        }
    }

    /// The parameters, in order, for `Tensor::run_backward`.
    pub fn tensors(&self) -> Vec<Tensor> {
        self.params.iter().map(|(_, p)| p.shallow_clone()).collect()
    }

    /// One step with `grads` in the order of [`Adam::tensors`].
    pub fn step(&mut self, grads: &[Tensor]) {
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        tch::no_grad(|| {
            for (i, g) in grads.iter().enumerate() {
                let (m, v) = (&mut self.m[i], &mut self.v[i]);
                let _ = m
                    .g_mul_scalar_(self.beta1)
                    .g_add_(&(g * (1.0 - self.beta1)));
                let _ = v
                    .g_mul_scalar_(self.beta2)
                    .g_add_(&(g * g * (1.0 - self.beta2)));
                let denom = v.sqrt() / bc2.sqrt() + self.eps;
                let upd = &*m / denom * (self.lr / bc1);
                let mut p = self.params[i].1.shallow_clone();
                let _ = p.g_sub_(&upd);
            }
        });
    }
}
