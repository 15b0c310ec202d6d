//! End-to-end: the binary records the simulated rig, is killed, inspects,
//! splits and exports.

#![allow(clippy::unwrap_used)] // tests: a panic is the failure

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use cathnav::record::reader::EpisodeReader;

fn cathnav() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cathnav"));
    c.env_remove("LD_LIBRARY_PATH");
    c
}

/// A small, quick camera (the episodes are as long as the paper's).
fn small_config(dir: &Path) -> PathBuf {
    let p = dir.join("sim.toml");
    std::fs::write(&p, "[camera]\nwidth = 48\nheight = 48\n").unwrap();
    p
}

fn run_ok(args: &[&str]) -> String {
    let out = cathnav().args(args).output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "cathnav {args:?} failed:\n{text}");
    text
}

#[test]
fn generate_inspect_split_and_export() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small_config(dir.path());
    let data = dir.path().join("sim");
    let cfg_s = cfg.to_str().unwrap();
    let data_s = data.to_str().unwrap();
    let text = run_ok(&["sim", "generate", "--episodes", "1", "--seed", "3", "--targets", "P1,P5,P6", "--out", data_s, "--sim-config", cfg_s]);
    assert!(text.contains("wrote 3 episodes"), "{text}");
    let one = data.join("P5-ep000.mcap");
    assert!(one.exists());
    // Same seed, same file, byte for byte.
    let again = dir.path().join("again");
    run_ok(&["sim", "generate", "--episodes", "1", "--seed", "3", "--targets", "P5", "--out", again.to_str().unwrap(), "--sim-config", cfg_s]);
    assert_eq!(std::fs::read(&one).unwrap(), std::fs::read(again.join("P5-ep000.mcap")).unwrap());
    // Existing episodes are kept on a second run.
    let text = run_ok(&["sim", "generate", "--episodes", "1", "--seed", "3", "--targets", "P1,P5,P6", "--out", data_s, "--sim-config", cfg_s]);
    assert!(text.contains("3 already there kept"), "{text}");

    let text = run_ok(&["inspect", one.to_str().unwrap()]);
    for want in ["whole", "scenario P5", "/camera/top", "foxglove.CompressedImage", "/ticks", "cathnav.TickRecord", "/events", "48x48 jpeg"] {
        assert!(text.contains(want), "{want} missing:\n{text}");
    }

    // Only P1, P5, P6: the scenario splits are all there, the episode ones are not.
    let out = cathnav().args(["inspect", "--splits", data_s]).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stdout));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no episode for the episode val split"), "{err}");

    let lr = dir.path().join("lerobot");
    let text = run_ok(&["export", "lerobot", "--out", lr.to_str().unwrap(), data_s]);
    assert!(text.contains("3 episodes"), "{text}");
    let info: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(lr.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(info["total_episodes"], 3);
    assert_eq!(info["total_tasks"], 3);
}

#[test]
fn splits_table_of_a_full_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("sim.toml");
    // Tiny frames and short episodes: this is about the table, not the pictures.
    std::fs::write(&cfg, "episode_timeout_s = 2.0\n[camera]\nwidth = 16\nheight = 16\n").unwrap();
    let data = dir.path().join("d");
    run_ok(&["sim", "generate", "--episodes", "5", "--out", data.to_str().unwrap(), "--sim-config", cfg.to_str().unwrap()]);
    let text = run_ok(&["inspect", "--splits", data.to_str().unwrap()]);
    assert!(text.contains("(45 episodes)"), "{text}");
    for want in ["Type", "Frames", "Eps", "Points", "Var", "Mean", "Std", "Min", "Max", "P1-P4, P7", "P6, P8, P9", "P1-P9", "rotation"] {
        assert!(text.contains(want), "{want} missing:\n{text}");
    }
    let scen_train = text.lines().find(|l| l.starts_with("Scenario") && l.contains("P1-P4, P7")).unwrap();
    assert!(scen_train.split_whitespace().nth(2) == Some("25"), "{scen_train}");
    let ep_train = text.lines().find(|l| l.starts_with("Episode")).unwrap();
    assert!(ep_train.split_whitespace().nth(2) == Some("27"), "{ep_train}");
}

#[test]
fn bad_recordings_exit_with_code_two() {
    let dir = tempfile::tempdir().unwrap();
    let foreign = dir.path().join("holiday.mcap");
    std::fs::write(&foreign, b"GIF89a this is no recording").unwrap();
    let out = cathnav().args(["inspect", foreign.to_str().unwrap()]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("holiday.mcap") && err.contains("not an MCAP recording"), "{err}");
    let out = cathnav().args(["inspect", dir.path().join("missing.mcap").to_str().unwrap()]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let out = cathnav().args(["export", "lerobot", "--out", dir.path().join("x").to_str().unwrap(), foreign.to_str().unwrap()]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
}

/// The recorder is SIGKILLed at random moments: every closed episode reads
/// whole, the open one recovers and loses at most about a second of ticks.
#[test]
fn killed_recordings_lose_at_most_a_second() {
    let kills: u64 = std::env::var("CATHNAV_KILLS").ok().and_then(|v| v.parse().ok()).unwrap_or(20);
    let dir = tempfile::tempdir().unwrap();
    let cfg = small_config(dir.path());
    let fps = 30u64;
    let mut rng: u64 = 0x2545_f491_4f6c_dd1d;
    let mut recovered_opens = 0;
    let (mut closed_checked, mut max_lost) = (0u64, 0u64);
    for k in 0..kills {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        let out = dir.path().join(format!("run{k}"));
        let mut child = cathnav()
            .args(["sim", "generate", "--episodes", "3", "--targets", "P2", "--seed", &k.to_string(), "--log-ticks"])
            .args(["--out", out.to_str().unwrap(), "--sim-config", cfg.to_str().unwrap()])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        // Kill after a random number of written ticks (so the moment is
        // random in the episode, whatever the machine's speed).
        let kill_after = 20 + rng % 1500;
        let (tx, rx) = std::sync::mpsc::channel::<String>();
        let reader = std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let mut last_tick: Option<(String, u64)> = None;
        let mut n = 0u64;
        let deadline = Instant::now() + Duration::from_secs(60);
        while let Ok(line) = rx.recv_timeout(Duration::from_secs(30)) {
            if let Some(rest) = line.strip_prefix("tick ") {
                let mut it = rest.split(' ');
                let (id, t) = (it.next().unwrap().to_string(), it.next().unwrap().parse::<u64>().unwrap());
                last_tick = Some((id, t));
                n += 1;
                if n >= kill_after {
                    break;
                }
            }
            if Instant::now() > deadline {
                break;
            }
        }
        let _ = child.kill(); // SIGKILL
        let _ = child.wait();
        drop(rx);
        let _ = reader.join();

        for entry in std::fs::read_dir(&out).unwrap() {
            let p = entry.unwrap().path();
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            if name.ends_with(".mcap") {
                let s = EpisodeReader::open(&p).unwrap().summarize().unwrap();
                assert!(!s.recovered, "closed episode {name} is not whole (kill {k})");
                assert!(s.ticks > 0);
                closed_checked += 1;
            } else if name.ends_with(".mcap.partial") {
                let id = name.trim_end_matches(".mcap.partial");
                let written = match &last_tick {
                    Some((lid, t)) if lid == id => *t,
                    _ => continue, // killed before its first tick was reported
                };
                match EpisodeReader::open(&p) {
                    Ok(r) => {
                        let s = r.summarize().unwrap();
                        // A whole .partial: the kill landed after the footer
                        // was written and before the rename. Nothing is lost.
                        if s.recovered {
                            recovered_opens += 1;
                        }
                        let have = if s.ticks == 0 { 0 } else { s.ticks - 1 };
                        assert!(written <= have + fps + 1, "kill {k}: {name} lost ticks {have}..{written}, more than a second");
                        max_lost = max_lost.max(written.saturating_sub(have));
                    }
                    Err(e) => {
                        // Only the very start may be unreadable, less than a second in.
                        assert!(written <= fps + 1, "kill {k}: {name} unreadable after {written} ticks: {e}");
                    }
                }
            }
        }
    }
    eprintln!("{kills} kills: {closed_checked} closed episodes read whole, {recovered_opens} open ones recovered, at most {max_lost} ticks ({:.2} s) lost", max_lost as f64 / fps as f64);
    assert!(recovered_opens > 0, "no kill landed inside an episode");
}

/// Python's `mcap` reader (PyPI) finds our channels, schemas and counts.
/// Needs a Python with `mcap` and `zstandard`: `.venv/bin/python` (the
/// set-up script installs them) or $CATHNAV_PYTHON.
#[test]
fn python_mcap_reads_our_files() {
    let py = std::env::var("CATHNAV_PYTHON").map(PathBuf::from).unwrap_or_else(|_| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python"));
    let has = Command::new(&py).args(["-c", "import mcap, zstandard"]).output().is_ok_and(|o| o.status.success());
    if !has {
        eprintln!("SKIPPED: no Python with the mcap package at {} (run scripts/setup.sh or set CATHNAV_PYTHON)", py.display());
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let cfg = small_config(dir.path());
    let data = dir.path().join("d");
    run_ok(&["sim", "generate", "--episodes", "1", "--targets", "P3", "--out", data.to_str().unwrap(), "--sim-config", cfg.to_str().unwrap()]);
    let file = data.join("P3-ep000.mcap");
    let s = EpisodeReader::open(&file).unwrap().summarize().unwrap();
    let script = r#"
import sys, json
from mcap.reader import make_reader
with open(sys.argv[1], "rb") as f:
    r = make_reader(f)
    summary = r.get_summary()
    chans = {c.topic: (summary.schemas[c.schema_id].name, c.message_encoding) for c in summary.channels.values()}
    counts = {}
    for schema, channel, message in r.iter_messages():
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
    meta = {m.name: m.metadata for m in r.iter_metadata()}
    print(json.dumps({"channels": chans, "counts": counts, "meta": meta}))
"#;
    let out = Command::new(&py).args(["-c", script, file.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["channels"]["/camera/top"][0], "foxglove.CompressedImage");
    assert_eq!(v["channels"]["/ticks"][0], "cathnav.TickRecord");
    assert_eq!(v["channels"]["/events"][1], "json");
    assert_eq!(v["counts"]["/camera/top"], s.frames);
    assert_eq!(v["counts"]["/ticks"], s.ticks);
    assert_eq!(v["counts"]["/events"], s.events);
    assert_eq!(v["meta"]["cathnav.episode"]["scenario"], "P3");
}

/// Issue 43, item 9: export by the operator's mark, and the mark in the
/// exported episodes table.
#[test]
fn export_by_mark_keeps_only_the_marked_episodes_and_says_each_ones_mark() {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    let dir = tempfile::tempdir().unwrap();
    let cfg = small_config(dir.path());
    let data = dir.path().join("data");
    run_ok(&["sim", "generate", "--sim-config", cfg.to_str().unwrap(), "--episodes", "1", "--targets", "P1,P2", "--out", data.to_str().unwrap()]);
    cathnav::record::mark_outcome(&data.join("P2-ep000.mcap"), cathnav::record::EpisodeOutcome::Succeeded).unwrap();
    let out = dir.path().join("good");
    let text = run_ok(&["export", "lerobot", "--outcome", "succeeded", "--out", out.to_str().unwrap(), data.to_str().unwrap()]);
    assert!(text.contains("1 of 2 episodes") && text.contains("(1 episodes"), "{text}");
    let e = SerializedFileReader::new(std::fs::File::open(out.join("meta/episodes/chunk-000/file-000.parquet")).unwrap()).unwrap();
    let rows: Vec<String> = e.get_row_iter(None).unwrap().map(|r| r.unwrap().to_string()).collect();
    assert_eq!(rows.len(), 1);
    assert!(rows[0].contains("outcome: \"succeeded\""), "{rows:?}");
    // None marked so: refused, with the counts, nothing written.
    let none = dir.path().join("none");
    let o = cathnav().args(["export", "lerobot", "--outcome", "failed", "--out", none.to_str().unwrap(), data.to_str().unwrap()]).output().unwrap();
    let text = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{text}");
    assert!(text.contains("1 succeeded, 0 failed, 1 unmarked"), "{text}");
    assert!(!none.join("meta").exists());
}
