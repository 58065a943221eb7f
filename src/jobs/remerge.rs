//! `remerge`: every sample of a dataset rebuilt from its kept RAW files (`[capture]
//! keep_raw`), with the settings and noise floor the capture used, and checked against
//! the journal's checksum. A sample file that is missing or damaged is written again when
//! its rebuild matches the journal; one whose rebuild does not match is reported and left
//! as it is, so that nothing the capture wrote is lost.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::{JobError, ProgressSink};
use crate::capture::hdr::{self, Sensor};
use crate::dataset::{self, journal::Journal, Manifest};
use crate::devices::raw;
use crate::rig::RigConfig;

/// What to remerge.
#[derive(Debug, Clone)]
pub struct RemergeSpec {
    pub dataset: PathBuf,
}

/// What a remerge found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Remerged {
    /// Rebuilt byte for byte as the capture wrote them, and still on disk so.
    pub identical: usize,
    /// Missing or damaged on disk, rebuilt to the journal's bytes and written again.
    pub restored: Vec<usize>,
    /// Rebuilt to other bytes than the journal's: (sample, why). Left as they were.
    pub differing: Vec<(usize, String)>,
}

/// The kept RAW files of sample `index`, by exposure index.
fn raw_files(dir: &Path, index: usize) -> Result<Vec<(usize, PathBuf)>, JobError> {
    let folder = dir.join(dataset::RAW);
    let entries = std::fs::read_dir(&folder)
        .map_err(|e| JobError::Invalid(format!("{}: {e}; remerge needs a capture with [capture] keep_raw = true", folder.display())))?;
    let prefix = format!("{index:04}-");
    let mut files: Vec<(usize, PathBuf)> = entries
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let rest = name.strip_prefix(&prefix)?;
            let (j, _suffix) = rest.split_once('.')?;
            Some((j.parse().ok()?, e.path()))
        })
        .collect();
    files.sort();
    Ok(files)
}

pub fn remerge(spec: &RemergeSpec, progress: &dyn ProgressSink) -> Result<Remerged, JobError> {
    let dir = &spec.dataset;
    let manifest = Manifest::read(dir)?;
    super::capture::refuse_import(dir, &manifest, "it has no RAW files of a capture to rebuild its samples from")?;
    let config = RigConfig::parse(&dir.join(dataset::MANIFEST_CONFIG), &manifest.config_toml)?;
    // The writer's lock: no capture may write while samples are rewritten.
    let (_journal, entries) = Journal::open(dir, &manifest, dataset::lock(dir)?)?;
    let mut report = Remerged::default();
    progress.start(entries.len() as u64, "samples");
    for (&index, entry) in &entries {
        let planned = manifest
            .sample
            .iter()
            .find(|s| s.index == index)
            .ok_or_else(|| JobError::Invalid(format!("journaled sample {index} is not in the manifest's plan")))?;
        let Some(noise_floor_dn) = entry.noise_floor_dn else {
            return Err(JobError::Invalid(format!("sample {index}'s journal entry has no noise floor: it was captured before remerge could rebuild samples")));
        };
        let files = raw_files(dir, index)?;
        if files.len() != entry.exposures_s.len() {
            report.differing.push((index, format!("{} RAW files kept for {} exposures", files.len(), entry.exposures_s.len())));
            progress.step();
            continue;
        }
        let mut frames = Vec::with_capacity(files.len());
        for (_, path) in &files {
            let bytes = std::fs::read(path).map_err(|e| JobError::Failed(format!("cannot read {}: {e}", path.display())))?;
            frames.push(raw::decode(Arc::new(bytes), path).map_err(|e| JobError::Failed(e.to_string()))?);
        }
        let sensor = Sensor::with_noise_floor(&config, noise_floor_dn);
        let merged = hdr::merge(&frames, &sensor, planned.channel_irradiance()).map_err(|e| JobError::Failed(format!("sample {index}: {e}")))?;
        let used: Vec<f64> = frames.iter().map(|f| f.exposure_s).collect();
        let bytes = dataset::encode_sample(&merged, planned, &used).map_err(|e| JobError::Failed(format!("cannot encode sample {index}: {e}")))?;
        if dataset::sha256_hex(&bytes) != entry.sha256 {
            report.differing.push((index, "the rebuilt sample's bytes differ from the journal's".into()));
        } else {
            let path = dir.join(&planned.file);
            let on_disk = std::fs::read(&path).ok();
            if on_disk.as_deref() == Some(&bytes[..]) {
                report.identical += 1;
            } else {
                dataset::write_atomic(&path, &bytes)?;
                report.restored.push(index);
            }
        }
        progress.step();
    }
    progress.finish();
    Ok(report)
}
