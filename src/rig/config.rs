//! Rig config: the TOML a lab writes, read in two steps.
//!
//! `raw` is exactly what serde parsed (unknown keys are errors); [`RigConfig`] is what the
//! rest of the program may rely on: validated, in SI units and `Duration`s, every light's
//! calibrated direction resolved. A bad config never gets past [`RigConfig::load`], and
//! its error says file, line, column, key, what was found and what was expected.

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;

use super::calibration::Calibration;
use super::config_error::{ConfigError, Invalid, KeyPath, SourceMap};
use reflectrig_core::sphere::direction_from_az_el;

/// The protocol the turntable's controller speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TurntableProtocol {
    /// GRBL 1.1 with the rotary axis as X, in degrees.
    Grbl,
}

/// What the turntable driver does after the banner to get a known position.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TurntableStartup {
    /// `$H`: run the homing cycle (needs homing switches).
    Home,
    /// `$X`: unlock and take the current position as it is.
    Unlock,
}

/// The protocol the light brace speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BraceProtocol {
    /// The acknowledged ASCII line protocol (`L <i> <level>` → `OK L <i> <level>`).
    Line,
    /// ENTTEC DMX USB Pro: label-6 frames, no acknowledgement.
    EnttecDmx,
}

/// Where the camera's frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CameraBackend {
    /// The simulator's camera, in-process.
    Simulated,
    /// A real camera through the `gphoto2` command line.
    Gphoto2,
}

/// How many exposures of the bracket each direction gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Bracketing {
    /// Every exposure of the bracket, always.
    #[default]
    Full,
    /// Only the exposures a direction needs.
    Adaptive,
}

mod raw {
    use super::*;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct File {
        pub rig: Rig,
        pub turntable: Turntable,
        pub brace: Brace,
        pub camera: Camera,
        #[serde(default)]
        pub capture: Capture,
        pub processing: Option<Processing>,
        // Validated by the simulator's own types: see `reflectrig_sim::config`.
        #[serde(rename = "simulator")]
        pub _simulator: Option<serde::de::IgnoredAny>,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Rig {
        pub name: String,
        pub turntable_steps: u32,
        pub sweep_deg: f64,
        pub lights: u32,
        pub calibration: Option<String>,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Turntable {
        pub protocol: TurntableProtocol,
        pub port: String,
        pub baud: u32,
        pub startup: TurntableStartup,
        pub reply_timeout_s: f64,
        pub move_timeout_s: f64,
        pub max_rate_deg_per_min: f64,
        pub acceleration_deg_per_s2: f64,
        pub degrees_per_step: Option<f64>,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Brace {
        pub protocol: BraceProtocol,
        pub port: String,
        pub baud: u32,
        pub reply_timeout_s: f64,
        pub settle_s: f64,
        #[serde(default = "full_level")]
        pub level: u32,
        #[serde(default = "one")]
        pub irradiance: f64,
        #[serde(default)]
        pub light: Vec<LightCalibration>,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct LightCalibration {
        pub index: u32,
        pub azimuth_deg: Option<f64>,
        pub elevation_deg: Option<f64>,
        pub irradiance: Option<f64>,
        pub colour: Option<[f64; 3]>,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Camera {
        pub backend: CameraBackend,
        pub exposures_s: Vec<f64>,
        pub black_level: u32,
        pub saturation_level: u32,
        pub gain: f64,
        pub readout_s: f64,
        pub azimuth_deg: f64,
        pub elevation_deg: f64,
        pub blocked_radius_deg: f64,
        #[serde(default = "gphoto2")]
        pub command: String,
        #[serde(default = "capture_timeout")]
        pub capture_timeout_s: f64,
        pub format: Option<String>,
        pub demosaic: Option<String>,
        pub color_matrix: Option<Vec<f64>>,
        pub white_balance: Option<Vec<f64>>,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields, default)]
    pub struct Capture {
        pub bracketing: Bracketing,
        pub keep_raw: bool,
        pub retries: u32,
        pub queue_depth: u32,
        pub ambient_limit: f64,
    }

    impl Default for Capture {
        fn default() -> Self {
            Capture { bracketing: Bracketing::Full, keep_raw: false, retries: 3, queue_depth: 4, ambient_limit: 0.01 }
        }
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Processing {
        pub method: String,
        pub basis: String,
        pub coeffs: Option<u32>,
        pub threshold: Option<f64>,
        pub runner: Option<String>,
        pub shards: Option<u32>,
        pub partition: Option<String>,
        pub time: Option<String>,
    }

    fn full_level() -> u32 {
        255
    }
    fn one() -> f64 {
        1.0
    }
    fn gphoto2() -> String {
        "gphoto2".into()
    }
    fn capture_timeout() -> f64 {
        30.0
    }
}

/// The validated rig: every field here is usable as it stands.
#[derive(Debug, Clone)]
pub struct RigConfig {
    /// The file it was read from.
    pub source: PathBuf,
    pub rig: Rig,
    pub turntable: Turntable,
    pub brace: Brace,
    pub camera: Camera,
    pub capture: Capture,
    pub processing: Option<Processing>,
    /// The light calibration `[rig] calibration` named, if any.
    pub calibration: Option<Calibrated>,
    /// The simulated world, for rigs that have one (and dry runs of those that do not).
    #[cfg(feature = "simulated-rig")]
    pub simulator: Option<reflectrig_sim::config::SimConfig>,
}

/// A calibration file applied to a config.
#[derive(Debug, Clone)]
pub struct Calibrated {
    /// The file, resolved against the config's folder.
    pub path: PathBuf,
    pub calibration: Calibration,
    /// The config's text with the calibration written into it as `[[brace.light]]`
    /// entries, in place of the key: what a dataset's manifest keeps, so that it needs no
    /// other file to be read again.
    pub snapshot: String,
}

#[derive(Debug, Clone)]
pub struct Rig {
    pub name: String,
    pub turntable_steps: u32,
    pub sweep_deg: f64,
    /// Lights on the brace; even, half on each side.
    pub lights: u32,
}

#[derive(Debug, Clone)]
pub struct Turntable {
    pub protocol: TurntableProtocol,
    pub port: String,
    pub baud: u32,
    pub startup: TurntableStartup,
    pub reply_timeout: Duration,
    pub move_timeout: Duration,
    pub max_rate_deg_per_s: f64,
    pub acceleration_deg_per_s2: f64,
}

#[derive(Debug, Clone)]
pub struct Brace {
    pub protocol: BraceProtocol,
    pub port: String,
    pub baud: u32,
    pub reply_timeout: Duration,
    pub settle: Duration,
    pub level: u8,
    /// One per light, index = light number; nominal where the config has no override.
    pub lights: Vec<Light>,
}

/// A light's calibration: where it is and how strongly it lights the object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Light {
    /// Unit vector toward the light in the world frame (turntable at 0°).
    pub world_direction: [f64; 3],
    /// Irradiance at the object at full level, the unit that samples are divided by.
    pub irradiance: f64,
    /// Each channel's irradiance relative to `irradiance` (R, G, B); 1, 1, 1 unless
    /// calibrated.
    pub colour: [f64; 3],
    /// Which `[[brace.light]]` entry (0-based, in file order) moved this light off its
    /// nominal place, if any.
    pub calibration_entry: Option<usize>,
}

#[derive(Debug, Clone)]
pub struct Camera {
    pub backend: CameraBackend,
    /// Strictly ascending, every one > 0.
    pub exposures: Vec<Duration>,
    pub black_level: u16,
    pub saturation_level: u16,
    /// Digital numbers per unit radiance per second of exposure.
    pub gain: f64,
    pub readout: Duration,
    /// Unit vector toward the camera in the object frame.
    pub direction: [f64; 3],
    pub blocked_radius_deg: f64,
    pub command: String,
    pub capture_timeout: Duration,
    /// What a gphoto2 camera downloads.
    pub format: ImageFormat,
    /// How RAW frames become RGB samples.
    pub develop: crate::capture::develop::Develop,
}

/// The files a gphoto2 camera downloads: `[camera] format`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    /// The camera's RAW files (CR2, CR3, NEF, ARW, DNG, …), merged before demosaicing.
    Raw,
    /// 16-bit linear TIFF, demosaiced by the camera.
    Tiff,
    /// 16-bit linear PNG, demosaiced by the camera.
    Png,
}

impl ImageFormat {
    pub fn name(self) -> &'static str {
        match self {
            ImageFormat::Raw => "raw",
            ImageFormat::Tiff => "tiff",
            ImageFormat::Png => "png",
        }
    }
}

#[derive(Debug, Clone)]
pub struct Capture {
    pub bracketing: Bracketing,
    pub keep_raw: bool,
    pub retries: u32,
    pub queue_depth: usize,
    /// Highest dark-frame signal, as a fraction of the sensor's range, before a session pauses.
    pub ambient_limit: f64,
}

#[derive(Debug, Clone)]
pub struct Processing {
    pub method: crate::recon::Method,
    pub basis: crate::wavelet::Kernel,
    pub selection: crate::field::Rule,
    pub runner: Runner,
}

/// Where a finished capture is processed.
#[derive(Debug, Clone, PartialEq)]
pub enum Runner {
    /// Here, in the capture's own process.
    Local,
    /// Submitted to Slurm as `shards` array tasks and a merge (`process --slurm`).
    Slurm { shards: usize, partition: Option<String>, time: Option<String> },
}

impl std::fmt::Display for Runner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Runner::Local => f.write_str("here, when the capture is complete"),
            Runner::Slurm { shards, partition, time } => {
                write!(f, "on Slurm as {shards} shard(s) and a merge")?;
                if let Some(p) = partition {
                    write!(f, ", partition {p}")?;
                }
                if let Some(t) = time {
                    write!(f, ", time limit {t}")?;
                }
                Ok(())
            }
        }
    }
}

/// Angular separation under which two sample directions count as the same one.
const DUPLICATE_DEG: f64 = 0.01;

impl RigConfig {
    /// Reads and validates a rig config file.
    pub fn load(path: &Path) -> Result<RigConfig, ConfigError> {
        RigConfig::parse(path, &read_text(path)?)
    }

    /// What a dataset's manifest keeps of this config, read from `text`: the text itself,
    /// or with a calibration written into it.
    pub fn snapshot<'a>(&'a self, text: &'a str) -> &'a str {
        self.calibration.as_ref().map_or(text, |c| c.snapshot.as_str())
    }

    /// Validates a rig config given as text; `path` only names it in errors.
    pub fn parse(path: &Path, text: &str) -> Result<RigConfig, ConfigError> {
        let map = SourceMap::new(path.to_path_buf(), text)?;
        let mut raw: raw::File = toml::from_str(text).map_err(|e| map.from_serde(&e))?;
        let calibrated = match raw.rig.calibration.take() {
            Some(name) => Some(apply_calibration(path, text, &map, &name, &mut raw)?),
            None => None,
        };
        // The controller's sections first, so that their errors speak the controller's terms;
        // then the world's, in its own types.
        #[allow(unused_mut)]
        let mut config = validate(path, raw).map_err(|e| map.locate(e))?;
        config.calibration = calibrated;
        #[cfg(feature = "simulated-rig")]
        {
            config.simulator = reflectrig_sim::config::SimConfig::parse(text).map_err(|e| match e {
                reflectrig_sim::config::SimConfigError::Toml(e) => map.from_serde(&e),
                reflectrig_sim::config::SimConfigError::Invalid { key, found, expected } => map.locate(Invalid::new(&key, found, expected)),
            })?;
            if config.camera.backend == CameraBackend::Simulated && config.simulator.is_none() {
                return Err(map.locate(Invalid::new(
                    "camera.backend",
                    "\"simulated\"",
                    "a [simulator] section to go with the simulated camera (see rig-configs/sim.toml)",
                )));
            }
        }
        #[cfg(not(feature = "simulated-rig"))]
        if config.camera.backend == CameraBackend::Simulated {
            return Err(map.locate(Invalid::new(
                "camera.backend",
                "\"simulated\"",
                "a real camera: this reflectrig was built without the simulated rig (the `simulated-rig` feature)",
            )));
        }
        Ok(config)
    }

    /// Whether the camera is the simulator's.
    pub fn is_simulated(&self) -> bool {
        self.camera.backend == CameraBackend::Simulated
    }

    /// The image size the simulated world renders, when the rig has one; a real camera's
    /// is known only from its first frame.
    pub fn simulated_image_size(&self) -> Option<(usize, usize)> {
        #[cfg(feature = "simulated-rig")]
        {
            self.simulator.as_ref().map(|s| (s.width as usize, s.height as usize))
        }
        #[cfg(not(feature = "simulated-rig"))]
        {
            None
        }
    }
}

fn finite_positive(key: &str, v: f64, what: &str) -> Result<f64, Invalid> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(Invalid::new(key, v, format!("{what} > 0")))
    }
}

/// The largest rig config read: a config is a few kB, and a device file (`/dev/zero`) or a
/// runaway file must not be read without end.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// The text of a rig config file: a regular file of at most [`MAX_CONFIG_BYTES`].
pub fn read_text(path: &Path) -> Result<String, ConfigError> {
    use reflectrig_core::text::{read_bounded, BoundedReadError};
    let file = path.to_path_buf();
    read_bounded(path, MAX_CONFIG_BYTES).map_err(|e| match e {
        BoundedReadError::Io(source) => ConfigError::Read { file, source },
        BoundedReadError::NotAFile => ConfigError::NotAFile { file },
        BoundedReadError::TooLarge { limit } => ConfigError::TooLarge { file, limit },
    })
}

/// The longest timeout, settle or readout time a config may set: a day. Beyond it a value
/// is a mistake, and far beyond it no `Duration` holds it.
const MAX_SECONDS: f64 = 86_400.0;

fn seconds(key: &str, v: f64, what: &str) -> Result<Duration, Invalid> {
    if v.is_finite() && v > 0.0 && v <= MAX_SECONDS {
        Ok(Duration::from_secs_f64(v))
    } else {
        Err(Invalid::new(key, v, format!("{what}, > 0 and at most {MAX_SECONDS}")))
    }
}

fn seconds_or_zero(key: &str, v: f64, what: &str) -> Result<Duration, Invalid> {
    if v.is_finite() && (0.0..=MAX_SECONDS).contains(&v) {
        Ok(Duration::from_secs_f64(v))
    } else {
        Err(Invalid::new(key, v, format!("{what}, from 0 to {MAX_SECONDS}")))
    }
}

/// A finite value in `[low, high]`.
fn within(key: &str, v: f64, low: f64, high: f64, what: &str) -> Result<f64, Invalid> {
    if v.is_finite() && (low..=high).contains(&v) {
        Ok(v)
    } else {
        Err(Invalid::new(key, v, format!("{what}, from {low} to {high}")))
    }
}

fn port(key: &str, v: String) -> Result<String, Invalid> {
    if v.trim().is_empty() {
        Err(Invalid::new(key, "an empty string", "a serial port path such as /dev/ttyUSB0"))
    } else {
        Ok(v)
    }
}

fn baud(key: &str, v: u32) -> Result<u32, Invalid> {
    if (300..=4_000_000).contains(&v) {
        Ok(v)
    } else {
        Err(Invalid::new(key, v, "a baud rate from 300 to 4000000"))
    }
}

/// Validates the controller's sections; the simulator's are left to `parse`.
fn validate(path: &Path, raw: raw::File) -> Result<RigConfig, Invalid> {
    let rig = validate_rig(raw.rig)?;
    let turntable = validate_turntable(raw.turntable, &rig)?;
    let brace = validate_brace(raw.brace, &rig)?;
    let camera = validate_camera(raw.camera)?;
    let capture = validate_capture(raw.capture)?;
    if capture.keep_raw && !(camera.backend == CameraBackend::Gphoto2 && camera.format == ImageFormat::Raw) {
        return Err(Invalid::new(
            "capture.keep_raw",
            true,
            "false: only a gphoto2 camera with format = \"raw\" has RAW files to keep (the samples are what the simulated camera and PNG or TIFF downloads give)",
        ));
    }
    let processing = raw.processing.map(validate_processing).transpose()?;
    let config = RigConfig {
        source: path.to_path_buf(),
        rig,
        turntable,
        brace,
        camera,
        capture,
        processing,
        calibration: None,
        #[cfg(feature = "simulated-rig")]
        simulator: None,
    };
    check_distinct_directions(&config)?;
    check_sample_range(&config)?;
    Ok(config)
}

/// How far from 1 a sample (radiance per unit irradiance) may lie: f32 holds 3.4e38 and
/// 1.2e-38 without loss, and relighting sums and scales samples, so a margin either side.
const SAMPLE_RANGE: f64 = 1e30;

/// Refuses a gain that, with these exposures and irradiances, makes samples f32 cannot
/// hold: a clipped pixel in the shortest exposure would overflow to infinity, or one
/// digital number in the longest flush to zero (a gain of 1e-35 gave a dataset of
/// infinities that still "completed").
fn check_sample_range(config: &RigConfig) -> Result<(), Invalid> {
    let cam = &config.camera;
    let (Some(shortest), Some(longest)) = (cam.exposures.first(), cam.exposures.last()) else { return Ok(()) };
    let irradiances = config.brace.lights.iter().flat_map(|l| l.colour.map(|c| c * l.irradiance));
    let (dimmest, brightest) = irradiances.fold((f64::INFINITY, 0f64), |(lo, hi), e| (lo.min(e), hi.max(e)));
    let full_scale = f64::from(cam.saturation_level.saturating_sub(cam.black_level).max(1));
    let lowest = full_scale / (shortest.as_secs_f64() * dimmest * SAMPLE_RANGE);
    let highest = SAMPLE_RANGE / (longest.as_secs_f64() * brightest);
    if (lowest..=highest).contains(&cam.gain) {
        return Ok(());
    }
    Err(Invalid::new(
        "camera.gain",
        cam.gain,
        format!(
            "a gain from {lowest:.3e} to {highest:.3e} digital numbers per unit radiance·second: beyond it, these exposures and the lights' irradiances give samples outside {:.0e} to {SAMPLE_RANGE:.0e} radiance per unit irradiance, beyond what f32 holds with room to relight",
            1.0 / SAMPLE_RANGE
        ),
    ))
}

fn validate_rig(raw: raw::Rig) -> Result<Rig, Invalid> {
    if raw.name.trim().is_empty() {
        return Err(Invalid::new("rig.name", "an empty name", "a name for the rig"));
    }
    if !(1..=720).contains(&raw.turntable_steps) {
        return Err(Invalid::new("rig.turntable_steps", raw.turntable_steps, "from 1 to 720 steps"));
    }
    if raw.lights < 2 || !raw.lights.is_multiple_of(2) || raw.lights > 512 {
        return Err(Invalid::new("rig.lights", raw.lights, "an even number of lights from 2 to 512 (the brace is a semicircle, half on each side)"));
    }
    if raw.sweep_deg != 180.0 {
        return Err(Invalid::new("rig.sweep_deg", raw.sweep_deg, "180: a two-sided brace covers every azimuth once when the table turns 180°"));
    }
    Ok(Rig { name: raw.name, turntable_steps: raw.turntable_steps, sweep_deg: raw.sweep_deg, lights: raw.lights })
}

fn validate_turntable(raw: raw::Turntable, rig: &Rig) -> Result<Turntable, Invalid> {
    let step = rig.sweep_deg / f64::from(rig.turntable_steps);
    if let Some(check) = raw.degrees_per_step {
        if check.is_nan() || (check - step).abs() > 1e-9 {
            return Err(Invalid::new("turntable.degrees_per_step", check, format!("{step} (rig.sweep_deg / rig.turntable_steps), or leave it out")));
        }
    }
    Ok(Turntable {
        protocol: raw.protocol,
        port: port("turntable.port", raw.port)?,
        baud: baud("turntable.baud", raw.baud)?,
        startup: raw.startup,
        reply_timeout: seconds("turntable.reply_timeout_s", raw.reply_timeout_s, "a timeout in seconds")?,
        move_timeout: seconds("turntable.move_timeout_s", raw.move_timeout_s, "a timeout in seconds")?,
        max_rate_deg_per_s: within("turntable.max_rate_deg_per_min", raw.max_rate_deg_per_min, 0.1, 1e6, "a rate in degrees per minute")? / 60.0,
        acceleration_deg_per_s2: within("turntable.acceleration_deg_per_s2", raw.acceleration_deg_per_s2, 0.01, 1e6, "an acceleration in degrees per second²")?,
    })
}

/// Reads the calibration `[rig] calibration` names (relative to the config's folder), puts
/// its lights into `raw` as `[[brace.light]]` entries, and writes the config's snapshot
/// with them in place of the key.
fn apply_calibration(path: &Path, text: &str, map: &SourceMap, name: &str, raw: &mut raw::File) -> Result<Calibrated, ConfigError> {
    let key = KeyPath::parse("rig.calibration");
    let refuse = |expected: String| map.locate(Invalid::new("rig.calibration", format!("\"{name}\""), expected));
    if !raw.brace.light.is_empty() {
        return Err(refuse("no [[brace.light]] entries beside it: a light's calibration comes from the file or from the config, not both".into()));
    }
    let file = crate::dataset::folder_of(path).join(name);
    let calibration = Calibration::load(&file, raw.rig.lights).map_err(|e| refuse(format!("a calibration file that reflectrig calibrate wrote ({e})")))?;
    let mut entries = String::new();
    for l in &calibration.light {
        let entry = raw::LightCalibration {
            index: l.index,
            azimuth_deg: Some(l.azimuth_deg + calibration.turntable_offset_deg),
            elevation_deg: Some(l.elevation_deg),
            irradiance: l.irradiance.map(|e| e * raw.brace.irradiance),
            colour: l.colour,
        };
        // f64's Display is exact: the snapshot reads back to the same directions.
        entries += &format!(
            "\n[[brace.light]]\nindex = {}\nazimuth_deg = {}\nelevation_deg = {}\n",
            entry.index,
            entry.azimuth_deg.unwrap_or(0.0),
            entry.elevation_deg.unwrap_or(0.0)
        );
        if let Some(e) = entry.irradiance {
            entries += &format!("irradiance = {e}\n");
        }
        if let Some([r, g, b]) = entry.colour {
            entries += &format!("colour = [{r}, {g}, {b}]\n");
        }
        raw.brace.light.push(entry);
    }
    // The key's line, commented out; the entries at the end, where they extend [brace].
    let at = map.span_of(&key).start;
    let line_start = text[..at].rfind('\n').map_or(0, |i| i + 1);
    let snapshot = format!(
        "{}# {} (written in below by reflectrig from {})\n{}{}\n# The calibration {}:{entries}",
        &text[..line_start],
        text[line_start..].lines().next().unwrap_or(""),
        file.display(),
        text[line_start..].split_once('\n').map_or("", |(_, rest)| rest),
        if text.ends_with('\n') { "" } else { "\n" },
        file.display()
    );
    Ok(Calibrated { path: file, calibration, snapshot })
}

/// Nominal world direction of brace light `i` (DESIGN.md, conventions).
pub fn nominal_light_direction(i: u32, lights: u32) -> [f64; 3] {
    let beta = (f64::from(i) + 0.5) * 180.0 / f64::from(lights);
    let beta = beta.to_radians();
    [beta.cos(), 0.0, beta.sin()]
}

fn validate_brace(raw: raw::Brace, rig: &Rig) -> Result<Brace, Invalid> {
    let irradiance = finite_positive("brace.irradiance", raw.irradiance, "an irradiance")?;
    if !(1..=255).contains(&raw.level) {
        return Err(Invalid::new("brace.level", raw.level, "a light level from 1 to 255"));
    }
    let mut lights: Vec<Light> = (0..rig.lights)
        .map(|i| Light { world_direction: nominal_light_direction(i, rig.lights), irradiance, colour: [1.0; 3], calibration_entry: None })
        .collect();
    let mut seen = vec![false; lights.len()];
    for (n, cal) in raw.light.iter().enumerate() {
        let key = |k: &str| format!("brace.light[{n}].{k}");
        let i = cal.index as usize;
        if i >= lights.len() {
            return Err(Invalid::new(&key("index"), cal.index, format!("a light index below {}", rig.lights)));
        }
        if std::mem::replace(&mut seen[i], true) {
            return Err(Invalid::new(&key("index"), cal.index, "each light calibrated at most once"));
        }
        let light = &mut lights[i];
        if cal.azimuth_deg.is_some() != cal.elevation_deg.is_some() {
            return Err(Invalid::new(
                &key(if cal.azimuth_deg.is_some() { "elevation_deg" } else { "azimuth_deg" }),
                "nothing",
                "both azimuth_deg and elevation_deg, or neither",
            ));
        }
        if let (Some(az), Some(el)) = (cal.azimuth_deg, cal.elevation_deg) {
            if !azimuth_in_range(az) {
                return Err(Invalid::new(&key("azimuth_deg"), az, AZIMUTH_RANGE));
            }
            if !(el.is_finite() && el > 0.0 && el <= 90.0) {
                return Err(Invalid::new(&key("elevation_deg"), el, "an elevation above the horizon, in (0, 90] degrees"));
            }
            light.world_direction = direction_from_az_el(az.to_radians(), el.to_radians());
            light.calibration_entry = Some(n);
        }
        if let Some(e) = cal.irradiance {
            light.irradiance = finite_positive(&key("irradiance"), e, "an irradiance")?;
        }
        if let Some(colour) = cal.colour {
            if colour.iter().any(|c| !(c.is_finite() && *c > 0.0 && *c < 100.0)) {
                return Err(Invalid::new(&key("colour"), format!("{colour:?}"), "three positive factors for R, G and B"));
            }
            light.colour = colour;
        }
    }
    Ok(Brace {
        protocol: raw.protocol,
        port: port("brace.port", raw.port)?,
        baud: baud("brace.baud", raw.baud)?,
        reply_timeout: seconds("brace.reply_timeout_s", raw.reply_timeout_s, "a timeout in seconds")?,
        settle: seconds_or_zero("brace.settle_s", raw.settle_s, "a settle time in seconds")?,
        level: raw.level as u8,
        lights,
    })
}

fn validate_camera(raw: raw::Camera) -> Result<Camera, Invalid> {
    if raw.exposures_s.is_empty() {
        return Err(Invalid::new("camera.exposures_s", "[]", "at least one exposure time in seconds"));
    }
    for (n, &t) in raw.exposures_s.iter().enumerate() {
        let key = format!("camera.exposures_s[{n}]");
        if !(t.is_finite() && (1e-6..=3600.0).contains(&t)) {
            return Err(Invalid::new(&key, t, "an exposure time in seconds, from 1e-6 (1 µs) to 3600"));
        }
        if n > 0 && t <= raw.exposures_s[n - 1] {
            return Err(Invalid::new(
                &key,
                t,
                format!("an exposure longer than the one before it ({}): brackets go from short to long", raw.exposures_s[n - 1]),
            ));
        }
    }
    if raw.saturation_level > 65535 {
        return Err(Invalid::new("camera.saturation_level", raw.saturation_level, "a 16-bit level, at most 65535"));
    }
    if raw.saturation_level <= raw.black_level {
        return Err(Invalid::new("camera.saturation_level", raw.saturation_level, format!("a level above camera.black_level ({})", raw.black_level)));
    }
    if !(raw.elevation_deg.is_finite() && raw.elevation_deg > 0.0 && raw.elevation_deg <= 90.0) {
        return Err(Invalid::new("camera.elevation_deg", raw.elevation_deg, "an elevation above the horizon, in (0, 90] degrees"));
    }
    if !azimuth_in_range(raw.azimuth_deg) {
        return Err(Invalid::new("camera.azimuth_deg", raw.azimuth_deg, AZIMUTH_RANGE));
    }
    if !(raw.blocked_radius_deg.is_finite() && (0.0..45.0).contains(&raw.blocked_radius_deg)) {
        return Err(Invalid::new("camera.blocked_radius_deg", raw.blocked_radius_deg, "an angular radius in [0, 45) degrees"));
    }
    if raw.command.trim().is_empty() {
        return Err(Invalid::new("camera.command", "an empty string", "the gphoto2 program to run"));
    }
    let format = match raw.format.as_deref() {
        None | Some("raw") => ImageFormat::Raw,
        Some("tiff") => ImageFormat::Tiff,
        Some("png") => ImageFormat::Png,
        Some(other) => return Err(Invalid::new("camera.format", format!("{other:?}"), "\"raw\", \"tiff\" or \"png\"")),
    };
    if raw.backend == CameraBackend::Simulated && raw.format.is_some() {
        return Err(Invalid::new(
            "camera.format",
            format!("{:?}", format.name()),
            "no format with the simulated camera, whose frames come in-process (serve the world and use backend = \"gphoto2\" for its RAW files)",
        ));
    }
    use crate::capture::demosaic::Demosaic;
    let demosaic = match raw.demosaic.as_deref() {
        None => Demosaic::Malvar,
        Some(name) => Demosaic::from_name(name).ok_or_else(|| {
            let names: Vec<String> = Demosaic::ALL.iter().map(|d| format!("{:?}", d.name())).collect();
            Invalid::new("camera.demosaic", format!("{name:?}"), format!("one of {}", names.join(", ")))
        })?,
    };
    let color_matrix = match &raw.color_matrix {
        None => None,
        Some(m) => {
            let values: [f64; 9] = m.as_slice().try_into().ok().filter(|v: &[f64; 9]| v.iter().all(|x| x.is_finite())).ok_or_else(|| {
                Invalid::new("camera.color_matrix", format!("{m:?}"), "9 finite numbers: the XYZ-to-camera matrix, row by row, as a DNG's ColorMatrix")
            })?;
            crate::capture::develop::Develop { demosaic, color_matrix: Some(values), white_balance: None }
                .rgb_from_camera(None)
                .map_err(|e| Invalid::new("camera.color_matrix", format!("{m:?}"), format!("an invertible matrix that sees white ({e})")))?;
            Some(values)
        }
    };
    let white_balance = match &raw.white_balance {
        None => None,
        Some(w) => Some(
            <[f64; 3]>::try_from(w.as_slice())
                .ok()
                .filter(|v| v.iter().all(|x| x.is_finite() && *x > 0.0 && *x <= 100.0))
                .ok_or_else(|| Invalid::new("camera.white_balance", format!("{w:?}"), "3 multipliers of the camera's red, green and blue, each in (0, 100]"))?,
        ),
    };
    Ok(Camera {
        backend: raw.backend,
        exposures: raw.exposures_s.iter().map(|&t| Duration::from_secs_f64(t)).collect(),
        black_level: raw.black_level as u16,
        saturation_level: raw.saturation_level as u16,
        gain: finite_positive("camera.gain", raw.gain, "a gain in digital numbers per unit radiance·second")?,
        readout: seconds_or_zero("camera.readout_s", raw.readout_s, "a readout time in seconds")?,
        direction: direction_from_az_el(raw.azimuth_deg.to_radians(), raw.elevation_deg.to_radians()),
        blocked_radius_deg: raw.blocked_radius_deg,
        command: raw.command,
        capture_timeout: seconds("camera.capture_timeout_s", raw.capture_timeout_s, "a timeout in seconds")?,
        format,
        develop: crate::capture::develop::Develop { demosaic, color_matrix, white_balance },
    })
}

/// What a config's azimuth may be: two turns either way hold a calibration file's azimuth
/// (within one turn) plus its turntable offset (within half a turn), which its
/// `[[brace.light]]` entries are. Far beyond, an azimuth is a slip, and at 1e300 degrees
/// the conversion to radians loses the angle.
const AZIMUTH_RANGE: &str = "an azimuth in degrees, from -720 to 720";

fn azimuth_in_range(azimuth_deg: f64) -> bool {
    (-720.0..=720.0).contains(&azimuth_deg)
}

fn validate_capture(raw: raw::Capture) -> Result<Capture, Invalid> {
    if raw.retries > 100 {
        return Err(Invalid::new("capture.retries", raw.retries, "at most 100 retries"));
    }
    if !(1..=256).contains(&raw.queue_depth) {
        return Err(Invalid::new("capture.queue_depth", raw.queue_depth, "a queue of 1 to 256 brackets"));
    }
    if !(raw.ambient_limit.is_finite() && raw.ambient_limit > 0.0 && raw.ambient_limit < 1.0) {
        return Err(Invalid::new("capture.ambient_limit", raw.ambient_limit, "a fraction of the sensor's range, in (0, 1)"));
    }
    Ok(Capture {
        bracketing: raw.bracketing,
        keep_raw: raw.keep_raw,
        retries: raw.retries,
        queue_depth: raw.queue_depth as usize,
        ambient_limit: raw.ambient_limit,
    })
}

fn validate_processing(raw: raw::Processing) -> Result<Processing, Invalid> {
    let Ok(method) = raw.method.parse::<crate::recon::Method>() else {
        let names = crate::recon::METHOD_NAMES.join(", ");
        return Err(Invalid::new("processing.method", format!("{:?}", raw.method), format!("one of {names}")));
    };
    let Ok(basis) = raw.basis.parse::<crate::wavelet::Kernel>() else {
        let names: Vec<&str> = crate::wavelet::Kernel::ALL.iter().map(|k| k.name()).collect();
        return Err(Invalid::new("processing.basis", format!("{:?}", raw.basis), format!("one of {}", names.join(", "))));
    };
    let cells = reflectrig_core::sphere::LatLong::RIG.len();
    let selection = crate::field::Rule::from_options(raw.coeffs.map(|k| k as usize), raw.threshold, cells).map_err(|e| {
        use crate::field::RuleError;
        match e {
            RuleError::Coeffs { k, cells } => Invalid::new("processing.coeffs", k, format!("from 1 to {cells} coefficients per pixel")),
            RuleError::Threshold(t) => Invalid::new("processing.threshold", t, "a relative L2 error in (0, 1), such as 0.002"),
            RuleError::Both => Invalid::new("processing.threshold", "both coeffs and threshold", "one of coeffs or threshold"),
            RuleError::Neither => Invalid::new("processing", "neither coeffs nor threshold", "coeffs = K or threshold = T"),
        }
    })?;
    let slurm_only = |key: &str, given: bool| if given { Err(Invalid::new(key, "set", "only with runner = \"slurm\"")) } else { Ok(()) };
    let runner = match raw.runner.as_deref() {
        None | Some("local") => {
            slurm_only("processing.shards", raw.shards.is_some())?;
            slurm_only("processing.partition", raw.partition.is_some())?;
            slurm_only("processing.time", raw.time.is_some())?;
            Runner::Local
        }
        Some("slurm") => {
            let shards = raw.shards.unwrap_or(4) as usize;
            if !(1..=1000).contains(&shards) {
                return Err(Invalid::new("processing.shards", shards, "from 1 to 1000 array tasks"));
            }
            for (key, value) in [("processing.partition", &raw.partition), ("processing.time", &raw.time)] {
                if let Some(v) = value.as_ref().filter(|v| v.is_empty() || !v.chars().all(|c| c.is_ascii_alphanumeric() || "-_:.".contains(c))) {
                    return Err(Invalid::new(key, format!("{v:?}"), "a Slurm name or time (letters, digits, - _ : .)"));
                }
            }
            Runner::Slurm { shards, partition: raw.partition, time: raw.time }
        }
        Some(other) => return Err(Invalid::new("processing.runner", format!("{other:?}"), "\"local\" or \"slurm\"")),
    };
    Ok(Processing { method, basis, selection, runner })
}

/// Rejects a rig whose calibration puts two samples in the same direction: the
/// reconstructions' triangulations and least squares would be singular.
fn check_distinct_directions(config: &RigConfig) -> Result<(), Invalid> {
    let set = super::geometry::DirectionSet::from_config(config);
    let cos_min = DUPLICATE_DEG.to_radians().cos();
    let d = set.directions();
    for a in 0..d.len() {
        for b in a + 1..d.len() {
            let dot = d[a][0] * d[b][0] + d[a][1] * d[b][1] + d[a][2] * d[b][2];
            if dot > cos_min {
                let (sa, sb) = (set.sample(a), set.sample(b));
                let lights = &config.brace.lights;
                let entry = lights[sb.light as usize].calibration_entry.or(lights[sa.light as usize].calibration_entry);
                let key = match entry {
                    Some(n) => format!("brace.light[{n}]"),
                    None => "brace.light".into(),
                };
                return Err(Invalid::new(
                    &key,
                    format!("sample {a} (step {}, light {}) and sample {b} (step {}, light {}) in the same direction", sa.step, sa.light, sb.step, sb.light),
                    format!("directions at least {DUPLICATE_DEG}° apart"),
                ));
            }
        }
    }
    Ok(())
}
