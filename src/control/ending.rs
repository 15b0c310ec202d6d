//! How a process that can move the rig or write a file ends: every
//! terminating signal a terminal or a supervisor sends (INT, TERM, HUP,
//! QUIT) and the console's own endings go through one path. The loop
//! commands zero and stops with the ending as its reason, the stopping tick
//! is recorded, the recording is closed, and the process exits with a status
//! that says what ended it (128 + the signal's number, as a shell would).
//! SIGTSTP suspends, but only after a stop.

use std::fmt;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use serde::{Deserialize, Serialize};

/// What ended (or suspended) a session.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Ending {
    Sigint,
    Sigterm,
    /// The terminal (an SSH link) hung up.
    Sighup,
    Sigquit,
    /// Suspended (Ctrl-Z): the rig is stopped first; the process goes on when continued.
    Sigtstp,
    /// The terminal's input ended without a signal.
    TerminalClosed,
    /// The console's terminal failed (an I/O error drawing or reading).
    ConsoleFailed,
    /// The operator left the console (its quit key).
    OperatorQuit,
}

impl Ending {
    /// The signals that end a process, with what each ends as.
    pub const SIGNALS: [(i32, Ending); 4] = [(libc::SIGINT, Ending::Sigint), (libc::SIGTERM, Ending::Sigterm), (libc::SIGHUP, Ending::Sighup), (libc::SIGQUIT, Ending::Sigquit)];

    /// The signal's number, for a signal.
    pub fn signal(self) -> Option<i32> {
        match self {
            Ending::Sigint => Some(libc::SIGINT),
            Ending::Sigterm => Some(libc::SIGTERM),
            Ending::Sighup => Some(libc::SIGHUP),
            Ending::Sigquit => Some(libc::SIGQUIT),
            Ending::Sigtstp => Some(libc::SIGTSTP),
            Ending::TerminalClosed | Ending::ConsoleFailed | Ending::OperatorQuit => None,
        }
    }

    /// The process's exit status: 128 + the signal (a hang-up of the
    /// terminal is SIGHUP's), 1 for a failure, 0 for the operator's quit.
    pub fn exit_code(self) -> u8 {
        match self {
            Ending::TerminalClosed => (128 + libc::SIGHUP) as u8,
            Ending::ConsoleFailed => 1,
            Ending::OperatorQuit => 0,
            s => s.signal().map_or(1, |n| (128 + n) as u8),
        }
    }

    /// Whether the process ends (SIGTSTP only suspends it).
    pub fn ends(self) -> bool {
        self != Ending::Sigtstp
    }

    /// In the operator's words, naming the signal.
    pub fn describe(self) -> &'static str {
        match self {
            Ending::Sigint => "SIGINT (interrupted)",
            Ending::Sigterm => "SIGTERM (told to end)",
            Ending::Sighup => "SIGHUP (the terminal hung up)",
            Ending::Sigquit => "SIGQUIT (quit at once)",
            Ending::Sigtstp => "SIGTSTP (suspended)",
            Ending::TerminalClosed => "the terminal closed",
            Ending::ConsoleFailed => "the console's terminal failed",
            Ending::OperatorQuit => "the operator left the console",
        }
    }
}

impl fmt::Display for Ending {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.describe())
    }
}

/// The process's terminating signals, caught: installed once by every
/// command that can move the rig or write a file, read between ticks.
#[derive(Clone)]
pub struct Signals {
    /// The first ending signal's number (0: none yet). The first one wins:
    /// a second signal does not rename why the run ended.
    ending: Arc<AtomicUsize>,
    suspend: Arc<AtomicBool>,
}

impl Signals {
    /// Catches INT, TERM, HUP, QUIT and TSTP (so none of them ends or stops
    /// the process behind the loop's back).
    pub fn install() -> std::io::Result<Self> {
        let s = Self { ending: Arc::new(AtomicUsize::new(0)), suspend: Arc::new(AtomicBool::new(false)) };
        for (n, _) in Ending::SIGNALS {
            let ending = s.ending.clone();
            // SAFETY: the action only does an atomic compare-exchange, which is async-signal-safe.
            unsafe {
                signal_hook::low_level::register(n, move || {
                    let _ = ending.compare_exchange(0, n as usize, Ordering::SeqCst, Ordering::SeqCst);
                })?;
            }
        }
        signal_hook::flag::register(libc::SIGTSTP, s.suspend.clone())?;
        Ok(s)
    }

    /// The ending signal that came, if one did (it stays: asking again says the same).
    pub fn ending(&self) -> Option<Ending> {
        let n = self.ending.load(Ordering::SeqCst) as i32;
        Ending::SIGNALS.iter().find(|(s, _)| *s == n).map(|(_, e)| *e)
    }

    /// A SIGTSTP came since the last call.
    pub fn take_suspend(&self) -> bool {
        self.suspend.swap(false, Ordering::SeqCst)
    }

    /// An ending, or else a suspension, that came (the ending first).
    pub fn take(&self) -> Option<Ending> {
        self.ending().or_else(|| self.take_suspend().then_some(Ending::Sigtstp))
    }
}

/// Suspends the process as SIGTSTP's default would (after the caller has
/// stopped the rig and given the terminal back); returns once continued.
pub fn suspend_now() {
    let _ = signal_hook::low_level::emulate_default_handler(libc::SIGTSTP);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_signal_exits_as_a_shell_says_and_is_named() {
        assert_eq!(Ending::Sigint.exit_code(), 130);
        assert_eq!(Ending::Sighup.exit_code(), 129);
        assert_eq!(Ending::Sigterm.exit_code(), 143);
        assert_eq!(Ending::Sigquit.exit_code(), 131);
        assert_eq!(Ending::TerminalClosed.exit_code(), 129);
        assert_eq!(Ending::OperatorQuit.exit_code(), 0);
        for (_, e) in Ending::SIGNALS {
            assert!(e.describe().starts_with("SIG"), "{e:?}");
            assert!(e.ends());
        }
        assert!(!Ending::Sigtstp.ends());
    }

    #[test]
    fn a_caught_signal_is_read_and_the_first_one_wins() {
        let s = Signals::install().unwrap();
        assert_eq!(s.take(), None);
        signal_hook::low_level::raise(libc::SIGTSTP).unwrap();
        assert_eq!(s.take(), Some(Ending::Sigtstp), "caught, not suspended");
        assert_eq!(s.take(), None, "a suspension is taken once");
        signal_hook::low_level::raise(libc::SIGQUIT).unwrap();
        signal_hook::low_level::raise(libc::SIGHUP).unwrap();
        assert_eq!(s.ending(), Some(Ending::Sigquit));
        assert_eq!(s.take(), Some(Ending::Sigquit), "an ending stays");
    }
}
