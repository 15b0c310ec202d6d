//! Who holds the rig: a lock file per serial port naming the holder (user,
//! pid, host, terminal, since when). The file is held with an exclusive
//! `flock`, which the kernel drops when the holder dies, so a stale file left
//! by a killed console is taken over without guessing from pids.

use std::path::{Path, PathBuf};

use crate::output::Taken;

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// What the lock file records.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Holder {
    pub user: String,
    pub pid: u32,
    pub host: String,
    pub terminal: String,
    /// Unix seconds.
    pub since: u64,
    pub port: String,
}

impl Holder {
    pub fn me(port: &str) -> Self {
        let user = std::env::var("USER").or_else(|_| std::env::var("LOGNAME")).unwrap_or_else(|_| {
            // SAFETY: getuid has no preconditions.
            format!("uid {}", unsafe { libc::getuid() })
        });
        Self { user, pid: std::process::id(), host: hostname(), terminal: terminal(), since: crate::rig::Timestamp::wall_now_ns() / 1_000_000_000, port: port.to_string() }
    }
}

impl std::fmt::Display for Holder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} (pid {} on {}, terminal {}) since {}", self.user, self.pid, self.host, self.terminal, utc(self.since))
    }
}

#[derive(Debug, Error)]
pub enum LockError {
    #[error("the rig on {port} is held by {holder}; ask them to quit cathnav, or use another rig")]
    Held { port: String, holder: Box<Holder> },
    #[error("the rig on {port} is held by another process (its lock file {file} does not say who)")]
    HeldUnknown { port: String, file: PathBuf },
    #[error("cannot use the lock file {file}: {source}; set CATHNAV_LOCK_DIR to a writable folder")]
    Io { file: PathBuf, source: std::io::Error },
}

/// The held lock; dropping it releases the rig and removes the file.
#[derive(Debug)]
pub struct RigLock {
    held: crate::output::HeldFile,
    pub holder: Holder,
    /// The holder of a stale lock that was taken over, if any.
    pub took_over: Option<Holder>,
}

/// Where lock files live: `$CATHNAV_LOCK_DIR`, else `/run/lock` where it is
/// writable (shared by every user of the machine), else the temp folder.
pub fn default_lock_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("CATHNAV_LOCK_DIR") {
        return PathBuf::from(d);
    }
    let run = Path::new("/run/lock");
    let writable = std::ffi::CString::new("/run/lock")
        // SAFETY: a valid NUL-terminated path.
        .map(|c| unsafe { libc::access(c.as_ptr(), libc::W_OK) } == 0)
        .unwrap_or(false);
    if writable { run.to_path_buf() } else { std::env::temp_dir() }
}

/// The lock file for a port, e.g. `cathnav-dev-ttyACM0.lock`.
pub fn lock_path(dir: &Path, port: &str) -> PathBuf {
    let name: String = port.trim_start_matches('/').chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '-' }).collect();
    dir.join(format!("cathnav-{name}.lock"))
}

impl RigLock {
    /// Takes the rig on `port`, or says who holds it.
    pub fn acquire(dir: &Path, port: &str) -> Result<RigLock, LockError> {
        let path = lock_path(dir, port);
        let io = |source| LockError::Io { file: path.clone(), source };
        let holder = Holder::me(port);
        match crate::output::take(&path, &holder).map_err(io)? {
            Taken::Mine { held, previous: took_over } => {
                if let Some(h) = &took_over {
                    tracing::warn!("took over a stale rig lock from {h}");
                }
                Ok(RigLock { held, holder, took_over })
            }
            Taken::Theirs(Some(h)) => Err(LockError::Held { port: port.to_string(), holder: Box::new(h) }),
            Taken::Theirs(None) => Err(LockError::HeldUnknown { port: port.to_string(), file: path.clone() }),
        }
    }

    pub fn path(&self) -> &Path {
        &self.held.path
    }
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").map(|s| s.trim().to_string()).ok().filter(|s| !s.is_empty()).unwrap_or_else(|| "this machine".into())
}

/// The controlling terminal: the SSH session's tty, else stdin's.
fn terminal() -> String {
    if let Ok(t) = std::env::var("SSH_TTY") {
        return t;
    }
    // SAFETY: ttyname returns NULL or a pointer to a static NUL-terminated buffer.
    let p = unsafe { libc::ttyname(0) };
    if p.is_null() {
        return "none".into();
    }
    // SAFETY: non-null, NUL-terminated, read before any other ttyname call.
    unsafe { std::ffi::CStr::from_ptr(p) }.to_string_lossy().into_owned()
}

/// `2026-12-13 03:22:16 UTC` from Unix seconds.
pub fn utc(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Civil from days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02} UTC", rem / 3600, rem % 3600 / 60, rem % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_and_told_who() {
        let dir = tempfile::tempdir().unwrap();
        let a = RigLock::acquire(dir.path(), "/dev/ttyACM0").unwrap();
        assert!(a.took_over.is_none());
        let e = RigLock::acquire(dir.path(), "/dev/ttyACM0").unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains(&format!("pid {}", std::process::id())), "{msg}");
        assert!(msg.contains(&a.holder.user), "{msg}");
        // Another port is another rig.
        let _b = RigLock::acquire(dir.path(), "/dev/ttyACM1").unwrap();
        drop(a);
        assert!(RigLock::acquire(dir.path(), "/dev/ttyACM0").is_ok());
    }

    #[test]
    fn a_stale_lock_file_is_taken_over() {
        let dir = tempfile::tempdir().unwrap();
        let path = lock_path(dir.path(), "/dev/pts/9");
        let dead = Holder { user: "ghost".into(), pid: 999_999, host: "h".into(), terminal: "pts/1".into(), since: 0, port: "/dev/pts/9".into() };
        std::fs::write(&path, toml::to_string(&dead).unwrap()).unwrap();
        let l = RigLock::acquire(dir.path(), "/dev/pts/9").unwrap();
        assert_eq!(l.took_over.as_ref().map(|h| h.user.as_str()), Some("ghost"));
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains(&format!("pid = {}", std::process::id())), "{text}");
        drop(l);
        assert!(!path.exists());
    }

    #[test]
    fn utc_formats_dates() {
        assert_eq!(utc(0), "1970-01-01 00:00:00 UTC");
        assert_eq!(utc(1_797_132_136), "2026-12-13 03:22:16 UTC");
    }
}
