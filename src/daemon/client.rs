//! The daemon's clients (`reflectrig status|pause|resume|abort`): one HTTP request over
//! the Unix socket, the JSON answer back; and the event stream, for `view --daemon`.

use std::path::Path;

use http_body_util::{BodyExt, Full};
use hyper::body::Bytes;
use hyper_util::rt::TokioIo;

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// Nothing listens on the socket.
    #[error("cannot reach the daemon at {path}: {source}; is `reflectrig daemon` running?")]
    Connect { path: String, source: std::io::Error },
    /// The request failed on the way.
    #[error("talking to the daemon: {0}")]
    Http(String),
}

/// Sends one request; returns the HTTP status and the body as JSON.
pub async fn request(socket: &Path, method: &str, uri: &str, body: Option<serde_json::Value>) -> Result<(u16, serde_json::Value), ClientError> {
    let response = send(socket, method, uri, body).await?;
    let status = response.status().as_u16();
    let body = response.into_body().collect().await.map_err(|e| ClientError::Http(e.to_string()))?.to_bytes();
    let json = serde_json::from_slice(&body).unwrap_or_else(|_| serde_json::Value::String(String::from_utf8_lossy(&body).to_string()));
    Ok((status, json))
}

/// Sends one request; returns the response with its body still to come (`GET /events`,
/// which streams for as long as the daemon runs).
pub async fn send(socket: &Path, method: &str, uri: &str, body: Option<serde_json::Value>) -> Result<hyper::Response<hyper::body::Incoming>, ClientError> {
    let stream = tokio::net::UnixStream::connect(socket).await.map_err(|source| ClientError::Connect { path: socket.display().to_string(), source })?;
    let (mut sender, conn) = hyper::client::conn::http1::handshake(TokioIo::new(stream)).await.map_err(|e| ClientError::Http(e.to_string()))?;
    tokio::spawn(conn);
    let bytes = body.map(|b| b.to_string()).unwrap_or_default();
    let request = hyper::Request::builder()
        .method(method)
        .uri(uri)
        .header("host", "reflectrig")
        .header("content-type", "application/json")
        .body(Full::new(Bytes::from(bytes)))
        .map_err(|e| ClientError::Http(e.to_string()))?;
    sender.send_request(request).await.map_err(|e| ClientError::Http(e.to_string()))
}
