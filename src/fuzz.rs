//! The file fuzz tier: the recording reader, the checkpoint loader and the
//! config loader fed corrupted inputs (cut, flipped, oversized fields, NaN).
//! Each must give an answer, never a panic or an abort: a clear error, or
//! for recordings the readable part, in order, and nothing that was not
//! written.
//!
//! CI runs each property with a small number of cases (about a minute in
//! all on 2 cores); a longer local run (manual/recordings.md, *Fuzzing*):
//!
//! ```sh
//! CATHNAV_FUZZ_CASES=2000 scripts/test.sh --lib fuzz::
//! ```

use std::path::Path;

use proptest::prelude::*;

use crate::record::ImageFormat;
use crate::record::reader::{EpisodeReader, Item};

/// Cases per property: `CATHNAV_FUZZ_CASES`, else `default`.
fn cases(default: u32) -> u32 {
    std::env::var("CATHNAV_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// One way to damage a file's bytes.
#[derive(Clone, Debug)]
enum Damage {
    /// Cut at this fraction of the length.
    Cut(f64),
    /// XOR these bytes at these fractions of the length.
    Flip(Vec<(f64, u8)>),
    /// Write a huge little-endian u64 at this fraction (a record's length
    /// field, a count).
    Huge(f64, u64),
    /// Repeat a slice (a duplicated block on a bad disk).
    Repeat(f64, f64),
}

fn damage() -> impl Strategy<Value = Damage> {
    prop_oneof![
        (0.0f64..1.0).prop_map(Damage::Cut),
        proptest::collection::vec((0.0f64..1.0, 1u8..=255), 1..8).prop_map(Damage::Flip),
        (0.0f64..1.0, prop_oneof![Just(u64::MAX), Just(1u64 << 40), Just(1u64 << 31), any::<u64>()]).prop_map(|(at, v)| Damage::Huge(at, v)),
        (0.0f64..1.0, 0.0f64..0.2).prop_map(|(a, l)| Damage::Repeat(a, l)),
    ]
}

fn apply(bytes: &[u8], d: &Damage) -> Vec<u8> {
    let at = |f: f64| ((bytes.len() as f64 * f) as usize).min(bytes.len().saturating_sub(1));
    let mut b = bytes.to_vec();
    match d {
        Damage::Cut(f) => b.truncate(at(*f)),
        Damage::Flip(v) => {
            for (f, x) in v {
                let i = at(*f);
                if let Some(c) = b.get_mut(i) {
                    *c ^= x;
                }
            }
        }
        Damage::Huge(f, v) => {
            let i = at(*f);
            for (k, byte) in v.to_le_bytes().iter().enumerate() {
                if let Some(c) = b.get_mut(i + k) {
                    *c = *byte;
                }
            }
        }
        Damage::Repeat(f, l) => {
            let i = at(*f);
            let j = (i + (bytes.len() as f64 * l) as usize).min(bytes.len());
            let piece = b[i..j].to_vec();
            b.splice(i..i, piece);
        }
    }
    b
}

/// A small episode on disk (ticks, PNG frames, events), and its items.
fn episode(dir: &Path) -> (Vec<u8>, Vec<Item>) {
    let p = dir.join("whole.mcap");
    let items = crate::record::tests::write_episode(&p, crate::record::tests::meta(3, "f", 8, 8, ImageFormat::Png), 40, 100_000_000, true);
    (std::fs::read(&p).unwrap_or_default(), items)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(400), failure_persistence: None, .. ProptestConfig::default() })]

    /// A damaged recording reads as a subsequence of what was written (the
    /// readable part, in order; a dropped chunk or message leaves a gap), or
    /// fails with an error that names the file. Never a panic.
    #[test]
    fn a_damaged_recording_keeps_what_is_readable_and_invents_nothing(d in damage()) {
        let dir = tempfile::tempdir().unwrap();
        let (bytes, items) = episode(dir.path());
        prop_assume!(!bytes.is_empty());
        let p = dir.path().join("damaged.mcap");
        std::fs::write(&p, apply(&bytes, &d)).unwrap();
        match EpisodeReader::open(&p) {
            Err(e) => prop_assert!(e.to_string().contains("damaged.mcap"), "{e}"),
            Ok(mut r) => {
                let mut rest = items.iter();
                while let Some(i) = r.next_item() {
                    match i {
                        // Chunks are checked by their CRCs, so a changed
                        // byte never reads as another message; only a
                        // repeated block can hand out a chunk twice.
                        Ok(got) => {
                            let found = rest.by_ref().any(|w| *w == got);
                            prop_assert!(found || matches!(d, Damage::Repeat(..)), "{got:?} was never written, or out of order ({d:?})");
                        }
                        Err(e) => prop_assert!(e.to_string().contains("damaged.mcap"), "{e}"),
                    }
                }
                // The summary and the cheap whole-file check answer too.
                let _ = EpisodeReader::open(&p).and_then(|r| r.summarize());
                let _ = crate::record::reader::check_whole(&p);
            }
        }
    }

    /// A checkpoint with a damaged `policy.toml` (a number replaced by NaN,
    /// 0, a negative or a huge one; a line dropped; the text cut) or damaged
    /// weights loads or is refused with an error naming the file. Never a
    /// panic, never a many-gigabyte allocation.
    #[test]
    fn a_damaged_checkpoint_is_refused_clearly(line in 0usize..400, value in prop_oneof![Just("nan"), Just("inf"), Just("0"), Just("-3"), Just("1e300"), Just("10000000000"), Just("\"x\"")], cut in proptest::option::of(0.0f64..1.0), weights in proptest::option::of(damage())) {
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("ck");
        small_checkpoint(&ck);
        let toml_path = ck.join(crate::policy::checkpoint::TOML_NAME);
        let text = std::fs::read_to_string(&toml_path).unwrap_or_default();
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        if !lines.is_empty() {
            let i = line % lines.len();
            lines[i] = match lines[i].split_once(" = ") {
                Some((k, _)) => format!("{k} = {value}"),
                None if lines[i].trim_start().starts_with(|c: char| c.is_ascii_digit() || c == '-') => format!("    {value},"),
                None => String::new(),
            };
        }
        let mut text = lines.join("\n");
        if let Some(c) = cut {
            let n = ((text.len() as f64) * c) as usize;
            text = text.chars().take(n).collect();
        }
        std::fs::write(&toml_path, text).unwrap();
        if let Some(d) = &weights {
            let w = ck.join(crate::policy::checkpoint::WEIGHTS_NAME);
            let b = std::fs::read(&w).unwrap_or_default();
            std::fs::write(&w, apply(&b, d)).unwrap();
        }
        if let Err(e) = crate::learn::model::Model::load(&ck, tch::Device::Cpu) {
            let e = e.to_string();
            prop_assert!(e.contains("ck/"), "an error that names no file: {e}");
        }
    }

    /// A config file with any line replaced or cut parses or is refused
    /// naming the file. Never a panic.
    #[test]
    fn a_damaged_config_is_refused_naming_the_file(line in 0usize..40, value in prop_oneof![Just("nan"), Just("-1"), Just("1e300"), Just("\"\""), Just("[1, 2"), Just("{ a = 1 }")], cut in 0.0f64..1.0) {
        let text = "theme = \"default\"\nrecordings = \"/tmp/r\"\n[devices]\nrig = \"sim\"\ncamera = \"sim\"\npad = \"auto\"\n[camera]\nprotocol = \"halfblocks\"\nfps = 5.0\nshow = true\n[pad]\ndead_zone = 0.1\n";
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        let i = line % lines.len();
        lines[i] = match lines[i].split_once(" = ") {
            Some((k, _)) => format!("{k} = {value}"),
            None => value.to_string(),
        };
        let text: String = lines.join("\n");
        let text: String = text.chars().take(((text.len() as f64) * (0.5 + cut / 2.0)) as usize).collect();
        let file = Path::new("/home/op/.config/cathnav/config.toml");
        if let Err(e) = crate::config::Config::parse(&text, file) {
            prop_assert!(e.to_string().contains("config.toml"), "{e}");
        }
    }
}

fn small_checkpoint(dir: &Path) {
    use crate::policy::{EncoderConfig, EncoderSource, HeadConfig, Policy};
    tch::manual_seed(1);
    let p = Policy::new("small", HeadConfig { positions: true, ..HeadConfig::small() }, EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY }, tch::Device::Cpu);
    if let Ok(mut p) = p {
        p.toml.position_stats = Some(crate::policy::StateStats { mean: [100.0, 0.0, 0.0], std: [50.0, 10.0, 10.0] });
        p.toml.goal_stats = Some(crate::policy::head::GoalStats { mean: vec![0.0; 32], std: vec![1.0; 32] });
        let _ = p.save(dir);
    }
}
