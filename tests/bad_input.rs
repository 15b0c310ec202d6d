//! The bad-input sweep (manual/modes-and-faults.md, *Bad input*), end to
//! end against the binary: each case gets one clear message that names the
//! file or value, exit code 2 (1 where the run itself failed), no panic
//! (101), no hang, and nothing overwritten.

#![allow(clippy::unwrap_used)] // tests: a panic is the failure

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn cathnav() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cathnav"));
    c.env_remove("LD_LIBRARY_PATH").env("XDG_CONFIG_HOME", "/nonexistent-cathnav-config");
    c
}

/// Runs to the end, killed after `limit` (a hang is a failure of its own).
fn run_within(args: &[&str], limit: Duration) -> (i32, String) {
    let mut child = cathnav().args(args).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let t0 = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let o = child.wait_with_output().unwrap();
            panic!("{args:?} still running after {limit:?}: {}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let o: Output = child.wait_with_output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    (o.status.code().unwrap_or(-1), text)
}

fn run(args: &[&str]) -> (i32, String) {
    run_within(args, Duration::from_secs(120))
}

/// Exit 2, no panic, and the message holds every one of `words`.
fn refused(args: &[&str], words: &[&str]) {
    let (code, text) = run(args);
    assert_eq!(code, 2, "{args:?}: exit {code}: {text}");
    assert!(!text.contains("panicked") && !text.contains("RUST_BACKTRACE"), "{args:?}: {text}");
    assert!(text.matches("(os error").count() <= 1, "{args:?}: an OS error said twice: {text}");
    for w in words {
        assert!(text.contains(w), "{args:?}: no `{w}` in: {text}");
    }
}

/// An untrained small checkpoint in `dir/name`.
fn checkpoint(dir: &Path, name: &str) -> PathBuf {
    let ck = dir.join(name);
    let (code, text) = run(&["init-policy", "--preset", "small", "--out", ck.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
    ck
}

fn edit_toml(ck: &Path, from: &str, to: &str) {
    let f = ck.join("policy.toml");
    let t = std::fs::read_to_string(&f).unwrap();
    assert!(t.contains(from), "no `{from}` in {t}");
    std::fs::write(&f, t.replacen(from, to, 1)).unwrap();
}

#[test]
fn checkpoint_dimensions_are_bounded_before_anything_is_allocated() {
    let dir = tempfile::tempdir().unwrap();
    for (from, to, key) in
        [("seq_len = 8", "seq_len = 10000000000", "seq_len"), ("ffn = 64", "ffn = 10000000000", "ffn"), ("layers = 2", "layers = 100000", "layers"), ("dim = 32", "dim = 30", "heads"), ("[head]\n", "[head]\nhorizon = 10000000000\n", "horizon")]
    {
        let ck = checkpoint(dir.path(), key);
        edit_toml(&ck, from, to);
        let t0 = Instant::now();
        refused(&["inspect", ck.to_str().unwrap()], &["policy.toml", key]);
        assert!(t0.elapsed() < Duration::from_secs(60), "{key}: {:?}", t0.elapsed());
    }
    // horizon = 0 names the horizon, not the head counts.
    let ck = checkpoint(dir.path(), "h0");
    edit_toml(&ck, "[head]\n", "[head]\nhorizon = 0\n");
    refused(&["inspect", ck.to_str().unwrap()], &["horizon = 0", "from 1 to 60"]);
    // ...and in `trial`, the same file is the same exit code.
    refused(&["trial", "--checkpoint", ck.to_str().unwrap(), "--runs", "1"], &["horizon = 0"]);
}

#[test]
fn checkpoint_numbers_and_keys_are_checked_at_load() {
    let dir = tempfile::tempdir().unwrap();
    for (name, from, to, words) in [
        ("unknown", "format = 1\n", "format = 1\nsmoothing = 3\n", vec!["unknown field `smoothing`"]),
        ("fps0", "fps = 30.0", "fps = 0.0", vec!["fps = 0", "1 to 240"]),
        ("fpsbig", "fps = 30.0", "fps = 1e300", vec!["fps = 1e300"]),
        ("stdzero", "std = [\n    1.0,", "std = [\n    0.0,", vec!["[stats] std[0] = 0"]),
        ("meannan", "mean = [\n    0.0,", "mean = [\n    nan,", vec!["[stats] mean[0] = NaN"]),
        ("nostd", "std = [\n    1.0,\n    1.0,\n    1.0,\n]", "", vec!["missing field `std`", "[stats]"]),
        ("headkey", "[head]\n", "[head]\nwidth = 3\n", vec!["unknown field `width`"]),
    ] {
        let ck = checkpoint(dir.path(), name);
        edit_toml(&ck, from, to);
        let mut w = vec!["policy.toml"];
        w.extend(words);
        refused(&["inspect", ck.to_str().unwrap()], &w);
    }
}

#[test]
fn a_plan_rate_is_checked_at_load_and_inspect_says_how_often_a_policy_plans() {
    let dir = tempfile::tempdir().unwrap();
    let ck = checkpoint(dir.path(), "plans");
    let (code, text) = run(&["inspect", ck.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("runtime: plans as often as its step allows in real time"), "{text}");
    let f = ck.join("policy.toml");
    let toml = std::fs::read_to_string(&f).unwrap();
    assert!(!toml.contains("[runtime]"), "{toml}");
    std::fs::write(&f, format!("{toml}\n[runtime]\nplan_hz = 0.0\n")).unwrap();
    refused(&["inspect", ck.to_str().unwrap()], &["policy.toml", "plan_hz = 0", "plans a second"]);
    std::fs::write(&f, format!("{toml}\n[runtime]\nplan_hz = 30.0\n")).unwrap();
    let (code, text) = run(&["inspect", ck.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("runtime: plans 30 a second ([runtime] plan_hz)"), "{text}");
    // A rate whose plans do not fall on whole ticks, for this window at 30 fps.
    refused(&["trial", "--checkpoint", ck.to_str().unwrap(), "--runs", "1", "--plan-hz", "7"], &["--plan-hz 7", "plans a second must be one of 30"]);
}

#[test]
fn a_checkpoint_trained_with_frame_statistics_refuses_to_load_without_them() {
    let dir = tempfile::tempdir().unwrap();
    let ck = checkpoint(dir.path(), "ck");
    edit_toml(&ck, "format = 1\n", "format = 1\nframe_stats = true\n");
    refused(&["inspect", ck.to_str().unwrap()], &["frame_stats.safetensors", "is missing", "copy the whole checkpoint"]);
    // The committed demo says so and has them.
    let demo = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/demo/policy.toml")).unwrap();
    assert!(demo.contains("frame_stats = true"));
}

#[test]
fn init_policy_never_replaces_a_checkpoint_without_force() {
    let dir = tempfile::tempdir().unwrap();
    let ck = checkpoint(dir.path(), "ck");
    let weights = std::fs::read(ck.join("policy.safetensors")).unwrap();
    std::fs::write(ck.join("frame_stats.safetensors"), b"trained statistics").unwrap();
    refused(&["init-policy", "--preset", "small", "--seed", "9", "--out", ck.to_str().unwrap()], &["already holds", "frame_stats.safetensors", "nothing was written", "--force"]);
    assert_eq!(std::fs::read(ck.join("policy.safetensors")).unwrap(), weights);
    assert!(ck.join("frame_stats.safetensors").is_file());
    // With --force it is replaced, and says what it replaced.
    let (code, text) = run(&["init-policy", "--preset", "small", "--seed", "9", "--force", "--out", ck.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("--force") && text.contains("policy.safetensors"), "{text}");
    assert_ne!(std::fs::read(ck.join("policy.safetensors")).unwrap(), weights);
}

#[test]
fn train_never_writes_over_a_folder_that_is_not_its_own_run() {
    let dir = tempfile::tempdir().unwrap();
    let ck = checkpoint(dir.path(), "ck");
    let weights = std::fs::read(ck.join("policy.safetensors")).unwrap();
    // Refused before the dataset is even read.
    refused(&["train", "--data", "/nonexistent-data", "--split", "episode", "--preset", "small", "--out", ck.to_str().unwrap()], &["already holds", "policy.toml", "--restart"]);
    assert_eq!(std::fs::read(ck.join("policy.safetensors")).unwrap(), weights);
}

#[test]
fn run_with_a_policy_that_cannot_load_ends_at_once_with_its_error() {
    let dir = tempfile::tempdir().unwrap();
    let cut = checkpoint(dir.path(), "cut");
    let w = cut.join("policy.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    let toml = checkpoint(dir.path(), "toml");
    std::fs::write(toml.join("policy.toml"), "format = 1\nfps = [30\n").unwrap();
    for policy in [PathBuf::from("/nonexistent-policy"), cut, toml] {
        let t0 = Instant::now();
        let (code, text) = run_within(&["run", "--pad", "none", "--policy", policy.to_str().unwrap(), "--autonomous", "--seconds", "5"], Duration::from_secs(60));
        assert_eq!(code, 2, "{policy:?}: {text}");
        assert!(text.contains("the policy did not load") && text.contains(policy.to_str().unwrap()), "{text}");
        // Bounded by --seconds (5) and the set-up, not the old 120 s wait.
        assert!(t0.elapsed() < Duration::from_secs(30), "{policy:?}: {:?}", t0.elapsed());
    }
}

#[test]
fn flags_that_mean_nothing_are_refused_by_their_parsers() {
    let ck = "/nonexistent-ck";
    for (args, words) in [
        (vec!["trial", "--checkpoint", ck, "--runs", "0"], vec!["--runs", "a whole number from 1 to"]),
        (vec!["trial", "--checkpoint", ck, "--threads", "0"], vec!["--threads", "1 to 256"]),
        (vec!["trial", "--checkpoint", ck, "--targets", "P1,P1"], vec!["--targets", "P1 is named twice"]),
        (vec!["trial", "--checkpoint", ck, "--targets", "P0"], vec!["--targets", "'P0' is not a target"]),
        (vec!["trial", "--checkpoint", ck, "--seed", "-1"], vec!["--seed", "a whole number from 0 to 18446744073709551615"]),
        (vec!["train", "--data", "d", "--split", "episode", "--out", "o", "--batch", "0"], vec!["--batch", "a whole number from 1 to 65536"]),
        (vec!["train", "--data", "d", "--split", "episode", "--out", "o", "--epochs", "0"], vec!["--epochs", "a whole number from 1 to"]),
        (vec!["replay", "x.mcap", "--speed", "0"], vec!["--speed", "0.1 to 10"]),
        (vec!["replay", "x.mcap", "--speed", "100"], vec!["--speed", "0.1 to 10"]),
        (vec!["replay", "x.mcap", "--speed", "nan"], vec!["--speed", "0.1 to 10"]),
        (vec!["sim", "generate", "--out", "o", "--episodes", "0"], vec!["--episodes", "a whole number from 1 to"]),
        (vec!["sim", "generate", "--out", "o", "--targets", "P3,P1..P4"], vec!["--targets", "P3 is named twice"]),
    ] {
        refused(&args, &words);
    }
    // A seed that is a seed is taken (negative where the seed is libtorch's).
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("neg");
    let (code, text) = run(&["init-policy", "--preset", "small", "--seed", "-3", "--out", out.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
}

#[test]
fn exports_refuse_a_used_folder_and_a_recording_given_twice() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let (code, text) = run(&["sim", "generate", "--episodes", "1", "--targets", "P1", "--out", data.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
    let ep = std::fs::read_dir(&data).unwrap().filter_map(|e| e.ok()).map(|e| e.path()).find(|p| p.extension().is_some_and(|x| x == "mcap")).unwrap();
    let used = dir.path().join("used");
    std::fs::create_dir_all(&used).unwrap();
    std::fs::write(used.join("notes.txt"), b"mine").unwrap();
    refused(&["export", "lerobot", "--out", used.to_str().unwrap(), data.to_str().unwrap()], &["already holds", "notes.txt"]);
    assert_eq!(std::fs::read(used.join("notes.txt")).unwrap(), b"mine");
    let out = dir.path().join("lr");
    refused(&["export", "lerobot", "--out", out.to_str().unwrap(), data.to_str().unwrap(), ep.to_str().unwrap()], &["is given twice"]);
    assert!(!out.exists());
}

#[test]
fn bad_paths_are_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let folder = dir.path().join("x.mcap");
    std::fs::create_dir_all(&folder).unwrap();
    refused(&["inspect", folder.to_str().unwrap()], &["x.mcap", "not a checkpoint"]);
    refused(&["replay", "--pad", "none", dir.path().join("missing.mcap").to_str().unwrap()], &["missing.mcap"]);
}

#[test]
fn the_emulator_keeps_serving_with_nobody_reading() {
    // STATUS every 1 ms fills the pty's buffer within about a second; it
    // used to end with "Operation timed out" (exit 1) once it was full.
    let (code, text) = run_within(&["rig", "emulator", "--status-ms", "1", "--seconds", "3"], Duration::from_secs(30));
    assert_eq!(code, 0, "{text}");
}

#[test]
fn a_port_held_by_a_cathnav_without_the_lock_names_that_cathnav() {
    use std::io::BufRead;
    let mut emu = cathnav().args(["rig", "emulator"]).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
    let mut line = String::new();
    std::io::BufReader::new(emu.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let pty = line.trim().to_string();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    // A real rig's session needs a real camera: a recording stands in.
    let data = a.path().join("data");
    let (code, text) = run(&["sim", "generate", "--episodes", "1", "--targets", "P1", "--out", data.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
    let camera = format!("file:{}", data.join("P1-ep000.mcap").display());
    // One cathnav drives the rig with its lock in one folder...
    let mut first =
        cathnav().args(["run", "--pad", "none", "--rig", &format!("serial:{pty}"), "--camera", &camera, "--seconds", "30"]).env("CATHNAV_LOCK_DIR", a.path()).stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    // It holds the port before anyone looks: a `rig status` that opened it
    // first would have the first one refused instead.
    let want = std::fs::canonicalize(&pty).unwrap();
    let fds = format!("/proc/{}/fd", first.id());
    for _ in 0..100 {
        if std::fs::read_dir(&fds).into_iter().flatten().flatten().any(|fd| std::fs::read_link(fd.path()).is_ok_and(|t| t == want)) {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    // ...and `rig status` looks with another lock folder: the port refuses,
    // and the message says who holds it.
    let mut text = String::new();
    for _ in 0..50 {
        std::thread::sleep(Duration::from_millis(200));
        let (code, t) = run(&["rig", "status", "--port", &pty, "--lock-dir", b.path().to_str().unwrap()]);
        text = t;
        if code != 0 && text.contains("is open in") {
            break;
        }
    }
    let _ = first.kill();
    let _ = emu.kill();
    let _ = (first.wait(), emu.wait());
    assert!(text.contains("a cathnav (pid") && text.contains("without the rig lock"), "{text}");
}

/// One episode of `sim generate` in `dir/data`, and its path.
fn one_episode(dir: &Path) -> (PathBuf, PathBuf) {
    let data = dir.join("data");
    let (code, text) = run(&["sim", "generate", "--episodes", "1", "--targets", "P2", "--out", data.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
    let ep = data.join("P2-ep000.mcap");
    assert!(ep.is_file());
    (data, ep)
}

/// Cuts a recording's last third off (a crash that lost its summary).
fn cut_tail(p: &Path) {
    let b = std::fs::read(p).unwrap();
    std::fs::write(p, &b[..b.len() * 2 / 3]).unwrap();
}

#[test]
fn repair_writes_only_where_asked_and_says_what_was_lost() {
    let dir = tempfile::tempdir().unwrap();
    let (data, ep) = one_episode(dir.path());
    let e = ep.to_str().unwrap();
    // A whole recording: nothing to repair, nothing written.
    let fixed = dir.path().join("fixed");
    std::fs::create_dir_all(&fixed).unwrap();
    let out = fixed.join("P2.mcap");
    refused(&["inspect", e, "--repair", "--out", out.to_str().unwrap()], &["is whole", "nothing to repair"]);
    // --repair needs --out (clap names it).
    refused(&["inspect", e, "--repair"], &["--out"]);
    cut_tail(&ep);
    // Beside the damaged one it would count as a second episode: refused.
    refused(&["inspect", e, "--repair", "--out", data.join("again.mcap").to_str().unwrap()], &["recording's own folder"]);
    assert_eq!(std::fs::read_dir(&data).unwrap().count(), 1);
    let (code, text) = run(&["inspect", e, "--repair", "--out", out.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("kept") && text.contains("lost") && out.is_file(), "{text}");
    // An existing file is not overwritten.
    refused(&["inspect", e, "--repair", "--out", out.to_str().unwrap()], &["already exists"]);
    // Cut just after its metadata: no tick is readable, and no empty copy is written.
    let b = std::fs::read(&ep).unwrap();
    let early = data.join("early.mcap.partial");
    std::fs::write(&early, &b[..1200.min(b.len())]).unwrap();
    let empty = fixed.join("empty.mcap");
    refused(&["inspect", early.to_str().unwrap(), "--repair", "--out", empty.to_str().unwrap()], &["no tick of it can be read"]);
    assert!(!empty.exists());
}

#[test]
fn dataset_commands_name_damaged_recordings_and_skip_or_use_them() {
    let dir = tempfile::tempdir().unwrap();
    let (data, ep) = one_episode(dir.path());
    let (code, text) = run(&["sim", "generate", "--episodes", "1", "--targets", "P3", "--out", data.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
    cut_tail(&ep);
    let out = dir.path().join("lr");
    let (code, text) = run(&["export", "lerobot", "--out", out.to_str().unwrap(), data.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("1 damaged recordings skipped") && text.contains("P2-ep000.mcap") && text.contains("cut short"), "{text}");
    assert!(text.contains("1 episodes"), "{text}");
    let out = dir.path().join("lr-all");
    let (code, text) = run(&["export", "lerobot", "--damaged", "use", "--out", out.to_str().unwrap(), data.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("1 damaged recordings used") && text.contains("2 episodes"), "{text}");
    // `sim generate` over the damaged one moves it aside and records it again.
    let (code, text) = run(&["sim", "generate", "--episodes", "1", "--targets", "P2", "--out", data.to_str().unwrap()]);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("moved to") && text.contains("1 damaged ones recorded again"), "{text}");
    assert!(data.join("P2-ep000.mcap.damaged").is_file());
    let (code, text) = run(&["inspect", ep.to_str().unwrap()]);
    assert!(code == 0 && text.contains("whole (closed properly)"), "{text}");
}

/// The console's errors name their place, come before any device opens, and
/// exit 2: a config's device word (the file and key), no terminal.
#[test]
fn the_console_names_a_bad_config_word_and_a_missing_terminal() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("config.toml");
    std::fs::write(&cfg, "[devices]\nrig = \"usb\"\n").unwrap();
    refused(&["console", "--config", cfg.to_str().unwrap()], &["config.toml", "devices.rig = \"usb\"", "is not a rig"]);
    refused(&["console", "--pad", "none"], &["needs a terminal", "cathnav run"]);
    refused(&["console", "--policy", "/nonexistent-policy"], &["--policy /nonexistent-policy", "not a checkpoint"]);
    refused(&["console", "--rig", "serial:/dev/cathnav-no-such-port", "--camera", "v4l:0"], &["needs a terminal"]);
    refused(&["run", "--rig", "serial:/dev/cathnav-no-such-port", "--seconds", "1"], &["no such port"]);
}

/// One bad input per command family: each exits 2, with no panic.
#[test]
fn every_command_family_exits_2_for_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let bad_config = dir.path().join("config.toml");
    std::fs::write(&bad_config, "[devices]\nrig = \"usb\"\n").unwrap();
    let png = dir.path().join("not-a-picture.png");
    std::fs::write(&png, b"text").unwrap();
    let used = dir.path().join("used");
    std::fs::create_dir_all(&used).unwrap();
    std::fs::write(used.join("x"), b"x").unwrap();
    let (cfg, p, u) = (bad_config.to_str().unwrap(), png.to_str().unwrap(), used.to_str().unwrap());
    for args in [
        vec!["sim", "run", "--target", "P10"],
        vec!["sim", "bench", "--frames", "0"],
        vec!["rig", "status", "--port", "/dev/cathnav-no-such-port"],
        vec!["inspect", "/nonexistent.mcap"],
        vec!["export", "lerobot", "--out", u, "/nonexistent"],
        vec!["record-bench", "--fps", "0"],
        vec!["encode", "--encoder", "synthetic-tiny:1", "--out", "/tmp/cathnav-never.safetensors", p],
        vec!["predict", "--checkpoint", "/nonexistent", "--goal", p, "--states", p, "--frames", p],
        vec!["init-policy", "--preset", "huge", "--out", "/tmp/cathnav-never"],
        vec!["average-policy", "--checkpoint", "/nonexistent-a", "/nonexistent-b", "--out", "/tmp/cathnav-never"],
        vec!["pack-policy", "--checkpoint", "/nonexistent", "--out", "/tmp/cathnav-never"],
        vec!["bench", "policy", "--threads", "0"],
        vec!["replay", "/nonexistent.mcap"],
        vec!["run", "--rig", "usb", "--seconds", "1"],
        vec!["console", "--config", cfg],
        vec!["console", "--pad", "none"],
        vec!["run", "--rig", "serial:/dev/cathnav-no-such-port", "--seconds", "1"],
        vec!["bench-loop", "override", "--n", "0"],
        vec!["trial", "--checkpoint", "/nonexistent", "--runs", "1"],
        vec!["eval", "--checkpoint", "/nonexistent", "--data", "/nonexistent", "--split", "episode"],
    ] {
        let (code, text) = run(&args);
        assert_eq!(code, 2, "{args:?}: exit {code}: {text}");
        assert!(!text.contains("panicked"), "{args:?}: {text}");
        assert!(text.matches("(os error").count() <= 1, "{args:?}: an OS error said twice: {text}");
    }
}

/// Issue 43 item 8: `run --autonomous` in real time engages once its policy
/// has loaded and filled its window; it idled the whole --seconds (its idle
/// policy was never fed, so the first answer it waited for never came).
#[test]
fn run_autonomous_in_real_time_engages_instead_of_idling_its_seconds() {
    let dir = tempfile::tempdir().unwrap();
    let ck = checkpoint(dir.path(), "untrained");
    let (_, text) = run_within(&["run", "--pad", "none", "--policy", ck.to_str().unwrap(), "--autonomous", "--target", "P5", "--seconds", "8", "--json"], Duration::from_secs(90));
    let json = text.find("{\n").and_then(|a| text.find("\n}").map(|b| &text[a..b + 2])).unwrap_or_else(|| panic!("no JSON summary: {text}"));
    let v: serde_json::Value = serde_json::from_str(json).unwrap();
    let auto = v["autonomous_ticks"].as_u64().unwrap();
    assert!(auto > 0, "never engaged in 8 s: {text}");
}

/// Exit code 1 is the run itself failing on good input: an autonomous run
/// whose goal is not reached (it used to exit 0), after its summary.
#[test]
fn a_run_that_misses_its_goal_exits_1_after_its_summary() {
    let dir = tempfile::tempdir().unwrap();
    let ck = checkpoint(dir.path(), "untrained");
    let (code, text) = run(&["run", "--pad", "none", "--policy", ck.to_str().unwrap(), "--autonomous", "--lockstep", "--target", "P5", "--seconds", "1"]);
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("goal not reached") && text.contains("goal P5 not reached"), "{text}");
}

/// Issue 43, class 4: every command that writes a folder or a library
/// takes its lock first, and a second writer is told the first one's pid
/// (exit 1: the output is busy, the input is fine). The first writer here
/// is this test process, holding the lock as any cathnav does.
#[test]
fn a_second_writer_of_an_output_is_refused_with_the_first_ones_pid() {
    let dir = tempfile::tempdir().unwrap();
    let ck = checkpoint(dir.path(), "ck");
    let ck2 = checkpoint(dir.path(), "ck2");
    let out = dir.path().join("out");
    let o = out.to_str().unwrap();
    let held = cathnav::output::lock(&out, "--out", "folder").unwrap();
    let pid = format!("pid {}", std::process::id());
    for args in [
        vec!["init-policy", "--preset", "small", "--out", o],
        vec!["train", "--data", "/nonexistent-data", "--split", "episode", "--preset", "small", "--out", o],
        vec!["average-policy", "--checkpoint", ck.to_str().unwrap(), ck2.to_str().unwrap(), "--out", o],
        vec!["pack-policy", "--checkpoint", ck.to_str().unwrap(), "--out", o],
        vec!["sim", "generate", "--episodes", "1", "--targets", "P1", "--out", o],
        vec!["export", "lerobot", "--out", o, ck.to_str().unwrap()],
        vec!["trial", "--checkpoint", ck.to_str().unwrap(), "--runs", "1", "--out", o],
    ] {
        let (code, text) = run(&args);
        assert_eq!(code, 1, "{args:?}: {text}");
        assert!(text.contains("another cathnav is writing it") && text.contains(&pid), "{args:?}: {text}");
    }
    assert!(!out.exists(), "a refused writer wrote nothing");
    drop(held);
    let (code, text) = run(&["init-policy", "--preset", "small", "--out", o]);
    assert_eq!(code, 0, "{text}");
    assert!(!dir.path().join(".out.lock").exists(), "the lock file goes with its writer");
}

/// Issue 43, class 5: nothing is overwritten without asking, by the same
/// rule everywhere: refused, the message names `--force`, and `--force`
/// exists and does it.
#[test]
fn every_out_refuses_what_is_there_and_names_the_force_that_it_takes() {
    let dir = tempfile::tempdir().unwrap();
    let ck = checkpoint(dir.path(), "ck");
    let ck2 = checkpoint(dir.path(), "ck2");
    let weights = ck2.join("policy.safetensors");
    let before = std::fs::read(&weights).unwrap();
    let img = dir.path().join("frame.png");
    image::RgbImage::new(32, 32).save(&img).unwrap();
    let (c, c2, w) = (ck.to_str().unwrap(), ck2.to_str().unwrap(), weights.to_str().unwrap());
    for args in
        [vec!["encode", "--encoder", "synthetic-tiny:1", "--out", w, img.to_str().unwrap()], vec!["average-policy", "--checkpoint", c, c, "--out", c2], vec!["pack-policy", "--checkpoint", c, "--out", c2], vec!["export", "lerobot", "--out", c2, c]]
    {
        refused(&args, &["nothing was written", "add --force"]);
        assert_eq!(std::fs::read(&weights).unwrap(), before, "{args:?} wrote over the trained weights");
    }
    let (code, text) = run(&["pack-policy", "--checkpoint", c, "--out", c2, "--force"]);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("--force: writing the packed policy over"), "{text}");
}

fn mkfifo(p: &Path) {
    let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
}

/// Issue 43, class 6: a FIFO named like a recording is refused at once by
/// every reader, and a dataset with a link loop and a second name for an
/// episode counts each episode once.
#[test]
fn no_read_blocks_on_what_is_not_a_file_and_links_count_each_episode_once() {
    let dir = tempfile::tempdir().unwrap();
    let (data, ep) = one_episode(dir.path());
    std::os::unix::fs::symlink(&data, data.join("loop")).unwrap();
    std::os::unix::fs::symlink(&ep, data.join("again.mcap")).unwrap();
    let export = dir.path().join("export");
    let (code, text) = run_within(&["export", "lerobot", "--out", export.to_str().unwrap(), data.to_str().unwrap()], Duration::from_secs(60));
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("(1 episodes"), "{text}");
    let pipes = dir.path().join("pipes");
    std::fs::create_dir_all(&pipes).unwrap();
    let fifo = pipes.join("x.mcap");
    mkfifo(&fifo);
    let f = fifo.to_str().unwrap();
    let p = pipes.to_str().unwrap();
    for args in [vec!["inspect", f], vec!["inspect", p, "--splits"], vec!["replay", "--pad", "none", f], vec!["cache", "--data", p]] {
        let (code, text) = run_within(&args, Duration::from_secs(60));
        assert_eq!(code, 2, "{args:?}: {text}");
        assert!(text.contains("x.mcap") && (text.contains("FIFO") || text.contains("not a regular file")), "{args:?}: {text}");
    }
}
