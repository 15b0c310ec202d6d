//! Logs go to rolling daily files, never to the screen under the TUI.

use std::path::{Path, PathBuf};

use tracing_appender::non_blocking::WorkerGuard;
use tracing_subscriber::EnvFilter;

/// The folder for log files: `$XDG_STATE_HOME/cathnav/logs` (or
/// `~/.local/state/cathnav/logs`), overridable with `CATHNAV_LOG_DIR`.
pub fn log_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("CATHNAV_LOG_DIR") {
        return PathBuf::from(d);
    }
    dirs::state_dir().or_else(dirs::data_local_dir).unwrap_or_else(std::env::temp_dir).join("cathnav").join("logs")
}

/// Starts logging to `log_dir()/cathnav.log.YYYY-MM-DD`. Keep the guard alive
/// for the life of the program: dropping it flushes the file. Returns None
/// (and logs nowhere) if the folder cannot be made; the console still works.
pub fn init() -> Option<(WorkerGuard, PathBuf)> {
    let dir = log_dir();
    std::fs::create_dir_all(&dir).ok()?;
    let appender = tracing_appender::rolling::Builder::new().rotation(tracing_appender::rolling::Rotation::DAILY).filename_prefix("cathnav.log").max_log_files(14).build(&dir).ok()?;
    let (writer, guard) = tracing_appender::non_blocking(appender);
    let filter = EnvFilter::try_from_env("CATHNAV_LOG").unwrap_or_else(|_| EnvFilter::new("info"));
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(writer).with_ansi(false).try_init().ok()?;
    Some((guard, dir))
}

/// Today's log file in `dir` (the daily file is named by its UTC date, as
/// the appender names it): the file to open, not a pattern.
pub fn todays_file(dir: &Path) -> PathBuf {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let date: String = crate::rig::lock::utc(secs).chars().take(10).collect();
    dir.join(format!("cathnav.log.{date}"))
}
