//! Many env servers, one agent. Each server holds one session of K envs, driven by its own task:
//! a step request stays in flight while the learner updates, a dead server drops out (its
//! partial episodes are discarded by the caller) and is reconnected with backoff.
use anyhow::{anyhow, bail, Context, Result};
use cp3er_proto::env_service_client::EnvServiceClient;
use cp3er_proto::{
    CloseSessionRequest, ObservationKind, OpenSessionRequest, OpenSessionResponse, ResetRequest,
    StepRequest, Timestep,
};
use std::time::Duration;
use tokio::sync::mpsc;
use tonic::transport::{Channel, Endpoint};
use tonic::Code;

/// The largest message we accept: 64 envs of 9x84x84 are already 4 MB, tonic's default limit.
const MAX_MESSAGE_BYTES: usize = 256 * 1024 * 1024;

/// What to open on every server.
#[derive(Clone, Debug)]
pub struct SessionOptions {
    pub task: String,
    pub num_envs: u32,
    pub seed: u64,
    pub frame_stack: u32,
    pub action_repeat: u32,
    pub image_size: u32,
    pub observations: ObservationKind,
}

/// Deadlines, keepalive, backoff and credentials of every connection.
#[derive(Clone, Debug)]
pub struct ClientOptions {
    /// Deadline of one Reset or Step call.
    pub call_timeout: Duration,
    /// Deadline of connecting and of OpenSession (the server builds the envs).
    pub open_timeout: Duration,
    /// Longest wait between reconnection attempts.
    pub max_backoff: Duration,
    /// Shared token sent as `authorization: Bearer <token>` on every call.
    pub token: Option<String>,
    /// PEM of the CA that signed the servers' certificates: connect with TLS.
    pub tls_ca: Option<Vec<u8>>,
    /// The name the servers' certificates are checked against (default: the host of each
    /// address; set it when addresses are IPs resolved from a DNS name).
    pub tls_domain: Option<String>,
}

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions {
            call_timeout: Duration::from_secs(60),
            open_timeout: Duration::from_secs(120),
            max_backoff: Duration::from_secs(10),
            token: None,
            tls_ca: None,
            tls_domain: None,
        }
    }
}

/// A connection to one server, with the deadline and token added to every call.
#[derive(Clone)]
pub struct Connection {
    client: EnvServiceClient<Channel>,
    opts: ClientOptions,
}

/// Errors a server answers that retrying cannot fix (our request is wrong, or the user's input).
fn is_fatal(status: &tonic::Status) -> bool {
    matches!(
        status.code(),
        Code::InvalidArgument
            | Code::FailedPrecondition
            | Code::Unauthenticated
            | Code::PermissionDenied
            | Code::Unimplemented
    )
}

/// A failed call: `fatal` when retrying or reconnecting cannot help.
#[derive(Debug, thiserror::Error)]
#[error("{message}")]
pub struct CallError {
    pub message: String,
    pub fatal: bool,
}

impl CallError {
    fn status(addr: &str, what: &str, s: tonic::Status) -> Self {
        let fatal = is_fatal(&s) || (what == "OpenSession" && s.code() == Code::NotFound);
        CallError {
            message: format!("{addr}: {what} failed: {:?}: {}", s.code(), s.message()),
            fatal,
        }
    }
    fn transport(addr: &str, what: &str, e: impl std::error::Error) -> Self {
        // The causes say what went wrong (refused, TLS handshake, ...), the top error does not.
        let mut message = format!("{addr}: {what}: {e}");
        let mut cause = e.source();
        while let Some(c) = cause {
            message.push_str(&format!(": {c}"));
            cause = c.source();
        }
        CallError {
            message,
            fatal: false,
        }
    }
}

impl Connection {
    /// Connects to `host:port` (or `http://host:port`).
    pub async fn connect(addr: &str, opts: &ClientOptions) -> Result<Self, CallError> {
        let scheme = if opts.tls_ca.is_some() {
            "https"
        } else {
            "http"
        };
        let uri = if addr.contains("://") {
            addr.to_string()
        } else {
            format!("{scheme}://{addr}")
        };
        let bad = |e: &dyn std::fmt::Display| CallError {
            message: format!("bad server address or TLS setting for {addr:?}: {e}"),
            fatal: true,
        };
        let mut endpoint = Endpoint::from_shared(uri).map_err(|e| bad(&e))?;
        if let Some(pem) = &opts.tls_ca {
            let mut tls = tonic::transport::ClientTlsConfig::new()
                .ca_certificate(tonic::transport::Certificate::from_pem(pem));
            if let Some(d) = &opts.tls_domain {
                tls = tls.domain_name(d.clone());
            }
            endpoint = endpoint.tls_config(tls).map_err(|e| bad(&e))?;
        }
        let endpoint = endpoint
            .connect_timeout(opts.open_timeout.min(Duration::from_secs(10)))
            .http2_keep_alive_interval(Duration::from_secs(20))
            .keep_alive_timeout(Duration::from_secs(20))
            .keep_alive_while_idle(true)
            .tcp_nodelay(true);
        let channel = endpoint
            .connect()
            .await
            .map_err(|e| CallError::transport(addr, "connect", e))?;
        let client = EnvServiceClient::new(channel)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        Ok(Connection {
            client,
            opts: opts.clone(),
        })
    }

    fn request<T>(&self, msg: T, timeout: Duration) -> tonic::Request<T> {
        let mut req = tonic::Request::new(msg);
        req.set_timeout(timeout);
        if let Some(token) = &self.opts.token {
            if let Ok(v) = format!("Bearer {token}").parse() {
                req.metadata_mut().insert("authorization", v);
            }
        }
        req
    }

    pub async fn open(
        &mut self,
        o: &SessionOptions,
        seed: u64,
    ) -> Result<OpenSessionResponse, tonic::Status> {
        let msg = OpenSessionRequest {
            task: o.task.clone(),
            num_envs: o.num_envs,
            seed: Some(seed),
            frame_stack: o.frame_stack,
            action_repeat: o.action_repeat,
            image_size: o.image_size,
            camera: String::new(),
            observations: o.observations as i32,
        };
        let req = self.request(msg, self.opts.open_timeout);
        Ok(self.client.open_session(req).await?.into_inner())
    }

    pub async fn reset(&mut self, session: &str) -> Result<Vec<Timestep>, tonic::Status> {
        let msg = ResetRequest {
            session_id: session.to_string(),
            env_ids: vec![],
            seeds: vec![],
        };
        let req = self.request(msg, self.opts.call_timeout);
        Ok(self.client.reset(req).await?.into_inner().timesteps)
    }

    pub async fn step(
        &mut self,
        session: &str,
        env_ids: Vec<u32>,
        actions: Vec<f32>,
    ) -> Result<Vec<Timestep>, tonic::Status> {
        let msg = StepRequest {
            session_id: session.to_string(),
            env_ids,
            actions,
        };
        let req = self.request(msg, self.opts.call_timeout);
        Ok(self.client.step(req).await?.into_inner().timesteps)
    }

    pub async fn close(&mut self, session: &str) -> Result<(), tonic::Status> {
        let msg = CloseSessionRequest {
            session_id: session.to_string(),
        };
        let req = self.request(msg, Duration::from_secs(5));
        self.client.close_session(req).await.map(|_| ())
    }
}

/// What a server's task reports to the learner.
#[derive(Debug)]
pub enum Event {
    /// The session is open and reset: the first timestep of each of its envs.
    Ready {
        server: usize,
        session: Box<OpenSessionResponse>,
        first: Vec<Timestep>,
    },
    /// The reply to the last `Fleet::step` of this server.
    Stepped {
        server: usize,
        timesteps: Vec<Timestep>,
    },
    /// The server is gone (its in-flight step, if any, is lost). `fatal`: it will not come back.
    Down {
        server: usize,
        error: String,
        fatal: bool,
    },
}

enum Command {
    Step(Vec<f32>),
    Close,
}

/// All env servers of a run.
pub struct Fleet {
    rt: tokio::runtime::Runtime,
    commands: Vec<mpsc::UnboundedSender<Command>>,
    events: mpsc::UnboundedReceiver<Event>,
    /// `host:port` of each server, index = server id.
    pub addrs: Vec<String>,
    client_opts: ClientOptions,
}

impl Fleet {
    /// Starts one task per address; each connects, opens a session and reports `Event::Ready`.
    pub fn start(
        addrs: Vec<String>,
        session: SessionOptions,
        client: ClientOptions,
    ) -> Result<Self> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()?;
        let (tx, events) = mpsc::unbounded_channel();
        let mut commands = Vec::new();
        for (server, addr) in addrs.iter().enumerate() {
            let (ctx, crx) = mpsc::unbounded_channel();
            commands.push(ctx);
            rt.spawn(serve(
                server,
                addr.clone(),
                session.clone(),
                client.clone(),
                crx,
                tx.clone(),
            ));
        }
        Ok(Fleet {
            rt,
            commands,
            events,
            addrs,
            client_opts: client,
        })
    }

    /// Sends one agent step to every env of `server` (actions row-major [K, action_dim]).
    pub fn step(&self, server: usize, actions: Vec<f32>) {
        let _ = self.commands[server].send(Command::Step(actions));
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
        let addr = self.addrs[server].clone();
        self.rt
            .block_on(Connection::connect(&addr, &self.client_opts))
            .map_err(|e| anyhow!(e.message))
    }

    /// Closes every session (best effort, bounded by a few seconds).
    pub fn close(self) {
        for c in &self.commands {
            let _ = c.send(Command::Close);
        }
        self.rt.shutdown_timeout(Duration::from_secs(3));
    }
}

/// One server's task: connect, open, reset, then step on command; on failure report Down and
/// reconnect with exponential backoff (a step is never retried: it may have run).
async fn serve(
    server: usize,
    addr: String,
    opts: SessionOptions,
    copts: ClientOptions,
    mut commands: mpsc::UnboundedReceiver<Command>,
    events: mpsc::UnboundedSender<Event>,
) {
    let mut backoff = Duration::from_millis(250);
    let mut down_reported = false;
    for generation in 0u64.. {
        // Each (re)opened session gets its own seed, so a reconnect does not replay episodes.
        let seed = opts
            .seed
            .wrapping_add(server as u64 * 10_007)
            .wrapping_add(generation * 1_000_003);
        let opened = async {
            let mut conn = Connection::connect(&addr, &copts).await?;
            let session = conn
                .open(&opts, seed)
                .await
                .map_err(|s| CallError::status(&addr, "OpenSession", s))?;
            let first = conn
                .reset(&session.session_id)
                .await
                .map_err(|s| CallError::status(&addr, "Reset", s))?;
            Ok::<_, CallError>((conn, session, first))
        }
        .await;
        let (mut conn, session, first) = match opened {
            Ok(v) => v,
            Err(e) => {
                if !down_reported || e.fatal {
                    let _ = events.send(Event::Down {
                        server,
                        error: e.message,
                        fatal: e.fatal,
                    });
                    down_reported = true;
                }
                if e.fatal {
                    return;
                }
                // Keep draining commands while down so none piles up.
                while commands.try_recv().is_ok() {}
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(copts.max_backoff);
                continue;
            }
        };
        backoff = Duration::from_millis(250);
        let sid = session.session_id.clone();
        while commands.try_recv().is_ok() {}
        if events
            .send(Event::Ready {
                server,
                session: Box::new(session),
                first,
            })
            .is_err()
        {
            return;
        }
        loop {
            match commands.recv().await {
                Some(Command::Step(actions)) => match conn.step(&sid, vec![], actions).await {
                    Ok(timesteps) => {
                        if events.send(Event::Stepped { server, timesteps }).is_err() {
                            return;
                        }
                    }
                    Err(s) => {
                        let e = CallError::status(&addr, "Step", s);
                        let _ = events.send(Event::Down {
                            server,
                            error: e.message,
                            fatal: e.fatal,
                        });
                        // Reported: the reconnection attempts stay quiet until it is back.
                        down_reported = true;
                        if e.fatal {
                            return;
                        }
                        break;
                    }
                },
                Some(Command::Close) | None => {
                    let _ = conn.close(&sid).await;
                    return;
                }
            }
        }
    }
}

/// Expands `--servers`: each entry is `host:port`; a host name that resolves to several
/// addresses (a Kubernetes headless service) becomes one server per address.
pub fn resolve_servers(list: &str) -> Result<Vec<String>> {
    use std::net::ToSocketAddrs;
    let mut out = Vec::new();
    for entry in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let hostport = entry.strip_prefix("dns:///").unwrap_or(entry);
        let Some((host, port)) = hostport.rsplit_once(':') else {
            bail!("--servers: {entry:?} is not host:port (e.g. 127.0.0.1:50051 or envs.default.svc:50051)");
        };
        port.parse::<u16>()
            .with_context(|| format!("--servers: port of {entry:?} must be a number 1..65535"))?;
        if host.parse::<std::net::IpAddr>().is_ok() || host.starts_with('[') {
            out.push(hostport.to_string());
            continue;
        }
        let mut resolved: Vec<String> = hostport
            .to_socket_addrs()
            .with_context(|| format!("--servers: cannot resolve {host:?}"))?
            .map(|a| a.to_string())
            .collect();
        resolved.sort();
        resolved.dedup();
        if resolved.is_empty() {
            bail!("--servers: {host:?} resolves to no address");
        }
        out.extend(resolved);
    }
    if out.is_empty() {
        bail!("--servers: give at least one host:port");
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolves_lists_and_names() {
        let v = resolve_servers("127.0.0.1:5000, 127.0.0.1:5001").unwrap();
        assert_eq!(v, vec!["127.0.0.1:5000", "127.0.0.1:5001"]);
        let v = resolve_servers("localhost:5000").unwrap();
        assert!(v.iter().all(|a| a.ends_with(":5000")), "{v:?}");
        assert!(!v.is_empty());
        assert!(resolve_servers("nohostport").is_err());
        assert!(resolve_servers("127.0.0.1:notaport").is_err());
        assert!(resolve_servers("").is_err());
    }
}
