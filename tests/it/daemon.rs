//! The control daemon over its Unix socket: sessions started, steered and watched;
//! malformed requests refused without harm; shutdown leaves a resumable dataset.

use crate::common;

use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::time::{Duration, Instant};

use common::sim_small_path;
use reflectrig::daemon::{self, client::request};
use serde_json::json;

async fn wait_for(socket: &Path, what: &str, pred: impl Fn(&serde_json::Value) -> bool) -> serde_json::Value {
    let t0 = Instant::now();
    loop {
        let (_, status) = request(socket, "GET", "/sessions/current", None).await.unwrap();
        if pred(&status) {
            return status;
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "timed out waiting for {what}: {status}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Serves the daemon on `listener` until the returned sender sends (or is dropped).
pub(crate) fn serve_until_stopped(listener: tokio::net::UnixListener) -> (tokio::sync::oneshot::Sender<()>, tokio::task::JoinHandle<std::io::Result<()>>) {
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(daemon::serve(listener, async move {
        let _ = stop_rx.await;
    }));
    (stop_tx, server)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_daemon_runs_one_session_at_a_time_and_refuses_bad_requests_without_harm() {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("d.sock");
    let listener = daemon::bind(&socket).unwrap();
    assert_eq!(std::fs::metadata(&socket).unwrap().permissions().mode() & 0o777, 0o600);
    let (stop_tx, server) = serve_until_stopped(listener);

    let (code, body) = request(&socket, "GET", "/sessions/current", None).await.unwrap();
    assert_eq!(code, 404, "{body}");
    // Malformed: not JSON, unknown keys, a config that does not exist.
    let (code, body) = request(&socket, "POST", "/sessions", Some(json!("{{{"))).await.unwrap();
    assert_eq!(code, 400);
    assert!(body["error"].as_str().unwrap().contains("not a session request"), "{body}");
    let (code, _) = request(&socket, "POST", "/sessions", Some(json!({"confg": "x"}))).await.unwrap();
    assert_eq!(code, 400);
    let (code, body) = request(&socket, "POST", "/sessions", Some(json!({"config": "/nonexistent.toml", "out": dir.path().join("x")}))).await.unwrap();
    assert_eq!(code, 400);
    assert!(body["error"].as_str().unwrap().contains("cannot read"), "{body}");
    // Paths are the client's: a relative one is refused, not resolved in the daemon's folder.
    let (code, body) =
        request(&socket, "POST", "/sessions", Some(json!({"config": sim_small_path(), "out": "relative/dataset", "dry_run": true}))).await.unwrap();
    assert_eq!(code, 400, "{body}");
    assert!(body["error"].as_str().unwrap().contains("relative path"), "{body}");
    assert!(!Path::new("relative").exists());
    // A folder that holds other files is not a new dataset's.
    let busy = dir.path().join("busy");
    std::fs::create_dir_all(&busy).unwrap();
    std::fs::write(busy.join("notes.txt"), "mine").unwrap();
    let (code, body) = request(&socket, "POST", "/sessions", Some(json!({"config": sim_small_path(), "out": busy, "dry_run": true}))).await.unwrap();
    assert_eq!(code, 400, "{body}");
    assert!(body["error"].as_str().unwrap().contains("not empty"), "{body}");

    let data = dir.path().join("dataset");
    let start = json!({"config": sim_small_path(), "out": data, "dry_run": true});
    let (code, body) = request(&socket, "POST", "/sessions", Some(start.clone())).await.unwrap();
    assert_eq!(code, 201, "{body}");
    let (code, body) = request(&socket, "POST", "/sessions", Some(start)).await.unwrap();
    assert_eq!(code, 409, "{body}");
    assert!(body["error"].as_str().unwrap().contains("already running"));

    wait_for(&socket, "capturing", |s| s["state"] == "capturing" && s["done"].as_u64().unwrap() > 20).await;
    let (code, _) = request(&socket, "POST", "/sessions/current/pause", None).await.unwrap();
    assert_eq!(code, 200);
    wait_for(&socket, "paused", |s| s["state"] == "paused").await;
    // Brackets already queued for the writer may still land; then nothing more does.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (_, a) = request(&socket, "GET", "/sessions/current", None).await.unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (_, b) = request(&socket, "GET", "/sessions/current", None).await.unwrap();
    assert_eq!(a["done"], b["done"], "a paused session takes no more samples");
    assert_eq!(b["state"], "paused");
    let (code, _) = request(&socket, "POST", "/sessions/current/resume", None).await.unwrap();
    assert_eq!(code, 200);
    let end = wait_for(&socket, "complete", |s| s["state"] == "complete").await;
    assert_eq!(end["done"], 1280);
    assert_eq!(end["total"], 1280);
    assert_eq!(std::fs::read_dir(data.join("samples")).unwrap().count(), 1280);

    // The events stream tells the same story.
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut stream = tokio::net::UnixStream::connect(&socket).await.unwrap();
    stream.write_all(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n").await.unwrap();
    let mut seen = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(5);
    while !String::from_utf8_lossy(&seen).contains("\"complete\"") {
        let mut buf = [0u8; 1024];
        let left = deadline.saturating_duration_since(Instant::now());
        let n = tokio::time::timeout(left, stream.read(&mut buf)).await.expect("an event within 5 s").unwrap();
        assert!(n > 0, "the stream closed: {}", String::from_utf8_lossy(&seen));
        seen.extend_from_slice(&buf[..n]);
    }
    let text = String::from_utf8_lossy(&seen);
    assert!(text.contains("content-type: text/event-stream") && text.contains("event: status"), "{text}");

    let _ = stop_tx.send(());
    tokio::time::timeout(Duration::from_secs(10), server).await.unwrap().unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_stops_the_session_in_flight_and_leaves_it_resumable() {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("d.sock");
    let (stop_tx, server) = serve_until_stopped(daemon::bind(&socket).unwrap());
    let data = dir.path().join("dataset");
    let (code, _) = request(&socket, "POST", "/sessions", Some(json!({"config": sim_small_path(), "out": data, "dry_run": true}))).await.unwrap();
    assert_eq!(code, 201);
    wait_for(&socket, "capturing", |s| s["done"].as_u64().unwrap() > 50).await;
    let _ = stop_tx.send(());
    tokio::time::timeout(Duration::from_secs(20), server).await.unwrap().unwrap().unwrap();
    let journaled = std::fs::read_to_string(data.join("journal.jsonl")).unwrap().lines().count();
    assert!(journaled > 50 && journaled < 1280, "{journaled}");

    // A new daemon resumes it.
    let (stop_tx, server) = serve_until_stopped(daemon::bind(&socket).unwrap());
    let (code, body) = request(&socket, "POST", "/sessions", Some(json!({"resume": data, "dry_run": true}))).await.unwrap();
    assert_eq!(code, 201, "{body}");
    wait_for(&socket, "complete", |s| s["state"] == "complete").await;
    let _ = stop_tx.send(());
    server.await.unwrap().unwrap();
}

#[test]
fn the_daemon_binary_exits_0_on_sigterm_and_its_clients_talk_to_it() {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("d.sock");
    let mut child = std::process::Command::new(common::reflectrig_bin()).args(["daemon", "--socket"]).arg(&socket).spawn().unwrap();
    let t0 = Instant::now();
    while !socket.exists() {
        assert!(t0.elapsed() < Duration::from_secs(10));
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = std::process::Command::new(common::reflectrig_bin()).args(["status", "--socket"]).arg(&socket).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stdout).contains("no session yet"));
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), nix::sys::signal::Signal::SIGTERM).unwrap();
    assert!(child.wait().unwrap().success());
    let out = std::process::Command::new(common::reflectrig_bin()).args(["status", "--socket"]).arg(&socket).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("is `reflectrig daemon` running?"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_abort_while_the_session_starts_ends_it_aborted_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("d.sock");
    let listener = daemon::bind(&socket).unwrap();
    let (stop_tx, server) = serve_until_stopped(listener);
    let data = dir.path().join("dataset");
    let (code, body) = request(&socket, "POST", "/sessions", Some(json!({"config": sim_small_path(), "out": data, "dry_run": true}))).await.unwrap();
    assert_eq!(code, 201, "{body}");
    let (code, _) = request(&socket, "POST", "/sessions/current/abort", None).await.unwrap();
    assert_eq!(code, 200);
    let t0 = Instant::now();
    let status = wait_for(&socket, "the end", |s| !matches!(s["state"].as_str(), Some("starting" | "dark_frame" | "capturing"))).await;
    assert_eq!(status["state"], "aborted", "{status}");
    assert!(t0.elapsed() < Duration::from_secs(10), "the abort took {:?}", t0.elapsed());
    assert!(status["done"].as_u64().unwrap() < 40, "{status}");
    let _ = stop_tx.send(());
    server.await.unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_abort_while_a_complete_capture_is_processed_stops_the_processing_and_writes_no_field() {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("d.sock");
    let (stop_tx, server) = serve_until_stopped(daemon::bind(&socket).unwrap());
    // Four times sim-small's pixels, so that its [processing] takes a while.
    let config = dir.path().join("larger.toml");
    std::fs::write(&config, common::sim_small().replace("width = 48", "width = 96").replace("height = 36", "height = 72")).unwrap();
    let data = dir.path().join("dataset");
    let (code, body) = request(&socket, "POST", "/sessions", Some(json!({"config": config, "out": data, "dry_run": true}))).await.unwrap();
    assert_eq!(code, 201, "{body}");
    wait_for(&socket, "the processing", |s| s["processing"]["state"] == "processing").await;
    let (code, body) = request(&socket, "POST", "/sessions/current/abort", None).await.unwrap();
    assert_eq!(code, 200, "{body}");
    let t0 = Instant::now();
    let status = wait_for(&socket, "the processing's end", |s| s["processing"]["state"] != "processing").await;
    assert_eq!((status["state"].as_str(), status["processing"]["state"].as_str()), (Some("complete"), Some("stopped")), "{status}");
    // Stopped, not processed, is what shows the abort was heeded; this bound only catches
    // a stop that waits for something long (a band is read whole first).
    assert!(t0.elapsed() < Duration::from_secs(60), "the processing took {:?} to stop", t0.elapsed());
    let field = reflectrig::jobs::process::processed_field(&data);
    let beside: Vec<String> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().to_string()).collect();
    assert!(!field.exists() && !beside.iter().any(|n| n.contains(".field")), "{beside:?}");
    assert_eq!(std::fs::read_to_string(data.join("journal.jsonl")).unwrap().lines().count(), 1280);
    let _ = stop_tx.send(());
    server.await.unwrap().unwrap();
}
