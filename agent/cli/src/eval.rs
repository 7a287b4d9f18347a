//! Evaluation: a separate session of `episodes` envs (its data never enters the replay), one
//! episode each, actions from the policy's one-step sample; DMC return, Meta-World success.
use crate::rundir::RunInfo;
use crate::video::Video;
use anyhow::{anyhow, bail, Context, Result};
use cp3er_agent::{load_algorithm, Algorithm};
use cp3er_fleet::{continuous_action_spec, Connection, SessionOptions};
use cp3er_proto::{ObservationKind, StepType, Timestep};
use serde_json::json;
use std::path::PathBuf;
use std::time::Duration;

/// The outcome of one evaluation.
pub struct EvalResult {
    pub returns: Vec<f64>,
    /// Fraction of episodes with `success` = 1 at any step (tasks that report it).
    pub success_rate: Option<f64>,
    pub video: Video,
}

impl EvalResult {
    pub fn mean(&self) -> f64 {
        self.returns.iter().sum::<f64>() / self.returns.len().max(1) as f64
    }
    pub fn std(&self) -> f64 {
        let m = self.mean();
        (self.returns.iter().map(|r| (r - m).powi(2)).sum::<f64>()
            / self.returns.len().max(1) as f64)
            .sqrt()
    }
    pub fn row(&self, frame: u64, step: u64, wall: f64) -> serde_json::Value {
        json!({
            "kind": "eval", "frame": frame, "step": step, "wall_time": wall,
            "episode_return": self.mean(), "episode_return_std": self.std(),
            "episodes": self.returns.len(), "success_rate": self.success_rate,
        })
    }
}

/// The observations an agent of `obs` needs, plus pixels when a video is recorded.
pub fn observation_kind(obs: crate::ObsChoice, video: bool) -> ObservationKind {
    match (obs, video) {
        (crate::ObsChoice::Pixels, _) => ObservationKind::Pixels,
        (crate::ObsChoice::State, false) => ObservationKind::State,
        (crate::ObsChoice::State, true) => ObservationKind::PixelsAndState,
    }
}

/// The flags of an embedded env server whose sessions draw `kind` with `num_envs` envs each.
/// A server that renders nothing for one env steps it in its own process (`--workers 1`): a
/// worker process would add only its start-up and a hop per step (2-core AMD EPYC, 2000 frames
/// of `--preset tiny` from states, medians of 3: 14.4 s and 14.8 CPU-seconds against 16.8 s and
/// 19.3 with the default pool). Its evaluation sessions of several envs step in-process too.
/// Pixel sessions keep the server's worker pool, which renders beside the server's gRPC work
/// (3000 frames of `dmc-cpu` from pixels: 65.5 s against 74.5 s in-process).
pub fn local_server_args(kind: ObservationKind, num_envs: u32) -> Vec<String> {
    if kind == ObservationKind::State && num_envs == 1 {
        vec!["--workers".into(), "1".into()]
    } else {
        vec![]
    }
}

/// Maps policy actions in [-1, 1] to the env's bounds (clamped, so rounding never leaves them).
pub fn to_env_actions(a: &mut [f32], low: &[f64], high: &[f64]) {
    let dim = low.len();
    if dim == 0 {
        return;
    }
    for (i, x) in a.iter_mut().enumerate() {
        let (lo, hi) = (low[i % dim] as f32, high[i % dim] as f32);
        let v = lo + (x.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo);
        *x = v.clamp(lo, hi);
    }
}

/// The agent's input tensor for a list of observations.
pub fn obs_tensor(
    obs: &[&cp3er_proto::Observation],
    spec: cp3er_agent::ObsSpec,
) -> Result<tch::Tensor> {
    let n = obs.len() as i64;
    if let Some((c, h, w)) = spec.pixels {
        let mut buf = Vec::with_capacity(obs.len() * c * h * w);
        for o in obs {
            if o.pixels.len() != c * h * w {
                bail!(
                    "server sent {} pixel bytes, expected {}x{}x{}",
                    o.pixels.len(),
                    c,
                    h,
                    w
                );
            }
            buf.extend_from_slice(&o.pixels);
        }
        Ok(tch::Tensor::from_slice(&buf).view([n, c as i64, h as i64, w as i64]))
    } else {
        let d = spec
            .state_dim
            .ok_or_else(|| anyhow!("observation spec has neither pixels nor state"))?;
        let mut buf = Vec::with_capacity(obs.len() * d);
        for o in obs {
            if o.state.len() != d {
                bail!(
                    "server sent a state of {} values, expected {d}",
                    o.state.len()
                );
            }
            buf.extend_from_slice(&o.state);
        }
        Ok(tch::Tensor::from_slice(&buf).view([n, d as i64]))
    }
}

/// Runs `episodes` evaluation episodes on `conn`, all envs of one session stepped together.
pub async fn evaluate(
    conn: &mut Connection,
    agent: &mut dyn Algorithm,
    opts: &SessionOptions,
    record: bool,
) -> Result<EvalResult> {
    let session = conn
        .open(opts, opts.seed)
        .await
        .map_err(|s| anyhow!("eval: OpenSession: {:?}: {}", s.code(), s.message()))?;
    let result = run_episodes(conn, agent, &session, record).await;
    let _ = conn.close(&session.session_id).await;
    result
}

async fn run_episodes(
    conn: &mut Connection,
    agent: &mut dyn Algorithm,
    session: &cp3er_proto::OpenSessionResponse,
    record: bool,
) -> Result<EvalResult> {
    let sid = &session.session_id;
    let n = session.num_envs as usize;
    let action = continuous_action_spec(session)?;
    let spec = agent.obs_spec();
    let side = session.image_size as usize;
    let first = conn
        .reset(sid)
        .await
        .map_err(|s| anyhow!("eval: Reset: {}", s.message()))?;
    let mut current: Vec<cp3er_proto::Observation> = first
        .into_iter()
        .map(|t| t.observation.unwrap_or_default())
        .collect();
    let mut returns = vec![0.0f64; n];
    let mut success = vec![false; n];
    let mut reports_success = false;
    let mut active: Vec<u32> = (0..n as u32).collect();
    let mut video = Video::default();
    if record {
        video.push_stacked(&current[0].pixels, side);
    }
    while !active.is_empty() {
        let obs: Vec<&cp3er_proto::Observation> =
            active.iter().map(|&i| &current[i as usize]).collect();
        let x = obs_tensor(&obs, spec)?;
        let a = agent.act(&x, true);
        let mut actions: Vec<f32> =
            Vec::<f32>::try_from(a.to_device(tch::Device::Cpu).flatten(0, -1))?;
        to_env_actions(&mut actions, &action.minimum, &action.maximum);
        let steps: Vec<Timestep> = conn
            .step(sid, active.clone(), actions)
            .await
            .map_err(|s| anyhow!("eval: Step: {:?}: {}", s.code(), s.message()))?;
        let mut still = Vec::new();
        for t in steps {
            let i = t.env_id as usize;
            returns[i] += t.reward as f64;
            if let Some(s) = t.info.get("success") {
                reports_success = true;
                success[i] |= *s > 0.5;
            }
            let obs = t.observation.unwrap_or_default();
            if record && i == 0 && video.frames.len() < 2000 {
                video.push_stacked(&obs.pixels, side);
            }
            if t.step_type == StepType::Last as i32 {
                continue;
            }
            current[i] = obs;
            still.push(t.env_id);
        }
        active = still;
    }
    let success_rate =
        reports_success.then(|| success.iter().filter(|s| **s).count() as f64 / n as f64);
    Ok(EvalResult {
        returns,
        success_rate,
        video,
    })
}

/// The session options of an evaluation of `episodes` envs for a run.
pub fn eval_session(
    info: &RunInfo,
    cfg: &cp3er_agent::Config,
    episodes: u64,
    seed: u64,
    video: bool,
) -> SessionOptions {
    SessionOptions {
        task: info.task.clone(),
        num_envs: episodes as u32,
        seed,
        frame_stack: cfg.schedule.frame_stack as u32,
        action_repeat: cfg.schedule.action_repeat as u32,
        image_size: info.image_size,
        observations: observation_kind(info.obs, video),
        newest_frame_only: true,
        packed_timesteps: true,
        render_quality: info.render_quality.into(),
    }
}

/// The checkpoint file of `--checkpoint`: a file as given, or a run directory's best checkpoint,
/// or its latest one (said so) while the run has not been evaluated yet.
pub fn checkpoint_of(path: &std::path::Path) -> Result<PathBuf> {
    if !path.is_dir() {
        return Ok(path.to_path_buf());
    }
    let best = path.join("checkpoints/best.safetensors");
    let latest = path.join("checkpoints/latest.safetensors");
    if best.is_file() {
        Ok(best)
    } else if latest.is_file() {
        eprintln!(
            "{}: no best checkpoint yet (the run has not been evaluated); using {}",
            path.display(),
            latest.display()
        );
        Ok(latest)
    } else {
        bail!(
            "--checkpoint {}: a directory without checkpoints/best.safetensors or \
             checkpoints/latest.safetensors (is it a run directory of `cp3er train`?)",
            path.display()
        )
    }
}

/// `cp3er eval`.
pub fn run_cmd(a: &crate::EvalArgs) -> Result<()> {
    let ckpt = checkpoint_of(&a.checkpoint)?;
    let device = crate::device(a.device.device)?;
    let (mut agent, extra) = load_algorithm(&ckpt, device)
        .with_context(|| format!("--checkpoint {}", ckpt.display()))?;
    let info: RunInfo = serde_json::from_value(extra.get("run").cloned().unwrap_or_default())
        .with_context(|| format!("{}: no run information in the checkpoint", ckpt.display()))?;
    let cfg = agent.config().clone();
    let _local;
    let addr = if a.servers.servers.is_empty() {
        let kind = observation_kind(info.obs, a.video.is_some());
        let args = local_server_args(kind, a.episodes as u32);
        let server = cp3er_fleet::LocalServer::start(&args, Duration::from_secs(180))?;
        let addr = server.addr.clone();
        _local = Some(server);
        addr
    } else {
        cp3er_fleet::resolve_servers(&a.servers.servers)?[0].clone()
    };
    let copts = a.servers.client_options()?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let opts = eval_session(&info, &cfg, a.episodes, a.seed, a.video.is_some());
    let result = rt.block_on(async {
        let mut conn = Connection::connect(&addr, &copts)
            .await
            .map_err(|e| anyhow!(e.message))?;
        evaluate(&mut conn, agent.as_mut(), &opts, a.video.is_some()).await
    })?;
    println!(
        "{}: {} episodes, return {:.1} +- {:.1}{}",
        info.task,
        result.returns.len(),
        result.mean(),
        result.std(),
        result
            .success_rate
            .map(|s| format!(", success rate {s:.2}"))
            .unwrap_or_default()
    );
    if let Some(v) = &a.video {
        result.video.save(v, 30)?;
        println!("wrote {}", v.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_one_env_state_server_steps_in_process() {
        let in_process = vec!["--workers".to_string(), "1".to_string()];
        assert_eq!(local_server_args(ObservationKind::State, 1), in_process);
        assert!(local_server_args(ObservationKind::State, 3).is_empty());
        assert!(local_server_args(ObservationKind::Pixels, 1).is_empty());
        assert!(local_server_args(ObservationKind::PixelsAndState, 1).is_empty());
    }

    #[test]
    fn actions_map_to_bounds() {
        let mut a = vec![-1.0, 0.0, 1.0, 2.0];
        to_env_actions(&mut a, &[0.0, -2.0], &[10.0, 2.0]);
        assert_eq!(a, vec![0.0, 0.0, 10.0, 2.0]);
    }
}
