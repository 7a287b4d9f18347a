//! The 1D continuous bandit of section 6.1 (after Huang et al. 2023, "Reparameterized Policy
//! Learning for Multimodal Trajectory Optimization"): one action in [-1, 1], one step per
//! episode, a narrow high-reward peak and a broad lower one.
//!
//! The reward function (our choice; the paper only draws it):
//!   r(a) = max( exp(-(a - 0.7)^2 / (2 * 0.04^2)),  0.5 * exp(-(a + 0.4)^2 / (2 * 0.25^2)) )
//! The narrow peak (height 1 at a = 0.7, sd 0.04) covers about 8% of the action box within two
//! sds; the broad one (height 0.5 at a = -0.4, sd 0.25) pulls every action near 0, where a
//! freshly initialized policy puts its mass, towards itself, and the narrow peak has no
//! gradient there. Only exploration finds the narrow peak.
//!
//! The consistency methods are the real `cp3er-agent` (consistency policy, MoG critic, update):
//! the state is the constant vector [1.0], every episode is one step, terminated (discount 0),
//! so the critic's target is the reward itself. Replay is [`BanditReplay`] (see there why).
use anyhow::Result;
use cp3er_agent::replay::ppe_weight;
use cp3er_agent::{Agent, Batch, Config, ObsSpec, Proxy, Schedule};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tch::{Device, Kind, Tensor};

use crate::gaussian::{GaussianAgent, GaussianConfig};

/// Centre and standard deviation of the narrow, high (1.0) peak.
pub const NARROW_CENTER: f64 = 0.7;
pub const NARROW_SD: f64 = 0.04;
/// Centre, standard deviation and height of the broad, lower peak.
pub const BROAD_CENTER: f64 = -0.4;
pub const BROAD_SD: f64 = 0.25;
pub const BROAD_HEIGHT: f64 = 0.5;
/// An action counts as "on the narrow peak" within this distance of its centre (3 sds).
pub const NARROW_RADIUS: f64 = 3.0 * NARROW_SD;
/// An action counts as "on the broad peak" within this distance of its centre (1.5 sds).
pub const BROAD_RADIUS: f64 = 1.5 * BROAD_SD;

/// The bandit's reward of action `a` in [-1, 1].
pub fn reward(a: f64) -> f64 {
    let g = |c: f64, sd: f64| (-(a - c).powi(2) / (2.0 * sd * sd)).exp();
    g(NARROW_CENTER, NARROW_SD).max(BROAD_HEIGHT * g(BROAD_CENTER, BROAD_SD))
}

/// The four policies of the paper's figure (plus CP3ER itself).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Method {
    /// Tanh-Gaussian policy with entropy regularization (SAC): "MaxEnt GP".
    MaxEntGp,
    /// Consistency policy trained by the Q-loss alone (proxy none, eta = 0): Consistency-AC.
    ConsistencyAc,
    /// Consistency policy regularized towards actions uniform in the box: "MaxEnt CP".
    MaxEntCp,
    /// Consistency policy regularized towards PPE-sampled replay actions: CP3ER.
    Cp3er,
}

impl Method {
    pub const ALL: [Method; 4] = [
        Method::MaxEntGp,
        Method::ConsistencyAc,
        Method::MaxEntCp,
        Method::Cp3er,
    ];
    /// Name in tables and figures.
    pub fn name(self) -> &'static str {
        match self {
            Method::MaxEntGp => "MaxEnt GP (SAC)",
            Method::ConsistencyAc => "Consistency-AC",
            Method::MaxEntCp => "MaxEnt CP",
            Method::Cp3er => "CP3ER (PPE)",
        }
    }
    /// Name on the command line (`cp3er-bandit --methods`).
    pub fn key(self) -> &'static str {
        match self {
            Method::MaxEntGp => "gp",
            Method::ConsistencyAc => "cac",
            Method::MaxEntCp => "maxent-cp",
            Method::Cp3er => "cp3er",
        }
    }
    fn proxy(self) -> Option<Proxy> {
        match self {
            Method::MaxEntGp => None,
            Method::ConsistencyAc => Some(Proxy::None),
            Method::MaxEntCp => Some(Proxy::UniformAction),
            Method::Cp3er => Some(Proxy::Ppe),
        }
    }
}

/// The budget and the settings every method shares.
#[derive(Clone, Debug, Serialize)]
pub struct BanditConfig {
    /// Episodes (= actions = transitions) with uniformly random actions before the first update.
    pub warmup_steps: usize,
    /// Episodes after the warm-up; one update per episode.
    pub train_steps: usize,
    /// Mini-batch size of every update.
    pub batch_size: usize,
    /// Hidden width of every MLP (critic and policy, all methods).
    pub hidden_dim: usize,
    /// Adam learning rate of every network.
    pub lr: f64,
    /// Measure the return and the action distribution every this many training steps.
    pub eval_every: usize,
    /// Actions sampled per measurement.
    pub eval_samples: usize,
    /// Training steps (after the warm-up) at which the action histogram is kept for the figure.
    pub checkpoints: Vec<usize>,
    /// Bins of the action histograms over [-1, 1].
    pub bins: usize,
    /// Weight eta of the consistency loss (eq. 6) for MaxEnt CP and CP3ER (the paper: 0.05).
    pub eta: f64,
}

impl BanditConfig {
    /// The budget of the full run in docs/results.md.
    pub fn full() -> BanditConfig {
        BanditConfig {
            warmup_steps: 256,
            train_steps: 1500,
            batch_size: 128,
            hidden_dim: 128,
            lr: 3e-4,
            eval_every: 50,
            eval_samples: 1000,
            checkpoints: vec![0, 100, 250, 500, 1000, 1500],
            bins: 50,
            eta: 0.05,
        }
    }

    /// The cp3er-agent config of a consistency method on this bandit.
    pub fn agent_config(&self, proxy: Proxy) -> Config {
        let d = Config::default();
        Config {
            name: "bandit".into(),
            method: cp3er_agent::Method {
                lr: self.lr,
                batch_size: self.batch_size,
                hidden_dim: self.hidden_dim,
                proxy,
                eta: self.eta,
                replay_capacity: self.warmup_steps + self.train_steps,
                nstep: 1,
                dormant_every: 0,
                ..d.method
            },
            schedule: Schedule {
                frame_stack: 1,
                ..d.schedule
            },
            ..d
        }
    }
}

/// One measurement of a policy: its mean reward over sampled actions and where they fall.
#[derive(Clone, Debug, Serialize)]
pub struct Snapshot {
    /// Training steps done (after the warm-up).
    pub step: usize,
    /// Mean reward of `eval_samples` actions sampled from the policy.
    pub expected_return: f64,
    /// Fraction of the sampled actions within NARROW_RADIUS of the narrow peak.
    pub frac_narrow: f64,
    /// Fraction within BROAD_RADIUS of the broad peak.
    pub frac_broad: f64,
    /// Standard deviation of the sampled actions.
    pub action_std: f64,
    /// Histogram counts over [-1, 1] (only at the checkpoints).
    pub histogram: Option<Vec<u32>>,
}

/// One seed of one method.
#[derive(Clone, Debug, Serialize)]
pub struct SeedRun {
    pub method: Method,
    pub seed: u64,
    pub snapshots: Vec<Snapshot>,
    /// Mean reward of the training episodes after the warm-up (the regret view).
    pub mean_train_reward: f64,
    pub wall_s: f64,
}

impl SeedRun {
    /// The last snapshot.
    pub fn last(&self) -> &Snapshot {
        self.snapshots.last().expect("at least the step-0 snapshot")
    }
    /// The policy ends with most of its mass on the narrow peak.
    pub fn found_narrow(&self) -> bool {
        self.last().frac_narrow > 0.5
    }
    /// The policy ends with most of its mass on the broad peak.
    pub fn on_broad(&self) -> bool {
        self.last().frac_broad > 0.5
    }
}

fn snapshot(cfg: &BanditConfig, step: usize, actions: &[f32]) -> Snapshot {
    let n = actions.len().max(1) as f64;
    let a: Vec<f64> = actions.iter().map(|&x| x as f64).collect();
    let mean_a = a.iter().sum::<f64>() / n;
    let histogram = cfg.checkpoints.contains(&step).then(|| {
        let mut h = vec![0u32; cfg.bins];
        for &x in &a {
            let i = ((x + 1.0) / 2.0 * cfg.bins as f64).floor();
            h[(i.max(0.0) as usize).min(cfg.bins - 1)] += 1;
        }
        h
    });
    Snapshot {
        step,
        expected_return: a.iter().map(|&x| reward(x)).sum::<f64>() / n,
        frac_narrow: a
            .iter()
            .filter(|&&x| (x - NARROW_CENTER).abs() < NARROW_RADIUS)
            .count() as f64
            / n,
        frac_broad: a
            .iter()
            .filter(|&&x| (x - BROAD_CENTER).abs() < BROAD_RADIUS)
            .count() as f64
            / n,
        action_std: (a.iter().map(|&x| (x - mean_a).powi(2)).sum::<f64>() / n).sqrt(),
        histogram,
    }
}

/// The bandit's replay: every transition is (state [1.0], action, reward, discount 0, state
/// [1.0]). Sampling is uniform or PPE (eq. 8, with `cp3er_agent::replay::ppe_weight`, by
/// rejection as the agent's replay does).
///
/// Not `cp3er_agent::Replay`: it stores one frame per transition plus one per episode start, with
/// 2% spare frames, so with one-step episodes only about the newest half of its capacity stays
/// sampleable, which would make every method forget the warm-up data.
pub struct BanditReplay {
    actions: Vec<f32>,
    rewards: Vec<f32>,
    capacity: usize,
    ppe: Option<f64>,
}

impl BanditReplay {
    /// A buffer of `capacity` transitions; `ppe` selects PPE sampling with `alpha`.
    pub fn new(capacity: usize, ppe: bool, alpha: f64) -> BanditReplay {
        BanditReplay {
            actions: Vec::new(),
            rewards: Vec::new(),
            capacity,
            ppe: ppe.then_some(alpha),
        }
    }
    /// Adds one episode (the buffer is sized to never wrap).
    pub fn push(&mut self, action: f32, reward: f32) {
        self.actions.push(action);
        self.rewards.push(reward);
    }
    /// Draws one index: uniform, or uniform accepted with probability beta(dt) / beta(1).
    fn draw<R: Rng>(&self, rng: &mut R) -> usize {
        let n = self.actions.len();
        loop {
            let i = rng.random_range(0..n);
            let Some(alpha) = self.ppe else { return i };
            let dt = (n - i) as u64;
            let p = ppe_weight(dt, self.capacity, alpha) / ppe_weight(1, self.capacity, alpha);
            if rng.random::<f64>() < p {
                return i;
            }
        }
    }
    /// A batch of `b` transitions in the layout of `cp3er_agent::Batch`.
    pub fn sample<R: Rng>(&self, b: usize, rng: &mut R) -> Batch {
        let idx: Vec<usize> = (0..b).map(|_| self.draw(rng)).collect();
        let col = |v: Vec<f32>| Tensor::from_slice(&v).view([b as i64, 1]);
        Batch {
            obs: Tensor::ones([b as i64, 1], (Kind::Float, Device::Cpu)),
            action: col(idx.iter().map(|&i| self.actions[i]).collect()),
            reward: col(idx.iter().map(|&i| self.rewards[i]).collect()),
            discount: Tensor::zeros([b as i64, 1], (Kind::Float, Device::Cpu)),
            next_obs: Tensor::ones([b as i64, 1], (Kind::Float, Device::Cpu)),
        }
    }
}

/// The policies behind one interface: act on a batch of constant states, update on a batch.
enum Learner {
    Gaussian(Box<GaussianAgent>),
    Consistency(Box<Agent>),
}

impl Learner {
    fn act(&mut self, n: usize) -> Vec<f32> {
        let obs = Tensor::ones([n as i64, 1], (Kind::Float, Device::Cpu));
        let a = match self {
            Learner::Gaussian(g) => g.act(&obs),
            Learner::Consistency(c) => c.act(&obs, false),
        };
        Vec::<f32>::try_from(a.flatten(0, -1)).expect("f32 actions")
    }
}

/// Trains `method` with `seed` on the bandit and measures it along the way.
pub fn train(cfg: &BanditConfig, method: Method, seed: u64) -> Result<SeedRun> {
    let started = std::time::Instant::now();
    let spec = ObsSpec::state(1);
    let mut learner = match method.proxy() {
        None => Learner::Gaussian(Box::new(GaussianAgent::new(
            &GaussianConfig {
                hidden_dim: cfg.hidden_dim as i64,
                lr: cfg.lr,
                // Rewards are in [0, 1], so SAC's usual start alpha = 1 would make the entropy
                // term dominate the whole short budget; 0.1 is the scale of the reward gaps.
                init_alpha: 0.1,
            },
            1,
            1,
            seed,
        ))),
        Some(p) => Learner::Consistency(Box::new(Agent::new(
            &cfg.agent_config(p),
            spec,
            1,
            Device::Cpu,
            seed,
        )?)),
    };
    let mut replay = BanditReplay::new(
        cfg.warmup_steps + cfg.train_steps,
        method == Method::Cp3er,
        cfg.agent_config(Proxy::Ppe).method.ppe_alpha,
    );
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x2545_f491_4f6c_dd1d) ^ 0xba);
    for _ in 0..cfg.warmup_steps {
        let a = rng.random_range(-1.0f32..=1.0);
        replay.push(a, reward(a as f64) as f32);
    }
    let mut snapshots = vec![snapshot(cfg, 0, &learner.act(cfg.eval_samples))];
    let mut reward_sum = 0.0;
    for step in 1..=cfg.train_steps {
        let a = learner.act(1)[0];
        let r = reward(a as f64);
        reward_sum += r;
        replay.push(a, r as f32);
        let b = replay.sample(cfg.batch_size, &mut rng);
        match &mut learner {
            Learner::Gaussian(g) => {
                g.update(&b.obs, &b.action, &b.reward, &b.discount, &b.next_obs);
            }
            Learner::Consistency(c) => {
                c.update(&b);
            }
        }
        if step % cfg.eval_every == 0 || cfg.checkpoints.contains(&step) {
            snapshots.push(snapshot(cfg, step, &learner.act(cfg.eval_samples)));
        }
    }
    Ok(SeedRun {
        method,
        seed,
        snapshots,
        mean_train_reward: reward_sum / cfg.train_steps.max(1) as f64,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// Summary of one method over its seeds.
#[derive(Clone, Debug, Serialize)]
pub struct MethodSummary {
    pub method: Method,
    pub name: &'static str,
    pub seeds: usize,
    /// Final expected return: mean and standard deviation over seeds.
    pub final_return_mean: f64,
    pub final_return_std: f64,
    /// Seeds that end with most sampled actions on the narrow peak / on the broad peak.
    pub found_narrow: usize,
    pub on_broad: usize,
    /// Final fraction of actions on the narrow peak, mean over seeds.
    pub frac_narrow_mean: f64,
    /// Final standard deviation of the sampled actions, mean over seeds.
    pub action_std_mean: f64,
    /// Mean reward of the training episodes, mean over seeds.
    pub train_reward_mean: f64,
}

/// Mean and (population) standard deviation.
pub fn mean_std(x: &[f64]) -> (f64, f64) {
    let n = x.len().max(1) as f64;
    let m = x.iter().sum::<f64>() / n;
    (
        m,
        (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / n).sqrt(),
    )
}

/// Summarizes the runs of `method`.
pub fn summarize(runs: &[SeedRun], method: Method) -> MethodSummary {
    let rs: Vec<&SeedRun> = runs.iter().filter(|r| r.method == method).collect();
    let finals: Vec<f64> = rs.iter().map(|r| r.last().expected_return).collect();
    let (m, s) = mean_std(&finals);
    let avg =
        |f: &dyn Fn(&SeedRun) -> f64| rs.iter().map(|r| f(r)).sum::<f64>() / rs.len().max(1) as f64;
    MethodSummary {
        method,
        name: method.name(),
        seeds: rs.len(),
        final_return_mean: m,
        final_return_std: s,
        found_narrow: rs.iter().filter(|r| r.found_narrow()).count(),
        on_broad: rs.iter().filter(|r| r.on_broad()).count(),
        frac_narrow_mean: avg(&|r| r.last().frac_narrow),
        action_std_mean: avg(&|r| r.last().action_std),
        train_reward_mean: avg(&|r| r.mean_train_reward),
    }
}

/// The result table as Markdown.
pub fn table(summaries: &[MethodSummary]) -> String {
    let mut s = String::from(
        "| method | final return (mean ± std) | seeds on narrow peak | seeds on broad peak | \
         mass on narrow peak | action std | mean training reward |\n|---|---|---|---|---|---|---|\n",
    );
    for m in summaries {
        s += &format!(
            "| {} | {:.3} ± {:.3} | {}/{} | {}/{} | {:.2} | {:.3} | {:.3} |\n",
            m.name,
            m.final_return_mean,
            m.final_return_std,
            m.found_narrow,
            m.seeds,
            m.on_broad,
            m.seeds,
            m.frac_narrow_mean,
            m.action_std_mean,
            m.train_reward_mean
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reward_has_a_narrow_high_and_a_broad_low_peak() {
        assert!((reward(NARROW_CENTER) - 1.0).abs() < 1e-12);
        assert!((reward(BROAD_CENTER) - BROAD_HEIGHT).abs() < 1e-12);
        // Near 0 the broad peak is the only slope.
        assert!(reward(-0.05) > reward(0.0));
        assert!(reward(NARROW_CENTER + 3.0 * NARROW_SD) < 0.02);
    }
}
