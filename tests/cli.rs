//! End-to-end runs of the binary.

#![allow(clippy::unwrap_used)] // tests: a panic is the failure

use std::process::Command;

fn cathnav() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cathnav"));
    // The binary must find libtorch by itself.
    c.env_remove("LD_LIBRARY_PATH");
    c
}

#[test]
fn doctor_finds_libtorch_without_ld_library_path() {
    let out = cathnav().arg("doctor").output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("libtorch check: 54"), "{text}");
}

#[test]
fn sim_run_prints_the_outcome() {
    let out = cathnav().args(["sim", "run", "--target", "P3", "--seed", "1"]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    for key in ["frames ", "reached yes", "time ", "wall contacts ", "tip ended in right internal iliac"] {
        assert!(text.contains(key), "{key} missing:\n{text}");
    }
    // Same seed, same episode.
    let again = cathnav().args(["sim", "run", "--target", "P3", "--seed", "1"]).output().unwrap();
    assert_eq!(out.stdout, again.stdout);
    let json = cathnav().args(["sim", "run", "--target", "p3", "--seed", "1", "--json", "--render"]).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&json.stdout).unwrap();
    assert_eq!(v["target"], "P3");
    assert_eq!(v["reached"], true);
}

#[test]
fn a_bad_target_is_one_clear_error() {
    let out = cathnav().args(["sim", "run", "--target", "P12"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("'P12' is not a target: use P1 to P9"), "{err}");
    assert!(!err.contains("panicked"));
}

#[test]
fn a_bad_sim_config_names_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("rig.toml");
    std::fs::write(&p, "fps = -3\n").unwrap();
    let out = cathnav().args(["sim", "run", "--target", "P1", "--sim-config"]).arg(&p).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("fps = -3") && err.contains("from 1 to 240"), "{err}");
    let out = cathnav().args(["sim", "run", "--target", "P1", "--sim-config", "/nonexistent/rig.toml"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/rig.toml"), "{err}");
}

#[test]
fn sim_show_writes_the_contact_sheet_and_frames() {
    let dir = tempfile::tempdir().unwrap();
    let out = cathnav().args(["sim", "show", "--seed", "2", "--frames", "P5", "--every", "100", "--out"]).arg(dir.path()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let sheet = image::open(dir.path().join("targets.png")).unwrap();
    assert_eq!((sheet.width(), sheet.height()), (3 * 224 + 16, 3 * 224 + 16));
    let frames: Vec<_> = std::fs::read_dir(dir.path().join("run-P5-seed2")).unwrap().collect();
    assert!(frames.len() >= 3, "{} frames", frames.len());
}

#[test]
fn sim_bench_reports_figures() {
    let out = cathnav().args(["sim", "bench", "--frames", "200", "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["render_fps"].as_f64().unwrap() > 0.0);
    assert!(v["expert_step_fps"].as_f64().unwrap() > 0.0);
}

#[test]
fn a_closed_pipe_ends_quietly() {
    use std::process::Stdio;
    let mut child = cathnav().args(["sim", "run", "--target", "P3"]).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    drop(child.stdout.take()); // the reader goes away before anything is written
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
}

/// Autonomy ends at its goal: the operator has the catheter back (manual,
/// zero stick) from the tick after "P3 reached", instead of the policy
/// pushing on against the vessel's end (`run` without --until-done goes on).
#[test]
fn autonomy_hands_back_at_its_goal() {
    let demo = concat!(env!("CARGO_MANIFEST_DIR"), "/policies/demo");
    let rec = tempfile::tempdir().unwrap();
    let out = cathnav().args(["run", "--pad", "none", "--policy", demo, "--autonomous", "--target", "P3", "--lockstep", "--seconds", "16", "--json", "--record"]).arg(rec.path()).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["goal_reached"], true, "{text}");
    let events: Vec<&str> = v["events"].as_array().unwrap().iter().filter_map(|e| e.as_str()).collect();
    let at = |what: &str| events.iter().find(|e| e.contains(what)).and_then(|e| e.split('s').next()).and_then(|t| t.parse::<f64>().ok());
    let reached = at("P3 reached").expect("a goal event");
    assert_eq!(at("autonomy handed back to the operator"), Some(reached), "{events:?}");
    let (auto, manual) = (v["autonomous_ticks"].as_u64().unwrap(), v["manual_ticks"].as_u64().unwrap());
    assert!(manual > 30 && (auto as f64) <= reached * 30.0 + 2.0, "{auto} autonomous, {manual} manual ticks; reached at {reached} s");
    // The episode is closed at the goal, marked succeeded in the file itself.
    let file = v["recording"].as_str().expect("a recording");
    let out = cathnav().args(["inspect", file]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.lines().any(|l| l.starts_with("outcome") && l.ends_with("succeeded")), "{text}");
}

/// A real-time run's summary adds up: its ticks are the sum of its ticks
/// per mode (they used to be counted from sampled updates: "49 ticks: 0
/// autonomous, 2 manual, 0 stopped").
#[test]
fn a_real_time_run_s_summary_adds_up() {
    let out = cathnav().args(["run", "--pad", "none", "--drive", "0.3,0,0", "--seconds", "2", "--json"]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let n = |k: &str| v[k].as_u64().unwrap_or(u64::MAX);
    assert!(n("ticks") >= 30, "{text}");
    assert_eq!(n("ticks"), n("autonomous_ticks") + n("manual_ticks") + n("stopped_ticks") + n("replay_ticks"), "{text}");
}

/// The anatomy generator from the command line: a contact sheet of
/// anatomies, and the expert driving in one of them.
#[test]
fn sim_anatomies_draws_a_sheet_and_the_expert_drives_in_one() {
    let out = tempfile::tempdir().unwrap();
    let o = cathnav().args(["sim", "anatomies", "--from", "1", "--count", "2", "--out"]).arg(out.path()).output().unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{text}{}", String::from_utf8_lossy(&o.stderr));
    assert!(text.contains("anatomy 1: arch type") && text.contains("anatomy 2: arch type"), "{text}");
    assert!(out.path().join("anatomies.png").is_file());
    // Beside it, every route's bifurcations: P3 turns off at the first, into its own branch, with the knob the other way from P1's.
    let csv = std::fs::read_to_string(out.path().join("junctions.csv")).unwrap();
    let row = |a: &str, t: &str, j: &str| -> Vec<String> {
        let line = csv.lines().find(|l| l.starts_with(&format!("{a},{t},{j},"))).unwrap_or_else(|| panic!("no {a},{t},{j} in\n{csv}"));
        line.split(',').map(String::from).collect()
    };
    assert!(csv.starts_with("anatomy,target,bifurcation,from,into,depth_mm,knob_deg,rotation_deg\n"), "{csv}");
    for a in ["1", "2"] {
        let (p3, p1) = (row(a, "P3", "1"), row(a, "P1", "1"));
        assert_eq!(p3[3], p1[3], "both routes start in the same vessel");
        assert_ne!(p3[4], p1[4], "anatomy {a}: P3 leaves P1's route at the first bifurcation");
        let knob = |r: &[String]| r[6].parse::<f64>().unwrap();
        assert!(knob(&p3) < knob(&p1), "anatomy {a}: P3's aim {} against P1's {}", knob(&p3), knob(&p1));
    }
    let o = cathnav().args(["sim", "run", "--target", "P8", "--anatomy", "3", "--json"]).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["reached"], true, "{v}");
}

/// `sim generate --anatomies A..B`, and the same run split into shards
/// (`--shard I/N`): the shards together are the same files, byte for byte;
/// a recording names its anatomy.
#[test]
fn generated_anatomies_shard_into_the_same_dataset() {
    let d = tempfile::tempdir().unwrap();
    let small = d.path().join("small.toml");
    std::fs::write(&small, "[camera]\nwidth = 48\nheight = 48\n").unwrap();
    let generate = |out: &std::path::Path, shard: Option<&str>| {
        let mut c = cathnav();
        c.args(["sim", "generate", "--anatomies", "0..2", "--targets", "P3,P8", "--episodes", "1", "--sim-config"]).arg(&small).arg("--out").arg(out);
        if let Some(s) = shard {
            c.args(["--shard", s]);
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    let (one, many) = (d.path().join("one"), d.path().join("many"));
    generate(&one, None);
    for s in ["1/3", "2/3", "3/3"] {
        generate(&many, Some(s));
    }
    let files = |dir: &std::path::Path| {
        let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir).unwrap().flatten().map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap())).collect();
        v.sort();
        v
    };
    let (a, b) = (files(&one), files(&many));
    let names: Vec<&str> = a.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["P3-ep000.mcap", "P8-ep000.mcap", "a0001-P3-ep000.mcap", "a0001-P8-ep000.mcap", "a0002-P3-ep000.mcap", "a0002-P8-ep000.mcap"]);
    assert!(a == b, "the shards differ from one run");
    let o = cathnav().arg("inspect").arg(one.join("a0002-P8-ep000.mcap")).output().unwrap();
    assert!(String::from_utf8_lossy(&o.stdout).lines().any(|l| l == "anatomy    2"), "{}", String::from_utf8_lossy(&o.stdout));
    let o = cathnav().args(["sim", "generate", "--shard", "4/3", "--out"]).arg(d.path().join("x")).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "a shard past its count is bad input");
}
