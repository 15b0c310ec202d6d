//! End-to-end runs of the policy commands: init-policy, inspect, encode, predict.

#![allow(clippy::unwrap_used)] // tests: a panic is the failure

use std::path::Path;
use std::process::Command;

fn cathnav() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cathnav"));
    c.env_remove("LD_LIBRARY_PATH");
    c
}

fn run(args: &[&str]) -> (bool, String, String) {
    let o = cathnav().args(args).output().unwrap();
    (o.status.success(), String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

fn png(dir: &Path, name: &str, shade: u8) -> String {
    let p = dir.join(name);
    image::RgbImage::from_fn(90, 70, |x, y| image::Rgb([shade, (x * 3) as u8, (y * 3) as u8])).save(&p).unwrap();
    p.display().to_string()
}

#[test]
fn init_inspect_and_predict_a_small_policy() {
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("ck");
    let cks = ck.display().to_string();
    let (ok, out, err) = run(&["init-policy", "--preset", "small", "--out", &cks]);
    assert!(ok, "{out}{err}");
    let (ok, out, err) = run(&["inspect", &cks]);
    assert!(ok, "{err}");
    assert!(out.contains("preset small") && out.contains("encoder: synthetic, seed 1"), "{out}");
    let trainable = out.lines().find(|l| l.starts_with("parameters:")).unwrap().to_string();
    assert!(!trainable.contains("trainable 0"), "{trainable}");

    let frames: Vec<String> = (0..3).map(|i| png(dir.path(), &format!("f{i}.png"), 40 * i as u8)).collect();
    let goal = png(dir.path(), "goal.png", 200);
    let csv = dir.path().join("states.csv");
    std::fs::write(&csv, "translation,rotation,knob\n0.5,0,0.1\n0.6,0.1,0.1\n0.7,0.1,0.2\n").unwrap();
    let mut args = vec!["predict", "--checkpoint", &cks, "--states", csv.to_str().unwrap(), "--goal", &goal, "--frames"];
    args.extend(frames.iter().map(|s| s.as_str()));
    let (ok, out, err) = run(&args);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    for k in ["translation", "rotation", "knob"] {
        assert!(v[k].as_f64().unwrap().is_finite(), "{out}");
    }
    // Same inputs, same answer.
    let (_, again, _) = run(&args);
    assert_eq!(out, again);

    // One state short: one clear error.
    std::fs::write(&csv, "translation,rotation,knob\n0.5,0,0.1\n0.6,0.1,0.1\n").unwrap();
    let (ok, _, err) = run(&args);
    assert!(!ok && err.contains("3 frames but 2 states"), "{err}");
    std::fs::write(&csv, "t,r,k\n0.5,0,0.1\n").unwrap();
    let (ok, _, err) = run(&args);
    assert!(!ok && err.contains("translation,rotation,knob"), "{err}");
}

#[test]
fn encode_writes_tokens_of_the_encoders_shape() {
    let dir = tempfile::tempdir().unwrap();
    let a = png(dir.path(), "a.png", 10);
    let b = png(dir.path(), "b.png", 90);
    let out = dir.path().join("tokens.safetensors");
    let (ok, text, err) = run(&["encode", "--encoder", "synthetic-tiny:3", "--out", out.to_str().unwrap(), &a, &b]);
    assert!(ok, "{text}{err}");
    let t = tch::Tensor::read_safetensors(&out).unwrap();
    assert_eq!(t.len(), 1);
    assert_eq!(t[0].0, "tokens");
    assert_eq!(t[0].1.size(), vec![2, 17, 32]);
    // A weights file in Hugging Face names works too (fixture, tiny config read off it).
    let fx = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/encoder_hf.safetensors");
    // (Its configuration is read off the weights: 224 input, so 16x16 patches.)
    let (ok, _, err) = run(&["encode", "--encoder", fx.to_str().unwrap(), "--force", "--out", out.to_str().unwrap(), &a]);
    assert!(ok, "{err}");
    assert_eq!(tch::Tensor::read_safetensors(&out).unwrap()[0].1.size(), vec![1, 257, 32]);
}

#[test]
fn bad_policy_inputs_are_one_clear_error() {
    let (ok, _, err) = run(&["init-policy", "--preset", "huge", "--out", "/tmp/never"]);
    assert!(!ok && err.contains("unknown preset `huge`"), "{err}");
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) = run(&["inspect", dir.path().to_str().unwrap()]);
    assert!(!ok && err.contains("not a checkpoint"), "{err}");
    let (ok, _, err) = run(&["encode", "--encoder", "/no/such.safetensors", "--out", "/tmp/x.safetensors", "a.png"]);
    assert!(!ok && err.contains("/no/such.safetensors"), "{err}");
}

#[test]
fn average_policy_writes_a_loadable_average_and_refuses_a_used_folder() {
    let dir = tempfile::tempdir().unwrap();
    let ck = |name: &str| dir.path().join(name).display().to_string();
    for (name, seed) in [("a", "1"), ("b", "2")] {
        let (ok, out, err) = run(&["init-policy", "--preset", "small", "--seed", seed, "--out", &ck(name)]);
        assert!(ok, "{out}{err}");
    }
    let (ok, out, err) = run(&["average-policy", "--checkpoint", &ck("a"), &ck("b"), "--out", &ck("avg")]);
    assert!(ok && out.contains("average of 2 checkpoints"), "{out}{err}");
    let (ok, out, err) = run(&["inspect", &ck("avg")]);
    assert!(ok && out.contains("preset small"), "{out}{err}");
    let toml = std::fs::read_to_string(dir.path().join("avg/policy.toml")).unwrap();
    assert!(toml.contains("averaged"), "{toml}");
    // The folder is now used: refused, and it is left as it was.
    let (ok, _, err) = run(&["average-policy", "--checkpoint", &ck("a"), &ck("b"), "--out", &ck("avg")]);
    assert!(!ok && err.contains("already holds") && err.contains("nothing was written"), "{err}");
    assert_eq!(std::fs::read_to_string(dir.path().join("avg/policy.toml")).unwrap(), toml);
    // One checkpoint: clap's error names the option.
    let (ok, _, err) = run(&["average-policy", "--checkpoint", &ck("a"), "--out", &ck("one")]);
    assert!(!ok && err.contains("--checkpoint"), "{err}");
    // Packed: a smaller file that inspects as the same policy; a used folder refused.
    let (ok, out, err) = run(&["pack-policy", "--checkpoint", &ck("avg"), "--out", &ck("packed")]);
    assert!(ok && out.contains("float16") && out.contains("largest change"), "{out}{err}");
    let size = |n: &str| std::fs::metadata(dir.path().join(n).join("policy.safetensors")).unwrap().len();
    assert!(size("packed") * 10 < size("avg") * 6, "{} against {}", size("packed"), size("avg"));
    let (ok, out, err) = run(&["inspect", &ck("packed")]);
    assert!(ok && out.contains("preset small"), "{out}{err}");
    let (ok, _, err) = run(&["pack-policy", "--checkpoint", &ck("avg"), "--out", &ck("packed")]);
    assert!(!ok && err.contains("already holds"), "{err}");
}
