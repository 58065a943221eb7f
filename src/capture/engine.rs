//! The capture session: drives the turntable, the brace and the camera through the plan,
//! and hands each bracket to a writer thread that merges it and writes it crash-safe.
//!
//! The rig moves on to the next light while the last bracket is merged and written (a
//! bounded queue between them), and while the bracket's last frame is still being read
//! out: a full bracket is taken longest exposure first, so its shortest, last frame
//! reads out while the light is switched and settles. Faults are met in proportion: a timeout or garbage is
//! retried, a vanished port is reopened, an alarm or a reset re-homes the table and
//! retakes the sample in flight, a camera or light failure is retried, and only what
//! keeps failing pauses the session, with its reason. Whatever ends the session, every
//! light is switched off, and the dataset is left resumable.

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use tokio::sync::{mpsc, watch};

use super::bracketing::next_exposure;
use super::hdr::{self, DarkStats, Sensor};
use crate::dataset::journal::{Entry, Journal};
use crate::dataset::{self, DatasetError, Manifest, PlannedSample};
use crate::devices::brace::{Brace, DmxBrace, LineBrace};
use crate::devices::camera::{check_size, Camera, CameraError, Frame, Readout};
use crate::devices::grbl::Grbl;
use crate::devices::serial::{self, BoxPort};
use crate::devices::{Device, DeviceError};
use crate::rig::config::{BraceProtocol, Bracketing};
use crate::rig::RigConfig;
use reflectrig_core::sphere::angle_between;

/// Where the two serial devices are.
#[derive(Debug, Clone)]
pub struct PortPaths {
    pub turntable: String,
    pub brace: String,
}

/// What a client may ask of a running session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    Run,
    Pause,
    Abort,
}

/// How a session ended. Every one but `Complete` leaves a resumable dataset.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// Every planned sample is on disk and journaled (checked in the journal itself).
    Complete,
    /// Stopped for a reason someone must look at (ambient light, a disk, a device).
    Paused(String),
    /// Stopped because it was told to.
    Aborted,
    /// Stopped (for `reason`, or complete), but the lights could not be switched off: a
    /// light may still be on. Someone must switch the brace off.
    LightsOn { reason: String, error: String },
}

impl Outcome {
    /// The session's state once it ended so.
    pub fn state(&self) -> SessionState {
        match self {
            Outcome::Complete => SessionState::Complete,
            Outcome::Paused(_) => SessionState::Paused,
            Outcome::Aborted => SessionState::Aborted,
            Outcome::LightsOn { .. } => SessionState::LightsOn,
        }
    }
}

/// Where a session is. Serialised in snake case (`dark_frame`) for the daemon's clients.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SessionState {
    /// Setting up: the dataset, the devices.
    #[default]
    Starting,
    /// Taking the dark bracket that calibrates the sensor.
    DarkFrame,
    Capturing,
    /// Waiting, every light off, for a resume (or stopped for a reason to look at).
    Paused,
    /// Paused or ended, but switching the lights off failed: a light may still be on.
    LightsOn,
    /// Every planned sample is on disk and journaled.
    Complete,
    /// Stopped because it was told to; resumable.
    Aborted,
    /// Ended by an error; resumable.
    Failed,
}

impl std::fmt::Display for SessionState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            SessionState::Starting => "starting",
            SessionState::DarkFrame => "dark frame",
            SessionState::Capturing => "capturing",
            SessionState::Paused => "paused",
            SessionState::LightsOn => "stopped, and a light may be on",
            SessionState::Complete => "complete",
            SessionState::Aborted => "aborted",
            SessionState::Failed => "failed",
        })
    }
}

impl SessionState {
    /// Whether a session in this state has ended and can be continued by a resume.
    pub fn resumable(self) -> bool {
        matches!(self, SessionState::Paused | SessionState::LightsOn | SessionState::Aborted | SessionState::Failed)
    }
}

/// The sample a session is taking.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Current {
    /// Sample index n = step · lights + light.
    pub index: usize,
    pub step: u32,
    pub light: u32,
}

/// The session's state, as clients and progress bars see it.
#[derive(Debug, Clone, Default)]
pub struct Progress {
    pub state: SessionState,
    pub done: usize,
    pub total: usize,
    pub current: Option<Current>,
    pub warnings: Vec<String>,
    pub paused_reason: Option<String>,
    /// Why the lights could not be switched off, when they could not.
    pub lights_off_error: Option<String>,
    /// What the `[processing]` hand-off of a completed capture is doing or did.
    pub processing: Option<HandOff>,
    /// The session has ended (`state` is its outcome's) and heeds no more commands; what
    /// is left is closing: the dataset's release and the rig's. A commanded pause is not
    /// an end: that session waits, lights off, for a resume.
    pub ended: bool,
}

/// The `[processing]` hand-off of a completed capture, as the daemon reports it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum HandOff {
    /// Processing here, into `field`.
    Processing { field: std::path::PathBuf },
    /// Processed here.
    Processed { field: std::path::PathBuf, seconds: f64 },
    /// Submitted to Slurm: the shards' job array and the merge's job.
    Submitted { array_job: String, merge_job: String, field: std::path::PathBuf, parts: std::path::PathBuf },
    /// It failed; the dataset is complete and can be processed again, with `again`.
    Failed { error: String, again: String },
    /// An abort (or SIGINT, SIGTERM) stopped it; nothing was written, and the dataset is
    /// complete and can be processed again, with `again`.
    Stopped { again: String },
}

#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    /// The dataset could not be set up or read.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// A device could not be brought up at the start.
    #[error("{0}; {advice}", advice = device_advice(.0))]
    Device(#[from] DeviceError),
    /// The camera failed at the start (the dark frame).
    #[error("camera: {0}")]
    Camera(#[from] CameraError),
    /// The session's task panicked (a bug). The lights were then switched off over a
    /// fresh connection to the brace, unless `lights_off` says that failed too.
    #[error("the capture session failed unexpectedly ({message}); lights off: {}", if *.lights_off { "yes" } else { "FAILED, switch them off by hand" })]
    Panicked { message: String, lights_off: bool },
}

/// What to do about a device that did not come up: a path that is no port will never be
/// one, whatever is plugged in.
fn device_advice(e: &DeviceError) -> &'static str {
    match e {
        DeviceError::NotAPort { .. } => "give the device's port in the config",
        _ => "check the port and that the device is powered, then try again",
    }
}

#[derive(Debug)]
enum SampleError {
    Device(DeviceError),
    Camera(CameraError),
    LightDark(u32),
}

impl std::fmt::Display for SampleError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SampleError::Device(e) => write!(f, "{e}"),
            SampleError::Camera(e) => write!(f, "camera: {e}"),
            SampleError::LightDark(i) => write!(f, "light {i} did not come on (the frame is no brighter than the dark frame)"),
        }
    }
}

impl From<DeviceError> for SampleError {
    fn from(e: DeviceError) -> Self {
        SampleError::Device(e)
    }
}
impl From<CameraError> for SampleError {
    fn from(e: CameraError) -> Self {
        SampleError::Camera(e)
    }
}

fn now_s() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// Opens a port, retrying with bounded exponential backoff (a USB device re-enumerating
/// after a glitch takes a moment to come back).
async fn open_with_backoff(device: Device, path: &str, baud: u32) -> Result<BoxPort, DeviceError> {
    let mut delay = Duration::from_millis(50);
    let mut last = None;
    for _ in 0..9 {
        match serial::open(device, path, baud) {
            Ok(p) => return Ok(p),
            Err(e @ DeviceError::NotAPort { .. }) => return Err(e),
            Err(e) => last = Some(e),
        }
        tokio::time::sleep(delay).await;
        delay = (delay * 2).min(Duration::from_secs(4));
    }
    Err(last.unwrap_or(DeviceError::Mismatch { device, message: "could not open".into() }))
}

/// The dataset as it stands: the manifest and what is already safely written.
pub struct Prepared {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub done: BTreeMap<usize, Entry>,
    journal: Option<Journal>,
}

impl Prepared {
    /// Resolves once the dataset's lock is released, by whichever thread then holds it.
    fn released(&self) -> impl std::future::Future<Output = ()> + Send + 'static {
        let journal = self.journal.as_ref().map(Journal::released);
        async move {
            if let Some(released) = journal {
                released.await;
            }
        }
    }

    /// A new dataset in an empty (or new) folder: manifest first.
    pub fn create(config: &RigConfig, config_toml: &str, dir: &Path) -> Result<Prepared, DatasetError> {
        let lock = dataset::create(dir)?;
        let (w, h) = config.simulated_image_size().unwrap_or((0, 0));
        let manifest = Manifest::plan(config, config_toml, w, h);
        manifest.write(dir)?;
        let (journal, done) = Journal::open(dir, &manifest, lock)?;
        Ok(Prepared { dir: dir.to_path_buf(), manifest, done, journal: Some(journal) })
    }

    /// An interrupted dataset: its manifest must match `config`; journaled files are
    /// checked (size and header always, sha256 when `verify`) and what is missing or bad is
    /// taken again.
    pub fn resume(config: &RigConfig, dir: &Path, verify: bool) -> Result<Prepared, DatasetError> {
        let lock = dataset::lock(dir)?;
        let manifest = Manifest::read(dir)?;
        manifest.check_config(dir, config)?;
        dataset::remove_leftovers(dir);
        // A samples folder deleted by hand is made again; its samples are retaken.
        std::fs::create_dir_all(dir.join(dataset::SAMPLES)).map_err(|source| DatasetError::Write { path: dir.join(dataset::SAMPLES), source })?;
        let (journal, mut done) = Journal::open(dir, &manifest, lock)?;
        done.retain(|_, e| {
            let path = dir.join(&e.file);
            let sound = match std::fs::metadata(&path) {
                Ok(m) if m.len() == e.size => {
                    dataset::sample_header_ok(&path, manifest.width, manifest.height)
                        && (!verify || std::fs::read(&path).map(|b| dataset::sha256_hex(&b) == e.sha256).unwrap_or(false))
                }
                _ => false,
            };
            if !sound && path.exists() {
                tracing::warn!("{}: damaged; it is taken again", path.display());
            }
            sound
        });
        Ok(Prepared { dir: dir.to_path_buf(), manifest, done, journal: Some(journal) })
    }

    pub fn todo(&self) -> Vec<PlannedSample> {
        self.manifest.sample.iter().filter(|s| !self.done.contains_key(&s.index)).cloned().collect()
    }
}

/// A sample's frames as taken, by exposure index; the last may still be reading out.
struct Taken {
    frames: Vec<(usize, Frame)>,
    reading: Option<(usize, Readout)>,
}

impl Taken {
    /// Every frame with its index in the bracket, shortest exposure first, once the last
    /// is read out and checked to be of the dataset's `size`.
    async fn frames(mut self, size: (usize, usize)) -> Result<Vec<(usize, Frame)>, CameraError> {
        if let Some((j, readout)) = self.reading {
            let frame = readout.frame().await?;
            check_size(&frame, size)?;
            self.frames.push((j, frame));
        }
        self.frames.sort_by_key(|(j, _)| *j);
        Ok(self.frames)
    }
}

/// A sample taken whose last frame may still be reading out: it goes to the writer once
/// the next sample has been taken, so the rig never waits for a readout.
struct Pending {
    planned: PlannedSample,
    taken: Taken,
    started: f64,
    retries: u32,
    warnings: Vec<String>,
}

/// Why a sample could not be handed to the writer.
enum NotSent {
    /// Its last frame came out of readout unusable: take the sample again.
    Retake(PlannedSample, String),
    /// The writer has stopped: pause.
    Stop(String),
}

impl Pending {
    /// Hands the sample to the writer once its last frame is read out.
    async fn send(self, queue: &mpsc::Sender<Bracket>, size: (usize, usize)) -> Result<(), NotSent> {
        let frames = match self.taken.frames(size).await {
            Ok(frames) => frames,
            Err(e) => return Err(NotSent::Retake(self.planned, format!("the frame read out was unusable ({e})"))),
        };
        let (exposures, frames) = frames.into_iter().unzip();
        let bracket = Bracket { planned: self.planned, frames, exposures, started: self.started, retries: self.retries, warnings: self.warnings };
        queue.send(bracket).await.map_err(|_| NotSent::Stop("the dataset writer stopped".to_string()))
    }
}

struct Bracket {
    planned: PlannedSample,
    frames: Vec<Frame>,
    /// Each frame's index in the bracket.
    exposures: Vec<usize>,
    started: f64,
    retries: u32,
    warnings: Vec<String>,
}

/// The writer thread: merge, encode, write, journal, in order. Its first error stops it
/// and is kept for the engine, which pauses.
fn spawn_writer(
    mut journal: Journal,
    dir: PathBuf,
    sensor: Sensor,
    keep_raw: bool,
    depth: usize,
    failed: Arc<Mutex<Option<String>>>,
    written: watch::Sender<usize>,
) -> std::io::Result<(mpsc::Sender<Bracket>, std::thread::JoinHandle<()>)> {
    let (tx, mut rx) = mpsc::channel::<Bracket>(depth);
    let handle = std::thread::Builder::new().name("dataset-writer".into()).spawn(move || {
        // The writer only has to keep pace on average (the queue absorbs the rest);
        // the rig's own loop must never wait for a core behind it.
        // SAFETY: setpriority on this thread's own id; no memory is touched.
        unsafe {
            nix::libc::setpriority(nix::libc::PRIO_PROCESS, nix::libc::gettid() as nix::libc::id_t, 10);
        }
        while let Some(b) = rx.blocking_recv() {
            crate::dataset::fault_injection::writer_sample();
            let used: Vec<f64> = b.frames.iter().map(|f| f.exposure_s).collect();
            let result = hdr::merge(&b.frames, &sensor, b.planned.channel_irradiance())
                .map_err(|e| format!("cannot develop sample {}: {e}", b.planned.index))
                .and_then(|merged| {
                    // The RAW files first: a sample on disk always has them beside it.
                    if keep_raw {
                        keep_raw_files(&dir, &b).map_err(|e| e.to_string())?;
                    }
                    let bytes = dataset::encode_sample(&merged, &b.planned, &used).map_err(|e| format!("cannot encode sample {}: {e}", b.planned.index))?;
                    Ok((merged, bytes))
                })
                .and_then(|(merged, bytes)| {
                    let path = dir.join(&b.planned.file);
                    dataset::write_atomic(&path, &bytes).map_err(|e| e.to_string())?;
                    let mut warnings = b.warnings.clone();
                    if merged.clipped_pixels() > 0 {
                        warnings.push(format!("{} pixels clipped in every exposure", merged.clipped_pixels()));
                    }
                    let entry = Entry {
                        index: b.planned.index,
                        file: b.planned.file.clone(),
                        size: bytes.len() as u64,
                        sha256: dataset::sha256_hex(&bytes),
                        exposures_s: used.clone(),
                        clipped_pixels: merged.clipped_pixels(),
                        started: b.started,
                        finished: now_s(),
                        retries: b.retries,
                        warnings,
                        noise_floor_dn: Some(sensor.noise_floor_dn),
                    };
                    journal.append(&entry).map_err(|e| e.to_string())
                });
            match result {
                Ok(()) => written.send_modify(|n| *n += 1),
                Err(e) => {
                    *failed.lock().unwrap_or_else(|p| p.into_inner()) = Some(e);
                    return;
                }
            }
        }
    })?;
    Ok((tx, handle))
}

/// Writes a bracket's RAW files (those its frames came from; none for frames without one)
/// under `raw/`, each atomically, named by sample and exposure.
fn keep_raw_files(dir: &Path, b: &Bracket) -> Result<(), dataset::DatasetError> {
    for (frame, &j) in b.frames.iter().zip(&b.exposures) {
        let Some(file) = frame.mosaic().and_then(|m| m.file.as_ref()) else { continue };
        let path = dir.join(dataset::raw_file(b.planned.index, j, &file.extension));
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| dataset::DatasetError::Write { path: parent.to_path_buf(), source: e })?;
        }
        dataset::write_atomic(&path, &file.bytes)?;
    }
    Ok(())
}

/// The devices of one session (and of the bracketing study, which drives a dry run's
/// rig as a session does).
pub(crate) struct Rig<C> {
    config: Arc<RigConfig>,
    paths: PortPaths,
    pub(crate) turntable: Grbl<BoxPort>,
    pub(crate) brace: Brace<BoxPort>,
    pub(crate) camera: C,
    /// Where the table stands, when that is known.
    at_deg: Option<f64>,
}

impl<C: Camera> Rig<C> {
    /// Opens the ports and starts the devices (the bracketing study's dry run; a session
    /// opens the ports apart, so that an abort may end their retries).
    #[cfg(feature = "simulated-rig")]
    pub(crate) async fn connect(config: Arc<RigConfig>, paths: PortPaths, camera: C) -> Result<Rig<C>, DeviceError> {
        let ports = Self::open_ports(&config, &paths).await?;
        Self::start(config, paths, ports, camera).await
    }

    /// Opens both ports, each retried while it is missing; nothing is sent, so this may be
    /// abandoned at any point.
    async fn open_ports(config: &RigConfig, paths: &PortPaths) -> Result<(Grbl<BoxPort>, Brace<BoxPort>), DeviceError> {
        Ok((Self::open_turntable(config, paths).await?, Self::open_brace(config, paths).await?))
    }

    /// Starts the devices on their open ports: the brace (every light off), then the table.
    async fn start(config: Arc<RigConfig>, paths: PortPaths, (turntable, brace): (Grbl<BoxPort>, Brace<BoxPort>), camera: C) -> Result<Rig<C>, DeviceError> {
        let mut rig = Rig { config, paths, turntable, brace, camera, at_deg: None };
        rig.brace.start().await?;
        rig.turntable.start().await?;
        rig.at_deg = Some(0.0);
        Ok(rig)
    }

    async fn open_turntable(config: &RigConfig, paths: &PortPaths) -> Result<Grbl<BoxPort>, DeviceError> {
        let t = &config.turntable;
        let port = open_with_backoff(Device::Turntable, &paths.turntable, t.baud).await?;
        Ok(Grbl::new(port, t.reply_timeout, t.move_timeout, t.startup))
    }

    async fn open_brace(config: &RigConfig, paths: &PortPaths) -> Result<Brace<BoxPort>, DeviceError> {
        let port = open_with_backoff(Device::Brace, &paths.brace, config.brace.baud).await?;
        Ok(brace_driver(config, port))
    }

    /// A bracket with every light off.
    pub(crate) async fn dark_bracket(&mut self) -> Result<Vec<Frame>, CameraError> {
        let mut frames = Vec::new();
        for t in self.config.camera.exposures.clone() {
            frames.push(self.camera.capture(t.as_secs_f64()).await?);
        }
        Ok(frames)
    }

    /// Whether the camera's body hides this light from the object.
    fn camera_blocks(&self, s: &PlannedSample) -> bool {
        let cam = self.config.camera.direction;
        // A margin for the calibration: near the edge the frame may or may not be dark.
        angle_between(cam, s.direction).to_degrees() < self.config.camera.blocked_radius_deg + 1.0
    }

    /// Takes one sample's bracket; `None` when told to abort in the middle of it.
    async fn take(
        &mut self,
        s: &PlannedSample,
        size: (usize, usize),
        dark: &[Frame],
        dark_stats: DarkStats,
        sensor: &Sensor,
        control: &watch::Receiver<Command>,
    ) -> Result<Option<Taken>, SampleError> {
        if self.at_deg != Some(s.table_deg) {
            self.at_deg = None;
            self.turntable.move_to(s.table_deg).await?;
            self.at_deg = Some(s.table_deg);
        }
        self.brace.set(s.light, self.config.brace.level).await?;
        tokio::time::sleep(self.config.brace.settle).await;
        let exposures: Vec<f64> = self.config.camera.exposures.iter().map(|t| t.as_secs_f64()).collect();
        let n = exposures.len();
        let mut taken = Taken { frames: Vec::with_capacity(n), reading: None };
        loop {
            let next = match self.config.capture.bracketing {
                // Longest first: the light check has it early, and the shortest, last, is
                // read out while the rig moves on to the next light.
                Bracketing::Full => (taken.frames.len() < n).then(|| n - 1 - taken.frames.len()),
                Bracketing::Adaptive => next_exposure(n, &taken.frames, sensor),
            };
            let Some(j) = next else { break };
            if *control.borrow() == Command::Abort {
                self.brace.set(s.light, 0).await?;
                return Ok(None);
            }
            let last = self.config.capture.bracketing == Bracketing::Full && j == 0 && n > 1;
            if last {
                taken.reading = Some((j, self.camera.expose(exposures[j]).await?));
                break;
            }
            let frame = self.camera.capture(exposures[j]).await?;
            check_size(&frame, size)?;
            taken.frames.push((j, frame));
        }
        self.brace.set(s.light, 0).await?;
        if let Some((j, longest)) = taken.frames.iter().max_by_key(|(j, _)| *j) {
            if !self.camera_blocks(s) && !hdr::shows_light(longest, &dark[*j], dark_stats.sigma_dn) {
                return Err(SampleError::LightDark(s.light));
            }
        }
        Ok(Some(taken))
    }

    /// Puts the rig back in order after a failed attempt, as the failure calls for.
    async fn recover(&mut self, error: &SampleError) -> Result<(), DeviceError> {
        match error {
            SampleError::Device(e) if e.needs_reopen() => {
                if e.device() == Device::Brace {
                    self.reopen_brace().await?;
                } else {
                    // A controller on a port that came back has rebooted: home it.
                    self.at_deg = None;
                    let t = &self.config.turntable;
                    // Let go of the old port first: a serial port opens exclusively.
                    self.turntable = Grbl::new(serial::disconnected(), t.reply_timeout, t.move_timeout, t.startup);
                    self.turntable = Self::open_turntable(&self.config, &self.paths).await?;
                    self.turntable.rehome().await?;
                    self.at_deg = Some(0.0);
                }
            }
            SampleError::Device(e) if e.loses_position() => {
                self.at_deg = None;
                self.turntable.rehome().await?;
                self.at_deg = Some(0.0);
            }
            SampleError::Device(DeviceError::Timeout { device, .. } | DeviceError::Refused { device, .. }) => {
                if *device == Device::Turntable {
                    // It may or may not have moved: find out by moving again.
                    self.at_deg = None;
                    self.turntable.resync().await?;
                } else {
                    self.brace.resync().await?;
                }
            }
            SampleError::Device(_) => {}
            SampleError::Camera(_) => tokio::time::sleep(Duration::from_millis(100)).await,
            SampleError::LightDark(_) => {}
        }
        self.brace.off().await
    }

    /// Reopens the brace's port and starts the brace again (which switches it off).
    async fn reopen_brace(&mut self) -> Result<(), DeviceError> {
        // Let go of the old connection first: a serial port opens exclusively, so while
        // it is held the new one would be refused.
        self.brace = brace_driver(&self.config, serial::disconnected());
        self.brace = Self::open_brace(&self.config, &self.paths).await?;
        self.brace.start().await
    }

    /// Switches every light off, reopening the brace's port once if it has to.
    async fn lights_off(&mut self) -> Result<(), DeviceError> {
        if self.brace.off().await.is_ok() {
            return Ok(());
        }
        self.reopen_brace().await
    }

    /// [`Rig::lights_off`], tried again with growing pauses (as the emergency path's
    /// reopening does) until it works or the tries run out; every failure is logged.
    async fn lights_off_retrying(&mut self) -> Result<(), DeviceError> {
        let mut delay = Duration::from_millis(100);
        let mut tries = 0;
        loop {
            match self.lights_off().await {
                Ok(()) => return Ok(()),
                Err(e) if tries >= LIGHTS_OFF_RETRIES => {
                    tracing::error!("could not switch the lights off ({e}); gave up after {} tries", tries + 1);
                    return Err(e);
                }
                Err(e) => tracing::warn!("could not switch the lights off ({e}); trying again in {delay:?}"),
            }
            tokio::time::sleep(delay).await;
            delay = (delay * 2).min(Duration::from_secs(4));
            tries += 1;
        }
    }
}

/// Further tries to switch the lights off after the first fails.
const LIGHTS_OFF_RETRIES: u32 = 5;

/// Switches every light off with a fresh connection: for when a session died without
/// doing it (a panic, or a controller killed outright: `reflectrig lights-off`).
pub async fn emergency_lights_off(config: &RigConfig, brace_path: &str) -> Result<(), DeviceError> {
    let port = open_with_backoff(Device::Brace, brace_path, config.brace.baud).await?;
    brace_driver(config, port).off().await
}

/// The brace driver the config's protocol calls for, on an open port.
fn brace_driver(config: &RigConfig, port: BoxPort) -> Brace<BoxPort> {
    match config.brace.protocol {
        BraceProtocol::Line => Brace::Line(LineBrace::new(port, config.brace.reply_timeout, config.rig.lights)),
        BraceProtocol::EnttecDmx => Brace::Dmx(DmxBrace::new(port, config.rig.lights)),
    }
}

/// [`run`] in a task of its own: a panic anywhere in the session still ends with every
/// light off (switched over a fresh connection) and is reported as an error.
pub async fn run_guarded<C: Camera + 'static>(
    config: Arc<RigConfig>,
    prepared: Prepared,
    camera: C,
    paths: PortPaths,
    control: watch::Receiver<Command>,
    progress: watch::Sender<Progress>,
) -> Result<Outcome, CaptureError> {
    let brace_path = paths.brace.clone();
    let released = prepared.released();
    let session = tokio::spawn(run(config.clone(), prepared, camera, paths, control, progress));
    match session.await {
        Ok(result) => result,
        Err(e) => {
            let message = match e.try_into_panic() {
                Ok(panic) => panic_message(panic.as_ref()),
                Err(e) => e.to_string(),
            };
            let off = emergency_lights_off(&config, &brace_path).await;
            if let Err(e) = &off {
                tracing::error!("could not switch the lights off after the session failed: {e}");
            }
            // The writer thread outlives the session: it still writes what was queued and
            // holds the dataset's lock until then, so a resume at once would be refused.
            released.await;
            Err(CaptureError::Panicked { message, lights_off: off.is_ok() })
        }
    }
}

/// Runs a session on a prepared dataset until it completes, pauses or is aborted.
pub async fn run<C: Camera>(
    config: Arc<RigConfig>,
    mut prepared: Prepared,
    camera: C,
    paths: PortPaths,
    mut control: watch::Receiver<Command>,
    progress: watch::Sender<Progress>,
) -> Result<Outcome, CaptureError> {
    let total = prepared.manifest.sample.len();
    let todo = prepared.todo();
    progress.send_modify(|p| {
        p.state = SessionState::Starting;
        p.total = total;
        p.done = total - todo.len();
    });
    // An abort given before the session, or while a missing port is retried (some 14 s),
    // ends it at once: the abort is looked at first (`biased`), then the ports.
    let ports = tokio::select! {
        biased;
        () = abort_requested(&mut control) => {
            progress.send_modify(|p| {
                p.state = SessionState::Aborted;
                p.ended = true;
            });
            return Ok(Outcome::Aborted);
        }
        ports = Rig::<C>::open_ports(&config, &paths) => ports?,
    };
    // An abort while the devices start (the table homing, up to its move timeout) ends the
    // session too. The brace may have been cut short mid-command, so its lights go off over
    // a fresh connection; the table finishes its homing on its own.
    let brace_path = paths.brace.clone();
    let started = tokio::select! {
        biased;
        () = abort_requested(&mut control) => None,
        rig = Rig::start(config.clone(), paths, ports, camera) => Some(rig?),
    };
    let (outcome, off) = match started {
        Some(mut rig) => {
            let outcome = session(&config, &mut prepared, &mut rig, todo, &mut control, &progress).await;
            (outcome, rig.lights_off_retrying().await)
        }
        None => (Ok(Outcome::Aborted), emergency_lights_off(&config, &brace_path).await),
    };
    let mut outcome = outcome?;
    if let Err(e) = off {
        let reason = match outcome {
            Outcome::Complete => "the capture is complete".to_string(),
            Outcome::Paused(r) | Outcome::LightsOn { reason: r, .. } => r,
            Outcome::Aborted => "aborted".to_string(),
        };
        outcome = Outcome::LightsOn { reason, error: e.to_string() };
    }
    progress.send_modify(|p| {
        p.state = outcome.state();
        p.ended = true;
        p.current = None;
        match &outcome {
            Outcome::Paused(r) => p.paused_reason = Some(r.clone()),
            Outcome::LightsOn { reason, error } => {
                p.paused_reason = Some(reason.clone());
                p.lights_off_error = Some(error.clone());
            }
            Outcome::Complete | Outcome::Aborted => {}
        }
    });
    Ok(outcome)
}

/// Resolves once `control` says abort; never, if its sender is gone without saying so.
async fn abort_requested(control: &mut watch::Receiver<Command>) {
    while *control.borrow_and_update() != Command::Abort {
        if control.changed().await.is_err() {
            std::future::pending::<()>().await;
        }
    }
}

async fn session<C: Camera>(
    config: &RigConfig,
    prepared: &mut Prepared,
    rig: &mut Rig<C>,
    todo: Vec<PlannedSample>,
    control: &mut watch::Receiver<Command>,
    progress: &watch::Sender<Progress>,
) -> Result<Outcome, CaptureError> {
    let cam = &config.camera;
    let black = f64::from(cam.black_level);
    progress.send_modify(|p| p.state = SessionState::DarkFrame);
    let dark = rig.dark_bracket().await?;
    // An abort while starting ends the session here, before any light comes on.
    if *control.borrow() == Command::Abort {
        return Ok(Outcome::Aborted);
    }
    let Some(longest) = dark.len().checked_sub(1) else {
        return Ok(Outcome::Paused("the bracket has no exposure; check [camera] exposures_s".into()));
    };
    if let Some(bad) = dark.iter().find_map(|f| check_size(f, (dark[0].width, dark[0].height)).err()) {
        return Ok(Outcome::Paused(format!("the dark bracket's frames differ in size ({bad}); check the camera's image size setting")));
    }
    let stats = hdr::dark_stats(&dark[longest], black);
    let mut range = f64::from(cam.saturation_level) - black;
    if let Some(m) = dark[longest].mosaic() {
        // RAW frames bring their own levels, and must be developable before any light comes on.
        range = m.white - m.black.iter().sum::<f64>() / 4.0;
        if let Err(e) = cam.develop.rgb_from_camera(m.camera_from_xyz) {
            return Ok(Outcome::Paused(e.to_string()));
        }
    }
    if stats.mean_dn / range > config.capture.ambient_limit {
        return Ok(Outcome::Paused(format!(
            "too much ambient light: the dark frame at {} s reads {:.2} % of the sensor's range (limit {:.2} %); darken the room, then resume",
            cam.exposures[longest].as_secs_f64(),
            100.0 * stats.mean_dn / range,
            100.0 * config.capture.ambient_limit
        )));
    }
    if prepared.manifest.width == 0 {
        prepared.manifest.width = dark[0].width;
        prepared.manifest.height = dark[0].height;
        prepared.manifest.write(&prepared.dir)?;
    }
    let size = (prepared.manifest.width, prepared.manifest.height);
    if (dark[0].width, dark[0].height) != size {
        return Ok(Outcome::Paused(format!(
            "the camera gives {} × {} frames but the dataset is {} × {}; check the camera's image size setting",
            dark[0].width, dark[0].height, prepared.manifest.width, prepared.manifest.height
        )));
    }
    let sensor = Sensor::from_dark(config, &stats);
    let failed = Arc::new(Mutex::new(None::<String>));
    let (written_tx, written_rx) = watch::channel(0usize);
    let done_before = prepared.done.len();
    let Some(journal) = prepared.journal.take() else {
        return Ok(Outcome::Paused("the dataset's journal is already in use by another session".into()));
    };
    let (queue, writer) =
        match spawn_writer(journal, prepared.dir.clone(), sensor, config.capture.keep_raw, config.capture.queue_depth, failed.clone(), written_tx) {
            Ok(w) => w,
            Err(e) => return Ok(Outcome::Paused(format!("cannot start the dataset writer ({e}); free some memory or processes, then resume"))),
        };
    let writer_failed = || failed.lock().unwrap_or_else(|p| p.into_inner()).clone();
    let disk_advice = |e: String| format!("{e}; free the space or fix the disk, then resume");
    let mut outcome = Outcome::Complete;
    let mut work = Work { todo: todo.into(), retakes: BTreeMap::new(), retries: config.capture.retries };
    let mut pending: Option<Pending> = None;
    // The outcome to stop with when a hand-over to the writer fails.
    let not_sent = |e: String| Outcome::Paused(writer_failed().map_or(e, disk_advice));
    'samples: while let Some(s) = work.todo.pop_front() {
        if let Some(e) = writer_failed() {
            outcome = Outcome::Paused(disk_advice(e));
            break;
        }
        loop {
            match *control.borrow_and_update() {
                Command::Run => break,
                Command::Abort => {
                    outcome = Outcome::Aborted;
                    break 'samples;
                }
                Command::Pause => {}
            }
            let off = rig.lights_off_retrying().await;
            // What was taken is written while the session waits.
            if let Some(p) = pending.take() {
                if let Err(e) = work.hand_over(p, &queue, size).await {
                    outcome = not_sent(e);
                    break 'samples;
                }
            }
            progress.send_modify(|p| match &off {
                Ok(()) => {
                    p.state = SessionState::Paused;
                    p.lights_off_error = None;
                }
                Err(e) => {
                    p.state = SessionState::LightsOn;
                    p.lights_off_error = Some(e.to_string());
                }
            });
            // While it waits, the samples still being written count as they land.
            let mut written = written_rx.clone();
            loop {
                tokio::select! {
                    changed = control.changed() => {
                        if changed.is_err() {
                            outcome = Outcome::Aborted;
                            break 'samples;
                        }
                        break;
                    }
                    Ok(()) = written.changed() => progress.send_modify(|p| p.done = done_before + *written.borrow_and_update()),
                }
            }
        }
        progress.send_modify(|p| {
            p.state = SessionState::Capturing;
            p.lights_off_error = None;
            p.current = Some(Current { index: s.index, step: s.step, light: s.light });
            p.done = done_before + *written_rx.borrow();
        });
        let started = now_s();
        let mut warnings = Vec::new();
        let mut taken = None;
        for attempt in 0..=config.capture.retries {
            match rig.take(&s, size, &dark, stats, &sensor, control).await {
                Ok(Some(t)) => {
                    taken = Some((t, attempt));
                    break;
                }
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!("sample {} (step {}, light {}), attempt {}: {e}", s.index, s.step, s.light, attempt + 1);
                    warnings.push(e.to_string());
                    // An abort while the rig is put back in order (a vanished port retried
                    // for some 14 s, a table homed) ends the attempts at once; the lights
                    // go off as the session ends, over a reopened port if need be.
                    let recovered = tokio::select! {
                        biased;
                        () = abort_requested(control) => break,
                        recovered = rig.recover(&e) => recovered,
                    };
                    if let Err(r) = recovered {
                        warnings.push(format!("recovery failed: {r}"));
                    }
                }
            }
        }
        if *control.borrow() == Command::Abort {
            outcome = Outcome::Aborted;
            break;
        }
        let Some((taken, retries)) = taken else {
            outcome = Outcome::Paused(format!(
                "sample {} (step {}, light {}) failed {} times; last: {}",
                s.index,
                s.step,
                s.light,
                config.capture.retries + 1,
                warnings.last().map(String::as_str).unwrap_or("?")
            ));
            break;
        };
        if !warnings.is_empty() {
            progress.send_modify(|p| p.warnings.push(format!("sample {}: {}", s.index, warnings.join("; "))));
        }
        // The sample before this one has long been read out: it goes to the writer now.
        let before = pending.replace(Pending { planned: s, taken, started, retries, warnings });
        if let Some(p) = before {
            if let Err(e) = work.hand_over(p, &queue, size).await {
                outcome = not_sent(e);
                break;
            }
        }
        // The last sample's readout is waited for here, so that a bad one is retaken.
        if work.todo.is_empty() {
            if let Some(p) = pending.take() {
                if let Err(e) = work.hand_over(p, &queue, size).await {
                    outcome = not_sent(e);
                    break;
                }
            }
        }
    }
    // Stopped early: what was taken is still written; a bad readout is left to a resume.
    if let Some(p) = pending.take() {
        match p.send(&queue, size).await {
            Ok(()) => {}
            Err(NotSent::Retake(planned, why)) => tracing::warn!("sample {}: {why}; a resume takes it again", planned.index),
            Err(NotSent::Stop(e)) => {
                if outcome == Outcome::Complete || outcome == Outcome::Aborted {
                    outcome = not_sent(e);
                }
            }
        }
    }
    drop(queue);
    // A writer that panicked says so here: its samples after the panic were never written.
    let joined = tokio::task::spawn_blocking(move || writer.join()).await;
    let panicked = match joined {
        Ok(Ok(())) => None,
        Ok(Err(panic)) => Some(panic_message(panic.as_ref())),
        Err(e) => Some(e.to_string()),
    };
    if let Some(message) = panicked {
        tracing::error!("the dataset writer failed: {message}");
        *failed.lock().unwrap_or_else(|p| p.into_inner()) = Some(format!("the dataset writer failed unexpectedly ({message})"));
    }
    if let Some(e) = writer_failed() {
        if outcome == Outcome::Complete || outcome == Outcome::Aborted {
            outcome = Outcome::Paused(disk_advice(e));
        }
    }
    progress.send_modify(|p| p.done = done_before + *written_rx.borrow());
    if outcome == Outcome::Complete {
        // Complete means journaled: count it in the journal, not in what was sent.
        let missing = journaled_missing(&prepared.dir, &prepared.manifest)?;
        if let Some(first) = missing.first() {
            outcome = Outcome::Paused(format!(
                "{} of {} planned samples are not journaled (first: {first}); resume to take them",
                missing.len(),
                prepared.manifest.sample.len()
            ));
        }
    }
    Ok(outcome)
}

/// The samples still to take, in order, and the retakes of unusable readouts.
struct Work {
    todo: VecDeque<PlannedSample>,
    /// How often each sample's readout was unusable.
    retakes: BTreeMap<usize, u32>,
    retries: u32,
}

impl Work {
    /// Hands a sample to the writer. One whose last frame came out of readout unusable
    /// goes back to the front of the queue, to be taken again, up to `retries` times.
    /// `Err` is the reason to stop.
    async fn hand_over(&mut self, pending: Pending, queue: &mpsc::Sender<Bracket>, size: (usize, usize)) -> Result<(), String> {
        match pending.send(queue, size).await {
            Ok(()) => Ok(()),
            Err(NotSent::Stop(e)) => Err(e),
            Err(NotSent::Retake(planned, why)) => {
                let n = self.retakes.entry(planned.index).or_insert(0);
                *n += 1;
                if *n > self.retries {
                    return Err(format!("sample {} (step {}, light {}): {why}, {n} times", planned.index, planned.step, planned.light));
                }
                tracing::warn!("sample {} (step {}, light {}): {why}; taking it again", planned.index, planned.step, planned.light);
                self.todo.push_front(planned);
                Ok(())
            }
        }
    }
}

/// The planned samples that the dataset's journal does not hold, by index.
fn journaled_missing(dir: &Path, manifest: &Manifest) -> Result<Vec<usize>, DatasetError> {
    let done = Journal::entries(dir, manifest)?;
    Ok(manifest.sample.iter().map(|s| s.index).filter(|n| !done.contains_key(n)).collect())
}

/// The text of a panic's payload.
fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| panic.downcast_ref::<String>().cloned()).unwrap_or_else(|| "a panic".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A port path naming a file or a folder was retried for 14 s before its error.
    #[tokio::test(start_paused = true)]
    async fn a_port_that_is_a_file_or_a_folder_is_refused_at_once_and_a_missing_one_retried() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("port");
        std::fs::write(&file, "").unwrap();
        for (path, what) in [(file.to_str().unwrap(), "a regular file"), (dir.path().to_str().unwrap(), "a folder")] {
            let started = tokio::time::Instant::now();
            let e = open_with_backoff(Device::Turntable, path, 115_200).await.err().expect("opened");
            assert!(matches!(e, DeviceError::NotAPort { .. }) && e.to_string().contains(what), "{e}");
            assert_eq!(started.elapsed(), Duration::ZERO, "{path} was retried");
            // No advice to check that the device is powered: the path will never be one.
            let said = CaptureError::from(e).to_string();
            assert!(said.contains("give the device's port") && !said.contains("powered"), "{said}");
        }
        // A port that is not there (yet) may be a USB device coming back: retried.
        let started = tokio::time::Instant::now();
        let e = open_with_backoff(Device::Brace, dir.path().join("none").to_str().unwrap(), 115_200).await.err().expect("opened");
        assert!(matches!(e, DeviceError::Open { .. }), "{e}");
        assert!(started.elapsed() > Duration::from_secs(5));
    }
}
