//! The command line's one exit-code convention (manual/README.md, *Exit codes*):
//!
//! | code | meaning |
//! |---|---|
//! | 0 | success |
//! | 1 | the run itself failed: a goal missed, a device lost, a disk full, libtorch failed |
//! | 2 | bad input: a file, a value or a flag (clap's own errors are 2 too) |
//! | 101 | a panic: a bug in cathnav, never the user's input |
//! | 128 + N | ended by signal N (129 SIGHUP, 130 SIGINT, 131 SIGQUIT, 143 SIGTERM), the rig at rest first |
//!
//! Every library room says which of its errors are bad input; this is the
//! one place that turns them into a code.

use crate::config::ConfigError;
use crate::control::runtime::SessionError;
use crate::learn::LearnError;
use crate::policy::PolicyError;
use crate::record::RecordError;
use crate::sim::SimError;

/// The run itself failed (its input was fine).
pub const FAILED: u8 = 1;
/// Bad input: a file, a value or a flag.
pub const BAD_INPUT: u8 = 2;

/// Bad input found at the command line's edge (a flag, a path of the wrong
/// kind): the message names the value and the fix.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct BadInput(pub String);

/// The run failed in a way it reports itself (a goal not reached): the
/// summary is already printed, the message says what failed.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct RunFailed(pub String);

/// The run was ended by a signal or by its terminal going: the rig was
/// brought to rest and every recording closed first. The exit status is a
/// shell's for the signal (128 + its number).
#[derive(Debug, thiserror::Error)]
#[error("ended by {0}: the rig was brought to rest and any recording closed")]
pub struct Ended(pub crate::control::Ending);

/// Returns early with a `BadInput`, formatted like `anyhow::bail!`.
macro_rules! bad_input {
    ($($t:tt)*) => {
        return Err(anyhow::Error::new($crate::cli::exit::BadInput(format!($($t)*))))
    };
}
pub(crate) use bad_input;

/// Whether anything in the error's chain is the user's input.
pub fn is_bad_input(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.is::<BadInput>()
            || c.downcast_ref::<RecordError>().is_some_and(RecordError::is_bad_input)
            || c.downcast_ref::<LearnError>().is_some_and(LearnError::is_bad_input)
            || c.downcast_ref::<PolicyError>().is_some_and(PolicyError::is_bad_input)
            || c.downcast_ref::<crate::output::OutputError>().is_some_and(crate::output::OutputError::is_bad_input)
            || c.is::<ConfigError>()
            || c.is::<crate::learn::recipe::RecipeError>()
            || c.is::<crate::rig::BadTargets>()
            || c.is::<crate::rig::BadTarget>()
            || c.downcast_ref::<SimError>().is_some_and(SimError::is_bad_input)
            || c.downcast_ref::<SessionError>().is_some_and(|s| match s {
                SessionError::Choice(_) => true,
                // `transparent` errors hide the link's error from the chain.
                SessionError::Rig(crate::control::rigio::RigOpenError::Link(l)) => no_such_port(l),
                _ => false,
            })
            || c.downcast_ref::<crate::rig::link::LinkError>().is_some_and(no_such_port)
    })
}

/// A port path that names nothing is the input's fault; a port that exists
/// and fails is the device's.
fn no_such_port(e: &crate::rig::link::LinkError) -> bool {
    use serialport::ErrorKind;
    matches!(e, crate::rig::link::LinkError::Open { source, .. } if matches!(source.kind, ErrorKind::NoDevice | ErrorKind::Io(std::io::ErrorKind::NotFound)))
}

/// The error as one line: each cause once. Many errors print their source
/// in their own text (`cannot read: No such file or directory (os error
/// 2)`), and `{:#}` would print it again after them.
pub fn message(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for c in e.chain() {
        let text = c.to_string();
        if text.is_empty() || out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

/// The exit code for an error that ended a command.
pub fn code(e: &anyhow::Error) -> u8 {
    if let Some(Ended(how)) = e.chain().find_map(|c| c.downcast_ref::<Ended>()) {
        return how.exit_code();
    }
    if is_bad_input(e) { BAD_INPUT } else { FAILED }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    #[test]
    fn each_cause_is_said_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "No such file or directory (os error 2)");
        let e = anyhow::Error::new(crate::config::ConfigError::Read { file: PathBuf::from("/x/config.toml"), source: io });
        assert_eq!(format!("{e:#}").matches("os error 2").count(), 2, "anyhow repeats it: {e:#}");
        let m = message(&e.context("loading the config"));
        assert_eq!(m, "loading the config: /x/config.toml: cannot read: No such file or directory (os error 2)");
    }

    #[test]
    fn each_room_s_bad_input_is_2_and_the_rest_1() {
        let bad: Vec<anyhow::Error> = vec![
            BadInput("x".into()).into(),
            PolicyError::Config { file: PathBuf::from("p/policy.toml"), reason: "r".into() }.into(),
            PolicyError::UnknownPreset("medium".into()).into(),
            ConfigError::Parse { file: PathBuf::from("c.toml"), message: "m".into() }.into(),
            SimError::BadConfig { field: "fps", value: "0".into(), fix: "f" }.into(),
            SessionError::Choice("rig `usb`".into()).into(),
        ];
        for e in bad {
            assert_eq!(code(&e), BAD_INPUT, "{e}");
            // Context on top keeps the code.
            let e = e.context("loading");
            assert_eq!(code(&e), BAD_INPUT, "{e:#}");
        }
        let failed: Vec<anyhow::Error> = vec![
            anyhow::anyhow!("the loop thread panicked"),
            RunFailed("goal P3 not reached".into()).into(),
            PolicyError::WorkerGone.into(),
            PolicyError::Write { file: PathBuf::from("p/policy.safetensors"), reason: "No space left on device".into() }.into(),
        ];
        for e in failed {
            assert_eq!(code(&e), FAILED, "{e}");
        }
    }
}
