//! `cp3er train`: the paper's Algorithm 1 over a fleet of env servers. Per iteration: act for
//! every idle server, send the steps, run the updates owed while they are in flight, then store
//! the replies. Seed frames, uniform exploration frames, evaluation and checkpoints come from
//! the config; frames are agent steps x action repeat.
use crate::eval::{eval_session, evaluate, obs_tensor, to_env_actions};
use crate::fleet::{Event, Fleet, FleetOptions, SessionOptions};
use crate::local::LocalServer;
use crate::rundir::{RunDir, RunInfo};
use crate::{ObsChoice, TrainArgs};
use anyhow::{anyhow, bail, Context, Result};
use cp3er_agent::noise::{rng_from_seed, rng_from_state, rng_state, AgentRng};
use cp3er_agent::{Agent, Config, ObsRef, ObsSpec, Replay, UpdateMetrics};
use cp3er_proto::{Observation, OpenSessionResponse, StepType, Timestep};
use indicatif::{ProgressBar, ProgressStyle};
use rand::Rng;
use serde_json::{json, Value};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The loop's counters, saved in every checkpoint so `--resume` continues them.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
struct Counters {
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
    actions: Vec<f32>,
    ep_return: Vec<f64>,
    ep_success: Vec<bool>,
}

/// Per-episode and per-update figures between two train rows.
#[derive(Default)]
struct Window {
    updates: u64,
    sums: std::collections::BTreeMap<&'static str, f64>,
    update_s: f64,
    env_wait_s: f64,
    dormant: Option<f64>,
}

impl Window {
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
        if let Some(d) = self.dormant {
            out.insert("dormant_ratio".into(), json!(d));
        }
        out
    }
}

fn resolve_config(a: &TrainArgs) -> Result<Config> {
    let preset = a.preset.clone().unwrap_or_else(|| {
        if a.task.starts_with("metaworld/") {
            "metaworld".into()
        } else if a.task.contains("dog_") || a.task.contains("humanoid_") {
            "dmc-hard".into()
        } else {
            "dmc-medium".into()
        }
    });
    let mut cfg = match &a.config {
        Some(f) => Config::from_file(f).with_context(|| format!("--config {}", f.display()))?,
        None => Config::preset(&preset).map_err(|e| anyhow!("--preset: {e}"))?,
    };
    if !a.set.is_empty() {
        let mut table: toml::Table = toml::from_str(&cfg.to_toml())?;
        for kv in &a.set {
            let Some((k, v)) = kv.split_once('=') else {
                bail!("--set {kv:?}: expected KEY=VALUE, e.g. --set hidden_dim=256");
            };
            let (k, v) = (k.trim(), v.trim());
            if !table.contains_key(k) {
                let keys: Vec<&String> = table.keys().collect();
                bail!("--set: unknown config field {k:?}; fields are: {keys:?}");
            }
            let value: toml::Value = toml::from_str::<toml::Table>(&format!("x = {v}"))
                .ok()
                .and_then(|mut t| t.remove("x"))
                .unwrap_or_else(|| toml::Value::String(v.to_string()));
            table.insert(k.to_string(), value);
        }
        cfg = Config::from_toml(&toml::to_string(&table)?).map_err(|e| anyhow!("--set: {e}"))?;
    }
    if let Some(f) = a.frames {
        cfg.num_train_frames = f;
    }
    Ok(cfg)
}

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

pub fn run(a: &TrainArgs) -> Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())?;
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())?;

    // ---- Run directory, config, counters ----
    let (info, cfg, out, resume) = match &a.resume {
        Some(dir) => {
            let (info, mut cfg) = RunDir::load_info(dir)?;
            if let Some(f) = a.frames {
                cfg.num_train_frames = f; // extend (or shorten) the budget of a resumed run
            }
            (info, cfg, dir.clone(), true)
        }
        None => {
            let cfg = resolve_config(a)?;
            let info = RunInfo {
                task: a.task.clone(),
                seed: a.seed,
                obs: a.obs,
                image_size: a.image_size,
                envs_per_server: a.envs_per_server,
                servers: a.servers.servers.clone(),
                save_replay: a.save_replay,
                version: env!("CARGO_PKG_VERSION").into(),
            };
            let out = a.out.clone().unwrap_or_else(|| default_out(&a.task));
            (info, cfg, out, false)
        }
    };
    let mut run_dir = RunDir::open(&out)?;
    let device = crate::device(a.device.device)?;

    // ---- Env servers ----
    let servers = if a.resume.is_some() && a.servers.servers.is_empty() {
        info.servers.clone()
    } else {
        a.servers.servers.clone()
    };
    let mut local = None;
    let server_list = if servers.is_empty() {
        let s = LocalServer::start(&[], Duration::from_secs(180))?;
        let addr = s.addr.clone();
        local = Some(s);
        addr
    } else {
        servers.clone()
    };
    let k = info.envs_per_server as usize;
    let session = SessionOptions {
        task: info.task.clone(),
        num_envs: info.envs_per_server,
        seed: info.seed,
        frame_stack: cfg.frame_stack as u32,
        action_repeat: cfg.action_repeat as u32,
        image_size: info.image_size,
        observations: crate::eval::observation_kind(info.obs, false),
    };
    let copts = a.servers.client_options()?;
    // A resumed run draws new episode seeds: the fleet mixes the frame it resumes from into them.
    let epoch = if resume {
        RunDir::checkpoint_frame(&run_dir.latest())?
    } else {
        0
    };
    let fleet_opts = FleetOptions {
        epoch,
        ..FleetOptions::default()
    };
    let mut fleet = Fleet::start(&server_list, session, copts, fleet_opts)?;
    let mut addrs = fleet.initial_addrs();
    tracing::info!(task = %info.task, servers = ?addrs, envs_per_server = k, out = %out.display(), "starting");
    let server_timeout = Duration::from_secs_f64(a.server_timeout);

    // The first server that answers gives the specs.
    let mut slots: Vec<Slot> = (0..addrs.len())
        .map(|_| Slot {
            live: false,
            in_flight: false,
            obs: vec![],
            actions: vec![],
            ep_return: vec![0.0; k],
            ep_success: vec![false; k],
        })
        .collect();
    let mut pending_ready = Vec::new();
    let first_session = loop {
        match fleet.next_event(server_timeout) {
            Some(Event::Ready {
                server,
                session,
                first,
            }) => {
                let s = (*session).clone();
                pending_ready.push(Event::Ready {
                    server,
                    session,
                    first,
                });
                break s;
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
            Some(e) => pending_ready.push(e),
            None => bail!("no env server answered within {server_timeout:?} ({addrs:?})"),
        }
    };
    let spec = obs_spec(&first_session, info.obs)?;
    let action_spec = first_session.action_spec.clone().unwrap_or_default();
    let action_dim = action_spec.shape.iter().product::<i64>() as usize;
    let (low, high) = (action_spec.minimum.clone(), action_spec.maximum.clone());

    // ---- Agent, replay, counters ----
    let (mut agent, mut c, mut rng): (Agent, Counters, AgentRng) = if resume {
        let (agent, extra) = Agent::load(run_dir.latest(), device)
            .with_context(|| format!("--resume: {}", run_dir.latest().display()))?;
        let c: Counters =
            serde_json::from_value(extra.get("counters").cloned().unwrap_or_default())?;
        let rng = extra
            .get("loop_rng")
            .and_then(Value::as_str)
            .and_then(rng_from_state)
            .ok_or_else(|| anyhow!("checkpoint has no loop RNG state"))?;
        RunDir::truncate_after(&out, c.frame)?;
        run_dir = RunDir::open(&out)?;
        tracing::info!(
            frame = c.frame,
            step = c.step,
            updates = c.updates,
            "resumed"
        );
        (agent, c, rng)
    } else {
        run_dir.save_info(&info, &cfg)?;
        let agent = Agent::new(&cfg, spec, action_dim, device, info.seed)?;
        let c = Counters {
            next_eval_frame: cfg.eval_every_frames,
            next_checkpoint_frame: cfg.checkpoint_every_frames,
            ..Counters::default()
        };
        (agent, c, rng_from_seed(info.seed ^ 0x5eed_100b))
    };
    let mut replay = Replay::new(
        cfg.replay_capacity,
        spec,
        cfg.frame_stack,
        action_dim,
        cfg.nstep,
        cfg.gamma,
        cfg.sampler(),
    )?;
    if resume && info.save_replay && run_dir.replay().exists() {
        replay = Replay::load(run_dir.replay())
            .with_context(|| format!("loading {}", run_dir.replay().display()))?;
        tracing::info!(transitions = replay.len(), "replay restored");
    }
    // After a resume without the replay, wait for seed frames of new data before updating.
    let min_replay = (cfg.seed_frames / cfg.action_repeat).max(cfg.batch_size as u64) as usize;

    if matches!(device, tch::Device::Cpu) && spec.pixels.is_some() {
        let t = time_update(&cfg, spec, action_dim)?;
        tracing::warn!(
            "no GPU: pixel training runs on the CPU at {t:.2} s per update ({} updates for this budget). \
             For a quick run use state-vector mode: --obs state",
            cfg.num_train_frames / cfg.action_repeat / cfg.update_every_steps
        );
    }

    // ---- Progress ----
    let tty = std::io::stderr().is_terminal();
    let bar = if tty {
        ProgressBar::new(cfg.num_train_frames)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} frames {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_position(c.frame);
    let started = Instant::now();
    let wall0 = c.wall_time;
    let wall = |s: &Instant| wall0 + s.elapsed().as_secs_f64();
    let mut last_log = Instant::now();
    let (mut last_train, mut last_eval): (Option<f64>, Option<f64>) = (None, c.best_eval);
    let mut window = Window::default();
    let mut frame_at_row = (c.frame, Instant::now());
    let mut all_down_since: Option<Instant> = None;
    let mut events: Vec<Event> = pending_ready;
    let mut stop_reason: Option<String> = None;

    while c.frame < cfg.num_train_frames {
        if stop.load(Ordering::Relaxed) {
            stop_reason = Some("interrupted".into());
            break;
        }
        // Drain events that arrived (reconnections, failures).
        while let Some(e) = fleet.next_event(Duration::ZERO) {
            events.push(e);
        }
        for e in events.drain(..) {
            handle(
                e,
                &mut slots,
                &mut replay,
                &mut c,
                &mut run_dir,
                &cfg,
                k,
                &mut addrs,
                wall(&started),
                &mut last_train,
                &mut window,
            )?;
        }
        // 1. Act for every idle live server, and send.
        let idle: Vec<usize> = (0..slots.len())
            .filter(|&s| slots[s].live && !slots[s].in_flight)
            .collect();
        if idle.is_empty() && !slots.iter().any(|s| s.in_flight) {
            let first = all_down_since.is_none();
            let since = *all_down_since.get_or_insert_with(Instant::now);
            if since.elapsed() > server_timeout {
                stop_reason = Some(format!("all env servers gone for {server_timeout:?}"));
                break;
            }
            bar.set_message("waiting for env servers");
            if first || last_log.elapsed() > Duration::from_secs(10) {
                tracing::warn!(
                    "all env servers are down; waiting (gives up after {server_timeout:?})"
                );
                last_log = Instant::now();
            }
            if let Some(e) = fleet.next_event(Duration::from_millis(500)) {
                events.push(e);
            }
            continue;
        }
        all_down_since = None;
        if !idle.is_empty() {
            let n = idle.len() * k;
            let mut actions: Vec<f32> = if c.frame < cfg.exploration_frames {
                (0..n * action_dim)
                    .map(|_| rng.random_range(-1.0f32..=1.0))
                    .collect()
            } else {
                let obs: Vec<&Observation> =
                    idle.iter().flat_map(|&s| slots[s].obs.iter()).collect();
                let x = obs_tensor(&obs, spec)?.to_device(device);
                Vec::<f32>::try_from(agent.act(&x, false).flatten(0, -1))?
            };
            for (j, &s) in idle.iter().enumerate() {
                let policy = actions[j * k * action_dim..(j + 1) * k * action_dim].to_vec();
                let env = &mut actions[j * k * action_dim..(j + 1) * k * action_dim];
                to_env_actions(env, &low, &high);
                fleet.step(s, env.to_vec());
                slots[s].actions = policy;
                slots[s].in_flight = true;
            }
        }
        // 2. The updates owed, while the steps are in flight.
        let t_update = Instant::now();
        if c.frame >= cfg.seed_frames && replay.num_sampleable() >= min_replay {
            while c.owed >= 1.0 {
                c.owed -= 1.0;
                let batch = replay.sample(cfg.batch_size, &mut rng)?;
                let m = agent.update(&batch);
                c.updates += 1;
                if m.critic_skipped || m.actor_skipped {
                    c.skipped_updates += 1;
                    if agent.should_stop() {
                        stop_reason = Some(format!(
                            "{} updates in a row had a non-finite loss or gradient \
                             (max_skipped_in_a_row = {}); check the learning rate and rewards",
                            m.skipped_in_a_row, cfg.max_skipped_in_a_row
                        ));
                        break;
                    }
                } else {
                    window.add(&m);
                }
            }
        } else {
            c.owed = c.owed.min(1.0);
        }
        window.update_s += t_update.elapsed().as_secs_f64();
        if stop_reason.is_some() {
            break;
        }
        // 3. Wait for every in-flight reply.
        let t_wait = Instant::now();
        while slots.iter().any(|s| s.in_flight) {
            match fleet.next_event(server_timeout) {
                Some(e) => handle(
                    e,
                    &mut slots,
                    &mut replay,
                    &mut c,
                    &mut run_dir,
                    &cfg,
                    k,
                    &mut addrs,
                    wall(&started),
                    &mut last_train,
                    &mut window,
                )?,
                None => {
                    for s in slots.iter_mut() {
                        s.in_flight = false;
                    }
                }
            }
        }
        window.env_wait_s += t_wait.elapsed().as_secs_f64();
        bar.set_position(c.frame);

        // A train row at every episode end (in `handle`), and every 30 s within long episodes.
        if window.updates > 0 && frame_at_row.1.elapsed() > Duration::from_secs(30) {
            log_window(
                &mut run_dir,
                &mut window,
                &c,
                wall(&started),
                &mut frame_at_row,
            )?;
        }
        let fps = c.frame as f64 / wall(&started).max(1e-9);
        bar.set_message(format!(
            "{fps:.0} fps | train return {} | eval return {}",
            last_train.map(|r| format!("{r:.1}")).unwrap_or("-".into()),
            last_eval.map(|r| format!("{r:.1}")).unwrap_or("-".into())
        ));
        if !tty && last_log.elapsed() > Duration::from_secs(30) {
            tracing::info!(frame = c.frame, fps = format!("{fps:.0}"), train_return = ?last_train, eval_return = ?last_eval, "progress");
            last_log = Instant::now();
        }

        // Evaluation and checkpoints.
        if cfg.eval_episodes > 0 && c.frame >= c.next_eval_frame {
            c.next_eval_frame += cfg.eval_every_frames;
            c.wall_time = wall(&started);
            if let Some(r) = evaluate_and_record(
                &fleet,
                &slots,
                &mut agent,
                &info,
                &cfg,
                &mut c,
                &rng,
                &mut run_dir,
            )? {
                last_eval = Some(r);
            }
        }
        if c.frame >= c.next_checkpoint_frame {
            c.next_checkpoint_frame += cfg.checkpoint_every_frames;
            c.wall_time = wall(&started);
            checkpoint(&agent, &c, &rng, &info, &run_dir, &replay)?;
        }
    }
    bar.finish_and_clear();
    if c.frame > frame_at_row.0 {
        log_window(
            &mut run_dir,
            &mut window,
            &c,
            wall(&started),
            &mut frame_at_row,
        )?;
    }
    // Final evaluation at the end of the budget, and the final checkpoint either way.
    c.wall_time = wall(&started);
    let evaluated_here =
        c.next_eval_frame > c.frame && c.next_eval_frame - cfg.eval_every_frames == c.frame;
    if stop_reason.is_none() && !evaluated_here && cfg.eval_episodes > 0 {
        if let Some(r) = evaluate_and_record(
            &fleet,
            &slots,
            &mut agent,
            &info,
            &cfg,
            &mut c,
            &rng,
            &mut run_dir,
        )? {
            last_eval = Some(r);
        }
    }
    checkpoint(&agent, &c, &rng, &info, &run_dir, &replay)?;
    fleet.close();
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

/// A train row of the updates since the last row (within long episodes and at the end).
fn log_window(
    run_dir: &mut RunDir,
    window: &mut Window,
    c: &Counters,
    wall: f64,
    since: &mut (u64, Instant),
) -> Result<()> {
    let fps = (c.frame - since.0) as f64 / since.1.elapsed().as_secs_f64().max(1e-9);
    let mut row = window.row();
    row.insert("kind".into(), json!("train"));
    row.insert("frame".into(), json!(c.frame));
    row.insert("step".into(), json!(c.step));
    row.insert("wall_time".into(), json!(wall));
    row.insert("fps".into(), json!(fps));
    row.insert("skipped_updates".into(), json!(c.skipped_updates));
    run_dir.log(&Value::Object(row))?;
    *window = Window::default();
    *since = (c.frame, Instant::now());
    Ok(())
}

/// Applies one fleet event to the loop's state: stores transitions, closes episodes, marks
/// servers up or down.
#[allow(clippy::too_many_arguments)]
fn handle(
    e: Event,
    slots: &mut Vec<Slot>,
    replay: &mut Replay,
    c: &mut Counters,
    run_dir: &mut RunDir,
    cfg: &Config,
    k: usize,
    addrs: &mut Vec<String>,
    wall: f64,
    last_train: &mut Option<f64>,
    window: &mut Window,
) -> Result<()> {
    match e {
        Event::Ready { server, first, .. } => {
            let slot = &mut slots[server];
            if first.len() != k {
                bail!(
                    "{}: session has {} envs, expected {k}",
                    addrs[server],
                    first.len()
                );
            }
            slot.obs = first
                .into_iter()
                .map(|t| t.observation.unwrap_or_default())
                .collect();
            for (env, o) in slot.obs.iter().enumerate() {
                replay.start_episode(server * k + env, obs_ref(o))?;
            }
            slot.ep_return = vec![0.0; k];
            slot.ep_success = vec![false; k];
            slot.live = true;
            slot.in_flight = false;
            tracing::info!(server = %addrs[server], "env server ready");
        }
        Event::Added { server, addr } => {
            // A new server of a --servers name: its slot is the next index (never reused).
            debug_assert_eq!(server, slots.len());
            addrs.push(addr);
            slots.push(Slot {
                live: false,
                in_flight: false,
                obs: vec![],
                actions: vec![],
                ep_return: vec![0.0; k],
                ep_success: vec![false; k],
            });
            tracing::info!(server = %addrs[server], "env server added");
        }
        Event::Removed { server, addr } => {
            // Gone for good: like Down, and no event comes from it again.
            let slot = &mut slots[server];
            for env in 0..k {
                replay.abandon(server * k + env);
            }
            slot.live = false;
            slot.in_flight = false;
            slot.obs.clear();
            tracing::info!(server = %addr, "env server removed (its address left --servers)");
        }
        Event::Down { server, error, .. } => {
            let slot = &mut slots[server];
            if slot.live {
                tracing::warn!(server = %addrs[server], "env server dropped out, its partial episodes are discarded: {error}");
            }
            for env in 0..k {
                replay.abandon(server * k + env);
            }
            slot.live = false;
            slot.in_flight = false;
        }
        Event::Stepped { server, timesteps } => {
            let slot = &mut slots[server];
            slot.in_flight = false;
            let action_dim = slot.actions.len() / k.max(1);
            for t in timesteps {
                let Timestep {
                    env_id,
                    observation,
                    reward,
                    discount,
                    terminated,
                    truncated,
                    info,
                    reset_observation,
                    step_type,
                    ..
                } = t;
                let env = env_id as usize;
                let obs = observation.unwrap_or_default();
                let a = &slot.actions[env * action_dim..(env + 1) * action_dim];
                replay.push(
                    server * k + env,
                    a,
                    reward,
                    discount,
                    obs_ref(&obs),
                    terminated,
                    truncated,
                )?;
                slot.ep_return[env] += reward as f64;
                if info.get("success").is_some_and(|s| *s > 0.5) {
                    slot.ep_success[env] = true;
                }
                c.step += 1;
                c.frame += cfg.action_repeat;
                c.owed += 1.0 / cfg.update_every_steps as f64;
                if step_type == StepType::Last as i32 {
                    c.episodes += 1;
                    let ret = slot.ep_return[env];
                    *last_train = Some(ret);
                    let mut row = window.row();
                    row.insert("kind".into(), json!("train"));
                    row.insert("frame".into(), json!(c.frame));
                    row.insert("step".into(), json!(c.step));
                    row.insert("episode".into(), json!(c.episodes));
                    row.insert("wall_time".into(), json!(wall));
                    row.insert("fps".into(), json!(c.frame as f64 / wall.max(1e-9)));
                    row.insert("episode_return".into(), json!(ret));
                    row.insert("success".into(), json!(slot.ep_success[env]));
                    row.insert("skipped_updates".into(), json!(c.skipped_updates));
                    run_dir.log(&Value::Object(row))?;
                    *window = Window::default();
                    let next = reset_observation.unwrap_or_default();
                    replay.start_episode(server * k + env, obs_ref(&next))?;
                    slot.obs[env] = next;
                    slot.ep_return[env] = 0.0;
                    slot.ep_success[env] = false;
                } else {
                    slot.obs[env] = obs;
                }
            }
        }
    }
    Ok(())
}

/// Evaluates on the first live server; None when none is live (the loop tries again later).
fn run_eval(
    fleet: &Fleet,
    slots: &[Slot],
    agent: &mut Agent,
    info: &RunInfo,
    cfg: &Config,
    frame: u64,
) -> Result<Option<crate::eval::EvalResult>> {
    let Some(server) = slots.iter().position(|s| s.live) else {
        tracing::warn!("no live env server for evaluation at frame {frame}; skipped");
        return Ok(None);
    };
    let record = info.obs == ObsChoice::Pixels;
    let opts = eval_session(
        info,
        cfg,
        cfg.eval_episodes,
        info.seed.wrapping_add(1_000_000_007).wrapping_add(frame),
        record,
    );
    let t = Instant::now();
    // A server failing during evaluation skips that evaluation; training goes on.
    let r = match fleet
        .connect(server)
        .and_then(|mut conn| fleet.block_on(evaluate(&mut conn, agent, &opts, record)))
    {
        Ok(r) => r,
        Err(e) => {
            tracing::warn!(frame, "evaluation failed and is skipped: {e:#}");
            return Ok(None);
        }
    };
    tracing::info!(frame, episodes = r.returns.len(), eval_return = format!("{:.1}", r.mean()), success_rate = ?r.success_rate, seconds = format!("{:.1}", t.elapsed().as_secs_f64()), "eval");
    Ok(Some(r))
}

/// Evaluates, logs the eval row, writes eval.gif, curves.png and (on a new best) the best
/// checkpoint. Returns the mean return, or None when the evaluation could not run.
#[allow(clippy::too_many_arguments)]
fn evaluate_and_record(
    fleet: &Fleet,
    slots: &[Slot],
    agent: &mut Agent,
    info: &RunInfo,
    cfg: &Config,
    c: &mut Counters,
    rng: &AgentRng,
    run_dir: &mut RunDir,
) -> Result<Option<f64>> {
    let Some(r) = run_eval(fleet, slots, agent, info, cfg, c.frame)? else {
        return Ok(None);
    };
    run_dir.log(&r.row(c.frame, c.step, c.wall_time))?;
    if !r.video.frames.is_empty() {
        r.video.save(&run_dir.path.join("eval.gif"), 30)?;
    }
    if c.best_eval.is_none_or(|b| r.mean() > b) {
        c.best_eval = Some(r.mean());
        save(agent, c, rng, info, &run_dir.best())?;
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

/// The latest checkpoint (and the replay, with --save-replay: written first, so a crash between
/// the two leaves a replay at least as new as the checkpoint).
fn checkpoint(
    agent: &Agent,
    c: &Counters,
    rng: &AgentRng,
    info: &RunInfo,
    run_dir: &RunDir,
    replay: &Replay,
) -> Result<()> {
    if info.save_replay {
        replay.save(run_dir.replay())?;
    }
    save(agent, c, rng, info, &run_dir.latest())
}

fn save(
    agent: &Agent,
    c: &Counters,
    rng: &AgentRng,
    info: &RunInfo,
    path: &std::path::Path,
) -> Result<()> {
    let extra = json!({ "counters": c, "loop_rng": rng_state(rng), "run": info });
    agent
        .save(path, &extra)
        .with_context(|| format!("writing checkpoint {}", path.display()))?;
    Ok(())
}

/// Seconds per update of this config, measured on a throwaway agent and a zero batch.
fn time_update(cfg: &Config, spec: ObsSpec, action_dim: usize) -> Result<f64> {
    let mut probe = Agent::new(cfg, spec, action_dim, tch::Device::Cpu, 0)?;
    let b = cfg.batch_size as i64;
    let obs = match spec.pixels {
        Some((ch, h, w)) => tch::Tensor::zeros(
            [b, ch as i64, h as i64, w as i64],
            (tch::Kind::Uint8, tch::Device::Cpu),
        ),
        None => tch::Tensor::zeros(
            [b, spec.state_dim.unwrap_or(1) as i64],
            (tch::Kind::Float, tch::Device::Cpu),
        ),
    };
    let batch = cp3er_agent::Batch {
        next_obs: obs.shallow_clone(),
        obs,
        action: tch::Tensor::zeros([b, action_dim as i64], (tch::Kind::Float, tch::Device::Cpu)),
        reward: tch::Tensor::zeros([b, 1], (tch::Kind::Float, tch::Device::Cpu)),
        discount: tch::Tensor::ones([b, 1], (tch::Kind::Float, tch::Device::Cpu)),
    };
    probe.update(&batch); // the first update allocates; time the second
    let t = Instant::now();
    probe.update(&batch);
    Ok(t.elapsed().as_secs_f64())
}
