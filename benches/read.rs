//! Decompressing the samples' line blocks: `dataset::inflate::BlockInflater` (libdeflate)
//! against exr's own decompression, on the same blocks in the same run, in turns. The
//! blocks are read into memory first, so that only decompression is timed, on one
//! thread; both must give the same bytes.
//!
//! `cargo bench --bench read` writes a synthetic dataset of 256 × 192 pixels;
//! `REFLECTRIG_BENCH_DATASET=DIR` takes the samples of a dataset of your own instead
//! (the first 160 of them).

use std::path::{Path, PathBuf};
use std::time::Instant;

use exr::block::chunk::Chunk;
use exr::block::UncompressedBlock;
use exr::meta::MetaData;
use reflectrig::dataset::inflate::BlockInflater;

/// Sample files read.
const FILES: usize = 160;
const ROUNDS: usize = 5;

/// Every chunk of the EXR at `path`, compressed, with the file's meta data.
fn chunks_of(path: &Path) -> (MetaData, Vec<Chunk>) {
    let file = std::io::BufReader::new(std::fs::File::open(path).expect("a sample file"));
    let reader = exr::block::read(file, false).expect("an EXR");
    let meta = reader.meta_data().clone();
    let chunks = reader.all_chunks(false).expect("its chunks").collect::<Result<Vec<_>, _>>().expect("every chunk");
    (meta, chunks)
}

fn main() {
    let root = tempfile::tempdir().expect("temp dir");
    let dataset = match std::env::var("REFLECTRIG_BENCH_DATASET") {
        Ok(dir) => PathBuf::from(dir),
        Err(_) => {
            let dir = root.path().join("synthetic");
            reflectrig::dataset::synthetic::write(&dir, 256, 192).expect("synthetic dataset");
            dir
        }
    };
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dataset.join("samples"))
        .expect("the dataset's samples folder")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "exr"))
        .collect();
    paths.sort();
    paths.truncate(FILES);
    let files: Vec<(MetaData, Vec<Chunk>)> = paths.iter().map(|p| chunks_of(p)).collect();
    let compressed: usize = files
        .iter()
        .flat_map(|(_, c)| c)
        .map(|c| match &c.compressed_block {
            exr::block::chunk::CompressedBlock::ScanLine(b) => b.compressed_pixels_le.len(),
            exr::block::chunk::CompressedBlock::Tile(b) => b.compressed_pixels_le.len(),
            _ => 0,
        })
        .sum();
    let mut inflater = BlockInflater::default();
    let (mut exr_best, mut ours_best, mut raw) = (f64::MAX, f64::MAX, 0usize);
    for round in 1..=ROUNDS {
        let t = Instant::now();
        let theirs: Vec<Vec<u8>> = files
            .iter()
            .flat_map(|(meta, chunks)| chunks.iter().map(move |c| UncompressedBlock::decompress_chunk(c.clone(), meta, true).expect("exr decompresses").data))
            .collect();
        let exr_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let mut same = true;
        let mut k = 0;
        for (meta, chunks) in &files {
            for c in chunks {
                let block = inflater.decompress(c.clone(), meta).expect("libdeflate decompresses");
                same &= block.data == theirs[k];
                k += 1;
                inflater.recycle(block.data);
            }
        }
        let ours_s = t.elapsed().as_secs_f64();
        assert!(same, "the two decompressions differ");
        raw = theirs.iter().map(Vec::len).sum();
        println!("round {round}: exr {:.0} MB/s, libdeflate {:.0} MB/s", raw as f64 / exr_s / 1e6, raw as f64 / ours_s / 1e6);
        (exr_best, ours_best) = (exr_best.min(exr_s), ours_best.min(ours_s));
    }
    println!(
        "{} files, {:.0} MB compressed, {:.0} MB raw: libdeflate {:.0} MB/s against exr's {:.0} MB/s (best of {ROUNDS}), {:.2} times as fast, the same bytes",
        files.len(),
        compressed as f64 / 1e6,
        raw as f64 / 1e6,
        raw as f64 / ours_best / 1e6,
        raw as f64 / exr_best / 1e6,
        exr_best / ours_best
    );
}
