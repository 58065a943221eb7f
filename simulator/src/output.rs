//! Files the world writes beyond the core's images: the pixel-class mask.

use std::path::Path;

use reflectrig_core::image_io::{self, ImageError};

use crate::optics::Optics;

/// Writes `classes.png`: one 8-bit grey value per pixel, see [`crate::scene::PixelClass`].
pub fn write_classes(path: &Path, optics: &Optics) -> Result<(), ImageError> {
    let grey: Vec<u8> = optics.classes().iter().map(|c| c.grey()).collect();
    image_io::write_grey_png(path, optics.view.width, optics.view.height, grey)
}
