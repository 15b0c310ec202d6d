//! Reading what the user names (issue 43, class 6): a read never blocks on
//! what is not a file, and a folder is walked once, whatever its links.
//!
//! - `open` opens without blocking (`O_NONBLOCK`: a FIFO's open would wait
//!   for a writer forever), checks the kind, and refuses anything but a
//!   regular file by name (a FIFO, a device, a socket).
//! - `walk` lists the files of a folder and its subfolders, following links
//!   but entering each folder once and listing each file once, by its device
//!   and inode: a link to a parent folder is not a loop, and a recording
//!   linked in twice is one episode.

use std::collections::BTreeSet;
use std::fs::File;
use std::io;
use std::os::unix::fs::{FileTypeExt, MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

/// What a path is, in words, when it is not a regular file.
fn kind_of(t: std::fs::FileType) -> &'static str {
    if t.is_dir() {
        "a folder"
    } else if t.is_fifo() {
        "a FIFO (named pipe)"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    }
}

/// Opens a regular file for reading, never blocking: anything else is an
/// `InvalidInput` error that says what the path is.
pub fn open(path: &Path) -> io::Result<File> {
    // Checked before the open too: opening a device can have effects.
    let meta = std::fs::metadata(path)?;
    if !meta.file_type().is_file() {
        return Err(io::Error::new(io::ErrorKind::InvalidInput, format!("is {}, not a regular file; give a file", kind_of(meta.file_type()))));
    }
    let file = std::fs::OpenOptions::new().read(true).custom_flags(libc::O_NONBLOCK).open(path)?;
    // The path may have changed between the check and the open.
    let meta = file.metadata()?;
    if !meta.file_type().is_file() {
        return Err(io::Error::new(io::ErrorKind::InvalidInput, format!("is {}, not a regular file; give a file", kind_of(meta.file_type()))));
    }
    // Back to blocking reads: a regular file's never wait anyway.
    // SAFETY: fcntl on a file descriptor this function owns.
    unsafe {
        use std::os::fd::AsRawFd;
        let fd = file.as_raw_fd();
        let flags = libc::fcntl(fd, libc::F_GETFL);
        if flags >= 0 {
            libc::fcntl(fd, libc::F_SETFL, flags & !libc::O_NONBLOCK);
        }
    }
    Ok(file)
}

/// Reads a regular file whole (a config, a plan, a table), as `open`.
pub fn read(path: &Path) -> io::Result<Vec<u8>> {
    use std::io::Read;
    let mut f = open(path)?;
    let mut v = Vec::new();
    f.read_to_end(&mut v)?;
    Ok(v)
}

/// Reads a regular UTF-8 file whole, as `open`.
pub fn read_to_string(path: &Path) -> io::Result<String> {
    String::from_utf8(read(path)?).map_err(|_| io::Error::new(io::ErrorKind::InvalidData, "is not UTF-8 text"))
}

/// The regular files under `dir` whose names `keep` accepts, in sorted
/// order; each folder entered once and each file listed once (by device and
/// inode), so links into a parent or to a file already seen add nothing.
/// Anything that is not a regular file (a FIFO named `x.mcap`) is left out
/// and returned in the second list, to be named.
pub fn walk(dir: &Path, keep: &dyn Fn(&Path) -> bool) -> io::Result<(Vec<PathBuf>, Vec<PathBuf>)> {
    let mut seen_dirs = BTreeSet::new();
    let mut seen_files = BTreeSet::new();
    let (mut files, mut others) = (Vec::new(), Vec::new());
    walk_into(dir, keep, &mut seen_dirs, &mut seen_files, &mut files, &mut others)?;
    files.sort();
    others.sort();
    Ok((files, others))
}

fn walk_into(dir: &Path, keep: &dyn Fn(&Path) -> bool, seen_dirs: &mut BTreeSet<(u64, u64)>, seen_files: &mut BTreeSet<(u64, u64)>, files: &mut Vec<PathBuf>, others: &mut Vec<PathBuf>) -> io::Result<()> {
    let meta = std::fs::metadata(dir)?;
    if !seen_dirs.insert((meta.dev(), meta.ino())) {
        return Ok(());
    }
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)?.map(|e| e.map(|e| e.path())).collect::<io::Result<_>>()?;
    entries.sort();
    for p in entries {
        // A dangling link is nothing to read.
        let Ok(m) = std::fs::metadata(&p) else { continue };
        if m.is_dir() {
            walk_into(&p, keep, seen_dirs, seen_files, files, others)?;
        } else if keep(&p) {
            if !m.file_type().is_file() {
                others.push(p);
            } else if seen_files.insert((m.dev(), m.ino())) {
                files.push(p);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fifo(p: &Path) {
        let c = std::ffi::CString::new(p.as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    }

    #[test]
    fn a_fifo_is_refused_at_once_by_name_not_waited_on() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.mcap");
        fifo(&p);
        let t = std::time::Instant::now();
        let e = open(&p).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::InvalidInput);
        assert!(e.to_string().contains("FIFO"), "{e}");
        assert!(read_to_string(&p).is_err());
        assert!(t.elapsed() < std::time::Duration::from_secs(5));
        assert!(open(dir.path()).unwrap_err().to_string().contains("a folder"));
        assert!(open(Path::new("/dev/null")).unwrap_err().to_string().contains("character device"));
        std::fs::write(dir.path().join("a.toml"), "x = 1").unwrap();
        assert_eq!(read_to_string(&dir.path().join("a.toml")).unwrap(), "x = 1");
    }

    #[test]
    fn a_walk_enters_each_folder_once_and_lists_each_file_once() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::create_dir_all(d.join("P1")).unwrap();
        std::fs::create_dir_all(d.join("P2")).unwrap();
        std::fs::write(d.join("P1/a.mcap"), b"a").unwrap();
        std::fs::write(d.join("P2/b.mcap"), b"b").unwrap();
        std::fs::write(d.join("P2/notes.txt"), b"").unwrap();
        // A loop back to the root, a second name for a folder, a second name for a file.
        std::os::unix::fs::symlink(d, d.join("P1/loop")).unwrap();
        std::os::unix::fs::symlink(d.join("P2"), d.join("again")).unwrap();
        std::os::unix::fs::symlink(d.join("P1/a.mcap"), d.join("P2/a-link.mcap")).unwrap();
        std::os::unix::fs::symlink(d.join("gone"), d.join("dangling.mcap")).unwrap();
        fifo(&d.join("P2/pipe.mcap"));
        let (files, others) = walk(d, &|p| p.extension().is_some_and(|e| e == "mcap")).unwrap();
        assert_eq!(files.len(), 2, "{files:?}");
        assert_eq!(others, vec![d.join("P2/pipe.mcap")]);
    }
}
