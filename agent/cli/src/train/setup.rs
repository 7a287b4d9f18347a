//! The run's setup, before the loop: the run directory and config, the servers and the fleet
//! of their sessions, the first session's specs, and the learner (new, or a resumed run's).
use super::farm::{Farm, FarmSpec};
use super::learner::{Counters, Learner};
use crate::run_config::RunConfig;
use crate::rundir::{RunDir, RunInfo};
use crate::{ObsChoice, RenderChoice, TrainArgs};
use anyhow::{anyhow, bail, Context, Result};
use cp3er_agent::noise::rng_from_seed;
use cp3er_agent::{new_algorithm, Config, ObsSpec, Replay};
use cp3er_fleet::{
    continuous_action_spec, Event, Fleet, FleetOptions, LocalServer, SessionOptions,
};
use cp3er_proto::OpenSessionResponse;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tch::Device;

/// The preset a CPU-only pixel run gets when no --preset or --config is given.
const CPU_PRESET: &str = crate::resolve::CPU_PRESET;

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

/// Everything `run` sets up before the loop: run directory, servers, farm, learner.
pub(crate) struct Setup {
    pub info: RunInfo,
    pub out: PathBuf,
    pub run_dir: RunDir,
    /// The embedded env server, when no --servers were given (stopped on drop).
    pub local: Option<LocalServer>,
    pub farm: Farm,
    /// The fleet's events until the first session was ready (its Ready included), which the
    /// loop handles first.
    pub events: Vec<Event>,
    pub learner: Learner,
}

/// The phases before the loop: open the run directory and config, connect the servers, wait
/// for the first session (its specs), build the learner. The farm's wall clock starts last.
pub(crate) fn setup(a: &TrainArgs) -> Result<Setup> {
    let (info, cfg, out, resume) = open_run(a)?;
    let mut run_dir = RunDir::open(&out)?;
    let device = crate::device(a.flags.device.device)?;
    // The precision the device runs (bf16 only where it has it, with a warning where it does
    // not), so that config.toml records what ran.
    let mut cfg = cfg;
    cfg.method.precision = cp3er_agent::encoder::effective_precision(cfg.method.precision, device);
    let (local, mut fleet) = connect_servers(a, &info, &cfg, &run_dir, resume)?;
    let addrs = fleet.initial_addrs();
    let k = info.envs_per_server as usize;
    tracing::info!(task = %info.task, algo = cfg.algo.key(), servers = ?addrs, envs_per_server = k, out = %out.display(), "starting");
    let server_timeout = Duration::from_secs_f64(a.server_timeout);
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
    let farm = Farm::new(FarmSpec {
        fleet,
        addrs,
        k,
        action_dim,
        low: action_spec.minimum.clone(),
        high: action_spec.maximum.clone(),
        action_repeat: cfg.schedule.action_repeat,
        budget: cfg.schedule.num_train_frames,
        wall0: learner.counters().wall_time,
    });
    Ok(Setup {
        info,
        out,
        run_dir,
        local,
        farm,
        events,
        learner,
    })
}

/// Phase "open": the run's info, config and directory, and whether it resumes: a resumed run's
/// own (with a new frame budget if --frames is given), or a new run's from the flags.
fn open_run(a: &TrainArgs) -> Result<(RunInfo, Config, PathBuf, bool)> {
    match &a.resume {
        Some(dir) => {
            let (info, mut cfg) = RunDir::load_info(dir)?;
            if let Some(f) = a.flags.frames {
                cfg.schedule.num_train_frames = f; // extend (or shorten) the budget of a resumed run
            }
            Ok((info, cfg, dir.clone(), true))
        }
        None => {
            // The config `cp3er config` prints for the same options.
            let r = a.flags.resolve()?;
            tracing::info!("{}", r.task_settings);
            let info = new_run_info(a, &r.config);
            let cfg = r.config.agent;
            let out = a.out.clone().unwrap_or_else(|| default_out(&a.flags.task));
            Ok((info, cfg, out, false))
        }
    }
}

/// The run info of a new run: task, seed and what its sessions ask the servers for (the image
/// size and render quality of the resolved config, where --image-size/--render-quality won).
fn new_run_info(a: &TrainArgs, cfg: &RunConfig) -> RunInfo {
    RunInfo {
        task: a.flags.task.clone(),
        seed: a.seed,
        obs: a.flags.obs,
        image_size: cfg.render.image_size,
        envs_per_server: a.envs_per_server,
        servers: a.servers.servers.clone(),
        save_replay: a.save_replay,
        render_quality: cfg.render.render_quality,
        preset: cfg.agent.name.clone(),
        preset_version: cfg.agent.preset_version,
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
        frame_stack: cfg.schedule.frame_stack as u32,
        action_repeat: cfg.schedule.action_repeat as u32,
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
        let replay = Replay::load(run_dir.replay())
            .with_context(|| format!("loading {}", run_dir.replay().display()))?;
        l.restore_replay(replay);
        tracing::info!(transitions = l.replay_len(), "replay restored");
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
        next_eval_frame: cfg.schedule.eval_every_frames,
        next_checkpoint_frame: cfg.schedule.checkpoint_every_frames,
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
        let updates = cfg.schedule.num_train_frames
            / cfg.schedule.action_repeat
            / cfg.schedule.update_every_steps;
        if cfg.name == CPU_PRESET {
            tracing::info!(
                "no GPU: training with the {CPU_PRESET} preset v{} (image {}x{}, {:?} frames, see `cp3er train --help`) at {t:.3} s per update, about {:.1} h of updates for {} frames",
                cfg.preset_version, info.image_size, info.image_size, info.render_quality, t * updates as f64 / 3600.0, cfg.schedule.num_train_frames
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

/// Seconds per update of this config, measured on a throwaway agent and a zero batch.
fn time_update(cfg: &Config, spec: ObsSpec, action_dim: usize) -> Result<f64> {
    let mut probe = new_algorithm(cfg, spec, action_dim, Device::Cpu, 0)?;
    let b = cfg.method.batch_size as i64;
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
