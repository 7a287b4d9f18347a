//! A gRPC env server in front of a real one that counts the calls, and can refuse
//! `StepStream` (an older server) or end it with status OK (a draining server).
use cp3er_fleet::proto::env_service_client::EnvServiceClient;
use cp3er_fleet::proto::{
    CloseSessionRequest, OpenSessionRequest, OpenSessionResponse, ResetRequest, StepRequest,
    StepResponse,
};
use std::sync::Arc;
use tokio::sync::{mpsc, Notify};
use tonic::transport::Channel;

/// An env server in front of a real one, counting the calls. With `refuse`, it answers
/// `StepStream` with UNIMPLEMENTED (a server or proxy from before the stream); otherwise it
/// serves the stream by forwarding each request as a unary `Step`, and ends the stream
/// with status OK (a draining server's end) when `end` is notified.
pub struct Relay {
    up: EnvServiceClient<Channel>,
    /// `StepStream` calls so far.
    pub streams: Arc<std::sync::atomic::AtomicU64>,
    /// Unary `Step` calls so far.
    pub steps: Arc<std::sync::atomic::AtomicU64>,
    refuse: bool,
    /// Notify to end the open streams with status OK.
    pub end: Arc<Notify>,
}

#[tonic::async_trait]
impl cp3er_fleet::proto::env_service_server::EnvService for Relay {
    async fn list_tasks(
        &self,
        r: tonic::Request<cp3er_fleet::proto::ListTasksRequest>,
    ) -> Result<tonic::Response<cp3er_fleet::proto::ListTasksResponse>, tonic::Status> {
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
    ) -> Result<tonic::Response<cp3er_fleet::proto::CloseSessionResponse>, tonic::Status> {
        self.up.clone().close_session(r.into_inner()).await
    }
    async fn reset(
        &self,
        r: tonic::Request<ResetRequest>,
    ) -> Result<tonic::Response<cp3er_fleet::proto::ResetResponse>, tonic::Status> {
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
        r: tonic::Request<cp3er_fleet::proto::GetServerInfoRequest>,
    ) -> Result<tonic::Response<cp3er_fleet::proto::GetServerInfoResponse>, tonic::Status> {
        self.up.clone().get_server_info(r.into_inner()).await
    }
}

/// Serves `relay` (built on a client of `upstream`) on a new loopback port; its address.
pub fn start_relay(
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
        .block_on(EnvServiceClient::connect(format!("http://{upstream}")))
        .unwrap();
    let relay = Arc::new(Relay {
        up,
        streams: Arc::new(AtomicU64::new(0)),
        steps: Arc::new(AtomicU64::new(0)),
        refuse,
        end: Arc::new(Notify::new()),
    });
    rt.spawn(
        tonic::transport::Server::builder()
            .add_service(
                cp3er_fleet::proto::env_service_server::EnvServiceServer::from_arc(relay.clone()),
            )
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
    );
    (addr, relay)
}
