//! A connection to one env server: the endpoint (TLS when a CA is given), the token and the
//! deadline of every call, and the session calls, whose replies come back as whole-stack,
//! unpacked `Timestep`s whatever the session asked the wire to carry.
use crate::frames::FrameStacks;
use crate::options::{ClientOptions, SessionOptions};
use crate::packed::Layout;
use crate::stream::StepStream;
use cp3er_proto::env_service_client::EnvServiceClient;
use cp3er_proto::{
    CloseSessionRequest, OpenSessionRequest, OpenSessionResponse, ResetRequest, StepRequest,
    Timestep, TimestepBatch,
};
use std::collections::HashMap;
use std::time::Duration;
use tonic::transport::{Channel, Endpoint};
use tonic::Code;

/// The largest message we accept: 64 envs of 9x84x84 are already 4 MB, tonic's default limit.
const MAX_MESSAGE_BYTES: usize = 256 * 1024 * 1024;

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
    /// The server's address, the call and what went wrong.
    pub message: String,
    /// Whether retrying or reconnecting cannot help.
    pub fatal: bool,
}

impl CallError {
    /// The error of call `what` to `addr` that the server answered with `s`.
    pub(crate) fn status(addr: &str, what: &str, s: tonic::Status) -> Self {
        let fatal = is_fatal(&s) || (what == "OpenSession" && s.code() == Code::NotFound);
        CallError {
            message: format!("{addr}: {what} failed: {:?}: {}", s.code(), s.message()),
            fatal,
        }
    }
    /// The error of call `what` to `addr` that the transport reported (never fatal).
    pub(crate) fn transport(addr: &str, what: &str, e: impl std::error::Error) -> Self {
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

    /// Opens a session of `o` seeded `seed` (not `o.seed`: the fleet derives one per
    /// connection); remembers how to rebuild its stacks and unpack its batches.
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
            render_quality: o.render_quality as i32,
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
    pub fn timesteps(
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

    /// Resets every env of `session` (the server's own seeds).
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

    /// One unary Step of `session`: `actions` row-major for `env_ids` (all envs when empty).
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

    /// Opens a `StepStream` (the call starts at once, with no deadline: the caller times each
    /// reply): requests sent on the returned stream are written at once, its replies (in
    /// request order) and its end (a status, or None) arrive on its receiver. A server may send
    /// its headers only with its first reply, so a refusal may come then.
    pub fn step_stream(&self) -> StepStream {
        StepStream::open(self.client.clone(), |requests| {
            self.request_no_deadline(requests)
        })
    }

    /// Closes `session` (a deadline of 5 s) and forgets its stacks and layout.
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
