//! `relight`: a field under new lighting, one frame at a time; each frame's lighting is
//! made, projected, cut and written before the next, so an animation of any length holds
//! one frame in memory. The field is mapped ([`crate::field::mapped`]), so a frame reads
//! only the runs of the coefficients its cut keeps and memory stays bounded whatever the
//! field's size; `--exact` reads the whole field into memory and relights every pixel's
//! every kept coefficient, the reference the cut is measured against.

use std::path::{Path, PathBuf};

use reflectrig_core::image_io::{write_exr, write_preview, ImageError};
use reflectrig_core::sphere::LatLong;

use super::{JobError, ProgressSink};
use crate::field::file::{FieldError, Reader};
use crate::field::mapped::MappedField;
use crate::relight::mapped::{relight_mapped, Damaged};
use crate::relight::{project_field, relight, LightSpec};
use crate::wavelet::Kernel;

/// The relative L2 error the lighting cut may add by default, as estimated. Measured
/// (`cargo bench --bench relight`), the added error is 1 to 3.4 times the estimate: 0.1 %
/// keeps it under 0.5 % for the sliver, the sky and the directional light.
pub const DEFAULT_CUT: f64 = 0.001;

/// How frames are relit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Relighting {
    /// The lighting cut at this estimated relative L2 error (0: every coefficient the
    /// lighting and the field share, which is exact), on the mapped field.
    Cut(f64),
    /// Every pixel's every kept coefficient, the whole field in memory (`--exact`).
    Exact,
}

/// What to relight, under what, and where the frames go.
#[derive(Debug, Clone)]
pub struct RelightSpec {
    /// A field file written by `process`.
    pub field: PathBuf,
    pub light: LightSpec,
    /// Where the frames go: `frame_NNNN.exr` (linear) and `frame_NNNN.png` (tone-mapped).
    pub out: PathBuf,
    pub relighting: Relighting,
    /// Replace the frames an earlier relight left in `out` (which are refused otherwise).
    pub force: bool,
}

/// What `relight` did.
#[derive(Debug, Clone)]
pub struct Relit {
    pub frames: usize,
    /// Mean seconds per frame to project, cut and relight, without writing.
    pub seconds_per_frame: f64,
    /// With the cut: the mean of the lighting coefficients kept per frame, and of those
    /// the lighting and field share.
    pub kept: Option<(f64, f64)>,
    /// With the cut: the largest estimated error it added to a frame.
    pub estimate: f64,
    /// Whether the field was mapped (version 4 on) rather than laid out in memory.
    pub mapped: bool,
}

pub fn relight_frames(spec: &RelightSpec, progress: &dyn ProgressSink) -> Result<Relit, JobError> {
    super::refuse_output_inside("--out", &spec.field, &spec.out)?;
    super::check_output_folder(&spec.out)?;
    let earlier = earlier_frames(&spec.out)?;
    if let (Some(first), Some(last), false) = (earlier.first(), earlier.last(), spec.force) {
        let frames = earlier.len();
        return Err(JobError::Invalid(format!(
            "--out {} holds {frames} frame{} of an earlier relight (frame_{first:04} to frame_{last:04}), which this one would mix with its own: give --force to replace them, or another folder",
            spec.out.display(),
            if frames == 1 { "" } else { "s" }
        )));
    }
    let lightings = spec.light.lightings()?;
    let reader = Reader::open(&spec.field)?;
    let h = reader.header.clone();
    let kernel: Kernel = h.basis.parse().map_err(|e| JobError::Invalid(format!("{}: {e}", spec.field.display())))?;
    let grid = LatLong { cols: h.grid_cols, rows: h.grid_rows };
    let source = match spec.relighting {
        Relighting::Exact => {
            let mut reader = reader;
            Source::Exact(reader.read_all()?)
        }
        Relighting::Cut(error) => Source::Cut { field: Box::new(MappedField::open(reader)?), error },
    };
    let mapped = matches!(&source, Source::Cut { field, .. } if field.mapped);
    super::output_folder(&spec.out)?;
    crate::dataset::remove_abandoned(&spec.out, is_frame_temporary, "an unfinished frame of a relight that was killed");
    if !earlier.is_empty() {
        remove_frames(&spec.out, &earlier)?;
        tracing::info!("{}: removed the {} frames of an earlier relight (--force)", spec.out.display(), earlier.len());
    }
    progress.start(lightings.len() as u64, "frames");
    let (mut busy, mut kept, mut shared, mut estimate) = (0.0, 0usize, 0usize, 0f64);
    for (f, lighting) in lightings.iter().enumerate() {
        let t = std::time::Instant::now();
        let light = project_field(kernel, h.lattice.as_ref(), &grid, &lighting.on_grid(&grid));
        let (mut image, cut) = source.frame(&light, &spec.field)?;
        crate::relight::add_lobes(&mut image, source.lobes(), lighting, &grid);
        crate::relight::check_relit(&image, h.width).map_err(|why| JobError::Invalid(format!("frame {f}: {why}")))?;
        busy += t.elapsed().as_secs_f64();
        if let Some((k, s, e)) = cut {
            (kept, shared, estimate) = (kept + k, shared + s, estimate.max(e));
        }
        write_frame(&spec.out, f, h.width, h.height, &image)?;
        progress.step();
    }
    progress.finish();
    let frames = lightings.len().max(1) as f64;
    Ok(Relit {
        frames: lightings.len(),
        seconds_per_frame: busy / frames,
        kept: matches!(spec.relighting, Relighting::Cut(_)).then(|| (kept as f64 / frames, shared as f64 / frames)),
        estimate,
        mapped,
    })
}

/// The field, as the relighting reads it.
enum Source {
    Exact(crate::field::Field),
    Cut { field: Box<MappedField>, error: f64 },
}

impl Source {
    fn lobes(&self) -> &[(usize, crate::recon::lobe::Lobe)] {
        match self {
            Source::Exact(field) => &field.lobes,
            Source::Cut { field, .. } => &field.lobes,
        }
    }

    /// A frame under the projected `light`, and with the cut, how many coefficients it
    /// kept, of how many shared, and its estimated error.
    #[allow(clippy::type_complexity)]
    fn frame(&self, light: &[Vec<f32>; 3], path: &Path) -> Result<(Vec<[f32; 3]>, Option<(usize, usize, f64)>), JobError> {
        match self {
            Source::Exact(field) => Ok((relight(field, light), None)),
            Source::Cut { field, error } => {
                let kept = field.cut(light, *error);
                let image = relight_mapped(field, &kept.coefficients).map_err(|d| damaged(path, d))?;
                Ok((image, Some((kept.coefficients.len(), kept.candidates, kept.estimate))))
            }
        }
    }
}

/// A tile the mapped path could not relight: its bytes changed since they were written
/// (the checksum says so), or they hold what no field is written with.
fn damaged(path: &Path, d: Damaged) -> JobError {
    let checked = Reader::open(path).and_then(|mut r| r.tile_bytes(d.tile).map(|_| ()));
    JobError::from(match checked {
        Err(e) => e,
        Ok(()) => FieldError::Invalid { path: path.to_path_buf(), what: format!("tile {}: a run or a scale that no field is written with", d.tile) },
    })
}

fn write_frame(dir: &Path, f: usize, width: usize, height: usize, image: &[[f32; 3]]) -> Result<(), ImageError> {
    for (extension, write) in FRAME_FILES {
        write_whole(&dir.join(format!("frame_{f:04}.{extension}")), |to| write(to, width, height, image))?;
    }
    Ok(())
}

type WriteImage = fn(&Path, usize, usize, &[[f32; 3]]) -> Result<(), ImageError>;

/// A frame's files: the linear EXR and the tone-mapped PNG.
const FRAME_FILES: [(&str, WriteImage); 2] = [("exr", write_exr), ("png", write_preview)];

/// The number of a frame's file name: one [`write_frame`] gives (`frame_NNNN.exr` or
/// `.png`, four digits or more, no other leading zero).
fn frame_number(name: &str) -> Option<usize> {
    let (digits, extension) = name.strip_prefix("frame_")?.split_once('.')?;
    let number: usize = digits.parse().ok().filter(|_| digits.bytes().all(|b| b.is_ascii_digit()))?;
    (format!("{number:04}") == digits && FRAME_FILES.iter().any(|(e, _)| *e == extension)).then_some(number)
}

/// Whether `name` is a frame's temporary ([`write_whole`]'s `.frame_NNNN.ext.XXXXXX.partial`).
fn is_frame_temporary(name: &str) -> bool {
    let unfinished = name.strip_prefix('.').and_then(|n| n.strip_suffix(".partial")).and_then(|n| n.rsplit_once('.'));
    unfinished.is_some_and(|(frame, _)| frame_number(frame).is_some())
}

/// The numbers of the frames an earlier relight left in `dir`, ascending (none if `dir` is
/// yet to be made).
fn earlier_frames(dir: &Path) -> Result<Vec<usize>, JobError> {
    let listing = match std::fs::read_dir(dir) {
        Ok(listing) => listing,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(JobError::write(dir)(e)),
    };
    let mut numbers: Vec<usize> = listing.flatten().filter_map(|e| frame_number(&e.file_name().to_string_lossy())).collect();
    numbers.sort_unstable();
    numbers.dedup();
    Ok(numbers)
}

/// Removes frames `numbers` from `dir`: each of their files there is.
fn remove_frames(dir: &Path, numbers: &[usize]) -> Result<(), JobError> {
    for f in numbers {
        for (extension, _) in FRAME_FILES {
            let path = dir.join(format!("frame_{f:04}.{extension}"));
            match std::fs::remove_file(&path) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(JobError::write(&path)(e)),
                _ => {}
            }
        }
    }
    Ok(())
}

/// Writes `path` through `write` under a temporary name beside it, renamed into place once
/// whole: a signal mid-frame leaves the frames before it, never a truncated one. The
/// temporary is [`crate::dataset::output_temporary`]'s, its name this writer's own, so that
/// two relights into one folder never write into, or rename, each other's unfinished frame.
fn write_whole(path: &Path, write: impl FnOnce(&Path) -> Result<(), ImageError>) -> Result<(), ImageError> {
    let failed = |e: std::io::Error| ImageError::Write { path: path.to_path_buf(), why: e.to_string() };
    // Dropped unpersisted (a failed write), the temporary is removed.
    let temp = crate::dataset::output_temporary(crate::dataset::folder_of(path), &crate::dataset::temporary_prefix(path), ".partial").map_err(failed)?;
    let _unfinished = crate::dataset::unfinished::Unfinished::register(temp.path());
    write(temp.path())?;
    temp.persist(path).map_err(|e| failed(e.error))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_frame_files_count_as_an_earlier_relights_frames() {
        assert_eq!(frame_number("frame_0000.exr"), Some(0));
        assert_eq!(frame_number("frame_0031.png"), Some(31));
        assert_eq!(frame_number("frame_12345.png"), Some(12345));
        for other in [
            "frame_001.png",
            "frame_0001.txt",
            "frame_0001.exr.partial",
            ".frame_0001.png.ab12.partial",
            "frame_00a1.png",
            "frame_.png",
            "frame_00012.png",
            "frame_+012.png",
            "notes.txt",
        ] {
            assert_eq!(frame_number(other), None, "{other}");
        }
        assert!(is_frame_temporary(".frame_0001.png.ab12Cd.partial") && is_frame_temporary(".frame_12345.exr.x.partial"));
        for other in [".frame_0001.png.partial", ".x.field.ab12.partial", "frame_0001.png.ab12.partial", ".frame_0001.png.ab12", ".notes.txt.ab.partial"] {
            assert!(!is_frame_temporary(other), "{other}");
        }
    }

    #[test]
    fn a_relight_removes_the_frames_temporaries_a_killed_relight_left_and_no_other() {
        let dir = tempfile::tempdir().unwrap();
        let left = |name: &str, age_s: u64| {
            let path = dir.path().join(name);
            std::fs::File::create(&path).unwrap().set_modified(std::time::SystemTime::now() - std::time::Duration::from_secs(age_s)).unwrap();
            path
        };
        let killed = [left(".frame_0003.exr.AbC123.partial", 3600), left(".frame_0003.png.DeF456.partial", 60)];
        let kept = [left(".frame_0004.png.GhI789.partial", 0), left(".x.field.JkL012.partial", 3600), left(".notes.txt.MnO345.partial", 3600)];
        crate::dataset::remove_abandoned(dir.path(), is_frame_temporary, "an unfinished frame");
        assert!(killed.iter().all(|p| !p.exists()));
        for p in &kept {
            assert!(p.exists(), "{} was removed", p.display());
        }
    }

    #[test]
    fn a_frame_is_in_place_whole_or_not_at_all() {
        let dir = tempfile::tempdir().unwrap();
        let frame = dir.path().join("frame_0000.png");
        // A write that fails half-way leaves neither the frame nor its temporary.
        let failed = write_whole(&frame, |to| {
            std::fs::write(to, b"half a frame").unwrap();
            assert!(!frame.exists(), "the frame's name is taken only once it is whole");
            Err(ImageError::Write { path: to.to_path_buf(), why: "No space left on device".into() })
        });
        assert!(failed.is_err());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        write_frame(dir.path(), 0, 2, 1, &[[0.5; 3], [1.0; 3]]).unwrap();
        let names: Vec<String> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().to_string()).collect();
        assert_eq!(names.len(), 2, "{names:?}");
        assert_eq!(reflectrig_core::image_io::read_exr_rgb(&dir.path().join("frame_0000.exr"), 2).unwrap().2, vec![[0.5; 3], [1.0; 3]]);
        assert_eq!(image::image_dimensions(&frame).unwrap(), (2, 1));
    }

    #[test]
    fn two_writers_of_one_frame_never_share_a_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let frame = dir.path().join("frame_0000.exr");
        let mut temporaries = Vec::new();
        for _ in 0..2 {
            write_whole(&frame, |to| {
                temporaries.push(to.to_path_buf());
                std::fs::write(to, b"a frame").map_err(|e| ImageError::Write { path: to.to_path_buf(), why: e.to_string() })
            })
            .unwrap();
        }
        assert_ne!(temporaries[0], temporaries[1]);
        assert!(temporaries.iter().all(|t| t.parent() == Some(dir.path()) && t.to_string_lossy().ends_with(".partial")), "{temporaries:?}");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
