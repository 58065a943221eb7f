//! The dataset on disk (DESIGN.md, dataset): `manifest.toml` written first (the config
//! snapshot and the `plan`), sample EXRs written crash-safe, the `journal` of what is
//! safely written, and what resume needs to trust them; `read` gives the samples back to
//! processing, `import` makes a dataset of another rig's images. Capture writes it,
//! processing reads it; nothing here knows of either.
//!
//! A file is written to a temporary name, fsync'd, renamed and its directory fsync'd, so
//! a crash leaves either the old file or the new one, never half of one. A sample file
//! holds nothing that depends on when it was taken: resumed and uninterrupted captures
//! write the same bytes.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::rig::{DirectionSet, RigConfig};

pub mod fault_injection;
pub mod import;
pub mod inflate;
pub mod journal;
pub mod plan;
pub mod read;
pub mod synthetic;
pub mod unfinished;

pub const MANIFEST: &str = "manifest.toml";
pub const JOURNAL: &str = "journal.jsonl";
pub const SAMPLES: &str = "samples";
/// The kept RAW files (`[capture] keep_raw`): `raw/NNNN-E.<suffix>`, sample and exposure.
pub const RAW: &str = "raw";
pub const CLASSES: &str = "classes.png";
const FORMAT: &str = "reflectrig-dataset";
const VERSION: u32 = 1;

/// A merged sample: RGB interleaved f32, and a per-pixel mask of channels clipped in every
/// exposure (bit 0 red, bit 1 green, bit 2 blue).
#[derive(Debug, Clone, PartialEq)]
pub struct Merged {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<f32>,
    pub clipped: Vec<u8>,
}

impl Merged {
    pub fn clipped_pixels(&self) -> usize {
        self.clipped.iter().filter(|&&m| m != 0).count()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file of the dataset could not be written (disk full, permissions, a vanished disk).
    #[error("cannot write {}: {source}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A file of the dataset could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The manifest is not one this version writes.
    #[error("{}: not a reflectrig dataset manifest: {message}", path.display())]
    Manifest { path: PathBuf, message: String },
    /// The rig config differs from the dataset's in something that changes the data.
    #[error("the rig config differs from the one {} was captured with:\n{}\n{}", dir.display(), differences.join("\n"), if *own {
        "the config is the manifest's own, so manifest.toml was edited since the capture (or another version of reflectrig records it otherwise): restore it, or capture into a new folder"
    } else {
        "resume with the dataset's own config (leave out --config) or capture into a new folder"
    })]
    ConfigDiffers { dir: PathBuf, differences: Vec<String>, own: bool },
    /// The output folder already holds a dataset.
    #[error("{} already holds a dataset; continue it with `reflectrig capture --resume {}`, or choose an empty folder", dir.display(), dir.display())]
    NotEmpty { dir: PathBuf },
    /// The output folder holds files that are not a dataset's.
    #[error("{} is not empty (it holds {entry}); choose an empty or a new folder", dir.display())]
    FolderNotEmpty { dir: PathBuf, entry: String },
    /// The output folder's name is taken by a file.
    #[error("{} is a file, not a folder; choose an empty or a new folder", dir.display())]
    NotAFolder { dir: PathBuf },
    /// The output folder is inside another dataset.
    #[error("{} is inside the dataset {}; choose a folder outside it", dir.display(), dataset.display())]
    InsideDataset { dir: PathBuf, dataset: PathBuf },
    /// Another process writes the dataset.
    #[error("{} is being written by process {pid}; wait for it to end (or stop it), then try again", dir.display())]
    Locked { dir: PathBuf, pid: String },
    /// The path given as a dataset is none: missing, a file, or a folder without a
    /// manifest.
    #[error("{}: {why}; give a dataset: a capture's folder, or one made by `reflectrig import`", dir.display())]
    NotADataset { dir: PathBuf, why: String },
    /// The journal holds a line that is not a finished sample of the plan.
    #[error("{}:{line}: {message}; the journal was damaged: restore it, or capture into a new folder", path.display())]
    Journal { path: PathBuf, line: usize, message: String },
}

impl DatasetError {
    /// Whether the request is what must change: an output folder that is taken, a file or
    /// inside a dataset, or a rig config that differs from the dataset's. A damaged or
    /// missing dataset, a lock or a disk is not.
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            DatasetError::NotEmpty { .. }
                | DatasetError::FolderNotEmpty { .. }
                | DatasetError::NotAFolder { .. }
                | DatasetError::InsideDataset { .. }
                | DatasetError::ConfigDiffers { own: false, .. }
        )
    }
}

/// The lock file a dataset's one writer holds, with its process id in it.
pub const LOCK: &str = "writer.lock";

/// The largest manifest read (a rig of 720 steps × 512 lights plans 368,640 samples, some
/// 70 MB); beyond it a file is not a manifest.
const MAX_MANIFEST_BYTES: u64 = 256 << 20;

/// The write lock of a dataset: held by its one writer while it lives, released by the
/// kernel when the process ends however it ends, so a SIGKILL leaves no stale lock.
#[derive(Debug)]
pub struct Lock {
    // Declared first, so dropped first: the flock is gone before `held` says so.
    _file: nix::fcntl::Flock<File>,
    /// Never sent on; its receivers see it dropped once the lock is released.
    held: tokio::sync::watch::Sender<()>,
}

impl Lock {
    /// Resolves once this lock is released, wherever it then lives (the dataset writer's
    /// thread holds it through its journal, and outlives a session that panicked).
    pub fn released(&self) -> impl std::future::Future<Output = ()> + Send + 'static {
        let mut held = self.held.subscribe();
        async move { while held.changed().await.is_ok() {} }
    }
}

/// Takes the write lock of the dataset in `dir` (which must exist), or names the process
/// that holds it.
pub fn lock(dir: &Path) -> Result<Lock, DatasetError> {
    use nix::fcntl::{Flock, FlockArg};
    use std::io::Write as _;
    let path = dir.join(LOCK);
    let file = OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&path).map_err(write_error(&path))?;
    match Flock::lock(file, FlockArg::LockExclusiveNonblock) {
        Ok(mut locked) => {
            locked.set_len(0).map_err(write_error(&path))?;
            writeln!(locked, "{}", std::process::id()).map_err(write_error(&path))?;
            Ok(Lock { _file: locked, held: tokio::sync::watch::channel(()).0 })
        }
        Err((_, nix::errno::Errno::EWOULDBLOCK)) => {
            let pid = std::fs::read_to_string(&path).map(|t| t.trim().to_string()).unwrap_or_default();
            Err(DatasetError::Locked { dir: dir.to_path_buf(), pid: if pid.is_empty() { "?".into() } else { pid } })
        }
        Err((_, e)) => Err(DatasetError::Write { path, source: e.into() }),
    }
}

/// The text of a manifest: a regular file of at most [`MAX_MANIFEST_BYTES`].
fn read_manifest_text(path: &Path) -> Result<String, DatasetError> {
    use reflectrig_core::text::{read_bounded, BoundedReadError};
    read_bounded(path, MAX_MANIFEST_BYTES).map_err(|e| match e {
        BoundedReadError::Io(source) => DatasetError::Read { path: path.to_path_buf(), source },
        other => DatasetError::Manifest { path: path.to_path_buf(), message: format!("not a manifest: {other}") },
    })
}

/// One planned sample, as the manifest records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannedSample {
    pub index: usize,
    pub step: u32,
    pub light: u32,
    pub table_deg: f64,
    /// Unit vector toward the light, object frame, as used for this sample.
    pub direction: [f64; 3],
    /// The light's calibrated irradiance the sample was divided by.
    pub irradiance: f64,
    /// Each channel's irradiance relative to `irradiance` (R, G, B), when a calibration
    /// measured the light's colour; absent means 1, 1, 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub colour: Option<[f64; 3]>,
    pub file: String,
}

impl PlannedSample {
    /// The irradiance of each channel (R, G, B) that the sample was divided by.
    pub fn channel_irradiance(&self) -> [f64; 3] {
        self.colour.map_or([self.irradiance; 3], |c| c.map(|c| self.irradiance * c))
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub rig_name: String,
    pub direction_set: String,
    /// Image size; 0 until the first frame tells it (a real camera).
    pub width: usize,
    pub height: usize,
    pub exposures_s: Vec<f64>,
    pub bracketing: String,
    /// What must match for a resume: key → value, as text.
    pub data: BTreeMap<String, String>,
    /// The rig config the capture was started with, verbatim.
    pub config_toml: String,
    pub sample: Vec<PlannedSample>,
}

/// The parts of a config that change the data, so that a resume refuses any other.
pub fn fingerprint(config: &RigConfig) -> BTreeMap<String, String> {
    let mut f = BTreeMap::new();
    let set = DirectionSet::from_config(config);
    f.insert("directions".into(), set.hash());
    f.insert("rig.turntable_steps".into(), config.rig.turntable_steps.to_string());
    f.insert("rig.lights".into(), config.rig.lights.to_string());
    let irradiance: Vec<String> = config.brace.lights.iter().map(|l| format!("{}", l.irradiance)).collect();
    f.insert("brace.irradiance".into(), irradiance.join(","));
    if config.brace.lights.iter().any(|l| l.colour != [1.0; 3]) {
        // Only calibrated colours, so that datasets from before them still resume.
        let colour: Vec<String> = config.brace.lights.iter().map(|l| format!("{:?}", l.colour)).collect();
        f.insert("brace.colour".into(), colour.join(","));
    }
    f.insert("brace.level".into(), config.brace.level.to_string());
    let cam = &config.camera;
    f.insert("camera.backend".into(), format!("{:?}", cam.backend));
    f.insert("camera.exposures_s".into(), format!("{:?}", cam.exposures.iter().map(|t| t.as_secs_f64()).collect::<Vec<_>>()));
    f.insert("camera.black_level".into(), cam.black_level.to_string());
    f.insert("camera.saturation_level".into(), cam.saturation_level.to_string());
    f.insert("camera.gain".into(), format!("{}", cam.gain));
    f.insert("capture.bracketing".into(), format!("{:?}", config.capture.bracketing));
    if cam.backend == crate::rig::CameraBackend::Gphoto2 && cam.format == crate::rig::ImageFormat::Raw {
        // Only RAW captures have these, so datasets from before them still resume.
        let d = &cam.develop;
        f.insert("camera.format".into(), cam.format.name().into());
        f.insert("camera.demosaic".into(), d.demosaic.name().into());
        f.insert("camera.color_matrix".into(), format!("{:?}", d.color_matrix));
        f.insert("camera.white_balance".into(), format!("{:?}", d.white_balance));
    }
    #[cfg(feature = "simulated-rig")]
    if let Some(sim) = &config.simulator {
        // The world's description; its parts in `NOT_DATA` are set to their defaults, so
        // that they never differ, and left out when records are compared.
        let mut world = sim.clone();
        world.time_scale = 0.0;
        world.table_start_deg = 0.0;
        world.faults = Default::default();
        f.insert(SIMULATOR.into(), format!("{world:?}"));
    }
    f
}

/// The fingerprint's key of the simulated world's description (its `Debug` text).
const SIMULATOR: &str = "simulator";

/// The parts of the world's description that do not change the data: how fast it runs,
/// where the table stands at power-on (every session homes it first), and what goes wrong
/// on the way. Records from before a part was added lack it, so parts are compared only
/// without these: a dry run captured before `table_start_deg` existed still resumes.
const NOT_DATA: [&str; 3] = ["time_scale", "table_start_deg", "faults"];

/// The world's description split into its top-level `name: value` parts (commas inside
/// a nested `{…}`, `[…]` or `(…)` do not split), without the parts in [`NOT_DATA`].
fn world_parts(record: &str) -> Vec<&str> {
    let inner = record.strip_prefix("SimConfig { ").and_then(|r| r.strip_suffix(" }")).unwrap_or(record);
    let mut parts = Vec::new();
    let (mut depth, mut start) = (0i32, 0);
    for (i, b) in inner.bytes().enumerate() {
        match b {
            b'{' | b'[' | b'(' => depth += 1,
            b'}' | b']' | b')' => depth -= 1,
            b',' if depth == 0 => {
                parts.push(inner[start..i].trim());
                start = i + 1;
            }
            _ => {}
        }
    }
    parts.push(inner[start..].trim());
    parts.retain(|p| !NOT_DATA.iter().any(|n| p.strip_prefix(n).is_some_and(|r| r.starts_with(':'))));
    parts
}

/// Whether a recorded fingerprint value and the config's describe the same data.
fn same_data(key: &str, was: Option<&String>, is: Option<&String>) -> bool {
    match (was, is) {
        (Some(was), Some(is)) if key == SIMULATOR => world_parts(was) == world_parts(is),
        _ => was == is,
    }
}

/// File name of exposure `exposure` (its index in the bracket) of sample `index`, kept
/// as the camera wrote it, with its suffix.
pub fn raw_file(index: usize, exposure: usize, extension: &str) -> String {
    format!("{RAW}/{index:04}-{exposure}.{extension}")
}

/// File name of sample `index`.
pub fn sample_file(index: usize) -> String {
    format!("{SAMPLES}/{index:04}.exr")
}

impl Manifest {
    /// Where an import's images and lights came from (its `.lp`); `None` for a capture.
    /// An import holds no rig config and no plan of turntable steps × lights.
    pub fn imported_from(&self) -> Option<&str> {
        self.data.get(import::IMPORTED_FROM).map(String::as_str)
    }

    pub fn plan(config: &RigConfig, config_toml: &str, width: usize, height: usize) -> Manifest {
        let set = DirectionSet::from_config(config);
        let level = f64::from(config.brace.level) / 255.0;
        let sample = plan::order(&set)
            .into_iter()
            .map(|n| {
                let s = set.sample(n);
                PlannedSample {
                    index: n,
                    step: s.step,
                    light: s.light,
                    table_deg: set.turntable_deg(s.step),
                    direction: s.direction,
                    irradiance: config.brace.lights[s.light as usize].irradiance * level,
                    colour: Some(config.brace.lights[s.light as usize].colour).filter(|&c| c != [1.0; 3]),
                    file: sample_file(n),
                }
            })
            .collect();
        Manifest {
            format: FORMAT.into(),
            version: VERSION,
            rig_name: config.rig.name.clone(),
            direction_set: set.hash(),
            width,
            height,
            exposures_s: config.camera.exposures.iter().map(|t| t.as_secs_f64()).collect(),
            bracketing: format!("{:?}", config.capture.bracketing).to_lowercase(),
            data: fingerprint(config),
            config_toml: config_toml.to_string(),
            sample,
        }
    }

    /// The manifest of a dataset made by `import` from another rig's images: no rig
    /// config, no exposures; `data` says where it came from.
    pub fn imported(data: BTreeMap<String, String>, width: usize, height: usize, sample: Vec<PlannedSample>) -> Manifest {
        Manifest {
            format: FORMAT.into(),
            version: VERSION,
            rig_name: "imported".into(),
            direction_set: data.get("directions").cloned().unwrap_or_default(),
            width,
            height,
            exposures_s: Vec::new(),
            bracketing: "imported".into(),
            data,
            config_toml: String::new(),
            sample,
        }
    }

    pub fn read(dir: &Path) -> Result<Manifest, DatasetError> {
        let path = dir.join(MANIFEST);
        let not_a_dataset = |why: &str| Err(DatasetError::NotADataset { dir: dir.to_path_buf(), why: why.to_string() });
        match std::fs::metadata(dir) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return not_a_dataset("no such folder"),
            Ok(m) if m.is_file() => {
                // A field file's first bytes, as a hint at the mix-up.
                let mut head = [0u8; 8];
                let field =
                    std::fs::File::open(dir).and_then(|mut f| std::io::Read::read_exact(&mut f, &mut head)).is_ok() && &head == crate::field::file::MAGIC;
                return not_a_dataset(if field { "a field file (which `process` wrote), not a dataset" } else { "a file, not a dataset's folder" });
            }
            Ok(m) if m.is_dir() && !path.exists() => return not_a_dataset("a folder without a manifest.toml"),
            _ => {}
        }
        let text = read_manifest_text(&path)?;
        let manifest: Manifest = toml::from_str(&text).map_err(|e| DatasetError::Manifest { path: path.clone(), message: e.to_string() })?;
        if manifest.format != FORMAT || manifest.version != VERSION {
            return Err(DatasetError::Manifest { path, message: format!("format {} version {}", manifest.format, manifest.version) });
        }
        manifest.check().map_err(|message| DatasetError::Manifest { path, message })?;
        Ok(manifest)
    }

    /// What every later stage relies on: plain sample names inside `samples/`, each index
    /// once, unit directions that hash to the recorded direction set, a sane image size.
    fn check(&self) -> Result<(), String> {
        if self.sample.is_empty() {
            return Err("the plan has no sample".into());
        }
        let (w, h) = (self.width, self.height);
        if (w == 0) != (h == 0) || w > 1 << 16 || h > 1 << 16 {
            return Err(format!("an image of {w} × {h} pixels"));
        }
        let mut seen = std::collections::BTreeSet::new();
        for s in &self.sample {
            if s.file != sample_file(s.index) {
                return Err(format!("sample {} is in `{}`; sample files are {}", s.index, s.file, sample_file(s.index)));
            }
            if !seen.insert(s.index) {
                return Err(format!("sample {} is planned twice", s.index));
            }
            let d = s.direction;
            let norm = reflectrig_core::sphere::dot(d, d).sqrt();
            if norm.is_nan() || (norm - 1.0).abs() >= 1e-6 {
                return Err(format!("sample {}: the direction {d:?} is not a unit vector", s.index));
            }
            if !(s.irradiance.is_finite() && s.irradiance > 0.0) {
                return Err(format!("sample {}: irradiance {}", s.index, s.irradiance));
            }
            if s.colour.is_some_and(|c| c.iter().any(|v| !(v.is_finite() && *v > 0.0))) {
                return Err(format!("sample {}: colour {:?}", s.index, s.colour));
            }
        }
        let mut by_index: Vec<&PlannedSample> = self.sample.iter().collect();
        by_index.sort_by_key(|s| s.index);
        let directions: Vec<[f64; 3]> = by_index.iter().map(|s| s.direction).collect();
        let hash = if self.imported_from().is_some() {
            crate::rig::geometry::hash_directions(&directions)
        } else {
            let steps = self.sample.iter().map(|s| s.step).max().unwrap_or(0) + 1;
            let lights = self.sample.iter().map(|s| s.light).max().unwrap_or(0) + 1;
            crate::rig::geometry::hash_lattice(steps, lights, &directions)
        };
        if hash != self.direction_set {
            return Err(format!("the sample directions do not hash to the recorded direction set {}", self.direction_set));
        }
        Ok(())
    }

    pub fn write(&self, dir: &Path) -> Result<(), DatasetError> {
        let text = toml::to_string(self).map_err(|e| DatasetError::Manifest { path: dir.join(MANIFEST), message: e.to_string() })?;
        write_atomic(&dir.join(MANIFEST), text.as_bytes())
    }

    /// Refuses a config whose data would differ from this dataset's.
    pub fn check_config(&self, dir: &Path, config: &RigConfig) -> Result<(), DatasetError> {
        let now = fingerprint(config);
        let mut differences = Vec::new();
        for key in self.data.keys().chain(now.keys().filter(|k| !self.data.contains_key(*k))) {
            let (was, is) = (self.data.get(key), now.get(key));
            if !same_data(key, was, is) {
                let (was, is) = (was.map(String::as_str).unwrap_or("(none)"), is.map(String::as_str).unwrap_or("(none)"));
                differences.push(format!("  {key}: {}", difference(key, was, is)));
            }
        }
        if differences.is_empty() {
            Ok(())
        } else {
            let own = config.source.to_string_lossy().ends_with(MANIFEST_CONFIG);
            Err(DatasetError::ConfigDiffers { dir: dir.to_path_buf(), differences, own })
        }
    }
}

/// What a config read from a manifest is named in errors: `<DATASET>/manifest.toml#config_toml`.
pub const MANIFEST_CONFIG: &str = "manifest.toml#config_toml";

/// How a recorded value differs from the config's: whole, but for a world's long
/// description only the parts that differ, matched by name.
fn difference(key: &str, was: &str, is: &str) -> String {
    if key != SIMULATOR || was.len() + is.len() < 120 {
        return format!("dataset {was}, config {is}");
    }
    let name = |part: &str| part.split(':').next().unwrap_or(part).to_string();
    let (a, b) = (world_parts(was), world_parts(is));
    let mut names: Vec<String> = a.iter().chain(&b).map(|p| name(p)).collect();
    let mut seen = std::collections::BTreeSet::new();
    names.retain(|n| seen.insert(n.clone()));
    let find = |parts: &[&str], n: &str| parts.iter().find(|p| name(p) == n).map(|p| p.to_string()).unwrap_or_else(|| format!("no {n}"));
    let changed: Vec<String> = names
        .iter()
        .filter_map(|n| {
            let (x, y) = (find(&a, n), find(&b, n));
            (x != y).then(|| format!("dataset {x}, config {y}"))
        })
        .collect();
    if changed.is_empty() {
        return format!("dataset {was}, config {is}");
    }
    changed.join("; ")
}

fn write_error(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Write { path: path.to_path_buf(), source }
}

/// fsyncs a directory, so that a rename in it survives a power cut.
pub fn sync_dir(dir: &Path) -> Result<(), DatasetError> {
    File::open(dir).and_then(|d| d.sync_all()).map_err(write_error(dir))
}

/// The folder a file `path` is in: `.` for a bare file name (whose parent is "").
pub fn folder_of(path: &Path) -> &Path {
    path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."))
}

/// A temporary file in `folder` (`{prefix}XXXXXX{suffix}`) for an output renamed into place
/// once whole, made readable as any file the user makes is (the umask's), not tempfile's
/// owner-only: a lab's colleagues, viewers and web servers read these outputs.
pub fn output_temporary(folder: &Path, prefix: &str, suffix: &str) -> std::io::Result<tempfile::NamedTempFile> {
    use std::os::unix::fs::PermissionsExt;
    tempfile::Builder::new().prefix(prefix).suffix(suffix).permissions(std::fs::Permissions::from_mode(0o666)).tempfile_in(folder)
}

/// How long a temporary must have been left unwritten before it is taken for abandoned:
/// longer than a writer takes between creating its temporary and locking it, and than a
/// relight takes to write a frame.
const ABANDONED_AFTER: std::time::Duration = std::time::Duration::from_secs(10);

/// The start of the name of an output's temporary beside it (`.{name}.`, then random
/// letters and `.partial`): named after the output, so that one a SIGKILL left says whose
/// it is and its next writer finds it ([`remove_abandoned_of`]).
pub fn temporary_prefix(path: &Path) -> String {
    format!(".{}.", path.file_name().map(|n| n.to_string_lossy()).unwrap_or_default())
}

/// `file` held by an exclusive `flock`: a temporary being written, which
/// [`remove_abandoned`] leaves alone.
pub fn held(file: File) -> std::io::Result<nix::fcntl::Flock<File>> {
    nix::fcntl::Flock::lock(file, nix::fcntl::FlockArg::LockExclusiveNonblock).map_err(|(_, e)| e.into())
}

/// [`remove_abandoned`] for the temporaries of output `path` ([`temporary_prefix`]), and
/// for a temporary folder whose removal a signal began (`….partial.removing`).
pub fn remove_abandoned_of(path: &Path, what: &str) {
    let prefix = temporary_prefix(path);
    remove_abandoned(folder_of(path), |n| n.starts_with(&prefix) && (n.ends_with(".partial") || n.ends_with(".partial.removing")), what);
}

/// Removes the temporaries (files or folders) in `dir` whose names `ours` takes that no
/// writer holds (an exclusive `flock`) and none has written to for [`ABANDONED_AFTER`]:
/// what a writer that was killed outright left (a signal's own handler removes its
/// temporary). Each is logged as `what`. Best effort: one that cannot be removed stays.
pub fn remove_abandoned(dir: &Path, ours: impl Fn(&str) -> bool, what: &str) {
    use nix::fcntl::{Flock, FlockArg};
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        if !ours(&entry.file_name().to_string_lossy()) {
            continue;
        }
        let path = entry.path();
        let idle = entry.metadata().ok().and_then(|m| m.modified().ok()).and_then(|t| t.elapsed().ok()).is_some_and(|age| age > ABANDONED_AFTER);
        if !idle {
            continue;
        }
        let Ok(file) = File::open(&path) else { continue };
        // Held while it is removed, so that no other writer sweeping now counts it twice.
        if let Ok(_unheld) = Flock::lock(file, FlockArg::LockExclusiveNonblock) {
            let removed = if entry.file_type().is_ok_and(|t| t.is_dir()) { std::fs::remove_dir_all(&path) } else { std::fs::remove_file(&path) };
            if removed.is_ok() {
                tracing::warn!("removed {}, {what}", path.display());
            }
        }
    }
}

/// Writes `bytes` to `path` so that a crash leaves the old file or the new one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DatasetError> {
    let dir = folder_of(path);
    let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp"));
    let _unfinished = unfinished::Unfinished::register(&tmp);
    let result = (|| {
        let mut f = OpenOptions::new().write(true).create(true).truncate(true).open(&tmp)?;
        fault_injection::write_all(&mut f, bytes, fault_injection::Kind::FileWrite)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(source) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(DatasetError::Write { path: path.to_path_buf(), source });
    }
    sync_dir(dir)
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// The header attribute of a sample EXR that says what it is, as `key=value; …`.
pub const SAMPLE_ATTRIBUTE: &str = "reflectrig/sample";

/// The bytes of a sample EXR: f32 R, G, B and a u32 `clipped` mask channel; the header
/// carries the sample's index, direction and exposures, and nothing that depends on time.
pub fn encode_sample(merged: &Merged, planned: &PlannedSample, exposures_s: &[f64]) -> Result<Vec<u8>, String> {
    encode_sample_on(merged, planned, exposures_s, merged.width * merged.height >= PARALLEL_ENCODE_PIXELS)
}

/// [`encode_sample`], its blocks compressed on every core or on this thread alone.
fn encode_sample_on(merged: &Merged, planned: &PlannedSample, exposures_s: &[f64], parallel: bool) -> Result<Vec<u8>, String> {
    use exr::meta::attribute::{AttributeValue, Text};
    use exr::prelude::*;
    let (w, h) = (merged.width, merged.height);
    let channels = SpecificChannels::build().with_channel("R").with_channel("G").with_channel("B").with_channel("clipped").with_pixel_fn(|pos: Vec2<usize>| {
        let p = pos.y() * w + pos.x();
        (merged.rgb[3 * p], merged.rgb[3 * p + 1], merged.rgb[3 * p + 2], u32::from(merged.clipped[p]))
    });
    // One attribute, not several: exr keeps custom attributes in a HashMap, whose order
    // (and so the file's bytes) would change from run to run.
    let mut attributes = LayerAttributes::named("sample");
    let d = planned.direction;
    let exposures: Vec<String> = exposures_s.iter().map(|t| format!("{t}")).collect();
    let meta = format!(
        "index={}; step={}; light={}; direction={},{},{}; exposures_s={}; units=radiance per unit irradiance",
        planned.index,
        planned.step,
        planned.light,
        d[0],
        d[1],
        d[2],
        exposures.join(",")
    );
    attributes.other.insert(Text::from(SAMPLE_ATTRIBUTE), AttributeValue::Text(Text::from(meta.as_str())));
    let layer = Layer::new((w, h), attributes, Encoding::SMALL_LOSSLESS, channels);
    let image = Image::from_layer(layer);
    let mut bytes = std::io::Cursor::new(Vec::new());
    if parallel {
        image.write().to_buffered(&mut bytes).map_err(|e| e.to_string())?;
    } else {
        image.write().non_parallel().to_buffered(&mut bytes).map_err(|e| e.to_string())?;
    }
    Ok(bytes.into_inner())
}

/// Samples of at least this many pixels are compressed on every core: a camera-sized one
/// takes seconds on one, about a RAW bracket's readout. Smaller ones stay on the writer's
/// own thread, which a thread pool per sample would only slow.
pub const PARALLEL_ENCODE_PIXELS: usize = 1 << 20;

/// Whether the file at `path` starts as a sample EXR of `width` × `height` (either 0: any
/// size) should: a readable header with the sample attribute. Reads the header only, so
/// a resume can check every sample cheaply; `--verify` checks the bytes.
pub fn sample_header_ok(path: &Path, width: usize, height: usize) -> bool {
    let Ok(meta) = exr::meta::MetaData::read_from_file(path, false) else { return false };
    let Some(header) = meta.headers.first() else { return false };
    let size = (header.layer_size.width(), header.layer_size.height());
    let attributed = header.own_attributes.other.contains_key(&exr::meta::attribute::Text::from(SAMPLE_ATTRIBUTE));
    attributed && (width == 0 || height == 0 || size == (width, height))
}

/// Reads the RGB of a sample EXR (row-major, interleaved).
pub fn read_sample_rgb(path: &Path) -> Result<(usize, usize, Vec<f32>), String> {
    use exr::prelude::*;
    let image = read_first_rgba_layer_from_file(
        path,
        |res, _| (res.width(), vec![0f32; res.width() * res.height() * 3]),
        |(w, data), pos, (r, g, b, _a): (f32, f32, f32, f32)| {
            let p = 3 * (pos.y() * *w + pos.x());
            data[p] = r;
            data[p + 1] = g;
            data[p + 2] = b;
        },
    )
    .map_err(|e| format!("{}: {e}", path.display()))?;
    let size = image.layer_data.size;
    Ok((size.width(), size.height(), image.layer_data.channel_data.pixels.1))
}

/// Makes the dataset's folders; refuses a folder that already holds a dataset.
/// Makes `dir` a new dataset's folder and takes its write lock. The folder must be new or
/// empty (a capture killed before its manifest was written leaves one that counts as
/// empty), and not inside another dataset.
pub fn create(dir: &Path) -> Result<Lock, DatasetError> {
    check_new_folder(dir)?;
    std::fs::create_dir_all(dir).map_err(write_error(dir))?;
    let lock = lock(dir)?;
    // Again under the lock: another writer may have made it a dataset meanwhile.
    check_new_folder(dir)?;
    std::fs::create_dir_all(dir.join(SAMPLES)).map_err(write_error(dir))?;
    sync_dir(dir)?;
    Ok(lock)
}

/// Removes a dataset that [`create`] made and into which no sample went: a session that
/// failed before its first sample (a wrong port, no camera) leaves nothing, so the same
/// command can be run again. The folder goes too when `made_folder`. A dataset with a
/// journaled sample, a sample file or any file of its own is left as it is. Returns whether
/// it was removed.
pub fn discard_unstarted(dir: &Path, made_folder: bool) -> bool {
    let Ok(lock) = lock(dir) else { return false };
    let empty = |sub: &str| std::fs::read_dir(dir.join(sub)).map(|mut d| d.next().is_none()).unwrap_or(true);
    let journal_empty = std::fs::metadata(dir.join(JOURNAL)).is_ok_and(|m| m.len() == 0);
    let ours = |name: &str| [MANIFEST, JOURNAL, CLASSES, SAMPLES, RAW, LOCK].contains(&name);
    let only_ours = std::fs::read_dir(dir).is_ok_and(|d| d.flatten().all(|e| ours(&e.file_name().to_string_lossy())));
    if !(journal_empty && empty(SAMPLES) && empty(RAW) && only_ours) {
        return false;
    }
    // The manifest first: without it, what is left is a folder that `create` takes again.
    for name in [MANIFEST, JOURNAL, CLASSES] {
        let _ = std::fs::remove_file(dir.join(name));
    }
    for sub in [SAMPLES, RAW] {
        let _ = std::fs::remove_dir(dir.join(sub));
    }
    let _ = std::fs::remove_file(dir.join(LOCK));
    drop(lock);
    if made_folder {
        let _ = std::fs::remove_dir(dir);
    }
    true
}

/// The dataset whose folder is `path` or holds it, if any: the nearest folder on the way up
/// with a manifest and a journal (a `manifest.toml` alone may be another tool's). Only the
/// capture that owns a dataset writes in its folder.
pub fn dataset_holding(path: &Path) -> Option<PathBuf> {
    path.ancestors().find(|a| a.join(MANIFEST).is_file() && a.join(JOURNAL).is_file()).map(Path::to_path_buf)
}

/// Refuses a folder that cannot become a new dataset: one holding a dataset or other
/// files, or one inside another dataset.
pub fn check_new_folder(dir: &Path) -> Result<(), DatasetError> {
    if std::fs::metadata(dir).is_ok_and(|m| !m.is_dir()) {
        return Err(DatasetError::NotAFolder { dir: dir.to_path_buf() });
    }
    if dir.join(MANIFEST).exists() || dir.join(JOURNAL).exists() {
        return Err(DatasetError::NotEmpty { dir: dir.to_path_buf() });
    }
    let absolute = std::path::absolute(dir).unwrap_or_else(|_| dir.to_path_buf());
    if let Some(dataset) = absolute.parent().and_then(dataset_holding) {
        return Err(DatasetError::InsideDataset { dir: dir.to_path_buf(), dataset });
    }
    let Ok(entries) = std::fs::read_dir(dir) else { return Ok(()) };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        let empty_samples = name == SAMPLES && std::fs::read_dir(e.path()).map(|mut d| d.next().is_none()).unwrap_or(false);
        let leftover = name == LOCK || (name.starts_with('.') && name.ends_with(".tmp"));
        if !(empty_samples || leftover) {
            return Err(DatasetError::FolderNotEmpty { dir: dir.to_path_buf(), entry: name });
        }
    }
    Ok(())
}

/// Removes temporary files a crash left behind.
pub fn remove_leftovers(dir: &Path) {
    for sub in [dir.to_path_buf(), dir.join(SAMPLES), dir.join(RAW)] {
        if let Ok(entries) = std::fs::read_dir(&sub) {
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().to_string();
                if name.starts_with('.') && name.ends_with(".tmp") {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What versions before `table_start_deg` recorded for sim-small's world.
    const SIM_SMALL_RECORD_BEFORE_TABLE_START: &str = "SimConfig { scene: Spheres, seed: 1, width: 48, height: 36, time_scale: 0.0, turntable_steps: 32, sweep_deg: 180.0, lights: 40, max_rate_deg_per_min: 1800.0, acceleration_deg_per_s2: 20.0, irradiance: 1.0, brace_wire: Line, gain: 1000000.0, black_level: 1024, saturation_level: 65000, read_noise_dn: 3.0, electrons_per_dn: 0.5, readout_s: 0.05, ambient: 0.0, camera_azimuth_deg: 0.0, camera_elevation_deg: 35.0, camera_blocked_radius_deg: 5.0, light_jitter_deg: 0.0, intensity_spread: 0.02, faults: Faults { seed: 1, drop_rate: 0.0, garble_rate: 0.0, delay_rate: 0.0, delay_s: 5.0, alarm_at_move: [], reset_at_move: [], vanish_at_command: [], vanish_port: Turntable, vanish_s: 1.0, brace_error_at_command: [], camera_busy_at_capture: [], ignore_exposure_at_capture: [], exif_exposure_wrong_at_capture: [], iso_changed_at_capture: [], dark_lights: [], dark_light_tries: 1 } }";

    #[cfg(feature = "simulated-rig")]
    #[test]
    fn a_dry_run_recorded_before_table_start_deg_existed_still_describes_the_same_data() {
        let text = include_str!("../../rig-configs/sim-small.toml");
        let config = RigConfig::parse(Path::new("sim-small.toml"), text).unwrap();
        let now = fingerprint(&config).remove(SIMULATOR).unwrap();
        assert!(now.contains("table_start_deg"), "{now}");
        assert!(same_data(SIMULATOR, Some(&SIM_SMALL_RECORD_BEFORE_TABLE_START.to_string()), Some(&now)));
        // Where the table starts does not change the data; the world's gain does, and is
        // named alone.
        let moved = text.replace("[simulator]", "[simulator]\ntable_start_deg = 90");
        let moved = fingerprint(&RigConfig::parse(Path::new("moved.toml"), &moved).unwrap()).remove(SIMULATOR).unwrap();
        assert_eq!(moved, now);
        let brighter = text.replace("[simulator]", "[simulator]\ngain = 2e6");
        let brighter = fingerprint(&RigConfig::parse(Path::new("brighter.toml"), &brighter).unwrap()).remove(SIMULATOR).unwrap();
        assert!(!same_data(SIMULATOR, Some(&SIM_SMALL_RECORD_BEFORE_TABLE_START.to_string()), Some(&brighter)));
        assert_eq!(difference(SIMULATOR, SIM_SMALL_RECORD_BEFORE_TABLE_START, &brighter), "dataset gain: 1000000.0, config gain: 2000000.0");
    }

    #[test]
    fn a_worlds_parts_split_at_top_level_commas_only_and_leave_out_what_does_not_change_the_data() {
        let parts = world_parts(SIM_SMALL_RECORD_BEFORE_TABLE_START);
        assert_eq!(parts.len(), 23, "{parts:?}");
        assert_eq!((parts[0], parts[22]), ("scene: Spheres", "intensity_spread: 0.02"));
        assert!(!parts.iter().any(|p| p.starts_with("time_scale") || p.starts_with("faults") || p.contains("drop_rate")), "{parts:?}");
        assert_eq!(world_parts("SimConfig { a: [1, 2], b: X { c: (3, 4), d: 5 }, e: 6 }"), ["a: [1, 2]", "b: X { c: (3, 4), d: 5 }", "e: 6"]);
        // A part only one side has is named as missing on the other.
        let long = "SimConfig { a: 1, b: [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0] }";
        let longer = long.replace("a: 1", "a: 1, zeta: 2.5");
        assert_eq!(difference(SIMULATOR, long, &longer), "dataset no zeta, config zeta: 2.5");
        assert_eq!(difference(SIMULATOR, &longer, long), "dataset zeta: 2.5, config no zeta");
        // Any other value is said whole, however long: a list of 40 irradiances.
        let (was, is) = (["1"; 40].join(","), [["1"; 39].join(","), "0.98".into()].join(","));
        assert_eq!(difference("brace.irradiance", &was, &is), format!("dataset {was}, config {is}"));
    }

    #[test]
    fn an_outputs_abandoned_temporaries_files_and_folders_go_and_held_fresh_or_other_ones_stay() {
        let dir = tempfile::tempdir().unwrap();
        let left = |name: &str, folder: bool, age_s: u64| {
            let path = dir.path().join(name);
            if folder {
                std::fs::create_dir(&path).unwrap();
                std::fs::write(path.join("plane_0.jpg"), b"half an export").unwrap();
            } else {
                std::fs::write(&path, b"half an export").unwrap();
            }
            File::open(&path).unwrap().set_modified(std::time::SystemTime::now() - std::time::Duration::from_secs(age_s)).unwrap();
            path
        };
        let out = dir.path().join("web");
        let abandoned = [left(".web.AbC123.partial", true, 3600), left(".web.DeF456.partial", false, 60), left(".web.PqR678.partial.removing", true, 3600)];
        let held = left(".web.GhI789.partial", true, 3600);
        let _held = nix::fcntl::Flock::lock(File::open(&held).unwrap(), nix::fcntl::FlockArg::LockExclusiveNonblock).unwrap();
        let kept = [held.clone(), left(".web.JkL012.partial", true, 0), left(".webx.MnO345.partial", true, 3600), left(".web.notes", false, 3600)];
        remove_abandoned_of(&out, "an unfinished export");
        assert!(abandoned.iter().all(|p| !p.exists()));
        for p in &kept {
            assert!(p.exists(), "{} was removed", p.display());
        }
    }

    #[tokio::test]
    async fn a_locks_released_future_resolves_once_the_thread_holding_it_lets_go_and_not_before() {
        let dir = tempfile::tempdir().unwrap();
        let held = lock(dir.path()).unwrap();
        let released = held.released();
        let (go, wait) = std::sync::mpsc::channel::<()>();
        let holder = std::thread::spawn(move || {
            let _ = wait.recv();
            drop(held);
        });
        tokio::pin!(released);
        // Still held: the future waits, and another writer is refused.
        assert!(tokio::time::timeout(std::time::Duration::from_millis(50), &mut released).await.is_err());
        assert!(matches!(lock(dir.path()), Err(DatasetError::Locked { .. })));
        go.send(()).unwrap();
        released.await;
        lock(dir.path()).unwrap();
        holder.join().unwrap();
    }

    #[test]
    fn only_a_dataset_with_no_sample_and_no_file_of_its_own_is_discarded() {
        let root = tempfile::tempdir().unwrap();
        let made = |name: &str| {
            let dir = root.path().join(name);
            drop(create(&dir).unwrap());
            std::fs::write(dir.join(MANIFEST), "planned").unwrap();
            std::fs::write(dir.join(JOURNAL), "").unwrap();
            dir
        };
        let journaled = made("journaled");
        std::fs::write(journaled.join(JOURNAL), "{\"index\":0}\n").unwrap();
        let with_sample = made("with-sample");
        std::fs::write(with_sample.join(SAMPLES).join("s0000.exr"), "x").unwrap();
        let with_notes = made("with-notes");
        std::fs::write(with_notes.join("notes.txt"), "mine").unwrap();
        for kept in [&journaled, &with_sample, &with_notes] {
            assert!(!discard_unstarted(kept, true), "{}", kept.display());
            assert!(kept.join(MANIFEST).is_file(), "{}", kept.display());
        }
        let unstarted = made("unstarted");
        assert!(discard_unstarted(&unstarted, false));
        assert_eq!(std::fs::read_dir(&unstarted).unwrap().count(), 0, "the folder stays, empty");
        let made_here = made("made-here");
        assert!(discard_unstarted(&made_here, true));
        assert!(!made_here.exists());
    }

    #[test]
    fn the_dataset_holding_a_path_is_the_nearest_folder_with_a_manifest_and_a_journal() {
        let dir = tempfile::tempdir().unwrap();
        let (outer, inner) = (dir.path().join("project"), dir.path().join("project/ds"));
        std::fs::create_dir_all(inner.join(SAMPLES)).unwrap();
        // Another tool's manifest is no dataset.
        std::fs::write(outer.join(MANIFEST), "[package]").unwrap();
        assert_eq!(dataset_holding(&inner.join("samples/frame.exr")), None);
        std::fs::write(inner.join(MANIFEST), "").unwrap();
        std::fs::write(inner.join(JOURNAL), "").unwrap();
        for path in [inner.clone(), inner.join("x.field"), inner.join("samples/relit/frame.exr")] {
            assert_eq!(dataset_holding(&path), Some(inner.clone()), "{}", path.display());
        }
        assert_eq!(dataset_holding(&outer.join("ds.field")), None);
    }

    #[test]
    fn a_path_that_is_no_dataset_is_refused_saying_what_it_is() {
        let dir = tempfile::tempdir().unwrap();
        let field = dir.path().join("f.field");
        std::fs::write(&field, [crate::field::file::MAGIC.as_slice(), &[0; 16]].concat()).unwrap();
        let other = dir.path().join("notes.txt");
        std::fs::write(&other, "x").unwrap();
        for (path, says) in [
            (dir.path().join("none"), "no such folder"),
            (field, "a field file"),
            (other, "a file, not a dataset's folder"),
            (dir.path().to_path_buf(), "without a manifest.toml"),
        ] {
            let e = Manifest::read(&path).unwrap_err();
            assert!(
                matches!(e, DatasetError::NotADataset { .. }) && e.to_string().contains(says) && e.to_string().contains("give a dataset"),
                "{}: {e}",
                path.display()
            );
        }
        // Nor can a file become one.
        let e = create(&dir.path().join("notes.txt")).unwrap_err();
        assert!(matches!(e, DatasetError::NotAFolder { .. }) && e.to_string().contains("is a file, not a folder"), "{e}");
    }

    #[test]
    fn a_sample_compressed_on_every_core_has_the_bytes_of_one_compressed_on_one() {
        let (w, h) = (1031, 1033);
        let rgb = (0..w * h * 3).map(|i| ((i * 7919) % 4099) as f32 / 97.0).collect();
        let merged = Merged { width: w, height: h, rgb, clipped: (0..w * h).map(|p| (p % 5 == 0) as u8).collect() };
        let planned =
            PlannedSample { index: 3, step: 0, light: 3, table_deg: 0.0, direction: [0.0, 0.0, 1.0], irradiance: 1.0, colour: None, file: sample_file(3) };
        let parallel = encode_sample_on(&merged, &planned, &[0.01, 0.04], true).unwrap();
        assert_eq!(parallel, encode_sample_on(&merged, &planned, &[0.01, 0.04], false).unwrap());
        assert_eq!(parallel, encode_sample(&merged, &planned, &[0.01, 0.04]).unwrap());
    }
}
