//! A sample file's line blocks decompressed as exr decompresses them, with the ZIP blocks
//! that the capture writes inflated by libdeflate: inflating is most of the time it takes
//! to read samples, and this decompresses the simulator's samples 1.78 times as fast as
//! exr does (`cargo bench --bench read`). Every other compression goes to exr.
//!
//! A ZIP block is the line block's bytes, split into even and odd bytes and delta-coded,
//! then deflated with a zlib header (OpenEXR's ImfZip); a block that would not shrink is
//! stored as it is, at exactly the size of the raw block.

use exr::block::chunk::{Chunk, CompressedBlock};
use exr::block::{BlockIndex, UncompressedBlock};
use exr::compression::Compression;
use exr::error::Error;
use exr::meta::MetaData;

/// Decompresses the chunks of one file, keeping libdeflate's state and a buffer from block
/// to block.
pub struct BlockInflater {
    deflate: libdeflater::Decompressor,
    separated: Vec<u8>,
    /// A block's bytes handed back by [`BlockInflater::recycle`].
    spare: Vec<u8>,
}

impl Default for BlockInflater {
    fn default() -> BlockInflater {
        BlockInflater { deflate: libdeflater::Decompressor::new(), separated: Vec::new(), spare: Vec::new() }
    }
}

impl BlockInflater {
    /// `chunk`'s pixels, the bytes and place that `UncompressedBlock::decompress_chunk` gives.
    pub fn decompress(&mut self, chunk: Chunk, meta: &MetaData) -> exr::error::Result<UncompressedBlock> {
        let Some(header) = meta.headers.get(chunk.layer_index) else { return Err(Error::Invalid("chunk layer index".into())) };
        let zip = matches!(header.compression, Compression::ZIP1 | Compression::ZIP16);
        if !zip || header.deep || cfg!(target_endian = "big") {
            return UncompressedBlock::decompress_chunk(chunk, meta, true);
        }
        let CompressedBlock::ScanLine(block) = &chunk.compressed_block else { return UncompressedBlock::decompress_chunk(chunk, meta, true) };
        // Where the block lies, checked as exr checks it.
        let indices = header.get_block_data_indices(&chunk.compressed_block)?;
        let bounds = header.get_absolute_block_pixel_coordinates(indices)?;
        bounds.validate(Some(header.layer_size))?;
        let index = BlockIndex {
            layer: chunk.layer_index,
            pixel_position: bounds.position.to_usize("data indices start")?,
            level: indices.level_index,
            pixel_size: bounds.size,
        };
        let expected = bounds.size.area() * header.channels.bytes_per_pixel;
        let compressed = &block.compressed_pixels_le;
        if compressed.len() == expected {
            // Stored, not deflated: it would not have shrunk.
            return Ok(UncompressedBlock { index, data: compressed.clone() });
        }
        self.separated.resize(expected, 0);
        let inflated = self.deflate.zlib_decompress(compressed, &mut self.separated).map_err(|_| Error::Invalid("zlib-compressed data malformed".into()))?;
        if inflated != expected {
            return Err(Error::Invalid("zlib-compressed data of the wrong size".into()));
        }
        undo_differences(&mut self.separated);
        let mut data = std::mem::take(&mut self.spare);
        interleave(&self.separated, &mut data);
        Ok(UncompressedBlock { index, data })
    }

    /// Takes back a block's bytes once they are read, so that the next block is made in
    /// them instead of in a fresh allocation of some hundred kilobytes.
    pub fn recycle(&mut self, data: Vec<u8>) {
        self.spare = data;
    }
}

/// Each byte from the difference to the one before it (offset by 128), in place.
fn undo_differences(bytes: &mut [u8]) {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: SSE2 is part of x86_64.
        unsafe { undo_differences_sse2(bytes) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    undo_differences_scalar(bytes, None);
}

/// [`undo_differences`] one byte after another, from `previous` before the first (the
/// first byte is kept as it is when `previous` is None).
fn undo_differences_scalar(bytes: &mut [u8], previous: Option<u8>) {
    let (mut previous, rest) = match previous {
        Some(p) => (p, bytes),
        None => match bytes.split_first_mut() {
            Some((first, rest)) => (*first, rest),
            None => return,
        },
    };
    for b in rest {
        // (previous + b − 128) mod 256, with one addition on the chain from byte to byte.
        previous = previous.wrapping_add(*b ^ 0x80);
        *b = previous;
    }
}

/// [`undo_differences`] sixteen bytes at a time: a prefix sum within the vector in four
/// shifted additions, plus the last byte of the vector before.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
fn undo_differences_sse2(bytes: &mut [u8]) {
    use std::arch::x86_64::*;
    let Some((&mut first, rest)) = bytes.split_first_mut() else { return };
    let offset = _mm_set1_epi8(0x80u8 as i8);
    // Every byte of `carry` is the last byte so far.
    let mut carry = _mm_set1_epi8(first as i8);
    let mut chunks = rest.chunks_exact_mut(16);
    for chunk in &mut chunks {
        // SAFETY: the chunk holds 16 bytes; unaligned loads and stores.
        let mut x = unsafe { _mm_loadu_si128(chunk.as_ptr().cast()) };
        x = _mm_xor_si128(x, offset);
        x = _mm_add_epi8(x, _mm_slli_si128::<1>(x));
        x = _mm_add_epi8(x, _mm_slli_si128::<2>(x));
        x = _mm_add_epi8(x, _mm_slli_si128::<4>(x));
        x = _mm_add_epi8(x, _mm_slli_si128::<8>(x));
        x = _mm_add_epi8(x, carry);
        // SAFETY: as the load.
        unsafe { _mm_storeu_si128(chunk.as_mut_ptr().cast(), x) };
        // Byte 15 to every byte: doubled into words, word 7 to words 4–7, dword 3 to all.
        carry = _mm_shuffle_epi32::<0xFF>(_mm_shufflehi_epi16::<0xFF>(_mm_unpackhi_epi8(x, x)));
    }
    let last = _mm_cvtsi128_si32(carry) as u8;
    undo_differences_scalar(chunks.into_remainder(), Some(last));
}

/// The block's bytes from its two halves into `out`: the first half holds the even bytes
/// (one more when the length is odd), the second the odd ones.
fn interleave(separated: &[u8], out: &mut Vec<u8>) {
    let (even, odd) = separated.split_at(separated.len().div_ceil(2));
    out.clear();
    out.resize(separated.len(), 0);
    for (pair, (&e, &o)) in out.chunks_exact_mut(2).zip(even.iter().zip(odd)) {
        pair[0] = e;
        pair[1] = o;
    }
    if even.len() > odd.len() {
        out[separated.len() - 1] = even[odd.len()];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use exr::prelude::*;

    /// A three-channel f32 image and a u32 channel of `width × height`, values that
    /// compress well in places and not at all in others, written with `compression`.
    fn image_file(width: usize, height: usize, compression: Compression) -> Vec<u8> {
        let noise = |x: usize, y: usize, c: usize| {
            let mut z = (x as u64 * 0x9E37_79B9 + y as u64 * 0x85EB_CA6B + c as u64).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z ^= z >> 29;
            z
        };
        let value = |x: usize, y: usize, c: usize| -> f32 {
            if y.is_multiple_of(5) {
                0.25
            } else {
                f32::from_bits(0x3C00_0000 | (noise(x, y, c) as u32 & 0x00FF_FFFF))
            }
        };
        let channels =
            SpecificChannels::build().with_channel("R").with_channel("G").with_channel("B").with_channel("clipped").with_pixel_fn(|p: Vec2<usize>| {
                let (x, y) = (p.x(), p.y());
                (value(x, y, 0), value(x, y, 1), value(x, y, 2), u32::from(noise(x, y, 3) % 7 == 0))
            });
        let encoding = Encoding { compression, ..Encoding::SMALL_LOSSLESS };
        let image = Image::from_layer(Layer::new((width, height), LayerAttributes::named("sample"), encoding, channels));
        let mut bytes = std::io::Cursor::new(Vec::new());
        image.write().to_buffered(&mut bytes).expect("write the image");
        bytes.into_inner()
    }

    fn chunks(bytes: &[u8]) -> (MetaData, Vec<Chunk>) {
        let reader = exr::block::read(std::io::Cursor::new(bytes), false).expect("read the file");
        let meta = reader.meta_data().clone();
        let chunks = reader.all_chunks(false).expect("chunks").collect::<exr::error::Result<Vec<_>>>().expect("every chunk");
        (meta, chunks)
    }

    #[test]
    fn every_block_decompresses_to_exrs_own_bytes_and_place() {
        for compression in [Compression::ZIP16, Compression::ZIP1, Compression::RLE, Compression::Uncompressed] {
            for (width, height) in [(1, 1), (7, 3), (33, 17), (256, 40)] {
                let (meta, chunks) = chunks(&image_file(width, height, compression));
                let mut inflater = BlockInflater::default();
                let mut deflated = 0;
                for chunk in chunks {
                    let stored = match &chunk.compressed_block {
                        CompressedBlock::ScanLine(b) => b.compressed_pixels_le.len(),
                        _ => 0,
                    };
                    let ours = inflater.decompress(chunk.clone(), &meta).expect("ours");
                    deflated += usize::from(stored < ours.data.len());
                    let theirs = UncompressedBlock::decompress_chunk(chunk, &meta, true).expect("exr's");
                    assert_eq!(ours.index, theirs.index, "{compression:?} {width}×{height}");
                    assert!(ours.data == theirs.data, "{compression:?} {width}×{height}: the bytes differ");
                    inflater.recycle(ours.data);
                }
                // The blocks that shrank went through the inflater, not only the stored path.
                if matches!(compression, Compression::ZIP16 | Compression::ZIP1) && height >= 17 {
                    assert!(deflated > 0, "{compression:?} {width}×{height}: no block was deflated");
                }
            }
        }
    }

    #[test]
    fn a_damaged_zip_block_is_an_error_not_a_panic() {
        let (meta, chunks) = chunks(&image_file(33, 17, Compression::ZIP16));
        let mut inflater = BlockInflater::default();
        let cut = |chunk: &Chunk, f: &dyn Fn(&mut Vec<u8>)| {
            let mut chunk = chunk.clone();
            if let CompressedBlock::ScanLine(b) = &mut chunk.compressed_block {
                f(&mut b.compressed_pixels_le);
            }
            chunk
        };
        let first = &chunks[0];
        for damaged in [cut(first, &|b| b.truncate(b.len() / 2)), cut(first, &|b| b.iter_mut().skip(2).for_each(|x| *x ^= 0x5A)), cut(first, &|b| b.clear())] {
            assert!(inflater.decompress(damaged, &meta).is_err());
        }
        // A block that says it lies outside the image.
        let mut outside = first.clone();
        if let CompressedBlock::ScanLine(b) = &mut outside.compressed_block {
            b.y_coordinate = 1 << 20;
        }
        assert!(inflater.decompress(outside, &meta).is_err());
    }

    #[test]
    fn the_halves_interleave_back_for_odd_and_even_lengths() {
        let mut out = vec![9; 3];
        for (separated, expected) in [(vec![1, 2, 3, 4, 5, 6], vec![1, 4, 2, 5, 3, 6]), (vec![1, 2, 3, 4, 5], vec![1, 4, 2, 5, 3]), (vec![], vec![])] {
            interleave(&separated, &mut out);
            assert_eq!(out, expected);
        }
    }

    #[test]
    fn differences_undone_sixteen_at_a_time_are_those_undone_one_by_one() {
        let mut d = vec![10, 129, 127, 128];
        undo_differences(&mut d);
        assert_eq!(d, vec![10, 11, 10, 10]);
        for len in [0, 1, 2, 15, 16, 17, 31, 32, 33, 100, 1000] {
            let bytes: Vec<u8> = (0..len).map(|i: usize| (i.wrapping_mul(2_654_435_761) >> 7) as u8).collect();
            let (mut fast, mut slow) = (bytes.clone(), bytes);
            undo_differences(&mut fast);
            undo_differences_scalar(&mut slow, None);
            assert_eq!(fast, slow, "{len} bytes");
        }
    }
}
