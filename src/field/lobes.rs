//! A tile's specular lobes in a field file (version 6, `process --lobes`;
//! [`crate::recon::lobe`]): they come first in the tile's bytes, before its coefficients
//! laid out by coefficient ([`super::by_coefficient`]), which stay 8-byte aligned.
//!
//! ```text
//! u32 n                  lobes in the tile (a pixel has 0 to 2)
//! u32                    CRC-32 of the n records
//! n × 32 bytes           u16 pixel within the tile (ascending; a pixel's lobes adjacent),
//!                        u16 0, f32 × 3 centre (unit, object frame), f32 α, f32 × 3 RGB
//!                        height
//! ```
//! The camera's direction, the same for every lobe, is in the file's header.

use super::by_coefficient::LayoutError;
use crate::recon::lobe::{Lobe, MAX_LOBES};

/// The version of the field file that holds lobes.
pub const SINCE: u32 = 6;
const RECORD: usize = 32;

/// The lobe block of a tile whose pixels have `lobes` (one list per pixel, in order).
pub fn encode(lobes: &[Vec<Lobe>]) -> Result<Vec<u8>, LayoutError> {
    let mut records = Vec::new();
    for (p, pixel) in lobes.iter().enumerate() {
        if pixel.len() > MAX_LOBES || pixel.iter().any(|l| !l.is_valid()) || p > usize::from(u16::MAX) {
            return Err(LayoutError::Pixels(format!("pixel {p}: lobes no field stores: {pixel:?}")));
        }
        for l in pixel {
            records.extend_from_slice(&(p as u16).to_le_bytes());
            records.extend_from_slice(&[0, 0]);
            for v in l.centre.iter().chain([l.alpha].iter()).chain(l.rgb.iter()) {
                records.extend_from_slice(&(*v as f32).to_le_bytes());
            }
        }
    }
    let mut out = Vec::with_capacity(8 + records.len());
    out.extend_from_slice(&((records.len() / RECORD) as u32).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(&records).to_le_bytes());
    out.extend_from_slice(&records);
    Ok(out)
}

/// A version-6 tile's bytes split into its lobe block and its coefficients' bytes; the
/// block is checked against its CRC.
pub fn split(bytes: &[u8]) -> Result<(&[u8], &[u8]), LayoutError> {
    let word = |at: usize| bytes.get(at..at + 4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]));
    let (Some(n), Some(crc)) = (word(0), word(4)) else { return Err(LayoutError::Size("the tile ends inside its lobes' count".into())) };
    let end = (n as usize).checked_mul(RECORD).and_then(|b| b.checked_add(8)).filter(|&e| e <= bytes.len());
    let Some(end) = end else { return Err(LayoutError::Size(format!("the tile ends inside its {n} lobes"))) };
    if crc32fast::hash(&bytes[8..end]) != crc {
        return Err(LayoutError::Checksum("the tile's lobes".into()));
    }
    Ok((&bytes[..end], &bytes[end..]))
}

/// The lobes of a block [`split`] checked, as (pixel within the tile, lobe), for a tile of
/// `pixels`. Every value is checked: a pixel outside the tile or out of order, more than
/// [`MAX_LOBES`] for a pixel, or a lobe no field stores is refused.
pub fn decode(block: &[u8], pixels: usize, view: [f64; 3]) -> Result<Vec<(usize, Lobe)>, LayoutError> {
    let records = block.get(8..).unwrap_or_default();
    let mut out: Vec<(usize, Lobe)> = Vec::with_capacity(records.len() / RECORD);
    for r in records.chunks_exact(RECORD) {
        let p = usize::from(u16::from_le_bytes([r[0], r[1]]));
        let f = |k: usize| f64::from(f32::from_le_bytes([r[4 + 4 * k], r[5 + 4 * k], r[6 + 4 * k], r[7 + 4 * k]]));
        let lobe = Lobe { centre: [f(0), f(1), f(2)], view, alpha: f(3), rgb: [f(4), f(5), f(6)] };
        let same = out.iter().rev().take_while(|(q, _)| *q == p).count();
        let ordered = out.last().is_none_or(|(q, _)| *q <= p);
        if p >= pixels || !ordered || same >= MAX_LOBES || !lobe.is_valid() {
            return Err(LayoutError::Directory(format!("a lobe of pixel {p} that no field stores ({lobe:?})")));
        }
        out.push((p, lobe));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lobe(alpha: f64) -> Lobe {
        Lobe { centre: [0.6, 0.0, 0.8], view: [0.0, 0.0, 1.0], alpha, rgb: [1e-20, 3.0, 1e20] }
    }

    #[test]
    fn lobes_round_trip_and_a_changed_byte_is_caught() {
        let pixels = vec![vec![], vec![lobe(0.01)], vec![], vec![lobe(0.02), lobe(0.1)]];
        let mut bytes = encode(&pixels).unwrap();
        assert_eq!(bytes.len() % 8, 0);
        bytes.extend_from_slice(b"coefficients");
        let (block, rest) = split(&bytes).unwrap();
        assert_eq!(rest, b"coefficients");
        let back = decode(block, 4, [0.0, 0.0, 1.0]).unwrap();
        assert_eq!(back.iter().map(|(p, _)| *p).collect::<Vec<_>>(), [1, 3, 3]);
        for ((_, a), b) in back.iter().zip([lobe(0.01), lobe(0.02), lobe(0.1)]) {
            assert!((a.alpha - b.alpha).abs() < 1e-7 && (a.rgb[2] / b.rgb[2] - 1.0).abs() < 1e-6);
        }
        // A pixel past the tile's end.
        assert!(decode(block, 3, [0.0, 0.0, 1.0]).is_err());
        let mut bad = bytes.clone();
        bad[20] ^= 1;
        assert!(matches!(split(&bad), Err(LayoutError::Checksum(_))));
        assert!(split(&bytes[..30]).is_err());
        assert!(encode(&[vec![Lobe { alpha: f64::NAN, ..lobe(0.01) }]]).is_err());
    }
}
