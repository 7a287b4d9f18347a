//! `cp3er train`: the paper's Algorithm 1 over a fleet of env servers, for CP3ER or the DrQ-v2
//! baseline (`--algo`). [`run`] sets the run up (`setup::setup`: run directory and config,
//! servers, the first session's specs, the learner), runs the loop, then the final evaluation
//! and checkpoint.
//!
//! One module per role: `learner` (act, store, update: the algorithm, the replay and the loop's
//! counters, behind its methods), `farm` (the servers: slots, steps in flight, the fleet's
//! events turned into the learner's [`learner::Arrival`]s), `rows` (train rows and the
//! per-update figures between them), `setup`, and this one (the loop, its logging and
//! evaluation). Data goes one way: what the servers send, from the farm into the learner; the
//! learner's actions, out through the farm; the learner's counters and figures, into rows.
//!
//! One iteration of the loop, in the twelve functions it goes through:
//! 1. [`Training::train`], the loop, in the order of the steps below;
//! 2. [`Farm::arrived`]: the fleet's events since the last iteration, as arrivals;
//! 3. [`Training::receive`]: them into [`Learner::receive`], which puts each step's transition
//!    into the replay in 4. [`Learner::store`] (the one place that does), and a train row for
//!    each episode that ended;
//! 5. [`Farm::actable`]: the servers that have replied;
//! 6. [`Learner::act`]: one batch of actions for their envs, which 7. [`Farm::send`] sends
//!    (phases "act" and "step");
//! 8. [`Learner::update`]: the updates owed, while the steps are in flight (with several
//!    servers, between updates it stores and acts on what the farm offers, [`learner::Offer`]);
//! 9. [`Training::store`]: waits for replies until a server may be acted for again (the first
//!    to answer: a slow server does not pace the others);
//! 10. [`Training::log`]: a train row every 30 s, and the progress;
//! 11. [`Training::evaluate_and_checkpoint`]: each on its schedule, the evaluation on the
//!     first live server (12. [`Farm::evaluate`]).
//!
//! Seed frames, uniform exploration frames, evaluation and checkpoints come from the config;
//! frames are agent steps x action repeat.
mod farm;
mod learner;
mod rows;
mod setup;

use crate::eval::eval_session;
use crate::progress::Progress;
use crate::rundir::{RunDir, RunInfo};
use crate::{ObsChoice, TrainArgs};
use anyhow::{bail, Result};
use farm::Farm;
use learner::{Arrival, Counters, Learner};
use setup::{setup, Setup};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// `cp3er train`: set up, then Algorithm 1's loop until the frame budget (or a signal, or a
/// reason to stop), then the final evaluation and checkpoint.
pub fn run(a: &TrainArgs) -> Result<()> {
    // SIGINT and SIGTERM set it, from the thread that main routed them to (signals.rs says why).
    let stop = cp3er_agent::signals::stop_flag()?;
    let mut s = setup(a)?;
    let (events, local, out) = (std::mem::take(&mut s.events), s.local.take(), s.out.clone());
    let mut t = Training::start(s, Duration::from_secs_f64(a.server_timeout));
    for e in events {
        let arrived = t.farm.take(e)?;
        t.receive(arrived)?;
    }
    let stop_reason = t.train(stop)?;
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

/// A run in its loop: the learner and the farm, the run directory the rows go to, and what the
/// loop logs and when.
struct Training {
    info: RunInfo,
    run_dir: RunDir,
    farm: Farm,
    l: Learner,
    progress: Progress,
    server_timeout: Duration,
    /// The frame budget.
    budget: u64,
    last_eval: Option<f64>,
    /// The return of the last episode that ended.
    last_train: Option<f64>,
    /// The frame and time of the last train row.
    frame_at_row: (u64, Instant),
    /// Since when no server has been live.
    all_down_since: Option<Instant>,
}

impl Training {
    /// The loop's state from what `setup` built (its events, local server and run path taken
    /// out).
    fn start(s: Setup, server_timeout: Duration) -> Training {
        let budget = s.learner.config().schedule.num_train_frames;
        let (frame, best_eval) = (s.learner.counters().frame, s.learner.counters().best_eval);
        Training {
            progress: Progress::new(budget, frame),
            last_eval: best_eval,
            frame_at_row: (frame, Instant::now()),
            info: s.info,
            run_dir: s.run_dir,
            farm: s.farm,
            l: s.learner,
            server_timeout,
            budget,
            last_train: None,
            all_down_since: None,
        }
    }

    /// Algorithm 1's loop (the iteration of the module doc) until the frame budget; returns a
    /// reason to stop early, if any.
    fn train(&mut self, stop: &AtomicBool) -> Result<Option<String>> {
        while self.l.counters().frame < self.budget {
            if stop.load(Ordering::Relaxed) {
                return Ok(Some("interrupted".into()));
            }
            // Events that arrived meanwhile (replies, reconnections, failures).
            if let Some(arrived) = self.farm.arrived()? {
                self.receive(arrived)?;
            }
            let idle = self.farm.actable(self.l.counters().frame, &[]);
            if idle.is_empty() && !self.farm.any_in_flight() {
                if let Some(reason) = self.wait_for_servers()? {
                    return Ok(Some(reason));
                }
                continue;
            }
            self.all_down_since = None;
            // Act and step; servers whose steps are in flight go on with them.
            if !idle.is_empty() {
                let policy = self.l.act(&self.farm.observations(&idle))?;
                self.farm.send(&idle, policy);
            }
            // Update: the updates owed, while the steps are in flight.
            let reason = self.l.update(stop, self.farm.offer());
            self.log_finished()?;
            if let Some(reason) = reason? {
                return Ok(Some(reason));
            }
            // Store: the replies, until a server may be acted for again.
            self.store()?;
            self.log()?;
            // Evaluate and checkpoint, on their schedules (steps of other servers may be in flight
            // meanwhile: their replies wait in the fleet's queue).
            self.evaluate_and_checkpoint()?;
        }
        Ok(None)
    }

    /// What the farm received, into the learner, and the rows of the episodes it ended.
    fn receive(&mut self, arrived: Vec<Arrival>) -> Result<()> {
        self.l.receive(arrived)?;
        self.log_finished()
    }

    /// A train row for each episode that ended since the last call.
    fn log_finished(&mut self) -> Result<()> {
        for f in self.l.take_finished() {
            self.last_train = Some(f.episode.ret);
            self.run_dir.log(&rows::episode_row(&f))?;
        }
        Ok(())
    }

    /// Phase "store": waits for replies, putting each into the replay, until some server may
    /// be acted for (the first to answer, as EnvPool's `recv` returns the first envs to
    /// finish), or none is in flight. The others' steps stay in flight. Replies of one server
    /// come in order, so each env's transitions reach its replay stream in order. A wait of
    /// the server timeout without any event gives up the steps in flight.
    fn store(&mut self) -> Result<()> {
        let t_wait = Instant::now();
        if let Some(arrived) = self.farm.arrived()? {
            self.receive(arrived)?;
        }
        while self.farm.any_in_flight()
            && self.farm.actable(self.l.counters().frame, &[]).is_empty()
        {
            match self.farm.next(self.server_timeout)? {
                Some(arrived) => self.receive(arrived)?,
                None => self.farm.give_up_in_flight(),
            }
        }
        self.l.add_env_wait(t_wait.elapsed().as_secs_f64());
        Ok(())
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
        if let Some(arrived) = self.farm.next(Duration::from_millis(500))? {
            self.receive(arrived)?;
        }
        Ok(None)
    }

    /// Phase "log": a train row every 30 s within long episodes (and one at every episode's
    /// end, as it is stored), and the progress.
    fn log(&mut self) -> Result<()> {
        let wall = self.farm.wall();
        if self.l.window().updates > 0 && self.frame_at_row.1.elapsed() > Duration::from_secs(30) {
            self.log_window(wall)?;
        }
        let fps = self.l.counters().frame as f64 / wall.max(1e-9);
        self.progress.report(
            self.l.counters().frame,
            fps,
            self.last_train,
            self.last_eval,
        );
        Ok(())
    }

    /// A train row of the updates since the last row (within long episodes and at the end).
    fn log_window(&mut self, wall: f64) -> Result<()> {
        let (frame0, t0) = self.frame_at_row;
        let frame = self.l.counters().frame;
        let fps = (frame - frame0) as f64 / t0.elapsed().as_secs_f64().max(1e-9);
        let window = self.l.take_window();
        let row = rows::window_row(&window, self.l.counters(), wall, fps);
        self.run_dir.log(&row)?;
        self.frame_at_row = (frame, Instant::now());
        Ok(())
    }

    /// Phases "evaluate" and "checkpoint", each when its frame has come.
    fn evaluate_and_checkpoint(&mut self) -> Result<()> {
        if self.l.eval_due(self.farm.wall()) {
            self.evaluate_and_record()?;
        }
        if self.l.checkpoint_due(self.farm.wall()) {
            self.l.checkpoint(&self.info, &self.run_dir)?;
        }
        Ok(())
    }

    /// Phase "evaluate": evaluates on the farm, logs the eval row, writes eval.gif, curves.png
    /// and (on a new best) the best checkpoint. The evaluation is skipped when no server could
    /// run it.
    fn evaluate_and_record(&mut self) -> Result<()> {
        let c = self.l.counters().clone();
        let (info, cfg) = (&self.info, self.l.config());
        let record = info.obs == ObsChoice::Pixels;
        let seed = info.seed.wrapping_add(1_000_000_007).wrapping_add(c.frame);
        let opts = eval_session(info, cfg, cfg.schedule.eval_episodes, seed, record);
        let Some(r) = self
            .farm
            .evaluate(self.l.agent_mut(), &opts, record, c.frame)
        else {
            return Ok(());
        };
        let run_dir = &mut self.run_dir;
        run_dir.log(&r.row(c.frame, c.step, c.wall_time))?;
        if !r.video.frames.is_empty() {
            r.video.save(&run_dir.path.join("eval.gif"), 30)?;
        }
        if self.l.record_eval(r.mean()) {
            self.l.save(&self.info, &run_dir.best())?;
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
        self.last_eval = Some(r.mean());
        Ok(())
    }

    /// After the loop: the last train row, a final evaluation at the end of the budget (when
    /// `budget_met` and none ran at this frame), the final checkpoint either way, and the
    /// fleet's sessions closed. Returns the counters and the last eval return.
    fn finish(mut self, budget_met: bool) -> Result<(Counters, Option<f64>)> {
        self.progress.finish();
        if self.l.counters().frame > self.frame_at_row.0 {
            self.log_window(self.farm.wall())?;
        }
        self.l.set_wall_time(self.farm.wall());
        let eval_episodes = self.l.config().schedule.eval_episodes;
        if budget_met && !self.l.evaluated_here() && eval_episodes > 0 {
            self.evaluate_and_record()?;
        }
        self.l.checkpoint(&self.info, &self.run_dir)?;
        self.farm.close();
        Ok((self.l.counters().clone(), self.last_eval))
    }
}
