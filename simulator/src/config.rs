//! The simulated world's own reading of a rig config.
//!
//! The world is the physical truth, so it does not share the controller's types: it reads
//! the geometry, device timings and `[simulator]` section of the same TOML file with types
//! of its own. Sections that belong to the controller alone are ignored here, but inside
//! `[simulator]` every key must be known.

use serde::Deserialize;

/// What can be wrong with the simulator's part of a rig config.
#[derive(Debug, thiserror::Error)]
pub enum SimConfigError {
    /// The TOML did not match the schema; the error carries the byte span.
    #[error("{0}")]
    Toml(#[from] toml::de::Error),
    /// A value that parses but makes no physical sense.
    #[error("{key}: found {found}, expected {expected}")]
    Invalid { key: String, found: String, expected: String },
}

fn invalid(key: &str, found: impl std::fmt::Display, expected: &str) -> SimConfigError {
    SimConfigError::Invalid { key: key.into(), found: found.to_string(), expected: expected.into() }
}

/// The scenes the world can put on the turntable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScenePreset {
    /// A diffuse floor with a diffuse, a glossy and a sharp specular sphere and a raised bar.
    Spheres,
    /// A height field of stones with strong self-shadowing.
    Stones,
    /// What a lab puts on the table to calibrate its lights: a chrome sphere and a matte
    /// grey card on a dark floor ([`crate::scene::Scene::calibration`]).
    Calibration,
}

impl ScenePreset {
    /// The name a rig config uses for it.
    pub fn name(self) -> &'static str {
        match self {
            ScenePreset::Spheres => "spheres",
            ScenePreset::Stones => "stones",
            ScenePreset::Calibration => "calibration",
        }
    }
}

/// Which serial port a `vanish_at_command` fault unplugs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VanishPort {
    Turntable,
    Brace,
}

/// Faults the world injects on purpose, each deterministic given `seed`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Faults {
    pub seed: u64,
    /// Probability that a byte the firmware sends is lost.
    pub drop_rate: f64,
    /// Probability that a byte the firmware sends is replaced by another.
    pub garble_rate: f64,
    /// Probability that a reply is held back by `delay_s`.
    pub delay_rate: f64,
    pub delay_s: f64,
    /// GRBL raises `ALARM:1` in the middle of these moves (1-based move counts).
    pub alarm_at_move: Vec<u64>,
    /// GRBL resets spontaneously (banner, position lost) before these moves.
    pub reset_at_move: Vec<u64>,
    /// The `vanish_port` disappears at these commands (1-based lines it received) and
    /// returns as a new pty after `vanish_s`; a turntable that returns has rebooted.
    pub vanish_at_command: Vec<u64>,
    pub vanish_port: VanishPort,
    pub vanish_s: f64,
    /// The brace answers `ERR` to these commands (1-based).
    pub brace_error_at_command: Vec<u64>,
    /// The camera is busy at these captures (1-based): that capture fails once.
    pub camera_busy_at_capture: Vec<u64>,
    /// The camera ignores the requested exposure at these captures (1-based).
    pub ignore_exposure_at_capture: Vec<u64>,
    /// A RAW file's EXIF exposure time says twice the shutter at these captures (1-based),
    /// as a camera whose dial slipped between the read-back and the shot.
    pub exif_exposure_wrong_at_capture: Vec<u64>,
    /// A RAW file's ISO is 200 instead of 100 at these captures (1-based).
    pub iso_changed_at_capture: Vec<u64>,
    /// These lights do not come on the first `dark_light_tries` times they are switched on.
    pub dark_lights: Vec<u32>,
    pub dark_light_tries: u32,
}

impl Default for Faults {
    fn default() -> Self {
        Faults {
            seed: 1,
            drop_rate: 0.0,
            garble_rate: 0.0,
            delay_rate: 0.0,
            delay_s: 5.0,
            alarm_at_move: Vec::new(),
            reset_at_move: Vec::new(),
            vanish_at_command: Vec::new(),
            vanish_port: VanishPort::Turntable,
            vanish_s: 1.0,
            brace_error_at_command: Vec::new(),
            camera_busy_at_capture: Vec::new(),
            ignore_exposure_at_capture: Vec::new(),
            exif_exposure_wrong_at_capture: Vec::new(),
            iso_changed_at_capture: Vec::new(),
            dark_lights: Vec::new(),
            dark_light_tries: 1,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSimulator {
    scene: ScenePreset,
    #[serde(default = "one")]
    seed: u64,
    width: u32,
    height: u32,
    #[serde(default = "one_f")]
    time_scale: f64,
    gain: Option<f64>,
    #[serde(default = "default_read_noise")]
    read_noise_dn: f64,
    #[serde(default = "one_f")]
    electrons_per_dn: f64,
    #[serde(default)]
    ambient: f64,
    #[serde(default)]
    light_jitter_deg: f64,
    #[serde(default)]
    intensity_spread: f64,
    #[serde(default)]
    table_start_deg: f64,
    #[serde(default)]
    faults: Faults,
}

fn one() -> u64 {
    1
}
fn one_f() -> f64 {
    1.0
}
fn default_read_noise() -> f64 {
    2.0
}

// The controller's sections, as far as the world needs them; other keys are not ours.
#[derive(Debug, Deserialize)]
struct RawRig {
    turntable_steps: u32,
    sweep_deg: f64,
    lights: u32,
}
#[derive(Debug, Deserialize)]
struct RawTurntable {
    max_rate_deg_per_min: f64,
    acceleration_deg_per_s2: f64,
}
/// How the brace's controller is spoken to (the world's own name for it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BraceWire {
    Line,
    EnttecDmx,
}

#[derive(Debug, Deserialize)]
struct RawBrace {
    protocol: BraceWire,
    #[serde(default = "one_f")]
    irradiance: f64,
}
#[derive(Debug, Deserialize)]
struct RawCamera {
    black_level: u16,
    saturation_level: u16,
    gain: f64,
    readout_s: f64,
    azimuth_deg: f64,
    elevation_deg: f64,
    blocked_radius_deg: f64,
}
#[derive(Debug, Deserialize)]
struct RawFile {
    rig: RawRig,
    turntable: RawTurntable,
    brace: RawBrace,
    camera: RawCamera,
    simulator: Option<RawSimulator>,
}

/// The simulated world, as a rig config describes it.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    pub scene: ScenePreset,
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    /// Real seconds per simulated second: 0 makes every move and exposure instant.
    pub time_scale: f64,
    pub turntable_steps: u32,
    pub sweep_deg: f64,
    pub lights: u32,
    /// GRBL `$110` and `$120` of the rotary axis.
    pub max_rate_deg_per_min: f64,
    pub acceleration_deg_per_s2: f64,
    /// Irradiance of a light at full level before per-light spread.
    pub irradiance: f64,
    pub brace_wire: BraceWire,
    /// Digital numbers per unit radiance per second of exposure.
    pub gain: f64,
    pub black_level: u16,
    pub saturation_level: u16,
    pub read_noise_dn: f64,
    pub electrons_per_dn: f64,
    pub readout_s: f64,
    /// Ambient radiance reaching every pixel, lights on or off.
    pub ambient: f64,
    pub camera_azimuth_deg: f64,
    pub camera_elevation_deg: f64,
    pub camera_blocked_radius_deg: f64,
    /// How far each light really sits from its nominal place on the arc.
    pub light_jitter_deg: f64,
    /// Relative spread of the lights' intensities and colours.
    pub intensity_spread: f64,
    /// Where the table physically stands when the world powers on, in degrees from its
    /// home switch: a session that ended mid-sweep leaves it there, and homing then takes
    /// the move back (0, the default, makes homing instant).
    pub table_start_deg: f64,
    pub faults: Faults,
}

impl SimConfig {
    /// Reads the world from a rig config's text; `Ok(None)` when it has no `[simulator]`.
    pub fn parse(text: &str) -> Result<Option<SimConfig>, SimConfigError> {
        let raw: RawFile = toml::from_str(text)?;
        let Some(sim) = raw.simulator else { return Ok(None) };
        let config = SimConfig {
            scene: sim.scene,
            seed: sim.seed,
            width: sim.width,
            height: sim.height,
            time_scale: sim.time_scale,
            turntable_steps: raw.rig.turntable_steps,
            sweep_deg: raw.rig.sweep_deg,
            lights: raw.rig.lights,
            max_rate_deg_per_min: raw.turntable.max_rate_deg_per_min,
            acceleration_deg_per_s2: raw.turntable.acceleration_deg_per_s2,
            irradiance: raw.brace.irradiance,
            brace_wire: raw.brace.protocol,
            gain: sim.gain.unwrap_or(raw.camera.gain),
            black_level: raw.camera.black_level,
            saturation_level: raw.camera.saturation_level,
            read_noise_dn: sim.read_noise_dn,
            electrons_per_dn: sim.electrons_per_dn,
            readout_s: raw.camera.readout_s,
            ambient: sim.ambient,
            camera_azimuth_deg: raw.camera.azimuth_deg,
            camera_elevation_deg: raw.camera.elevation_deg,
            camera_blocked_radius_deg: raw.camera.blocked_radius_deg,
            light_jitter_deg: sim.light_jitter_deg,
            intensity_spread: sim.intensity_spread,
            table_start_deg: sim.table_start_deg,
            faults: sim.faults,
        };
        config.validate()?;
        Ok(Some(config))
    }

    fn validate(&self) -> Result<(), SimConfigError> {
        let s = "simulator";
        if !(1..=8192).contains(&self.width) {
            return Err(invalid(&format!("{s}.width"), self.width, "an image width from 1 to 8192 pixels"));
        }
        if !(1..=8192).contains(&self.height) {
            return Err(invalid(&format!("{s}.height"), self.height, "an image height from 1 to 8192 pixels"));
        }
        let non_negative = [
            ("time_scale", self.time_scale),
            ("read_noise_dn", self.read_noise_dn),
            ("ambient", self.ambient),
            ("light_jitter_deg", self.light_jitter_deg),
            ("intensity_spread", self.intensity_spread),
            ("faults.delay_s", self.faults.delay_s),
            ("faults.vanish_s", self.faults.vanish_s),
        ];
        for (key, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(&format!("{s}.{key}"), v, "a finite number ≥ 0"));
            }
        }
        // Far beyond the first three, waits overflow a Duration, and well before, a dry run
        // never ends; noise beyond the 16-bit range or a light jittered beyond the
        // horizon simulates no camera or brace.
        for (key, v, max) in [
            ("time_scale", self.time_scale, 1000.0),
            ("faults.delay_s", self.faults.delay_s, 3600.0),
            ("faults.vanish_s", self.faults.vanish_s, 3600.0),
            ("read_noise_dn", self.read_noise_dn, 65535.0),
            ("light_jitter_deg", self.light_jitter_deg, 90.0),
        ] {
            if v > max {
                return Err(invalid(&format!("{s}.{key}"), v, &format!("at most {max}")));
            }
        }
        // Beyond these, every frame clips or its shot noise swamps the 16-bit range: no
        // camera's sensor. Many electrons per number is a sensor without shot noise, which
        // the tests use.
        if !(self.gain.is_finite() && self.gain > 0.0 && self.gain <= 1e30) {
            return Err(invalid(&format!("{s}.gain"), self.gain, "a sensor gain > 0 and at most 1e30"));
        }
        if !(self.electrons_per_dn.is_finite() && self.electrons_per_dn >= 1e-6) {
            return Err(invalid(&format!("{s}.electrons_per_dn"), self.electrons_per_dn, "at least 1e-6 electrons per digital number"));
        }
        if !(self.table_start_deg.is_finite() && self.table_start_deg.abs() <= 360.0) {
            return Err(invalid(&format!("{s}.table_start_deg"), self.table_start_deg, "an angle from -360 to 360 degrees"));
        }
        if self.intensity_spread >= 0.5 {
            return Err(invalid(&format!("{s}.intensity_spread"), self.intensity_spread, "a relative spread below 0.5"));
        }
        for (key, v) in [("drop_rate", self.faults.drop_rate), ("garble_rate", self.faults.garble_rate), ("delay_rate", self.faults.delay_rate)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(invalid(&format!("{s}.faults.{key}"), v, "a probability from 0 to 1"));
            }
        }
        for (n, &light) in self.faults.dark_lights.iter().enumerate() {
            if light >= self.lights {
                return Err(invalid(&format!("{s}.faults.dark_lights[{n}]"), light, &format!("a light index below {}", self.lights)));
            }
        }
        Ok(())
    }
}
