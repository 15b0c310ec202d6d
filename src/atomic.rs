//! Every file cathnav writes for keeps (checkpoints, the resume state,
//! exports, averaged and packed policies, encoded tokens, trial results) is
//! written whole or not at all: into a temporary file in the same folder,
//! synced, then renamed over the old one (and the folder synced), so a crash
//! or a full disk at any point leaves the old file or the new, never a cut
//! one. Recordings have their own `.partial` scheme (`record::writer`).

use std::fs::File;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// The temporary name beside `path`: hidden, this process's, and ending as
/// `path` does (a writer that picks its format by the extension still does).
pub fn temporary(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{}-{name}", std::process::id()))
}

/// Writes `bytes` to `path` whole or not at all.
pub fn write(path: &Path, bytes: impl AsRef<[u8]>) -> io::Result<()> {
    write_with(path, |tmp| {
        let mut f = File::create(tmp)?;
        f.write_all(bytes.as_ref())?;
        f.sync_all()
    })
}

/// Has `write` fill the temporary file (any writer that takes a path:
/// safetensors, an image encoder), then puts it in place whole. A failure
/// removes the temporary file and leaves the old one as it was.
pub fn write_with<E: std::fmt::Display>(path: &Path, write: impl FnOnce(&Path) -> Result<(), E>) -> io::Result<()> {
    let tmp = temporary(path);
    let done = write(&tmp).map_err(|e| io::Error::other(e.to_string())).and_then(|()| {
        // Synced before the rename: the new name never points at unwritten blocks.
        File::open(&tmp)?.sync_all()?;
        std::fs::rename(&tmp, path)
    });
    if done.is_err() {
        let _ = std::fs::remove_file(&tmp);
        return done;
    }
    // The rename itself made durable.
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        File::open(dir)?.sync_all()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_write_that_fails_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("policy.safetensors");
        write(&p, b"old").unwrap();
        let e = write_with(&p, |tmp| {
            std::fs::write(tmp, b"half of the ne")?;
            Err::<(), io::Error>(io::Error::other("disk full"))
        })
        .unwrap_err();
        assert!(e.to_string().contains("disk full"));
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1, "no temporary left");
        write(&p, b"new").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"new");
        assert!(temporary(&p).to_string_lossy().ends_with("-policy.safetensors"));
    }

    /// A version of the file: a checksum, then a body of its own length.
    fn version(n: usize) -> Vec<u8> {
        let body: Vec<u8> = (0..(1000 + n * 997 % 200_000)).map(|i| (i * 31 + n) as u8).collect();
        [crc32c::crc32c(&body).to_le_bytes().to_vec(), body].concat()
    }

    /// The class's property: a writer killed at any point leaves the old
    /// file or the new, whole. This test binary, run again as the writer,
    /// rewrites one file as fast as it can (each version another length,
    /// with its own checksum) and is killed at random moments; the file
    /// always reads as one whole version.
    #[test]
    fn a_writer_killed_at_any_point_leaves_the_old_file_or_the_new() {
        if let Some(p) = std::env::var_os("CATHNAV_ATOMIC_WRITER") {
            for n in 1.. {
                let _ = write(Path::new(&p), version(n));
            }
        }
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("state.safetensors");
        let whole = |b: &[u8]| b.len() >= 4 && crc32c::crc32c(&b[4..]).to_le_bytes() == b[..4];
        write(&p, version(0)).unwrap();
        let mut seed = 0x5eed_u64;
        for round in 0..10 {
            let mut child = std::process::Command::new(std::env::current_exe().unwrap())
                .args(["--exact", "atomic::tests::a_writer_killed_at_any_point_leaves_the_old_file_or_the_new", "--test-threads", "1"])
                .env("CATHNAV_ATOMIC_WRITER", &p)
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::null())
                .spawn()
                .unwrap();
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            std::thread::sleep(std::time::Duration::from_millis(40 + (seed >> 33) % 120));
            child.kill().unwrap();
            child.wait().unwrap();
            let b = std::fs::read(&p).unwrap();
            assert!(whole(&b), "round {round}: the file is cut ({} bytes)", b.len());
        }
        let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().flatten().map(|e| e.file_name()).collect();
        assert!(left.len() <= 11, "at most one temporary per killed writer: {left:?}");
    }
}
