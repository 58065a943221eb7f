//! A field as the viewer's shader reads it: two textures' bytes, made once per field, and
//! the layout of a third that each lighting fills.
//!
//! - The pixels: one RGBA32UI texel per image pixel, row-major (first index of its
//!   coefficients, their count, its scale's f32 bits, and 1 + its slot among the pixels
//!   with specular lobes, or 0 without).
//! - The coefficients: one RGBA16UI texel each (index, then R, G, B as f16 against the
//!   pixel's scale), pixel after pixel, in a 2D array texture of [`LAYER_WIDTH`]-texel
//!   rows, at most [`LAYER_ROWS`] rows a layer (WebGL2 guarantees sides of 2048 and 256
//!   layers; this machine's software renderer has 8192).
//! - Per lighting, the lobes' values by slot go to a third, RGBA32F texture of
//!   [`LOBE_WIDTH`]-texel rows, which the shader adds to the pixel's sum: a lobe is
//!   integrated against the lighting on the server ([`crate::relight::lobe_values`]), so
//!   the page's frame is the server's to the f16 of the coefficients.
//!
//! The scale is the pixel's largest |value| over its coefficients and channels, so every
//! stored value is in [−1, 1] and f16's 11-bit mantissa is relative to the pixel's own
//! range, whatever the field's precision (q9's per-channel scales included).

use half::f16;

use crate::field::mapped::MappedField;

/// Texels per row of the coefficients' texture.
pub const LAYER_WIDTH: usize = 2048;
/// The most rows a layer of the coefficients' texture has.
pub const LAYER_ROWS: usize = 2048;
/// Texels per row of the lobes' texture.
pub const LOBE_WIDTH: usize = 2048;

/// The textures' bytes, little-endian as WebGL reads typed arrays on every platform it
/// runs on.
pub struct GpuField {
    pub width: usize,
    pub height: usize,
    /// 16 bytes per image pixel.
    pub pixels: Vec<u8>,
    /// 8 bytes per texel, `LAYER_WIDTH × rows × layers` texels (the tail zero).
    pub coefficients: Vec<u8>,
    /// The coefficients held, over all pixels.
    pub count: usize,
    /// Rows per layer and layers of the coefficients' texture.
    pub rows: usize,
    pub layers: usize,
    /// Per slot, the positions in the field's `lobes` of its pixel's lobes (consecutive:
    /// the field holds them by pixel).
    pub lobe_slots: Vec<std::ops::Range<usize>>,
}

/// Why a field cannot go to the GPU.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// A tile's bytes do not decode (the relighting path would refuse them too).
    #[error("tile {tile}: {why}")]
    Tile { tile: usize, why: String },
    /// More coefficients than a u32 texel index reaches.
    #[error("{0} coefficients: more than the viewer's textures address (2³² − 1)")]
    TooLarge(usize),
    /// More pixels with lobes than a u32 slot reaches.
    #[error("{0} pixels with specular lobes: more than the viewer's textures address (2³² − 1)")]
    TooManyLobes(usize),
}

/// Each slot's value under a lighting (`slots` as [`GpuField::lobe_slots`]), from each
/// lobe's (`values`, in the field's order, as [`crate::relight::lobe_values`] gives them):
/// a pixel's lobes summed.
pub fn slot_values(slots: &[std::ops::Range<usize>], values: &[[f32; 3]]) -> Vec<[f32; 3]> {
    slots.iter().map(|r| values[r.clone()].iter().fold([0f32; 3], |acc, v| std::array::from_fn(|c| acc[c] + v[c]))).collect()
}

impl GpuField {
    pub fn of(field: &MappedField) -> Result<GpuField, GpuError> {
        let (width, height) = (field.header.width, field.header.height);
        let mut pixels = Vec::with_capacity(16 * width * height);
        let mut coefficients: Vec<u8> = Vec::new();
        let mut count = 0usize;
        for t in 0..field.tiles().len() {
            let decoded = field.tile(t).ok_or_else(|| GpuError::Tile { tile: t, why: "outside the file".into() })?.decode();
            let decoded = decoded.map_err(|e| GpuError::Tile { tile: t, why: e.to_string() })?;
            for pixel in decoded {
                let scale = pixel.values.iter().fold(0f32, |m, v| m.max(v.abs()));
                let n = pixel.indices.len();
                let start = u32::try_from(count).map_err(|_| GpuError::TooLarge(count + n))?;
                for word in [start, n as u32, if scale > 0.0 { scale } else { 0.0 }.to_bits(), 0] {
                    pixels.extend_from_slice(&word.to_le_bytes());
                }
                let inverse = if scale > 0.0 { scale.recip() } else { 0.0 };
                for (&index, rgb) in pixel.indices.iter().zip(pixel.values.chunks_exact(3)) {
                    coefficients.extend_from_slice(&index.to_le_bytes());
                    for &v in rgb {
                        coefficients.extend_from_slice(&f16::from_f32(v * inverse).to_bits().to_le_bytes());
                    }
                }
                count += n;
            }
        }
        u32::try_from(count).map_err(|_| GpuError::TooLarge(count))?;
        let rows_needed = count.div_ceil(LAYER_WIDTH).max(1);
        let rows = rows_needed.min(LAYER_ROWS);
        let layers = rows_needed.div_ceil(rows);
        coefficients.resize(8 * LAYER_WIDTH * rows * layers, 0);
        let mut lobe_slots: Vec<std::ops::Range<usize>> = Vec::new();
        let mut at = 0;
        while at < field.lobes.len() {
            let p = field.lobes[at].0;
            let end = at + field.lobes[at..].iter().take_while(|(q, _)| *q == p).count();
            // A lobe outside the image adds to no pixel, as in `relight::add_lobes`.
            if p < width * height {
                lobe_slots.push(at..end);
                let slot = u32::try_from(lobe_slots.len()).map_err(|_| GpuError::TooManyLobes(lobe_slots.len()))?;
                pixels[16 * p + 12..16 * p + 16].copy_from_slice(&slot.to_le_bytes());
            }
            at = end;
        }
        Ok(GpuField { width, height, pixels, coefficients, count, rows, layers, lobe_slots })
    }

    /// Rows of the lobes' texture (one, empty, for a field without lobes).
    pub fn lobe_rows(&self) -> usize {
        self.lobe_slots.len().div_ceil(LOBE_WIDTH).max(1)
    }

    /// Pixel p's relit value under `light` (the lighting's coefficients per index, RGB),
    /// computed from the textures' bytes exactly as the shader does: the tests' check
    /// that the layout says what the shader reads.
    /// `lobes` holds the slots' values under the same lighting.
    #[cfg(test)]
    pub(crate) fn relight_pixel(&self, p: usize, light: &[[f32; 3]], lobes: &[[f32; 3]]) -> [f32; 3] {
        let word = |i: usize| u32::from_le_bytes(self.pixels[16 * p + 4 * i..16 * p + 4 * i + 4].try_into().unwrap_or_default());
        let (start, n, scale) = (word(0) as usize, word(1) as usize, f32::from_bits(word(2)));
        let lobe = match word(3) {
            0 => [0.0; 3],
            slot => lobes[slot as usize - 1],
        };
        let mut acc = [0f32; 3];
        for k in start..start + n {
            let half = |i: usize| u16::from_le_bytes([self.coefficients[8 * k + 2 * i], self.coefficients[8 * k + 2 * i + 1]]);
            let l = light.get(usize::from(half(0))).copied().unwrap_or_default();
            for c in 0..3 {
                acc[c] += f16::from_bits(half(1 + c)).to_f32() * l[c];
            }
        }
        std::array::from_fn(|c| acc[c] * scale + lobe[c])
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::field::file::{Header, Precision};
    use crate::field::Sparse;

    /// A whole field's header for a test's tiles.
    pub(crate) fn header(width: usize, height: usize, precision: Precision) -> Header {
        Header {
            width,
            height,
            grid_cols: 256,
            grid_rows: 64,
            basis: "cdf97".into(),
            method: "mba".into(),
            rule: "coeffs".into(),
            value: 4.0,
            precision,
            directions: String::new(),
            source: String::new(),
            tile_pixels: 1024,
            part: None,
            lattice: None,
            denoise: None,
            lobes: None,
        }
    }

    #[test]
    fn the_textures_relight_every_pixel_as_the_field_does_over_odd_sizes() {
        for (width, height, precision) in [(1, 1, Precision::F32), (37, 29, Precision::F16), (45, 31, Precision::Q9)] {
            let pixels: Vec<Sparse> = (0..width * height)
                .map(|p| {
                    // Empty pixels, and values from 1e-6 to 1e6 within one pixel.
                    let n = if p % 7 == 3 { 0 } else { 1 + p % 5 };
                    let indices: Vec<u16> = (0..n).map(|k| (k * 997 + p) as u16 % 16384).collect::<std::collections::BTreeSet<_>>().into_iter().collect();
                    let values = indices.iter().enumerate().flat_map(|(k, _)| [10f32.powi(k as i32 * 3 - 6), -0.5, 1.0 + p as f32]).collect();
                    Sparse { indices, values }
                })
                .collect();
            let h = header(width, height, precision);
            let tiles: Vec<Vec<u8>> = pixels.chunks(1024).map(|t| crate::field::by_coefficient::encode(t, precision).unwrap()).collect();
            let field = MappedField::from_tiles(h, &tiles).unwrap();
            let gpu = GpuField::of(&field).unwrap();
            assert_eq!(gpu.pixels.len(), 16 * width * height);
            assert_eq!(gpu.coefficients.len(), 8 * LAYER_WIDTH * gpu.rows * gpu.layers);
            let light: Vec<[f32; 3]> = (0..16384).map(|i| [1.0 + (i % 13) as f32, 0.25, -(i as f32) / 16384.0]).collect();
            let decoded: Vec<Sparse> = (0..field.tiles().len()).flat_map(|t| field.tile(t).unwrap().decode().unwrap()).collect();
            for (p, pixel) in decoded.iter().enumerate() {
                let got = gpu.relight_pixel(p, &light, &[]);
                for c in 0..3 {
                    let terms = pixel.indices.iter().zip(pixel.values.chunks_exact(3)).map(|(&i, v)| f64::from(v[c]) * f64::from(light[usize::from(i)][c]));
                    let (want, size): (f64, f64) = terms.fold((0.0, 0.0), |(s, a), t| (s + t, a + t.abs()));
                    // f16 against the pixel's largest value: 2⁻¹¹ of it per term at most.
                    let scale = pixel.values.iter().fold(0f64, |m, v| m.max(f64::from(v.abs())));
                    let bound = 1e-3 * scale * light.iter().map(|l| f64::from(l[c].abs())).fold(0.0, f64::max) * pixel.indices.len() as f64 + 1e-6 * size;
                    assert!((f64::from(got[c]) - want).abs() <= bound, "{width}×{height} {precision:?} pixel {p} channel {c}: {} vs {want}", got[c]);
                    assert!(got[c].is_finite());
                }
            }
        }
    }

    #[test]
    fn a_field_over_one_layer_spills_into_the_next() {
        let n = LAYER_WIDTH * LAYER_ROWS / 1000 + 1;
        let pixels: Vec<Sparse> =
            (0..1024).map(|_| Sparse { indices: (0..n as u16).collect(), values: (0..3 * n).map(|v| (v % 5) as f32 + 1.0).collect() }).collect();
        let h = header(1024, 1, Precision::F16);
        let field = MappedField::from_tiles(h, &[crate::field::by_coefficient::encode(&pixels, Precision::F16).unwrap()]).unwrap();
        let gpu = GpuField::of(&field).unwrap();
        assert_eq!(gpu.count, 1024 * n);
        assert_eq!((gpu.rows, gpu.layers), (LAYER_ROWS, 2));
        let light = vec![[1.0f32; 3]; 16384];
        let want: f32 = (0..n).map(|k| (3 * k % 5) as f32 + 1.0).sum();
        let got = gpu.relight_pixel(1023, &light, &[])[0];
        assert!((got / want - 1.0).abs() < 1e-3, "{got} vs {want}");
    }
}
