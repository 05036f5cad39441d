//! Binary state files behind a header: magic, format version, payload
//! length and CRC-32, so a truncated or foreign file is refused with a clear error and never
//! half-loaded. Written atomically (temp file + rename).

use std::path::Path;

const HEADER: usize = 8 + 4 + 8 + 4;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SnapshotError {
    #[error("not a {expected} file (magic {found:?})")]
    Magic { expected: String, found: String },
    #[error("format version {found}, this build reads {expected}")]
    Version { expected: u32, found: u32 },
    #[error("truncated: header says {expected} payload bytes, file has {found}")]
    Truncated { expected: u64, found: u64 },
    #[error("checksum mismatch (file damaged)")]
    Checksum,
    #[error("undecodable payload: {0}")]
    Decode(String),
}

pub fn frame(magic: &[u8; 8], version: u32, payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER + payload.len());
    out.extend_from_slice(magic);
    out.extend_from_slice(&version.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(payload).to_le_bytes());
    out.extend_from_slice(payload);
    out
}

pub fn unframe<'a>(
    magic: &[u8; 8],
    version: u32,
    bytes: &'a [u8],
) -> Result<&'a [u8], SnapshotError> {
    let name = String::from_utf8_lossy(magic)
        .trim_end_matches('\0')
        .to_string();
    if bytes.len() < HEADER || &bytes[..8] != magic {
        return Err(SnapshotError::Magic {
            expected: name,
            found: String::from_utf8_lossy(&bytes[..bytes.len().min(8)]).into_owned(),
        });
    }
    let found = u32::from_le_bytes(bytes[8..12].try_into().unwrap());
    if found != version {
        return Err(SnapshotError::Version {
            expected: version,
            found,
        });
    }
    let len = u64::from_le_bytes(bytes[12..20].try_into().unwrap());
    let payload = &bytes[HEADER..];
    if payload.len() as u64 != len {
        return Err(SnapshotError::Truncated {
            expected: len,
            found: payload.len() as u64,
        });
    }
    if crc32fast::hash(payload) != u32::from_le_bytes(bytes[20..24].try_into().unwrap()) {
        return Err(SnapshotError::Checksum);
    }
    Ok(payload)
}

/// On failure (a full disk) the previous file stays as it was and no temporary file is left.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    let result = std::fs::write(&tmp, bytes).and_then(|()| std::fs::rename(&tmp, path));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A write that fails keeps the last good file and leaves nothing half-written behind.
    #[test]
    fn a_failed_write_keeps_the_old_file() {
        let dir = std::env::temp_dir().join(format!("sos-snapshot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.snapshot");
        write_atomic(&path, b"good").unwrap();
        assert!(write_atomic(Path::new("/dev/full/t.snapshot"), b"x").is_err());
        // /dev/full takes no files; a directory in place of the temporary file fails the write.
        std::fs::create_dir_all(path.with_extension("tmp").join("blocker")).unwrap();
        assert!(write_atomic(&path, b"newer").is_err());
        assert_eq!(std::fs::read(&path).unwrap(), b"good");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn damaged_files_are_refused() {
        let f = frame(b"SOSTEST\0", 3, b"hello");
        assert_eq!(unframe(b"SOSTEST\0", 3, &f).unwrap(), b"hello");
        assert!(matches!(
            unframe(b"SOSTEST\0", 3, &f[..f.len() - 1]),
            Err(SnapshotError::Truncated { .. })
        ));
        assert!(matches!(
            unframe(b"SOSTEST\0", 4, &f),
            Err(SnapshotError::Version { .. })
        ));
        assert!(matches!(
            unframe(b"OTHER\0\0\0", 3, &f),
            Err(SnapshotError::Magic { .. })
        ));
        let mut bad = f.clone();
        *bad.last_mut().unwrap() ^= 1;
        assert_eq!(unframe(b"SOSTEST\0", 3, &bad), Err(SnapshotError::Checksum));
    }
}
