//! A Gaussian maximum-entropy actor-critic (SAC, Haarnoja et al. 2018, as in CleanRL's
//! `sac_continuous_action.py`): the "MaxEnt GP" baseline of the bandit. Tanh-squashed Gaussian
//! policy, twin Q networks, temperature tuned to a target entropy of -action_dim.
//!
//! Written for one-step tasks (the bandit): the Q target is the reward plus `discount` times
//! the soft value of the next state, and the bandit's discount is 0, so no target networks.
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

/// Bounds of the policy's log standard deviation (CleanRL's).
const LOG_STD_MIN: f64 = -5.0;
const LOG_STD_MAX: f64 = 2.0;

/// Settings of the Gaussian agent (the bandit's shared ones are passed in).
#[derive(Clone, Debug)]
pub struct GaussianConfig {
    /// Hidden width of the two-layer ReLU MLPs of the actor and the critics.
    pub hidden_dim: i64,
    /// Adam learning rate of actor, critics and temperature.
    pub lr: f64,
    /// Initial temperature alpha.
    pub init_alpha: f64,
}

/// Gaussian policy, twin critics, learned temperature and their optimizers.
pub struct GaussianAgent {
    actor: nn::Sequential,
    q1: nn::Sequential,
    q2: nn::Sequential,
    log_alpha: Tensor,
    actor_opt: nn::Optimizer,
    critic_opt: nn::Optimizer,
    alpha_opt: nn::Optimizer,
    _vs: (nn::VarStore, nn::VarStore, nn::VarStore),
    action_dim: i64,
    target_entropy: f64,
}

/// Metrics of one update.
#[derive(Clone, Copy, Debug, Default)]
pub struct GaussianMetrics {
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    pub entropy: f64,
}

fn mlp(p: &nn::Path, inp: i64, hid: i64, out: i64) -> nn::Sequential {
    nn::seq()
        .add(nn::linear(p / "l0", inp, hid, Default::default()))
        .add_fn(|x| x.relu())
        .add(nn::linear(p / "l1", hid, hid, Default::default()))
        .add_fn(|x| x.relu())
        .add(nn::linear(p / "l2", hid, out, Default::default()))
}

impl GaussianAgent {
    /// A fresh agent; `seed` seeds torch's generator (weights and the policy's noise).
    pub fn new(cfg: &GaussianConfig, state_dim: i64, action_dim: i64, seed: u64) -> GaussianAgent {
        tch::manual_seed(seed as i64);
        let dev = Device::Cpu;
        let (avs, cvs, tvs) = (
            nn::VarStore::new(dev),
            nn::VarStore::new(dev),
            nn::VarStore::new(dev),
        );
        let h = cfg.hidden_dim;
        let actor = mlp(&(avs.root() / "actor"), state_dim, h, 2 * action_dim);
        let q1 = mlp(&(cvs.root() / "q1"), state_dim + action_dim, h, 1);
        let q2 = mlp(&(cvs.root() / "q2"), state_dim + action_dim, h, 1);
        let log_alpha = tvs
            .root()
            .var("log_alpha", &[1], nn::Init::Const(cfg.init_alpha.ln()));
        let adam = |vs: &nn::VarStore| {
            nn::Adam::default()
                .build(vs, cfg.lr)
                .expect("Adam on a fresh var store")
        };
        GaussianAgent {
            actor_opt: adam(&avs),
            critic_opt: adam(&cvs),
            alpha_opt: adam(&tvs),
            actor,
            q1,
            q2,
            log_alpha,
            _vs: (avs, cvs, tvs),
            action_dim,
            target_entropy: -(action_dim as f64),
        }
    }

    /// Reparameterized sample of the squashed Gaussian: (action in (-1, 1), log-probability).
    fn sample(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let out = self.actor.forward(obs);
        let parts = out.split(self.action_dim, 1);
        // CleanRL's smooth squashing of log_std into [LOG_STD_MIN, LOG_STD_MAX] (a hard clamp
        // would leave a saturated std without gradient).
        let log_std = (parts[1].tanh() + 1.0) * (0.5 * (LOG_STD_MAX - LOG_STD_MIN)) + LOG_STD_MIN;
        let mean = &parts[0];
        let std = log_std.exp();
        let eps = mean.randn_like();
        let u = mean + &std * &eps;
        let a = u.tanh();
        let log_prob = (eps.square() * -0.5 - &log_std - 0.5 * (2.0 * std::f64::consts::PI).ln())
            - (-a.square() + (1.0 + 1e-6)).log();
        (
            a,
            log_prob.sum_dim_intlist([1i64].as_slice(), true, Kind::Float),
        )
    }

    /// Actions for a batch of states (sampled from the policy, as it explores and as the bandit
    /// measures its return), f32 [B, action_dim].
    pub fn act(&self, obs: &Tensor) -> Tensor {
        tch::no_grad(|| self.sample(obs).0)
    }

    fn q(&self, obs: &Tensor, a: &Tensor) -> (Tensor, Tensor) {
        let x = Tensor::cat(&[obs.shallow_clone(), a.shallow_clone()], 1);
        (self.q1.forward(&x), self.q2.forward(&x))
    }

    /// One SAC update on (obs, action, reward, discount, next_obs): critics, actor, temperature.
    pub fn update(
        &mut self,
        obs: &Tensor,
        action: &Tensor,
        reward: &Tensor,
        discount: &Tensor,
        next_obs: &Tensor,
    ) -> GaussianMetrics {
        let alpha = self.log_alpha.exp().detach();
        let target = tch::no_grad(|| {
            let (na, nlp) = self.sample(next_obs);
            let (t1, t2) = self.q(next_obs, &na);
            reward + discount * (t1.minimum(&t2) - &alpha * nlp)
        });
        let (q1, q2) = self.q(obs, action);
        let critic_loss =
            q1.mse_loss(&target, tch::Reduction::Mean) + q2.mse_loss(&target, tch::Reduction::Mean);
        self.critic_opt.backward_step(&critic_loss);

        let (a, log_prob) = self.sample(obs);
        let (q1, q2) = self.q(obs, &a);
        let actor_loss = (&alpha * &log_prob - q1.minimum(&q2)).mean(Kind::Float);
        self.actor_opt.backward_step(&actor_loss);
        // The critics got gradients from the actor loss; they are zeroed by their next step.

        let alpha_loss =
            -(&self.log_alpha * (log_prob.detach() + self.target_entropy)).mean(Kind::Float);
        self.alpha_opt.backward_step(&alpha_loss);
        GaussianMetrics {
            critic_loss: critic_loss.double_value(&[]),
            actor_loss: actor_loss.double_value(&[]),
            alpha: alpha.double_value(&[0]),
            entropy: -log_prob.mean(Kind::Float).double_value(&[]),
        }
    }
}
