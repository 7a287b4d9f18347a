//! The learner's half of Algorithm 1: the algorithm, the replay, the loop's counters and its RNG,
//! behind the phases act, store (the one place a transition enters the replay) and update.
//! Nothing here talks to a server: what the envs send comes in as [`Arrival`]s, and the update
//! phase acts between updates through what the envs offer ([`Offer`]).
use super::rows::Window;
use crate::eval::obs_tensor;
use crate::rundir::{RunDir, RunInfo};
use anyhow::{anyhow, Context, Result};
use cp3er_agent::noise::{rng_from_state, rng_state, AgentRng};
use cp3er_agent::{load_algorithm, Algorithm, Config, ObsRef, ObsSpec, Replay, Transition};
use cp3er_proto::{Observation, StepType, Timestep};
use rand::Rng;
use serde_json::{json, Value};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;
use tch::Device;

#[cfg(test)]
mod tests;

/// The loop's counters, saved in every checkpoint so `--resume` continues them. The learner
/// hands them out read-only; they change through its methods.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub(crate) struct Counters {
    pub frame: u64,
    pub step: u64,
    pub episodes: u64,
    pub updates: u64,
    pub skipped_updates: u64,
    pub next_eval_frame: u64,
    pub next_checkpoint_frame: u64,
    pub best_eval: Option<f64>,
    pub wall_time: f64,
    /// Fractional updates owed (update_every_steps transitions per update).
    pub owed: f64,
}

/// What the envs send the learner, in the order it arrived.
#[derive(Debug)]
pub(crate) enum Arrival {
    /// An episode starts on replay stream `stream` with its first observation.
    Start { stream: usize, obs: Observation },
    /// `stream`'s running episode is dropped without a last step (its server is gone).
    Abandon { stream: usize },
    /// One env step of `stream`: the policy-space action it took and the env's timestep; at the
    /// episode's last step, the episode's return and success.
    Step {
        stream: usize,
        action: Vec<f32>,
        t: Timestep,
        end: Option<Episode>,
    },
}

/// An episode's end as the envs saw it: its return, its success, and the run's wall time when
/// its last step arrived.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct Episode {
    pub ret: f64,
    pub success: bool,
    pub wall: f64,
}

/// An episode that ended, with the counters after its last step and the per-update figures
/// since the last train row (which its row closes): what its train row is made of.
pub(crate) struct Finished {
    pub episode: Episode,
    pub c: Counters,
    pub window: Window,
}

/// What the envs offer the update phase between two updates (the farm, with several servers).
pub(crate) trait Offer {
    /// What has arrived since the last call, without waiting; None when nothing did.
    fn arrived(&mut self) -> Result<Option<Vec<Arrival>>>;
    /// The observations of the envs that may be acted for now, once what arrived is stored
    /// (`frame`: the frames stored so far), no server twice in one update phase.
    fn to_act(&mut self, frame: u64) -> Vec<&Observation>;
    /// Sends the policy-space actions for the observations of the last `to_act`, in its order.
    fn send(&mut self, policy: Vec<f32>);
}

/// The learner: see the module doc.
pub(crate) struct Learner {
    cfg: Config,
    agent: Box<dyn Algorithm>,
    replay: Replay,
    c: Counters,
    rng: AgentRng,
    spec: ObsSpec,
    action_dim: usize,
    /// Sampleable transitions needed before the first update: the seed frames' worth of agent
    /// steps (so a resume without its replay waits for new data), and at least one batch.
    min_replay: usize,
    device: Device,
    /// Per-update metrics since the last train row.
    window: Window,
    /// Episodes ended since the loop last took them.
    finished: Vec<Finished>,
}

fn obs_ref(o: &Observation) -> ObsRef<'_> {
    ObsRef {
        pixels: (!o.pixels.is_empty()).then_some(&o.pixels[..]),
        state: (!o.state.is_empty()).then_some(&o.state[..]),
    }
}

impl Learner {
    /// A learner of `agent` with counters `c` and loop RNG `rng`, and an empty replay.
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
            cfg.method.replay_capacity,
            spec,
            cfg.schedule.frame_stack,
            action_dim,
            cfg.method.nstep,
            cfg.method.gamma,
            cfg.method.sampler(),
        )?;
        Ok(Learner {
            cfg: cfg.clone(),
            agent,
            replay,
            c,
            rng,
            spec,
            action_dim,
            min_replay: (cfg.schedule.seed_frames / cfg.schedule.action_repeat)
                .max(cfg.method.batch_size as u64) as usize,
            device,
            window: Window::default(),
            finished: Vec::new(),
        })
    }

    /// A saved replay in place of the empty one (a resumed run's).
    pub fn restore_replay(&mut self, replay: Replay) {
        self.replay = replay;
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    pub fn counters(&self) -> &Counters {
        &self.c
    }

    pub fn replay_len(&self) -> usize {
        self.replay.len()
    }

    /// Phase "act": policy-space actions (in [-1, 1]) for `obs`, uniform in the box for the
    /// first `exploration_frames` (from the loop's RNG), the algorithm's own after that.
    pub fn act(&mut self, obs: &[&Observation]) -> Result<Vec<f32>> {
        let n = obs.len() * self.action_dim;
        if self.c.frame < self.cfg.schedule.exploration_frames {
            return Ok((0..n)
                .map(|_| self.rng.random_range(-1.0f32..=1.0))
                .collect());
        }
        self.agent.set_step(self.c.step);
        let x = obs_tensor(obs, self.spec)?.to_device(self.device);
        let a = Vec::<f32>::try_from(self.agent.act(&x, false).flatten(0, -1))?;
        self.window.add_actions(&a, self.action_dim);
        Ok(a)
    }

    /// Phase "store" of what arrived: episodes started or dropped, and each step's transition
    /// into the replay ([`Learner::store`]); an episode's end is kept for its train row
    /// ([`Learner::take_finished`]).
    pub fn receive(&mut self, arrived: Vec<Arrival>) -> Result<()> {
        for a in arrived {
            match a {
                Arrival::Start { stream, obs } => {
                    self.replay.start_episode(stream, obs_ref(&obs))?
                }
                Arrival::Abandon { stream } => self.replay.abandon(stream),
                Arrival::Step {
                    stream,
                    action,
                    t,
                    end,
                } => {
                    let ended = self.store(stream, &action, &t)?;
                    if let (true, Some(episode)) = (ended, end) {
                        self.finished.push(Finished {
                            episode,
                            c: self.c.clone(),
                            window: std::mem::take(&mut self.window),
                        });
                    }
                }
            }
        }
        Ok(())
    }

    /// The transition of replay stream `stream` (taken with policy action `action`) into the
    /// replay; counts frames and the updates it owes. At an episode's last step the next episode
    /// starts from the reset observation. Returns whether the episode ended.
    pub fn store(&mut self, stream: usize, action: &[f32], t: &Timestep) -> Result<bool> {
        let next_obs = t.observation.as_ref().map(obs_ref).unwrap_or_default();
        self.replay.push(
            stream,
            Transition {
                action,
                reward: t.reward,
                discount: t.discount,
                next_obs,
                terminated: t.terminated,
                truncated: t.truncated,
            },
        )?;
        self.c.step += 1;
        self.c.frame += self.cfg.schedule.action_repeat;
        self.c.owed += 1.0 / self.cfg.schedule.update_every_steps as f64;
        if t.step_type != StepType::Last as i32 {
            return Ok(false);
        }
        self.c.episodes += 1;
        let first = t
            .reset_observation
            .as_ref()
            .map(obs_ref)
            .unwrap_or_default();
        self.replay.start_episode(stream, first)?;
        Ok(true)
    }

    /// The episodes ended since the last call, oldest first.
    pub fn take_finished(&mut self) -> Vec<Finished> {
        std::mem::take(&mut self.finished)
    }

    /// The per-update figures since the last train row, which a row closes.
    pub fn take_window(&mut self) -> Window {
        std::mem::take(&mut self.window)
    }

    pub fn window(&self) -> &Window {
        &self.window
    }

    /// Seconds the store phase waited for the envs, for the next train row.
    pub fn add_env_wait(&mut self, secs: f64) {
        self.window.env_wait_s += secs;
    }

    /// Whether updates may run: past the seed frames, with enough sampleable transitions.
    pub fn may_update(&self) -> bool {
        self.c.frame >= self.cfg.schedule.seed_frames
            && self.replay.num_sampleable() >= self.min_replay
    }

    /// Phase "update": the updates owed (one per `update_every_steps` stored transitions),
    /// checking `stop` before each so a signal is answered within one update. Before the gates
    /// open nothing is owed beyond one update. With `envs` (several servers), what arrived is
    /// stored and the envs it freed are acted for before each update but the first, so that no
    /// server waits for the whole batch of updates; the updates those transitions owe are done
    /// in the same phase, so the updates per transition stay those of a phase without `envs`
    /// (which bounds the phase: each server is acted for at most once in it). Without `envs`
    /// every action is taken after the same updates: a one-server run is a function of its
    /// seed. The phase's time, less that spent storing and acting, is the row's update time.
    /// Returns a reason to stop the run, if any.
    pub fn update(
        &mut self,
        stop: &AtomicBool,
        mut envs: Option<&mut dyn Offer>,
    ) -> Result<Option<String>> {
        let t_update = Instant::now();
        let mut between_s = 0.0;
        let open = self.may_update();
        if !open {
            self.c.owed = self.c.owed.min(1.0);
        }
        let (mut first, mut reason) = (true, None);
        while open && reason.is_none() && self.c.owed >= 1.0 && !stop.load(Ordering::Relaxed) {
            if let (false, Some(envs)) = (first, envs.as_deref_mut()) {
                let t = Instant::now();
                self.take_offer(envs)?;
                between_s += t.elapsed().as_secs_f64();
            }
            first = false;
            self.c.owed -= 1.0;
            reason = self.update_once()?;
        }
        self.window.update_s += t_update.elapsed().as_secs_f64() - between_s;
        Ok(reason)
    }

    /// Between two updates: stores what the envs offer, and acts for the envs it freed.
    fn take_offer(&mut self, envs: &mut dyn Offer) -> Result<()> {
        let Some(arrived) = envs.arrived()? else {
            return Ok(());
        };
        self.receive(arrived)?;
        let obs = envs.to_act(self.c.frame);
        if obs.is_empty() {
            return Ok(());
        }
        let policy = self.act(&obs)?;
        envs.send(policy);
        Ok(())
    }

    /// One update from a sampled batch; a reason to stop after too many skipped in a row.
    fn update_once(&mut self) -> Result<Option<String>> {
        if self.c.updates == 0 {
            tracing::info!(
                frame = self.c.frame,
                transitions = self.replay.num_sampleable(),
                "first update"
            );
        }
        self.agent.set_step(self.c.step);
        let batch = self
            .replay
            .sample(self.cfg.method.batch_size, &mut self.rng)?;
        let m = self.agent.update(&batch);
        self.c.updates += 1;
        if !(m.critic_skipped || m.actor_skipped) {
            self.window.add(&m);
            return Ok(None);
        }
        self.c.skipped_updates += 1;
        Ok(self.agent.should_stop().then(|| {
            format!(
                "{} updates in a row had a non-finite loss or gradient \
                 (max_skipped_in_a_row = {}); check the learning rate and rewards",
                m.skipped_in_a_row, self.cfg.schedule.max_skipped_in_a_row
            )
        }))
    }

    /// Whether an evaluation is due at this frame; if so the next one is scheduled and the
    /// counters take the run's wall time `wall`.
    pub fn eval_due(&mut self, wall: f64) -> bool {
        let due = self.cfg.schedule.eval_episodes > 0 && self.c.frame >= self.c.next_eval_frame;
        if due {
            self.c.next_eval_frame += self.cfg.schedule.eval_every_frames;
            self.c.wall_time = wall;
        }
        due
    }

    /// Whether a checkpoint is due at this frame; if so the next one is scheduled and the
    /// counters take the run's wall time `wall`.
    pub fn checkpoint_due(&mut self, wall: f64) -> bool {
        let due = self.c.frame >= self.c.next_checkpoint_frame;
        if due {
            self.c.next_checkpoint_frame += self.cfg.schedule.checkpoint_every_frames;
            self.c.wall_time = wall;
        }
        due
    }

    /// Whether the scheduled evaluation of this frame has run (its next one is scheduled).
    pub fn evaluated_here(&self) -> bool {
        self.c.next_eval_frame > self.c.frame
            && self.c.next_eval_frame - self.cfg.schedule.eval_every_frames == self.c.frame
    }

    pub fn set_wall_time(&mut self, wall: f64) {
        self.c.wall_time = wall;
    }

    /// The algorithm, for an evaluation.
    pub fn agent_mut(&mut self) -> &mut dyn Algorithm {
        self.agent.as_mut()
    }

    /// Records an evaluation's mean return; true when it is the best so far.
    pub fn record_eval(&mut self, mean: f64) -> bool {
        let best = self.c.best_eval.is_none_or(|b| mean > b);
        if best {
            self.c.best_eval = Some(mean);
        }
        best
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
