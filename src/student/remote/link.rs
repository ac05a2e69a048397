//! One teacher's persistent `AdviseStream`: a round's query to a teacher is one message on a
//! stream kept open across rounds, not a unary call (which sets up an HTTP/2 stream, headers
//! and trailers each time). A teacher that does not implement the stream is asked by unary
//! `Advise` from then on.
//!
//! Results come back in request order. A query cut short (early close, the deadline) leaves its
//! result unread; the next query reads and drops it first. A stream the teacher has closed in
//! the meantime (its idle timeout, a restart) is noticed by the next query, which opens a fresh
//! stream once before its failure counts.

use crate::teacher::client::Client;
use crate::teacher::proto::v1::{advise_result, AdviseRequest, AdviseResponse, AdviseResult};
use std::sync::Arc;
use tokio::sync::mpsc;
use tonic::{Code, Status, Streaming};

/// Unread results after which a stream is dropped and a fresh one opened (a teacher that keeps
/// missing the deadline would otherwise make every query wait for its backlog).
const MAX_UNREAD: usize = 8;

/// A slot's link, shared with the round's query future while it runs.
pub(super) type LinkCell = Arc<tokio::sync::Mutex<Link>>;

/// How a slot's queries reach its teacher.
#[derive(Default)]
pub(super) struct Link {
    open: Option<Open>,
    /// The teacher answered UNIMPLEMENTED to `AdviseStream`: it is asked by unary `Advise`.
    unary: bool,
    /// Streams opened so far.
    pub(super) opened: u64,
}

struct Open {
    requests: mpsc::Sender<AdviseRequest>,
    results: Streaming<AdviseResult>,
    /// Queries sent whose results were not read yet.
    unread: usize,
}

/// A failure of the stream itself (not of one query): the stream is dropped.
struct Broken(Status);

impl Link {
    /// `request`'s answer, or the status unary `Advise` would have returned; by unary `Advise`
    /// if `unary`.
    pub(super) async fn ask(
        &mut self,
        client: &mut Client,
        request: AdviseRequest,
        unary: bool,
    ) -> Result<AdviseResponse, Status> {
        if !unary && !self.unary {
            let reused = self.open.is_some();
            match self.ask_stream(client, request.clone()).await {
                Ok(r) => return r,
                // An old stream may have been closed by the teacher while the student did not ask.
                Err(Broken(_)) if reused => match self.ask_stream(client, request.clone()).await {
                    Ok(r) => return r,
                    Err(Broken(status)) => return Err(status),
                },
                Err(Broken(status)) if status.code() == Code::Unimplemented => {
                    tracing::info!(
                        message = status.message(),
                        "teacher has no AdviseStream; asking it by unary Advise"
                    );
                    self.unary = true;
                }
                Err(Broken(status)) => return Err(status),
            }
        }
        client.advise(request).await.map(tonic::Response::into_inner)
    }

    /// Ask over the open stream (opening one first if there is none). `Err`: the stream broke
    /// (or could not be opened) and is gone; `Ok(Err)`: the teacher's answer is an error status.
    async fn ask_stream(
        &mut self,
        client: &mut Client,
        request: AdviseRequest,
    ) -> Result<Result<AdviseResponse, Status>, Broken> {
        if self.open.as_ref().is_some_and(|o| o.unread > MAX_UNREAD) {
            self.open = None;
        }
        let state = request.state;
        if let Some(open) = &mut self.open {
            if open.requests.try_send(request.clone()).is_err() {
                self.open = None;
            } else {
                open.unread += 1;
            }
        }
        if self.open.is_none() {
            // The first query goes out with the stream's headers.
            let (requests, rx) = mpsc::channel(MAX_UNREAD + 2);
            requests.try_send(request).expect("a new channel has room");
            let results = client
                .advise_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await
                .map_err(Broken)?
                .into_inner();
            self.open = Some(Open { requests, results, unread: 1 });
            self.opened += 1;
        }
        let result = self.read_own().await;
        if result.is_err() {
            self.open = None;
        }
        let AdviseResult { result } = result?;
        match result {
            Some(advise_result::Result::Advice(a)) if a.state == state => Ok(Ok(a)),
            Some(advise_result::Result::Error(e)) if e.state == state => {
                Ok(Err(Status::new(Code::from_i32(e.code), e.message)))
            }
            other => {
                self.open = None;
                Err(Broken(Status::internal(format!("AdviseStream answered {other:?} to a query for state {state}"))))
            }
        }
    }

    /// Read the results of earlier queries that were cut short, then this query's.
    async fn read_own(&mut self) -> Result<AdviseResult, Broken> {
        let open = self.open.as_mut().expect("an open stream");
        loop {
            let r = match open.results.message().await {
                Ok(Some(r)) => r,
                Ok(None) => return Err(Broken(Status::unavailable("the teacher closed the AdviseStream"))),
                Err(status) => return Err(Broken(status)),
            };
            open.unread -= 1;
            if open.unread == 0 {
                return Ok(r);
            }
        }
    }
}
