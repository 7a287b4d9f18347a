//! Every hyperparameter of the paper's table (appendix, "Hyperparameters"), the loop settings, and
//! the switches for the variants the paper ablates (section 6). Loaded from and saved to TOML.
use serde::{Deserialize, Serialize};
use std::path::Path;

use crate::Error;

/// Proxy distribution `pi_beta` of the consistency loss L_c (eq. 7), the ablation of section 6.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Proxy {
    /// Replay actions drawn with prioritized proximal experience weights (eq. 8): the method.
    Ppe,
    /// Replay actions drawn uniformly from the buffer ("URB" in the ablation).
    UniformReplay,
    /// Actions uniform over the action box [-1, 1]^d (the maximum-entropy proxy).
    UniformAction,
    /// No regularization, eta = 0 (Consistency-AC).
    None,
}

/// What the consistency policy is conditioned on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActorInput {
    /// DrQ-v2's actor trunk: Linear(repr -> feature_dim) + LayerNorm + Tanh on the encoder output.
    Trunk,
    /// The raw encoder output (the authors' release; 39200 inputs to the first policy layer).
    Raw,
}

/// How the denoiser's output is kept in the action box [-1, 1].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum DenoiserClamp {
    /// clamp(D, -1, 1), as the paper and the consistency-policy releases: no gradient flows
    /// through a saturated action, so a policy pushed onto a bound by the Q term stays there.
    #[default]
    Hard,
    /// The same clamp forward, the identity backward (DrQ-v2's TruncatedNormal does this): the
    /// Q term and L_c still move a saturated action. Not in the paper.
    StraightThrough,
}

/// CP3ER's critic: the paper's mixture of Gaussians, or DrQ-v2's twin Q as an ablation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum CriticKind {
    /// The mixture-of-Gaussians critic of eq. 9 (the paper, the release): one network, no min.
    #[default]
    Mog,
    /// DrQ-v2's clipped double Q: two scalar heads, TD targets r + discount min(Q1', Q2'), both
    /// heads regressed with squared error, the actor maximizing min(Q1, Q2). Not in the paper: an
    /// ablation that separates CP3ER's critic from its policy.
    TwinQ,
    /// One scalar Q head regressed with squared error on r + discount Q'(h', a'), no min: the
    /// twin critic's first head alone (its second is built and unused). Not in the paper: it
    /// separates the MoG's loss from twin Q's pessimism.
    SingleQ,
}

/// The network that gives the stop-gradient target of L_c (eq. 7).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ConsistencyTarget {
    /// The online policy under no-grad (the authors' release).
    Online,
    /// An EMA copy pi_theta-bar soft-updated with `tau` (the paper's eq. 7 and Algorithm 3).
    Ema,
}

/// The number format of the networks' forward and backward passes on the device.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// float32 throughout (the paper's, the release's).
    #[default]
    Fp32,
    /// bfloat16 for the encoder's convolutions (forward and backward), as autocast would run
    /// them; weights, gradients, Adam states, the MLPs and every loss stay float32. Only where
    /// the device computes bf16 natively: a CUDA GPU, or a CPU with AVX512_BF16 or AMX. Elsewhere
    /// the agent says so and runs fp32.
    Bf16,
}

impl Precision {
    /// The name used in config.toml and on the command line.
    pub fn key(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Precision, String> {
        match s {
            "fp32" => Ok(Precision::Fp32),
            "bf16" => Ok(Precision::Bf16),
            other => Err(format!("precision {other:?}: expected fp32 or bf16")),
        }
    }
}

/// Which learning algorithm `cp3er train` runs on the shared loop, encoder, replay and fleet.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Algo {
    /// CP3ER: consistency policy, MoG critic, PPE-regularized L_c (the paper; the default).
    #[default]
    Cp3er,
    /// DrQ-v2 (Yarats et al. 2021): deterministic actor with scheduled Gaussian exploration
    /// noise, twin Q critic, the same encoder and augmentation: the paper's main baseline.
    Drqv2,
}

impl Algo {
    /// The name used on the command line and in checkpoints.
    pub fn key(self) -> &'static str {
        match self {
            Algo::Cp3er => "cp3er",
            Algo::Drqv2 => "drqv2",
        }
    }
}

/// DrQ-v2's exploration noise schedule: a constant, or `linear(init,final,duration)` over agent
/// steps, as in its release (`utils.schedule`).
pub fn parse_schedule(s: &str) -> Result<(f64, f64, f64), String> {
    let s = s.trim();
    if let Ok(c) = s.parse::<f64>() {
        return Ok((c, c, 1.0));
    }
    let inner = s
        .strip_prefix("linear(")
        .and_then(|r| r.strip_suffix(')'))
        .ok_or_else(|| format!("{s:?}: expected a number or linear(init,final,duration)"))?;
    let v: Vec<f64> = inner
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("{s:?}: {e}"))?;
    match v[..] {
        [a, b, d] if d > 0.0 => Ok((a, b, d)),
        _ => Err(format!(
            "{s:?}: expected linear(init,final,duration) with duration > 0"
        )),
    }
}

/// The whole configuration of an agent and its training loop, in sections. config.toml and
/// `--set` see one flat table of keys (each section is `#[serde(flatten)]`), so a key names its
/// field whatever section holds it. Defaults are `dmc-medium`. The env server's render settings
/// (image size, render quality) are not here: the binary, which builds the server's options,
/// holds them beside this config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Config {
    /// Name of the preset this config started from (informational).
    pub name: String,
    /// Version of that preset ([`Config::preset`]): `dmc-cpu` has two, v1 (32x32 images, the
    /// runs of docs/results.md up to 2026-12-22) and v2 (64x64, the latest); every other preset
    /// has one, v1. A file without the field is v1 (it predates v2). Informational like `name`:
    /// the fields themselves are what a run trains with.
    pub preset_version: u32,
    /// The algorithm: `cp3er` (default) or `drqv2` (the baseline, same harness).
    pub algo: Algo,
    /// The method: the paper's table of hyperparameters and the ablation switches.
    #[serde(flatten)]
    pub method: Method,
    /// DrQ-v2's own settings (algo = drqv2 only).
    #[serde(flatten)]
    pub drqv2: Drqv2Settings,
    /// The loop's schedule: frames, updates, evaluations, checkpoints.
    #[serde(flatten)]
    pub schedule: Schedule,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            name: "dmc-medium".into(),
            preset_version: 1,
            algo: Algo::Cp3er,
            method: Method::default(),
            drqv2: Drqv2Settings::default(),
            schedule: Schedule::default(),
        }
    }
}

/// The method's settings: the paper's table (appendix, "Hyperparameters") and the switches of
/// the variants section 6 ablates.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Method {
    // ---- Optimization (paper table) ----
    /// Adam learning rate for encoder, critic and actor (1e-4; 8e-5 on DMC hard).
    pub lr: f64,
    /// Adam beta1 (torch default).
    pub adam_beta1: f64,
    /// Adam beta2 (torch default).
    pub adam_beta2: f64,
    /// Adam epsilon (torch default).
    pub adam_eps: f64,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Soft update rate of the target critic (and of the EMA policy when `consistency_target = ema`).
    pub tau: f64,

    // ---- Networks ----
    /// Feature dimension of the critic (and actor) trunk (50; 100 on DMC hard).
    pub feature_dim: usize,
    /// Hidden width of the critic and policy MLPs.
    pub hidden_dim: usize,
    /// Conv channels of the DrQ-v2 encoder.
    pub encoder_channels: usize,
    /// Actor input: `trunk` (default, DrQ-v2's actor, which the paper says CP3ER is built on and
    /// whose MLP is the one the dormant ratio counts) or `raw` (the release).
    pub actor_input: ActorInput,

    // ---- Mixture-of-Gaussians critic (eq. 9) ----
    /// Number of Gaussian mixtures K.
    pub num_mixtures: usize,
    /// Number of target samples M per transition.
    pub num_target_samples: usize,
    /// Initial scale of the mixture standard deviations.
    pub critic_init_scale: f64,
    /// beta of beta-NLL (Seitzer et al. 2022) in eq. 9: each transition's log-likelihood weighted
    /// by stopgrad(Var Z(s, a))^beta. 0 (default) is the paper's loss; 1 gives the mixture mean
    /// the gradient of a squared error, whatever the fitted scales. An ablation, not in the paper.
    pub critic_nll_beta: f64,

    // ---- Consistency policy (eq. 1, 7) ----
    /// Number of noise levels N.
    pub num_noise_levels: usize,
    /// Smallest noise level sigma_min (epsilon in the paper).
    pub sigma_min: f64,
    /// Largest noise level sigma_max (K in the paper).
    pub sigma_max: f64,
    /// Karras schedule exponent rho.
    pub rho: f64,
    /// Data standard deviation sigma_data of the boundary scalings.
    pub sigma_data: f64,
    /// Width of the sinusoidal time embedding.
    pub time_embed_dim: usize,
    /// Weight eta of the consistency loss in the actor loss (eq. 6); ignored when proxy = none.
    pub eta: f64,
    /// Proxy distribution of the consistency loss: `ppe` (default, the method), `uniform-replay`,
    /// `uniform-action`, `none` (Consistency-AC, eta = 0).
    pub proxy: Proxy,
    /// Consistency target: `ema` (default, the paper's pi_theta-bar) or `online` (the release).
    pub consistency_target: ConsistencyTarget,
    /// Denoiser output clamp: `hard` (default, the paper) or `straight-through` (gradient passes
    /// saturated actions; see docs/results.md on pixels).
    pub denoiser_clamp: DenoiserClamp,
    /// CP3ER's critic: `mog` (default, eq. 9), `twin-q` (DrQ-v2's clipped double Q) or `single-q`
    /// (its first head alone), the last two ablations, in which `num_mixtures`,
    /// `num_target_samples` and `critic_init_scale` go unused.
    pub critic: CriticKind,

    // ---- Replay and returns ----
    /// Replay capacity |B| in transitions.
    pub replay_capacity: usize,
    /// n of the n-step return.
    pub nstep: usize,
    /// Discount gamma.
    pub gamma: f64,
    /// PPE sharpness alpha (eq. 8).
    pub ppe_alpha: f64,

    /// Number format of the encoder's passes: `fp32` (default) or `bf16` (where the device has
    /// it; fp32 master weights, Adam states and losses).
    pub precision: Precision,

    // ---- Augmentation ----
    /// Replicate padding of the random shift, in pixels (shifts are in [-pad, pad]).
    pub shift_pad: i64,

    // ---- Diagnostics ----
    /// Dormant threshold tau of section 3.3.
    pub dormant_tau: f64,
    /// Compute the policy's dormant ratio every this many updates (0 = never).
    pub dormant_every: u64,
}

impl Default for Method {
    fn default() -> Self {
        Method {
            lr: 1e-4,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_eps: 1e-8,
            batch_size: 256,
            tau: 0.01,
            feature_dim: 50,
            hidden_dim: 1024,
            encoder_channels: 32,
            actor_input: ActorInput::Trunk,
            num_mixtures: 3,
            num_target_samples: 20,
            critic_init_scale: 1e-3,
            critic_nll_beta: 0.0,
            num_noise_levels: 40,
            sigma_min: 0.002,
            sigma_max: 80.0,
            rho: 7.0,
            sigma_data: 0.5,
            time_embed_dim: 16,
            eta: 0.05,
            proxy: Proxy::Ppe,
            consistency_target: ConsistencyTarget::Ema,
            denoiser_clamp: DenoiserClamp::Hard,
            critic: CriticKind::Mog,
            replay_capacity: 1_000_000,
            nstep: 3,
            gamma: 0.99,
            ppe_alpha: 2.0,
            precision: Precision::Fp32,
            shift_pad: 4,
            dormant_tau: 0.025,
            dormant_every: 1000,
        }
    }
}

/// DrQ-v2's settings, read only when `algo = drqv2`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Drqv2Settings {
    /// DrQ-v2's exploration std over agent steps: `linear(1.0,0.1,500000)` on DMC medium
    /// (its release's value), `linear(1.0,0.1,100000)` on its easy tasks.
    pub stddev_schedule: String,
    /// DrQ-v2's clip of the target-policy and actor-update noise.
    pub stddev_clip: f64,
}

impl Default for Drqv2Settings {
    fn default() -> Self {
        Drqv2Settings {
            stddev_schedule: "linear(1.0,0.1,500000)".into(),
            stddev_clip: 0.3,
        }
    }
}

/// The training loop's schedule, read by the cp3er binary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Schedule {
    /// Environment frames collected before the first update.
    pub seed_frames: u64,
    /// Environment frames during which actions are uniform in the action box.
    pub exploration_frames: u64,
    /// One update every this many agent steps.
    pub update_every_steps: u64,
    /// Evaluate every this many environment frames.
    pub eval_every_frames: u64,
    /// Episodes per evaluation (0: no evaluation).
    pub eval_episodes: u64,
    /// Write a checkpoint every this many environment frames.
    pub checkpoint_every_frames: u64,
    /// Environment steps per agent step (rewards summed, discounts multiplied).
    pub action_repeat: u64,
    /// Number of stacked RGB frames of an observation.
    pub frame_stack: usize,
    /// Training budget in environment frames.
    pub num_train_frames: u64,
    /// Stop the run (with a checkpoint) after this many updates in a row were skipped for a
    /// non-finite loss or gradient (0 = never stop).
    pub max_skipped_in_a_row: u64,
}

impl Default for Schedule {
    fn default() -> Self {
        Schedule {
            seed_frames: 4000,
            exploration_frames: 10_000,
            update_every_steps: 2,
            eval_every_frames: 10_000,
            eval_episodes: 10,
            checkpoint_every_frames: 100_000,
            action_repeat: 2,
            frame_stack: 3,
            num_train_frames: 2_000_000,
            max_skipped_in_a_row: 10,
        }
    }
}

impl Config {
    /// Names accepted by [`Config::preset`].
    pub const PRESETS: [&'static str; 6] = [
        "dmc-medium",
        "dmc-hard",
        "metaworld",
        "dmc-cpu",
        "dmc-states",
        "tiny",
    ];

    /// The version [`Config::preset`] gives for a name without `@VERSION`: 3 for `dmc-cpu`, 2
    /// for `dmc-states`, 1 for the others.
    pub fn latest_preset_version(name: &str) -> u32 {
        match name {
            "dmc-cpu" => 3,
            "dmc-states" => 2,
            _ => 1,
        }
    }

    /// A named preset: `dmc-medium`, `dmc-hard`, `metaworld` (the paper's table), `dmc-cpu`
    /// (dmc-medium at CPU sizes), `dmc-states` (the paper's state-based table), or `tiny` (small nets and buffer, for tests and smoke runs), at
    /// its latest version; `NAME@VERSION` (`dmc-cpu@1`) gives an earlier version, as the runs
    /// recorded at it trained.
    pub fn preset(name: &str) -> Result<Config, Error> {
        let unknown = || Error::UnknownPreset(name.into());
        let (base_name, version) = match name.split_once('@') {
            Some((n, v)) => (n, v.parse::<u32>().map_err(|_| unknown())?),
            None => (name, Config::latest_preset_version(name)),
        };
        if !(1..=Config::latest_preset_version(base_name)).contains(&version) {
            return Err(unknown());
        }
        let c = Config::preset_at(base_name, version).ok_or_else(unknown)?;
        c.validate()?;
        Ok(c)
    }

    /// Version `version` (in range) of the preset `name`, if there is one of that name.
    fn preset_at(name: &str, version: u32) -> Option<Config> {
        let base = Config::default();
        let c = match name {
            "dmc-medium" => base,
            "dmc-hard" => Config {
                name: name.into(),
                method: Method {
                    lr: 8e-5,
                    feature_dim: 100,
                    ..base.method
                },
                schedule: Schedule {
                    num_train_frames: 5_000_000,
                    ..base.schedule
                },
                ..base
            },
            "metaworld" => Config {
                name: name.into(),
                schedule: Schedule {
                    num_train_frames: 2_000_000,
                    ..base.schedule
                },
                ..base
            },
            "dmc-cpu" => dmc_cpu(base, version),
            "dmc-states" => dmc_states(base, version),
            "tiny" => Config {
                name: name.into(),
                method: Method {
                    batch_size: 8,
                    feature_dim: 8,
                    hidden_dim: 32,
                    encoder_channels: 4,
                    replay_capacity: 10_000,
                    ..base.method
                },
                schedule: Schedule {
                    seed_frames: 200,
                    exploration_frames: 400,
                    eval_every_frames: 1000,
                    eval_episodes: 1,
                    checkpoint_every_frames: 1000,
                    num_train_frames: 2000,
                    ..base.schedule
                },
                ..base
            },
            _ => return None,
        };
        Some(c)
    }

    /// Reads a TOML config; missing fields take the `dmc-medium` defaults.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Config, Error> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Config::from_toml(&text)
    }

    /// Parses a TOML config; missing fields take the `dmc-medium` defaults, an unknown key is
    /// an error naming it and the known ones.
    pub fn from_toml(text: &str) -> Result<Config, Error> {
        let table: toml::Table = toml::from_str(text).map_err(|e| Error::Config(e.to_string()))?;
        Config::from_table(table, &[])
    }

    /// The config of a flat TOML table, validated. Keys in `others` (the binary's own fields,
    /// kept in the same file) are skipped; any other key this config lacks is refused by name.
    /// Serde's `deny_unknown_fields` does not work through `flatten`, so the check is here.
    pub fn from_table(mut table: toml::Table, others: &[&str]) -> Result<Config, Error> {
        table.retain(|k, _| !others.contains(&k));
        let known = Config::keys();
        if let Some(k) = table.keys().find(|k| !known.contains(k)) {
            let all: Vec<&str> = known
                .iter()
                .map(String::as_str)
                .chain(others.iter().copied())
                .collect();
            return Err(Error::Config(format!(
                "unknown field `{k}`, expected one of {}",
                all.join(", ")
            )));
        }
        let c: Config = table
            .try_into()
            .map_err(|e: toml::de::Error| Error::Config(e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// Every key of config.toml, in the order the file lists them.
    pub fn keys() -> Vec<String> {
        Config::default().to_table().keys().cloned().collect()
    }

    /// The config as a flat TOML table.
    pub fn to_table(&self) -> toml::Table {
        // Plain fields and unit enums always serialize.
        toml::Table::try_from(self).unwrap_or_default()
    }

    /// The config as TOML text.
    pub fn to_toml(&self) -> String {
        // Serializing plain fields and unit enums cannot fail.
        toml::to_string(self).unwrap_or_default()
    }

    /// Writes the config as TOML.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), Error> {
        let path = path.as_ref();
        std::fs::write(path, self.to_toml()).map_err(|e| Error::io(path, e))
    }

    /// Checks the range of every numeric field, so that a bad value is an error naming the
    /// field and its allowed range here rather than a panic deep inside the update or a
    /// training loop that never ends (`update_every_steps = 0` owes infinitely many updates,
    /// `action_repeat = 0` never advances a frame).
    pub fn validate(&self) -> Result<(), Error> {
        at_least("preset_version", self.preset_version as u64, 1)?;
        self.method.validate()?;
        self.drqv2.validate()?;
        self.schedule.validate()
    }
}

impl Method {
    /// Every range of the method's fields.
    pub fn validate(&self) -> Result<(), Error> {
        self.validate_networks()?;
        self.validate_policy()?;
        self.validate_replay()
    }

    /// Optimizer, network sizes and the MoG critic (eq. 9).
    fn validate_networks(&self) -> Result<(), Error> {
        positive("lr", self.lr)?;
        unit_open("adam_beta1", self.adam_beta1)?;
        unit_open("adam_beta2", self.adam_beta2)?;
        positive("adam_eps", self.adam_eps)?;
        at_least("batch_size", self.batch_size as u64, 1)?;
        unit_closed("tau", self.tau)?;
        at_least("feature_dim", self.feature_dim as u64, 1)?;
        at_least("hidden_dim", self.hidden_dim as u64, 1)?;
        at_least("encoder_channels", self.encoder_channels as u64, 1)?;
        at_least("num_mixtures", self.num_mixtures as u64, 1)?;
        at_least("num_target_samples", self.num_target_samples as u64, 1)?;
        positive("critic_init_scale", self.critic_init_scale)?;
        unit_closed("critic_nll_beta", self.critic_nll_beta)
    }

    /// The consistency policy's noise levels and eq. 6's eta.
    fn validate_policy(&self) -> Result<(), Error> {
        at_least("num_noise_levels", self.num_noise_levels as u64, 2)?;
        positive("sigma_min", self.sigma_min)?;
        if !(self.sigma_max.is_finite() && self.sigma_max > self.sigma_min) {
            return bad(
                "sigma_max",
                &format!("finite and > sigma_min = {}", self.sigma_min),
                self.sigma_max,
            );
        }
        positive("rho", self.rho)?;
        positive("sigma_data", self.sigma_data)?;
        if self.time_embed_dim < 4 || !self.time_embed_dim.is_multiple_of(2) {
            return bad("time_embed_dim", "even and >= 4", self.time_embed_dim);
        }
        non_negative("eta", self.eta)
    }

    /// Replay, returns, PPE (eq. 8), augmentation and the dormant threshold.
    fn validate_replay(&self) -> Result<(), Error> {
        at_least("replay_capacity", self.replay_capacity as u64, 1)?;
        at_least("nstep", self.nstep as u64, 1)?;
        unit_closed("gamma", self.gamma)?;
        // eq. 8's rejection sampler is exact for alpha >= 0 (beta >= 1/2 inside the buffer).
        non_negative("ppe_alpha", self.ppe_alpha)?;
        if self.shift_pad < 0 {
            return bad("shift_pad", ">= 0 pixels", self.shift_pad);
        }
        non_negative("dormant_tau", self.dormant_tau)
    }

    /// The effective weight of L_c in eq. 6: `eta`, or 0 for Consistency-AC.
    pub fn effective_eta(&self) -> f64 {
        if self.proxy == Proxy::None {
            0.0
        } else {
            self.eta
        }
    }

    /// The replay sampler this method trains with: PPE for `proxy = ppe`, else uniform.
    pub fn sampler(&self) -> crate::replay::Sampler {
        match self.proxy {
            Proxy::Ppe => crate::replay::Sampler::Ppe {
                alpha: self.ppe_alpha,
            },
            _ => crate::replay::Sampler::Uniform,
        }
    }
}

impl Drqv2Settings {
    /// DrQ-v2's exploration noise: a schedule that parses and a clip >= 0.
    pub fn validate(&self) -> Result<(), Error> {
        if let Err(e) = parse_schedule(&self.stddev_schedule) {
            return Err(Error::Config(format!("stddev_schedule: {e}")));
        }
        non_negative("stddev_clip", self.stddev_clip)
    }
}

impl Schedule {
    /// The loop's counters (action repeat and frame stack are sent to the env server as
    /// uint32).
    pub fn validate(&self) -> Result<(), Error> {
        at_least("update_every_steps", self.update_every_steps, 1)?;
        at_least("eval_every_frames", self.eval_every_frames, 1)?;
        at_least("checkpoint_every_frames", self.checkpoint_every_frames, 1)?;
        u32_at_least("action_repeat", self.action_repeat, 1)?;
        u32_at_least("frame_stack", self.frame_stack as u64, 1)
    }
}

/// `dmc-cpu` at `version` (1, 2 or 3): the paper's DMC-medium method (`base`) at sizes a 2-core
/// CPU trains, the settings measured to learn DMC tasks from pixels here
/// (docs/log/2026-12-17-dmc-pixels-first-runs.md, docs/log/2026-12-21-dmc-pixels-v1.md and
/// docs/log/2026-12-25-finger-spin-exploration.md). It takes the task's release settings
/// otherwise ([`crate::task_settings`]: DrQ-v2's noise schedule by group, walker's nstep 1, ...),
/// but not the hard group's lr. Each deviation from dmc-medium is a CPU-only one, chosen for what
/// an update and a frame cost without a GPU:
/// - image_size 64 (paper 84; v1: 32), v2's change: on the CPU frontier
///   (docs/log/2026-12-22-frontier.md), within the wall clock of v1's 100k-frame runs (the
///   budget), 64x64 returned more than 32x32 wherever a 64x64 run got far enough to tell (DrQ-v2
///   on cartpole_balance, both algorithms on finger_spin and cheetah_run, CP3ER on walker_walk;
///   one seed each, to 20k-40k frames; not shown: DrQ-v2 on walker_walk, CP3ER's finger_spin
///   seeds 2 and 3, reacher_hard, acrobot_swingup), at about 4.6x v1's update cost (1.34-1.75 h
///   per 100k frames beside one other run, against medians of 0.44-0.74 h at 32x32);
/// - encoder_channels 16 (32): the frontier's one wider encoder (32 channels at 32x32, DrQ-v2 on
///   cartpole_balance) cost 1.6x per frame and returned no more within the budget (282.9 against
///   317.2 ± 24.2), and at 64x64 each channel costs 4x what it did at 32x32;
/// - hidden_dim 128 (1024) and batch_size 128 (256; walker's release 512, which it does not take:
///   4x the CPU cost of an update): the frontier's one point at the paper's sizes (at 32x32,
///   DrQ-v2 on cartpole_balance) cost 4.9x and returned less within the budget (276.7 against
///   317.2 ± 24.2), and no point changes either alone, so v2 and v3 keep v1's;
/// - lr 3e-4 (1e-4) and critic_init_scale 0.1 (1e-3), as measured at v1's sizes
///   (docs/log/2026-12-21-dmc-pixels-v1.md); no frontier point changes them;
/// - seed_frames 1000 (4000): fewer frames before the first update, in a 100k-frame budget;
///   num_train_frames 100k (2M) and checkpoint_every_frames 10k (100k);
/// - exploration_frames: the paper's 10000 from v3 (v1 and v2: 2000), v3's one change, for both
///   algorithms (DrQ-v2's own is 4000 frames; one schedule keeps the comparison on equal terms).
///   At 64x64, CP3ER with 10000 on finger_spin gave 402.7 ± 101.3 at 100k frames (3 seeds; all
///   three learn), against 287.1 ± 287.1 at 2000 (seeds 1-2; seed 3 at 0.0 at 60k), and on
///   cartpole_balance 980.0 ± 12.0 (3 seeds), against 987.3 for seed 2 at 2000; our DrQ-v2's
///   one v3 seed on cartpole_balance stayed at the constant action's return (135.9)
///   (docs/log/2026-12-25-finger-spin-exploration.md); at v1's 32x32 it had not helped;
/// - render_quality fast (suite): suite frames cost 2.2x per frame and returned no more within
///   the budget (the render-quality check at 32x32: 311.9 against 317.2 ± 24.2).
fn dmc_cpu(base: Config, version: u32) -> Config {
    // v2's change, 64x64 images, is a render setting: the binary's render preset gives it
    // (agent/cli/src/run_config.rs); v3's is the exploration frames.
    Config {
        name: "dmc-cpu".into(),
        preset_version: version,
        method: Method {
            lr: 3e-4,
            batch_size: 128,
            hidden_dim: 128,
            encoder_channels: 16,
            critic_init_scale: 0.1,
            ..base.method
        },
        schedule: Schedule {
            seed_frames: 1000,
            exploration_frames: if version >= 3 { 10_000 } else { 2000 },
            num_train_frames: 100_000,
            checkpoint_every_frames: 10_000,
            ..base.schedule
        },
        ..base
    }
}

/// Where each of `dmc-states`' values comes from, as `cp3er config` prints it: (field, source);
/// the schedule's two measured values are in [`dmc_states_sources`].
const DMC_STATES_COMMON: &[(&str, &str)] = &[
    ("method", "the paper's CP3ER column (Table of hyperparameters): MoG critic, consistency policy, PPE, eta, noise levels, tau, as dmc-medium"),
    ("hidden_dim = 256", "CPQL's 3x256 MLPs (cccedric/cpql agents/model.py), which the paper's state-based table follows; our policy MLP has 3 hidden layers, the MoG critic its trunk and 2"),
    ("batch_size = 256", "CPQL main.py --batch_size"),
    ("lr = 3e-4", "CPQL main.py online_hyperparameters['dmc']"),
    ("replay_capacity = 1000000", "CPQL main.py --memory_size"),
    ("nstep = 1", "CPQL's one-step TD target (agents/ql_cm.py)"),
    ("seed_frames = exploration_frames = 10000", "CPQL main.py --online_start_steps 10000: uniform actions and no update before them"),
];

/// The table's budget and evaluation, the same at every version.
const DMC_STATES_BUDGET: &[(&str, &str)] = &[
    ("num_train_frames = 500000", "the table's budget: DreamerV3's DMC-proprio scores at 500K environment steps (frames) equal its DreamerV3 column"),
    ("eval_every_frames = 10000, eval_episodes = 10", "the table's figure is the mean of the last 10 evaluations, 400K-490K frames"),
];

/// Every value of `dmc-states` at `version` with its source: the update-to-data ratio and the
/// action repeat, open in the paper and CPQL, as measured on walker_run (2 seeds, 100k frames;
/// docs/log/2026-12-24-states-update-ratio.md).
pub fn dmc_states_sources(version: u32) -> Vec<(&'static str, &'static str)> {
    let schedule: &[(&str, &str)] = if version >= 2 {
        &[
            ("update_every_steps = 1", "CPQL: one update per environment step; open in the paper; measured on walker_run, 2 seeds to 100k frames: at action repeat 1, 476.8 and 566.8 against 374.5 and 441.5 at one update per 2 steps, at twice the cost; at action repeat 2 (v1), 274.7 and 355.8 against 147.7 and 133.8"),
            ("action_repeat = 1", "CPQL's public online loop (main.py) steps its environment once per action, with no repeat; open in the paper; measured on walker_run, 2 seeds to 100k frames: 476.8 and 566.8 against 274.7 and 355.8 at action repeat 2 (v1), at twice the cost; at the same updates per frame (one per 2 steps), 374.5 and 441.5 against 274.7 and 355.8 (docs/log/2026-12-24-states-update-ratio.md)"),
        ]
    } else {
        &[
            ("update_every_steps = 1", "CPQL: one update per environment step; open in the paper; measured on walker_run, 2 seeds to 100k frames: 274.7 and 355.8 against 147.7 and 133.8 at one update per 2 steps, at twice the cost (docs/log/2026-12-24-states-update-ratio.md)"),
            ("action_repeat = 2", "DreamerV3's DMC-proprio setting, whose 500K-step scores are the table's DreamerV3 column; open in the paper and CPQL; v2 measured it against 1"),
        ]
    };
    [DMC_STATES_COMMON, schedule, DMC_STATES_BUDGET].concat()
}

/// `dmc-states`: the paper's state-based DMC table (appendix, "Results on State-based Tasks"),
/// which follows CPQL's setup: the paper's method at CPQL's widths and schedule. Each value and
/// its source is in [`dmc_states_sources`]. Of the two values open in both, v1 measured the
/// update-to-data ratio (one update per agent step) and kept DreamerV3's action repeat 2; v2's
/// one change is action repeat 1, CPQL's, measured against 2 on walker_run (2 seeds, 100k
/// frames): ahead at the same updates per frame, and further ahead at one update per agent step,
/// which doubles the updates per frame and so the cost.
fn dmc_states(base: Config, version: u32) -> Config {
    Config {
        name: "dmc-states".into(),
        preset_version: version,
        method: Method {
            hidden_dim: 256,
            batch_size: 256,
            lr: 3e-4,
            replay_capacity: 1_000_000,
            nstep: 1,
            ..base.method
        },
        schedule: Schedule {
            seed_frames: 10_000,
            exploration_frames: 10_000,
            update_every_steps: 1,
            action_repeat: if version >= 2 { 1 } else { 2 },
            num_train_frames: 500_000,
            eval_every_frames: 10_000,
            eval_episodes: 10,
            checkpoint_every_frames: 50_000,
            ..base.schedule
        },
        ..base
    }
}

/// The error for `field`, which must be `range`, but is `got`.
fn bad(field: &str, range: &str, got: impl std::fmt::Display) -> Result<(), Error> {
    Err(Error::Config(format!("{field} must be {range}, got {got}")))
}

/// A finite float > 0 (NaN fails every comparison below).
fn positive(field: &str, v: f64) -> Result<(), Error> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        bad(field, "a finite number > 0", v)
    }
}

/// A finite float >= 0.
fn non_negative(field: &str, v: f64) -> Result<(), Error> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        bad(field, "a finite number >= 0", v)
    }
}

/// A float in [0, 1].
fn unit_closed(field: &str, v: f64) -> Result<(), Error> {
    if (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        bad(field, "in [0, 1]", v)
    }
}

/// A float in [0, 1).
fn unit_open(field: &str, v: f64) -> Result<(), Error> {
    if (0.0..1.0).contains(&v) {
        Ok(())
    } else {
        bad(field, "in [0, 1)", v)
    }
}

/// A count >= `min`.
fn at_least(field: &str, v: u64, min: u64) -> Result<(), Error> {
    if v >= min {
        Ok(())
    } else {
        bad(field, &format!(">= {min}"), v)
    }
}

/// A count in [`min`, u32::MAX] (a value the env server receives as uint32).
fn u32_at_least(field: &str, v: u64, min: u64) -> Result<(), Error> {
    if (min..=u32::MAX as u64).contains(&v) {
        Ok(())
    } else {
        bad(field, &format!("in [{min}, {}]", u32::MAX), v)
    }
}

#[cfg(test)]
mod tests;
