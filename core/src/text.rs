//! Reading a text file that a user names, bounded: only a regular file (a FIFO would
//! block, a device such as `/dev/zero` never ends) of at most a stated size, so that no
//! input file can make a reader wait or allocate without end.

use std::io::Read;
use std::path::Path;

/// Why a bounded text file was not read.
#[derive(Debug, thiserror::Error)]
pub enum BoundedReadError {
    /// The file could not be opened or read, or is not UTF-8.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// The path is a folder, a device or a pipe.
    #[error("not a regular file")]
    NotAFile,
    /// The file is larger than the limit.
    #[error("larger than {limit} bytes")]
    TooLarge { limit: u64 },
}

/// The text of the regular file at `path`, of at most `limit` bytes.
pub fn read_bounded(path: &Path, limit: u64) -> Result<String, BoundedReadError> {
    // stat, not open: opening a FIFO would wait for a writer.
    if !std::fs::metadata(path)?.is_file() {
        return Err(BoundedReadError::NotAFile);
    }
    let mut text = String::new();
    std::fs::File::open(path)?.take(limit + 1).read_to_string(&mut text)?;
    if text.len() as u64 > limit {
        return Err(BoundedReadError::TooLarge { limit });
    }
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_device_a_folder_and_an_oversized_file_are_refused_and_a_small_one_read() {
        let dir = tempfile::tempdir().unwrap();
        assert!(matches!(read_bounded(Path::new("/dev/zero"), 10), Err(BoundedReadError::NotAFile)));
        assert!(matches!(read_bounded(dir.path(), 10), Err(BoundedReadError::NotAFile)));
        let file = dir.path().join("t.txt");
        std::fs::write(&file, "0123456789").unwrap();
        assert_eq!(read_bounded(&file, 10).unwrap(), "0123456789");
        assert!(matches!(read_bounded(&file, 9), Err(BoundedReadError::TooLarge { limit: 9 })));
        assert!(matches!(read_bounded(&dir.path().join("none"), 9), Err(BoundedReadError::Io(_))));
    }
}
