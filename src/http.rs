//! The small read-only HTTP endpoints of the processes (a teacher's Prometheus `/metrics`, a
//! student's `/status` pages): [`serve`] runs an axum router with a plain-text 404 for unknown
//! paths and a bounded graceful shutdown; [`fetch`] and [`get`] are a small client over hyper's
//! for tests and tools (one request per connection, bounded in size and time).

use std::future::{Future, IntoFuture};
use std::io;
use std::net::SocketAddr;
use std::time::Duration;
use tokio::net::TcpListener;

/// After the shutdown signal, how long open connections may take to finish their request.
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(5);

async fn not_found(uri: axum::http::Uri) -> (axum::http::StatusCode, String) {
    (axum::http::StatusCode::NOT_FOUND, format!("not found: {}\n", uri.path()))
}

/// Serve `router` on `listener` until `shutdown` completes, then stop accepting, let open
/// connections finish (at most [`SHUTDOWN_GRACE`]) and return. Unknown paths get a 404.
pub async fn serve<F>(listener: TcpListener, router: axum::Router, shutdown: F)
where
    F: Future<Output = ()>,
{
    let addr = listener.local_addr().ok();
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let signal = async move {
        let mut stopped = stopped;
        let _ = stopped.wait_for(|&v| v).await;
    };
    let server = axum::serve(listener, router.fallback(not_found)).with_graceful_shutdown(signal).into_future();
    tokio::pin!(server, shutdown);
    let result = tokio::select! {
        r = &mut server => r,
        () = &mut shutdown => {
            let _ = stop.send(true);
            match tokio::time::timeout(SHUTDOWN_GRACE, server).await {
                Ok(r) => r,
                Err(_) => {
                    tracing::warn!(?addr, grace = ?SHUTDOWN_GRACE, "http: shutdown grace period over, dropping connections");
                    Ok(())
                }
            }
        }
    };
    if let Err(e) = result {
        tracing::warn!(?addr, error = %e, "http: server failed");
    }
}

/// Longest response body [`fetch`] reads.
const MAX_BODY: usize = 16 << 20;
/// How long [`fetch`] waits for a whole response.
pub const CLIENT_TIMEOUT: Duration = Duration::from_secs(10);

/// A response read by [`fetch`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Response {
    /// The status code.
    pub status: u16,
    /// The `Content-Type` header, if any.
    pub content_type: Option<String>,
    /// The body.
    pub body: String,
}

fn bad(what: String) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidData, what)
}

/// `GET http://addr/path` with `Connection: close` (hyper's HTTP/1 client): at most 16 MiB of
/// body, all within [`CLIENT_TIMEOUT`].
pub async fn fetch(addr: SocketAddr, path: &str) -> io::Result<Response> {
    let url = format!("http://{addr}{path}");
    match tokio::time::timeout(CLIENT_TIMEOUT, fetch_unbounded(addr, path)).await {
        Ok(r) => r.map_err(|e| io::Error::new(e.kind(), format!("GET {url}: {e}"))),
        Err(_) => {
            Err(io::Error::new(io::ErrorKind::TimedOut, format!("GET {url}: no response within {CLIENT_TIMEOUT:?}")))
        }
    }
}

async fn fetch_unbounded(addr: SocketAddr, path: &str) -> io::Result<Response> {
    use http_body_util::BodyExt;
    let stream = tokio::net::TcpStream::connect(addr).await?;
    let (mut sender, connection) =
        hyper::client::conn::http1::handshake(hyper_util::rt::TokioIo::new(stream)).await.map_err(io::Error::other)?;
    let request = axum::http::Request::get(path)
        .header(axum::http::header::HOST, addr.to_string())
        .header(axum::http::header::CONNECTION, "close")
        .body(http_body_util::Empty::<axum::body::Bytes>::new())
        .map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, format!("path {path:?}: {e}")))?;
    let exchange = async {
        let response = sender.send_request(request).await.map_err(io::Error::other)?;
        let status = response.status().as_u16();
        let content_type =
            response.headers().get(axum::http::header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).map(str::to_string);
        let body = http_body_util::Limited::new(response.into_body(), MAX_BODY)
            .collect()
            .await
            .map_err(|e| bad(format!("body: {e} (at most {MAX_BODY} bytes are read)")))?
            .to_bytes();
        let body = String::from_utf8(body.to_vec()).map_err(|_| bad("body is not UTF-8".into()))?;
        Ok(Response { status, content_type, body })
    };
    // The connection is driven beside the exchange; it ends when the server closes it.
    let (response, _) = tokio::join!(exchange, connection);
    response
}

/// The body of `GET http://addr/path` (see [`fetch`]); any status but 200 is an error.
pub async fn get(addr: SocketAddr, path: &str) -> io::Result<String> {
    let r = fetch(addr, path).await?;
    if r.status != 200 {
        return Err(io::Error::other(format!("GET http://{addr}{path}: status {}", r.status)));
    }
    Ok(r.body)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    #[tokio::test]
    async fn routes_404_keep_alive_and_graceful_shutdown() {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let router = axum::Router::new()
            .route("/hi", axum::routing::get(|| async { "hello" }))
            .route("/big", axum::routing::get(|| async { "x".repeat(MAX_BODY + 1) }));
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve(listener, router, async move {
            let _ = rx.await;
        }));
        assert_eq!(get(addr, "/hi?x=1").await.unwrap(), "hello");
        let r = fetch(addr, "/nope").await.unwrap();
        assert_eq!((r.status, r.body.as_str()), (404, "not found: /nope\n"));
        assert!(get(addr, "/nope").await.unwrap_err().to_string().contains("status 404"));
        let e = fetch(addr, "/big").await.unwrap_err().to_string();
        assert!(e.contains("GET http://") && e.contains("at most 16777216 bytes"), "{e}");

        // A client that keeps its connection alive (HTTP/1.1 without `Connection: close`) and
        // sends nothing more does not hold the shutdown up.
        let mut idle = tokio::net::TcpStream::connect(addr).await.unwrap();
        idle.write_all(b"GET /hi HTTP/1.1\r\nHost: x\r\n\r\n").await.unwrap();
        let mut first = [0u8; 12];
        idle.read_exact(&mut first).await.unwrap();
        assert_eq!(&first, b"HTTP/1.1 200");
        tx.send(()).unwrap();
        server.await.unwrap();
        assert!(fetch(addr, "/hi").await.is_err(), "the listener is closed");
    }
}
