//! The fleet's supervisor: it starts a task per server and follows the server names of the
//! list, adding a server for each new address and removing those whose address is gone.
use crate::addresses::{Resolver, ServerEntry};
use crate::messages::{lock, Event, Shared};
use crate::options::{ClientOptions, SessionOptions};
use crate::server_task::ServerTask;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, oneshot, Notify};

/// Starts server tasks (the initial ones and those the supervisor adds).
#[derive(Clone)]
pub(crate) struct Spawner {
    pub(crate) session: SessionOptions,
    pub(crate) client: ClientOptions,
    pub(crate) epoch: u64,
    pub(crate) events: mpsc::UnboundedSender<Event>,
    pub(crate) shared: Arc<Shared>,
    /// Notified by a server task on failure: resolve the names again now.
    pub(crate) resolve_now: Arc<Notify>,
    /// Held by every server task: `Fleet::close` waits until all are dropped.
    pub(crate) alive: mpsc::Sender<()>,
}

impl Spawner {
    /// Registers a server, announces it (`Added`, when `announce`) and starts its task; returns
    /// its index and the sender that removes it.
    pub(crate) fn spawn(
        &self,
        rt: &tokio::runtime::Handle,
        addr: String,
        announce: bool,
    ) -> (usize, oneshot::Sender<()>) {
        let (ctx, crx) = mpsc::unbounded_channel();
        let (stop_tx, stop_rx) = oneshot::channel();
        let server = {
            let mut addrs = lock(&self.shared.addrs);
            let mut commands = lock(&self.shared.commands);
            addrs.push(addr.clone());
            commands.push(ctx);
            addrs.len() - 1
        };
        if announce {
            let _ = self.events.send(Event::Added {
                server,
                addr: addr.clone(),
            });
        }
        let task = ServerTask {
            server,
            addr,
            opts: self.session.clone(),
            copts: self.client.clone(),
            epoch: self.epoch,
            events: self.events.clone(),
            resolve_now: self.resolve_now.clone(),
            _alive: self.alive.clone(),
        };
        rt.spawn(task.run(crx, stop_rx));
        (server, stop_tx)
    }
}

/// A server the supervisor follows: which entry of `--servers` it came from, and (while it is
/// part of the fleet) the sender that removes it.
pub(crate) struct Member {
    pub(crate) entry: usize,
    pub(crate) addr: String,
    pub(crate) stop: Option<oneshot::Sender<()>>,
}

/// Resolves the names of `--servers` again every `refresh` and whenever a server fails, adding a
/// server for each new address and removing those whose address is gone. A failed or empty
/// resolution keeps the servers it has (a DNS hiccup must not empty the fleet).
pub(crate) async fn supervise(
    entries: Vec<ServerEntry>,
    resolver: Resolver,
    mut members: Vec<Member>,
    spawner: Spawner,
    refresh: Duration,
) {
    let min_gap = refresh.min(Duration::from_secs(1));
    let mut last = tokio::time::Instant::now();
    let rt = tokio::runtime::Handle::current();
    loop {
        tokio::select! {
            _ = tokio::time::sleep(refresh) => {}
            _ = spawner.resolve_now.notified() => {}
        }
        tokio::time::sleep_until(last + min_gap).await;
        last = tokio::time::Instant::now();
        if spawner.events.is_closed() {
            return;
        }
        for (i, entry) in entries.iter().enumerate() {
            let ServerEntry::Name(hostport) = entry else {
                continue;
            };
            if let Some(found) = lookup(&resolver, hostport).await {
                follow(&mut members, i, hostport, found, &spawner, &rt);
            }
        }
    }
}

/// The addresses `hostport` resolves to now (off the runtime's threads, at most 10 s); None,
/// with a warning, when the resolution fails or is empty.
async fn lookup(resolver: &Resolver, hostport: &str) -> Option<Vec<String>> {
    let (r, hp) = (resolver.clone(), hostport.to_string());
    let lookup = tokio::task::spawn_blocking(move || r(&hp));
    match tokio::time::timeout(Duration::from_secs(10), lookup).await {
        Ok(Ok(Ok(v))) if !v.is_empty() => return Some(v),
        Ok(Ok(Ok(_))) => {
            tracing::warn!("{hostport}: resolves to no address now; keeping its servers")
        }
        Ok(Ok(Err(e))) => {
            tracing::warn!("{hostport}: cannot resolve ({e}); keeping its servers")
        }
        Ok(Err(e)) => tracing::warn!("{hostport}: resolver failed ({e}); keeping its servers"),
        Err(_) => tracing::warn!("{hostport}: no answer within 10 s; keeping its servers"),
    }
    None
}

/// Moves the servers of entry `entry` (`hostport`) to the addresses `found`: removes the
/// members whose address is gone, adds one for each new address.
fn follow(
    members: &mut Vec<Member>,
    entry: usize,
    hostport: &str,
    found: Vec<String>,
    spawner: &Spawner,
    rt: &tokio::runtime::Handle,
) {
    for m in members.iter_mut().filter(|m| m.entry == entry) {
        if m.stop.is_some() && !found.contains(&m.addr) {
            tracing::info!("{hostport}: {} is gone; removing it", m.addr);
            if let Some(stop) = m.stop.take() {
                let _ = stop.send(());
            }
        }
    }
    for addr in found {
        let present = members
            .iter()
            .any(|m| m.entry == entry && m.stop.is_some() && m.addr == addr);
        if !present {
            tracing::info!("{hostport}: new address {addr}; adding it");
            let (_, stop) = spawner.spawn(rt, addr.clone(), true);
            members.push(Member {
                entry,
                addr,
                stop: Some(stop),
            });
        }
    }
}
