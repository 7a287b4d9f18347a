//! The CP3ER agent: acting by one-step consistency sampling, and the update of Algorithms 2-3:
//! `update_critic` (encoder and critic on eq. 9), then `update_actor` (eq. 6, encoder output
//! detached), then the soft update of the targets.
use tch::{nn, Device, Kind, Tensor};

use crate::adam::{foreach_lerp_, Adam};
use crate::augment::random_shift;
use crate::config::{Config, ConsistencyTarget, Proxy};
use crate::consistency::{
    consistency_loss_at, loss_weight, ConsistencyPolicy, Projected, Schedule,
};
use crate::critic::Critic;
use crate::encoder::Encoder;
use crate::noise::{self, AgentRng};
use crate::replay::Batch;
use crate::setup::{adam, Setup};
use crate::{ObsSpec, Result};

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
    /// Mean standard deviation sqrt(Var Z(s, a)) of the MoG critic at the replay actions,
    /// before the step (NaN for a critic without a distribution).
    pub critic_std: f64,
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

#[cfg(feature = "introspection")]
mod introspection;
#[cfg(feature = "introspection")]
pub use introspection::Losses;

pub use crate::encoder::MIN_IMAGE_SIDE;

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
    critic: Critic,
    pub(crate) critic_target_vs: nn::VarStore,
    critic_target: Critic,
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
    hooks: Hooks,
}

/// What updates keep for the hooks of the `introspection` feature (agent/introspection.rs: the
/// reference tests and the update benchmark). Without the feature nothing turns profiling or
/// recording on, and the sync count and phase times are kept but not read.
#[derive(Default)]
#[cfg_attr(not(feature = "introspection"), allow(dead_code))]
struct Hooks {
    /// Device-to-host reads done by updates so far (each one a host sync on a GPU).
    host_syncs: u64,
    /// Time the phases of each update.
    profiling: bool,
    phases: Vec<(&'static str, f64)>,
    /// Keep the gradients of each update.
    recording: bool,
    grads: Vec<(String, Tensor)>,
}

fn sorted_vars(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<_> = vs.variables().into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Soft update target <- (1 - tau) target + tau online, every variable the two stores share,
/// in one multi-tensor lerp (Algorithms 2 and 3).
pub fn soft_update(target: &nn::VarStore, online: &nn::VarStore, tau: f64) {
    let on = online.variables();
    let (mut ts, mut os) = (Vec::new(), Vec::new());
    for (name, t) in target.variables() {
        if let Some(o) = on.get(&name) {
            ts.push(t);
            os.push(o.shallow_clone());
        }
    }
    foreach_lerp_(&ts, &os, tau);
}

/// (target, online) variable pairs of two stores with the same names, for [`foreach_lerp_`].
fn lerp_pairs(target: &nn::VarStore, online: &nn::VarStore) -> (Vec<Tensor>, Vec<Tensor>) {
    let on = online.variables();
    let mut pairs: Vec<(String, Tensor, Tensor)> = target
        .variables()
        .into_iter()
        .filter_map(|(n, t)| on.get(&n).map(|o| (n, t, o.shallow_clone())))
        .collect();
    pairs.sort_by(|a, b| a.0.cmp(&b.0));
    pairs.into_iter().map(|(_, t, o)| (t, o)).unzip()
}

/// [`crate::dormant::dormant_ratio`] computed on the device, with nothing read back: a Double
/// scalar tensor.
fn dormant_ratio_on_device(layers: &[Tensor], tau: f64) -> Tensor {
    let mut dormant: Option<Tensor> = None;
    let mut total = 0i64;
    for h in layers {
        let e = h.detach().abs().mean_dim(0, false, Kind::Double);
        let n = e.size()[0];
        total += n;
        let avg = e.mean(Kind::Double);
        // A layer whose mean activation is zero or not finite counts as wholly dormant.
        let ok = avg
            .gt(0.0)
            .logical_and(&avg.isfinite())
            .to_kind(Kind::Double);
        let count = (&e / &avg).le(tau).sum(Kind::Double);
        let d = &count * &ok + (1.0 - &ok) * n as f64;
        dormant = Some(match dormant {
            Some(acc) => acc + d,
            None => d,
        });
    }
    match dormant {
        Some(d) if total > 0 => d / total as f64,
        _ => Tensor::zeros([], (Kind::Double, Device::Cpu)),
    }
}

/// Which optimizer a list of gradients belongs to.
#[derive(Clone, Copy)]
enum Which {
    Encoder,
    Critic,
    Actor,
}

/// Wall time per phase of the last update (when profiling is on: `Agent::set_profiling`).
struct PhaseClock {
    on: bool,
    device: Device,
    t: std::time::Instant,
    times: Vec<(&'static str, f64)>,
}

impl PhaseClock {
    fn new(on: bool, device: Device) -> PhaseClock {
        let c = PhaseClock {
            on,
            device,
            t: std::time::Instant::now(),
            times: Vec::new(),
        };
        c.sync();
        c
    }
    fn sync(&self) {
        if let (true, Device::Cuda(i)) = (self.on, self.device) {
            tch::Cuda::synchronize(i as i64);
        }
    }
    /// Ends phase `name` (on CUDA after waiting for the device, so profiling adds syncs).
    fn mark(&mut self, name: &'static str) {
        if self.on {
            self.sync();
            let now = std::time::Instant::now();
            self.times.push((name, (now - self.t).as_secs_f64()));
            self.t = now;
        }
    }
}

/// A batch and its update noise on the agent's device and kind: everything the update reads
/// from the host, moved once.
struct Inputs {
    obs: Tensor,
    next_obs: Tensor,
    shift_obs: Option<Tensor>,
    shift_next: Option<Tensor>,
    action: Tensor,
    reward: Tensor,
    discount: Tensor,
    next_action_z: Tensor,
    target_u: Tensor,
    target_eps: Tensor,
    actor_z: Tensor,
    consistency_z: Tensor,
    proxy_action: Option<Tensor>,
    /// s_k, s_{k+1} and w(s_k) of L_c, [B, 1].
    s_k: Tensor,
    s_k1: Tensor,
    w_k: Tensor,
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
        // Init order: encoder, critic, target critic, policy, EMA policy.
        let s = Setup::new(cfg, spec, action_dim, device, seed)?;
        let (repr, a) = (s.repr_dim, action_dim as i64);
        let (critic_vs, critic) = s.network(|p| Critic::new(p, cfg, repr, a));
        let (critic_target_vs, critic_target) =
            s.target(&critic_vs, |p| Critic::new(p, cfg, repr, a))?;
        let (actor_vs, actor) = s.network(|p| ConsistencyPolicy::new(p, cfg, repr, a));
        let (actor_target_vs, actor_target) = match cfg.method.consistency_target {
            ConsistencyTarget::Ema => {
                let (vs, p) = s.target(&actor_vs, |p| ConsistencyPolicy::new(p, cfg, repr, a))?;
                (Some(vs), Some(p))
            }
            ConsistencyTarget::Online => (None, None),
        };
        Ok(Agent {
            cfg: cfg.clone(),
            spec,
            action_dim,
            device,
            kind: Kind::Float,
            enc_opt: adam(cfg, &s.enc_vs),
            critic_opt: adam(cfg, &critic_vs),
            actor_opt: adam(cfg, &actor_vs),
            enc_vs: s.enc_vs,
            encoder: s.encoder,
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
            hooks: Hooks::default(),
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
        self.cfg.schedule.max_skipped_in_a_row > 0
            && self.skipped_in_a_row >= self.cfg.schedule.max_skipped_in_a_row
    }

    /// Keeps `grads` (named `prefix.*` as the parameters of `which`) when recording.
    fn record(&mut self, prefix: &str, which: Which, grads: &[Tensor]) {
        if !self.hooks.recording {
            return;
        }
        let opt = match which {
            Which::Encoder => &self.enc_opt,
            Which::Critic => &self.critic_opt,
            Which::Actor => &self.actor_opt,
        };
        let named: Vec<(String, Tensor)> = opt
            .params
            .iter()
            .zip(grads)
            .map(|((n, p), g)| {
                let g = if g.defined() {
                    g.detach().copy()
                } else {
                    p.zeros_like()
                };
                (format!("{prefix}.{n}"), g)
            })
            .collect();
        self.hooks.grads.extend(named);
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
        self.upload(t, self.kind)
    }

    /// `t` on the agent's device as `kind`. On a GPU the copy is non-blocking from pinned host
    /// memory (no host sync); the conversion runs on the device.
    fn upload(&self, t: &Tensor, kind: Kind) -> Tensor {
        match self.device {
            Device::Cpu => t.to_kind(kind),
            d => t
                .pin_memory(d)
                .to_device_(d, t.kind(), true, false)
                .to_kind(kind),
        }
    }

    /// The encoder output h of pixels or a state already on the device (no shift).
    fn features(&self, obs: &Tensor) -> Tensor {
        match &self.encoder {
            Some(e) => e.forward(&self.upload(obs, obs.kind())),
            None => self.upload(obs, self.kind),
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
            let h = self.features(obs);
            let cond = self.actor.condition(&h);
            self.actor
                .sample(&cond, &z)
                .to_kind(Kind::Float)
                .to_device(Device::Cpu)
        })
    }

    /// Draws the randomness of one update for a batch of `b`.
    pub fn draw_noise(&mut self, b: usize) -> UpdateNoise {
        let (a, m) = (self.action_dim, self.cfg.method.num_target_samples);
        let (bi, ai, mi) = (b as i64, a as i64, m as i64);
        let rng = &mut self.rng;
        let pad = self.cfg.method.shift_pad;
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
        let k = noise::ints(rng, b, 0, self.cfg.method.num_noise_levels as i64 - 2);
        let consistency_z = t(noise::normals(rng, b * a), ai);
        let proxy_action = (self.cfg.method.proxy == Proxy::UniformAction)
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

    /// The batch and noise of one update on the device: one upload per host tensor, the
    /// noise levels of L_c looked up on the host.
    fn inputs(&self, batch: &Batch, noise: &UpdateNoise) -> Inputs {
        let pixels = self.encoder.is_some();
        // Pixels stay uint8 through the shift and become floats in the encoder.
        let obs_up = |t: &Tensor| {
            if pixels {
                self.upload(t, Kind::Uint8)
            } else {
                self.dev(t)
            }
        };
        let shift = |t: &Option<Tensor>| {
            t.as_ref()
                .filter(|_| pixels)
                .map(|t| self.upload(t, Kind::Int64))
        };
        let b = noise.k.len() as i64;
        let sched = &self.sched;
        let col = |f: &dyn Fn(usize) -> f64| {
            let v: Vec<f64> = noise.k.iter().map(|&i| f(i as usize)).collect();
            self.dev(&Tensor::from_slice(&v).view([b, 1]))
        };
        let proxy_action = match (&noise.proxy_action, self.cfg.method.proxy) {
            (Some(p), Proxy::UniformAction) => Some(self.dev(p)),
            _ => None,
        };
        Inputs {
            obs: obs_up(&batch.obs),
            next_obs: obs_up(&batch.next_obs),
            shift_obs: shift(&noise.shift_obs),
            shift_next: shift(&noise.shift_next),
            action: self.dev(&batch.action),
            reward: self.dev(&batch.reward),
            discount: self.dev(&batch.discount),
            next_action_z: self.dev(&noise.next_action_z),
            target_u: self.dev(&noise.target_u),
            target_eps: self.dev(&noise.target_eps),
            actor_z: self.dev(&noise.actor_z),
            consistency_z: self.dev(&noise.consistency_z),
            proxy_action,
            s_k: col(&|i| sched.sigmas[i]),
            s_k1: col(&|i| sched.sigmas[i + 1]),
            w_k: col(&|i| loss_weight(sched.sigmas[i], sched.sigma_data)),
        }
    }

    /// The shifted obs and next_obs (pixel mode), or the inputs themselves.
    fn augment(&self, inp: &Inputs) -> (Tensor, Tensor) {
        match (&inp.shift_obs, &inp.shift_next) {
            (Some(s), Some(n)) => (random_shift(&inp.obs, s), random_shift(&inp.next_obs, n)),
            _ => (inp.obs.shallow_clone(), inp.next_obs.shallow_clone()),
        }
    }

    /// h (with gradient) and next_h (without) of the augmented observations.
    #[cfg(feature = "introspection")]
    fn encode(&self, obs: &Tensor, next_obs: &Tensor) -> (Tensor, Tensor) {
        (
            self.encode_one(obs),
            tch::no_grad(|| self.encode_one(next_obs)),
        )
    }

    /// The encoder output of augmented observations (the input itself for states).
    fn encode_one(&self, obs: &Tensor) -> Tensor {
        match &self.encoder {
            Some(e) => e.forward(obs),
            None => obs.shallow_clone(),
        }
    }

    /// The M target samples y of eq. 9 (no gradient): one next action a' from the policy on
    /// next_h, then the target critic's mixture sampled (twin Q: its one target).
    fn critic_targets(&self, inp: &Inputs, next_h: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let proj = self.actor.project(&self.actor.condition(next_h));
            let next_a = self.actor.sample_projected(&proj, &inp.next_action_z).0;
            let values =
                self.critic_target
                    .target_values(next_h, &next_a, &inp.target_u, &inp.target_eps);
            (&inp.reward + &inp.discount * values).detach()
        })
    }

    /// Eq. 9 with encoder output `h` (with gradient) and targets y: returns (loss, mean Q,
    /// the MoG's mean std).
    fn critic_objective(
        &self,
        inp: &Inputs,
        h: &Tensor,
        y: &Tensor,
    ) -> (Tensor, Tensor, Option<Tensor>) {
        self.critic.loss_with_std(h, &inp.action, y, self.kind)
    }

    /// Eq. 6 on the detached encoder output `h`: returns (loss, mean Q of pi(h), L_c, hidden
    /// activations of the policy MLP).
    fn actor_objective(&self, inp: &Inputs, h: &Tensor) -> (Tensor, Tensor, Tensor, Vec<Tensor>) {
        // The state's share of the first layer, once for the Q term and L_c.
        let proj = self.actor.project(&self.actor.condition(h));
        let (a_hat, acts) = self.actor.sample_projected(&proj, &inp.actor_z);
        let q = self.critic.q(h, &a_hat).mean(self.kind);
        let proxy = inp.proxy_action.as_ref().unwrap_or(&inp.action);
        let (s_k, s_k1, w) = (&inp.s_k, &inp.s_k1, &inp.w_k);
        let z = &inp.consistency_z;
        let lc = |proj: &Projected| match (&self.actor_target, self.cfg.method.consistency_target) {
            (Some(target), ConsistencyTarget::Ema) => {
                let tp = tch::no_grad(|| target.project(&target.condition(h)));
                consistency_loss_at((&self.actor, proj), (target, &tp), proxy, s_k, s_k1, w, z)
            }
            // The online network is its own stop-gradient target: the same projection.
            _ => consistency_loss_at(
                (&self.actor, proj),
                (&self.actor, &proj.detach()),
                proxy,
                s_k,
                s_k1,
                w,
                z,
            ),
        };
        let eta = self.cfg.method.effective_eta();
        let (loss, lc) = if eta > 0.0 {
            let l = lc(&proj);
            (-&q + &l * eta, l)
        } else {
            let l = tch::no_grad(|| lc(&proj));
            (-&q, l)
        };
        (loss, q, lc, acts)
    }

    /// One update on `batch`, with noise from the agent's RNG.
    pub fn update(&mut self, batch: &Batch) -> UpdateMetrics {
        let b = batch.action.size()[0] as usize;
        let noise = self.draw_noise(b);
        self.update_with_noise(batch, &noise)
    }

    /// One update with given noise (Algorithms 2 and 3): encoder and critic step on eq. 9, then
    /// the actor step on eq. 6 with the encoder output detached, then the soft updates. The
    /// non-finite checks and the skipping of a step happen on the device; the metrics are read
    /// back together at the end, the update's one host sync.
    pub fn update_with_noise(&mut self, batch: &Batch, noise: &UpdateNoise) -> UpdateMetrics {
        let mut clock = PhaseClock::new(self.hooks.profiling, self.device);
        let inp = self.inputs(batch, noise);
        clock.mark("upload");
        let (obs, next_obs) = self.augment(&inp);
        clock.mark("augment");
        let h = self.encode_one(&obs);
        clock.mark("encoder");
        let next_h = tch::no_grad(|| self.encode_one(&next_obs));
        clock.mark("encoder_next");
        let critic = self.critic_step(&inp, &h, &next_h, &mut clock);
        // The actor sees h from before the critic step, detached.
        let actor = self.actor_step(&inp, &h.detach(), &mut clock);
        self.update_targets();
        clock.mark("target_update");
        let m = self.read_back(&critic, &actor);
        clock.mark("readback");
        self.hooks.phases = clock.times;
        self.count(m)
    }

    /// Algorithm 2: encoder and critic step on eq. 9 (skipped on the device when the loss or a
    /// gradient is not finite).
    fn critic_step(
        &mut self,
        inp: &Inputs,
        h: &Tensor,
        next_h: &Tensor,
        clock: &mut PhaseClock,
    ) -> Step {
        let y = self.critic_targets(inp, next_h);
        clock.mark("critic_target");
        let (loss, mean_q, std) = self.critic_objective(inp, h, &y);
        clock.mark("critic_forward");
        let n_enc = self.enc_opt.params.len();
        let mut params = self.enc_opt.tensors();
        params.extend(self.critic_opt.tensors());
        let grads = Tensor::run_backward(&[&loss], &params, false, false);
        clock.mark("critic_backward");
        if self.hooks.recording {
            self.hooks.grads.clear();
            self.record("encoder", Which::Encoder, &grads[..n_enc]);
            self.record("critic", Which::Critic, &grads[n_enc..]);
        }
        let inf = Adam::found_inf(&loss, &grads);
        self.enc_opt.step_unless(&grads[..n_enc], &inf);
        self.critic_opt.step_unless(&grads[n_enc..], &inf);
        clock.mark("critic_step");
        Step {
            loss,
            q: mean_q,
            lc: None,
            inf,
            acts: Vec::new(),
            std,
        }
    }

    /// Algorithm 3: the actor step on eq. 6 with the detached encoder output `h`.
    fn actor_step(&mut self, inp: &Inputs, h: &Tensor, clock: &mut PhaseClock) -> Step {
        let (loss, q, lc, acts) = self.actor_objective(inp, h);
        clock.mark("actor_forward");
        let grads = Tensor::run_backward(&[&loss], &self.actor_opt.tensors(), false, false);
        clock.mark("actor_backward");
        self.record("actor", Which::Actor, &grads);
        let inf = Adam::found_inf(&loss, &grads);
        self.actor_opt.step_unless(&grads, &inf);
        clock.mark("actor_step");
        Step {
            loss,
            q,
            lc: Some(lc),
            inf,
            acts,
            std: None,
        }
    }

    /// The soft updates of the target critic (and of the EMA policy), in one multi-tensor lerp.
    fn update_targets(&self) {
        let (mut ts, mut os) = lerp_pairs(&self.critic_target_vs, &self.critic_vs);
        if let Some(vs) = &self.actor_target_vs {
            let (t, o) = lerp_pairs(vs, &self.actor_vs);
            ts.extend(t);
            os.extend(o);
        }
        foreach_lerp_(&ts, &os, self.cfg.method.tau);
    }

    /// The update's one read-back: every metric, both skip flags and (on its updates) the
    /// dormant ratio together; then the optimizers commit or roll back their steps.
    fn read_back(&mut self, critic: &Step, actor: &Step) -> UpdateMetrics {
        let every = self.cfg.method.dormant_every;
        let dormant = every > 0 && (self.updates + 1).is_multiple_of(every);
        let v = tch::no_grad(|| {
            let lc = actor
                .lc
                .as_ref()
                .map_or_else(|| actor.loss.zeros_like(), |t| t.detach());
            let mut all = vec![
                critic.loss.detach(),
                critic.q.detach(),
                critic.inf.to_kind(self.kind),
                actor.loss.detach(),
                actor.q.detach(),
                lc,
                actor.inf.to_kind(self.kind),
                critic
                    .std
                    .as_ref()
                    .map_or_else(|| critic.loss.full_like(f64::NAN), Tensor::detach),
            ];
            all.iter_mut()
                .for_each(|t| *t = t.to_kind(Kind::Double).reshape([1]));
            if dormant {
                all.push(
                    dormant_ratio_on_device(&actor.acts, self.cfg.method.dormant_tau).reshape([1]),
                );
            }
            Vec::<f64>::try_from(Tensor::cat(&all, 0).to_device(Device::Cpu))
        })
        .unwrap_or_else(|_| {
            vec![
                f64::NAN,
                f64::NAN,
                1.0,
                f64::NAN,
                f64::NAN,
                f64::NAN,
                1.0,
                f64::NAN,
            ]
        });
        self.hooks.host_syncs += 1;
        let (critic_skipped, actor_skipped) = (v[2] != 0.0, v[6] != 0.0);
        self.enc_opt.commit(!critic_skipped);
        self.critic_opt.commit(!critic_skipped);
        self.actor_opt.commit(!actor_skipped);
        UpdateMetrics {
            critic_loss: v[0],
            mean_q: v[1],
            critic_skipped,
            actor_loss: v[3],
            actor_q: v[4],
            consistency_loss: v[5],
            actor_skipped,
            critic_std: v[7],
            dormant_ratio: if dormant { v.get(8).copied() } else { None },
            ..Default::default()
        }
    }

    /// Counts the update and its skipped steps into `m`.
    fn count(&mut self, mut m: UpdateMetrics) -> UpdateMetrics {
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

/// One optimizer step's results, still on the device: its loss, its Q term (mean Q of the
/// replay actions for the critic, of the policy's actions for the actor), L_c and the policy's
/// hidden activations (actor only), and the device flag of a skipped step.
struct Step {
    loss: Tensor,
    q: Tensor,
    lc: Option<Tensor>,
    inf: Tensor,
    acts: Vec<Tensor>,
    /// The critic's mean std (the MoG's), read back with the metrics.
    std: Option<Tensor>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn images_too_small_for_the_encoder_are_an_error_not_a_panic() {
        let cfg = Config::preset("tiny").unwrap();
        for side in [1, 10, 11, 12, 13, 14] {
            let e = Agent::new(&cfg, ObsSpec::pixels(9, side, 20), 2, Device::Cpu, 0)
                .err()
                .unwrap_or_else(|| panic!("height {side} was accepted"))
                .to_string();
            assert!(
                e.contains(&format!("9x{side}x20")) && e.contains(">= 15"),
                "{e}"
            );
            assert!(Agent::new(&cfg, ObsSpec::pixels(9, 20, side), 2, Device::Cpu, 0).is_err());
        }
        assert!(Agent::new(&cfg, ObsSpec::pixels(0, 20, 20), 2, Device::Cpu, 0).is_err());
        // The smallest side works end to end.
        let mut a = Agent::new(&cfg, ObsSpec::pixels(9, 15, 15), 2, Device::Cpu, 0).unwrap();
        let obs = Tensor::zeros([1, 9, 15, 15], (Kind::Uint8, Device::Cpu));
        assert_eq!(a.act(&obs, false).size(), [1, 2]);
    }

    #[test]
    fn the_dormant_ratio_on_the_device_is_the_host_one() {
        tch::manual_seed(3);
        let opts = (Kind::Float, Device::Cpu);
        let mut layers = vec![
            Tensor::randn([16, 32], opts).relu(),
            Tensor::zeros([16, 8], opts),
            Tensor::randn([16, 24], opts) * Tensor::rand([1, 24], opts).lt(0.3),
        ];
        for tau in [0.0, 0.025, 0.5, 1.0] {
            let host = crate::dormant::dormant_ratio(&layers, tau);
            let dev = f64::try_from(dormant_ratio_on_device(&layers, tau)).unwrap();
            assert!((host - dev).abs() < 1e-12, "tau {tau}: {host} vs {dev}");
        }
        // One layer with some dead columns alone: a ratio strictly between 0 and 1.
        layers.drain(..2);
        let host = crate::dormant::dormant_ratio(&layers, 0.1);
        assert!(host > 0.0 && host < 1.0, "{host}");
        let dev = f64::try_from(dormant_ratio_on_device(&layers, 0.1)).unwrap();
        assert!((host - dev).abs() < 1e-12);
        assert_eq!(
            f64::try_from(dormant_ratio_on_device(&[], 0.1)).unwrap(),
            0.0
        );
    }

    #[test]
    fn an_update_reads_back_once_with_or_without_the_dormant_ratio() {
        let cfg = {
            let mut c = Config::preset("tiny").unwrap();
            c.method.dormant_every = 2;
            c
        };
        let mut a = Agent::new(&cfg, ObsSpec::pixels(9, 16, 16), 2, Device::Cpu, 0).unwrap();
        let b = 4i64;
        let batch = Batch {
            obs: Tensor::randint(256, [b, 9, 16, 16], (Kind::Uint8, Device::Cpu)),
            next_obs: Tensor::randint(256, [b, 9, 16, 16], (Kind::Uint8, Device::Cpu)),
            action: Tensor::zeros([b, 2], (Kind::Float, Device::Cpu)),
            reward: Tensor::ones([b, 1], (Kind::Float, Device::Cpu)),
            discount: Tensor::ones([b, 1], (Kind::Float, Device::Cpu)) * 0.99,
        };
        let ratios: Vec<Option<f64>> = (0..4).map(|_| a.update(&batch).dormant_ratio).collect();
        assert!(ratios[0].is_none() && ratios[2].is_none(), "{ratios:?}");
        assert!(
            ratios[1].is_some_and(|r| (0.0..=1.0).contains(&r)),
            "{ratios:?}"
        );
        assert!(ratios[3].is_some(), "{ratios:?}");
        assert_eq!(a.hooks.host_syncs, 4);
        assert_eq!(a.enc_opt.step, 4);
    }

    #[test]
    fn an_invalid_config_is_refused_by_agent_new() {
        let cfg = {
            let mut c = Config::preset("tiny").unwrap();
            c.schedule.update_every_steps = 0;
            c
        };
        let e = Agent::new(&cfg, ObsSpec::state(3), 2, Device::Cpu, 0)
            .err()
            .unwrap();
        assert!(e.to_string().contains("update_every_steps"), "{e}");
    }
}
