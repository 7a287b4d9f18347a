//! The CP3ER agent: acting by one-step consistency sampling, and the update of Algorithms 2-3:
//! `update_critic` (encoder and critic on eq. 9), then `update_actor` (eq. 6, encoder output
//! detached), then the soft update of the targets.
use tch::{nn, Device, Kind, Tensor};

use crate::adam::Adam;
use crate::augment::random_shift;
use crate::config::{Config, ConsistencyTarget, Proxy};
use crate::consistency::{consistency_loss, ConsistencyPolicy, Schedule};
use crate::critic::{critic_loss, MogCritic};
use crate::dormant::dormant_ratio;
use crate::encoder::Encoder;
use crate::noise::{self, AgentRng};
use crate::replay::Batch;
use crate::{Error, ObsSpec, Result};

/// What one update reports.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct UpdateMetrics {
    /// Index of this update (1 for the first).
    pub update: u64,
    /// Critic loss of eq. 9 (negative log-likelihood of the targets).
    pub critic_loss: f64,
    /// Mean Q (mixture mean) of the replay actions, before the step.
    pub mean_q: f64,
    /// Mean Q of the policy's actions: the actor's Q term is minus this.
    pub actor_q: f64,
    /// Consistency loss L_c of eq. 7 (unweighted; weighted by eta in the actor loss).
    pub consistency_loss: f64,
    /// Actor loss of eq. 6: -actor_q + eta * consistency_loss.
    pub actor_loss: f64,
    /// Dormant ratio of the policy MLP's hidden layers, every `dormant_every` updates.
    pub dormant_ratio: Option<f64>,
    /// The critic step was skipped: non-finite loss or gradient.
    pub critic_skipped: bool,
    /// The actor step was skipped: non-finite loss or gradient.
    pub actor_skipped: bool,
    /// Updates in a row (ending with this one) with a skipped step; compare with
    /// `Config::max_skipped_in_a_row`.
    pub skipped_in_a_row: u64,
}

/// All the randomness of one update, drawn from the agent's RNG (CPU, f32 unless noted).
#[derive(Debug)]
pub struct UpdateNoise {
    /// Random shifts (dy, dx) of obs and next_obs, i64 [B, 2] (pixel mode only).
    pub shift_obs: Option<Tensor>,
    pub shift_next: Option<Tensor>,
    /// z of the ONE next action a' = D(sigma_max z, sigma_max | next_h), [B, A].
    pub next_action_z: Tensor,
    /// Uniforms choosing the mixture component of each of the M target samples, [B, M].
    pub target_u: Tensor,
    /// Standard normals of the M target samples, [B, M].
    pub target_eps: Tensor,
    /// z of the actor's action in the Q term, [B, A].
    pub actor_z: Tensor,
    /// Noise level index k of L_c, in 0..N-2, one per sample.
    pub k: Vec<i64>,
    /// z of L_c, [B, A].
    pub consistency_z: Tensor,
    /// Proxy actions uniform in [-1, 1] (proxy = uniform-action only), [B, A].
    pub proxy_action: Option<Tensor>,
}

/// The losses of one update at the current weights (for reference checks).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Losses {
    pub critic: f64,
    pub mean_q: f64,
    pub actor_q: f64,
    pub consistency: f64,
    pub actor: f64,
}

/// The CP3ER agent: encoder, MoG critic and target, consistency policy (and EMA copy), Adam
/// states, update counter and RNG.
pub struct Agent {
    pub(crate) cfg: Config,
    pub(crate) spec: ObsSpec,
    pub(crate) action_dim: usize,
    pub(crate) device: Device,
    pub(crate) kind: Kind,
    pub(crate) enc_vs: nn::VarStore,
    encoder: Option<Encoder>,
    pub(crate) critic_vs: nn::VarStore,
    critic: MogCritic,
    pub(crate) critic_target_vs: nn::VarStore,
    critic_target: MogCritic,
    pub(crate) actor_vs: nn::VarStore,
    actor: ConsistencyPolicy,
    pub(crate) actor_target_vs: Option<nn::VarStore>,
    actor_target: Option<ConsistencyPolicy>,
    pub(crate) enc_opt: Adam,
    pub(crate) critic_opt: Adam,
    pub(crate) actor_opt: Adam,
    sched: Schedule,
    pub(crate) rng: AgentRng,
    pub(crate) updates: u64,
    pub(crate) skipped: u64,
    pub(crate) skipped_in_a_row: u64,
}

fn sorted_vars(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<_> = vs.variables().into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Soft update target <- (1 - tau) target + tau online, variable by variable (Algorithms 2 and 3).
pub fn soft_update(target: &nn::VarStore, online: &nn::VarStore, tau: f64) {
    let on = online.variables();
    tch::no_grad(|| {
        for (name, mut t) in target.variables() {
            if let Some(o) = on.get(&name) {
                t.copy_(&(&t * (1.0 - tau) + o * tau));
            }
        }
    });
}

fn all_finite(loss: &Tensor, grads: &[Tensor]) -> bool {
    let mut ok = loss.isfinite().all();
    for g in grads {
        if g.defined() {
            ok = ok.logical_and(&g.isfinite().all());
        }
    }
    bool::try_from(ok).unwrap_or(false)
}

impl Agent {
    /// A fresh agent for observations `spec` and `action_dim` actions in [-1, 1] on `device`.
    /// `seed` seeds the weight init (torch's generator) and the agent's own RNG.
    pub fn new(
        cfg: &Config,
        spec: ObsSpec,
        action_dim: usize,
        device: Device,
        seed: u64,
    ) -> Result<Agent> {
        cfg.validate()?;
        if action_dim == 0 {
            return Err(Error::ObsSpec("action_dim must be > 0".into()));
        }
        // Weight init draws from torch's process-wide generator: hold it while seeding and
        // initializing so that agents built on several threads still get their seed's weights.
        let _init = crate::init_lock();
        tch::manual_seed(seed as i64);
        let a = action_dim as i64;
        let enc_vs = nn::VarStore::new(device);
        let (encoder, repr_dim) = match (spec.pixels, spec.state_dim) {
            (Some((c, h, w)), _) => {
                if h < 11 || w < 11 {
                    return Err(Error::ObsSpec(format!(
                        "images of {h}x{w} are too small (>= 11)"
                    )));
                }
                let e = Encoder::new(
                    &enc_vs.root(),
                    c as i64,
                    h as i64,
                    w as i64,
                    cfg.encoder_channels as i64,
                );
                let r = e.repr_dim;
                (Some(e), r)
            }
            (None, Some(d)) if d > 0 => (None, d as i64),
            _ => return Err(Error::ObsSpec("need pixels or a state_dim > 0".into())),
        };
        let critic_vs = nn::VarStore::new(device);
        let critic = MogCritic::new(&critic_vs.root(), cfg, repr_dim, a);
        let mut critic_target_vs = nn::VarStore::new(device);
        let critic_target = MogCritic::new(&critic_target_vs.root(), cfg, repr_dim, a);
        critic_target_vs.copy(&critic_vs)?;
        critic_target_vs.freeze();
        let actor_vs = nn::VarStore::new(device);
        let actor = ConsistencyPolicy::new(&actor_vs.root(), cfg, repr_dim, a);
        let (actor_target_vs, actor_target) = match cfg.consistency_target {
            ConsistencyTarget::Ema => {
                let mut vs = nn::VarStore::new(device);
                let p = ConsistencyPolicy::new(&vs.root(), cfg, repr_dim, a);
                vs.copy(&actor_vs)?;
                vs.freeze();
                (Some(vs), Some(p))
            }
            ConsistencyTarget::Online => (None, None),
        };
        let adam =
            |vs: &nn::VarStore| Adam::new(vs, cfg.lr, cfg.adam_beta1, cfg.adam_beta2, cfg.adam_eps);
        Ok(Agent {
            cfg: cfg.clone(),
            spec,
            action_dim,
            device,
            kind: Kind::Float,
            enc_opt: adam(&enc_vs),
            critic_opt: adam(&critic_vs),
            actor_opt: adam(&actor_vs),
            enc_vs,
            encoder,
            critic_vs,
            critic,
            critic_target_vs,
            critic_target,
            actor_vs,
            actor,
            actor_target_vs,
            actor_target,
            sched: Schedule::new(cfg),
            rng: noise::rng_from_seed(seed ^ 0x9e37_79b9_7f4a_7c15),
            updates: 0,
            skipped: 0,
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
    /// The device.
    pub fn device(&self) -> Device {
        self.device
    }
    /// Updates done so far.
    pub fn num_updates(&self) -> u64 {
        self.updates
    }
    /// Updates whose critic or actor step was skipped for a non-finite loss or gradient.
    pub fn num_skipped(&self) -> u64 {
        self.skipped
    }
    /// Skipped updates in a row, up to the last one.
    pub fn skipped_in_a_row(&self) -> u64 {
        self.skipped_in_a_row
    }
    /// True when `Config::max_skipped_in_a_row` (if non-zero) has been reached: the loop should
    /// checkpoint and stop.
    pub fn should_stop(&self) -> bool {
        self.cfg.max_skipped_in_a_row > 0 && self.skipped_in_a_row >= self.cfg.max_skipped_in_a_row
    }

    /// Switches every network and optimizer state to `kind` (Float by default; Double for
    /// reference checks).
    pub fn set_kind(&mut self, kind: Kind) {
        let mut stores: Vec<&mut nn::VarStore> = vec![
            &mut self.enc_vs,
            &mut self.critic_vs,
            &mut self.critic_target_vs,
            &mut self.actor_vs,
        ];
        if let Some(vs) = self.actor_target_vs.as_mut() {
            stores.push(vs);
        }
        for vs in stores {
            vs.set_kind(kind);
        }
        for opt in [&mut self.enc_opt, &mut self.critic_opt, &mut self.actor_opt] {
            for t in opt.m.iter_mut().chain(opt.v.iter_mut()) {
                *t = t.to_kind(kind);
            }
        }
        self.kind = kind;
    }

    /// Named variables of every network, prefixed `encoder.`, `critic.`, `critic_target.`,
    /// `actor.`, `actor_target.`, sorted by name.
    pub fn named_weights(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        let mut add = |prefix: &str, vs: &nn::VarStore| {
            for (n, t) in sorted_vars(vs) {
                out.push((format!("{prefix}.{n}"), t));
            }
        };
        add("encoder", &self.enc_vs);
        add("critic", &self.critic_vs);
        add("critic_target", &self.critic_target_vs);
        add("actor", &self.actor_vs);
        if let Some(vs) = &self.actor_target_vs {
            add("actor_target", vs);
        }
        out
    }

    /// Float tensor on the agent's device and kind.
    fn dev(&self, t: &Tensor) -> Tensor {
        t.to_device(self.device).to_kind(self.kind)
    }

    /// The encoder output h: conv features of (optionally shifted) pixels, or the state itself.
    fn features(&self, obs: &Tensor, shift: Option<&Tensor>) -> Tensor {
        let x = self.dev(obs);
        match &self.encoder {
            Some(e) => {
                let x = match shift {
                    Some(s) => random_shift(&x, s),
                    None => x,
                };
                e.forward(&x)
            }
            None => x,
        }
    }

    /// Actions for a batch of observations (uint8 [B, C, H, W] or f32 [B, D]): one-step
    /// consistency sampling, the same in evaluation as in training (as the release; `eval` is
    /// accepted for the loop's clarity). Returns f32 [B, action_dim] in [-1, 1] on the CPU.
    pub fn act(&mut self, obs: &Tensor, eval: bool) -> Tensor {
        let _ = eval;
        let b = obs.size()[0];
        let z = noise::normals(&mut self.rng, (b as usize) * self.action_dim);
        let z = noise::to_tensor(&z, &[b, self.action_dim as i64], self.kind, self.device);
        tch::no_grad(|| {
            let h = self.features(obs, None);
            let cond = self.actor.condition(&h);
            self.actor
                .sample(&cond, &z)
                .to_kind(Kind::Float)
                .to_device(Device::Cpu)
        })
    }

    /// Draws the randomness of one update for a batch of `b`.
    pub fn draw_noise(&mut self, b: usize) -> UpdateNoise {
        let (a, m) = (self.action_dim, self.cfg.num_target_samples);
        let (bi, ai, mi) = (b as i64, a as i64, m as i64);
        let rng = &mut self.rng;
        let pad = self.cfg.shift_pad;
        let shift = |rng: &mut AgentRng| {
            let v = noise::ints(rng, 2 * b, -pad, pad);
            Tensor::from_slice(&v).view([bi, 2])
        };
        let (shift_obs, shift_next) = if self.encoder.is_some() {
            (Some(shift(rng)), Some(shift(rng)))
        } else {
            (None, None)
        };
        let t = |v: Vec<f32>, d: i64| Tensor::from_slice(&v).view([bi, d]);
        let next_action_z = t(noise::normals(rng, b * a), ai);
        let target_u = t(noise::uniforms(rng, b * m, 0.0, 1.0), mi);
        let target_eps = t(noise::normals(rng, b * m), mi);
        let actor_z = t(noise::normals(rng, b * a), ai);
        let k = noise::ints(rng, b, 0, self.cfg.num_noise_levels as i64 - 2);
        let consistency_z = t(noise::normals(rng, b * a), ai);
        let proxy_action = (self.cfg.proxy == Proxy::UniformAction)
            .then(|| t(noise::uniforms(rng, b * a, -1.0, 1.0), ai));
        UpdateNoise {
            shift_obs,
            shift_next,
            next_action_z,
            target_u,
            target_eps,
            actor_z,
            k,
            consistency_z,
            proxy_action,
        }
    }

    /// Eq. 9 for the batch with encoder output `h` (with gradient): returns (loss, mean Q).
    fn critic_objective(&self, batch: &Batch, noise: &UpdateNoise, h: &Tensor) -> (Tensor, Tensor) {
        let targets = tch::no_grad(|| {
            let next_h = self.features(&batch.next_obs, noise.shift_next.as_ref());
            let next_a = self.actor.sample(
                &self.actor.condition(&next_h),
                &self.dev(&noise.next_action_z),
            );
            let z = self.critic_target.forward(&next_h, &next_a);
            z.sample(&self.dev(&noise.target_u), &self.dev(&noise.target_eps))
        });
        let z = self.critic.forward(h, &self.dev(&batch.action));
        let loss = critic_loss(
            &z,
            &self.dev(&batch.reward),
            &self.dev(&batch.discount),
            &targets,
        );
        (loss, z.mean().mean(self.kind))
    }

    /// Eq. 6 on the detached encoder output `h`: returns (loss, mean Q of pi(h), L_c, hidden
    /// activations of the policy MLP).
    fn actor_objective(
        &self,
        batch: &Batch,
        noise: &UpdateNoise,
        h: &Tensor,
    ) -> (Tensor, Tensor, Tensor, Vec<Tensor>) {
        let cond = self.actor.condition(h);
        let (a_hat, acts) = self
            .actor
            .sample_with_hidden(&cond, &self.dev(&noise.actor_z));
        let q = self.critic.forward(h, &a_hat).mean().mean(self.kind);
        let proxy = match (&noise.proxy_action, self.cfg.proxy) {
            (Some(p), Proxy::UniformAction) => self.dev(p),
            _ => self.dev(&batch.action),
        };
        let z = self.dev(&noise.consistency_z);
        let lc = |cond: &Tensor| match (&self.actor_target, self.cfg.consistency_target) {
            (Some(target), ConsistencyTarget::Ema) => {
                let tc = tch::no_grad(|| target.condition(h));
                consistency_loss(
                    (&self.actor, cond),
                    (target, &tc),
                    &self.sched,
                    &proxy,
                    &noise.k,
                    &z,
                )
            }
            _ => consistency_loss(
                (&self.actor, cond),
                (&self.actor, cond),
                &self.sched,
                &proxy,
                &noise.k,
                &z,
            ),
        };
        let eta = self.cfg.effective_eta();
        let (loss, lc) = if eta > 0.0 {
            let l = lc(&cond);
            (-&q + &l * eta, l)
        } else {
            let l = tch::no_grad(|| lc(&cond));
            (-&q, l)
        };
        (loss, q, lc, acts)
    }

    /// The losses of an update on `batch` with `noise`, at the current weights, without a step.
    pub fn losses(&self, batch: &Batch, noise: &UpdateNoise) -> Losses {
        tch::no_grad(|| {
            let h = self.features(&batch.obs, noise.shift_obs.as_ref());
            let (cl, mq) = self.critic_objective(batch, noise, &h);
            let (al, aq, lc, _) = self.actor_objective(batch, noise, &h);
            Losses {
                critic: cl.double_value(&[]),
                mean_q: mq.double_value(&[]),
                actor_q: aq.double_value(&[]),
                consistency: lc.double_value(&[]),
                actor: al.double_value(&[]),
            }
        })
    }

    /// One update on `batch`, with noise from the agent's RNG.
    pub fn update(&mut self, batch: &Batch) -> UpdateMetrics {
        let b = batch.action.size()[0] as usize;
        let noise = self.draw_noise(b);
        self.update_with_noise(batch, &noise)
    }

    /// Algorithm 2: encoder and critic step on eq. 9. Returns (h, loss, mean Q, skipped).
    fn update_critic(&mut self, batch: &Batch, noise: &UpdateNoise) -> (Tensor, f64, f64, bool) {
        let h = self.features(&batch.obs, noise.shift_obs.as_ref());
        let (loss, mean_q) = self.critic_objective(batch, noise, &h);
        let n_enc = self.enc_opt.params.len();
        let mut params = self.enc_opt.tensors();
        params.extend(self.critic_opt.tensors());
        let grads = Tensor::run_backward(&[&loss], &params, false, false);
        let ok = all_finite(&loss, &grads);
        if ok {
            self.enc_opt.step(&grads[..n_enc]);
            self.critic_opt.step(&grads[n_enc..]);
        }
        (
            h.detach(),
            loss.double_value(&[]),
            mean_q.double_value(&[]),
            !ok,
        )
    }

    /// Algorithm 3: actor step on eq. 6 with the encoder output detached.
    fn update_actor(
        &mut self,
        batch: &Batch,
        noise: &UpdateNoise,
        h: &Tensor,
        m: &mut UpdateMetrics,
    ) {
        let (loss, q, lc, acts) = self.actor_objective(batch, noise, h);
        let params = self.actor_opt.tensors();
        let grads = Tensor::run_backward(&[&loss], &params, false, false);
        let ok = all_finite(&loss, &grads);
        if ok {
            self.actor_opt.step(&grads);
        }
        m.actor_skipped = !ok;
        m.actor_loss = loss.double_value(&[]);
        m.actor_q = q.double_value(&[]);
        m.consistency_loss = lc.double_value(&[]);
        let every = self.cfg.dormant_every;
        if every > 0 && (self.updates + 1).is_multiple_of(every) {
            m.dormant_ratio = Some(dormant_ratio(&acts, self.cfg.dormant_tau));
        }
    }

    /// Soft update of the target critic (and of the EMA policy), rate tau.
    fn update_targets(&mut self) {
        soft_update(&self.critic_target_vs, &self.critic_vs, self.cfg.tau);
        if let Some(vs) = &self.actor_target_vs {
            soft_update(vs, &self.actor_vs, self.cfg.tau);
        }
    }

    /// One update with given noise: critic, actor, soft update (Algorithms 2 and 3).
    pub fn update_with_noise(&mut self, batch: &Batch, noise: &UpdateNoise) -> UpdateMetrics {
        let (h, critic_loss, mean_q, critic_skipped) = self.update_critic(batch, noise);
        let mut m = UpdateMetrics {
            critic_loss,
            mean_q,
            critic_skipped,
            ..Default::default()
        };
        self.update_actor(batch, noise, &h, &mut m);
        self.update_targets();
        self.updates += 1;
        if m.critic_skipped || m.actor_skipped {
            self.skipped += 1;
            self.skipped_in_a_row += 1;
            tracing::warn!(
                update = self.updates,
                critic = m.critic_skipped,
                actor = m.actor_skipped,
                "non-finite loss or gradient: step skipped"
            );
        } else {
            self.skipped_in_a_row = 0;
        }
        m.update = self.updates;
        m.skipped_in_a_row = self.skipped_in_a_row;
        m
    }
}
