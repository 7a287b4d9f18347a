//! One server's task, the failover state machine: connect, close the sessions of earlier
//! connections, open, reset, step on command (see `driver`); on failure report `Down`, ask for
//! the names to be resolved again, back off and reconnect with a new session seed.
use crate::connection::{CallError, Connection};
use crate::messages::{Command, Event, Served};
use crate::options::{ClientOptions, SessionOptions};
use crate::seed::{env_seed, session_seed};
use cp3er_proto::{OpenSessionResponse, Timestep};
use std::ops::ControlFlow;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, oneshot, Notify};
use tonic::Code;

/// One server's task: connect, close the sessions of earlier connections it could not close,
/// open, reset, then step on command; on failure report Down, ask for the names to be resolved
/// again and reconnect with exponential backoff (a step is never retried: it may have run).
pub(crate) struct ServerTask {
    pub(crate) server: usize,
    pub(crate) addr: String,
    pub(crate) opts: SessionOptions,
    pub(crate) copts: ClientOptions,
    pub(crate) epoch: u64,
    pub(crate) events: mpsc::UnboundedSender<Event>,
    pub(crate) resolve_now: Arc<Notify>,
    /// Held while the task lives: `Fleet::close` waits until every task has dropped it.
    pub(crate) _alive: mpsc::Sender<()>,
}

/// What a task receives: the learner's commands, and the supervisor's removal of the server.
pub(crate) struct Inbox {
    pub(crate) commands: mpsc::UnboundedReceiver<Command>,
    pub(crate) stop: oneshot::Receiver<()>,
}

/// What a task carries from one connection to the next.
struct Reconnect {
    /// The wait before the next attempt (doubled after each failure, up to `max_backoff`).
    backoff: Duration,
    /// Whether Down was reported: the reconnection attempts stay quiet until it is back.
    down_reported: bool,
    /// Sessions of lost connections, closed by the next connection that reaches the server.
    orphans: Vec<String>,
    /// Set once the server answers StepStream with UNIMPLEMENTED: unary Step from then on.
    stream_refused: bool,
}

const FIRST_BACKOFF: Duration = Duration::from_millis(250);

type Opened = (Connection, OpenSessionResponse, Vec<Timestep>);

impl ServerTask {
    fn removed(&self) {
        let _ = self.events.send(Event::Removed {
            server: self.server,
            addr: self.addr.clone(),
        });
    }

    fn down(&self, e: CallError) {
        let _ = self.events.send(Event::Down {
            server: self.server,
            error: e.message,
            fatal: e.fatal,
        });
    }

    /// Connects, closes `orphans` (sessions of earlier connections) and opens a new session.
    /// Returns the orphans still to close.
    async fn open(
        &self,
        seed: u64,
        mut orphans: Vec<String>,
    ) -> (Result<Opened, CallError>, Vec<String>) {
        let addr = &self.addr;
        let mut conn = match Connection::connect(addr, &self.copts).await {
            Ok(c) => c,
            Err(e) => return (Err(e), orphans),
        };
        // The server is reachable again: free what the lost connection left there, before
        // opening (a server at --max-sessions would refuse the new session otherwise).
        let mut kept = Vec::new();
        for sid in orphans.drain(..) {
            match conn.close(&sid).await {
                Ok(()) => {
                    tracing::info!(server = %addr, "closed the session of the lost connection")
                }
                Err(s) if s.code() == Code::NotFound => {}
                Err(s) if matches!(s.code(), Code::Unavailable | Code::DeadlineExceeded) => {
                    kept.push(sid)
                }
                Err(s) => tracing::warn!(server = %addr, "could not close old session {sid}: {s}"),
            }
        }
        let session = match conn.open(&self.opts, seed).await {
            Ok(s) => s,
            Err(s) => return (Err(CallError::status(addr, "OpenSession", s)), kept),
        };
        let seeds = (0..session.num_envs.max(1) as u64)
            .map(|env| env_seed(seed, env))
            .collect();
        match conn.reset_seeded(&session.session_id, seeds).await {
            Ok(first) => (Ok((conn, session, first)), kept),
            Err(s) => {
                kept.push(session.session_id.clone());
                (Err(CallError::status(addr, "Reset", s)), kept)
            }
        }
    }

    /// Runs the server until the fleet closes, the server is removed or fails for good: one
    /// session per (re)connection, each with its own seed, so a reconnect replays no episode.
    pub(crate) async fn run(
        self,
        commands: mpsc::UnboundedReceiver<Command>,
        stop: oneshot::Receiver<()>,
    ) {
        let mut inbox = Inbox { commands, stop };
        let mut st = Reconnect {
            backoff: FIRST_BACKOFF,
            down_reported: false,
            orphans: Vec::new(),
            stream_refused: false,
        };
        for generation in 0u64.. {
            let seed = session_seed(self.opts.seed, self.server as u64, generation, self.epoch);
            let opened = tokio::select! {
                r = self.open(seed, std::mem::take(&mut st.orphans)) => Some(r),
                _ = &mut inbox.stop => None,
            };
            let Some((opened, left)) = opened else {
                self.removed();
                return;
            };
            st.orphans = left;
            let flow = match opened {
                Ok((conn, session, first)) => {
                    self.live(conn, session, first, &mut st, &mut inbox).await
                }
                Err(e) => self.back_off(e, &mut st, &mut inbox).await,
            };
            if flow.is_break() {
                return;
            }
        }
    }

    /// After a failed attempt: reports Down (once while down, and always when fatal), asks for
    /// the names to be resolved again and waits the backoff. Break: the task ends.
    async fn back_off(
        &self,
        e: CallError,
        st: &mut Reconnect,
        inbox: &mut Inbox,
    ) -> ControlFlow<()> {
        let fatal = e.fatal;
        if !st.down_reported || fatal {
            self.down(e);
            st.down_reported = true;
        }
        if fatal {
            return ControlFlow::Break(());
        }
        self.resolve_now.notify_one();
        // Keep draining commands while down so none piles up.
        while let Ok(c) = inbox.commands.try_recv() {
            if matches!(c, Command::Close) {
                return ControlFlow::Break(());
            }
        }
        tokio::select! {
            _ = tokio::time::sleep(st.backoff) => {}
            _ = &mut inbox.stop => {
                self.removed();
                return ControlFlow::Break(());
            }
        }
        st.backoff = (st.backoff * 2).min(self.copts.max_backoff);
        ControlFlow::Continue(())
    }

    /// One open session's life: reports it Ready, steps it (see `serve`), then closes it, or
    /// leaves it to the next connection when the server was lost. Break: the task ends.
    async fn live(
        &self,
        mut conn: Connection,
        session: OpenSessionResponse,
        first: Vec<Timestep>,
        st: &mut Reconnect,
        inbox: &mut Inbox,
    ) -> ControlFlow<()> {
        st.backoff = FIRST_BACKOFF;
        let sid = session.session_id.clone();
        while let Ok(c) = inbox.commands.try_recv() {
            if matches!(c, Command::Close) {
                let _ = conn.close(&sid).await;
                return ControlFlow::Break(());
            }
        }
        let ready = Event::Ready {
            server: self.server,
            session: Box::new(session),
            first,
        };
        if self.events.send(ready).is_err() {
            let _ = conn.close(&sid).await;
            return ControlFlow::Break(());
        }
        let served = self
            .serve(&mut conn, &sid, inbox, &mut st.stream_refused)
            .await;
        let within = Duration::from_secs;
        match served {
            Served::Closed => {
                let _ = tokio::time::timeout(within(5), conn.close(&sid)).await;
                ControlFlow::Break(())
            }
            Served::Removed => {
                let _ = tokio::time::timeout(within(2), conn.close(&sid)).await;
                self.removed();
                ControlFlow::Break(())
            }
            Served::Lost(e) => {
                let fatal = e.fatal;
                self.down(e);
                // Reported: the reconnection attempts stay quiet until it is back.
                st.down_reported = true;
                if fatal {
                    let _ = tokio::time::timeout(within(2), conn.close(&sid)).await;
                    return ControlFlow::Break(());
                }
                // The session may still live on the server (a lost reply, a deadline): the
                // next connection closes it.
                st.orphans.push(sid);
                self.resolve_now.notify_one();
                ControlFlow::Continue(())
            }
        }
    }

    /// Sends the reply to one step to the learner; false when the learner is gone.
    pub(crate) fn stepped(&self, timesteps: Vec<Timestep>) -> bool {
        let server = self.server;
        self.events
            .send(Event::Stepped { server, timesteps })
            .is_ok()
    }
}
