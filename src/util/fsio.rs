//! Atomic file writes: temporary file in the same folder, fsync, rename, fsync of the folder.
//! A process killed at any moment leaves the destination either complete or as it was before.

use std::io::Write;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum FsError {
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Debugging hook for the fault tests: `N` makes every write after the first N of the
/// process fail as on a full disk (ENOSPC); `N:ERRNO` with that error instead (30, EROFS: a
/// read-only file system).
pub const FAIL_WRITES_ENV: &str = "ARMCAL_DEBUG_FAIL_WRITES_AFTER";
/// ENOSPC, "No space left on device".
const ENOSPC: i32 = 28;

static WRITES: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

fn simulated_failure() -> Option<std::io::Error> {
    let spec = std::env::var(FAIL_WRITES_ENV).ok()?;
    let (limit, errno) = match spec.split_once(':') {
        Some((n, e)) => (n.parse::<usize>().ok()?, e.parse::<i32>().ok()?),
        None => (spec.parse::<usize>().ok()?, ENOSPC),
    };
    let done = WRITES.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    (done >= limit).then(|| std::io::Error::from_raw_os_error(errno))
}

/// Writes `bytes` to `path` atomically (a temporary file in the same folder, synced, then
/// renamed over the target); creates the parent folder if needed. On failure the target is
/// untouched and the temporary file removed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), FsError> {
    let err = |source| FsError::Write {
        path: path.to_path_buf(),
        source,
    };
    let dir = path.parent().unwrap_or_else(|| Path::new("."));
    std::fs::create_dir_all(dir).map_err(err)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let written = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        if let Some(e) = simulated_failure() {
            return Err(e);
        }
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(err(e));
    }
    // The rename is durable only once the folder entry is on disk.
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Reads a whole file, with the path in the error.
pub fn read(path: &Path) -> Result<Vec<u8>, FsError> {
    std::fs::read(path).map_err(|source| FsError::Read {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_whole_file_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sub/x.json");
        write_atomic(&p, b"first version, long").unwrap();
        write_atomic(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        let names: Vec<_> = std::fs::read_dir(p.parent().unwrap()).unwrap().collect();
        assert_eq!(names.len(), 1);
    }
}
