//! Reading the files a user names, bounded: a scenario, a step schedule, a parameter file,
//! a key, a signing state, a shard, a flight log. A path to `/dev/zero` or a runaway file
//! ends in a clear error, not in an allocation failure.

use std::io::Read;
use std::path::Path;

/// The largest configuration file read (scenarios, schedules, parameters, keys, signing
/// state, shards), bytes: 16 MiB.
pub const MAX_INPUT_BYTES: u64 = 16 << 20;

/// The largest flight log read, bytes: 256 MiB (hours of flight at the paper's rates).
pub const MAX_LOG_BYTES: u64 = 256 << 20;

/// Reads at most `limit` bytes of `path`; a longer file (or an endless one) is an
/// `InvalidData` error that says so.
pub fn read_capped(path: &Path, limit: u64) -> std::io::Result<Vec<u8>> {
    let f = std::fs::File::open(path)?;
    let mut out = Vec::new();
    f.take(limit + 1).read_to_end(&mut out)?;
    if out.len() as u64 > limit {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("larger than {limit} bytes: not a file Tern reads"),
        ));
    }
    Ok(out)
}

/// [`read_capped`] at [`MAX_INPUT_BYTES`], as UTF-8 text.
pub fn read_text(path: &Path) -> std::io::Result<String> {
    let bytes = read_capped(path, MAX_INPUT_BYTES)?;
    String::from_utf8(bytes)
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::InvalidData, "not UTF-8 text"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_endless_file_is_refused_at_the_limit() {
        let e = read_capped(Path::new("/dev/zero"), 1 << 16).unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::InvalidData);
        assert!(e.to_string().contains("larger than 65536 bytes"), "{e}");
    }

    #[test]
    fn a_file_within_the_limit_reads_whole() {
        let dir = std::env::temp_dir().join(format!("tern-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("f.txt");
        std::fs::write(&p, "abc").unwrap();
        assert_eq!(read_text(&p).unwrap(), "abc");
        assert_eq!(read_capped(&p, 3).unwrap(), b"abc");
        assert!(read_capped(&p, 2).is_err());
        std::fs::write(&p, [0xff, 0xfe]).unwrap();
        assert!(read_text(&p).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
