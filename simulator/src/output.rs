//! Files the world writes beyond the core's images: the pixel-class mask.

use std::path::Path;

use reflectrig_core::image_io::{self, ImageError};

use crate::optics::Optics;

/// Writes `classes.png`: one 8-bit grey value per pixel, see [`crate::scene::PixelClass`].
pub fn write_classes(path: &Path, optics: &Optics) -> Result<(), ImageError> {
    write_classes_unless(path, optics, &|| false)
}

/// [`write_classes`], unless `stop` says so while the classes are made (seconds for a
/// large view): then nothing is written.
pub fn write_classes_unless(path: &Path, optics: &Optics, stop: &(dyn Fn() -> bool + Sync)) -> Result<(), ImageError> {
    let Some(classes) = optics.classes_unless(stop) else { return Ok(()) };
    let grey: Vec<u8> = classes.iter().map(|c| c.grey()).collect();
    image_io::write_grey_png(path, optics.view.width, optics.view.height, grey)
}
