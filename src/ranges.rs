//! Every number cathnav reads, in range (issue 43, class 7): one table for
//! the command line's numeric flags and one for the config files' numeric
//! keys. The command line takes each flag's parser from `FLAGS` (`apply`,
//! run on the whole command tree before parsing) and shows the range in
//! `--help`; the config files check their keys against `CONFIG`. The error
//! names the value and the range. A test walks every numeric flag of every
//! command and feeds it NaN, infinities, 0, negatives and 2^64.

use std::any::TypeId;

/// The values a number may take.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Range {
    /// A whole number from `lo` to `hi`, both included.
    Whole { lo: i128, hi: i128 },
    /// A finite real number; `above` and `below` say whether the bound
    /// itself is left out. An infinite `hi` is no upper bound.
    Real { lo: f64, above: bool, hi: f64, below: bool },
}

use Range::{Real, Whole};

const fn whole(lo: i128, hi: i128) -> Range {
    Whole { lo, hi }
}
/// `lo <= x <= hi`.
const fn from_to(lo: f64, hi: f64) -> Range {
    Real { lo, above: false, hi, below: false }
}
/// `lo < x <= hi`.
const fn above_to(lo: f64, hi: f64) -> Range {
    Real { lo, above: true, hi, below: false }
}
const COUNT: Range = whole(1, u32::MAX as i128);
const SEED: Range = whole(0, u64::MAX as i128);
const SECONDS: Range = above_to(0.0, 86_400.0);
const THREADS: Range = whole(1, 256);
const PIXELS: Range = whole(16, 4096);
const WEIGHT: Range = from_to(0.0, 1000.0);

/// A number in words: `1e-8`, `1000`, `18446744073709551615`.
/// Six significant digits at most: a bound kept as an f32 (0.9) reads as written.
fn num(v: f64) -> String {
    if v != 0.0 && (v.abs() < 1e-3 || v.abs() >= 1e7) {
        return format!("{v:e}");
    }
    let s = format!("{v:.6}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s.is_empty() || s == "-" { "0".into() } else { s.to_string() }
}

impl Range {
    /// The range in words, for `--help` and errors: "a whole number from 1
    /// to 256", "a number above 0, at most 1".
    pub fn words(&self) -> String {
        match *self {
            Whole { lo, hi } => format!("a whole number from {lo} to {hi}"),
            Real { lo, above, hi, below } => {
                let from = if above { format!("above {}", num(lo)) } else { format!("from {}", num(lo)) };
                if hi.is_infinite() {
                    format!("a number {from}")
                } else if below {
                    format!("a number {from}, below {}", num(hi))
                } else if above {
                    format!("a number {from}, at most {}", num(hi))
                } else {
                    format!("a number {from} to {}", num(hi))
                }
            }
        }
    }

    /// Whether `v` is in range (a NaN never is).
    pub fn holds(&self, v: f64) -> bool {
        match *self {
            Whole { lo, hi } => v.is_finite() && v.fract() == 0.0 && v >= lo as f64 && v <= hi as f64,
            Real { lo, above, hi, below } => v.is_finite() && (if above { v > lo } else { v >= lo }) && (if below { v < hi } else { v <= hi }),
        }
    }

    /// Reads a whole number in range.
    pub fn parse_whole(&self, s: &str) -> Result<i128, String> {
        let Whole { lo, hi } = *self else { return Err(format!("`{s}`: this value takes {}", self.words())) };
        match s.trim().parse::<i128>() {
            Ok(v) if (lo..=hi).contains(&v) => Ok(v),
            _ => Err(format!("`{s}` is out of range: give {}", self.words())),
        }
    }

    /// Reads a real number in range.
    pub fn parse_real(&self, s: &str) -> Result<f64, String> {
        match s.trim().parse::<f64>() {
            Ok(v) if self.holds(v) => Ok(v),
            _ => Err(format!("`{s}` is out of range: give {}", self.words())),
        }
    }
}

/// The command line's numeric flags, by long name; `"COMMAND flag"` is that
/// flag of one (sub)command only, where the same name means another thing.
pub const FLAGS: &[(&str, Range)] = &[
    // Counts of things.
    ("episodes", COUNT),
    ("runs", COUNT),
    ("epochs", COUNT),
    ("batch", whole(1, 65_536)),
    ("batches", COUNT),
    ("patience", COUNT),
    ("stride", COUNT),
    ("window-stride", COUNT),
    ("val-stride", COUNT),
    ("stop-after", COUNT),
    ("frames", COUNT),
    ("every", COUNT),
    ("steps", COUNT),
    ("plain-steps", COUNT),
    ("iterations", COUNT),
    ("count", whole(1, 64)),
    ("frame-step", whole(1, 60)),
    ("horizon", whole(1, 60)),
    ("cache-step", whole(1, 60)),
    ("replan-every", whole(1, 64)),
    ("history-hold", whole(0, 1000)),
    ("depth-waves", whole(0, 12)),
    ("mlp", whole(1, 4096)),
    ("size", whole(16, 256)),
    ("channels", whole(4, 128)),
    ("shift", whole(0, 16)),
    ("patch-weight", WEIGHT),
    ("threads", THREADS),
    // Which one.
    ("seed", SEED),
    ("init-policy seed", whole(i64::MIN as i128, i64::MAX as i128)),
    ("anatomy", whole(0, u32::MAX as i128)),
    ("from", whole(0, u32::MAX as i128)),
    // Sizes and rates.
    ("width", PIXELS),
    ("height", PIXELS),
    ("jpeg-quality", whole(1, 100)),
    ("status-ms", whole(1, 20)),
    ("watchdog-ms", whole(10, 2000)),
    ("ms", whole(1, 10_000)),
    ("n", COUNT),
    ("translation", from_to(-1.0, 1.0)),
    ("fps", from_to(1.0, 240.0)),
    ("camera-fps", from_to(0.5, 60.0)),
    ("window-fps", from_to(0.1, 240.0)),
    ("plan-hz", above_to(0.0, 240.0)),
    ("speed", from_to(0.1, 10.0)),
    // Times.
    ("seconds", SECONDS),
    ("timeout-s", SECONDS),
    ("takeover-after", SECONDS),
    ("takeover-lead", from_to(0.0, 60.0)),
    // Learning.
    ("lr", above_to(0.0, 1.0)),
    ("new-lr", above_to(0.0, 1.0)),
    ("history-noise", from_to(0.0, 10.0)),
    ("goal-noise", from_to(0.0, 10.0)),
    ("first-weight", WEIGHT),
    ("takeover-weight", WEIGHT),
    ("bifurcation-weight", WEIGHT),
    ("translation-gain", above_to(0.0, 10.0)),
    ("ensemble", from_to(-10.0, 10.0)),
];

/// The config files' numeric keys: the simulator's (`--sim-config`) and the
/// console's (`config.toml`, prefixed `console.`).
pub const CONFIG: &[(&str, Range)] = &[
    ("fps", from_to(1.0, 240.0)),
    ("camera.width", PIXELS),
    ("camera.height", PIXELS),
    ("camera.noise", from_to(0.0, 64.0)),
    ("camera.lighting", from_to(0.0, 1.0)),
    // The phantom's field is about 100 mm across: a larger shake is a blank frame.
    ("camera.jitter_mm", from_to(0.0, 20.0)),
    ("camera.jitter_deg", from_to(0.0, 45.0)),
    ("camera.jitter_scale", from_to(0.0, 0.5)),
    ("camera.colour_jitter", from_to(0.0, 1.0)),
    ("speeds.translation_mm_s", above_to(0.0, 1000.0)),
    ("speeds.rotation_deg_s", above_to(0.0, 3600.0)),
    ("speeds.knob_deg_s", above_to(0.0, 3600.0)),
    ("catheter.diameter_mm", Real { lo: 0.0, above: true, hi: 8.0, below: true }),
    ("catheter.bend_length_mm", above_to(0.0, 200.0)),
    ("catheter.max_bend_deg", from_to(1.0, 180.0)),
    ("catheter.contact_slowdown", from_to(0.0, 1.0)),
    // Larger than a vessel's width, every target would be "reached" at the entry.
    ("reach_radius_mm", above_to(0.0, 20.0)),
    ("episode_timeout_s", SECONDS),
    ("console.camera.fps", from_to(0.5, 60.0)),
    // Compared as the f32 it is read as: 0.9 itself is refused.
    ("console.pad.dead_zone", Real { lo: 0.0, above: false, hi: crate::devices::pad::MAX_DEAD_ZONE as f64, below: true }),
];

/// A config key's range.
pub fn config(key: &str) -> Range {
    CONFIG.iter().find(|(k, _)| *k == key).map(|(_, r)| *r).unwrap_or(Real { lo: f64::MIN, above: false, hi: f64::MAX, below: false })
}

/// A flag's range: the command's own entry first, then the flag's.
pub fn flag(command: &str, long: &str) -> Option<Range> {
    let own = format!("{command} {long}");
    FLAGS.iter().find(|(k, _)| *k == own).or_else(|| FLAGS.iter().find(|(k, _)| *k == long)).map(|(_, r)| *r)
}

/// Whether a flag's value is a number (by the type its parser gives).
pub fn is_numeric(arg: &clap::Arg) -> bool {
    let t = arg.get_value_parser().type_id();
    [TypeId::of::<f64>(), TypeId::of::<f32>(), TypeId::of::<u64>(), TypeId::of::<usize>(), TypeId::of::<u32>(), TypeId::of::<u16>(), TypeId::of::<u8>(), TypeId::of::<i32>(), TypeId::of::<i64>()].iter().any(|id| t == *id)
}

/// The parser for a numeric flag of `range`, giving the type the flag's own
/// parser gives; None for a type that is not a number.
fn parser(arg: &clap::Arg, range: Range) -> Option<clap::builder::ValueParser> {
    use clap::builder::ValueParser;
    let t = arg.get_value_parser().type_id();
    macro_rules! whole_as {
        ($($ty:ty),*) => {$(
            if t == TypeId::of::<$ty>() {
                return Some(ValueParser::new(move |s: &str| range.parse_whole(s).and_then(|v| <$ty>::try_from(v).map_err(|_| format!("`{s}` is out of range: give {}", range.words())))));
            }
        )*};
    }
    whole_as!(u64, usize, u32, u16, u8, i32, i64);
    if t == TypeId::of::<f64>() {
        return Some(ValueParser::new(move |s: &str| range.parse_real(s)));
    }
    if t == TypeId::of::<f32>() {
        return Some(ValueParser::new(move |s: &str| range.parse_real(s).map(|v| v as f32)));
    }
    None
}

/// Gives every numeric flag of `cmd` and its subcommands its range from
/// `FLAGS`: the parser, and the range at the end of its `--help` line. Every
/// numeric flag has an entry (a test says so); one without keeps its own parser.
pub fn apply(cmd: clap::Command) -> clap::Command {
    let name = cmd.get_name().to_string();
    let cmd = cmd.mut_args(|arg| {
        let Some(long) = arg.get_long().map(str::to_string) else { return arg };
        let Some(range) = flag(&name, &long) else { return arg };
        let Some(p) = parser(&arg, range) else { return arg };
        let help = arg.get_help().map(|h| h.to_string()).unwrap_or_default();
        let with = |h: String| format!("{}{}[{}]", h.trim_end(), if h.is_empty() { "" } else { " " }, range.words());
        let long_help = arg.get_long_help().map(|h| with(h.to_string()));
        // Negative numbers reach the parser, which names the range, rather
        // than being taken for an unknown flag.
        let arg = arg.value_parser(p).help(with(help)).allow_negative_numbers(true);
        match long_help {
            Some(h) => arg.long_help(h),
            None => arg,
        }
    });
    cmd.mut_subcommands(apply)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_read_in_words_and_refuse_what_they_leave_out() {
        assert_eq!(above_to(0.0, 1.0).words(), "a number above 0, at most 1");
        assert_eq!(COUNT.words(), "a whole number from 1 to 4294967295");
        for bad in ["NaN", "inf", "-inf", "0", "-1", "1.5", "18446744073709551616", "", "x"] {
            assert!(COUNT.parse_whole(bad).is_err(), "{bad}");
        }
        assert_eq!(SEED.parse_whole("18446744073709551615"), Ok(u64::MAX as i128));
        for bad in ["NaN", "inf", "-inf", "0", "-1e-9", "2", "1e400"] {
            let e = above_to(0.0, 1.0).parse_real(bad).unwrap_err();
            assert!(e.contains("above 0, at most 1"), "{e}");
        }
        assert_eq!(above_to(0.0, 1.0).parse_real("5e-4"), Ok(5e-4));
        assert!(!config("reach_radius_mm").holds(1e9));
        assert!(!config("camera.jitter_mm").holds(1e6));
    }

    /// The sweep's config cases: a radius that "reaches" every target at
    /// the entry, a shake that blanks every frame, a rate that is no number.
    #[test]
    fn simulator_keys_out_of_range_are_refused_by_name_with_their_range() {
        let dir = tempfile::tempdir().unwrap();
        for (text, key) in [("reach_radius_mm = 1e9", "reach_radius_mm"), ("[camera]\njitter_mm = 1e6", "camera.jitter_mm"), ("fps = nan", "fps"), ("[speeds]\nknob_deg_s = inf", "speeds.knob_deg_s")] {
            let p = dir.path().join("sim.toml");
            std::fs::write(&p, text).unwrap();
            let e = crate::sim::SimConfig::load(&p).unwrap_err();
            assert!(e.is_bad_input());
            let e = e.to_string();
            assert!(e.contains(key) && e.contains(&config(key).words()), "{text}: {e}");
        }
        assert!(crate::sim::SimConfig::default().validate().is_ok());
    }
}
