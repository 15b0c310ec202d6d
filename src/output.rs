//! Every output a command writes is claimed before anything is computed
//! (issue 43, classes 4 and 5), by one function per kind of output:
//!
//! - **one writer per output**: an advisory `flock` on a lock file beside
//!   the output (`.NAME.lock` in its parent folder), naming the holder (pid,
//!   user, host, command, since when). A second writer is refused with the
//!   holder's pid; the kernel drops the lock when its holder dies, so a
//!   crashed run never blocks the next one.
//! - **nothing overwritten without asking**: an output that already holds
//!   something (a folder that is not empty, a file that exists) is refused
//!   unless the command's flag says to write over it (`--force`, or
//!   `--restart` for a resumable training), and the message names that flag.
//!   Libraries a command adds to (a dataset, a folder of rollouts) keep what
//!   is there and are only locked.
//!
//! The claim is held, by the value returned, until the command has written
//! its last file.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Who is writing an output.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Writer {
    pub pid: u32,
    pub user: String,
    pub host: String,
    /// The command line, shortened.
    pub command: String,
    /// Unix seconds.
    pub since: u64,
}

impl Writer {
    fn me() -> Self {
        let user = std::env::var("USER").or_else(|_| std::env::var("LOGNAME")).unwrap_or_else(|_| "someone".into());
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname").map(|s| s.trim().to_string()).ok().filter(|s| !s.is_empty()).unwrap_or_else(|| "this machine".into());
        let mut command: String = std::env::args().map(|a| if a.contains(' ') { format!("'{a}'") } else { a }).collect::<Vec<_>>().join(" ");
        if command.chars().count() > 120 {
            command = command.chars().take(117).collect::<String>() + "...";
        }
        Self { pid: std::process::id(), user, host, command, since: crate::rig::Timestamp::wall_now_ns() / 1_000_000_000 }
    }
}

impl std::fmt::Display for Writer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "pid {} ({} on {}, `{}`, since {})", self.pid, self.user, self.host, self.command, crate::rig::lock::utc(self.since))
    }
}

#[derive(Debug, Error)]
pub enum OutputError {
    #[error("{flag} {path}: another cathnav is writing it: {writer}; wait for it to finish (or stop it), or choose another {kind}")]
    Held { flag: String, path: PathBuf, kind: &'static str, writer: Box<Writer> },
    #[error("{flag} {path}: another process holds its lock file {lock}; wait for it to finish, or choose another {kind}")]
    HeldUnknown { flag: String, path: PathBuf, kind: &'static str, lock: PathBuf },
    #[error("{flag} {path}: already holds {shown}; nothing was written. Choose a new or empty folder, or add {force} to write the {what} over it")]
    UsedFolder { flag: String, path: PathBuf, shown: String, force: String, what: String },
    #[error("{flag} {path}: already exists; nothing was written. Choose a new file, or add {force} to write the {what} over it")]
    UsedFile { flag: String, path: PathBuf, force: String, what: String },
    #[error("{flag} {path}: is a file, not a folder; choose a folder for the {what}")]
    NotFolder { flag: String, path: PathBuf, what: String },
    #[error("{flag} {path}: is a folder, not a file; name a file for the {what}")]
    NotFile { flag: String, path: PathBuf, what: String },
    #[error("{flag} {path}: cannot claim it: {message}")]
    Io { flag: String, path: PathBuf, message: String },
}

impl OutputError {
    /// An output already used is the user's input; one being written by
    /// another run is a failure of this run (exit 1), as a held rig is.
    pub fn is_bad_input(&self) -> bool {
        !matches!(self, OutputError::Held { .. } | OutputError::HeldUnknown { .. } | OutputError::Io { .. })
    }
}

/// What the command does with an output that already holds something.
#[derive(Clone, Copy, Debug)]
pub enum Existing<'a> {
    /// Refused, unless `force` (the flag named `flag`) says to write over it.
    Refuse { force: bool, flag: &'a str },
    /// A library the command adds to: what is there is kept.
    Add,
}

impl Existing<'_> {
    /// The usual rule: refused unless `--force`.
    pub fn unless_force(force: bool) -> Existing<'static> {
        Existing::Refuse { force, flag: "--force" }
    }
}

/// A claimed output: held until dropped.
#[derive(Debug)]
pub struct Claim {
    pub path: PathBuf,
    _held: HeldFile,
}

/// A lock file held with an exclusive `flock`: the rig's (`rig::lock`) and
/// every output's. Dropping it removes the file, then unlocks.
#[derive(Debug)]
pub struct HeldFile {
    file: File,
    pub path: PathBuf,
}

impl Drop for HeldFile {
    fn drop(&mut self) {
        // Remove first, unlock after (on close): a taker that opened the
        // file in between finds its inode gone and tries again.
        let _ = std::fs::remove_file(&self.path);
        let _ = self.file.unlock();
    }
}

/// What `take` found.
pub enum Taken<T> {
    /// The lock is ours; `previous` names whoever a stale file named.
    Mine { held: HeldFile, previous: Option<T> },
    /// Someone holds it: who, if its file says.
    Theirs(Option<T>),
}

/// Takes the exclusive `flock` of the lock file `path` and writes `me` in
/// it, or reads who holds it. The kernel drops a lock when its holder dies,
/// so a stale file is taken over without guessing from pids.
pub fn take<T: Serialize + serde::de::DeserializeOwned>(path: &Path, me: &T) -> std::io::Result<Taken<T>> {
    // A holder may remove the file between our open and our flock; then we
    // would hold a lock on a file nobody else sees, so we try again.
    for _ in 0..8 {
        let mut file = OpenOptions::new().read(true).write(true).create(true).truncate(false).open(path)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                // The holder writes who it is just after it locks: a moment's wait reads it.
                let mut s = String::new();
                for _ in 0..10 {
                    s.clear();
                    let _ = file.seek(SeekFrom::Start(0));
                    let _ = file.read_to_string(&mut s);
                    if toml::from_str::<T>(&s).is_ok() {
                        break;
                    }
                    std::thread::sleep(std::time::Duration::from_millis(20));
                }
                return Ok(Taken::Theirs(toml::from_str::<T>(&s).ok()));
            }
            Err(TryLockError::Error(e)) => return Err(e),
        }
        let same = match (file.metadata(), std::fs::metadata(path)) {
            (Ok(a), Ok(b)) => a.ino() == b.ino() && a.dev() == b.dev(),
            _ => false,
        };
        if !same {
            continue;
        }
        let mut old = String::new();
        let _ = file.read_to_string(&mut old);
        let previous = toml::from_str::<T>(&old).ok();
        let text = toml::to_string(me).unwrap_or_default();
        file.set_len(0)?;
        file.seek(SeekFrom::Start(0))?;
        file.write_all(text.as_bytes())?;
        file.sync_all()?;
        return Ok(Taken::Mine { held: HeldFile { file, path: path.to_path_buf() }, previous });
    }
    Err(std::io::Error::other("its lock file kept changing under us"))
}

/// The lock file of an output: `.NAME.lock` beside it, in its parent
/// folder made absolute, so `runs/a`, `./runs/a` and `runs/a/` share one.
pub fn lock_path(path: &Path) -> std::io::Result<PathBuf> {
    let name = path.file_name().ok_or_else(|| std::io::Error::other("names no file or folder"))?;
    let parent = match path.parent().filter(|p| !p.as_os_str().is_empty()) {
        Some(p) => p.to_path_buf(),
        None => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent)?;
    let parent = std::fs::canonicalize(&parent)?;
    Ok(parent.join(format!(".{}.lock", name.to_string_lossy())))
}

/// Takes the writer's lock on `path` (a file or folder, existing or not).
/// `flag` names the output in messages (`--out`).
pub fn lock(path: &Path, flag: &str, kind: &'static str) -> Result<Claim, OutputError> {
    let io = |e: std::io::Error| OutputError::Io { flag: flag.to_string(), path: path.to_path_buf(), message: e.to_string() };
    let lock = lock_path(path).map_err(io)?;
    match take(&lock, &Writer::me()).map_err(io)? {
        Taken::Mine { held, .. } => Ok(Claim { path: path.to_path_buf(), _held: held }),
        Taken::Theirs(Some(w)) => Err(OutputError::Held { flag: flag.to_string(), path: path.to_path_buf(), kind, writer: Box::new(w) }),
        Taken::Theirs(None) => Err(OutputError::HeldUnknown { flag: flag.to_string(), path: path.to_path_buf(), kind, lock }),
    }
}

/// Claims a folder the command writes (a checkpoint, an export, a table's
/// folder, a dataset): locked, then checked by `existing`.
pub fn folder(dir: &Path, flag: &str, what: &str, existing: Existing) -> Result<Claim, OutputError> {
    if dir.exists() && !dir.is_dir() {
        return Err(OutputError::NotFolder { flag: flag.to_string(), path: dir.to_path_buf(), what: what.to_string() });
    }
    let claim = lock(dir, flag, "folder")?;
    if let Existing::Refuse { force, flag: force_flag } = existing {
        let mut names: Vec<String> = match std::fs::read_dir(dir) {
            Ok(d) => d.filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).collect(),
            Err(_) => Vec::new(),
        };
        if !names.is_empty() {
            names.sort();
            let shown = if names.len() > 4 { format!("{} and {} more", names[..4].join(", "), names.len() - 4) } else { names.join(", ") };
            if !force {
                return Err(OutputError::UsedFolder { flag: flag.to_string(), path: dir.to_path_buf(), shown, force: force_flag.to_string(), what: what.to_string() });
            }
            eprintln!("cathnav: {force_flag}: writing the {what} over {} (it held {shown})", dir.display());
        }
    }
    Ok(claim)
}

/// Claims a file the command writes (tokens, a repaired recording, a plot):
/// locked, then refused if it exists unless `force`.
pub fn file(path: &Path, flag: &str, what: &str, force: bool) -> Result<Claim, OutputError> {
    if path.is_dir() {
        return Err(OutputError::NotFile { flag: flag.to_string(), path: path.to_path_buf(), what: what.to_string() });
    }
    let claim = lock(path, flag, "file")?;
    if std::fs::symlink_metadata(path).is_ok() {
        if !force {
            return Err(OutputError::UsedFile { flag: flag.to_string(), path: path.to_path_buf(), force: "--force".into(), what: what.to_string() });
        }
        eprintln!("cathnav: --force: writing the {what} over {}", path.display());
    }
    Ok(claim)
}

/// Claims the named files a command writes into a folder it shares with
/// others (`sim show`'s pictures beside `sim anatomies`'): the folder is
/// locked, and each file that exists is refused unless `force`.
pub fn files_in(dir: &Path, names: &[&str], flag: &str, what: &str, force: bool) -> Result<Claim, OutputError> {
    if dir.exists() && !dir.is_dir() {
        return Err(OutputError::NotFolder { flag: flag.to_string(), path: dir.to_path_buf(), what: what.to_string() });
    }
    let claim = lock(dir, flag, "folder")?;
    for n in names {
        let p = dir.join(n);
        if std::fs::symlink_metadata(&p).is_ok() {
            if !force {
                return Err(OutputError::UsedFile { flag: flag.to_string(), path: p, force: "--force".into(), what: what.to_string() });
            }
            eprintln!("cathnav: --force: writing the {what} over {}", p.display());
        }
    }
    Ok(claim)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_writer_is_refused_with_the_first_ones_pid_and_the_lock_goes_with_it() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        let a = folder(&out, "--out", "trained checkpoint", Existing::unless_force(false)).unwrap();
        // Another spelling of the same folder is the same output.
        let again = dir.path().join(".").join("run");
        let e = folder(&again, "--out", "trained checkpoint", Existing::Add).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, OutputError::Held { .. }), "{msg}");
        assert!(msg.contains(&format!("pid {}", std::process::id())), "{msg}");
        assert!(!e.is_bad_input());
        drop(a);
        assert!(!dir.path().join(".run.lock").exists(), "the lock file is removed with the claim");
        folder(&out, "--out", "trained checkpoint", Existing::Add).unwrap();
    }

    #[test]
    fn a_stale_lock_file_left_by_a_killed_writer_is_taken_over() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(".tokens.safetensors.lock"), "pid = 999999\n").unwrap();
        let c = file(&dir.path().join("tokens.safetensors"), "--out", "tokens", false).unwrap();
        let text = std::fs::read_to_string(dir.path().join(".tokens.safetensors.lock")).unwrap();
        assert!(text.contains(&format!("pid = {}", std::process::id())), "{text}");
        drop(c);
    }

    #[test]
    fn what_is_there_is_refused_and_the_message_names_the_flag_that_writes_over_it() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("ckpt");
        std::fs::create_dir(&out).unwrap();
        std::fs::write(out.join("policy.safetensors"), b"trained").unwrap();
        let e = folder(&out, "--out", "averaged policy", Existing::unless_force(false)).unwrap_err();
        assert!(e.is_bad_input());
        assert!(e.to_string().contains("add --force to write the averaged policy over it"), "{e}");
        let e = folder(&out, "--out", "trained checkpoint", Existing::Refuse { force: false, flag: "--restart" }).unwrap_err();
        assert!(e.to_string().contains("add --restart"), "{e}");
        assert!(folder(&out, "--out", "averaged policy", Existing::unless_force(true)).is_ok());
        assert!(folder(&out, "--out", "dataset", Existing::Add).is_ok());

        let f = out.join("policy.safetensors");
        let e = file(&f, "--out", "tokens", false).unwrap_err();
        assert!(e.to_string().contains("add --force to write the tokens over it"), "{e}");
        assert!(file(&f, "--out", "tokens", true).is_ok());
        assert!(matches!(file(&out, "--out", "tokens", false), Err(OutputError::NotFile { .. })));
        assert!(matches!(folder(&f, "--out", "export", Existing::Add), Err(OutputError::NotFolder { .. })));

        let e = files_in(&out, &["targets.png", "policy.safetensors"], "--out", "pictures", false).unwrap_err();
        assert!(e.to_string().contains("policy.safetensors"), "{e}");
        assert!(files_in(&out, &["targets.png"], "--out", "pictures", false).is_ok());
        // Nothing was written by any refusal.
        assert_eq!(std::fs::read(&f).unwrap(), b"trained");
    }
}
