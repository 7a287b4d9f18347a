//! What a fleet opens on every server and how it connects: session, client (deadlines, token,
//! TLS) and fleet (re-resolution, seed epoch) options, all plain values.
use cp3er_proto::{ObservationKind, RenderQuality};
use std::time::Duration;

/// What to open on every server.
#[derive(Clone, Debug)]
pub struct SessionOptions {
    /// Task, as the server names it: dmc/<domain>_<task>, metaworld/<name>-v3, gym/<id>.
    pub task: String,
    /// Envs per session.
    pub num_envs: u32,
    /// The run's seed; each session's seed is derived from it (see [`crate::seed`]).
    pub seed: u64,
    /// Frames per stacked pixel observation.
    pub frame_stack: u32,
    /// Env steps per agent step.
    pub action_repeat: u32,
    /// Rendered image side in pixels.
    pub image_size: u32,
    /// Pixels, state or both.
    pub observations: ObservationKind,
    /// Ask for the newest frame only per observation; the connection rebuilds the stacks, so
    /// callers see whole stacks either way (see [`crate::frames::FrameStacks`]).
    pub newest_frame_only: bool,
    /// Ask for packed timesteps (one `TimestepBatch` per reply); the connection unpacks them,
    /// so callers see the same `Timestep`s either way (see [`crate::packed::Layout`]).
    pub packed_timesteps: bool,
    /// How the server draws MuJoCo frames.
    pub render_quality: RenderQuality,
}

/// Which RPC the fleet steps its sessions with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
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

/// How the fleet follows its servers.
#[derive(Clone, Debug)]
pub struct FleetOptions {
    /// How often server names are resolved again. A server's failure also triggers a
    /// resolution (at most one per second), so a restarted pod's new address is found at once.
    pub refresh: Duration,
    /// Mixed into every session seed (see [`crate::seed::session_seed`]): the caller passes the
    /// frame count it starts from, so a resumed run does not replay the first run's episodes.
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
