//! The messages between the fleet's parts: what the learner's thread tells a server's task
//! ([`Command`]), what a task reports back ([`Event`]), how a session's stepping ended
//! ([`Served`]) and what the tasks share ([`Shared`]). The bottom of the crate's modules: it
//! uses none of them, so the fleet, the supervisor, the server tasks and the driver all depend
//! on it and not on each other in a circle.
use crate::connection::CallError;
use cp3er_proto::{OpenSessionResponse, Timestep};
use std::sync::Mutex;
use tokio::sync::mpsc;

/// What a server's task reports to the learner. The events of one server arrive in order:
/// `Added` (only for servers found after start), then any number of `Ready`, `Stepped` and
/// `Down`, then at most one `Removed`, after which nothing more comes from it.
#[derive(Debug)]
pub enum Event {
    /// The session is open and reset: the first timestep of each of its envs.
    Ready {
        /// The server's index.
        server: usize,
        /// The server's answer to OpenSession: specs, env count, what it echoed.
        session: Box<OpenSessionResponse>,
        /// The first timestep of each env.
        first: Vec<Timestep>,
    },
    /// The reply to the oldest unanswered `Fleet::step` of this server (replies come in the
    /// order of the steps).
    Stepped {
        /// The server's index.
        server: usize,
        /// One timestep per env, with whole stacks.
        timesteps: Vec<Timestep>,
    },
    /// The server is gone (its in-flight step, if any, is lost). `fatal`: it will not come back.
    Down {
        /// The server's index.
        server: usize,
        /// What failed, with the server's address.
        error: String,
        /// Whether retrying cannot help: no reconnection follows.
        fatal: bool,
    },
    /// A `--servers` name now resolves to a new address: a new server with index `server`,
    /// which is always the number of servers so far (initial ones included; indices are never
    /// reused). A `Ready` follows once its session is open.
    Added {
        /// The new server's index.
        server: usize,
        /// Its `ip:port`.
        addr: String,
    },
    /// The address of `server` left its name's resolution (the pod is gone or was replaced): its
    /// in-flight step, if any, is dropped, its session closed (best effort), and it sends
    /// nothing more. `Fleet::step` on it does nothing.
    Removed {
        /// The server's index.
        server: usize,
        /// Its `ip:port`.
        addr: String,
    },
}

/// What the learner's thread tells a server's task.
pub(crate) enum Command {
    /// Step every env of the session with these actions.
    Step(Vec<f32>),
    /// Close the session and end.
    Close,
}

/// What the fleet's tasks share with the learner's thread.
#[derive(Default)]
pub(crate) struct Shared {
    /// `host:port` of each server, index = server id; only grows.
    pub(crate) addrs: Mutex<Vec<String>>,
    /// The command channel of each server's task, index = server id.
    pub(crate) commands: Mutex<Vec<mpsc::UnboundedSender<Command>>>,
}

/// Locks `m`, also when a thread panicked while holding it (the data stays usable).
pub(crate) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// How a session's stepping ended.
pub(crate) enum Served {
    /// The fleet closed (or its learner is gone): close the session and end.
    Closed,
    /// The server left its name's resolution: close the session, report Removed and end.
    Removed,
    /// A step failed or timed out: the server is down.
    Lost(CallError),
}
