//! RAW camera files (CR2, CR3, NEF, ARW, RAF, ORF, RW2, DNG, …) into mosaic frames:
//! the sensor's values inside the file's crop, its black and white levels, its 2 × 2
//! colour filter pattern and colour matrix, and the EXIF exposure time, ISO and aperture.
//!
//! Decoding is rawler's (the decoder dnglab is built on). What it cannot read, and what
//! this rig cannot use (an X-Trans or four-colour sensor, float data), is an error that
//! names the file; a file that makes the decoder itself fail (a truncated one) is too,
//! never a panic of ours.

use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use rawler::decoders::RawDecodeParams;
use rawler::imgop::xyz::Illuminant;
use rawler::rawimage::RawPhotometricInterpretation;
use rawler::rawsource::RawSource;
use rawler::RawImageData;

use super::camera::{Frame, Layout, Mosaic, RawFile};

/// Frames beyond this many photosites are refused before their data is used (a 150 MP
/// medium-format back is about the largest there is).
pub const MAX_PHOTOSITES: usize = 400_000_000;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RawError {
    /// The file is no RAW format the decoder knows (a JPEG, a PNG, an empty download).
    #[error("{}: not a RAW file the decoder knows ({reason}); set the camera's image format to RAW", file.display())]
    NotRaw { file: PathBuf, reason: String },
    /// The file starts as a RAW file but cannot be decoded (truncated, damaged).
    #[error("{}: damaged or truncated RAW file ({reason})", file.display())]
    Damaged { file: PathBuf, reason: String },
    /// The file decodes, but holds what this rig cannot merge.
    #[error("{}: {what}", file.display())]
    Unsupported { file: PathBuf, what: String },
    /// The file lacks what every frame must say (its exposure time).
    #[error("{}: {what}", file.display())]
    Missing { file: PathBuf, what: String },
}

thread_local! {
    /// Whether this thread is inside rawler, whose panics are this file's fault.
    static DECODING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Keeps the panic hook quiet for panics inside rawler (they become [`RawError`]s; printing
/// them, with a backtrace where one is asked for, would only alarm and cost memory), and
/// hands every other panic to the hook that was there before.
fn quiet_decoder_panics() {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !DECODING.with(std::cell::Cell::get) {
                previous(info);
            }
        }));
    });
}

/// The text of a panic's payload.
fn panic_text(payload: &(dyn std::any::Any + Send)) -> String {
    payload.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| payload.downcast_ref::<String>().cloned()).unwrap_or_else(|| "the decoder failed".into())
}

/// Walks a TIFF-based file's directories (DNG, CR2, NEF, ARW, ORF, PEF, …: their
/// structure, not their maker notes) and refuses a tag whose values would reach past the
/// file's end: rawler allocates a tag's declared count before it reads, so one flipped
/// bit in a count would otherwise ask for gigabytes. Other containers pass as they are.
fn check_tiff_counts(bytes: &[u8]) -> Result<(), String> {
    let little = match bytes.get(..2) {
        Some(b"II") => true,
        Some(b"MM") => false,
        _ => return Ok(()),
    };
    let u16_at = |at: usize| bytes.get(at..at + 2).map(|b| if little { u16::from_le_bytes([b[0], b[1]]) } else { u16::from_be_bytes([b[0], b[1]]) });
    let u32_at = |at: usize| {
        bytes.get(at..at + 4).map(|b| if little { u32::from_le_bytes([b[0], b[1], b[2], b[3]]) } else { u32::from_be_bytes([b[0], b[1], b[2], b[3]]) })
    };
    // The first directory's offset; a chain's next pointer of 0 ends it, but rawler reads
    // a sub-directory wherever its offset points, 0 included.
    let mut queue = vec![u32_at(4).ok_or("no first directory")? as usize];
    let mut seen = std::collections::BTreeSet::new();
    while let Some(at) = queue.pop() {
        if !seen.insert(at) || seen.len() > 256 {
            continue;
        }
        // As rawler does: a directory or entry past the end stops that directory.
        let Some(n) = u16_at(at) else { continue };
        let mut next = None;
        for e in 0..usize::from(n).min(4096) {
            let entry = at + 2 + 12 * e;
            let (Some(tag), Some(kind), Some(count)) = (u16_at(entry), u16_at(entry + 2), u32_at(entry + 4)) else {
                break;
            };
            // Cut short, an inline value is still read as far as it goes.
            let value = u32_at(entry + 8);
            if e + 1 == usize::from(n) {
                next = u32_at(entry + 12);
            }
            // rawler reads types it does not know as bytes.
            let size = match kind {
                3 | 8 => 2,
                4 | 9 | 11 => 4,
                5 | 10 | 12 => 8,
                _ => 1,
            };
            let total = u64::from(count) * size;
            if total > bytes.len() as u64 {
                return Err(format!("tag {tag:#06x} declares {count} values, more than the file's {} bytes hold", bytes.len()));
            }
            // Sub-directories (SubIFDs, EXIF, GPS, ICC), where rawler looks for them: at
            // a LONG's offsets; for other types at the value field itself when inline,
            // and at the first byte's value for types it does not know.
            if matches!(tag, 0x014a | 0x8769 | 0x8825 | 0x8773) {
                let inline = total <= 4;
                let data = if inline { Some(entry + 8) } else { value.map(|v| v as usize) };
                match (kind, data) {
                    (4, Some(at)) if count == 1 => queue.extend(u32_at(at).map(|v| v as usize)),
                    (4, Some(at)) => queue.extend((0..count.min(64) as usize).filter_map(|k| u32_at(at + 4 * k)).map(|v| v as usize)),
                    (7, Some(at)) => queue.push(at),
                    (0 | 13.., Some(at)) => queue.extend(bytes.get(at).map(|&b| usize::from(b))),
                    _ => {}
                }
            }
        }
        queue.extend(next.filter(|&v| v != 0).map(|v| v as usize));
    }
    Ok(())
}

/// Refuses a file whose raw image directory declares more photosites than
/// [`MAX_PHOTOSITES`] or than its bytes could hold (four per byte is beyond any lossless
/// compression of sensor data): the decoder would allocate what the header says first.
/// Formats without such a directory are decoded as they are.
fn check_declared_size(decoder: &dyn rawler::decoders::Decoder, file_bytes: usize) -> Result<(), String> {
    use rawler::tags::TiffCommonTag;
    let Ok(Some(ifd)) = decoder.ifd(rawler::decoders::WellKnownIFD::Raw) else { return Ok(()) };
    let dimension = |tag| ifd.get_entry(tag).map_or(0, |e| e.value.force_usize(0));
    let (w, h) = (dimension(TiffCommonTag::ImageWidth), dimension(TiffCommonTag::ImageLength));
    match w.checked_mul(h) {
        Some(n) if n <= MAX_PHOTOSITES && n <= 4 * file_bytes => Ok(()),
        _ => Err(format!("its header declares {w} × {h} photosites in {file_bytes} bytes")),
    }
}

/// Decodes a RAW file's `bytes` (named `file` in errors; its suffix is kept for
/// `keep_raw`) into a mosaic frame, with the exposure time its EXIF records.
pub fn decode(bytes: Arc<Vec<u8>>, file: &Path) -> Result<Frame, RawError> {
    let named = |reason: String| RawError::Damaged { file: file.to_path_buf(), reason };
    let source = RawSource::new_from_shared_vec(bytes.clone()).with_path(file);
    let params = RawDecodeParams::default();
    // rawler asserts on some malformed input: a panic there is this file's fault, not ours.
    check_tiff_counts(&bytes).map_err(named)?;
    quiet_decoder_panics();
    DECODING.with(|d| d.set(true));
    let decoded = std::panic::catch_unwind(AssertUnwindSafe(|| {
        let decoder = rawler::get_decoder(&source).map_err(|e| RawError::NotRaw { file: file.to_path_buf(), reason: e.to_string() })?;
        check_declared_size(decoder.as_ref(), bytes.len()).map_err(named)?;
        let image = decoder.raw_image(&source, &params, false).map_err(|e| named(e.to_string()))?;
        let meta = decoder.raw_metadata(&source, &params).map_err(|e| named(e.to_string()))?;
        Ok((image, meta))
    }));
    DECODING.with(|d| d.set(false));
    let decoded = decoded.map_err(|panic| named(panic_text(panic.as_ref())))??;
    let (image, meta) = decoded;
    let unsupported = |what: String| RawError::Unsupported { file: file.to_path_buf(), what };

    let RawPhotometricInterpretation::Cfa(config) = &image.photometric else {
        return Err(unsupported("not a colour-filter-array RAW (already demosaiced or monochrome): take RAW frames from a Bayer sensor".into()));
    };
    let cfa = &config.cfa;
    if image.cpp != 1 || cfa.width != 2 || cfa.height != 2 {
        return Err(unsupported(format!("a {} × {} colour filter pattern ({}): only 2 × 2 Bayer sensors are supported", cfa.width, cfa.height, cfa.name)));
    }
    let data = match &image.data {
        RawImageData::Integer(d) => d,
        RawImageData::Float(_) => return Err(unsupported("floating-point RAW data: only integer sensor values are supported".into())),
    };
    let (full_w, full_h) = (image.width, image.height);
    if full_w.checked_mul(full_h).is_none_or(|n| n > MAX_PHOTOSITES || n != data.len()) {
        return Err(named(format!("{full_w} × {full_h} photosites but {} values", data.len())));
    }
    let crop = image.crop_area.or(image.active_area);
    let (x0, y0, w, h) = match crop {
        Some(r) if r.p.x + r.d.w <= full_w && r.p.y + r.d.h <= full_h && r.d.w >= 2 && r.d.h >= 2 => (r.p.x, r.p.y, r.d.w, r.d.h),
        _ => (0, 0, full_w, full_h),
    };
    if w < 2 || h < 2 {
        return Err(named(format!("a {w} × {h} image")));
    }
    let mut pattern = [0u8; 4];
    for (i, p) in pattern.iter_mut().enumerate() {
        *p = cfa.color_at(y0 + i / 2, x0 + i % 2) as u8;
    }
    let mut counts = [0; 4];
    for &c in &pattern {
        counts[usize::from(c.min(3))] += 1;
    }
    if counts != [1, 2, 1, 0] {
        return Err(unsupported(format!("colour filter pattern {} is not red, green, green, blue", cfa.name)));
    }
    let levels = &image.blacklevel;
    let mut black = [0.0; 4];
    for (i, b) in black.iter_mut().enumerate() {
        let (row, col) = (y0 + i / 2, x0 + i % 2);
        let at = if levels.width == 0 || levels.height == 0 { 0 } else { (row % levels.height) * levels.width + col % levels.width };
        *b = levels.levels.get(at).or(levels.levels.first()).map_or(0.0, |r| f64::from(r.as_f32()));
    }
    let white = image.whitelevel.0.first().map_or(f64::from(u16::MAX), |&w| f64::from(w));
    if !(black.iter().all(|b| b.is_finite() && *b >= 0.0) && black.iter().all(|b| *b < white)) {
        return Err(named(format!("black levels {black:?} not below the white level {white}")));
    }
    let mut values = Vec::with_capacity(w * h);
    for row in y0..y0 + h {
        values.extend_from_slice(&data[row * full_w + x0..row * full_w + x0 + w]);
    }

    let exif = &meta.exif;
    let seconds = |r: &rawler::formats::tiff::Rational| (r.d != 0).then(|| f64::from(r.n) / f64::from(r.d)).filter(|t| t.is_finite() && *t > 0.0);
    let exposure_s = exif
        .exposure_time
        .as_ref()
        .and_then(seconds)
        .ok_or_else(|| RawError::Missing { file: file.to_path_buf(), what: "no EXIF exposure time: the frame's exposure cannot be checked".into() })?;
    let iso = exif.iso_speed_ratings.map(u32::from).or(exif.iso_speed).or(exif.recommended_exposure_index);
    let f_number = exif.fnumber.as_ref().and_then(seconds);
    let matrix = image.color_matrix.get(&Illuminant::D65).or_else(|| image.color_matrix.values().next()).filter(|m| m.len() == 9).and_then(|m| {
        let mut v = [0.0; 9];
        for (a, &b) in v.iter_mut().zip(m.iter()) {
            *a = f64::from(b);
        }
        v.iter().all(|x| x.is_finite()).then_some(v)
    });
    let extension = file.extension().and_then(|e| e.to_str()).unwrap_or("raw").to_ascii_lowercase();
    Ok(Frame {
        width: w,
        height: h,
        exposure_s,
        data: values,
        layout: Layout::Mosaic(Box::new(Mosaic {
            cfa: pattern,
            black,
            white,
            camera_from_xyz: matrix,
            iso,
            f_number,
            file: Some(RawFile { bytes, extension }),
        })),
    })
}

#[cfg(all(test, feature = "simulated-rig"))]
mod tests {
    use super::*;

    /// A 10 × 6 DNG from the simulator's camera: photosite `p` reads `600 + p`.
    fn dng() -> Vec<u8> {
        let frame = reflectrig_sim::sensor::Frame { width: 10, height: 6, exposure_s: 0.004, data: (0..60).map(|p| 600 + p).collect() };
        let meta = reflectrig_sim::dng::RawMeta { black_level: 512, white_level: 16383, exposure_s: 0.004, iso: 400, f_number: 5.6 };
        reflectrig_sim::dng::encode(&frame, &meta).unwrap()
    }

    #[test]
    fn a_dng_decodes_to_its_mosaic_levels_pattern_matrix_and_exif() {
        let frame = decode(Arc::new(dng()), Path::new("f.DNG")).unwrap();
        assert_eq!((frame.width, frame.height, frame.data.len()), (10, 6, 60));
        assert_eq!(frame.data[..3], [600, 601, 602]);
        assert!((frame.exposure_s - 0.004).abs() < 1e-9);
        let m = frame.mosaic().unwrap();
        assert_eq!(m.cfa, [0, 1, 1, 2]);
        assert_eq!((m.black, m.white), ([512.0; 4], 16383.0));
        assert_eq!((m.iso, m.f_number), (Some(400), Some(5.6)));
        let want = reflectrig_sim::dng::camera_from_xyz();
        let got = m.camera_from_xyz.unwrap();
        // A DNG stores the matrix in ten-thousandths.
        assert!(want.iter().zip(got).all(|(a, b)| (a - b).abs() < 1e-4), "{want:?} {got:?}");
        assert_eq!(m.file.as_ref().map(|f| f.extension.as_str()), Some("dng"));
    }

    #[test]
    fn a_file_that_is_not_raw_is_refused_naming_it() {
        let mut png = Vec::new();
        image::DynamicImage::new_rgb16(4, 4).write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        for bytes in [png, Vec::new(), b"not a camera file".to_vec()] {
            let e = decode(Arc::new(bytes), Path::new("/tmp/capt0001.cr2")).unwrap_err();
            assert!(e.to_string().contains("/tmp/capt0001.cr2"), "{e}");
            assert!(matches!(e, RawError::NotRaw { .. } | RawError::Damaged { .. }), "{e}");
        }
    }

    #[test]
    fn a_truncated_or_garbled_dng_is_an_error_never_a_panic_nor_other_values() {
        let whole = dng();
        let frame = decode(Arc::new(whole.clone()), Path::new("whole.dng")).unwrap();
        for n in 0..whole.len() {
            // Cut past what the decoder needs (a trailing tag's text), the frame is whole.
            if let Ok(cut) = decode(Arc::new(whole[..n].to_vec()), Path::new("cut.dng")) {
                assert_eq!((cut.data, cut.exposure_s), (frame.data.clone(), frame.exposure_s), "cut at {n} of {} bytes", whole.len());
            }
        }
        assert!(decode(Arc::new(whole[..whole.len() / 2].to_vec()), Path::new("cut.dng")).is_err());
        // Every byte of the header and directories flipped in turn: an error or a frame.
        let data_end = 8 + 2 * 60;
        for at in (0..8).chain(data_end..whole.len()) {
            let mut bytes = whole.clone();
            bytes[at] ^= 0xff;
            let _ = decode(Arc::new(bytes), Path::new("flipped.dng"));
        }
    }
}
