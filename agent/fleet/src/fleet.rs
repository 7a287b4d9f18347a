//! [`Fleet`]: all env servers of a run, one session of K envs on each, every server driven by
//! its own task (see `server_task`), the server list followed by a supervisor (see
//! `supervisor`); the learner's thread steps servers and receives their [`Event`]s.
use crate::addresses::{parse_servers, system_resolver, Resolver, ServerEntry};
use crate::connection::Connection;
use crate::messages::{lock, Command, Event, Shared};
use crate::options::{ClientOptions, FleetOptions, SessionOptions};
use crate::supervisor::{supervise, Member, Spawner};
use anyhow::{anyhow, bail, Result};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, Notify};

/// All env servers of a run.
pub struct Fleet {
    rt: tokio::runtime::Runtime,
    events: mpsc::UnboundedReceiver<Event>,
    shared: Arc<Shared>,
    client_opts: ClientOptions,
    supervisor: tokio::task::JoinHandle<()>,
    /// Closed once every server task has ended.
    alive: mpsc::Receiver<()>,
    /// The servers of the first resolution: 0..initial.len().
    initial: Vec<String>,
}

impl Fleet {
    /// Resolves `servers` (the `--servers` list) with the system's resolver and starts one task
    /// per address; each connects, opens a session and reports `Event::Ready`. Servers
    /// `0..initial_addrs().len()` exist from the start; later ones are announced by
    /// `Event::Added`.
    pub fn start(
        servers: &str,
        session: SessionOptions,
        client: ClientOptions,
        opts: FleetOptions,
    ) -> Result<Self> {
        Self::start_with_resolver(servers, session, client, opts, system_resolver())
    }

    /// `start` with the given resolver (tests inject one whose answers change).
    pub fn start_with_resolver(
        servers: &str,
        session: SessionOptions,
        client: ClientOptions,
        opts: FleetOptions,
        resolver: Resolver,
    ) -> Result<Self> {
        let entries = parse_servers(servers)?;
        // The first resolution: a name that does not resolve yet is tried again later, as long
        // as some entry gives a server now.
        let mut initial: Vec<(usize, String)> = Vec::new();
        let mut errors = Vec::new();
        for (i, e) in entries.iter().enumerate() {
            match e {
                ServerEntry::Addr(a) => initial.push((i, a.clone())),
                ServerEntry::Name(hp) => match resolver(hp) {
                    Ok(v) if !v.is_empty() => initial.extend(v.into_iter().map(|a| (i, a))),
                    Ok(_) => errors.push(format!("{hp:?} resolves to no address")),
                    Err(e) => errors.push(format!("cannot resolve {hp:?}: {e}")),
                },
            }
        }
        if initial.is_empty() {
            bail!("--servers: {}", errors.join("; "));
        }
        for e in &errors {
            tracing::warn!("--servers: {e}; trying again every {:?}", opts.refresh);
        }
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()?;
        let (tx, events) = mpsc::unbounded_channel();
        let shared = Arc::new(Shared::default());
        let (alive_tx, alive) = mpsc::channel(1);
        let spawner = Spawner {
            alive: alive_tx,
            session,
            client: client.clone(),
            epoch: opts.epoch,
            events: tx,
            shared: shared.clone(),
            resolve_now: Arc::new(Notify::new()),
        };
        let initial_addrs: Vec<String> = initial.iter().map(|(_, a)| a.clone()).collect();
        let members: Vec<Member> = initial
            .into_iter()
            .map(|(entry, addr)| {
                let (_, stop) = spawner.spawn(rt.handle(), addr.clone(), false);
                Member {
                    entry,
                    addr,
                    stop: Some(stop),
                }
            })
            .collect();
        let supervisor = rt.spawn(supervise(entries, resolver, members, spawner, opts.refresh));
        Ok(Fleet {
            rt,
            events,
            shared,
            client_opts: client,
            supervisor,
            alive,
            initial: initial_addrs,
        })
    }

    /// `host:port` of the servers the fleet started with, index = server id. Every later server
    /// is announced by `Event::Added` (`addr` may already know a server whose `Added` is still
    /// queued).
    pub fn initial_addrs(&self) -> Vec<String> {
        self.initial.clone()
    }

    /// `host:port` of one server.
    pub fn addr(&self, server: usize) -> Option<String> {
        lock(&self.shared.addrs).get(server).cloned()
    }

    /// Sends one agent step to every env of `server` (actions row-major [K, action_dim]).
    /// Does nothing for a removed server.
    pub fn step(&self, server: usize, actions: Vec<f32>) {
        if let Some(c) = lock(&self.shared.commands).get(server) {
            let _ = c.send(Command::Step(actions));
        }
    }

    /// The next event if one has arrived, without waiting (nor the ~1 ms a zero timeout on
    /// the runtime's timer can take).
    pub fn try_event(&mut self) -> Option<Event> {
        self.events.try_recv().ok()
    }

    /// The next event, or None after `timeout`.
    pub fn next_event(&mut self, timeout: Duration) -> Option<Event> {
        let events = &mut self.events;
        self.rt.block_on(async {
            tokio::time::timeout(timeout, events.recv())
                .await
                .ok()
                .flatten()
        })
    }

    /// Runs a future on the fleet's runtime (for evaluation sessions).
    pub fn block_on<F: std::future::Future>(&self, f: F) -> F::Output {
        self.rt.block_on(f)
    }

    /// Opens a new connection to `server` (for evaluation).
    pub fn connect(&self, server: usize) -> Result<Connection> {
        let addr = self
            .addr(server)
            .ok_or_else(|| anyhow!("no env server {server}"))?;
        self.rt
            .block_on(Connection::connect(&addr, &self.client_opts))
            .map_err(|e| anyhow!(e.message))
    }

    /// Closes every session and waits for the servers to answer (best effort, bounded by a
    /// few seconds), so no session is left to the servers' idle timeout.
    pub fn close(mut self) {
        for c in lock(&self.shared.commands).iter() {
            let _ = c.send(Command::Close);
        }
        // No more servers are added; a task still connecting or backing off stops at once.
        self.supervisor.abort();
        let alive = &mut self.alive;
        self.rt.block_on(async {
            let all_ended = async { while alive.recv().await.is_some() {} };
            let _ = tokio::time::timeout(Duration::from_secs(5), all_ended).await;
        });
        self.rt.shutdown_timeout(Duration::from_secs(1));
    }
}
