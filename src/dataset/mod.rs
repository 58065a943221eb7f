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
pub mod journal;
pub mod plan;
pub mod read;

pub const MANIFEST: &str = "manifest.toml";
pub const JOURNAL: &str = "journal.jsonl";
pub const SAMPLES: &str = "samples";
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
    #[error("the rig config differs from the one {} was captured with:\n{}\nresume with the dataset's own config (leave out --config) or capture into a new folder", dir.display(), differences.join("\n"))]
    ConfigDiffers { dir: PathBuf, differences: Vec<String> },
    /// The output folder already holds something.
    #[error("{} already holds a dataset; continue it with `reflectrig capture --resume {}`, or choose an empty folder", dir.display(), dir.display())]
    NotEmpty { dir: PathBuf },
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
    pub file: String,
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
    f.insert("brace.level".into(), config.brace.level.to_string());
    let cam = &config.camera;
    f.insert("camera.backend".into(), format!("{:?}", cam.backend));
    f.insert("camera.exposures_s".into(), format!("{:?}", cam.exposures.iter().map(|t| t.as_secs_f64()).collect::<Vec<_>>()));
    f.insert("camera.black_level".into(), cam.black_level.to_string());
    f.insert("camera.saturation_level".into(), cam.saturation_level.to_string());
    f.insert("camera.gain".into(), format!("{}", cam.gain));
    f.insert("capture.bracketing".into(), format!("{:?}", config.capture.bracketing));
    #[cfg(feature = "simulated-rig")]
    if let Some(sim) = &config.simulator {
        // Everything of the world but how fast it runs and what goes wrong on the way.
        let mut world = sim.clone();
        world.time_scale = 0.0;
        world.faults = Default::default();
        f.insert("simulator".into(), format!("{world:?}"));
    }
    f
}

/// File name of sample `index`.
pub fn sample_file(index: usize) -> String {
    format!("{SAMPLES}/{index:04}.exr")
}

impl Manifest {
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
        let text = std::fs::read_to_string(&path).map_err(|source| DatasetError::Read { path: path.clone(), source })?;
        let manifest: Manifest = toml::from_str(&text).map_err(|e| DatasetError::Manifest { path: path.clone(), message: e.to_string() })?;
        if manifest.format != FORMAT || manifest.version != VERSION {
            return Err(DatasetError::Manifest { path, message: format!("format {} version {}", manifest.format, manifest.version) });
        }
        Ok(manifest)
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
            if was != is {
                differences.push(format!(
                    "  {key}: dataset {}, config {}",
                    was.map(String::as_str).unwrap_or("(none)"),
                    is.map(String::as_str).unwrap_or("(none)")
                ));
            }
        }
        if differences.is_empty() {
            Ok(())
        } else {
            Err(DatasetError::ConfigDiffers { dir: dir.to_path_buf(), differences })
        }
    }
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

/// Writes `bytes` to `path` so that a crash leaves the old file or the new one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DatasetError> {
    let dir = folder_of(path);
    let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp"));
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
    image.write().non_parallel().to_buffered(&mut bytes).map_err(|e| e.to_string())?;
    Ok(bytes.into_inner())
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
pub fn create(dir: &Path) -> Result<(), DatasetError> {
    if dir.join(MANIFEST).exists() || dir.join(JOURNAL).exists() {
        return Err(DatasetError::NotEmpty { dir: dir.to_path_buf() });
    }
    std::fs::create_dir_all(dir.join(SAMPLES)).map_err(write_error(dir))?;
    sync_dir(dir)
}

/// Removes temporary files a crash left behind.
pub fn remove_leftovers(dir: &Path) {
    for sub in [dir.to_path_buf(), dir.join(SAMPLES)] {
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
