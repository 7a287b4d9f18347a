//! One open `StepStream` RPC of a session: requests written the moment they are sent, replies
//! (in request order) and the stream's end received on a channel, the RPC driven by a task.
use cp3er_proto::env_service_client::EnvServiceClient;
use cp3er_proto::{StepRequest, StepResponse};
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_stream::wrappers::UnboundedReceiverStream;
use tonic::transport::Channel;

/// One open `StepStream` (see `Connection::step_stream`). Dropping it cancels the RPC.
pub struct StepStream {
    requests: mpsc::UnboundedSender<StepRequest>,
    /// Replies in request order; a status ends the stream; None: the stream ended.
    replies: mpsc::UnboundedReceiver<Result<StepResponse, tonic::Status>>,
    task: tokio::task::JoinHandle<()>,
}

impl StepStream {
    /// Starts the RPC on `client` (it must run inside a tokio runtime), its request built by
    /// `request` (which adds the token) from the stream of requests `send` writes.
    pub(crate) fn open(
        mut client: EnvServiceClient<Channel>,
        request: impl FnOnce(
            UnboundedReceiverStream<StepRequest>,
        ) -> tonic::Request<UnboundedReceiverStream<StepRequest>>,
    ) -> StepStream {
        let (req_tx, req_rx) = mpsc::unbounded_channel::<StepRequest>();
        let (resp_tx, replies) = mpsc::unbounded_channel();
        let req = request(UnboundedReceiverStream::new(req_rx));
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
