//! The control daemon: HTTP/JSON over a Unix socket (mode 0600), one capture session at
//! a time.
//!
//! `POST /sessions` starts one (`{"config", "out", "dry_run"}`, or `{"resume"}`);
//! `GET /sessions/current` tells its state; `POST /sessions/current/pause|resume|abort`
//! steers it; `GET /events` streams its progress as server-sent events. Like mini-redis,
//! [`serve`] takes its listener and a shutdown future, so tests drive it directly. On
//! shutdown the session in flight finishes its exposure, switches the lights off and is
//! left resumable.

pub mod client;

use std::future::Future;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use axum::body::Bytes;
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use tokio::net::UnixListener;
use tokio::sync::watch;
use tokio_stream::StreamExt;

use crate::capture::engine::{Command, Current, HandOff, Outcome, Progress, SessionState};
use crate::jobs::capture::{run, CaptureSpec, Start};

/// What `POST /sessions` takes.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StartRequest {
    pub config: Option<PathBuf>,
    pub out: Option<PathBuf>,
    pub resume: Option<PathBuf>,
    #[serde(default)]
    pub dry_run: bool,
    #[serde(default)]
    pub verify: bool,
}

/// What `GET /sessions/current` and every event tell.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Status {
    pub id: u64,
    pub dataset: PathBuf,
    pub state: SessionState,
    pub done: usize,
    pub total: usize,
    pub eta_seconds: Option<f64>,
    /// The sample being taken.
    pub current: Option<Current>,
    pub warnings: Vec<String>,
    pub paused_reason: Option<String>,
    /// Why the lights could not be switched off (state `lights_on`): a light may be on.
    pub lights_off_error: Option<String>,
    pub error: Option<String>,
    /// What the `[processing]` hand-off of a completed capture is doing or did: with
    /// `runner = "slurm"`, the submitted job ids.
    #[serde(default)]
    pub processing: Option<HandOff>,
}

struct Session {
    id: u64,
    dataset: PathBuf,
    dry_run: bool,
    control: watch::Sender<Command>,
    progress: watch::Receiver<Progress>,
    started: Instant,
    done_at_start: Option<usize>,
    end: Arc<Mutex<Option<Result<Outcome, String>>>>,
}

impl Session {
    fn finished(&self) -> bool {
        self.end.lock().unwrap_or_else(|p| p.into_inner()).is_some()
    }

    /// Whether the session has said it ended ([`Progress::ended`]: its lights are off)
    /// while its task still runs: it releases the dataset (the writer may have samples
    /// queued) and closes the rig, which takes a moment. A complete capture's
    /// `[processing]` hand-off is not this: it may run for as long as processing does.
    fn ending(&self) -> bool {
        self.progress.borrow().ended && !self.processing() && !self.finished()
    }

    /// Whether its complete capture's `[processing]` hand-off is processing here.
    fn processing(&self) -> bool {
        matches!(self.progress.borrow().processing, Some(HandOff::Processing { .. }))
    }

    fn status(&self) -> Status {
        let p = self.progress.borrow().clone();
        let end = self.end.lock().unwrap_or_else(|e| e.into_inner()).clone();
        let (state, error, reason, lights_off_error) = match &end {
            None => (p.state, None, p.paused_reason.clone(), p.lights_off_error.clone()),
            Some(Ok(o @ (Outcome::Complete | Outcome::Aborted))) => (o.state(), None, None, None),
            Some(Ok(o @ Outcome::Paused(r))) => (o.state(), None, Some(r.clone()), None),
            Some(Ok(o @ Outcome::LightsOn { reason, error })) => (o.state(), None, Some(reason.clone()), Some(error.clone())),
            Some(Err(e)) => (SessionState::Failed, Some(e.clone()), None, p.lights_off_error.clone()),
        };
        let eta = self.done_at_start.and_then(|d0| {
            let taken = p.done.saturating_sub(d0);
            (taken > 0 && end.is_none()).then(|| self.started.elapsed().as_secs_f64() / taken as f64 * (p.total - p.done) as f64)
        });
        Status {
            id: self.id,
            dataset: self.dataset.clone(),
            state,
            done: p.done,
            total: p.total,
            eta_seconds: eta,
            current: p.current,
            warnings: p.warnings.clone(),
            paused_reason: reason,
            lights_off_error,
            error,
            processing: p.processing.clone(),
        }
    }
}

#[derive(Default)]
struct Shared {
    session: Mutex<Option<Session>>,
    next_id: Mutex<u64>,
    /// The latest status of whichever session, for `/events`.
    events: Option<watch::Sender<Option<Status>>>,
}

type App = Arc<Shared>;

fn error(status: StatusCode, message: impl Into<String>) -> Response {
    (status, Json(serde_json::json!({ "error": message.into() }))).into_response()
}

/// Starts a session from a request; refuses bad requests before anything is touched.
fn start(app: &App, request: StartRequest) -> Result<Status, Response> {
    let mut slot = app.session.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(s) = slot.as_ref().filter(|s| !s.finished()) {
        let (dataset, state) = (s.dataset.display(), s.status().state);
        let message = if s.ending() {
            format!("the session on {dataset} ({state}) is still closing; try again in a moment")
        } else if s.processing() {
            format!("the session on {dataset} ({state}) is processing its capture; abort it to stop the processing, or wait for it to end")
        } else {
            format!("a session is already running on {dataset} ({state}); abort it or wait for it to end")
        };
        return Err(error(StatusCode::CONFLICT, message));
    }
    let dataset = match (&request.out, &request.resume) {
        (Some(d), None) | (None, Some(d)) => d.clone(),
        _ => return Err(error(StatusCode::BAD_REQUEST, "give \"out\" (with \"config\") for a new capture, or \"resume\"")),
    };
    // The daemon's working folder is nobody's: a client sends whole paths.
    for (name, path) in [("config", &request.config), ("out", &request.out), ("resume", &request.resume)] {
        if let Some(p) = path.as_ref().filter(|p| !p.is_absolute()) {
            return Err(error(StatusCode::BAD_REQUEST, format!("\"{name}\": {} is a relative path; send an absolute one", p.display())));
        }
    }
    if request.resume.is_none() {
        let Some(config) = &request.config else {
            return Err(error(StatusCode::BAD_REQUEST, "a new capture needs \"config\": the rig config's path"));
        };
        if let Err(e) = crate::rig::RigConfig::load(config) {
            return Err(error(StatusCode::BAD_REQUEST, e.to_string()));
        }
        if dataset.join(crate::dataset::MANIFEST).exists() {
            return Err(error(StatusCode::BAD_REQUEST, format!("{} already holds a dataset; send {{\"resume\": …}} to continue it", dataset.display())));
        }
        if let Err(e) = crate::dataset::check_new_folder(&dataset) {
            return Err(error(StatusCode::BAD_REQUEST, e.to_string()));
        }
    } else if !dataset.join(crate::dataset::MANIFEST).exists() {
        return Err(error(StatusCode::BAD_REQUEST, format!("{} holds no dataset to resume", dataset.display())));
    } else if let Err(e) = crate::jobs::capture::refuse_resuming_import(&dataset) {
        return Err(error(StatusCode::BAD_REQUEST, e.to_string()));
    }
    let spec = CaptureSpec::from_options(request.config, request.out, request.resume, request.dry_run, request.verify)
        .map_err(|e| error(StatusCode::BAD_REQUEST, e.to_string()))?;
    Ok(spawn_session(app, &mut slot, spec))
}

fn spawn_session(app: &App, slot: &mut Option<Session>, spec: CaptureSpec) -> Status {
    let dataset = spec.dataset().to_path_buf();
    let id = {
        let mut n = app.next_id.lock().unwrap_or_else(|p| p.into_inner());
        *n += 1;
        *n
    };
    let dry_run = spec.dry_run;
    let (control, control_rx) = watch::channel(Command::Run);
    let (progress_tx, progress) = watch::channel(Progress::default());
    let end = Arc::new(Mutex::new(None));
    let session_end = end.clone();
    let session_app = app.clone();
    tokio::spawn(async move {
        let result = run(&spec, control_rx, progress_tx).await.map(|(_, o)| o).map_err(|e| e.to_string());
        *session_end.lock().unwrap_or_else(|p| p.into_inner()) = Some(result);
        publish(&session_app);
    });
    // Forward progress to `/events` for as long as the session reports.
    let mut watch_progress = progress.clone();
    let forward_app = app.clone();
    tokio::spawn(async move {
        while watch_progress.changed().await.is_ok() {
            publish(&forward_app);
        }
    });
    *slot = Some(Session { id, dataset, dry_run, control, progress, started: Instant::now(), done_at_start: None, end });
    let status = slot.as_ref().map(Session::status).expect("just set");
    status
}

fn publish(app: &App) {
    let mut slot = app.session.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(s) = slot.as_mut() {
        // The ETA counts from the first sample this session takes, not from the dark frame.
        if s.done_at_start.is_none() && s.progress.borrow().state == SessionState::Capturing {
            s.done_at_start = Some(s.progress.borrow().done);
            s.started = Instant::now();
        }
    }
    let status = slot.as_ref().map(Session::status);
    if let Some(tx) = &app.events {
        tx.send_replace(status);
    }
}

async fn post_sessions(State(app): State<App>, body: Bytes) -> Response {
    let request: StartRequest = match serde_json::from_slice(&body) {
        Ok(r) => r,
        Err(e) => return error(StatusCode::BAD_REQUEST, format!("not a session request: {e}")),
    };
    until_ended(&app).await;
    match start(&app, request) {
        Ok(status) => (StatusCode::CREATED, Json(status)).into_response(),
        Err(response) => response,
    }
}

async fn get_current(State(app): State<App>) -> Response {
    match app.session.lock().unwrap_or_else(|p| p.into_inner()).as_ref() {
        Some(s) => Json(s.status()).into_response(),
        None => error(StatusCode::NOT_FOUND, "no session yet; start one with POST /sessions"),
    }
}

/// How long a request to start a session waits for one that is [`Session::ending`].
const ENDING_WAIT: std::time::Duration = std::time::Duration::from_secs(30);

/// Waits, for up to [`ENDING_WAIT`], while the session in the slot is ending, so that a
/// client that saw it paused, aborted or complete can start the next one at once rather
/// than be refused in a window it cannot see.
async fn until_ended(app: &App) {
    let ending = |app: &App| app.session.lock().unwrap_or_else(|p| p.into_inner()).as_ref().is_some_and(Session::ending);
    let t0 = Instant::now();
    while ending(app) && t0.elapsed() < ENDING_WAIT {
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
}

async fn steer(app: App, command: Command) -> Response {
    if command == Command::Run {
        until_ended(&app).await;
    }
    let mut slot = app.session.lock().unwrap_or_else(|p| p.into_inner());
    let Some(s) = slot.as_ref() else { return error(StatusCode::NOT_FOUND, "no session to steer") };
    if s.finished() {
        let status = s.status();
        if command == Command::Run && status.state.resumable() {
            // A session that stopped on its own is continued as a resume of its dataset.
            let spec = CaptureSpec { start: Start::Resume { dataset: s.dataset.clone(), config: None, verify: false }, dry_run: s.dry_run };
            let status = spawn_session(&app, &mut slot, spec);
            return Json(status).into_response();
        }
        return error(StatusCode::CONFLICT, format!("the session has ended ({})", status.state));
    }
    let _ = s.control.send(command);
    Json(s.status()).into_response()
}

/// Serves the control API on `listener` until `shutdown` resolves; then stops the
/// session in flight (lights off, resumable) and returns.
pub async fn serve(listener: UnixListener, shutdown: impl Future<Output = ()> + Send + 'static) -> std::io::Result<()> {
    let (events, _) = watch::channel(None);
    let app: App = Arc::new(Shared { events: Some(events), ..Shared::default() });
    let (stop_tx, stop_rx) = watch::channel(false);
    let router = Router::new()
        .route("/sessions", post(post_sessions))
        .route("/sessions/current", get(get_current))
        .route("/sessions/current/pause", post(|State(app): State<App>| steer(app, Command::Pause)))
        .route("/sessions/current/resume", post(|State(app): State<App>| steer(app, Command::Run)))
        .route("/sessions/current/abort", post(|State(app): State<App>| steer(app, Command::Abort)))
        .route(
            "/events",
            get(|State(app): State<App>| async move {
                let Some(tx) = &app.events else { return error(StatusCode::INTERNAL_SERVER_ERROR, "no event channel") };
                // Shutdown must end every stream at once, not at its next event: graceful
                // shutdown waits for open connections.
                let stop = tokio_stream::wrappers::WatchStream::from_changes(stop_rx.clone()).map(|_| None);
                let statuses =
                    tokio_stream::wrappers::WatchStream::new(tx.subscribe()).filter_map(|s| s).map(|s| Some(Event::default().event("status").json_data(s)));
                let stream = statuses.merge(stop).take_while(Option::is_some).filter_map(|e| e);
                Sse::new(stream).keep_alive(KeepAlive::default()).into_response()
            }),
        )
        .with_state(app.clone());
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
    let graceful_app = app.clone();
    axum::serve(listener, router)
        .with_graceful_shutdown(async move {
            shutdown.await;
            let _ = stop_tx.send(true);
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
            stop_session(&graceful_app).await;
        })
        .await
}

/// Asks the session in flight to stop and waits until it has (lights off).
async fn stop_session(app: &App) {
    let end = {
        let slot = app.session.lock().unwrap_or_else(|p| p.into_inner());
        slot.as_ref().map(|s| {
            let _ = s.control.send(Command::Abort);
            s.end.clone()
        })
    };
    if let Some(end) = end {
        while end.lock().unwrap_or_else(|p| p.into_inner()).is_none() {
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
    }
}

/// Binds the daemon's socket, readable and writable by its owner only.
pub fn bind(path: &Path) -> std::io::Result<UnixListener> {
    use std::os::unix::fs::{FileTypeExt, PermissionsExt};
    let refuse = |why: &str| std::io::Error::new(std::io::ErrorKind::AlreadyExists, format!("{why}; remove it or choose another --socket"));
    // What stands at the path, not what a link there points to.
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_symlink() => return Err(refuse("a symbolic link, not a socket")),
        Ok(m) if !m.file_type().is_socket() => return Err(refuse("not a socket")),
        Ok(_) => {
            if std::os::unix::net::UnixStream::connect(path).is_ok() {
                return Err(std::io::Error::new(std::io::ErrorKind::AddrInUse, "a daemon is already listening there"));
            }
            // A socket a stopped daemon left behind.
            std::fs::remove_file(path)?;
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(e),
    }
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let listener = UnixListener::bind(path)?;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))?;
    Ok(listener)
}

/// Where the daemon listens unless told: `$REFLECTRIG_SOCKET`, else
/// `$XDG_RUNTIME_DIR/reflectrig.sock`, else `/tmp/reflectrig-$UID.sock`.
pub fn default_socket() -> PathBuf {
    if let Some(p) = std::env::var_os("REFLECTRIG_SOCKET") {
        return PathBuf::from(p);
    }
    if let Some(dir) = std::env::var_os("XDG_RUNTIME_DIR") {
        return PathBuf::from(dir).join("reflectrig.sock");
    }
    PathBuf::from(format!("/tmp/reflectrig-{}.sock", nix::unistd::getuid()))
}

#[cfg(test)]
mod tests {
    use super::*;

    type End = Arc<Mutex<Option<Result<Outcome, String>>>>;

    /// A daemon whose slot holds a session in `progress`'s state, whose end is `End`'s.
    fn daemon_with(id: u64, progress: Progress) -> (App, End, watch::Sender<Progress>, watch::Receiver<Command>) {
        let (control, control_rx) = watch::channel(Command::Run);
        let (progress_tx, progress) = watch::channel(progress);
        let end: End = Arc::new(Mutex::new(None));
        let app: App = Arc::new(Shared::default());
        let session = Session {
            id,
            dataset: "/nowhere/dataset".into(),
            dry_run: true,
            control,
            progress,
            started: Instant::now(),
            done_at_start: None,
            end: end.clone(),
        };
        *app.session.lock().unwrap() = Some(session);
        (app, end, progress_tx, control_rx)
    }

    fn ends_after(end: &End, outcome: Outcome, after: std::time::Duration) {
        let end = end.clone();
        tokio::spawn(async move {
            tokio::time::sleep(after).await;
            *end.lock().unwrap() = Some(Ok(outcome));
        });
    }

    async fn answer(response: Response) -> (StatusCode, String) {
        let code = response.status();
        let body = axum::body::to_bytes(response.into_body(), usize::MAX).await.unwrap();
        (code, String::from_utf8_lossy(&body).into_owned())
    }

    fn resume_of_nothing() -> Bytes {
        Bytes::from(r#"{"resume": "/nowhere/else"}"#)
    }

    #[tokio::test]
    async fn a_start_waits_for_a_session_that_said_it_aborted_to_end_rather_than_refusing_it() {
        let (app, end, _progress, _control) = daemon_with(7, Progress { state: SessionState::Aborted, ended: true, ..Progress::default() });
        ends_after(&end, Outcome::Aborted, std::time::Duration::from_millis(300));
        // Past the slot: the request's own check answers.
        let (code, body) = answer(post_sessions(State(app), resume_of_nothing()).await).await;
        assert_eq!(code, StatusCode::BAD_REQUEST, "{body}");
        assert!(body.contains("holds no dataset to resume"), "{body}");
    }

    #[tokio::test]
    async fn the_resume_button_on_a_session_that_said_it_paused_resumes_it_once_it_has_ended() {
        let (app, end, _progress, _control) = daemon_with(7, Progress { state: SessionState::Paused, ended: true, ..Progress::default() });
        ends_after(&end, Outcome::Paused("told to".into()), std::time::Duration::from_millis(300));
        let (code, body) = answer(steer(app, Command::Run).await).await;
        assert_eq!(code, StatusCode::OK, "{body}");
        let status: Status = serde_json::from_str(&body).unwrap();
        assert_ne!(status.id, 7, "the ended session was steered, not resumed: {body}");
    }

    #[tokio::test]
    async fn a_start_beside_a_running_or_processing_session_is_refused_at_once_saying_which() {
        let processing =
            Progress { state: SessionState::Complete, processing: Some(HandOff::Processing { field: "/nowhere/dataset.field".into() }), ..Progress::default() };
        for (progress, said) in [
            (Progress { state: SessionState::Capturing, ..Progress::default() }, "already running"),
            (Progress { state: SessionState::Paused, ..Progress::default() }, "already running"),
            (processing, "is processing its capture"),
        ] {
            let (app, _end, _progress, _control) = daemon_with(7, progress);
            let answered = tokio::time::timeout(std::time::Duration::from_secs(5), post_sessions(State(app), resume_of_nothing())).await;
            let (code, body) = answer(answered.expect("a refusal without waiting")).await;
            assert_eq!(code, StatusCode::CONFLICT, "{body}");
            assert!(body.contains(said), "{body}");
        }
    }

    #[tokio::test]
    async fn the_resume_button_on_a_session_paused_by_its_pause_button_reaches_it_at_once() {
        // A commanded pause does not end the session: it waits, lights off, for this.
        let (app, _end, _progress, mut control) = daemon_with(7, Progress { state: SessionState::Paused, ..Progress::default() });
        control.mark_unchanged();
        let answered = tokio::time::timeout(std::time::Duration::from_secs(5), steer(app.clone(), Command::Run)).await;
        let (code, body) = answer(answered.expect("no wait for a session that has not ended")).await;
        assert_eq!(code, StatusCode::OK, "{body}");
        let status: Status = serde_json::from_str(&body).unwrap();
        assert_eq!(status.id, 7, "{body}");
        assert!(control.has_changed().unwrap() && *control.borrow() == Command::Run);
    }
}
