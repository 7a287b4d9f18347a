//! Many env servers, one agent. Each server holds one session of K envs, driven by its own task:
//! a step request stays in flight while the learner updates, a dead server drops out (its
//! partial episodes are discarded by the caller) and is reconnected with backoff. Steps go over
//! one `StepStream` per session, opened with it (each request is written the moment the learner
//! hands over its actions, several may be in flight, replies come back in order); the stream's
//! end for any reason, or a reply later than the call timeout, is a down server. A server that
//! refuses the stream (UNIMPLEMENTED) is stepped with unary `Step` calls instead, as is every
//! server with `StepRpc::Unary`.
use crate::frames::FrameStacks;
use crate::packed::Layout;
use anyhow::{anyhow, bail, Context, Result};
use cp3er_proto::env_service_client::EnvServiceClient;
use cp3er_proto::{
    CloseSessionRequest, DType, ObservationKind, OpenSessionRequest, OpenSessionResponse,
    RenderQuality, ResetRequest, StepRequest, StepResponse, TensorSpec, Timestep, TimestepBatch,
};
use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::{mpsc, oneshot, Notify};
use tonic::transport::{Channel, Endpoint};
use tonic::Code;

/// The largest message we accept: 64 envs of 9x84x84 are already 4 MB, tonic's default limit.
const MAX_MESSAGE_BYTES: usize = 256 * 1024 * 1024;

/// The action spec of a session, when CP3ER / DrQ-v2 can act in it: float32 (continuous)
/// actions, which their policies (tanh, then scaled to the bounds) produce. A task with integer
/// actions (Discrete / MultiDiscrete, DTYPE_INT64) or another dtype is refused with an error
/// naming the task, the dtype and what is needed.
pub fn continuous_action_spec(session: &OpenSessionResponse) -> Result<TensorSpec> {
    let task = session
        .task
        .as_ref()
        .map(|t| t.name.as_str())
        .unwrap_or("<unnamed task>");
    let Some(spec) = session.action_spec.clone() else {
        bail!("task {task}: the server sent no action spec (OpenSessionResponse.action_spec)");
    };
    let shape = format!("{:?}", spec.shape);
    match DType::try_from(spec.dtype) {
        Ok(DType::DtypeFloat32) => {}
        Ok(DType::DtypeInt64) => {
            // Bounds are integers in doubles; shown as integers (a bad value shows as-is).
            let ints = |b: &[f64]| -> Vec<String> {
                b.iter()
                    .map(|x| {
                        if x.fract() == 0.0 && x.abs() < 1e15 {
                            format!("{}", *x as i64)
                        } else {
                            format!("{x}")
                        }
                    })
                    .collect()
            };
            let (lo, hi) = (ints(&spec.minimum), ints(&spec.maximum));
            let kind = if spec.shape.is_empty() {
                let lo0 = spec.minimum.first().copied().unwrap_or(0.0);
                let hi0 = spec.maximum.first().copied().unwrap_or(0.0);
                format!(
                    "Discrete({}): a scalar in [{}, {}]",
                    hi0 - lo0 + 1.0,
                    lo.join(", "),
                    hi.join(", ")
                )
            } else {
                format!(
                    "MultiDiscrete: shape {shape}, element bounds [{}] to [{}]",
                    lo.join(", "),
                    hi.join(", ")
                )
            };
            bail!(
                "task {task} has integer actions (action spec dtype DTYPE_INT64, {kind}); \
                 CP3ER and DrQ-v2 need continuous actions (dtype DTYPE_FLOAT32, a Box action \
                 space): pick a task such as dmc/cheetah_run, metaworld/hammer-v3 or \
                 gym/Hopper-v5"
            );
        }
        Ok(other) => bail!(
            "task {task}: the action spec has dtype {}; CP3ER and DrQ-v2 need continuous \
             actions (DTYPE_FLOAT32)",
            other.as_str_name()
        ),
        Err(_) => bail!(
            "task {task}: the action spec has dtype {} (unknown to this cp3er; a newer \
             server?); CP3ER and DrQ-v2 need continuous actions (DTYPE_FLOAT32)",
            spec.dtype
        ),
    }
    Ok(spec)
}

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
    /// Ask for the newest frame only per observation; the connection rebuilds the stacks, so
    /// callers see whole stacks either way (see `FrameStacks`).
    pub newest_frame_only: bool,
    /// Ask for packed timesteps (one `TimestepBatch` per reply); the connection unpacks them,
    /// so callers see the same `Timestep`s either way (see `packed::Layout`).
    pub packed_timesteps: bool,
    /// How the server draws MuJoCo frames.
    pub render_quality: crate::RenderChoice,
}

/// Which RPC the fleet steps its sessions with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum StepRpc {
    /// One `StepStream` per session: no per-call setup, requests pipelined (unary `Step` for a
    /// server that refuses the stream).
    #[default]
    Stream,
    /// One unary `Step` call per agent step.
    Unary,
}

/// Deadlines, keepalive, backoff and credentials of every connection.
#[derive(Clone, Debug)]
pub struct ClientOptions {
    /// Deadline of one Reset or Step call; on a `StepStream`, the longest wait for the reply to
    /// the oldest request in flight (a stream that stalls longer is a down server).
    pub call_timeout: Duration,
    /// `StepStream` (default) or unary `Step`.
    pub step_rpc: StepRpc,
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
            step_rpc: StepRpc::Stream,
            open_timeout: Duration::from_secs(120),
            max_backoff: Duration::from_secs(10),
            token: None,
            tls_ca: None,
            tls_domain: None,
        }
    }
}

/// A connection to one server, with the deadline and token added to every call. Its calls
/// return whole frame stacks, rebuilt here for the newest-frame sessions it opened.
#[derive(Clone)]
pub struct Connection {
    client: EnvServiceClient<Channel>,
    opts: ClientOptions,
    stacks: HashMap<String, FrameStacks>,
    /// The layouts of the packed sessions it opened.
    packed: HashMap<String, Layout>,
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
            stacks: HashMap::new(),
            packed: HashMap::new(),
        })
    }

    fn request<T>(&self, msg: T, timeout: Duration) -> tonic::Request<T> {
        let mut req = self.request_no_deadline(msg);
        req.set_timeout(timeout);
        req
    }

    /// A request with the token and no deadline (a stream lives as long as its session; each
    /// of its replies is timed by the caller).
    fn request_no_deadline<T>(&self, msg: T) -> tonic::Request<T> {
        let mut req = tonic::Request::new(msg);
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
            newest_frame_only: o.newest_frame_only,
            packed_timesteps: o.packed_timesteps,
            render_quality: match o.render_quality {
                crate::RenderChoice::Suite => RenderQuality::Suite,
                crate::RenderChoice::Fast => RenderQuality::Fast,
            } as i32,
        };
        let req = self.request(msg, self.opts.open_timeout);
        let session = self.client.open_session(req).await?.into_inner();
        if let Some(s) = FrameStacks::of(&session) {
            self.stacks.insert(session.session_id.clone(), s);
        }
        if let Some(l) = Layout::of(&session) {
            self.packed.insert(session.session_id.clone(), l);
        }
        Ok(session)
    }

    /// The timesteps of a Step or Reset reply of `session`: `batch` unpacked for a packed
    /// session, else `timesteps`, with whole stacks; a reply that breaks the rules is INTERNAL.
    pub(crate) fn timesteps(
        &mut self,
        session: &str,
        timesteps: Vec<Timestep>,
        batch: Option<TimestepBatch>,
    ) -> Result<Vec<Timestep>, tonic::Status> {
        let timesteps = match self.packed.get(session) {
            None => timesteps,
            Some(l) => {
                let b = batch.ok_or_else(|| {
                    tonic::Status::internal("a packed session's reply has no TimestepBatch")
                })?;
                l.unpack(b).map_err(tonic::Status::internal)?
            }
        };
        self.stacked(session, timesteps)
    }

    /// `timesteps` of `session` with whole stacks; a reply that breaks the rule is INTERNAL.
    fn stacked(
        &mut self,
        session: &str,
        mut timesteps: Vec<Timestep>,
    ) -> Result<Vec<Timestep>, tonic::Status> {
        if let Some(s) = self.stacks.get_mut(session) {
            for t in &mut timesteps {
                s.take(t).map_err(tonic::Status::internal)?;
            }
        }
        Ok(timesteps)
    }

    pub async fn reset(&mut self, session: &str) -> Result<Vec<Timestep>, tonic::Status> {
        let msg = ResetRequest {
            session_id: session.to_string(),
            env_ids: vec![],
            seeds: vec![],
        };
        let req = self.request(msg, self.opts.call_timeout);
        let r = self.client.reset(req).await?.into_inner();
        self.timesteps(session, r.timesteps, r.batch)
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
            // Integer actions are refused before any step (see `continuous_action_spec`).
            int_actions: Vec::new(),
        };
        let req = self.request(msg, self.opts.call_timeout);
        let r = self.client.step(req).await?.into_inner();
        self.timesteps(session, r.timesteps, r.batch)
    }

    /// Opens a `StepStream` (the call starts at once, with no deadline: the caller times each
    /// reply): requests sent on the returned stream are written at once, its replies (in
    /// request order) and its end (a status, or None) arrive on its receiver. A server may send
    /// its headers only with its first reply, so a refusal may come then.
    pub fn step_stream(&self) -> StepStream {
        let (req_tx, req_rx) = mpsc::unbounded_channel::<StepRequest>();
        let (resp_tx, replies) = mpsc::unbounded_channel();
        let mut client = self.client.clone();
        let req =
            self.request_no_deadline(tokio_stream::wrappers::UnboundedReceiverStream::new(req_rx));
        let task = tokio::spawn(async move {
            let mut inbound = match client.step_stream(req).await {
                Ok(r) => r.into_inner(),
                Err(s) => {
                    let _ = resp_tx.send(Err(s));
                    return;
                }
            };
            loop {
                match inbound.message().await {
                    Ok(Some(m)) => {
                        if resp_tx.send(Ok(m)).is_err() {
                            return;
                        }
                    }
                    Ok(None) => return,
                    Err(s) => {
                        let _ = resp_tx.send(Err(s));
                        return;
                    }
                }
            }
        });
        StepStream {
            requests: req_tx,
            replies,
            task,
        }
    }

    pub async fn close(&mut self, session: &str) -> Result<(), tonic::Status> {
        let msg = CloseSessionRequest {
            session_id: session.to_string(),
        };
        self.stacks.remove(session);
        self.packed.remove(session);
        let req = self.request(msg, Duration::from_secs(5));
        self.client.close_session(req).await.map(|_| ())
    }
}

/// One open `StepStream` (see `Connection::step_stream`). Dropping it cancels the RPC.
pub struct StepStream {
    requests: mpsc::UnboundedSender<StepRequest>,
    /// Replies in request order; a status ends the stream; None: the stream ended.
    replies: mpsc::UnboundedReceiver<Result<StepResponse, tonic::Status>>,
    task: tokio::task::JoinHandle<()>,
}

impl StepStream {
    /// Writes one request; false when the stream has already ended.
    pub fn send(&self, session: &str, actions: Vec<f32>) -> bool {
        let msg = StepRequest {
            session_id: session.to_string(),
            env_ids: vec![],
            actions,
            int_actions: Vec::new(),
        };
        self.requests.send(msg).is_ok()
    }

    /// The next reply; None once the stream has ended.
    pub async fn reply(&mut self) -> Option<Result<StepResponse, tonic::Status>> {
        self.replies.recv().await
    }

    /// Ends the stream cleanly: half-closes it (no more requests) and waits, at most `within`,
    /// for the server to answer the requests in flight and end it. A server keeps the sessions
    /// of a stream ended this way open (a cancelled stream's are closed), for `CloseSession`.
    pub async fn finish(mut self, within: Duration) {
        let (closed, _) = mpsc::unbounded_channel();
        drop(std::mem::replace(&mut self.requests, closed));
        let _ = tokio::time::timeout(within, async {
            while self.replies.recv().await.is_some() {}
        })
        .await;
    }
}

impl Drop for StepStream {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl Connection {
    /// Resets every env of `session`, env i with `seeds[i]` (a seeded reset restarts the env's
    /// seed stream, so later episodes follow from it).
    pub async fn reset_seeded(
        &mut self,
        session: &str,
        seeds: Vec<u64>,
    ) -> Result<Vec<Timestep>, tonic::Status> {
        let msg = ResetRequest {
            session_id: session.to_string(),
            env_ids: vec![],
            seeds,
        };
        let req = self.request(msg, self.opts.call_timeout);
        let r = self.client.reset(req).await?.into_inner();
        self.timesteps(session, r.timesteps, r.batch)
    }
}

/// splitmix64's output function of `z + golden gamma`: a bijection of u64 whose outputs for
/// nearby inputs share no structure.
pub fn splitmix64(z: u64) -> u64 {
    let mut z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A seed from a sequence of numbers (order matters): each part is mixed into the state with
/// splitmix64, so seeds of (s, ...) and (s + 1, ...) are unrelated.
pub fn hash_seed(parts: &[u64]) -> u64 {
    parts
        .iter()
        .fold(0x6370_3365_725f_7365, |h, &p| splitmix64(h ^ splitmix64(p)))
}

/// The seed of the session a server's `generation`-th (re)connection opens. `epoch` tells runs
/// of one seed apart: a resumed run passes the frame it resumes from, so it draws new episodes.
pub fn session_seed(run_seed: u64, server: u64, generation: u64, epoch: u64) -> u64 {
    hash_seed(&[run_seed, server, generation, epoch])
}

/// The seed of env `env` of a session seeded `session_seed` (sent with the session's first Reset,
/// so the fleet, not the server's own per-env hash, decides every env's stream).
pub fn env_seed(session_seed: u64, env: u64) -> u64 {
    hash_seed(&[session_seed, env])
}

/// Looks up a `host:port` name: the `ip:port` addresses it names now (e.g. the ready pods of a
/// Kubernetes headless service). Called again on every reconnection and every
/// `FleetOptions::refresh`; tests inject their own.
pub type Resolver = Arc<dyn Fn(&str) -> std::io::Result<Vec<String>> + Send + Sync>;

/// The system's resolver (getaddrinfo), addresses sorted and deduplicated.
pub fn system_resolver() -> Resolver {
    Arc::new(|hostport: &str| {
        use std::net::ToSocketAddrs;
        let mut v: Vec<String> = hostport.to_socket_addrs()?.map(|a| a.to_string()).collect();
        v.sort();
        v.dedup();
        Ok(v)
    })
}

/// One entry of `--servers`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ServerEntry {
    /// An IP address and port: one server, for the whole run.
    Addr(String),
    /// A host name and port: one server per address it resolves to, followed as that changes.
    Name(String),
}

/// Parses `--servers` (comma-separated `host:port`, optionally `dns:///host:port`).
pub fn parse_servers(list: &str) -> Result<Vec<ServerEntry>> {
    let mut out = Vec::new();
    for entry in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let hostport = entry.strip_prefix("dns:///").unwrap_or(entry);
        let Some((host, port)) = hostport.rsplit_once(':') else {
            bail!("--servers: {entry:?} is not host:port (e.g. 127.0.0.1:50051 or envs.default.svc:50051)");
        };
        port.parse::<u16>()
            .with_context(|| format!("--servers: port of {entry:?} must be a number 1..65535"))?;
        if host.is_empty() {
            bail!("--servers: {entry:?} has no host (e.g. 127.0.0.1:50051)");
        }
        if host.parse::<std::net::IpAddr>().is_ok() || host.starts_with('[') {
            out.push(ServerEntry::Addr(hostport.to_string()));
        } else {
            out.push(ServerEntry::Name(hostport.to_string()));
        }
    }
    if out.is_empty() {
        bail!("--servers: give at least one host:port");
    }
    Ok(out)
}

/// How the fleet follows its servers.
#[derive(Clone, Debug)]
pub struct FleetOptions {
    /// How often `--servers` names are resolved again. A server's failure also triggers a
    /// resolution (at most one per second), so a restarted pod's new address is found at once.
    pub refresh: Duration,
    /// Mixed into every session seed (see `session_seed`): the caller passes the frame count it
    /// starts from, so a resumed run does not replay the first run's episodes.
    pub epoch: u64,
}

impl Default for FleetOptions {
    fn default() -> Self {
        FleetOptions {
            refresh: Duration::from_secs(30),
            epoch: 0,
        }
    }
}

/// What a server's task reports to the learner. The events of one server arrive in order:
/// `Added` (only for servers found after start), then any number of `Ready`, `Stepped` and
/// `Down`, then at most one `Removed`, after which nothing more comes from it.
#[derive(Debug)]
pub enum Event {
    /// The session is open and reset: the first timestep of each of its envs.
    Ready {
        server: usize,
        session: Box<OpenSessionResponse>,
        first: Vec<Timestep>,
    },
    /// The reply to the oldest unanswered `Fleet::step` of this server (replies come in the
    /// order of the steps).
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
    /// A `--servers` name now resolves to a new address: a new server with index `server`,
    /// which is always the number of servers so far (initial ones included; indices are never
    /// reused). A `Ready` follows once its session is open.
    Added { server: usize, addr: String },
    /// The address of `server` left its name's resolution (the pod is gone or was replaced): its
    /// in-flight step, if any, is dropped, its session closed (best effort), and it sends
    /// nothing more. `Fleet::step` on it does nothing.
    Removed { server: usize, addr: String },
}

enum Command {
    Step(Vec<f32>),
    Close,
}

/// What the fleet's tasks share with the learner's thread.
#[derive(Default)]
struct Shared {
    /// `host:port` of each server, index = server id; only grows.
    addrs: Mutex<Vec<String>>,
    commands: Mutex<Vec<mpsc::UnboundedSender<Command>>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Starts server tasks (the initial ones and those the supervisor adds).
#[derive(Clone)]
struct Spawner {
    session: SessionOptions,
    client: ClientOptions,
    epoch: u64,
    events: mpsc::UnboundedSender<Event>,
    shared: Arc<Shared>,
    resolve_now: Arc<Notify>,
    /// Held by every server task: `Fleet::close` waits until all are dropped.
    alive: mpsc::Sender<()>,
}

impl Spawner {
    /// Registers a server, announces it (`Added`, when `announce`) and starts its task; returns
    /// its index and the sender that removes it.
    fn spawn(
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
struct Member {
    entry: usize,
    addr: String,
    stop: Option<oneshot::Sender<()>>,
}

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

/// Resolves the names of `--servers` again every `refresh` and whenever a server fails, adding a
/// server for each new address and removing those whose address is gone. A failed or empty
/// resolution keeps the servers it has (a DNS hiccup must not empty the fleet).
async fn supervise(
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
            let (r, hp) = (resolver.clone(), hostport.clone());
            let lookup = tokio::task::spawn_blocking(move || r(&hp));
            let found = match tokio::time::timeout(Duration::from_secs(10), lookup).await {
                Ok(Ok(Ok(v))) if !v.is_empty() => v,
                Ok(Ok(Ok(_))) => {
                    tracing::warn!("{hostport}: resolves to no address now; keeping its servers");
                    continue;
                }
                Ok(Ok(Err(e))) => {
                    tracing::warn!("{hostport}: cannot resolve ({e}); keeping its servers");
                    continue;
                }
                Ok(Err(e)) => {
                    tracing::warn!("{hostport}: resolver failed ({e}); keeping its servers");
                    continue;
                }
                Err(_) => {
                    tracing::warn!("{hostport}: no answer within 10 s; keeping its servers");
                    continue;
                }
            };
            for m in members.iter_mut().filter(|m| m.entry == i) {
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
                    .any(|m| m.entry == i && m.stop.is_some() && m.addr == addr);
                if !present {
                    tracing::info!("{hostport}: new address {addr}; adding it");
                    let (_, stop) = spawner.spawn(&rt, addr.clone(), true);
                    members.push(Member {
                        entry: i,
                        addr,
                        stop: Some(stop),
                    });
                }
            }
        }
    }
}

/// One server's task: connect, close the sessions of earlier connections it could not close,
/// open, reset, then step on command; on failure report Down, ask for the names to be resolved
/// again and reconnect with exponential backoff (a step is never retried: it may have run).
struct ServerTask {
    server: usize,
    addr: String,
    opts: SessionOptions,
    copts: ClientOptions,
    epoch: u64,
    events: mpsc::UnboundedSender<Event>,
    resolve_now: Arc<Notify>,
    _alive: mpsc::Sender<()>,
}

type Opened = (Connection, OpenSessionResponse, Vec<Timestep>);

impl ServerTask {
    fn removed(&self) {
        let _ = self.events.send(Event::Removed {
            server: self.server,
            addr: self.addr.clone(),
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

    async fn run(
        self,
        mut commands: mpsc::UnboundedReceiver<Command>,
        mut stop: oneshot::Receiver<()>,
    ) {
        let server = self.server;
        let mut backoff = Duration::from_millis(250);
        let mut down_reported = false;
        let mut orphans: Vec<String> = Vec::new();
        // Set once the server answers StepStream with UNIMPLEMENTED: unary Step from then on.
        let mut stream_refused = false;
        for generation in 0u64.. {
            // Each (re)opened session gets its own seed, so a reconnect does not replay episodes.
            let seed = session_seed(self.opts.seed, server as u64, generation, self.epoch);
            let opened = tokio::select! {
                r = self.open(seed, std::mem::take(&mut orphans)) => Some(r),
                _ = &mut stop => None,
            };
            let Some((opened, left)) = opened else {
                self.removed();
                return;
            };
            orphans = left;
            let (mut conn, session, first) = match opened {
                Ok(v) => v,
                Err(e) => {
                    if !down_reported || e.fatal {
                        let _ = self.events.send(Event::Down {
                            server,
                            error: e.message,
                            fatal: e.fatal,
                        });
                        down_reported = true;
                    }
                    if e.fatal {
                        return;
                    }
                    self.resolve_now.notify_one();
                    // Keep draining commands while down so none piles up.
                    while let Ok(c) = commands.try_recv() {
                        if matches!(c, Command::Close) {
                            return;
                        }
                    }
                    tokio::select! {
                        _ = tokio::time::sleep(backoff) => {}
                        _ = &mut stop => {
                            self.removed();
                            return;
                        }
                    }
                    backoff = (backoff * 2).min(self.copts.max_backoff);
                    continue;
                }
            };
            backoff = Duration::from_millis(250);
            let sid = session.session_id.clone();
            while let Ok(c) = commands.try_recv() {
                if matches!(c, Command::Close) {
                    let _ = conn.close(&sid).await;
                    return;
                }
            }
            if self
                .events
                .send(Event::Ready {
                    server,
                    session: Box::new(session),
                    first,
                })
                .is_err()
            {
                let _ = conn.close(&sid).await;
                return;
            }
            match self
                .serve(
                    &mut conn,
                    &sid,
                    &mut commands,
                    &mut stop,
                    &mut stream_refused,
                )
                .await
            {
                Served::Closed => {
                    let _ = tokio::time::timeout(Duration::from_secs(5), conn.close(&sid)).await;
                    return;
                }
                Served::Removed => {
                    let _ = tokio::time::timeout(Duration::from_secs(2), conn.close(&sid)).await;
                    self.removed();
                    return;
                }
                Served::Lost(e) => {
                    let _ = self.events.send(Event::Down {
                        server,
                        error: e.message,
                        fatal: e.fatal,
                    });
                    // Reported: the reconnection attempts stay quiet until it is back.
                    down_reported = true;
                    if e.fatal {
                        let _ =
                            tokio::time::timeout(Duration::from_secs(2), conn.close(&sid)).await;
                        return;
                    }
                    // The session may still live on the server (a lost reply, a deadline):
                    // the next connection closes it.
                    orphans.push(sid);
                    self.resolve_now.notify_one();
                }
            }
        }
    }

    /// Sends the reply to one step to the learner; false when the learner is gone.
    fn stepped(&self, timesteps: Vec<Timestep>) -> bool {
        let server = self.server;
        self.events
            .send(Event::Stepped { server, timesteps })
            .is_ok()
    }

    /// Steps session `sid` on command until the fleet closes, the server is removed or a step
    /// fails. Over `StepStream` (unless `StepRpc::Unary` or the server refused the stream, then
    /// unary `Step`): the stream is opened as soon as the session is ready, each command's
    /// request is written on it at once, however many are in flight, and the oldest request in
    /// flight must be answered within the call timeout of the last sign of progress (its send
    /// or the previous reply). The stream is meant to live as long as the session: its end for
    /// any reason (a status, the server ending it while draining, a lost connection), with or
    /// without steps in flight, is a lost server.
    async fn serve(
        &self,
        conn: &mut Connection,
        sid: &str,
        commands: &mut mpsc::UnboundedReceiver<Command>,
        stop: &mut oneshot::Receiver<()>,
        stream_refused: &mut bool,
    ) -> Served {
        let timeout = self.copts.call_timeout;
        let lost = |message: String| {
            Served::Lost(CallError {
                message: format!("{}: {message}", self.addr),
                fatal: false,
            })
        };
        let wants_stream = self.copts.step_rpc == StepRpc::Stream && !*stream_refused;
        let mut stream: Option<StepStream> = wants_stream.then(|| conn.step_stream());
        // Whether the stream has answered a request (a refusal comes before any answer).
        let mut answered = false;
        // Requests written on the stream and not answered yet: since when the oldest has been
        // waited for, and each one's actions (sent again over unary `Step` if the server
        // refuses the stream: none of them ran).
        let mut pending: VecDeque<(tokio::time::Instant, Vec<f32>)> = VecDeque::new();
        // Unary steps owed to the server (its refusal of the stream left them unanswered).
        let mut unary_queue: VecDeque<Vec<f32>> = VecDeque::new();
        loop {
            let Some(s) = stream.as_mut() else {
                // Unary `Step`: one call at a time, each with the call timeout.
                let actions = match unary_queue.pop_front() {
                    Some(a) => a,
                    None => {
                        let command = tokio::select! {
                            c = commands.recv() => c,
                            _ = &mut *stop => return Served::Removed,
                        };
                        match command {
                            Some(Command::Step(a)) => a,
                            Some(Command::Close) | None => return Served::Closed,
                        }
                    }
                };
                let reply = tokio::select! {
                    r = conn.step(sid, vec![], actions) => r,
                    _ = &mut *stop => return Served::Removed,
                };
                match reply {
                    Ok(timesteps) => {
                        if !self.stepped(timesteps) {
                            return Served::Closed;
                        }
                    }
                    Err(s) => return Served::Lost(CallError::status(&self.addr, "Step", s)),
                }
                continue;
            };
            let deadline = pending.front().map(|(t, _)| *t + timeout);
            tokio::select! {
                c = commands.recv() => match c {
                    Some(Command::Step(actions)) => {
                        // A stream that has ended refuses it: its end (the next reply) says
                        // why, and the step counts as lost with it.
                        let _ = s.send(sid, actions.clone());
                        pending.push_back((tokio::time::Instant::now(), actions));
                    }
                    Some(Command::Close) | None => {
                        if let Some(s) = stream.take() {
                            s.finish(Duration::from_secs(2)).await;
                        }
                        return Served::Closed;
                    }
                },
                r = s.reply() => match r {
                    Some(Ok(resp)) => {
                        answered = true;
                        if pending.pop_front().is_none() {
                            return lost("StepStream sent a reply to no request".into());
                        }
                        // The next request's wait starts now at the latest (it may have
                        // queued behind this one on the server).
                        if let Some(front) = pending.front_mut() {
                            front.0 = front.0.max(tokio::time::Instant::now());
                        }
                        // Whole stacks, rebuilt in reply order (newest-frame sessions).
                        let timesteps = match conn.timesteps(sid, resp.timesteps, resp.batch) {
                            Ok(t) => t,
                            Err(st) => {
                                return Served::Lost(CallError::status(&self.addr, "StepStream", st))
                            }
                        };
                        if !self.stepped(timesteps) {
                            return Served::Closed;
                        }
                    }
                    Some(Err(st)) if st.code() == Code::Unimplemented && !answered => {
                        // An older server or a proxy without the stream: no request of it ran.
                        tracing::warn!(
                            server = %self.addr,
                            "the server refuses StepStream ({}); stepping with unary Step",
                            st.message()
                        );
                        *stream_refused = true;
                        stream = None;
                        unary_queue.extend(pending.drain(..).map(|(_, a)| a));
                    }
                    Some(Err(st)) => {
                        return Served::Lost(CallError::status(&self.addr, "StepStream", st))
                    }
                    None => {
                        // Ended with status OK, which this client never asks for (it does not
                        // half-close while the session lives): the server is draining (SIGTERM)
                        // or the stream was lost. The session may be gone: a down server.
                        return lost(format!(
                            "StepStream ended by the server (draining or restarted?) with {} \
                             steps unanswered",
                            pending.len()
                        ));
                    }
                },
                _ = sleep_until_opt(deadline) => {
                    return lost(format!(
                        "StepStream: Timeout: no reply within {timeout:?} (a stalled stream; {} \
                         steps in flight)",
                        pending.len()
                    ));
                }
                _ = &mut *stop => {
                    if let Some(s) = stream.take() {
                        s.finish(Duration::from_secs(1)).await;
                    }
                    return Served::Removed;
                }
            }
        }
    }
}

/// How a session's stepping ended.
enum Served {
    /// The fleet closed (or its learner is gone): close the session and end.
    Closed,
    /// The server left its name's resolution: close the session, report Removed and end.
    Removed,
    /// A step failed or timed out: the server is down.
    Lost(CallError),
}

/// Sleeps until `deadline`, forever when there is none.
async fn sleep_until_opt(deadline: Option<tokio::time::Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}

/// Expands `--servers`: each entry is `host:port`; a host name that resolves to several
/// addresses (a Kubernetes headless service) becomes one server per address.
pub fn resolve_servers(list: &str) -> Result<Vec<String>> {
    let resolver = system_resolver();
    let mut out = Vec::new();
    for entry in parse_servers(list)? {
        match entry {
            ServerEntry::Addr(a) => out.push(a),
            ServerEntry::Name(hp) => {
                let v =
                    resolver(&hp).with_context(|| format!("--servers: cannot resolve {hp:?}"))?;
                if v.is_empty() {
                    bail!("--servers: {hp:?} resolves to no address");
                }
                out.extend(v);
            }
        }
    }
    Ok(out)
}

/// Test helpers shared with the training loop's tests.
#[cfg(test)]
pub(crate) mod test_proxy {
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::Arc;
    use std::time::Duration;

    /// A TCP proxy that holds every byte from the server for `delay` before passing it on
    /// (pipelined: a link with that latency, not one message at a time), and counts them.
    pub(crate) struct DelayProxy {
        pub addr: String,
        /// Bytes the server sent through this proxy so far.
        pub from_server: Arc<AtomicU64>,
    }

    impl DelayProxy {
        pub(crate) fn start(
            rt: &tokio::runtime::Runtime,
            upstream: String,
            delay: Duration,
        ) -> Self {
            let listener = rt
                .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
                .unwrap();
            let addr = listener.local_addr().unwrap().to_string();
            let from_server = Arc::new(AtomicU64::new(0));
            let counter = from_server.clone();
            rt.spawn(async move {
                use tokio::io::{AsyncReadExt, AsyncWriteExt};
                while let Ok((client, _)) = listener.accept().await {
                    let Ok(server) = tokio::net::TcpStream::connect(&upstream).await else {
                        continue;
                    };
                    let _ = client.set_nodelay(true);
                    let _ = server.set_nodelay(true);
                    let (mut cr, mut cw) = client.into_split();
                    let (mut sr, mut sw) = server.into_split();
                    tokio::spawn(async move {
                        let _ = tokio::io::copy(&mut cr, &mut sw).await;
                    });
                    let (tx, mut rx) =
                        tokio::sync::mpsc::unbounded_channel::<(tokio::time::Instant, Vec<u8>)>();
                    let counter = counter.clone();
                    tokio::spawn(async move {
                        let mut buf = vec![0u8; 1 << 16];
                        loop {
                            let n = match sr.read(&mut buf).await {
                                Ok(0) | Err(_) => return,
                                Ok(n) => n,
                            };
                            counter.fetch_add(n as u64, Ordering::SeqCst);
                            let due = tokio::time::Instant::now() + delay;
                            if tx.send((due, buf[..n].to_vec())).is_err() {
                                return;
                            }
                        }
                    });
                    tokio::spawn(async move {
                        while let Some((due, bytes)) = rx.recv().await {
                            tokio::time::sleep_until(due).await;
                            if cw.write_all(&bytes).await.is_err() {
                                return;
                            }
                        }
                    });
                }
            });
            DelayProxy { addr, from_server }
        }

        pub(crate) fn bytes(&self) -> u64 {
            self.from_server.load(Ordering::SeqCst)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::local::LocalServer;
    use std::collections::HashSet;
    use std::time::Instant;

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
        assert_eq!(
            parse_servers("dns:///envs.svc:50051,[::1]:7,10.0.0.1:8").unwrap(),
            vec![
                ServerEntry::Name("envs.svc:50051".into()),
                ServerEntry::Addr("[::1]:7".into()),
                ServerEntry::Addr("10.0.0.1:8".into()),
            ]
        );
        assert!(parse_servers(":5000").is_err());
    }

    #[test]
    fn nearby_run_seeds_share_no_session_or_env_seed() {
        // Consecutive --seed values, 16 servers, 16 reconnections each, 8 envs per session:
        // every session seed and every env seed is distinct (with the old `seed + server *
        // 10007 + generation * 1000003` and the hashed per-env seeds, seeds 1 and 2 overlapped
        // at once).
        let mut sessions = HashSet::new();
        let mut envs = HashSet::new();
        let mut n = 0;
        for run_seed in 0..64u64 {
            for server in 0..16 {
                for generation in 0..16 {
                    let s = session_seed(run_seed, server, generation, 0);
                    assert!(sessions.insert(s), "session seed repeated");
                    for env in 0..8 {
                        envs.insert(env_seed(s, env));
                        n += 1;
                    }
                }
            }
        }
        assert_eq!(envs.len(), n, "an env seed repeated");
        // A resumed run (another epoch) draws seeds the first run never used.
        for run_seed in 0..64u64 {
            for server in 0..16 {
                for generation in 0..16 {
                    let s = session_seed(run_seed, server, generation, 25_000);
                    assert!(
                        !sessions.contains(&s),
                        "a resumed run replays a session seed"
                    );
                }
            }
        }
        // Deterministic: the same inputs give the same seed (reproducible runs).
        assert_eq!(session_seed(1, 2, 3, 4), session_seed(1, 2, 3, 4));
        assert_ne!(session_seed(1, 2, 3, 4), session_seed(1, 3, 2, 4));
    }

    fn session_with_action(task: &str, spec: Option<TensorSpec>) -> OpenSessionResponse {
        OpenSessionResponse {
            action_spec: spec,
            task: Some(cp3er_proto::TaskInfo {
                name: task.into(),
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    #[test]
    fn integer_actions_are_refused_by_name() {
        let discrete = TensorSpec {
            name: "action".into(),
            shape: vec![],
            dtype: DType::DtypeInt64 as i32,
            minimum: vec![0.0],
            maximum: vec![1.0],
        };
        let e = continuous_action_spec(&session_with_action("gym/CartPole-v1", Some(discrete)))
            .unwrap_err()
            .to_string();
        for needle in [
            "gym/CartPole-v1",
            "DTYPE_INT64",
            "Discrete(2): a scalar in [0, 1]",
            "CP3ER and DrQ-v2 need continuous actions",
        ] {
            assert!(e.contains(needle), "{needle:?} not in {e:?}");
        }
        let multi = TensorSpec {
            shape: vec![2],
            dtype: DType::DtypeInt64 as i32,
            minimum: vec![1.0, -2.0],
            maximum: vec![3.0, 1.0],
            ..Default::default()
        };
        let e = continuous_action_spec(&session_with_action("gym/Multi-v0", Some(multi)))
            .unwrap_err()
            .to_string();
        assert!(e.contains("gym/Multi-v0"), "{e}");
        assert!(
            e.contains("MultiDiscrete: shape [2], element bounds [1, -2] to [3, 1]"),
            "{e}"
        );
        // Unknown or missing dtypes and a missing spec are errors too, never a panic.
        for (dtype, needle) in [(99, "dtype 99"), (0, "DTYPE_INVALID"), (1, "DTYPE_UINT8")] {
            let spec = TensorSpec {
                shape: vec![1],
                dtype,
                ..Default::default()
            };
            let e = continuous_action_spec(&session_with_action("t/x", Some(spec)))
                .unwrap_err()
                .to_string();
            assert!(e.contains(needle) && e.contains("t/x"), "{e}");
        }
        let e = continuous_action_spec(&session_with_action("t/y", None))
            .unwrap_err()
            .to_string();
        assert!(e.contains("no action spec"), "{e}");
        let float = TensorSpec {
            shape: vec![6],
            dtype: DType::DtypeFloat32 as i32,
            minimum: vec![-1.0; 6],
            maximum: vec![1.0; 6],
            ..Default::default()
        };
        let ok = continuous_action_spec(&session_with_action("dmc/cheetah_run", Some(float)));
        assert_eq!(ok.map(|s| s.shape).ok(), Some(vec![6]));
    }

    fn session_options() -> SessionOptions {
        SessionOptions {
            task: "dmc/cartpole_swingup".into(),
            num_envs: 2,
            seed: 7,
            frame_stack: 1,
            action_repeat: 2,
            image_size: 84,
            observations: ObservationKind::State,
            newest_frame_only: true,
            packed_timesteps: true,
            render_quality: crate::RenderChoice::Suite,
        }
    }

    /// The one-thread runtime the tests' proxies and relays run on.
    fn test_runtime() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap()
    }

    fn client_options(call_timeout: Duration) -> ClientOptions {
        ClientOptions {
            call_timeout,
            open_timeout: Duration::from_secs(60),
            max_backoff: Duration::from_millis(500),
            ..ClientOptions::default()
        }
    }

    /// Events until one matches `want` (returned with those before it); panics after `secs`.
    fn wait_for(
        fleet: &mut Fleet,
        secs: u64,
        what: &str,
        want: impl Fn(&Event) -> bool,
    ) -> (Event, Vec<Event>) {
        let deadline = Instant::now() + Duration::from_secs(secs);
        let mut before = Vec::new();
        while Instant::now() < deadline {
            if let Some(e) = fleet.next_event(Duration::from_millis(200)) {
                if want(&e) {
                    return (e, before);
                }
                before.push(e);
            }
        }
        panic!("no {what} within {secs} s; events: {before:?}");
    }

    fn ready(server: usize) -> impl Fn(&Event) -> bool {
        move |e| matches!(e, Event::Ready { server: s, .. } if *s == server)
    }

    fn stepped(server: usize) -> impl Fn(&Event) -> bool {
        move |e| matches!(e, Event::Stepped { server: s, timesteps } if *s == server && timesteps.len() == 2)
    }

    /// Opens (and closes) a session on `addr` directly: Ok only if the server has room for it.
    fn open_direct(addr: &str) -> Result<(), String> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let mut c = Connection::connect(addr, &client_options(Duration::from_secs(20)))
                .await
                .map_err(|e| e.message)?;
            let s = c
                .open(&session_options(), 1)
                .await
                .map_err(|s| format!("{:?}: {}", s.code(), s.message()))?;
            c.close(&s.session_id).await.map_err(|s| s.to_string())
        })
    }

    /// `--render-quality` reaches the server: each session echoes the quality it asked for,
    /// and the fast frames of the same seed differ from the suite's.
    #[test]
    fn sessions_are_drawn_with_the_render_quality_they_ask_for() {
        let one = ["--workers".to_string(), "1".to_string()];
        let server = LocalServer::start(&one, Duration::from_secs(120)).unwrap();
        let rt = test_runtime();
        rt.block_on(async {
            let copts = client_options(Duration::from_secs(60));
            let mut c = Connection::connect(&server.addr, &copts).await.unwrap();
            let mut first = vec![];
            for (q, want) in [
                (crate::RenderChoice::Suite, RenderQuality::Suite),
                (crate::RenderChoice::Fast, RenderQuality::Fast),
            ] {
                let o = SessionOptions {
                    task: "dmc/cartpole_balance".into(),
                    num_envs: 1,
                    seed: 3,
                    frame_stack: 3,
                    action_repeat: 2,
                    image_size: 16,
                    observations: ObservationKind::Pixels,
                    newest_frame_only: true,
                    packed_timesteps: true,
                    render_quality: q,
                };
                let s = c.open(&o, 5).await.unwrap();
                assert_eq!(s.render_quality, want as i32);
                let t = c.reset(&s.session_id).await.unwrap();
                first.push(t[0].observation.as_ref().unwrap().pixels.clone());
            }
            assert_eq!(first[0].len(), first[1].len());
            assert_ne!(first[0], first[1]);
        });
    }

    /// A newest-frame session through `Connection` gives the learner, byte for byte, the
    /// stacks of a whole-stack session with the same seed and actions, across an autoreset, on
    /// both the wire's sizes: one frame per observation against the whole stack.
    #[test]
    fn newest_frame_sessions_give_the_stacks_of_whole_stack_sessions() {
        let server = LocalServer::start(&[], Duration::from_secs(120)).unwrap();
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let copts = client_options(Duration::from_secs(60));
            let mut c = Connection::connect(&server.addr, &copts).await.unwrap();
            let mut raw = EnvServiceClient::connect(format!("http://{}", server.addr))
                .await
                .unwrap();
            let o = |newest| SessionOptions {
                task: "dmc/cartpole_balance".into(),
                num_envs: 2,
                seed: 3,
                frame_stack: 3,
                action_repeat: 16, // 63-step episodes
                image_size: 16,
                observations: ObservationKind::Pixels,
                newest_frame_only: newest,
                // (the raw wire below reads `timesteps`)
                packed_timesteps: false,
                render_quality: crate::RenderChoice::Fast, // cheap frames: the test compares two sessions of one quality
            };
            let (whole, newest) = (
                c.open(&o(false), 5).await.unwrap(),
                c.open(&o(true), 5).await.unwrap(),
            );
            assert!(!whole.newest_frame_only && newest.newest_frame_only);
            let pix = |t: &Timestep| t.observation.as_ref().map(|o| o.pixels.clone());
            let rpix = |t: &Timestep| t.reset_observation.as_ref().map(|o| o.pixels.clone());
            let w = c.reset(&whole.session_id).await.unwrap();
            let n = c.reset(&newest.session_id).await.unwrap();
            assert_eq!(
                w.iter().map(pix).collect::<Vec<_>>(),
                n.iter().map(pix).collect::<Vec<_>>()
            );
            let (mut ends, mut wire) = (0, 0usize);
            for i in 0..65 {
                let a = vec![(i as f32 * 0.37).sin(), (i as f32 * 0.71).cos()];
                let w = c.step(&whole.session_id, vec![], a.clone()).await.unwrap();
                // the same step of the newest-frame session as it comes off the wire
                let req = StepRequest {
                    session_id: newest.session_id.clone(),
                    actions: a.clone(),
                    ..Default::default()
                };
                let sent = raw.step(req).await.unwrap().into_inner().timesteps;
                wire = sent
                    .iter()
                    .map(|t| pix(t).map_or(0, |p| p.len()))
                    .max()
                    .unwrap_or(0);
                // ... and the stacks the connection rebuilds from it
                let n = c.stacked(&newest.session_id, sent).unwrap();
                assert_eq!(w.len(), 2);
                for (x, y) in w.iter().zip(&n) {
                    assert_eq!(pix(x), pix(y), "step {i} env {}", x.env_id);
                    assert_eq!(pix(y).map(|p| p.len()), Some(9 * 16 * 16));
                    assert_eq!(rpix(x), rpix(y));
                    ends += usize::from(x.reset_observation.is_some());
                }
            }
            assert_eq!(ends, 2);
            assert_eq!(wire, 3 * 16 * 16, "one frame per env on the wire");
        });
    }

    /// A packed session (`packed_timesteps`, newest-frame) through `Connection` gives the
    /// learner the very `Timestep`s of an unpacked whole-stack session with the same seeds and
    /// actions: pixels, states, rewards, discounts, flags, infos, truncation reasons and reset
    /// observations, across autoresets, a step exception, a render exception and a failed
    /// autoreset (test/faulty), on a server whose sessions are split over 2 worker processes,
    /// with env ids in and out of shard order.
    #[test]
    fn packed_sessions_give_the_timesteps_of_unpacked_sessions() {
        let args = ["--test-tasks", "--workers", "2"].map(String::from);
        let server = LocalServer::start(&args, Duration::from_secs(120)).unwrap();
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let copts = client_options(Duration::from_secs(60));
            let mut c = Connection::connect(&server.addr, &copts).await.unwrap();
            let o = |packed| SessionOptions {
                task: "test/faulty".into(),
                num_envs: 4,
                seed: 3,
                frame_stack: 3,
                action_repeat: 16, // 63-step episodes
                image_size: 16,
                observations: ObservationKind::PixelsAndState,
                newest_frame_only: packed,
                packed_timesteps: packed,
                render_quality: crate::RenderChoice::Fast, // cheap frames: the test compares two sessions of one quality
            };
            let (plain, packed) = (
                c.open(&o(false), 5).await.unwrap(),
                c.open(&o(true), 5).await.unwrap(),
            );
            assert!(!plain.packed_timesteps && packed.packed_timesteps);
            // env 1 raises in step at env step 3, env 2 in render at 16, env 3's autoreset
            // raises after its episode ends at env step 7 (see testtasks.py)
            let base = 7_000_000;
            let seeds = vec![5, base + 103, base + 216, base + 407];
            let w = c
                .reset_seeded(&plain.session_id, seeds.clone())
                .await
                .unwrap();
            let p = c.reset_seeded(&packed.session_id, seeds).await.unwrap();
            assert_eq!(w, p);
            let (mut ends, mut reasons) = (0, std::collections::BTreeSet::new());
            for i in 0..66 {
                let a = (0..4)
                    .map(|e| ((i * 4 + e) as f32 * 0.37).sin())
                    .collect::<Vec<_>>();
                // every 10th step: envs 3, 0 and 1 only, across the two shards out of order
                let (ids, a) = if i % 10 == 5 {
                    (vec![3, 0, 1], a[..3].to_vec())
                } else {
                    (vec![], a)
                };
                let w = c
                    .step(&plain.session_id, ids.clone(), a.clone())
                    .await
                    .unwrap();
                let p = c.step(&packed.session_id, ids.clone(), a).await.unwrap();
                assert_eq!(w, p, "step {i}");
                if !ids.is_empty() {
                    assert_eq!(p.iter().map(|t| t.env_id).collect::<Vec<_>>(), ids);
                }
                for t in &p {
                    ends += usize::from(t.reset_observation.is_some());
                    if let Some(r) = t.truncation_reason.split(':').next() {
                        reasons.insert(r.to_string());
                    }
                }
            }
            assert!(ends >= 6, "{ends} autoresets");
            assert!(
                reasons.contains("error") && reasons.contains("time_limit"),
                "{reasons:?}"
            );
        });
    }

    /// The fleet's stream path rebuilds the stacks too: a newest-frame pixel session (packed)
    /// stepped over `StepStream` gives the learner, byte for byte, what a whole-stack session stepped
    /// over unary `Step` gives (same seeds and actions, across an autoreset).
    #[test]
    fn the_stream_path_gives_whole_stacks_of_newest_frame_sessions() {
        let server = LocalServer::start(&[], Duration::from_secs(120)).unwrap();
        let o = |newest| SessionOptions {
            task: "dmc/cartpole_balance".into(),
            num_envs: 2,
            seed: 3,
            frame_stack: 3,
            action_repeat: 16, // 63-step episodes
            image_size: 16,
            observations: ObservationKind::Pixels,
            newest_frame_only: newest,
            packed_timesteps: newest,
            render_quality: crate::RenderChoice::Fast, // cheap frames: the test compares two sessions of one quality
        };
        let start = |newest, rpc| {
            let copts = ClientOptions {
                step_rpc: rpc,
                ..client_options(Duration::from_secs(60))
            };
            Fleet::start(&server.addr, o(newest), copts, FleetOptions::default()).unwrap()
        };
        let mut fleets = [start(true, StepRpc::Stream), start(false, StepRpc::Unary)];
        let pix = |t: &Timestep| t.observation.as_ref().map(|o| o.pixels.clone());
        let rpix = |t: &Timestep| t.reset_observation.as_ref().map(|o| o.pixels.clone());
        let mut firsts = Vec::new();
        for f in fleets.iter_mut() {
            match wait_for(f, 60, "Ready", ready(0)).0 {
                Event::Ready { session, first, .. } => {
                    firsts.push(first.iter().map(pix).collect::<Vec<_>>());
                    assert_eq!(session.newest_frame_only, firsts.len() == 1);
                    assert_eq!(session.packed_timesteps, firsts.len() == 1);
                }
                e => panic!("{e:?}"),
            }
        }
        assert_eq!(firsts[0], firsts[1]);
        let mut ends = 0;
        for i in 0..65 {
            let a = vec![(i as f32 * 0.37).sin(), (i as f32 * 0.71).cos()];
            let mut got = Vec::new();
            for f in fleets.iter_mut() {
                f.step(0, a.clone());
                match wait_for(f, 30, "Stepped", stepped(0)).0 {
                    Event::Stepped { timesteps, .. } => got.push(timesteps),
                    e => panic!("{e:?}"),
                }
            }
            for (x, y) in got[0].iter().zip(&got[1]) {
                assert_eq!(pix(x), pix(y), "step {i} env {}", x.env_id);
                assert_eq!(pix(x).map(|p| p.len()), Some(9 * 16 * 16));
                assert_eq!(rpix(x), rpix(y));
                ends += usize::from(x.reset_observation.is_some());
            }
        }
        assert_eq!(ends, 2);
        for f in fleets {
            f.close();
        }
    }

    #[test]
    fn a_name_whose_addresses_change_moves_the_fleet_to_the_new_servers() {
        // Two real servers, each with room for one session only: a session the fleet leaves
        // open would block the direct opens below.
        let one = ["--max-sessions".to_string(), "1".to_string()];
        let a = LocalServer::start(&one, Duration::from_secs(120)).unwrap();
        let b = LocalServer::start(&one, Duration::from_secs(120)).unwrap();
        let answer = Arc::new(Mutex::new(vec![a.addr.clone()]));
        let asked = Arc::new(Mutex::new(Vec::<String>::new()));
        let (ans, log) = (answer.clone(), asked.clone());
        let resolver: Resolver = Arc::new(move |hp: &str| {
            lock(&log).push(hp.to_string());
            Ok(lock(&ans).clone())
        });
        let mut fleet = Fleet::start_with_resolver(
            "envs.farm.test:50051",
            session_options(),
            client_options(Duration::from_secs(20)),
            FleetOptions {
                refresh: Duration::from_millis(300),
                epoch: 0,
            },
            resolver,
        )
        .unwrap();
        assert_eq!(fleet.initial_addrs(), vec![a.addr.clone()]);
        assert_eq!(fleet.addr(1), None);
        wait_for(&mut fleet, 60, "Ready of server 0", ready(0));
        fleet.step(0, vec![0.0; 2]);
        wait_for(&mut fleet, 30, "Stepped of server 0", stepped(0));
        assert!(lock(&asked).iter().all(|h| h == "envs.farm.test:50051"));

        // The pod behind the name is replaced: a new address, the old one gone.
        *lock(&answer) = vec![b.addr.clone()];
        let (_, before) = wait_for(&mut fleet, 60, "Ready of server 1", ready(1));
        let added = before
            .iter()
            .position(|e| matches!(e, Event::Added { server: 1, addr } if *addr == b.addr));
        assert!(added.is_some(), "no Added before Ready: {before:?}");
        let removed =
            |e: &Event| matches!(e, Event::Removed { server: 0, addr } if *addr == a.addr);
        if !before.iter().any(removed) {
            wait_for(&mut fleet, 30, "Removed of server 0", removed);
        }
        assert_eq!(fleet.addr(0), Some(a.addr.clone()));
        assert_eq!(fleet.addr(1), Some(b.addr.clone()));
        // Training goes on on the new server; the removed one takes no more steps.
        fleet.step(1, vec![0.5; 2]);
        fleet.step(0, vec![0.5; 2]);
        let (_, before) = wait_for(&mut fleet, 30, "Stepped of server 1", stepped(1));
        assert!(
            before
                .iter()
                .all(|e| !matches!(e, Event::Stepped { server: 0, .. })),
            "{before:?}"
        );
        // The fleet closed its session on the removed server: there is room for one again.
        open_direct(&a.addr).expect("the removed server's session was left open");
        // Both addresses now: the old one comes back as a new server (indices are not reused).
        *lock(&answer) = vec![a.addr.clone(), b.addr.clone()];
        let (_, before) = wait_for(&mut fleet, 60, "Ready of server 2", ready(2));
        assert!(
            before
                .iter()
                .any(|e| matches!(e, Event::Added { server: 2, addr } if *addr == a.addr)),
            "{before:?}"
        );
        fleet.step(2, vec![0.0; 2]);
        wait_for(&mut fleet, 30, "Stepped of server 2", stepped(2));
        // A failed or empty resolution keeps the servers.
        *lock(&answer) = vec![];
        std::thread::sleep(Duration::from_millis(1500));
        while let Some(e) = fleet.next_event(Duration::from_millis(100)) {
            assert!(!matches!(e, Event::Removed { .. }), "{e:?}");
        }
        fleet.close();
        // Closing the fleet closed its sessions.
        open_direct(&a.addr).expect("server a keeps a session after close");
        open_direct(&b.addr).expect("server b keeps a session after close");
    }

    /// A TCP proxy whose `freeze` stalls every connection open at that moment (bytes are held,
    /// nothing is closed: a reply lost in the network) while new connections work.
    struct FreezeProxy {
        addr: String,
        frozen_below: Arc<std::sync::atomic::AtomicU64>,
        next_id: Arc<std::sync::atomic::AtomicU64>,
    }

    impl FreezeProxy {
        fn start(rt: &tokio::runtime::Runtime, upstream: String) -> Self {
            use std::sync::atomic::{AtomicU64, Ordering};
            let listener = rt
                .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
                .unwrap();
            let addr = listener.local_addr().unwrap().to_string();
            let frozen_below = Arc::new(AtomicU64::new(0));
            let next_id = Arc::new(AtomicU64::new(0));
            let (fb, ids) = (frozen_below.clone(), next_id.clone());
            rt.spawn(async move {
                while let Ok((client, _)) = listener.accept().await {
                    let id = ids.fetch_add(1, Ordering::SeqCst);
                    let Ok(server) = tokio::net::TcpStream::connect(&upstream).await else {
                        continue;
                    };
                    let (cr, cw) = client.into_split();
                    let (sr, sw) = server.into_split();
                    for (mut r, mut w) in [
                        (
                            Box::new(cr) as Box<dyn tokio::io::AsyncRead + Send + Unpin>,
                            Box::new(sw) as Box<dyn tokio::io::AsyncWrite + Send + Unpin>,
                        ),
                        (Box::new(sr), Box::new(cw)),
                    ] {
                        let fb = fb.clone();
                        tokio::spawn(async move {
                            use tokio::io::{AsyncReadExt, AsyncWriteExt};
                            let mut buf = vec![0u8; 1 << 16];
                            loop {
                                let n = match r.read(&mut buf).await {
                                    Ok(0) | Err(_) => return,
                                    Ok(n) => n,
                                };
                                if id < fb.load(Ordering::SeqCst) {
                                    // Hold the connection open, forwarding nothing more.
                                    tokio::time::sleep(Duration::from_secs(3600)).await;
                                    return;
                                }
                                if w.write_all(&buf[..n]).await.is_err() {
                                    return;
                                }
                            }
                        });
                    }
                }
            });
            FreezeProxy {
                addr,
                frozen_below,
                next_id,
            }
        }

        fn freeze(&self) {
            use std::sync::atomic::Ordering;
            let n = self.next_id.load(Ordering::SeqCst);
            self.frozen_below.store(n, Ordering::SeqCst);
        }
    }

    /// Queues `n` steps on server 0 at once; the seconds until all their replies are in.
    fn time_queued_steps(fleet: &mut Fleet, n: usize) -> f64 {
        let t = Instant::now();
        for _ in 0..n {
            fleet.step(0, vec![0.0; 2]);
        }
        for i in 0..n {
            wait_for(fleet, 30, &format!("Stepped {i} of {n}"), stepped(0));
        }
        t.elapsed().as_secs_f64()
    }

    #[test]
    fn steps_are_pipelined_on_the_stream_through_a_slow_link() {
        // A link with 250 ms latency from the server: one reply in flight at a time (unary
        // Step) pays it on every step; StepStream writes every queued request at once.
        let server = LocalServer::start(&[], Duration::from_secs(120)).unwrap();
        let proxy_rt = test_runtime();
        let delay = Duration::from_millis(250);
        let proxy = test_proxy::DelayProxy::start(&proxy_rt, server.addr.clone(), delay);
        let n = 8;
        let mut took = Vec::new();
        for rpc in [StepRpc::Stream, StepRpc::Unary] {
            let copts = ClientOptions {
                step_rpc: rpc,
                ..client_options(Duration::from_secs(20))
            };
            let mut fleet = Fleet::start(
                &proxy.addr,
                session_options(),
                copts,
                FleetOptions::default(),
            )
            .unwrap();
            wait_for(&mut fleet, 60, "Ready", ready(0));
            // The stream opens with its first request: time steps on an open stream.
            time_queued_steps(&mut fleet, 1);
            took.push(time_queued_steps(&mut fleet, n));
            fleet.close();
        }
        let d = delay.as_secs_f64();
        // The same steps one at a time: the link's latency each (the test can tell).
        assert!(
            took[1] > (n as f64 - 1.0) * d,
            "unary took {:.2} s",
            took[1]
        );
        // Pipelined, they pay it about once (a ratio, not a wall-time bound: a loaded machine
        // slows the server's steps in both runs alike; with steps of 100 ms each the ratio is
        // still 2.7).
        assert!(
            took[1] > 2.0 * took[0],
            "{n} queued steps over StepStream took {:.2} s, one at a time over Step {:.2} s: \
             not pipelined",
            took[0],
            took[1]
        );
    }

    #[test]
    fn a_stalled_stream_is_a_down_server_within_the_call_timeout() {
        let server = LocalServer::start(&[], Duration::from_secs(120)).unwrap();
        let proxy_rt = test_runtime();
        let proxy = FreezeProxy::start(&proxy_rt, server.addr.clone());
        let call_timeout = Duration::from_secs(2);
        let mut fleet = Fleet::start(
            &proxy.addr,
            session_options(),
            client_options(call_timeout),
            FleetOptions::default(),
        )
        .unwrap();
        wait_for(&mut fleet, 60, "Ready", ready(0));
        fleet.step(0, vec![0.0; 2]);
        wait_for(&mut fleet, 30, "Stepped", stepped(0));
        // The stream is open and idle: no deadline runs while nothing is in flight.
        std::thread::sleep(call_timeout + Duration::from_millis(500));
        fleet.step(0, vec![0.0; 2]);
        wait_for(&mut fleet, 30, "Stepped after an idle spell", stepped(0));
        // Now the link stalls (nothing is closed): the step in flight must end as Down.
        proxy.freeze();
        let t = Instant::now();
        fleet.step(0, vec![0.0; 2]);
        let (down, before) = wait_for(&mut fleet, 30, "Down", |e| {
            matches!(e, Event::Down { server: 0, .. })
        });
        let waited = t.elapsed();
        assert!(
            before.iter().all(|e| !matches!(e, Event::Stepped { .. })),
            "{before:?}"
        );
        assert!(
            matches!(&down, Event::Down { fatal: false, error, .. }
                if error.contains("StepStream: Timeout")),
            "{down:?}"
        );
        // At the call timeout (the slack is for a loaded machine; the default timeout is 60 s).
        assert!(
            waited >= call_timeout && waited < call_timeout + Duration::from_secs(4),
            "Down after {waited:?} with a call timeout of {call_timeout:?}"
        );
        // It reconnects over a new connection and steps again.
        wait_for(&mut fleet, 30, "Ready after the reconnect", ready(0));
        fleet.step(0, vec![0.0; 2]);
        wait_for(&mut fleet, 30, "Stepped after the reconnect", stepped(0));
        fleet.close();
    }

    #[test]
    fn a_draining_server_is_down_at_once_with_no_step_in_flight() {
        // The stream stays open while the learner does not step (evaluation, checkpoints): a
        // server draining on SIGTERM ends it, and that alone is a down server (the bug of a
        // first version: an idle stream's end was accepted, the next step went out on a new
        // stream to the dead address, and only the stall timer, 60 s by default, saw it).
        let drain = ["--drain-seconds".to_string(), "1".to_string()];
        let server = LocalServer::start(&drain, Duration::from_secs(120)).unwrap();
        let call_timeout = Duration::from_secs(60);
        let mut fleet = Fleet::start(
            &server.addr,
            session_options(),
            client_options(call_timeout),
            FleetOptions::default(),
        )
        .unwrap();
        wait_for(&mut fleet, 60, "Ready", ready(0));
        fleet.step(0, vec![0.0; 2]);
        wait_for(&mut fleet, 30, "Stepped", stepped(0));
        let t = Instant::now();
        // SIGTERM, then wait for the exit (at most 10 s, then SIGKILL), off this thread.
        let stopper = std::thread::spawn(move || drop(server));
        let (down, before) = wait_for(&mut fleet, 30, "Down", |e| {
            matches!(e, Event::Down { server: 0, .. })
        });
        assert!(
            t.elapsed() < call_timeout,
            "Down after {:?}: the stall timer, not the stream's end",
            t.elapsed()
        );
        assert!(
            before.iter().all(|e| !matches!(e, Event::Stepped { .. })),
            "{before:?}"
        );
        assert!(
            matches!(&down, Event::Down { fatal: false, error, .. } if error.contains("StepStream")),
            "{down:?}"
        );
        stopper.join().unwrap();
        // The server is gone: no Ready comes back, and a step sent now is dropped quietly.
        fleet.step(0, vec![0.0; 2]);
        let deadline = Instant::now() + Duration::from_secs(3);
        while Instant::now() < deadline {
            if let Some(e) = fleet.next_event(Duration::from_millis(200)) {
                assert!(
                    !matches!(e, Event::Ready { .. } | Event::Stepped { .. }),
                    "{e:?} from a stopped server"
                );
            }
        }
        fleet.close();
    }

    /// An env server in front of a real one, counting the calls. With `refuse`, it answers
    /// `StepStream` with UNIMPLEMENTED (a server or proxy from before the stream); otherwise it
    /// serves the stream by forwarding each request as a unary `Step`, and ends the stream
    /// with status OK (a draining server's end) when `end` is notified.
    struct Relay {
        up: EnvServiceClient<Channel>,
        streams: Arc<std::sync::atomic::AtomicU64>,
        steps: Arc<std::sync::atomic::AtomicU64>,
        refuse: bool,
        end: Arc<Notify>,
    }

    #[tonic::async_trait]
    impl cp3er_proto::env_service_server::EnvService for Relay {
        async fn list_tasks(
            &self,
            r: tonic::Request<cp3er_proto::ListTasksRequest>,
        ) -> Result<tonic::Response<cp3er_proto::ListTasksResponse>, tonic::Status> {
            self.up.clone().list_tasks(r.into_inner()).await
        }
        async fn open_session(
            &self,
            r: tonic::Request<OpenSessionRequest>,
        ) -> Result<tonic::Response<OpenSessionResponse>, tonic::Status> {
            self.up.clone().open_session(r.into_inner()).await
        }
        async fn close_session(
            &self,
            r: tonic::Request<CloseSessionRequest>,
        ) -> Result<tonic::Response<cp3er_proto::CloseSessionResponse>, tonic::Status> {
            self.up.clone().close_session(r.into_inner()).await
        }
        async fn reset(
            &self,
            r: tonic::Request<ResetRequest>,
        ) -> Result<tonic::Response<cp3er_proto::ResetResponse>, tonic::Status> {
            self.up.clone().reset(r.into_inner()).await
        }
        async fn step(
            &self,
            r: tonic::Request<StepRequest>,
        ) -> Result<tonic::Response<StepResponse>, tonic::Status> {
            self.steps.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            self.up.clone().step(r.into_inner()).await
        }
        type StepStreamStream = std::pin::Pin<
            Box<dyn tokio_stream::Stream<Item = Result<StepResponse, tonic::Status>> + Send>,
        >;
        async fn step_stream(
            &self,
            r: tonic::Request<tonic::Streaming<StepRequest>>,
        ) -> Result<tonic::Response<Self::StepStreamStream>, tonic::Status> {
            self.streams
                .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            if self.refuse {
                return Err(tonic::Status::unimplemented("no StepStream on this server"));
            }
            let mut inbound = r.into_inner();
            let (tx, rx) = mpsc::channel(16);
            let (mut up, end) = (self.up.clone(), self.end.clone());
            tokio::spawn(async move {
                loop {
                    tokio::select! {
                        m = inbound.message() => {
                            let Ok(Some(req)) = m else { return };
                            let reply = up.step(req).await.map(|r| r.into_inner());
                            if tx.send(reply).await.is_err() {
                                return;
                            }
                        }
                        // Dropping the sender ends the replies: status OK.
                        _ = end.notified() => return,
                    }
                }
            });
            Ok(tonic::Response::new(Box::pin(
                tokio_stream::wrappers::ReceiverStream::new(rx),
            )))
        }
        async fn get_server_info(
            &self,
            r: tonic::Request<cp3er_proto::GetServerInfoRequest>,
        ) -> Result<tonic::Response<cp3er_proto::GetServerInfoResponse>, tonic::Status> {
            self.up.clone().get_server_info(r.into_inner()).await
        }
    }

    /// Serves `relay` (built on a client of `upstream`) on a new loopback port; its address.
    fn start_relay(
        rt: &tokio::runtime::Runtime,
        upstream: &str,
        refuse: bool,
    ) -> (String, Arc<Relay>) {
        use std::sync::atomic::AtomicU64;
        let listener = rt
            .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
            .unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let up = rt
            .block_on(Connection::connect(
                upstream,
                &client_options(Duration::from_secs(20)),
            ))
            .unwrap()
            .client;
        let relay = Arc::new(Relay {
            up,
            streams: Arc::new(AtomicU64::new(0)),
            steps: Arc::new(AtomicU64::new(0)),
            refuse,
            end: Arc::new(Notify::new()),
        });
        rt.spawn(
            tonic::transport::Server::builder()
                .add_service(cp3er_proto::env_service_server::EnvServiceServer::from_arc(
                    relay.clone(),
                ))
                .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
        );
        (addr, relay)
    }

    #[test]
    fn a_stream_the_server_ends_while_idle_is_a_down_server() {
        // A stream ended with status OK and no step in flight (what the first version accepted
        // silently, then stepped the dead server on a new stream with only the stall timer,
        // 60 s by default, to catch it): Down at once, and the session is reopened.
        use std::sync::atomic::Ordering;
        let server = LocalServer::start(&[], Duration::from_secs(120)).unwrap();
        let rt = test_runtime();
        let (addr, relay) = start_relay(&rt, &server.addr, false);
        let call_timeout = Duration::from_secs(60);
        let mut fleet = Fleet::start(
            &addr,
            session_options(),
            client_options(call_timeout),
            FleetOptions::default(),
        )
        .unwrap();
        wait_for(&mut fleet, 60, "Ready", ready(0));
        for i in 0..2 {
            fleet.step(0, vec![0.0; 2]);
            wait_for(&mut fleet, 30, &format!("Stepped {i}"), stepped(0));
        }
        assert_eq!(relay.streams.load(Ordering::SeqCst), 1);
        // (The relay counts unary Steps only: these went over the stream.)
        assert_eq!(
            relay.steps.load(Ordering::SeqCst),
            0,
            "not stepped on the stream"
        );
        let t = Instant::now();
        relay.end.notify_one();
        let (down, before) = wait_for(&mut fleet, 20, "Down", |e| {
            matches!(e, Event::Down { server: 0, .. })
        });
        assert!(t.elapsed() < call_timeout, "Down after {:?}", t.elapsed());
        assert!(
            matches!(&down, Event::Down { fatal: false, error, .. }
                if error.contains("StepStream ended by the server") && error.contains("0 steps")),
            "{down:?}; before: {before:?}"
        );
        // The server answers again: a new session, stepped on a new stream.
        wait_for(&mut fleet, 60, "Ready after the reconnect", ready(0));
        fleet.step(0, vec![0.0; 2]);
        wait_for(&mut fleet, 30, "Stepped after the reconnect", stepped(0));
        assert_eq!(relay.streams.load(Ordering::SeqCst), 2);
        fleet.close();
    }

    #[test]
    fn a_server_that_refuses_the_stream_is_stepped_with_unary_step() {
        use std::sync::atomic::Ordering;
        let server = LocalServer::start(&[], Duration::from_secs(120)).unwrap();
        let rt = test_runtime();
        let (addr, relay) = start_relay(&rt, &server.addr, true);
        let (streams, steps) = (relay.streams.clone(), relay.steps.clone());
        let mut fleet = Fleet::start(
            &addr,
            session_options(),
            client_options(Duration::from_secs(20)),
            FleetOptions::default(),
        )
        .unwrap();
        wait_for(&mut fleet, 60, "Ready", ready(0));
        // Two steps queued at once (the stream opens with the session, so the refusal may be
        // known already, or come with them): both go over Step, in order.
        fleet.step(0, vec![0.0; 2]);
        fleet.step(0, vec![0.0; 2]);
        for i in 0..2 {
            wait_for(&mut fleet, 30, &format!("Stepped {i}"), stepped(0));
        }
        for i in 2..5 {
            fleet.step(0, vec![0.0; 2]);
            let (_, before) = wait_for(&mut fleet, 30, &format!("Stepped {i}"), stepped(0));
            assert!(
                before.iter().all(|e| !matches!(e, Event::Down { .. })),
                "{before:?}"
            );
        }
        fleet.close();
        // The stream was tried once, then every step went over Step.
        assert_eq!(streams.load(Ordering::SeqCst), 1);
        assert_eq!(steps.load(Ordering::SeqCst), 5);
    }

    #[test]
    fn a_reconnect_closes_the_session_it_left_behind() {
        // One session at most: a new session after the reconnect is only admitted if the one
        // the lost connection left on the server was closed first.
        let one = ["--max-sessions".to_string(), "1".to_string()];
        let server = LocalServer::start(&one, Duration::from_secs(120)).unwrap();
        let proxy_rt = test_runtime();
        let proxy = FreezeProxy::start(&proxy_rt, server.addr.clone());
        let mut fleet = Fleet::start(
            &proxy.addr,
            session_options(),
            client_options(Duration::from_secs(2)),
            FleetOptions::default(),
        )
        .unwrap();
        wait_for(&mut fleet, 60, "Ready", ready(0));
        fleet.step(0, vec![0.0; 2]);
        wait_for(&mut fleet, 30, "Stepped", stepped(0));
        // The reply of the next step is lost: the step runs on the server, the call hits its
        // deadline, the session stays open there.
        proxy.freeze();
        fleet.step(0, vec![0.0; 2]);
        let (down, _) = wait_for(&mut fleet, 30, "Down", |e| {
            matches!(e, Event::Down { server: 0, .. })
        });
        assert!(
            matches!(&down, Event::Down { fatal: false, error, .. } if error.contains("Timeout")),
            "{down:?}"
        );
        let (_, before) = wait_for(&mut fleet, 30, "Ready after the reconnect", ready(0));
        assert!(
            before
                .iter()
                .all(|e| !matches!(e, Event::Down { fatal: true, .. })),
            "{before:?}"
        );
        fleet.step(0, vec![0.0; 2]);
        wait_for(&mut fleet, 30, "Stepped after the reconnect", stepped(0));
        fleet.close();
        // The server's session count is back to what it was before the run: zero of one.
        open_direct(&server.addr).expect("a session of the fleet is still open");
    }
}
