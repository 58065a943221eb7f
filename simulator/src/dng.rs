//! The simulated camera's RAW files: DNG, as `reflectrig-sim gphoto2` downloads them.
//!
//! One uncompressed 16-bit Bayer mosaic ([`crate::sensor::expose_mosaic`]) with what a
//! camera's RAW file tells its reader: black level per CFA position, white level, the CFA
//! pattern, a colour matrix (XYZ to camera, D65), and the EXIF exposure time, ISO and
//! aperture. Written with rawler's DNG writer, the decoder the controller reads it with.

use std::io::Cursor;

use rawler::dng::writer::DngWriter;
use rawler::dng::DNG_VERSION_V1_4;
use rawler::formats::tiff::{Rational, SRational};
use rawler::imgop::xyz::Illuminant;
use rawler::tags::{DngTag, ExifTag, TiffCommonTag};
use reflectrig_core::colour;

use crate::sensor::{Frame, CAMERA_FROM_RGB, CFA};

/// What a RAW file says about its frame beyond the values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawMeta {
    pub black_level: u16,
    pub white_level: u16,
    /// The exposure time the EXIF records (a camera's own word for what it took).
    pub exposure_s: f64,
    pub iso: u16,
    pub f_number: f64,
}

/// The simulated camera's colour matrix in a DNG's sense: XYZ (D65) to camera values.
pub fn camera_from_xyz() -> [f64; 9] {
    let camera_from_rgb = colour::from_rows(&CAMERA_FROM_RGB);
    // A constant, well-conditioned matrix: its inverse always exists.
    let rgb_from_xyz = colour::inverse(&colour::xyz_from_linear_srgb()).unwrap_or_default();
    colour::rows(&(camera_from_rgb * rgb_from_xyz))
}

/// A rational as EXIF writes times and f-numbers: microseconds (or millis) over a million.
fn rational(value: f64) -> Rational {
    Rational::new((value * 1e6).round().clamp(1.0, f64::from(u32::MAX)) as u32, 1_000_000)
}

/// A mosaic frame as a DNG file's bytes.
pub fn encode(frame: &Frame, meta: &RawMeta) -> Result<Vec<u8>, String> {
    if frame.data.len() != frame.width * frame.height {
        return Err(format!("a {} × {} mosaic cannot hold {} values", frame.width, frame.height, frame.data.len()));
    }
    let failed = |e: rawler::formats::tiff::TiffError| format!("cannot write the DNG: {e}");
    let mut out = Cursor::new(Vec::new());
    let mut dng = DngWriter::new(&mut out, DNG_VERSION_V1_4).map_err(failed)?;
    let offset = dng.dng.write_data_u16_le(&frame.data).map_err(failed)?;
    let matrix: Vec<SRational> = camera_from_xyz().iter().map(|&v| SRational::new((v * 10_000.0).round() as i32, 10_000)).collect();
    dng.color_matrix(1, Illuminant::D65, &matrix);
    let root = dng.root_ifd_mut();
    root.add_tag(TiffCommonTag::NewSubFileType, 0u32);
    root.add_tag(TiffCommonTag::Make, "reflectrig");
    root.add_tag(TiffCommonTag::Model, "simulated camera");
    root.add_tag(DngTag::UniqueCameraModel, "reflectrig simulated camera");
    root.add_tag(TiffCommonTag::ImageWidth, frame.width as u32);
    root.add_tag(TiffCommonTag::ImageLength, frame.height as u32);
    root.add_tag(TiffCommonTag::BitsPerSample, 16u16);
    root.add_tag(TiffCommonTag::SampleFormat, 1u16);
    root.add_tag(TiffCommonTag::SamplesPerPixel, 1u16);
    root.add_tag(TiffCommonTag::Compression, 1u16);
    root.add_tag(TiffCommonTag::PhotometricInt, 32803u16);
    root.add_tag(ExifTag::PlanarConfiguration, 1u16);
    root.add_tag(TiffCommonTag::StripOffsets, offset);
    root.add_tag(TiffCommonTag::StripByteCounts, (frame.data.len() * 2) as u32);
    root.add_tag(TiffCommonTag::RowsPerStrip, frame.height as u32);
    root.add_tag(TiffCommonTag::CFARepeatPatternDim, [2u16, 2]);
    root.add_tag(TiffCommonTag::CFAPattern, CFA);
    root.add_tag(DngTag::CFAPlaneColor, [0u8, 1, 2]);
    root.add_tag(DngTag::CFALayout, 1u16);
    root.add_tag(DngTag::BlackLevelRepeatDim, [2u16, 2]);
    root.add_tag(DngTag::BlackLevel, [meta.black_level; 4]);
    root.add_tag(DngTag::WhiteLevel, meta.white_level);
    let exif = dng.exif_ifd_mut();
    exif.add_tag(ExifTag::ExposureTime, rational(meta.exposure_s));
    exif.add_tag(ExifTag::FNumber, rational(meta.f_number));
    exif.add_tag(ExifTag::ISOSpeedRatings, meta.iso);
    dng.close().map_err(failed)?;
    Ok(out.into_inner())
}
