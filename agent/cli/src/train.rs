//! `cp3er train`: the paper's Algorithm 1 over a fleet of env servers, for CP3ER or the DrQ-v2
//! baseline (`--algo`). `run` reads as the algorithm: [`setup`] (open the run directory and
//! config, connect the servers, wait for the first session's specs, build the learner), then
//! [`Training::train`]'s loop, then the final evaluation and checkpoint. Each iteration runs the
//! phases in order, each a function of [`Learner`] or of [`Farm`] (the servers' side): act (for
//! every server that has replied), step (send), update (the updates owed, while the steps are in
//! flight; with several servers, the replies arriving meanwhile are stored and their servers
//! acted for between updates), store (until the first server replies, not every server: a slow
//! server does not pace the others), then log, evaluate and checkpoint on their schedules. Seed
//! frames, uniform exploration frames, evaluation and checkpoints come from the config; frames
//! are agent steps x action repeat.
use crate::eval::{eval_session, evaluate, obs_tensor, to_env_actions};
use crate::progress::Progress;
use crate::rundir::{RunDir, RunInfo};
use crate::{ObsChoice, RenderChoice, TrainArgs};
use anyhow::{anyhow, bail, Context, Result};
use cp3er_agent::noise::{rng_from_seed, rng_from_state, rng_state, AgentRng};
use cp3er_agent::{
    load_algorithm, new_algorithm, Algorithm, Config, ObsRef, ObsSpec, Replay, Transition,
    UpdateMetrics,
};
use cp3er_fleet::{
    continuous_action_spec, Event, Fleet, FleetOptions, LocalServer, SessionOptions,
};
use cp3er_proto::{Observation, OpenSessionResponse, StepType, Timestep};
use rand::Rng;
use serde_json::{json, Value};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tch::Device;

/// The loop's counters, saved in every checkpoint so `--resume` continues them.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub(crate) struct Counters {
    frame: u64,
    step: u64,
    episodes: u64,
    updates: u64,
    skipped_updates: u64,
    next_eval_frame: u64,
    next_checkpoint_frame: u64,
    best_eval: Option<f64>,
    wall_time: f64,
    /// Fractional updates owed (update_every_steps transitions per update).
    owed: f64,
}

/// One server's envs as the loop sees them.
struct Slot {
    live: bool,
    in_flight: bool,
    obs: Vec<Observation>,
    /// Policy-space actions of the step in flight (what the replay stores).
    actions: Vec<f32>,
    ep_return: Vec<f64>,
    ep_success: Vec<bool>,
}

impl Slot {
    fn new(k: usize) -> Slot {
        Slot {
            live: false,
            in_flight: false,
            obs: vec![],
            actions: vec![],
            ep_return: vec![0.0; k],
            ep_success: vec![false; k],
        }
    }
}

/// Per-episode and per-update figures between two train rows.
#[derive(Default)]
pub(crate) struct Window {
    updates: u64,
    sums: std::collections::BTreeMap<&'static str, f64>,
    update_s: f64,
    env_wait_s: f64,
    dormant: Option<f64>,
    /// Action components the algorithm chose (not uniform exploration), and how many of them
    /// were at a bound of the box (|a| >= 0.999): a saturated policy (the consistency
    /// policy's clamp passes no gradient there) shows here.
    acted: u64,
    at_bound: u64,
    /// Per action component: the sum and the sum of squares of the algorithm's actions, for
    /// `action_std` (a policy collapsed onto one action for every state shows a std near 0).
    act_sum: Vec<f64>,
    act_sq: Vec<f64>,
}

impl Window {
    /// Records the algorithm's actions `a` (rows of `dims` components).
    fn add_actions(&mut self, a: &[f32], dims: usize) {
        self.acted += a.len() as u64;
        self.at_bound += a.iter().filter(|x| x.abs() >= 0.999).count() as u64;
        if self.act_sum.len() != dims {
            self.act_sum = vec![0.0; dims];
            self.act_sq = vec![0.0; dims];
        }
        for row in a.chunks_exact(dims) {
            for (j, &x) in row.iter().enumerate() {
                self.act_sum[j] += f64::from(x);
                self.act_sq[j] += f64::from(x) * f64::from(x);
            }
        }
    }

    /// The standard deviation of each action component over the window's actions (all envs and
    /// states), averaged over components; None before the policy acts.
    fn action_std(&self) -> Option<f64> {
        let dims = self.act_sum.len();
        let n = self.acted as f64 / dims.max(1) as f64;
        if dims == 0 || n < 1.0 {
            return None;
        }
        let var = |j: usize| (self.act_sq[j] / n - (self.act_sum[j] / n).powi(2)).max(0.0);
        Some((0..dims).map(|j| var(j).sqrt()).sum::<f64>() / dims as f64)
    }

    fn add(&mut self, m: &UpdateMetrics) {
        self.updates += 1;
        let scalars = [
            ("critic_loss", m.critic_loss),
            ("mean_q", m.mean_q),
            ("actor_q", m.actor_q),
            ("consistency_loss", m.consistency_loss),
            ("actor_loss", m.actor_loss),
        ];
        for (k, v) in scalars {
            if v.is_finite() {
                *self.sums.entry(k).or_default() += v;
            }
        }
        if let Some(d) = m.dormant_ratio {
            self.dormant = Some(d);
        }
    }
    fn row(&self) -> serde_json::Map<String, Value> {
        let mut out = serde_json::Map::new();
        for (k, v) in &self.sums {
            out.insert((*k).into(), json!(v / self.updates.max(1) as f64));
        }
        out.insert("updates_in_row".into(), json!(self.updates));
        out.insert("update_s".into(), json!(self.update_s));
        out.insert("env_wait_s".into(), json!(self.env_wait_s));
        if self.acted > 0 {
            out.insert(
                "action_at_bound".into(),
                json!(self.at_bound as f64 / self.acted as f64),
            );
        }
        if let Some(std) = self.action_std() {
            out.insert("action_std".into(), json!(std));
        }
        if let Some(d) = self.dormant {
            out.insert("dormant_ratio".into(), json!(d));
        }
        out
    }
}

/// The preset a CPU-only pixel run gets when no --preset or --config is given.
pub(crate) const CPU_PRESET: &str = cp3er_agent::resolve::CPU_PRESET;

fn default_out(task: &str) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    PathBuf::from("runs")
        .join(task.replace('/', "_"))
        .join(format!("{secs}"))
}

/// The agent's observation spec from a session's specs.
fn obs_spec(session: &OpenSessionResponse, obs: ObsChoice) -> Result<ObsSpec> {
    let find = |name: &str| session.observation_specs.iter().find(|s| s.name == name);
    match obs {
        ObsChoice::Pixels => {
            let s = find("pixels").ok_or_else(|| anyhow!("the server sent no pixels spec"))?;
            if s.shape.len() != 3 {
                bail!("pixels spec has shape {:?}, expected [C, H, W]", s.shape);
            }
            Ok(ObsSpec::pixels(
                s.shape[0] as usize,
                s.shape[1] as usize,
                s.shape[2] as usize,
            ))
        }
        ObsChoice::State => {
            let s = find("state").ok_or_else(|| anyhow!("the server sent no state spec"))?;
            Ok(ObsSpec::state(s.shape.iter().product::<i64>() as usize))
        }
    }
}

fn obs_ref(o: &Observation) -> ObsRef<'_> {
    ObsRef {
        pixels: (!o.pixels.is_empty()).then_some(&o.pixels[..]),
        state: (!o.state.is_empty()).then_some(&o.state[..]),
    }
}

/// Policy-space actions (in [-1, 1], what the replay stores) and the same actions mapped to the
/// env's bounds (what the server is sent).
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct Actions {
    pub policy: Vec<f32>,
    pub env: Vec<f32>,
}

/// The learner's half of Algorithm 1, apart from the servers so that each phase can be tested:
/// the algorithm, the replay, the loop's counters and its RNG.
pub(crate) struct Learner {
    pub cfg: Config,
    pub agent: Box<dyn Algorithm>,
    pub replay: Replay,
    pub c: Counters,
    pub rng: AgentRng,
    pub spec: ObsSpec,
    pub action_dim: usize,
    /// Sampleable transitions needed before the first update: the seed frames' worth of agent
    /// steps (so a resume without its replay waits for new data), and at least one batch.
    pub min_replay: usize,
    pub device: Device,
    /// Per-update metrics since the last train row.
    pub window: Window,
}

impl Learner {
    pub fn new(
        cfg: &Config,
        agent: Box<dyn Algorithm>,
        c: Counters,
        rng: AgentRng,
        device: Device,
    ) -> Result<Learner> {
        let spec = agent.obs_spec();
        let action_dim = agent.action_dim();
        let replay = Replay::new(
            cfg.replay_capacity,
            spec,
            cfg.frame_stack,
            action_dim,
            cfg.nstep,
            cfg.gamma,
            cfg.sampler(),
        )?;
        Ok(Learner {
            cfg: cfg.clone(),
            agent,
            replay,
            c,
            rng,
            spec,
            action_dim,
            min_replay: (cfg.seed_frames / cfg.action_repeat).max(cfg.batch_size as u64) as usize,
            device,
            window: Window::default(),
        })
    }

    /// Phase "act": actions for `obs`, uniform in the box for the first `exploration_frames`
    /// (from the loop's RNG), the algorithm's own after that.
    pub fn act(&mut self, obs: &[&Observation], low: &[f64], high: &[f64]) -> Result<Actions> {
        let n = obs.len() * self.action_dim;
        let policy: Vec<f32> = if self.c.frame < self.cfg.exploration_frames {
            (0..n)
                .map(|_| self.rng.random_range(-1.0f32..=1.0))
                .collect()
        } else {
            self.agent.set_step(self.c.step);
            let x = obs_tensor(obs, self.spec)?.to_device(self.device);
            let a = Vec::<f32>::try_from(self.agent.act(&x, false).flatten(0, -1))?;
            self.window.add_actions(&a, self.action_dim);
            a
        };
        let mut env = policy.clone();
        to_env_actions(&mut env, low, high);
        Ok(Actions { policy, env })
    }

    /// Phase "store": the transition of replay stream `stream` (taken with policy action
    /// `action`) into the replay; counts frames and the updates it owes. Returns the
    /// observation the env acts on next (the reset observation after an episode's last step)
    /// and whether the episode ended.
    pub fn store(
        &mut self,
        stream: usize,
        action: &[f32],
        t: Timestep,
    ) -> Result<(Observation, bool)> {
        let obs = t.observation.unwrap_or_default();
        self.replay.push(
            stream,
            Transition {
                action,
                reward: t.reward,
                discount: t.discount,
                next_obs: obs_ref(&obs),
                terminated: t.terminated,
                truncated: t.truncated,
            },
        )?;
        self.c.step += 1;
        self.c.frame += self.cfg.action_repeat;
        self.c.owed += 1.0 / self.cfg.update_every_steps as f64;
        if t.step_type != StepType::Last as i32 {
            return Ok((obs, false));
        }
        self.c.episodes += 1;
        let next = t.reset_observation.unwrap_or_default();
        self.replay.start_episode(stream, obs_ref(&next))?;
        Ok((next, true))
    }

    /// Whether updates may run: past the seed frames, with enough sampleable transitions.
    pub fn may_update(&self) -> bool {
        self.c.frame >= self.cfg.seed_frames && self.replay.num_sampleable() >= self.min_replay
    }

    /// Phase "update": the updates owed (one per `update_every_steps` stored transitions),
    /// checking `stop` before each so a signal is answered within one update. Before the gates
    /// open nothing is owed beyond one update. Returns a reason to stop the run, if any.
    pub fn update(&mut self, stop: &AtomicBool) -> Result<Option<String>> {
        self.update_with(stop, &mut |_| Ok(()))
    }

    /// `update`, calling `between` before each update but the first (a multi-server loop
    /// stores the replies that arrived and acts for their servers there, so no server waits
    /// for the whole batch of updates). The updates the transitions stored by `between` owe
    /// are done too, so the updates per transition stay those of `update`; `between` must
    /// bound what it stores (the loop acts at most once per server in one call), or this may
    /// not return.
    pub fn update_with(
        &mut self,
        stop: &AtomicBool,
        between: &mut dyn FnMut(&mut Learner) -> Result<()>,
    ) -> Result<Option<String>> {
        if !self.may_update() {
            self.c.owed = self.c.owed.min(1.0);
            return Ok(None);
        }
        let mut first = true;
        while self.c.owed >= 1.0 {
            if stop.load(Ordering::Relaxed) {
                return Ok(None);
            }
            if !first {
                between(self)?;
            }
            first = false;
            self.c.owed -= 1.0;
            if self.c.updates == 0 {
                tracing::info!(
                    frame = self.c.frame,
                    transitions = self.replay.num_sampleable(),
                    "first update"
                );
            }
            self.agent.set_step(self.c.step);
            let batch = self.replay.sample(self.cfg.batch_size, &mut self.rng)?;
            let m = self.agent.update(&batch);
            self.c.updates += 1;
            if m.critic_skipped || m.actor_skipped {
                self.c.skipped_updates += 1;
                if self.agent.should_stop() {
                    return Ok(Some(format!(
                        "{} updates in a row had a non-finite loss or gradient \
                         (max_skipped_in_a_row = {}); check the learning rate and rewards",
                        m.skipped_in_a_row, self.cfg.max_skipped_in_a_row
                    )));
                }
            } else {
                self.window.add(&m);
            }
        }
        Ok(None)
    }

    /// Phase "checkpoint": the latest checkpoint (and the replay, with --save-replay: written
    /// first, so a crash between the two leaves a replay at least as new as the checkpoint).
    pub fn checkpoint(&self, info: &RunInfo, run_dir: &RunDir) -> Result<()> {
        if info.save_replay {
            self.replay.save(run_dir.replay())?;
        }
        self.save(info, &run_dir.latest())
    }

    /// Writes the algorithm with the loop's counters, RNG and run info to `path`.
    pub fn save(&self, info: &RunInfo, path: &std::path::Path) -> Result<()> {
        let extra = json!({ "counters": self.c, "loop_rng": rng_state(&self.rng), "run": info });
        self.agent
            .save(path, &extra)
            .with_context(|| format!("writing checkpoint {}", path.display()))
    }

    /// The algorithm, counters and loop RNG of a checkpoint (the replay is separate).
    pub fn load(
        path: &std::path::Path,
        device: Device,
    ) -> Result<(Box<dyn Algorithm>, Counters, AgentRng)> {
        let (agent, extra) = load_algorithm(path, device)
            .with_context(|| format!("--resume: {}", path.display()))?;
        let c: Counters =
            serde_json::from_value(extra.get("counters").cloned().unwrap_or_default())?;
        let rng = extra
            .get("loop_rng")
            .and_then(Value::as_str)
            .and_then(rng_from_state)
            .ok_or_else(|| anyhow!("{}: checkpoint has no loop RNG state", path.display()))?;
        Ok((agent, c, rng))
    }
}

/// Everything `run` sets up before the loop: run directory, servers, fleet, learner.
struct Setup {
    info: RunInfo,
    out: PathBuf,
    run_dir: RunDir,
    local: Option<LocalServer>,
    addrs: Vec<String>,
    fleet: Fleet,
    slots: Vec<Slot>,
    events: Vec<Event>,
    learner: Learner,
    low: Vec<f64>,
    high: Vec<f64>,
    k: usize,
}

/// The phases before the loop: open the run directory and config, connect the servers, wait
/// for the first session (its specs), build the learner.
fn setup(a: &TrainArgs) -> Result<Setup> {
    let (info, cfg, out, resume) = open_run(a)?;
    let mut run_dir = RunDir::open(&out)?;
    let device = crate::device(a.flags.device.device)?;
    let (local, mut fleet) = connect_servers(a, &info, &cfg, &run_dir, resume)?;
    let addrs = fleet.initial_addrs();
    let k = info.envs_per_server as usize;
    tracing::info!(task = %info.task, algo = cfg.algo.key(), servers = ?addrs, envs_per_server = k, out = %out.display(), "starting");
    let server_timeout = Duration::from_secs_f64(a.server_timeout);
    let slots: Vec<Slot> = (0..addrs.len()).map(|_| Slot::new(k)).collect();
    let (first_session, events) = first_session(&mut fleet, &addrs, server_timeout)?;
    // Refuse integer (Discrete / MultiDiscrete) actions before anything is built for them.
    let action_spec = continuous_action_spec(&first_session)?;
    let spec = obs_spec(&first_session, info.obs)?;
    let action_dim = action_spec.shape.iter().product::<i64>() as usize;
    let learner = if resume {
        let (l, dir) = resume_learner(&cfg, &info, &out, &run_dir, device)?;
        run_dir = dir;
        l
    } else {
        new_learner(&cfg, &info, &run_dir, spec, action_dim, device)?
    };
    warn_cpu_pixels(&cfg, &info, spec, action_dim, device)?;
    Ok(Setup {
        info,
        out,
        run_dir,
        local,
        addrs,
        fleet,
        slots,
        events,
        learner,
        low: action_spec.minimum.clone(),
        high: action_spec.maximum.clone(),
        k,
    })
}

/// Phase "open": the run's info, config and directory, and whether it resumes: a resumed run's
/// own (with a new frame budget if --frames is given), or a new run's from the flags.
fn open_run(a: &TrainArgs) -> Result<(RunInfo, Config, PathBuf, bool)> {
    match &a.resume {
        Some(dir) => {
            let (info, mut cfg) = RunDir::load_info(dir)?;
            if let Some(f) = a.flags.frames {
                cfg.num_train_frames = f; // extend (or shorten) the budget of a resumed run
            }
            Ok((info, cfg, dir.clone(), true))
        }
        None => {
            // The config `cp3er config` prints for the same options.
            let r = a.flags.resolve()?;
            tracing::info!("{}", r.task_settings);
            let cfg = r.config;
            let info = new_run_info(a, &cfg);
            let out = a.out.clone().unwrap_or_else(|| default_out(&a.flags.task));
            Ok((info, cfg, out, false))
        }
    }
}

/// The run info of a new run: task, seed and what its sessions ask the servers for (the image
/// size and render quality of the resolved config, where --image-size/--render-quality won).
fn new_run_info(a: &TrainArgs, cfg: &Config) -> RunInfo {
    RunInfo {
        task: a.flags.task.clone(),
        seed: a.seed,
        obs: a.flags.obs,
        image_size: cfg.image_size,
        envs_per_server: a.envs_per_server,
        servers: a.servers.servers.clone(),
        save_replay: a.save_replay,
        render_quality: cfg.render_quality.into(),
        preset: cfg.name.clone(),
        preset_version: cfg.preset_version,
        version: env!("CARGO_PKG_VERSION").into(),
    }
}

/// Phase "connect": the env servers (--servers, a resumed run's own, or an embedded local
/// server when there are none) and the fleet of their sessions. A resumed run draws new
/// episode seeds: the fleet mixes the frame it resumes from into them.
fn connect_servers(
    a: &TrainArgs,
    info: &RunInfo,
    cfg: &Config,
    run_dir: &RunDir,
    resume: bool,
) -> Result<(Option<LocalServer>, Fleet)> {
    let servers = if a.resume.is_some() && a.servers.servers.is_empty() {
        info.servers.clone()
    } else {
        a.servers.servers.clone()
    };
    let mut local = None;
    let server_list = if servers.is_empty() {
        let kind = crate::eval::observation_kind(info.obs, false);
        let args = crate::eval::local_server_args(kind, info.envs_per_server);
        let s = LocalServer::start(&args, Duration::from_secs(180))?;
        let addr = s.addr.clone();
        local = Some(s);
        addr
    } else {
        servers.clone()
    };
    let session = SessionOptions {
        task: info.task.clone(),
        num_envs: info.envs_per_server,
        seed: info.seed,
        frame_stack: cfg.frame_stack as u32,
        action_repeat: cfg.action_repeat as u32,
        image_size: info.image_size,
        observations: crate::eval::observation_kind(info.obs, false),
        newest_frame_only: true,
        packed_timesteps: true,
        render_quality: info.render_quality.into(),
    };
    let copts = a.servers.client_options()?;
    let epoch = if resume {
        RunDir::checkpoint_frame(&run_dir.latest())?
    } else {
        0
    };
    let fleet_opts = FleetOptions {
        epoch,
        ..FleetOptions::default()
    };
    let fleet = Fleet::start(&server_list, session, copts, fleet_opts)?;
    Ok((local, fleet))
}

/// Waits for the first server that answers: its session gives the specs. Returns it with the
/// events so far (its Ready included), which the loop handles first.
fn first_session(
    fleet: &mut Fleet,
    addrs: &[String],
    server_timeout: Duration,
) -> Result<(OpenSessionResponse, Vec<Event>)> {
    let mut events = Vec::new();
    loop {
        match fleet.next_event(server_timeout) {
            Some(Event::Ready {
                server,
                session,
                first,
            }) => {
                let s = (*session).clone();
                events.push(Event::Ready {
                    server,
                    session,
                    first,
                });
                return Ok((s, events));
            }
            Some(Event::Down {
                server,
                error,
                fatal,
            }) => {
                // (A server added by a re-resolution is not in `addrs` until its Added is handled.)
                let addr = fleet.addr(server).unwrap_or_default();
                tracing::warn!(server = %addr, "{error}");
                if fatal && addrs.len() == 1 {
                    bail!("{error}");
                }
            }
            Some(e) => events.push(e),
            None => bail!("no env server answered within {server_timeout:?} ({addrs:?})"),
        }
    }
}

/// Phase "build" of a resumed run: the algorithm, counters and loop RNG of its latest
/// checkpoint, and its replay when it was saved. The run directory loses the rows after the
/// checkpoint's frame and is opened again (returned).
fn resume_learner(
    cfg: &Config,
    info: &RunInfo,
    out: &std::path::Path,
    run_dir: &RunDir,
    device: Device,
) -> Result<(Learner, RunDir)> {
    let (agent, c, rng) = Learner::load(&run_dir.latest(), device)?;
    RunDir::truncate_after(out, c.frame)?;
    let run_dir = RunDir::open(out)?;
    tracing::info!(
        frame = c.frame,
        step = c.step,
        updates = c.updates,
        "resumed"
    );
    let mut l = Learner::new(cfg, agent, c, rng, device)?;
    if info.save_replay && run_dir.replay().exists() {
        l.replay = Replay::load(run_dir.replay())
            .with_context(|| format!("loading {}", run_dir.replay().display()))?;
        tracing::info!(transitions = l.replay.len(), "replay restored");
    }
    Ok((l, run_dir))
}

/// Phase "build" of a new run: writes its info and config, and builds a fresh algorithm,
/// replay and counters.
fn new_learner(
    cfg: &Config,
    info: &RunInfo,
    run_dir: &RunDir,
    spec: ObsSpec,
    action_dim: usize,
    device: Device,
) -> Result<Learner> {
    run_dir.save_info(info, cfg)?;
    let agent = new_algorithm(cfg, spec, action_dim, device, info.seed)?;
    let c = Counters {
        next_eval_frame: cfg.eval_every_frames,
        next_checkpoint_frame: cfg.checkpoint_every_frames,
        ..Counters::default()
    };
    Learner::new(
        cfg,
        agent,
        c,
        rng_from_seed(info.seed ^ 0x5eed_100b),
        device,
    )
}

/// Pixels without a GPU: says what an update costs and what the budget will take.
fn warn_cpu_pixels(
    cfg: &Config,
    info: &RunInfo,
    spec: ObsSpec,
    action_dim: usize,
    device: Device,
) -> Result<()> {
    if matches!(device, Device::Cpu) && spec.pixels.is_some() {
        let t = time_update(cfg, spec, action_dim)?;
        let updates = cfg.num_train_frames / cfg.action_repeat / cfg.update_every_steps;
        if cfg.name == CPU_PRESET {
            tracing::info!(
                "no GPU: training with the {CPU_PRESET} preset v{} (image {}x{}, {:?} frames, see `cp3er train --help`) at {t:.3} s per update, about {:.1} h of updates for {} frames",
                cfg.preset_version, info.image_size, info.image_size, info.render_quality, t * updates as f64 / 3600.0, cfg.num_train_frames
            );
        } else {
            let fast_hint = if info.render_quality == RenderChoice::Suite {
                ", and --render-quality fast draws frames 8-18x cheaper (no shadows)"
            } else {
                ""
            };
            tracing::warn!(
                "no GPU: pixel training runs on the CPU at {t:.2} s per update ({updates} updates for this budget). \
                 Without --preset, the CPU preset {CPU_PRESET} is used; for a quick run use --obs state{fast_hint}"
            );
        }
    }
    Ok(())
}

/// `cp3er train`: set up, then Algorithm 1's loop until the frame budget (or a signal, or a
/// reason to stop), then the final evaluation and checkpoint.
pub fn run(a: &TrainArgs) -> Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())?;
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())?;
    let mut s = setup(a)?;
    let (events, local, out) = (std::mem::take(&mut s.events), s.local.take(), s.out.clone());
    let mut t = Training::start(s, Duration::from_secs_f64(a.server_timeout));
    for e in events {
        t.farm.handle(e, &mut t.l, &mut t.run_dir)?;
    }
    let stop_reason = t.train(&stop)?;
    let (c, last_eval) = t.finish(stop_reason.is_none())?;
    drop(local);
    let summary = format!(
        "{} frames, {} updates ({} skipped), {:.0} s, last eval return {}, run dir {}",
        c.frame,
        c.updates,
        c.skipped_updates,
        c.wall_time,
        last_eval.map(|r| format!("{r:.1}")).unwrap_or("-".into()),
        out.display()
    );
    match stop_reason {
        None => {
            println!("done: {summary}");
            Ok(())
        }
        Some(r) if r == "interrupted" => {
            println!("interrupted, checkpoint written: {summary}");
            Ok(())
        }
        Some(r) => bail!("{r}; final checkpoint written: {summary}"),
    }
}

/// A run in its loop: the learner and the farm, the run directory they write, and what the
/// loop logs and when.
struct Training {
    cfg: Config,
    info: RunInfo,
    run_dir: RunDir,
    farm: Farm,
    l: Learner,
    progress: Progress,
    server_timeout: Duration,
    last_eval: Option<f64>,
    /// The frame and time of the last train row.
    frame_at_row: (u64, Instant),
    /// Since when no server has been live.
    all_down_since: Option<Instant>,
}

impl Training {
    /// The loop's state from what `setup` built (its events, local server and run path taken
    /// out): the wall clock of this process starts now.
    fn start(s: Setup, server_timeout: Duration) -> Training {
        let l = s.learner;
        let farm = Farm {
            fleet: s.fleet,
            slots: s.slots,
            addrs: s.addrs,
            k: s.k,
            low: s.low,
            high: s.high,
            last_train: None,
            started: Instant::now(),
            wall0: l.c.wall_time,
        };
        Training {
            cfg: l.cfg.clone(),
            info: s.info,
            run_dir: s.run_dir,
            farm,
            progress: Progress::new(l.cfg.num_train_frames, l.c.frame),
            server_timeout,
            last_eval: l.c.best_eval,
            frame_at_row: (l.c.frame, Instant::now()),
            all_down_since: None,
            l,
        }
    }

    /// Algorithm 1's loop: 1. act for every server that has replied, 2. step (send them the
    /// actions), 3. update (the updates owed, while the steps are in flight: the paper's
    /// update after the env's step, overlapped with it), 4. store the replies into the replay,
    /// then log, 5. evaluate and 6. checkpoint on their schedules. Until the frame budget;
    /// returns a reason to stop early, if any.
    fn train(&mut self, stop: &AtomicBool) -> Result<Option<String>> {
        while self.l.c.frame < self.cfg.num_train_frames {
            if stop.load(Ordering::Relaxed) {
                return Ok(Some("interrupted".into()));
            }
            // Events that arrived meanwhile (replies, reconnections, failures).
            self.farm.drain(&mut self.l, &mut self.run_dir)?;
            let idle = self.farm.actable(&self.l, &[]);
            if idle.is_empty() && !self.farm.slots.iter().any(|s| s.in_flight) {
                if let Some(reason) = self.wait_for_servers()? {
                    return Ok(Some(reason));
                }
                continue;
            }
            self.all_down_since = None;
            // 1. Act and 2. step; servers whose steps are in flight go on with them.
            self.farm.act(&idle, &mut self.l)?;
            // 3. Update: the updates owed, while the steps are in flight.
            if let Some(reason) = self.farm.update(&mut self.l, stop, &mut self.run_dir)? {
                return Ok(Some(reason));
            }
            // 4. Store: the replies, until a server may be acted for again.
            self.farm
                .store(&mut self.l, &mut self.run_dir, self.server_timeout)?;
            self.log()?;
            // 5. Evaluate and 6. checkpoint, on their schedules (steps of other servers may be
            // in flight meanwhile: their replies wait in the fleet's queue).
            self.evaluate_and_checkpoint()?;
        }
        Ok(None)
    }

    /// No server is live and none has a step in flight: waits for an event (500 ms at most).
    /// Returns a reason to stop once they have been gone for the server timeout.
    fn wait_for_servers(&mut self) -> Result<Option<String>> {
        let first = self.all_down_since.is_none();
        let since = *self.all_down_since.get_or_insert_with(Instant::now);
        if since.elapsed() > self.server_timeout {
            return Ok(Some(format!(
                "all env servers gone for {:?}",
                self.server_timeout
            )));
        }
        self.progress.all_down(first, self.server_timeout);
        if let Some(e) = self.farm.fleet.next_event(Duration::from_millis(500)) {
            self.farm.handle(e, &mut self.l, &mut self.run_dir)?;
        }
        Ok(None)
    }

    /// Phase "log": a train row every 30 s within long episodes (and one at every episode's
    /// end, in `Farm::handle`), and the progress.
    fn log(&mut self) -> Result<()> {
        let wall = self.farm.wall();
        if self.l.window.updates > 0 && self.frame_at_row.1.elapsed() > Duration::from_secs(30) {
            log_window(&mut self.run_dir, &mut self.l, wall, &mut self.frame_at_row)?;
        }
        let fps = self.l.c.frame as f64 / wall.max(1e-9);
        self.progress
            .report(self.l.c.frame, fps, self.farm.last_train, self.last_eval);
        Ok(())
    }

    /// Phases "evaluate" and "checkpoint", each when its frame has come.
    fn evaluate_and_checkpoint(&mut self) -> Result<()> {
        let (cfg, l) = (&self.cfg, &mut self.l);
        if cfg.eval_episodes > 0 && l.c.frame >= l.c.next_eval_frame {
            l.c.next_eval_frame += cfg.eval_every_frames;
            l.c.wall_time = self.farm.wall();
            let fleet = &self.farm.fleet;
            if let Some(r) =
                evaluate_and_record(fleet, &self.farm.slots, l, &self.info, &mut self.run_dir)?
            {
                self.last_eval = Some(r);
            }
        }
        if l.c.frame >= l.c.next_checkpoint_frame {
            l.c.next_checkpoint_frame += cfg.checkpoint_every_frames;
            l.c.wall_time = self.farm.wall();
            l.checkpoint(&self.info, &self.run_dir)?;
        }
        Ok(())
    }

    /// After the loop: the last train row, a final evaluation at the end of the budget (when
    /// `budget_met` and none ran at this frame), the final checkpoint either way, and the
    /// fleet's sessions closed. Returns the counters and the last eval return.
    fn finish(mut self, budget_met: bool) -> Result<(Counters, Option<f64>)> {
        self.progress.finish();
        let (cfg, l) = (&self.cfg, &mut self.l);
        if l.c.frame > self.frame_at_row.0 {
            log_window(
                &mut self.run_dir,
                l,
                self.farm.wall(),
                &mut self.frame_at_row,
            )?;
        }
        l.c.wall_time = self.farm.wall();
        let evaluated_here = l.c.next_eval_frame > l.c.frame
            && l.c.next_eval_frame - cfg.eval_every_frames == l.c.frame;
        if budget_met && !evaluated_here && cfg.eval_episodes > 0 {
            let fleet = &self.farm.fleet;
            if let Some(r) =
                evaluate_and_record(fleet, &self.farm.slots, l, &self.info, &mut self.run_dir)?
            {
                self.last_eval = Some(r);
            }
        }
        l.checkpoint(&self.info, &self.run_dir)?;
        self.farm.fleet.close();
        Ok((self.l.c, self.last_eval))
    }
}

/// The servers' half of the loop: the fleet, one slot per server, and the phases that talk to
/// them (act and step, update with acting between updates, store).
struct Farm {
    fleet: Fleet,
    slots: Vec<Slot>,
    addrs: Vec<String>,
    /// Envs per server.
    k: usize,
    low: Vec<f64>,
    high: Vec<f64>,
    last_train: Option<f64>,
    started: Instant,
    /// Wall time of the run before this process (a resumed run's).
    wall0: f64,
}

impl Farm {
    fn wall(&self) -> f64 {
        self.wall0 + self.started.elapsed().as_secs_f64()
    }

    /// Applies one fleet event to the loop's state: stores transitions (phase "store"),
    /// closes episodes with a train row, marks servers up or down.
    fn handle(&mut self, e: Event, l: &mut Learner, run_dir: &mut RunDir) -> Result<()> {
        let wall = self.wall();
        match e {
            Event::Ready { server, first, .. } => self.ready(server, first, l)?,
            Event::Added { server, addr } => {
                // A new server of a --servers name: its slot is the next index (never reused).
                debug_assert_eq!(server, self.slots.len());
                self.addrs.push(addr);
                self.slots.push(Slot::new(self.k));
                tracing::info!(server = %self.addrs[server], "env server added");
            }
            Event::Removed { server, addr } => {
                // Gone for good: like Down, and no event comes from it again.
                self.drop_out(server, l);
                self.slots[server].obs.clear();
                tracing::info!(server = %addr, "env server removed (its address left --servers)");
            }
            Event::Down { server, error, .. } => {
                if self.slots[server].live {
                    tracing::warn!(server = %self.addrs[server], "env server dropped out, its partial episodes are discarded: {error}");
                }
                self.drop_out(server, l);
            }
            Event::Stepped { server, timesteps } => {
                self.stepped(server, timesteps, l, wall, run_dir)?
            }
        }
        Ok(())
    }

    /// A server's session is ready: a fresh slot, its first observations start episodes.
    fn ready(&mut self, server: usize, first: Vec<Timestep>, l: &mut Learner) -> Result<()> {
        let k = self.k;
        if first.len() != k {
            bail!(
                "{}: session has {} envs, expected {k}",
                self.addrs[server],
                first.len()
            );
        }
        let slot = &mut self.slots[server];
        *slot = Slot::new(k);
        slot.obs = first
            .into_iter()
            .map(|t| t.observation.unwrap_or_default())
            .collect();
        for (env, o) in slot.obs.iter().enumerate() {
            l.replay.start_episode(server * k + env, obs_ref(o))?;
        }
        slot.live = true;
        tracing::info!(server = %self.addrs[server], "env server ready");
        Ok(())
    }

    /// A server is down or removed: its partial episodes leave the replay, its step in flight
    /// is lost.
    fn drop_out(&mut self, server: usize, l: &mut Learner) {
        for env in 0..self.k {
            l.replay.abandon(server * self.k + env);
        }
        let slot = &mut self.slots[server];
        slot.live = false;
        slot.in_flight = false;
    }

    /// Phase "store" of one server's reply: each env's transition into the replay, with a
    /// train row at each episode's end.
    fn stepped(
        &mut self,
        server: usize,
        timesteps: Vec<Timestep>,
        l: &mut Learner,
        wall: f64,
        run_dir: &mut RunDir,
    ) -> Result<()> {
        let k = self.k;
        let slot = &mut self.slots[server];
        slot.in_flight = false;
        let a = l.action_dim;
        for t in timesteps {
            let env = t.env_id as usize;
            if env >= k {
                bail!(
                    "{}: timestep for env {env} of a {k}-env session",
                    self.addrs[server]
                );
            }
            slot.ep_return[env] += t.reward as f64;
            if t.info.get("success").is_some_and(|s| *s > 0.5) {
                slot.ep_success[env] = true;
            }
            let action = &slot.actions[env * a..(env + 1) * a];
            let (next, ended) = l.store(server * k + env, action, t)?;
            slot.obs[env] = next;
            if ended {
                let ret = std::mem::take(&mut slot.ep_return[env]);
                let success = std::mem::take(&mut slot.ep_success[env]);
                self.last_train = Some(ret);
                log_episode(run_dir, l, wall, ret, success)?;
            }
        }
        Ok(())
    }

    /// Handles every event that has arrived, without waiting; whether there was any.
    fn drain(&mut self, l: &mut Learner, run_dir: &mut RunDir) -> Result<bool> {
        let mut any = false;
        while let Some(e) = self.fleet.try_event() {
            any = true;
            self.handle(e, l, run_dir)?;
        }
        Ok(any)
    }

    /// The servers to act for now, in order: live, with no step in flight, not in `skip`, and
    /// while the frames in flight (theirs included) stay short of the budget, so the run ends
    /// at the budget with no step left in flight (the last step may pass it, as in a loop
    /// that waits for every server).
    fn actable(&self, l: &Learner, skip: &[bool]) -> Vec<usize> {
        let per_step = self.k as u64 * l.cfg.action_repeat;
        let in_flight = self.slots.iter().filter(|s| s.in_flight).count() as u64;
        let mut planned = l.c.frame + in_flight * per_step;
        let mut out = Vec::new();
        for (s, slot) in self.slots.iter().enumerate() {
            if slot.live
                && !slot.in_flight
                && !skip.get(s).copied().unwrap_or(false)
                && planned < l.cfg.num_train_frames
            {
                out.push(s);
                planned += per_step;
            }
        }
        out
    }

    /// Phases "act" and "step" for `servers`: one batch of actions for all their envs, each
    /// server sent its part at once.
    fn act(&mut self, servers: &[usize], l: &mut Learner) -> Result<()> {
        if servers.is_empty() {
            return Ok(());
        }
        let obs: Vec<&Observation> = servers
            .iter()
            .flat_map(|&s| self.slots[s].obs.iter())
            .collect();
        let acts = l.act(&obs, &self.low, &self.high)?;
        let per = self.k * l.action_dim;
        for (j, &s) in servers.iter().enumerate() {
            let part = j * per..(j + 1) * per;
            self.fleet.step(s, acts.env[part.clone()].to_vec());
            self.slots[s].actions = acts.policy[part].to_vec();
            self.slots[s].in_flight = true;
        }
        Ok(())
    }

    /// Phase "update": the updates owed, while the steps are in flight. With several servers,
    /// the replies that arrive meanwhile are stored and their servers sent their next actions
    /// between two updates (each server at most once per phase, so what is stored meanwhile
    /// stays bounded; the updates it owes are done in the same phase, so the updates per
    /// transition stay those of `Learner::update`), and no server waits for the whole batch of
    /// updates. A single server is not: its run stays a function of its seed (every action is
    /// taken after the same updates), and its next request is written the moment it is acted
    /// for. Time spent storing and acting between updates is not update time.
    fn update(
        &mut self,
        l: &mut Learner,
        stop: &AtomicBool,
        run_dir: &mut RunDir,
    ) -> Result<Option<String>> {
        let t_update = Instant::now();
        let mut between_s = 0.0;
        let reason = if self.slots.len() > 1 {
            let mut acted = vec![false; self.slots.len()];
            let mut between = |l: &mut Learner| -> Result<()> {
                let t = Instant::now();
                if self.drain(l, run_dir)? {
                    acted.resize(self.slots.len(), false); // servers added meanwhile
                    let idle = self.actable(l, &acted);
                    for &s in &idle {
                        acted[s] = true;
                    }
                    self.act(&idle, l)?;
                }
                between_s += t.elapsed().as_secs_f64();
                Ok(())
            };
            l.update_with(stop, &mut between)?
        } else {
            l.update(stop)?
        };
        l.window.update_s += t_update.elapsed().as_secs_f64() - between_s;
        Ok(reason)
    }

    /// Phase "store": waits for replies, putting each into the replay, until some server may
    /// be acted for (the first to answer, as EnvPool's `recv` returns the first envs to
    /// finish), or none is in flight. The others' steps stay in flight. Replies of one server
    /// come in order, so each env's transitions reach its replay stream in order. A wait of
    /// `timeout` without any event gives up the steps in flight (their servers are acted for
    /// again; a dead one is reported by the fleet).
    fn store(&mut self, l: &mut Learner, run_dir: &mut RunDir, timeout: Duration) -> Result<()> {
        let t_wait = Instant::now();
        self.drain(l, run_dir)?;
        while self.slots.iter().any(|s| s.in_flight) && self.actable(l, &[]).is_empty() {
            match self.fleet.next_event(timeout) {
                Some(e) => self.handle(e, l, run_dir)?,
                None => {
                    for s in self.slots.iter_mut() {
                        s.in_flight = false;
                    }
                }
            }
        }
        l.window.env_wait_s += t_wait.elapsed().as_secs_f64();
        Ok(())
    }
}

/// A train row of the updates since the last row (within long episodes and at the end).
fn log_window(
    run_dir: &mut RunDir,
    l: &mut Learner,
    wall: f64,
    since: &mut (u64, Instant),
) -> Result<()> {
    let fps = (l.c.frame - since.0) as f64 / since.1.elapsed().as_secs_f64().max(1e-9);
    let mut row = l.window.row();
    row.insert("kind".into(), json!("train"));
    row.insert("frame".into(), json!(l.c.frame));
    row.insert("step".into(), json!(l.c.step));
    row.insert("wall_time".into(), json!(wall));
    row.insert("fps".into(), json!(fps));
    row.insert("skipped_updates".into(), json!(l.c.skipped_updates));
    run_dir.log(&Value::Object(row))?;
    l.window = Window::default();
    *since = (l.c.frame, Instant::now());
    Ok(())
}

/// The train row of an episode's end: its return and success, and the updates since the last
/// row.
fn log_episode(
    run_dir: &mut RunDir,
    l: &mut Learner,
    wall: f64,
    ret: f64,
    success: bool,
) -> Result<()> {
    let mut row = l.window.row();
    row.insert("kind".into(), json!("train"));
    row.insert("frame".into(), json!(l.c.frame));
    row.insert("step".into(), json!(l.c.step));
    row.insert("episode".into(), json!(l.c.episodes));
    row.insert("wall_time".into(), json!(wall));
    row.insert("fps".into(), json!(l.c.frame as f64 / wall.max(1e-9)));
    row.insert("episode_return".into(), json!(ret));
    row.insert("success".into(), json!(success));
    row.insert("skipped_updates".into(), json!(l.c.skipped_updates));
    run_dir.log(&Value::Object(row))?;
    l.window = Window::default();
    Ok(())
}

/// Evaluates on the first live server that can (in server order); None when none is live or
/// every one failed (the loop tries again at the next evaluation).
fn run_eval(
    fleet: &Fleet,
    slots: &[Slot],
    agent: &mut dyn Algorithm,
    info: &RunInfo,
    cfg: &Config,
    frame: u64,
) -> Result<Option<crate::eval::EvalResult>> {
    let live: Vec<usize> = (0..slots.len()).filter(|&s| slots[s].live).collect();
    if live.is_empty() {
        tracing::warn!("no live env server for evaluation at frame {frame}; skipped");
        return Ok(None);
    }
    let record = info.obs == ObsChoice::Pixels;
    let opts = eval_session(
        info,
        cfg,
        cfg.eval_episodes,
        info.seed.wrapping_add(1_000_000_007).wrapping_add(frame),
        record,
    );
    // A server failing during evaluation hands it to the next live one (a draining server
    // refuses new calls while it still answers its training stream, until its grace ends);
    // when every one fails, that evaluation is skipped and training goes on.
    for (n, &server) in live.iter().enumerate() {
        let t = Instant::now();
        match fleet
            .connect(server)
            .and_then(|mut conn| fleet.block_on(evaluate(&mut conn, agent, &opts, record)))
        {
            Ok(r) => {
                tracing::info!(frame, episodes = r.returns.len(), eval_return = format!("{:.1}", r.mean()), success_rate = ?r.success_rate, seconds = format!("{:.1}", t.elapsed().as_secs_f64()), "eval");
                return Ok(Some(r));
            }
            Err(e) if n + 1 < live.len() => {
                tracing::warn!(
                    frame,
                    "evaluation failed, trying the next live server: {e:#}"
                )
            }
            Err(e) => tracing::warn!(frame, "evaluation failed and is skipped: {e:#}"),
        }
    }
    Ok(None)
}

/// Phase "evaluate": evaluates, logs the eval row, writes eval.gif, curves.png and (on a new
/// best) the best checkpoint. Returns the mean return, or None when the evaluation could not run.
fn evaluate_and_record(
    fleet: &Fleet,
    slots: &[Slot],
    l: &mut Learner,
    info: &RunInfo,
    run_dir: &mut RunDir,
) -> Result<Option<f64>> {
    let Some(r) = run_eval(fleet, slots, l.agent.as_mut(), info, &l.cfg, l.c.frame)? else {
        return Ok(None);
    };
    run_dir.log(&r.row(l.c.frame, l.c.step, l.c.wall_time))?;
    if !r.video.frames.is_empty() {
        r.video.save(&run_dir.path.join("eval.gif"), 30)?;
    }
    if l.c.best_eval.is_none_or(|b| r.mean() > b) {
        l.c.best_eval = Some(r.mean());
        l.save(info, &run_dir.best())?;
    }
    let curve = crate::plot::eval_curve(&run_dir.path, false);
    if let Err(e) = curve.and_then(|cv| {
        crate::plot::draw(
            &[cv],
            &run_dir.path.join("curves.png"),
            "eval episode return",
        )
    }) {
        tracing::warn!("curves.png not written: {e:#}");
    }
    Ok(Some(r.mean()))
}

/// Seconds per update of this config, measured on a throwaway agent and a zero batch.
fn time_update(cfg: &Config, spec: ObsSpec, action_dim: usize) -> Result<f64> {
    let mut probe = new_algorithm(cfg, spec, action_dim, Device::Cpu, 0)?;
    let b = cfg.batch_size as i64;
    let obs = match spec.pixels {
        Some((ch, h, w)) => tch::Tensor::zeros(
            [b, ch as i64, h as i64, w as i64],
            (tch::Kind::Uint8, Device::Cpu),
        ),
        None => tch::Tensor::zeros(
            [b, spec.state_dim.unwrap_or(1) as i64],
            (tch::Kind::Float, Device::Cpu),
        ),
    };
    let batch = cp3er_agent::Batch {
        next_obs: obs.shallow_clone(),
        obs,
        action: tch::Tensor::zeros([b, action_dim as i64], (tch::Kind::Float, Device::Cpu)),
        reward: tch::Tensor::zeros([b, 1], (tch::Kind::Float, Device::Cpu)),
        discount: tch::Tensor::ones([b, 1], (tch::Kind::Float, Device::Cpu)),
    };
    probe.update(&batch); // the first update allocates; time the second
    let t = Instant::now();
    probe.update(&batch);
    Ok(t.elapsed().as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;
    use cp3er_agent::Algo;

    const LOW: [f64; 2] = [0.0, -5.0];
    const HIGH: [f64; 2] = [10.0, -3.0];

    #[test]
    fn window_action_std_and_bounds_match_their_formulas() {
        let mut w = Window::default();
        assert!(w.action_std().is_none() && !w.row().contains_key("action_std"));
        // Component 0: 1, -1, 1, -1 (std 1, all at a bound); component 1: 0.5 always (std 0).
        w.add_actions(&[1.0, 0.5, -1.0, 0.5], 2);
        w.add_actions(&[1.0, 0.5, -1.0, 0.5], 2);
        assert!((w.action_std().unwrap() - 0.5).abs() < 1e-9);
        let row = w.row();
        assert_eq!(row["action_at_bound"], json!(0.5));
        // A policy collapsed onto one corner for every state: std 0, every component at a bound.
        let mut c = Window::default();
        c.add_actions(&[1.0, -1.0, 1.0, -1.0, 1.0, -1.0], 2);
        assert!(c.action_std().unwrap().abs() < 1e-9);
        assert_eq!(c.row()["action_at_bound"], json!(1.0));
        // Three values 0, 0.3, 0.6 in one component: population std 0.3 * sqrt(2/3).
        let mut t = Window::default();
        t.add_actions(&[0.0, 0.3, 0.6], 1);
        assert!((t.action_std().unwrap() - 0.3 * (2.0f64 / 3.0).sqrt()).abs() < 1e-6);
    }

    fn cfg(algo: Algo) -> Config {
        Config {
            algo,
            batch_size: 4,
            seed_frames: 20,
            exploration_frames: 40,
            update_every_steps: 2,
            action_repeat: 2,
            nstep: 1,
            replay_capacity: 1000,
            ..Config::preset("tiny").unwrap()
        }
    }

    fn state(x: f32) -> Observation {
        Observation {
            state: vec![x, 1.0 - x],
            ..Default::default()
        }
    }

    fn learner(cfg: &Config) -> Learner {
        let agent = new_algorithm(cfg, ObsSpec::state(2), 2, Device::Cpu, 1).unwrap();
        let mut l = Learner::new(
            cfg,
            agent,
            Counters::default(),
            rng_from_seed(3),
            Device::Cpu,
        )
        .unwrap();
        l.replay.start_episode(0, obs_ref(&state(0.0))).unwrap();
        l
    }

    /// A fake env: the next state is the first action; episodes of 7 steps.
    fn timestep(step: u64, action: &[f32]) -> Timestep {
        let last = (step + 1).is_multiple_of(7);
        Timestep {
            step_type: if last { StepType::Last } else { StepType::Mid } as i32,
            observation: Some(state(action[0])),
            reward: action[0],
            discount: 1.0,
            truncated: last,
            reset_observation: last.then(|| state(0.0)),
            ..Default::default()
        }
    }

    /// `n` iterations of the loop's phases for one env: act, update, store. Returns the
    /// actions taken and the update count after each iteration.
    fn run(l: &mut Learner, obs: &mut Observation, n: usize) -> Vec<(Actions, u64)> {
        let stop = AtomicBool::new(false);
        (0..n)
            .map(|_| {
                let acts = l.act(&[&*obs], &LOW, &HIGH).unwrap();
                assert!(l.update(&stop).unwrap().is_none());
                let t = timestep(l.c.step, &acts.env);
                let (next, _) = l.store(0, &acts.policy, t).unwrap();
                *obs = next;
                (acts, l.c.updates)
            })
            .collect()
    }

    #[test]
    fn updates_wait_for_the_seed_frames_then_one_per_update_every_steps() {
        for algo in [Algo::Cp3er, Algo::Drqv2] {
            let cfg = cfg(algo);
            let mut l = learner(&cfg);
            let mut obs = state(0.0);
            let trace = run(&mut l, &mut obs, 60);
            // 20 seed frames = 10 agent steps (and min_replay = 10 transitions): the update of
            // iteration i runs before its store, so iterations 0..10 update nothing, and the
            // owed count is held at one meanwhile: iteration 10 runs exactly one update.
            assert!(
                trace[..10].iter().all(|(_, u)| *u == 0),
                "{algo:?}: {trace:?}"
            );
            assert_eq!(trace[10].1, 1, "{algo:?}");
            // Then one update per 2 stored transitions (one owed update carried over).
            assert_eq!(trace[59].1 - trace[19].1, 20, "{algo:?}");
            assert_eq!(l.agent.num_updates(), l.c.updates);
            assert_eq!((l.c.step, l.c.frame), (60, 120));
        }
    }

    #[test]
    fn the_owed_update_loop_stops_at_the_stop_flag() {
        let cfg = cfg(Algo::Cp3er);
        let mut l = learner(&cfg);
        let mut obs = state(0.0);
        run(&mut l, &mut obs, 30);
        l.c.owed = 50.0;
        let before = l.c.updates;
        assert!(l.update(&AtomicBool::new(true)).unwrap().is_none());
        assert_eq!(
            l.c.updates, before,
            "updates ran after the stop flag was set"
        );
        assert_eq!(l.c.owed, 50.0);
    }

    #[test]
    fn what_is_stored_between_updates_owes_its_updates_in_the_same_phase() {
        // The multi-server loop stores replies and acts between updates: the transitions
        // stored there owe their 1 / update_every_steps like any other, and are paid before
        // the phase returns, so the updates per transition stay those of the lockstep loop.
        let cfg = cfg(Algo::Cp3er);
        let mut l = learner(&cfg);
        let mut obs = state(0.0);
        run(&mut l, &mut obs, 30); // past the gates
        let (before, owed0) = (l.c.updates, l.c.owed);
        l.c.owed += 2.0;
        let (mut calls, mut stored) = (0u64, 0u64);
        let stop = AtomicBool::new(false);
        let mut between = |l: &mut Learner| -> Result<()> {
            calls += 1;
            if stored < 5 {
                let acts = l.act(&[&obs], &LOW, &HIGH)?;
                let t = timestep(l.c.step, &acts.env);
                obs = l.store(0, &acts.policy, t)?.0;
                stored += 1;
            }
            Ok(())
        };
        assert!(l.update_with(&stop, &mut between).unwrap().is_none());
        let done = l.c.updates - before;
        let owed = owed0 + 2.0 + stored as f64 / cfg.update_every_steps as f64;
        assert_eq!(done, owed.floor() as u64, "{stored} stored between updates");
        assert!(
            stored >= 2 && l.c.owed < 1.0,
            "{stored} stored, {} owed",
            l.c.owed
        );
        // Called before every update but the first.
        assert_eq!(calls, done - 1);
    }

    #[test]
    fn exploration_is_uniform_in_the_box_then_the_policy_acts() {
        let cfg = Config {
            exploration_frames: 4000,
            ..cfg(Algo::Cp3er)
        };
        let mut l = learner(&cfg);
        let obs = state(0.5);
        let mut xs = Vec::new();
        for _ in 0..1000 {
            xs.extend(l.act(&[&obs], &LOW, &HIGH).unwrap().policy);
        }
        let n = xs.len() as f64;
        let mean = xs.iter().map(|&x| x as f64).sum::<f64>() / n;
        let var = xs.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
        assert!(xs.iter().all(|x| (-1.0..=1.0).contains(x)));
        // U[-1, 1]: mean 0, variance 1/3 (standard errors 0.013 and 0.006 for 2000 draws).
        assert!(
            mean.abs() < 0.05 && (var - 1.0 / 3.0).abs() < 0.03,
            "mean {mean} var {var}"
        );
        // Past the exploration frames the loop's RNG is not drawn from: the algorithm acts.
        l.c.frame = cfg.exploration_frames;
        let before = rng_state(&l.rng);
        l.act(&[&obs], &LOW, &HIGH).unwrap();
        assert_eq!(rng_state(&l.rng), before);
    }

    #[test]
    fn the_replay_stores_policy_space_actions_and_the_env_gets_its_bounds() {
        for frame in [0, 1000] {
            let cfg = cfg(Algo::Cp3er);
            let mut l = learner(&cfg);
            l.c.frame = frame; // uniform exploration, then the policy's own actions
            let mut obs = state(0.0);
            let trace = run(&mut l, &mut obs, 40);
            let mut policy = Vec::new();
            for (acts, _) in &trace {
                for (i, (p, e)) in acts.policy.iter().zip(&acts.env).enumerate() {
                    let (lo, hi) = (LOW[i % 2] as f32, HIGH[i % 2] as f32);
                    assert!((-1.0..=1.0).contains(p));
                    assert!((lo..=hi).contains(e), "env action {e} outside [{lo}, {hi}]");
                    let want = lo + (p + 1.0) * 0.5 * (hi - lo);
                    assert!((e - want).abs() < 1e-5);
                }
                policy.push(acts.policy.clone());
            }
            let b = l.replay.sample(32, &mut rng_from_seed(1)).unwrap();
            let stored = Vec::<f32>::try_from(b.action.flatten(0, -1)).unwrap();
            for a in stored.chunks(2) {
                assert!(
                    policy.iter().any(|p| p == a),
                    "replay action {a:?} was never a policy action"
                );
            }
        }
    }

    #[test]
    fn a_resumed_learner_continues_exactly_as_the_uninterrupted_one() {
        for algo in [Algo::Cp3er, Algo::Drqv2] {
            let cfg = Config {
                stddev_schedule: "linear(1.0,0.1,100)".into(),
                ..cfg(algo)
            };
            let dir = std::env::temp_dir().join(format!(
                "cp3er-resume-{}-{}",
                std::process::id(),
                algo.key()
            ));
            std::fs::create_dir_all(&dir).unwrap();
            let info = RunInfo {
                task: "test".into(),
                seed: 1,
                obs: ObsChoice::State,
                image_size: 84,
                envs_per_server: 1,
                servers: String::new(),
                save_replay: true,
                render_quality: crate::RenderChoice::Suite,
                preset: cfg.name.clone(),
                preset_version: cfg.preset_version,
                version: "test".into(),
            };
            // Checkpoint at an episode's end (35 = 5 x 7 steps): a resumed run restarts the
            // episodes in progress, so the two runs see the same episodes from here on.
            let mut l = learner(&cfg);
            let mut obs = state(0.0);
            run(&mut l, &mut obs, 35);
            l.save(&info, &dir.join("ckpt.safetensors")).unwrap();
            l.replay.save(dir.join("replay.bin")).unwrap();
            let mut obs2 = obs.clone();
            let a = run(&mut l, &mut obs, 25);

            let (agent, c, rng) =
                Learner::load(&dir.join("ckpt.safetensors"), Device::Cpu).unwrap();
            let mut r = Learner::new(&cfg, agent, c, rng, Device::Cpu).unwrap();
            r.replay = Replay::load(dir.join("replay.bin")).unwrap();
            r.replay.start_episode(0, obs_ref(&obs2)).unwrap();
            let b = run(&mut r, &mut obs2, 25);
            assert_eq!(
                a, b,
                "{algo:?}: actions or update counts differ after the resume"
            );
            assert_eq!(l.c, r.c, "{algo:?}");
            assert_eq!(rng_state(&l.rng), rng_state(&r.rng));
            let (x, y) = (
                l.replay.sample(8, &mut l.rng).unwrap(),
                r.replay.sample(8, &mut r.rng).unwrap(),
            );
            assert!(x.obs.equal(&y.obs) && x.action.equal(&y.action));
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    #[derive(clap::Parser)]
    struct TrainCli {
        #[command(flatten)]
        a: TrainArgs,
    }

    #[test]
    fn a_slow_server_does_not_pace_the_fast_one() {
        use clap::Parser;
        // Two sessions on one real server: one direct (through a proxy that only counts), one
        // behind a link with 200 ms latency. The old loop waited for every server's reply
        // before acting again, so both took the same number of steps, at the slow one's pace.
        let server = crate::test_server::start_server(false, &[]);
        let proxy_rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        use crate::test_proxy::DelayProxy;
        let delay = Duration::from_millis(200);
        let fast = DelayProxy::start(&proxy_rt, server.addr.clone(), Duration::ZERO);
        let slow = DelayProxy::start(&proxy_rt, server.addr.clone(), delay);
        let dir = std::env::temp_dir().join(format!("cp3er-pace-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let frames: u64 = 2400;
        let servers = format!("{},{}", fast.addr, slow.addr);
        let out = dir.display().to_string();
        let frames_arg = frames.to_string();
        let args = TrainCli::try_parse_from([
            "train",
            "--task",
            "dmc/cartpole_swingup",
            "--obs",
            "state",
            "--preset",
            "tiny",
            "--envs-per-server",
            "2",
            "--device",
            "cpu",
            "--frames",
            &frames_arg,
            "--set",
            "eval_episodes=0",
            "--servers",
            &servers,
            "--call-timeout",
            "20",
            "--server-timeout",
            "30",
            "--out",
            &out,
        ])
        .unwrap()
        .a;
        let (fast0, slow0) = (fast.bytes(), slow.bytes());
        let t = Instant::now();
        crate::train::run(&args).unwrap();
        let took = t.elapsed().as_secs_f64();
        let (f, sl) = (fast.bytes() - fast0, slow.bytes() - slow0);
        // Over the run (several seconds: the slow link alone takes 200 ms a step), the fast
        // server took more of the steps: bytes of its replies, opening included, which is the
        // same for both. In lockstep the ratio is 1; with the loop acting for whichever server
        // replied it is about 5 on an idle machine. A ratio, not a wall-time bound, so a loaded
        // machine (which slows both) does not fail it.
        assert!(
            f as f64 >= 1.5 * sl as f64,
            "fast server sent {f} bytes, slow one {sl} in {took:.1} s: paced by the slow one"
        );
        let rows = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
        let last = rows
            .lines()
            .filter_map(|r| serde_json::from_str::<Value>(r).ok())
            .filter_map(|r| r["frame"].as_u64())
            .max();
        // The budget is met exactly (a multiple of a step's 4 frames): no step is sent that the
        // budget does not need, none is left in flight.
        assert_eq!(last, Some(frames), "{rows}");
        // Acting between updates does not skip updates: every transition past the gates owes
        // its 1 / update_every_steps (the loop ends with at most a few transitions' worth
        // undone, as the lockstep loop did).
        let rows: Vec<Value> = rows
            .lines()
            .filter_map(|r| serde_json::from_str::<Value>(r).ok())
            .filter(|r| r["kind"] == "train")
            .collect();
        let done: u64 = rows
            .iter()
            .filter_map(|r| r["updates_in_row"].as_u64())
            .sum::<u64>()
            + rows
                .last()
                .and_then(|r| r["skipped_updates"].as_u64())
                .unwrap_or(0);
        let steps = rows.last().and_then(|r| r["step"].as_u64()).unwrap_or(0);
        let cfg = Config::preset("tiny").unwrap();
        let gate = cfg.seed_frames / cfg.action_repeat + 4 * cfg.nstep as u64 + 4;
        let owed = steps.saturating_sub(gate) / cfg.update_every_steps;
        assert!(
            done + 10 >= owed && done <= owed + 10,
            "{done} updates for {steps} agent steps: {owed} owed"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
