//! `view --daemon`: a page that shows a running capture from the daemon's events (state,
//! samples done, time left, the last sample's preview, a hemisphere map of the directions
//! done) and steers it with the daemon's own API (pause, resume, abort). The server talks
//! to the daemon over its Unix socket and reads the dataset the daemon names; it keeps no
//! state of its own.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use axum::body::Body;
use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use reflectrig_core::image_io::{display_bytes, preview_white};

use super::{embedded, png, refusal};
use crate::daemon::client::{request, send};
use crate::dataset::journal::{Entry, Journal};
use crate::dataset::{read_sample_rgb, sample_file, Manifest};

/// The daemon's socket, shared by the handlers.
#[derive(Clone)]
pub struct DaemonPages(Arc<PathBuf>);

impl DaemonPages {
    pub fn new(socket: PathBuf) -> DaemonPages {
        DaemonPages(Arc::new(socket))
    }

    pub fn router(self) -> Router {
        Router::new()
            .route("/", get(|| async { embedded("text/html; charset=utf-8", include_str!("static/daemon.html")) }))
            .route("/status", get(|State(d): State<DaemonPages>| async move { relay(&d, "GET", "/sessions/current").await }))
            .route("/events", get(events))
            .route("/pause", post(|State(d): State<DaemonPages>| async move { relay(&d, "POST", "/sessions/current/pause").await }))
            .route("/resume", post(|State(d): State<DaemonPages>| async move { relay(&d, "POST", "/sessions/current/resume").await }))
            .route("/abort", post(|State(d): State<DaemonPages>| async move { relay(&d, "POST", "/sessions/current/abort").await }))
            .route("/directions.json", get(directions))
            .route("/preview.png", get(preview))
            .with_state(self)
    }

    /// The dataset of the daemon's session.
    async fn dataset(&self) -> Result<PathBuf, Response> {
        let (status, body) = request(&self.0, "GET", "/sessions/current", None).await.map_err(|e| refusal(StatusCode::BAD_GATEWAY, e.to_string()))?;
        if status != 200 {
            return Err(refusal(StatusCode::NOT_FOUND, "the daemon has no session yet"));
        }
        body["dataset"].as_str().map(PathBuf::from).ok_or_else(|| refusal(StatusCode::BAD_GATEWAY, "the daemon's status names no dataset"))
    }
}

/// The daemon's answer to one request, status and JSON as they came.
async fn relay(d: &DaemonPages, method: &str, uri: &str) -> Response {
    match request(&d.0, method, uri, None).await {
        Ok((status, body)) => (StatusCode::from_u16(status).unwrap_or(StatusCode::BAD_GATEWAY), Json(body)).into_response(),
        Err(e) => refusal(StatusCode::BAD_GATEWAY, e.to_string()),
    }
}

/// The daemon's event stream, passed through as it comes.
async fn events(State(d): State<DaemonPages>) -> Response {
    match send(&d.0, "GET", "/events", None).await {
        Ok(r) if r.status().is_success() => {
            ([(header::CONTENT_TYPE, "text/event-stream"), (header::CACHE_CONTROL, "no-store")], Body::new(r.into_body())).into_response()
        }
        Ok(r) => refusal(StatusCode::BAD_GATEWAY, format!("the daemon answered {} to GET /events", r.status())),
        Err(e) => refusal(StatusCode::BAD_GATEWAY, e.to_string()),
    }
}

/// Every planned sample's direction (object frame) and whether it is journaled.
async fn directions(State(d): State<DaemonPages>) -> Response {
    from_journal(&d, |_, manifest, done| {
        let samples: Vec<_> = manifest.sample.iter().map(|s| serde_json::json!({ "direction": s.direction, "done": done.contains_key(&s.index) })).collect();
        Ok(Json(serde_json::json!({ "samples": samples })).into_response())
    })
    .await
}

/// The last journaled sample, exposed as `relight`'s PNG frames are.
async fn preview(State(d): State<DaemonPages>) -> Response {
    from_journal(&d, |dataset, _, done| {
        let last = done.values().max_by(|a, b| a.finished.total_cmp(&b.finished)).ok_or("no sample is done yet")?;
        // The journal names the file; only the sample's own name is read.
        let (w, h, rgb) = read_sample_rgb(&dataset.join(sample_file(last.index)))?;
        let image: Vec<[f32; 3]> = rgb.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
        png(w, h, display_bytes(&image, preview_white(&image), true))
    })
    .await
}

/// `answer` of the daemon's dataset, its manifest and its journal, read off the runtime's
/// threads (a journal of many samples takes a while).
async fn from_journal(
    d: &DaemonPages,
    answer: impl FnOnce(&Path, &Manifest, &BTreeMap<usize, Entry>) -> Result<Response, String> + Send + 'static,
) -> Response {
    let dataset = match d.dataset().await {
        Ok(p) => p,
        Err(r) => return r,
    };
    let work = tokio::task::spawn_blocking(move || {
        let manifest = Manifest::read(&dataset).map_err(|e| e.to_string())?;
        let done = Journal::entries(&dataset, &manifest).map_err(|e| e.to_string())?;
        answer(&dataset, &manifest, &done)
    });
    match work.await {
        Ok(Ok(response)) => response,
        Ok(Err(why)) => refusal(StatusCode::SERVICE_UNAVAILABLE, why),
        Err(e) => refusal(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}
