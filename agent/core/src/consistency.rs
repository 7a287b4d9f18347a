//! The consistency policy (eq. 1; Song et al. 2023, Karras et al. 2022): noise levels, boundary
//! scalings, the denoiser D, one-step sampling, and the consistency loss L_c (eq. 7).
use tch::{nn, Tensor};

use crate::config::{ActorInput, Config, DenoiserClamp};
use crate::encoder::trunk_linear;

/// Karras noise levels s_k = (smax^(1/rho) + k/(N-1) (smin^(1/rho) - smax^(1/rho)))^rho,
/// k = 0..N-1: s_0 = sigma_max down to s_{N-1} = sigma_min.
pub fn karras_sigmas(n: usize, sigma_min: f64, sigma_max: f64, rho: f64) -> Vec<f64> {
    let (a, b) = (sigma_max.powf(1.0 / rho), sigma_min.powf(1.0 / rho));
    (0..n)
        .map(|k| (a + k as f64 / (n - 1) as f64 * (b - a)).powf(rho))
        .collect()
}

/// Boundary scaling c_skip(s) = sd^2 / ((s - smin)^2 + sd^2); c_skip(smin) = 1.
pub fn c_skip(s: f64, sigma_min: f64, sd: f64) -> f64 {
    sd * sd / ((s - sigma_min).powi(2) + sd * sd)
}

/// Boundary scaling c_out(s) = (s - smin) sd / sqrt(s^2 + sd^2); c_out(smin) = 0.
pub fn c_out(s: f64, sigma_min: f64, sd: f64) -> f64 {
    (s - sigma_min) * sd / (s * s + sd * sd).sqrt()
}

/// Input scaling c_in(s) = 1 / sqrt(s^2 + sd^2).
pub fn c_in(s: f64, sd: f64) -> f64 {
    1.0 / (s * s + sd * sd).sqrt()
}

/// The "karras" loss weight w(s) = 1/s^2 + 1/sd^2 of eq. 7.
pub fn loss_weight(s: f64, sd: f64) -> f64 {
    1.0 / (s * s) + 1.0 / (sd * sd)
}

/// The network's time input t(s) = 250 ln(s + 1e-44).
pub fn time_of(s: f64) -> f64 {
    250.0 * (s + 1e-44).ln()
}

/// Mish, x tanh(softplus(x)), from one exp: with u = e^x and s = u(u + 2) = (1 + u)^2 - 1,
/// tanh(ln(1 + u)) = s / (s + 2). Where `x` requires a gradient, the derivative
/// th + x (1 - th^2) sigmoid(x), 1 - th^2 = 4 (s + 1) / (s + 2)^2, is formed in the same pass and
/// attached as y + (x - sg(x)) d, which leaves the value as it is. On a CPU this is about twice
/// as fast as libtorch's mish kernels (its tanh and log1p are the costly part), forward and
/// backward, and equal to them within float rounding (`tests/closed_forms.rs`).
pub fn mish(x: &Tensor) -> Tensor {
    let grad = x.requires_grad();
    let (y, d) = tch::no_grad(|| {
        // e^20 (1 + e^20) / ... rounds th to 1 in float32, so the clamp changes nothing but
        // keeps u^2 finite.
        let xc = x.clamp_max(20.0);
        let u = xc.exp();
        let s = &u * (&u + 2.0);
        let r = (&s + 2.0).reciprocal();
        let th = &s * &r;
        let y = x * &th;
        // Past the clamp the second term is below 1e-15, and xc keeps it there.
        let d = grad.then(|| (&u * (s + 1.0)) * r.square() * 4.0 / (u + 1.0) * xc + th);
        (y, d)
    });
    match d {
        Some(d) => y + (x - x.detach()) * d,
        None => y,
    }
}

/// A Linear layer with DrQ-v2's init.
pub(crate) fn ortho_linear(p: nn::Path, i: i64, o: i64) -> nn::Linear {
    // DrQ-v2's weight_init: orthogonal weights, zero biases.
    let c = nn::LinearConfig {
        ws_init: nn::Init::Orthogonal { gain: 1.0 },
        bs_init: Some(nn::Init::Const(0.0)),
        bias: true,
    };
    nn::linear(p, i, o, c)
}

/// The noise schedule and scalings, with per-sample tensors built from noise-level values.
#[derive(Clone, Debug)]
pub struct Schedule {
    /// s_0 = sigma_max ... s_{N-1} = sigma_min.
    pub sigmas: Vec<f64>,
    pub sigma_min: f64,
    pub sigma_max: f64,
    pub sigma_data: f64,
}

impl Schedule {
    pub fn new(cfg: &Config) -> Schedule {
        Schedule {
            sigmas: karras_sigmas(
                cfg.method.num_noise_levels,
                cfg.method.sigma_min,
                cfg.method.sigma_max,
                cfg.method.rho,
            ),
            sigma_min: cfg.method.sigma_min,
            sigma_max: cfg.method.sigma_max,
            sigma_data: cfg.method.sigma_data,
        }
    }
}

/// A conditioning's share of the policy's first hidden layer: `proj` = cond W_c^T ([B, hidden],
/// no bias), W_c the columns of hidden0's weight W that multiply the state. Every denoiser
/// evaluation on the same state adds it to its own [c_in x, t_emb] W_xt^T + b, so the product
/// with the state (40M weights for the raw encoder output) is done once per state, and its
/// backward is one weight-gradient product, with no gradient formed for a detached state. It is
/// computed as [0, cond] W^T, whose weight gradient lands in W's without a scatter (measured
/// faster than splitting W, whose backward copies the whole gradient again).
#[derive(Debug)]
pub struct Projected {
    /// cond W_c^T, [B, hidden].
    pub proj: Tensor,
    /// The [c_in x, t_emb] columns of hidden0's weight (a view of it).
    w_xt: Tensor,
}

impl Projected {
    /// The same projection cut from the graph (for a stop-gradient target).
    pub fn detach(&self) -> Projected {
        Projected {
            proj: self.proj.detach(),
            w_xt: self.w_xt.detach(),
        }
    }
}

/// The consistency policy pi_theta: optional DrQ-v2 trunk, time MLP, and the MLP F.
#[derive(Debug)]
pub struct ConsistencyPolicy {
    trunk: Option<(nn::Linear, nn::LayerNorm)>,
    time1: nn::Linear,
    time2: nn::Linear,
    hidden: Vec<nn::Linear>,
    out: nn::Linear,
    time_dim: i64,
    action_dim: i64,
    sigma_min: f64,
    sigma_max: f64,
    sigma_data: f64,
    clamp: DenoiserClamp,
}

impl ConsistencyPolicy {
    /// A policy on an encoder output (or state) of `repr_dim` for `action_dim` actions.
    pub fn new(p: &nn::Path, cfg: &Config, repr_dim: i64, action_dim: i64) -> ConsistencyPolicy {
        let hid = cfg.method.hidden_dim as i64;
        let td = cfg.method.time_embed_dim as i64;
        let (trunk, cond_dim) = match cfg.method.actor_input {
            ActorInput::Trunk => {
                let f = cfg.method.feature_dim as i64;
                let lin = ortho_linear(p / "trunk", repr_dim, f);
                let ln = nn::layer_norm(p / "trunk_ln", vec![f], Default::default());
                (Some((lin, ln)), f)
            }
            ActorInput::Raw => (None, repr_dim),
        };
        let time1 = ortho_linear(p / "time1", td, 2 * td);
        let time2 = ortho_linear(p / "time2", 2 * td, td);
        let mut hidden = Vec::new();
        let mut inp = action_dim + td + cond_dim;
        for i in 0..3 {
            hidden.push(ortho_linear(p / format!("hidden{i}"), inp, hid));
            inp = hid;
        }
        let out = ortho_linear(p / "out", hid, action_dim);
        ConsistencyPolicy {
            trunk,
            time1,
            time2,
            hidden,
            out,
            time_dim: td,
            action_dim,
            sigma_min: cfg.method.sigma_min,
            sigma_max: cfg.method.sigma_max,
            sigma_data: cfg.method.sigma_data,
            clamp: cfg.method.denoiser_clamp,
        }
    }

    /// The state h the policy is conditioned on: trunk(h) = tanh(LN(W h)) or h itself.
    pub fn condition(&self, h: &Tensor) -> Tensor {
        match &self.trunk {
            Some((lin, ln)) => trunk_linear(h, lin).apply(ln).tanh(),
            None => h.to_kind(self.out.ws.kind()),
        }
    }

    /// Sinusoidal embedding of t [B, 1]: [sin(t f_j), cos(t f_j)], f_j = 10000^(-j/(half-1)).
    fn time_embedding(&self, t: &Tensor) -> Tensor {
        let half = self.time_dim / 2;
        let scale = (10000f64).ln() / (half - 1) as f64;
        let freqs = (Tensor::arange(half, (t.kind(), t.device())) * (-scale)).exp();
        let arg = t * freqs.view([1, half]);
        Tensor::cat(&[arg.sin(), arg.cos()], 1)
    }

    /// The conditioning's share of the first hidden layer (see [`Projected`]).
    pub fn project(&self, cond: &Tensor) -> Projected {
        let w = &self.hidden[0].ws;
        let xt = self.action_dim + self.time_dim;
        let pad = Tensor::zeros([cond.size()[0], xt], (cond.kind(), cond.device()));
        Projected {
            proj: Tensor::cat(&[pad, cond.shallow_clone()], 1).matmul(&w.tr()),
            w_xt: w.narrow(1, 0, xt),
        }
    }

    /// D(x, s | cond) = clamp(c_out F(c_in x, t(s), cond) + c_skip x, -1, 1), with `sigma` [B, 1]
    /// (the clamp's gradient as `denoiser_clamp` says).
    /// Also returns the activations of the three hidden layers (for the dormant ratio).
    pub fn denoise_with_hidden(
        &self,
        cond: &Tensor,
        x: &Tensor,
        sigma: &Tensor,
    ) -> (Tensor, Vec<Tensor>) {
        self.denoise_projected(&self.project(cond), x, sigma)
    }

    /// [`ConsistencyPolicy::denoise_with_hidden`] with the conditioning already projected by
    /// [`ConsistencyPolicy::project`].
    pub fn denoise_projected(
        &self,
        proj: &Projected,
        x: &Tensor,
        sigma: &Tensor,
    ) -> (Tensor, Vec<Tensor>) {
        let sd2 = self.sigma_data * self.sigma_data;
        let s_rel = sigma - self.sigma_min;
        let c_skip = (s_rel.square() + sd2).reciprocal() * sd2;
        let c_out = &s_rel * self.sigma_data * (sigma.square() + sd2).rsqrt();
        let c_in = (sigma.square() + sd2).rsqrt();
        let t = (sigma + 1e-44).log() * 250.0;
        let temb = mish(&self.time_embedding(&t).apply(&self.time1)).apply(&self.time2);
        // hidden0([c_in x, t_emb, cond]) = [c_in x, t_emb] W_xt^T + cond W_c^T + b.
        let first = &self.hidden[0];
        let mut y = Tensor::cat(&[x * &c_in, temb], 1).matmul(&proj.w_xt.tr()) + &proj.proj;
        if let Some(bias) = &first.bs {
            y += bias;
        }
        let mut y = mish(&y);
        let mut acts = Vec::with_capacity(self.hidden.len());
        acts.push(y.shallow_clone());
        for l in &self.hidden[1..] {
            y = mish(&y.apply(l));
            acts.push(y.shallow_clone());
        }
        let d = c_out * y.apply(&self.out) + c_skip * x;
        let out = match self.clamp {
            DenoiserClamp::Hard => d.clamp(-1.0, 1.0),
            DenoiserClamp::StraightThrough => {
                let clamped = d.clamp(-1.0, 1.0).detach();
                &d - d.detach() + clamped
            }
        };
        (out, acts)
    }

    /// The denoiser D(x, s | cond) with `sigma` [B, 1].
    pub fn denoise(&self, cond: &Tensor, x: &Tensor, sigma: &Tensor) -> Tensor {
        self.denoise_with_hidden(cond, x, sigma).0
    }

    /// One-step sampling: x_T = sigma_max z, action = D(x_T, sigma_max | cond). `z` ~ N(0, I).
    pub fn sample_with_hidden(&self, cond: &Tensor, z: &Tensor) -> (Tensor, Vec<Tensor>) {
        let b = z.size()[0];
        let sigma = Tensor::full([b, 1], self.sigma_max, (z.kind(), z.device()));
        self.denoise_with_hidden(cond, &(z * self.sigma_max), &sigma)
    }

    /// One-step sampling from a projected conditioning (see [`ConsistencyPolicy::project`]).
    pub fn sample_projected(&self, proj: &Projected, z: &Tensor) -> (Tensor, Vec<Tensor>) {
        let b = z.size()[0];
        let sigma = Tensor::full([b, 1], self.sigma_max, (z.kind(), z.device()));
        self.denoise_projected(proj, &(z * self.sigma_max), &sigma)
    }

    /// One-step sampling (see [`ConsistencyPolicy::sample_with_hidden`]).
    pub fn sample(&self, cond: &Tensor, z: &Tensor) -> Tensor {
        self.sample_with_hidden(cond, z).0
    }
}

/// The consistency loss L_c of eq. 7 for proxy actions `a` [B, A], levels `k` [B] (i64 in
/// 0..N-2) and noise `z` [B, A]: x_k = a + s_k z, x_{k+1} by one Euler step of the PF-ODE,
/// L_c = mean_b w(s_k) mean_a (D_theta(x_k, s_k) - sg(D_target(x_{k+1}, s_{k+1})))^2.
/// `(policy, cond)` is the online network and its conditioning; `(target, target_cond)` gives
/// the stop-gradient target.
pub fn consistency_loss(
    (policy, cond): (&ConsistencyPolicy, &Tensor),
    (target, target_cond): (&ConsistencyPolicy, &Tensor),
    sched: &Schedule,
    a: &Tensor,
    k: &[i64],
    z: &Tensor,
) -> Tensor {
    let (kind, dev) = (a.kind(), a.device());
    let b = k.len() as i64;
    let col = |v: Vec<f64>| {
        Tensor::from_slice(&v)
            .view([b, 1])
            .to_kind(kind)
            .to_device(dev)
    };
    let s_k = col(k.iter().map(|&i| sched.sigmas[i as usize]).collect());
    let s_k1 = col(k.iter().map(|&i| sched.sigmas[i as usize + 1]).collect());
    let w = col(k
        .iter()
        .map(|&i| loss_weight(sched.sigmas[i as usize], sched.sigma_data))
        .collect());
    let proj = policy.project(cond);
    let target_proj = tch::no_grad(|| target.project(target_cond));
    consistency_loss_at(
        (policy, &proj),
        (target, &target_proj),
        a,
        &s_k,
        &s_k1,
        &w,
        z,
    )
}

/// L_c of [`consistency_loss`] with the conditionings projected ([`ConsistencyPolicy::project`])
/// and the per-sample noise levels given as tensors: `s_k`, `s_k1` = s_{k+1} and `w` = w(s_k),
/// each [B, 1] on the device of `a`.
pub fn consistency_loss_at(
    (policy, proj): (&ConsistencyPolicy, &Projected),
    (target, target_proj): (&ConsistencyPolicy, &Projected),
    a: &Tensor,
    s_k: &Tensor,
    s_k1: &Tensor,
    w: &Tensor,
    z: &Tensor,
) -> Tensor {
    let kind = a.kind();
    let x_k = a + s_k * z;
    let x_k1 = &x_k + (&x_k - a) / s_k * (s_k1 - s_k);
    let d_target = tch::no_grad(|| target.denoise_projected(target_proj, &x_k1, s_k1).0);
    let d = policy.denoise_projected(proj, &x_k, s_k).0;
    let per_sample = (d - d_target).square().mean_dim(1, true, kind);
    (w * per_sample).mean(kind)
}
