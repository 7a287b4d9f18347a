//! The servers' half of Algorithm 1: the fleet, one slot per server (its envs' observations,
//! the step in flight and its episodes' returns), and the fleet's events turned into what the
//! learner stores ([`Arrival`]s). Nothing here touches the learner: it is handed observations
//! to act on and the actions to send.
use super::learner::{Arrival, Episode, Offer};
use crate::eval::{evaluate, to_env_actions, EvalResult};
use anyhow::{bail, Result};
use cp3er_agent::Algorithm;
use cp3er_fleet::{Event, Fleet, SessionOptions};
use cp3er_proto::{Observation, StepType, Timestep};
use std::time::{Duration, Instant};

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

/// The servers' side of the loop: see the module doc.
pub(crate) struct Farm {
    fleet: Fleet,
    slots: Vec<Slot>,
    addrs: Vec<String>,
    /// Envs per server.
    k: usize,
    action_dim: usize,
    low: Vec<f64>,
    high: Vec<f64>,
    /// Frames one step of a server adds (envs x action repeat), and the frame budget.
    frames_per_step: u64,
    budget: u64,
    /// The servers acted for in this update phase.
    acted: Vec<bool>,
    /// The servers of the last `Offer::to_act`.
    offered: Vec<usize>,
    started: Instant,
    /// Wall time of the run before this process (a resumed run's).
    wall0: f64,
}

/// What [`Farm::new`] takes: the fleet, its servers' addresses, and the shapes of a step.
pub(crate) struct FarmSpec {
    pub fleet: Fleet,
    pub addrs: Vec<String>,
    pub k: usize,
    pub action_dim: usize,
    pub low: Vec<f64>,
    pub high: Vec<f64>,
    pub action_repeat: u64,
    pub budget: u64,
    /// Wall time of the run before this process.
    pub wall0: f64,
}

impl Farm {
    /// The farm of `s`, every server's slot empty until its session is ready; its wall clock
    /// starts now.
    pub fn new(s: FarmSpec) -> Farm {
        Farm {
            slots: (0..s.addrs.len()).map(|_| Slot::new(s.k)).collect(),
            fleet: s.fleet,
            addrs: s.addrs,
            k: s.k,
            action_dim: s.action_dim,
            low: s.low,
            high: s.high,
            frames_per_step: s.k as u64 * s.action_repeat,
            budget: s.budget,
            acted: Vec::new(),
            offered: Vec::new(),
            started: Instant::now(),
            wall0: s.wall0,
        }
    }

    /// The run's wall time: this process's and that of the run before it.
    pub fn wall(&self) -> f64 {
        self.wall0 + self.started.elapsed().as_secs_f64()
    }

    pub fn any_in_flight(&self) -> bool {
        self.slots.iter().any(|s| s.in_flight)
    }

    /// Applies one fleet event to the slots; returns what the learner stores of it.
    pub fn take(&mut self, e: Event) -> Result<Vec<Arrival>> {
        Ok(match e {
            Event::Ready { server, first, .. } => self.ready(server, first)?,
            Event::Added { server, addr } => {
                // A new server of a --servers name: its slot is the next index (never reused).
                debug_assert_eq!(server, self.slots.len());
                self.addrs.push(addr);
                self.slots.push(Slot::new(self.k));
                tracing::info!(server = %self.addrs[server], "env server added");
                vec![]
            }
            Event::Removed { server, addr } => {
                // Gone for good: like Down, and no event comes from it again.
                let gone = self.drop_out(server);
                self.slots[server].obs.clear();
                tracing::info!(server = %addr, "env server removed (its address left --servers)");
                gone
            }
            Event::Down { server, error, .. } => {
                if self.slots[server].live {
                    tracing::warn!(server = %self.addrs[server], "env server dropped out, its partial episodes are discarded: {error}");
                }
                self.drop_out(server)
            }
            Event::Stepped { server, timesteps } => self.stepped(server, timesteps)?,
        })
    }

    /// A server's session is ready: a fresh slot, its first observations start episodes.
    fn ready(&mut self, server: usize, first: Vec<Timestep>) -> Result<Vec<Arrival>> {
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
        slot.live = true;
        tracing::info!(server = %self.addrs[server], "env server ready");
        let starts = slot.obs.iter().enumerate().map(|(env, o)| Arrival::Start {
            stream: server * k + env,
            obs: o.clone(),
        });
        Ok(starts.collect())
    }

    /// A server is down or removed: its step in flight is lost, its partial episodes leave the
    /// replay.
    fn drop_out(&mut self, server: usize) -> Vec<Arrival> {
        let slot = &mut self.slots[server];
        slot.live = false;
        slot.in_flight = false;
        let streams = server * self.k..(server + 1) * self.k;
        streams.map(|stream| Arrival::Abandon { stream }).collect()
    }

    /// One server's reply: each env's step with the action it took; the env acts next on the
    /// step's observation (the reset one after an episode's last step).
    fn stepped(&mut self, server: usize, timesteps: Vec<Timestep>) -> Result<Vec<Arrival>> {
        let (k, a, wall) = (self.k, self.action_dim, self.wall());
        let slot = &mut self.slots[server];
        slot.in_flight = false;
        let mut out = Vec::with_capacity(timesteps.len());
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
            let last = t.step_type == StepType::Last as i32;
            let next = if last {
                t.reset_observation.clone()
            } else {
                t.observation.clone()
            };
            slot.obs[env] = next.unwrap_or_default();
            let end = last.then(|| Episode {
                ret: std::mem::take(&mut slot.ep_return[env]),
                success: std::mem::take(&mut slot.ep_success[env]),
                wall,
            });
            out.push(Arrival::Step {
                stream: server * k + env,
                action: slot.actions[env * a..(env + 1) * a].to_vec(),
                t,
                end,
            });
        }
        Ok(out)
    }

    /// Every event that has arrived, without waiting; None when none had.
    pub fn arrived(&mut self) -> Result<Option<Vec<Arrival>>> {
        let mut out: Option<Vec<Arrival>> = None;
        while let Some(e) = self.fleet.try_event() {
            let a = self.take(e)?;
            out.get_or_insert_with(Vec::new).extend(a);
        }
        Ok(out)
    }

    /// The next event within `timeout`, if one comes.
    pub fn next(&mut self, timeout: Duration) -> Result<Option<Vec<Arrival>>> {
        match self.fleet.next_event(timeout) {
            Some(e) => self.take(e).map(Some),
            None => Ok(None),
        }
    }

    /// Gives up the steps in flight: their servers are acted for again (a dead one is
    /// reported by the fleet).
    pub fn give_up_in_flight(&mut self) {
        for s in self.slots.iter_mut() {
            s.in_flight = false;
        }
    }

    /// The servers to act for now, in order: live, with no step in flight, not in `skip`, and
    /// while the frames in flight (theirs included) stay short of the budget, so the run ends
    /// at the budget with no step left in flight (`frame`: the frames stored so far; the last
    /// step may pass the budget, as in a loop that waits for every server).
    pub fn actable(&self, frame: u64, skip: &[bool]) -> Vec<usize> {
        let in_flight = self.slots.iter().filter(|s| s.in_flight).count() as u64;
        let mut planned = frame + in_flight * self.frames_per_step;
        let mut out = Vec::new();
        for (s, slot) in self.slots.iter().enumerate() {
            if slot.live
                && !slot.in_flight
                && !skip.get(s).copied().unwrap_or(false)
                && planned < self.budget
            {
                out.push(s);
                planned += self.frames_per_step;
            }
        }
        out
    }

    /// The observations of `servers`' envs, in order.
    pub fn observations(&self, servers: &[usize]) -> Vec<&Observation> {
        servers
            .iter()
            .flat_map(|&s| self.slots[s].obs.iter())
            .collect()
    }

    /// Phase "step": sends each of `servers` its part of the policy-space actions `policy`
    /// (one row per env, in the order of `observations(servers)`), mapped to the env's bounds.
    pub fn send(&mut self, servers: &[usize], policy: Vec<f32>) {
        let per = self.k * self.action_dim;
        let mut env = policy.clone();
        to_env_actions(&mut env, &self.low, &self.high);
        for (j, &s) in servers.iter().enumerate() {
            let part = j * per..(j + 1) * per;
            self.fleet.step(s, env[part.clone()].to_vec());
            self.slots[s].actions = policy[part].to_vec();
            self.slots[s].in_flight = true;
        }
    }

    /// What the update phase may act on between updates: with several servers, the farm (each
    /// server at most once in the phase); with one, nothing.
    pub fn offer(&mut self) -> Option<&mut dyn Offer> {
        if self.slots.len() < 2 {
            return None;
        }
        self.acted = vec![false; self.slots.len()];
        Some(self as &mut dyn Offer)
    }

    /// Evaluates on the first live server that can (in server order); None when none is live
    /// or every one failed (the loop tries again at the next evaluation). A server failing
    /// during evaluation hands it to the next live one (a draining server refuses new calls
    /// while it still answers its training stream, until its grace ends).
    pub fn evaluate(
        &self,
        agent: &mut dyn Algorithm,
        opts: &SessionOptions,
        record: bool,
        frame: u64,
    ) -> Option<EvalResult> {
        let live: Vec<usize> = (0..self.slots.len())
            .filter(|&s| self.slots[s].live)
            .collect();
        if live.is_empty() {
            tracing::warn!("no live env server for evaluation at frame {frame}; skipped");
            return None;
        }
        for (n, &server) in live.iter().enumerate() {
            let t = Instant::now();
            let fleet = &self.fleet;
            match fleet
                .connect(server)
                .and_then(|mut conn| fleet.block_on(evaluate(&mut conn, agent, opts, record)))
            {
                Ok(r) => {
                    tracing::info!(frame, episodes = r.returns.len(), eval_return = format!("{:.1}", r.mean()), success_rate = ?r.success_rate, seconds = format!("{:.1}", t.elapsed().as_secs_f64()), "eval");
                    return Some(r);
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
        None
    }

    /// Closes every server's session.
    pub fn close(self) {
        self.fleet.close();
    }
}

impl Offer for Farm {
    fn arrived(&mut self) -> Result<Option<Vec<Arrival>>> {
        Farm::arrived(self)
    }

    fn to_act(&mut self, frame: u64) -> Vec<&Observation> {
        self.acted.resize(self.slots.len(), false); // servers added meanwhile
        self.offered = self.actable(frame, &self.acted);
        for &s in &self.offered {
            self.acted[s] = true;
        }
        self.observations(&self.offered)
    }

    fn send(&mut self, policy: Vec<f32>) {
        let servers = std::mem::take(&mut self.offered);
        Farm::send(self, &servers, policy);
    }
}
