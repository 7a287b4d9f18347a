//! The stream/step driver of one open session: each command's actions go out as a request on
//! the session's `StepStream` (several may be in flight, replies come back in order) or as a
//! unary `Step` call, and each reply goes to the learner as `Event::Stepped`.
use crate::connection::{CallError, Connection};
use crate::messages::{Command, Served};
use crate::options::StepRpc;
use crate::server_task::{Inbox, ServerTask};
use crate::stream::StepStream;
use cp3er_proto::StepResponse;
use std::collections::VecDeque;
use std::time::Duration;
use tokio::time::Instant;
use tonic::Code;

/// What the driver keeps between two events of a session.
struct Driver {
    /// The session's stream; None over unary `Step`.
    stream: Option<StepStream>,
    /// Whether the stream has answered a request (a refusal comes before any answer).
    answered: bool,
    /// Requests written on the stream and not answered yet: since when the oldest has been
    /// waited for, and each one's actions (sent again over unary `Step` if the server refuses
    /// the stream: none of them ran).
    pending: VecDeque<(Instant, Vec<f32>)>,
    /// Unary steps owed to the server (its refusal of the stream left them unanswered).
    unary_queue: VecDeque<Vec<f32>>,
}

impl Driver {
    /// A command while the stream is open: a step's request is written at once.
    async fn on_command(&mut self, c: Option<Command>, sid: &str) -> Option<Served> {
        match c {
            Some(Command::Step(actions)) => {
                // A stream that has ended refuses it: its end (the next reply) says why, and
                // the step counts as lost with it.
                if let Some(s) = &self.stream {
                    let _ = s.send(sid, actions.clone());
                }
                self.pending.push_back((Instant::now(), actions));
                None
            }
            Some(Command::Close) | None => {
                if let Some(s) = self.stream.take() {
                    s.finish(Duration::from_secs(2)).await;
                }
                Some(Served::Closed)
            }
        }
    }
}

impl ServerTask {
    /// Steps session `sid` on command until the fleet closes, the server is removed or a step
    /// fails. Over `StepStream` (unless `StepRpc::Unary` or the server refused the stream, then
    /// unary `Step`): the stream is opened as soon as the session is ready, each command's
    /// request is written on it at once, however many are in flight, and the oldest request in
    /// flight must be answered within the call timeout of the last sign of progress (its send
    /// or the previous reply). The stream is meant to live as long as the session: its end for
    /// any reason (a status, the server ending it while draining, a lost connection), with or
    /// without steps in flight, is a lost server.
    pub(crate) async fn serve(
        &self,
        conn: &mut Connection,
        sid: &str,
        inbox: &mut Inbox,
        stream_refused: &mut bool,
    ) -> Served {
        let wants_stream = self.copts.step_rpc == StepRpc::Stream && !*stream_refused;
        let mut d = Driver {
            stream: wants_stream.then(|| conn.step_stream()),
            answered: false,
            pending: VecDeque::new(),
            unary_queue: VecDeque::new(),
        };
        loop {
            let end = if d.stream.is_some() {
                self.stream_turn(conn, sid, inbox, &mut d, stream_refused)
                    .await
            } else {
                self.unary_turn(conn, sid, inbox, &mut d).await
            };
            if let Some(end) = end {
                return end;
            }
        }
    }

    /// Unary `Step`: one call (the oldest owed step, else the next command's), with the call
    /// timeout. Some: the session's stepping ended.
    async fn unary_turn(
        &self,
        conn: &mut Connection,
        sid: &str,
        inbox: &mut Inbox,
        d: &mut Driver,
    ) -> Option<Served> {
        let actions = match d.unary_queue.pop_front() {
            Some(a) => a,
            None => {
                let command = tokio::select! {
                    c = inbox.commands.recv() => c,
                    _ = &mut inbox.stop => return Some(Served::Removed),
                };
                match command {
                    Some(Command::Step(a)) => a,
                    Some(Command::Close) | None => return Some(Served::Closed),
                }
            }
        };
        let reply = tokio::select! {
            r = conn.step(sid, vec![], actions) => r,
            _ = &mut inbox.stop => return Some(Served::Removed),
        };
        match reply {
            Ok(timesteps) => (!self.stepped(timesteps)).then_some(Served::Closed),
            Err(s) => Some(Served::Lost(CallError::status(&self.addr, "Step", s))),
        }
    }

    /// The stream: the next of a command, a reply, the stall deadline of the oldest request in
    /// flight and the server's removal. Some: the session's stepping ended.
    async fn stream_turn(
        &self,
        conn: &mut Connection,
        sid: &str,
        inbox: &mut Inbox,
        d: &mut Driver,
        stream_refused: &mut bool,
    ) -> Option<Served> {
        let timeout = self.copts.call_timeout;
        let deadline = d.pending.front().map(|(t, _)| *t + timeout);
        let s = d.stream.as_mut()?;
        tokio::select! {
            c = inbox.commands.recv() => d.on_command(c, sid).await,
            r = s.reply() => self.on_reply(r, conn, sid, d, stream_refused),
            _ = sleep_until_opt(deadline) => Some(self.lost(format!(
                "StepStream: Timeout: no reply within {timeout:?} (a stalled stream; {} \
                 steps in flight)",
                d.pending.len()
            ))),
            _ = &mut inbox.stop => {
                if let Some(s) = d.stream.take() {
                    s.finish(Duration::from_secs(1)).await;
                }
                Some(Served::Removed)
            }
        }
    }

    /// A reply (or the end) of the stream: the timesteps go to the learner; a refusal before
    /// any answer switches the session to unary `Step`; any other end is a lost server.
    fn on_reply(
        &self,
        r: Option<Result<StepResponse, tonic::Status>>,
        conn: &mut Connection,
        sid: &str,
        d: &mut Driver,
        stream_refused: &mut bool,
    ) -> Option<Served> {
        match r {
            Some(Ok(resp)) => {
                d.answered = true;
                if d.pending.pop_front().is_none() {
                    return Some(self.lost("StepStream sent a reply to no request".into()));
                }
                // The next request's wait starts now at the latest (it may have queued behind
                // this one on the server).
                if let Some(front) = d.pending.front_mut() {
                    front.0 = front.0.max(Instant::now());
                }
                // Whole stacks, rebuilt in reply order (newest-frame sessions).
                match conn.timesteps(sid, resp.timesteps, resp.batch) {
                    Ok(t) => (!self.stepped(t)).then_some(Served::Closed),
                    Err(st) => Some(Served::Lost(CallError::status(
                        &self.addr,
                        "StepStream",
                        st,
                    ))),
                }
            }
            Some(Err(st)) if st.code() == Code::Unimplemented && !d.answered => {
                // An older server or a proxy without the stream: no request of it ran.
                tracing::warn!(
                    server = %self.addr,
                    "the server refuses StepStream ({}); stepping with unary Step",
                    st.message()
                );
                *stream_refused = true;
                d.stream = None;
                d.unary_queue.extend(d.pending.drain(..).map(|(_, a)| a));
                None
            }
            Some(Err(st)) => Some(Served::Lost(CallError::status(
                &self.addr,
                "StepStream",
                st,
            ))),
            // Ended with status OK, which this client never asks for (it does not half-close
            // while the session lives): the server is draining (SIGTERM) or the stream was
            // lost. The session may be gone: a down server.
            None => Some(self.lost(format!(
                "StepStream ended by the server (draining or restarted?) with {} steps \
                 unanswered",
                d.pending.len()
            ))),
        }
    }

    /// A lost server, the message prefixed with its address.
    fn lost(&self, message: String) -> Served {
        Served::Lost(CallError {
            message: format!("{}: {message}", self.addr),
            fatal: false,
        })
    }
}

/// Sleeps until `deadline`, forever when there is none.
async fn sleep_until_opt(deadline: Option<Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}
