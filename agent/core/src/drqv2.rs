//! DrQ-v2 (Yarats et al. 2021), the paper's main baseline, on the same encoder, augmentation,
//! replay and loop as CP3ER: a deterministic actor with scheduled, clipped Gaussian noise, and a
//! twin Q critic whose target is the minimum of the two target heads. As its release (`drqv2.py`):
//! `update_critic` (encoder and critic), then `update_actor` (encoder output detached), then the
//! soft update of the target critic.
use std::path::Path;
use tch::{nn, Device, Kind, Tensor};

use crate::adam::Adam;
use crate::agent::{soft_update, UpdateMetrics};
use crate::augment::random_shift;
use crate::checkpoint::{Common, StateReader, StateWriter};
use crate::config::{parse_schedule, Config};
use crate::consistency::ortho_linear;
use crate::encoder::trunk_linear;
use crate::encoder::Encoder;
use crate::noise::{self, AgentRng};
use crate::replay::Batch;
use crate::setup::{adam, Setup};
use crate::{Error, ObsSpec, Result};

/// Checkpoint format tag of a DrQ-v2 agent.
pub const FORMAT: &str = "cp3er-drqv2-checkpoint-v1";

/// Clamp bound of DrQ-v2's TruncatedNormal: actions stay in [-1 + 1e-6, 1 - 1e-6].
const ACTION_EPS: f64 = 1e-6;

/// DrQ-v2's trunk Linear(repr -> feature) + LayerNorm + Tanh, shared by its actor and critic.
#[derive(Debug)]
struct Trunk(nn::Linear, nn::LayerNorm);

impl Trunk {
    fn new(p: &nn::Path, repr: i64, f: i64) -> Trunk {
        Trunk(
            ortho_linear(p / "trunk", repr, f),
            nn::layer_norm(p / "trunk_ln", vec![f], Default::default()),
        )
    }
    fn forward(&self, h: &Tensor) -> Tensor {
        trunk_linear(h, &self.0).apply(&self.1).tanh()
    }
}

/// Linear -> ReLU -> Linear -> ReLU -> Linear.
#[derive(Debug)]
struct Mlp(nn::Linear, nn::Linear, nn::Linear);

impl Mlp {
    fn new(p: &nn::Path, i: i64, h: i64, o: i64) -> Mlp {
        Mlp(
            ortho_linear(p / "l1", i, h),
            ortho_linear(p / "l2", h, h),
            ortho_linear(p / "l3", h, o),
        )
    }
    fn forward(&self, x: &Tensor) -> Tensor {
        x.apply(&self.0).relu().apply(&self.1).relu().apply(&self.2)
    }
}

/// The deterministic actor mu(h) = tanh(MLP(trunk(h))).
#[derive(Debug)]
pub struct Actor {
    trunk: Trunk,
    policy: Mlp,
}

impl Actor {
    fn new(p: &nn::Path, cfg: &Config, repr: i64, a: i64) -> Actor {
        let (f, h) = (cfg.method.feature_dim as i64, cfg.method.hidden_dim as i64);
        Actor {
            trunk: Trunk::new(p, repr, f),
            policy: Mlp::new(&(p / "policy"), f, h, a),
        }
    }
    /// The mean action mu(h) in (-1, 1).
    pub fn mean(&self, h: &Tensor) -> Tensor {
        self.policy.forward(&self.trunk.forward(h)).tanh()
    }
}

/// The twin critic Q1, Q2 on [trunk(h), a].
#[derive(Debug)]
pub struct TwinCritic {
    trunk: Trunk,
    q1: Mlp,
    q2: Mlp,
}

impl TwinCritic {
    pub(crate) fn new(p: &nn::Path, cfg: &Config, repr: i64, a: i64) -> TwinCritic {
        let (f, h) = (cfg.method.feature_dim as i64, cfg.method.hidden_dim as i64);
        TwinCritic {
            trunk: Trunk::new(p, repr, f),
            q1: Mlp::new(&(p / "q1"), f + a, h, 1),
            q2: Mlp::new(&(p / "q2"), f + a, h, 1),
        }
    }
    /// (Q1, Q2), each [B, 1].
    pub fn forward(&self, h: &Tensor, a: &Tensor) -> (Tensor, Tensor) {
        let x = Tensor::cat(&[self.trunk.forward(h), a.shallow_clone()], 1);
        (self.q1.forward(&x), self.q2.forward(&x))
    }
    /// Q1 alone, [B, 1] (the second head not computed).
    pub fn first(&self, h: &Tensor, a: &Tensor) -> Tensor {
        self.q1
            .forward(&Tensor::cat(&[self.trunk.forward(h), a.shallow_clone()], 1))
    }
}

/// A sample of DrQ-v2's TruncatedNormal(mu, std): mu + std * z with the noise clipped to
/// [-clip, clip] (`clip` None: unclipped), then clamped into the action box with a
/// straight-through gradient (the gradient of the sample is the gradient of mu).
pub fn truncated_sample(mu: &Tensor, std: f64, z: &Tensor, clip: Option<f64>) -> Tensor {
    let mut eps = z * std;
    if let Some(c) = clip {
        eps = eps.clamp(-c, c);
    }
    let x = mu + eps;
    let clamped = x.clamp(-1.0 + ACTION_EPS, 1.0 - ACTION_EPS).detach();
    &x - x.detach() + clamped
}

/// All the randomness of one DrQ-v2 update (CPU, f32 unless noted).
#[derive(Debug)]
pub struct DrqNoise {
    /// Random shifts (dy, dx) of obs and next_obs, i64 [B, 2] (pixel mode only).
    pub shift_obs: Option<Tensor>,
    pub shift_next: Option<Tensor>,
    /// Standard normals of the target policy's action noise, [B, A].
    pub next_z: Tensor,
    /// Standard normals of the actor update's action noise, [B, A].
    pub actor_z: Tensor,
}

/// The DrQ-v2 agent: encoder, actor, twin critic and its target, three Adams, step and RNG.
pub struct DrqV2 {
    pub(crate) cfg: Config,
    spec: ObsSpec,
    action_dim: usize,
    device: Device,
    kind: Kind,
    enc_vs: nn::VarStore,
    encoder: Option<Encoder>,
    actor_vs: nn::VarStore,
    actor: Actor,
    critic_vs: nn::VarStore,
    critic: TwinCritic,
    critic_target_vs: nn::VarStore,
    critic_target: TwinCritic,
    enc_opt: Adam,
    actor_opt: Adam,
    critic_opt: Adam,
    schedule: (f64, f64, f64),
    rng: AgentRng,
    /// The loop's agent step, which the exploration schedule reads.
    step: u64,
    updates: u64,
    skipped_in_a_row: u64,
}

fn finite(t: &Tensor, grads: &[Tensor]) -> bool {
    let bad = grads
        .iter()
        .filter(|g| g.defined())
        .any(|g| !bool::try_from(g.isfinite().all()).unwrap_or(false));
    !bad && bool::try_from(t.isfinite().all()).unwrap_or(false)
}

impl DrqV2 {
    /// A fresh agent for `spec` and `action_dim` actions in [-1, 1]; `seed` seeds the weight init
    /// and the agent's RNG.
    pub fn new(
        cfg: &Config,
        spec: ObsSpec,
        action_dim: usize,
        device: Device,
        seed: u64,
    ) -> Result<DrqV2> {
        // Init order: encoder, actor, critic, target critic.
        let s = Setup::new(cfg, spec, action_dim, device, seed)?;
        // Validated by `Setup::new`: cannot fail here.
        let schedule = parse_schedule(&cfg.drqv2.stddev_schedule).map_err(Error::Config)?;
        let (repr, a) = (s.repr_dim, action_dim as i64);
        let (actor_vs, actor) = s.network(|p| Actor::new(p, cfg, repr, a));
        let (critic_vs, critic) = s.network(|p| TwinCritic::new(p, cfg, repr, a));
        let (critic_target_vs, critic_target) =
            s.target(&critic_vs, |p| TwinCritic::new(p, cfg, repr, a))?;
        Ok(DrqV2 {
            cfg: cfg.clone(),
            spec,
            action_dim,
            device,
            kind: Kind::Float,
            enc_opt: adam(cfg, &s.enc_vs),
            actor_opt: adam(cfg, &actor_vs),
            critic_opt: adam(cfg, &critic_vs),
            enc_vs: s.enc_vs,
            encoder: s.encoder,
            actor_vs,
            actor,
            critic_vs,
            critic,
            critic_target_vs,
            critic_target,
            schedule,
            rng: noise::rng_from_seed(seed ^ 0xd1c0_2e71_5a3b_9f01),
            step: 0,
            updates: 0,
            skipped_in_a_row: 0,
        })
    }

    /// The config.
    pub fn config(&self) -> &Config {
        &self.cfg
    }
    /// The observation spec.
    pub fn obs_spec(&self) -> ObsSpec {
        self.spec
    }
    /// The action dimension.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }
    /// Updates done so far.
    pub fn num_updates(&self) -> u64 {
        self.updates
    }
    /// Sets the agent step the exploration schedule reads (the loop's counter).
    pub fn set_step(&mut self, step: u64) {
        self.step = step;
    }
    /// True when `max_skipped_in_a_row` non-finite updates in a row happened.
    pub fn should_stop(&self) -> bool {
        self.cfg.schedule.max_skipped_in_a_row > 0
            && self.skipped_in_a_row >= self.cfg.schedule.max_skipped_in_a_row
    }

    /// The exploration std at the current step: `linear(init, final, duration)`.
    pub fn stddev(&self) -> f64 {
        let (a, b, d) = self.schedule;
        let mix = (self.step as f64 / d).clamp(0.0, 1.0);
        (1.0 - mix) * a + mix * b
    }

    /// Switches every network and optimizer state to `kind` (Double for reference checks).
    pub fn set_kind(&mut self, kind: Kind) {
        for vs in [
            &mut self.enc_vs,
            &mut self.actor_vs,
            &mut self.critic_vs,
            &mut self.critic_target_vs,
        ] {
            vs.set_kind(kind);
        }
        for opt in [&mut self.enc_opt, &mut self.actor_opt, &mut self.critic_opt] {
            for t in opt.m.iter_mut().chain(opt.v.iter_mut()) {
                *t = t.to_kind(kind);
            }
        }
        self.kind = kind;
    }

    /// Named variables, prefixed `encoder.`, `actor.`, `critic.`, `critic_target.`, sorted.
    pub fn named_weights(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (prefix, vs) in [
            ("encoder", &self.enc_vs),
            ("actor", &self.actor_vs),
            ("critic", &self.critic_vs),
            ("critic_target", &self.critic_target_vs),
        ] {
            let mut v: Vec<_> = vs.variables().into_iter().collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            out.extend(v.into_iter().map(|(n, t)| (format!("{prefix}.{n}"), t)));
        }
        out
    }

    fn dev(&self, t: &Tensor) -> Tensor {
        t.to_device(self.device).to_kind(self.kind)
    }

    /// Encoder output of (optionally shifted) pixels, or the state itself.
    fn features(&self, obs: &Tensor, shift: Option<&Tensor>) -> Tensor {
        let x = self.dev(obs);
        match &self.encoder {
            Some(e) => e.forward(&match shift {
                Some(s) => random_shift(&x, s),
                None => x,
            }),
            None => x,
        }
    }

    /// Actions for a batch of observations: mu in evaluation, mu + std(step) z clamped to the
    /// box in training (DrQ-v2's `act`). f32 [B, action_dim] on the CPU.
    pub fn act(&mut self, obs: &Tensor, eval: bool) -> Tensor {
        let b = obs.size()[0];
        let z = noise::normals(&mut self.rng, b as usize * self.action_dim);
        let z = noise::to_tensor(&z, &[b, self.action_dim as i64], self.kind, self.device);
        let std = self.stddev();
        tch::no_grad(|| {
            let mu = self.actor.mean(&self.features(obs, None));
            let a = if eval {
                mu
            } else {
                truncated_sample(&mu, std, &z, None)
            };
            a.to_kind(Kind::Float).to_device(Device::Cpu)
        })
    }

    /// Draws the randomness of one update for a batch of `b`.
    pub fn draw_noise(&mut self, b: usize) -> DrqNoise {
        let (bi, a) = (b as i64, self.action_dim);
        let pad = self.cfg.method.shift_pad;
        let rng = &mut self.rng;
        let mut shift = || Tensor::from_slice(&noise::ints(rng, 2 * b, -pad, pad)).view([bi, 2]);
        let (shift_obs, shift_next) = if self.encoder.is_some() {
            (Some(shift()), Some(shift()))
        } else {
            (None, None)
        };
        let next_z = Tensor::from_slice(&noise::normals(&mut self.rng, b * a)).view([bi, a as i64]);
        let actor_z =
            Tensor::from_slice(&noise::normals(&mut self.rng, b * a)).view([bi, a as i64]);
        DrqNoise {
            shift_obs,
            shift_next,
            next_z,
            actor_z,
        }
    }

    /// One update on `batch` with noise from the agent's RNG.
    pub fn update(&mut self, batch: &Batch) -> UpdateMetrics {
        let noise = self.draw_noise(batch.action.size()[0] as usize);
        self.update_with_noise(batch, &noise)
    }

    /// update_critic: y = r + discount min(Q'_1, Q'_2)(h', a'), a' the clipped-noise target
    /// action; loss = MSE(Q1, y) + MSE(Q2, y); encoder and critic step on it. Returns the
    /// (undetached) h, the metrics and the gradients (encoder's, then critic's).
    fn update_critic(
        &mut self,
        batch: &Batch,
        n: &DrqNoise,
    ) -> (Tensor, [f64; 2], bool, Vec<Tensor>) {
        let std = self.stddev();
        let clip = Some(self.cfg.drqv2.stddev_clip);
        let h = self.features(&batch.obs, n.shift_obs.as_ref());
        let target = tch::no_grad(|| {
            let next_h = self.features(&batch.next_obs, n.shift_next.as_ref());
            let mu = self.actor.mean(&next_h);
            let next_a = truncated_sample(&mu, std, &self.dev(&n.next_z), clip);
            let (t1, t2) = self.critic_target.forward(&next_h, &next_a);
            self.dev(&batch.reward) + self.dev(&batch.discount) * t1.minimum(&t2)
        });
        let (q1, q2) = self.critic.forward(&h, &self.dev(&batch.action));
        let loss =
            q1.mse_loss(&target, tch::Reduction::Mean) + q2.mse_loss(&target, tch::Reduction::Mean);
        let mut params = self.enc_opt.tensors();
        let n_enc = params.len();
        params.extend(self.critic_opt.tensors());
        let grads = Tensor::run_backward(&[&loss], &params, false, false);
        let ok = finite(&loss, &grads);
        if ok {
            self.enc_opt.step(&grads[..n_enc]);
            self.critic_opt.step(&grads[n_enc..]);
        }
        let mean_q = q1.detach().mean(self.kind).double_value(&[]);
        (h, [loss.double_value(&[]), mean_q], !ok, grads)
    }

    /// update_actor: loss = -mean min(Q1, Q2)(h, a), a = mu(h) + clipped noise, h detached.
    /// Returns [loss, Q], whether the step was skipped, and the actor's gradients.
    fn update_actor(&mut self, h: &Tensor, n: &DrqNoise) -> ([f64; 2], bool, Vec<Tensor>) {
        let h = h.detach();
        let mu = self.actor.mean(&h);
        let z = self.dev(&n.actor_z);
        let a = truncated_sample(&mu, self.stddev(), &z, Some(self.cfg.drqv2.stddev_clip));
        let (q1, q2) = self.critic.forward(&h, &a);
        let q = q1.minimum(&q2).mean(self.kind);
        let loss = -&q;
        let grads = Tensor::run_backward(&[&loss], &self.actor_opt.tensors(), false, false);
        let ok = finite(&loss, &grads);
        if ok {
            self.actor_opt.step(&grads);
        }
        ([loss.double_value(&[]), q.double_value(&[])], !ok, grads)
    }

    /// One update with given noise: critic, actor, soft update of the target critic.
    pub fn update_with_noise(&mut self, batch: &Batch, noise: &DrqNoise) -> UpdateMetrics {
        self.update_steps(batch, noise).0
    }

    /// [`DrqV2::update_with_noise`], also returning the gradients it stepped on: the encoder's
    /// and the critic's from the critic loss, then the actor's from the actor loss, in the
    /// optimizers' parameter order.
    fn update_steps(&mut self, batch: &Batch, noise: &DrqNoise) -> (UpdateMetrics, Vec<Tensor>) {
        let (h, [critic_loss, mean_q], critic_skipped, cg) = self.update_critic(batch, noise);
        let ([actor_loss, actor_q], actor_skipped, ag) = self.update_actor(&h, noise);
        soft_update(&self.critic_target_vs, &self.critic_vs, self.cfg.method.tau);
        self.updates += 1;
        if critic_skipped || actor_skipped {
            self.skipped_in_a_row += 1;
            tracing::warn!(
                update = self.updates,
                "non-finite loss or gradient: step skipped"
            );
        } else {
            self.skipped_in_a_row = 0;
        }
        let m = UpdateMetrics {
            update: self.updates,
            critic_loss,
            mean_q,
            actor_q,
            consistency_loss: f64::NAN,
            actor_loss,
            critic_std: f64::NAN,
            dormant_ratio: None,
            critic_skipped,
            actor_skipped,
            skipped_in_a_row: self.skipped_in_a_row,
        };
        (m, cg.into_iter().chain(ag).collect())
    }

    /// [`DrqV2::update_with_noise`], also returning the gradients it stepped on, named like
    /// [`DrqV2::named_weights`] (encoder and critic from the critic loss, actor from the actor
    /// loss): a hook of the `introspection` feature for the reference test, not part of the API.
    #[cfg(feature = "introspection")]
    pub fn update_with_grads(
        &mut self,
        batch: &Batch,
        noise: &DrqNoise,
    ) -> (UpdateMetrics, Vec<(String, Tensor)>) {
        let (m, grads) = self.update_steps(batch, noise);
        let mut names = Vec::new();
        for (prefix, opt) in [
            ("encoder", &self.enc_opt),
            ("critic", &self.critic_opt),
            ("actor", &self.actor_opt),
        ] {
            names.extend(opt.params.iter().map(|(n, _)| format!("{prefix}.{n}")));
        }
        (m, names.into_iter().zip(grads).collect())
    }

    /// Saves weights, Adam states, counters, RNG and config (and the caller's `extra`) to `path`.
    pub fn save(&self, path: impl AsRef<Path>, extra: &serde_json::Value) -> Result<()> {
        let mut w = StateWriter::new(FORMAT, self.named_weights());
        w.adam("encoder", &self.enc_opt);
        w.adam("actor", &self.actor_opt);
        w.adam("critic", &self.critic_opt);
        let common = Common {
            cfg: self.cfg.clone(),
            spec: self.spec,
            action_dim: self.action_dim,
            updates: self.updates,
            skipped_in_a_row: self.skipped_in_a_row,
        };
        w.common(&common, &self.rng, extra);
        w.write(path.as_ref())
    }

    /// Loads a checkpoint written by [`DrqV2::save`]; returns the agent and its `extra`.
    pub fn load(path: impl AsRef<Path>, device: Device) -> Result<(DrqV2, serde_json::Value)> {
        let r = StateReader::open(path.as_ref(), FORMAT)?;
        let c = r.common()?;
        let mut agent = DrqV2::new(&c.cfg, c.spec, c.action_dim, device, 0)?;
        r.weights(agent.named_weights())?;
        r.adam("encoder", &mut agent.enc_opt)?;
        r.adam("actor", &mut agent.actor_opt)?;
        r.adam("critic", &mut agent.critic_opt)?;
        agent.updates = c.updates;
        agent.skipped_in_a_row = c.skipped_in_a_row;
        agent.rng = r.rng()?;
        Ok((agent, r.extra()?))
    }
}
