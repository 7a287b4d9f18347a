//! The mixture-of-Gaussians critic Z_phi(s, a) and its loss, eq. 9 (one network, no twin Q).
use tch::{nn, Kind, Tensor};

use crate::config::{Config, CriticKind};
use crate::consistency::ortho_linear;
use crate::drqv2::TwinCritic;
use crate::encoder::trunk_linear;

/// A batch of K-component Gaussian mixtures over the value: each of shape [B, K].
#[derive(Debug)]
pub struct Mog {
    /// Component means mu_k.
    pub mu: Tensor,
    /// Component standard deviations sigma_k.
    pub sigma: Tensor,
    /// Mixture log-weights log softmax(logits)_k.
    pub log_w: Tensor,
}

impl Mog {
    /// The Q value: the mixture mean sum_k w_k mu_k, [B, 1].
    pub fn mean(&self) -> Tensor {
        (self.log_w.exp() * &self.mu).sum_dim_intlist(1, true, self.mu.kind())
    }

    /// The mixture's variance sum_k w_k (sigma_k^2 + mu_k^2) - mean^2, [B, 1].
    pub fn variance(&self) -> Tensor {
        let w = self.log_w.exp();
        let second = (&w * (self.sigma.square() + self.mu.square())).sum_dim_intlist(
            1,
            true,
            self.mu.kind(),
        );
        second - self.mean().square()
    }

    /// log p(y) = logsumexp_k (log w_k + log N(y; mu_k, sigma_k)) for `y` [B, M], giving [B, M].
    pub fn log_prob(&self, y: &Tensor) -> Tensor {
        let y = y.unsqueeze(2);
        let mu = self.mu.unsqueeze(1);
        let sigma = self.sigma.unsqueeze(1);
        let log_n = ((y - mu) / &sigma).square() * (-0.5)
            - sigma.log()
            - 0.5 * (2.0 * std::f64::consts::PI).ln();
        (log_n + self.log_w.unsqueeze(1)).logsumexp([2], false)
    }

    /// Draws M samples per mixture by inverse CDF: component = #{k : cdf_k < u}, value
    /// mu_c + sigma_c eps. `u` [B, M] uniform in [0, 1), `eps` [B, M] standard normal.
    pub fn sample(&self, u: &Tensor, eps: &Tensor) -> Tensor {
        let k = self.mu.size()[1];
        let cdf = self.log_w.exp().cumsum(1, self.mu.kind());
        let comp =
            cdf.unsqueeze(1)
                .lt_tensor(&u.unsqueeze(2))
                .sum_dim_intlist(2, false, Kind::Int64);
        let comp = comp.clamp_max(k - 1);
        self.mu.gather(1, &comp, false) + self.sigma.gather(1, &comp, false) * eps
    }
}

/// The critic: trunk Linear + LayerNorm, then two Linear + LayerNorm + ReLU on [feature, action],
/// then heads for means, scales and logits.
#[derive(Debug)]
pub struct MogCritic {
    trunk: nn::Linear,
    trunk_ln: nn::LayerNorm,
    l1: nn::Linear,
    ln1: nn::LayerNorm,
    l2: nn::Linear,
    ln2: nn::LayerNorm,
    mu: nn::Linear,
    scale: nn::Linear,
    logits: nn::Linear,
    init_scale: f64,
    /// beta of the loss's beta-NLL weighting (0: eq. 9 as the paper has it).
    pub nll_beta: f64,
}

impl MogCritic {
    pub fn new(p: &nn::Path, cfg: &Config, repr_dim: i64, action_dim: i64) -> MogCritic {
        let f = cfg.method.feature_dim as i64;
        let h = cfg.method.hidden_dim as i64;
        let k = cfg.method.num_mixtures as i64;
        let ln = |name: &str, d: i64| nn::layer_norm(p / name, vec![d], Default::default());
        MogCritic {
            trunk: ortho_linear(p / "trunk", repr_dim, f),
            trunk_ln: ln("trunk_ln", f),
            l1: ortho_linear(p / "l1", f + action_dim, h),
            ln1: ln("ln1", h),
            l2: ortho_linear(p / "l2", h, h),
            ln2: ln("ln2", h),
            mu: ortho_linear(p / "mu", h, k),
            scale: ortho_linear(p / "scale", h, k),
            logits: ortho_linear(p / "logits", h, k),
            init_scale: cfg.method.critic_init_scale,
            nll_beta: 0.0,
        }
    }

    /// Z_phi(h, a): sigma_k = init_scale * softplus(s_k) / softplus(0) + 1e-4.
    pub fn forward(&self, h: &Tensor, a: &Tensor) -> Mog {
        let f = trunk_linear(h, &self.trunk).apply(&self.trunk_ln);
        let x = Tensor::cat(&[f, a.shallow_clone()], 1);
        let x = x.apply(&self.l1).apply(&self.ln1).relu();
        let x = x.apply(&self.l2).apply(&self.ln2).relu();
        let softplus0 = std::f64::consts::LN_2;
        let sigma = x.apply(&self.scale).softplus() * (self.init_scale / softplus0) + 1e-4;
        Mog {
            mu: x.apply(&self.mu),
            sigma,
            log_w: x.apply(&self.logits).log_softmax(1, x.kind()),
        }
    }
}

/// The critic loss of eq. 9: -mean_{b,i} log Z_online(y_i | h, a), y_i = r + discount z'_i.
/// `reward`, `discount` [B, 1]; `target_samples` z' [B, M] (no gradient).
pub fn critic_loss(
    online: &Mog,
    reward: &Tensor,
    discount: &Tensor,
    target_samples: &Tensor,
) -> Tensor {
    let y = (reward + discount * target_samples).detach();
    -online.log_prob(&y).mean(y.kind())
}

/// CP3ER's critic, as the config's `critic` says: the MoG of eq. 9 (the method) or DrQ-v2's twin
/// Q (an ablation, not in the paper).
#[derive(Debug)]
pub enum Critic {
    /// Z_phi of eq. 9.
    Mog(Box<MogCritic>),
    /// DrQ-v2's clipped double Q.
    TwinQ(Box<TwinCritic>),
    /// The twin critic's first head alone.
    SingleQ(Box<TwinCritic>),
}

impl Critic {
    pub fn new(p: &nn::Path, cfg: &Config, repr_dim: i64, action_dim: i64) -> Critic {
        match cfg.method.critic {
            CriticKind::Mog => {
                let mut c = MogCritic::new(p, cfg, repr_dim, action_dim);
                c.nll_beta = cfg.method.critic_nll_beta;
                Critic::Mog(Box::new(c))
            }
            CriticKind::TwinQ => {
                Critic::TwinQ(Box::new(TwinCritic::new(p, cfg, repr_dim, action_dim)))
            }
            CriticKind::SingleQ => {
                Critic::SingleQ(Box::new(TwinCritic::new(p, cfg, repr_dim, action_dim)))
            }
        }
    }

    /// Target values of (h', a') for the TD targets (no gradient): the MoG's M samples drawn with
    /// `u` and `eps` ([B, M] each), or the scalar Q [B, 1] (`q`) for the others.
    pub fn target_values(&self, h: &Tensor, a: &Tensor, u: &Tensor, eps: &Tensor) -> Tensor {
        match self {
            Critic::Mog(c) => c.forward(h, a).sample(u, eps),
            _ => self.q(h, a),
        }
    }

    /// The critic loss on targets `y` and the mean Q of (h, a): eq. 9's -mean log Z(y | h, a)
    /// (each transition's weighted by stopgrad(Var Z)^beta when `critic_nll_beta` > 0),
    /// twin Q's mse(Q1, y) + mse(Q2, y) with Q1's mean (as DrQ-v2 logs it), or mse(Q1, y).
    pub fn loss(&self, h: &Tensor, a: &Tensor, y: &Tensor, kind: Kind) -> (Tensor, Tensor) {
        let (loss, q, _) = self.loss_with_std(h, a, y, kind);
        (loss, q)
    }

    /// [`Critic::loss`], and for the MoG the mean over the batch of its standard deviation
    /// sqrt(Var Z(h, a)) (no gradient), the scale its likelihood divides the mean's error by.
    pub fn loss_with_std(
        &self,
        h: &Tensor,
        a: &Tensor,
        y: &Tensor,
        kind: Kind,
    ) -> (Tensor, Tensor, Option<Tensor>) {
        match self {
            Critic::Mog(c) => {
                let z = c.forward(h, a);
                let var = z.variance().detach().clamp_min(0.0);
                let lp = z.log_prob(y);
                let lp = if c.nll_beta > 0.0 {
                    lp * var.pow_tensor_scalar(c.nll_beta)
                } else {
                    lp
                };
                let std = var.sqrt().mean(kind);
                (-lp.mean(kind), z.mean().mean(kind), Some(std))
            }
            Critic::TwinQ(c) => {
                let (q1, q2) = c.forward(h, a);
                let mse = |q: &Tensor| q.mse_loss(y, tch::Reduction::Mean);
                (mse(&q1) + mse(&q2), q1.mean(kind), None)
            }
            Critic::SingleQ(c) => {
                let q1 = c.first(h, a);
                (q1.mse_loss(y, tch::Reduction::Mean), q1.mean(kind), None)
            }
        }
    }

    /// The value the actor maximizes in eq. 6, [B, 1]: the mixture mean, min(Q1, Q2), or Q1.
    pub fn q(&self, h: &Tensor, a: &Tensor) -> Tensor {
        match self {
            Critic::Mog(c) => c.forward(h, a).mean(),
            Critic::TwinQ(c) => {
                let (q1, q2) = c.forward(h, a);
                q1.minimum(&q2)
            }
            Critic::SingleQ(c) => c.first(h, a),
        }
    }
}
