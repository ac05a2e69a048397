//! A minimal HTTP/1.1 GET responder for the small read-only endpoints of the processes
//! (a teacher's Prometheus metrics, a student's JSON status). One request per connection,
//! bounded request heads, no dependencies beyond tokio.

use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;

/// A response body with its content type.
pub struct Page {
    /// The `Content-Type` header.
    pub content_type: &'static str,
    /// The body.
    pub body: String,
}

/// Serve GET requests on `listener` until `shutdown` completes: `route(path)` gives the page
/// for a path (query string removed) or `None` for 404.
pub async fn serve<F, R>(listener: TcpListener, route: R, shutdown: F)
where
    F: std::future::Future<Output = ()>,
    R: Fn(&str) -> Option<Page> + Clone + Send + 'static,
{
    tokio::pin!(shutdown);
    loop {
        let accepted = tokio::select! {
            _ = &mut shutdown => break,
            a = listener.accept() => a,
        };
        let (stream, peer) = match accepted {
            Ok(a) => a,
            Err(e) => {
                tracing::warn!(error = %e, "http: accept failed");
                // Back off so that a persistent error (out of file descriptors) does not spin.
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
        };
        let route = route.clone();
        tokio::spawn(async move {
            if let Err(e) = respond(stream, route).await {
                tracing::debug!(%peer, error = %e, "http: connection failed");
            }
        });
    }
}

async fn respond<R: Fn(&str) -> Option<Page>>(mut stream: tokio::net::TcpStream, route: R) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    // Read the request head (bounded in size and time).
    let read = async {
        while !buf.windows(4).any(|w| w == b"\r\n\r\n") && buf.len() < 16 * 1024 {
            let n = stream.read(&mut chunk).await?;
            if n == 0 {
                break;
            }
            buf.extend_from_slice(&chunk[..n]);
        }
        Ok::<_, std::io::Error>(())
    };
    if tokio::time::timeout(Duration::from_secs(5), read).await.is_err() {
        return Ok(());
    }
    let head = String::from_utf8_lossy(&buf);
    let mut parts = head.lines().next().unwrap_or("").split_whitespace();
    let (method, path) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let path = path.split('?').next().unwrap_or("");
    let text = "text/plain; charset=utf-8";
    // The method first: a page (the whole metrics text) is only rendered for a GET.
    let (status, content_type, body) = match method {
        "GET" => match route(path) {
            Some(page) => ("200 OK", page.content_type, page.body),
            None => ("404 Not Found", text, format!("not found: {path}\n")),
        },
        _ => ("405 Method Not Allowed", text, "only GET is supported\n".to_string()),
    };
    let response = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    stream.write_all(response.as_bytes()).await?;
    stream.shutdown().await
}

/// Fetch `http://addr/path` and return the body (a small client for tests and the CLI).
pub async fn get(addr: std::net::SocketAddr, path: &str) -> std::io::Result<String> {
    let mut s = tokio::net::TcpStream::connect(addr).await?;
    s.write_all(format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").as_bytes()).await?;
    let mut out = String::new();
    s.read_to_string(&mut out).await?;
    let body = out.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default();
    if !out.starts_with("HTTP/1.1 200") {
        return Err(std::io::Error::other(format!("GET {path}: {}", out.lines().next().unwrap_or(""))));
    }
    Ok(body)
}
