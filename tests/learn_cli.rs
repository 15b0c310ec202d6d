//! End to end through the binary: a small simulated dataset, the feature
//! cache, DINO-CVA and the LSTM trained for a few epochs (the loss falls),
//! the evaluation table, a closed-loop trial. Small preset, tiny encoder.

#![allow(clippy::unwrap_used)] // tests: a panic is the failure

use std::path::Path;
use std::process::Command;

fn cathnav(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_cathnav")).args(args).output().expect("run cathnav");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}

fn ok(args: &[&str]) -> String {
    let (ok, out, err) = cathnav(args);
    assert!(ok, "cathnav {args:?} failed:\n{out}\n{err}");
    out
}

fn losses(out: &str, which: &str) -> Vec<f64> {
    let line = out.lines().find(|l| l.starts_with(which)).unwrap_or_else(|| panic!("no `{which}` line in:\n{out}"));
    line.split(':').nth(1).unwrap().split_whitespace().map(|v| v.parse().unwrap()).collect()
}

#[test]
fn train_eval_and_trial_on_a_small_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let d = data.to_str().unwrap();
    ok(&["sim", "generate", "--episodes", "3", "--targets", "P1", "--seed", "3", "--out", d]);
    let ck = tmp.path().join("dino");
    let c = ck.to_str().unwrap();
    let common = ["--data", d, "--split", "episode", "--preset", "small", "--window-stride", "4", "--val-stride", "4", "--threads", "2"];
    let mut args = vec!["train"];
    args.extend(common);
    args.extend(["--out", c, "--epochs", "3", "--lr", "2e-3", "--patience", "10"]);
    let out = ok(&args);
    let train = losses(&out, "train loss by epoch");
    assert_eq!(train.len(), 3, "{out}");
    assert!(train[2] < train[0], "the training loss falls: {train:?}");
    assert!(Path::new(c).join("policy.toml").is_file() && Path::new(c).join("policy.safetensors").is_file());
    let toml = std::fs::read_to_string(ck.join("policy.toml")).unwrap();
    assert!(toml.contains("val_mse") && toml.contains("split = \"episode\"") && toml.contains("[stats]"), "{toml}");
    // Training normalises the frames and the goal; inspect says so.
    assert!(ck.join("frame_stats.safetensors").is_file());
    let out = ok(&["inspect", c]);
    assert!(out.contains("frame tokens: normalised") && out.contains("goal embedding: z-scored"), "{out}");

    // Run again: the run is complete, so it resumes after its last epoch and trains no more.
    let out = ok(&args);
    assert!(out.contains("resumed after epoch 3"), "{out}");

    let lstm = tmp.path().join("lstm");
    let l = lstm.to_str().unwrap();
    let mut args = vec!["train"];
    args.extend(common);
    args.extend(["--model", "lstm", "--out", l, "--epochs", "2", "--lr", "2e-3"]);
    ok(&args);

    let figs = tmp.path().join("eval");
    let out = ok(&["eval", "--checkpoint", c, l, "--data", d, "--split", "episode", "--stride", "4", "--free-running", "--ablations", "--out", figs.to_str().unwrap()]);
    for want in ["| Condition | Task | MSE | RMSE | MAE | R² |", "| DINO-CVA | Translation |", "| LSTM-based | Translation |", "| False goal | Translation |", "free-running"] {
        assert!(out.contains(want), "eval output lacks `{want}`:\n{out}");
    }
    assert!(figs.join("table.csv").is_file() && figs.join("fig6-episode-dino-cva.png").is_file());
    // P1 crosses the aortic bifurcation: the knob's answers there, with the true goal and the false, both ways of predicting.
    for want in ["| Condition | Prediction | Windows | Same way | Knob MSE |", "| DINO-CVA | teacher-forced |", "| False goal | free-running |"] {
        assert!(out.contains(want), "eval output lacks `{want}`:\n{out}");
    }

    let trials = tmp.path().join("trials");
    let out = ok(&["trial", "--checkpoint", c, "--targets", "P1", "--runs", "1", "--timeout-s", "3", "--out", trials.to_str().unwrap(), "--traces"]);
    assert!(out.contains("| P1 | 1 |"), "{out}");
    assert!(trials.join("trajectories.png").is_file() && trials.join("trials.csv").is_file());
    // Trials over a range of anatomies: the table pools them, a line per anatomy follows.
    let out = ok(&["trial", "--checkpoint", c, "--targets", "P1", "--runs", "1", "--timeout-s", "1", "--anatomies", "1..2"]);
    assert!(out.contains("anatomies 1..2") && out.contains("anatomy    1: ") && out.contains("anatomy    2: ") && out.contains("over 2 anatomies"), "{out}");
    // The curve of success against a count, from trials.csv folders; bad points say what is wrong.
    let curve = tmp.path().join("curve.png");
    let out = ok(&["curve", "--point", &format!("1={}", trials.display()), "--point", &format!("30={}", trials.display()), "--out", curve.to_str().unwrap()]);
    assert!(out.contains("/1 ") && out.contains("95 % interval") && curve.is_file(), "{out}");
    let (good, _, err) = cathnav(&["curve", "--point", "many=x", "--out", curve.to_str().unwrap()]);
    assert!(!good && err.contains("`many`") && err.contains("N=DIR"), "{err}");
    let (good, _, err) = cathnav(&["curve", "--point", "3=/nonexistent/trials", "--out", curve.to_str().unwrap()]);
    assert!(!good && err.contains("/nonexistent/trials/trials.csv"), "{err}");
    // The trace: a header and one row per tick of the 3 s run (30 Hz), the expert beside the policy.
    let trace = std::fs::read_to_string(trials.join("traces/P1-run0.csv")).unwrap();
    assert!(trace.starts_with("tick,translation_mm,") && trace.contains("expert_translation"), "{trace}");
    assert!((85..=92).contains(&trace.lines().count()), "{} lines", trace.lines().count());
    assert!(trace.lines().nth(1).is_some_and(|l| l.contains("right femoral")), "{trace}");

    // A relative-goal head fine-tuned from the first: needs --restat, says so, drives.
    let rel = tmp.path().join("relative");
    let mut args = vec!["train"];
    args.extend(common);
    args.extend(["--goal-relative", "--init", c, "--out", rel.to_str().unwrap(), "--epochs", "1"]);
    let (good, _, err) = cathnav(&args);
    assert!(!good && err.contains("--restat"), "{err}");
    args.push("--restat");
    ok(&args);
    let toml = std::fs::read_to_string(rel.join("policy.toml")).unwrap();
    assert!(toml.contains("goal_relative = true") && toml.contains("restat = true"), "{toml}");
    assert!(ok(&["inspect", rel.to_str().unwrap()]).contains("relative goal"));
    let out = ok(&["trial", "--checkpoint", rel.to_str().unwrap(), "--targets", "P1", "--runs", "1", "--timeout-s", "1"]);
    assert!(out.contains("| P1 | 1 |"), "{out}");

    // A goal-patches head fine-tuned from the first (its projection starts
    // at zero), its goal drawn per episode: trains, says so, drives; a
    // fine-tune of it that leaves the patches out is refused.
    let patches = tmp.path().join("patches");
    let mut args = vec!["train"];
    args.extend(common);
    args.extend(["--goal-patches", "--goal-augment", "--init", c, "--out", patches.to_str().unwrap(), "--epochs", "1"]);
    ok(&args);
    let toml = std::fs::read_to_string(patches.join("policy.toml")).unwrap();
    assert!(toml.contains("goal_patches = true"), "{toml}");
    assert!(ok(&["inspect", patches.to_str().unwrap()]).contains("goal patches"));
    let out = ok(&["trial", "--checkpoint", patches.to_str().unwrap(), "--targets", "P1", "--runs", "1", "--timeout-s", "1"]);
    assert!(out.contains("| P1 | 1 |"), "{out}");
    let out = ok(&["eval", "--checkpoint", patches.to_str().unwrap(), "--data", d, "--split", "episode", "--stride", "4"]);
    assert!(out.contains("| DINO-CVA | Translation |"), "{out}");
    let mut args = vec!["train"];
    args.extend(common);
    let back = tmp.path().join("no-patches");
    args.extend(["--init", patches.to_str().unwrap(), "--out", back.to_str().unwrap(), "--epochs", "1"]);
    let (good, _, err) = cathnav(&args);
    assert!(!good && err.contains("--goal-patches"), "{err}");

    // A goal-target head fine-tuned from the first (its target vectors start
    // at zero): trains, says so, drives (the trials name each run's target
    // to it); a fine-tune of it that leaves the name out is refused.
    let named = tmp.path().join("named");
    let mut args = vec!["train"];
    args.extend(common);
    // It also weighs the windows before each bifurcation of the route three
    // times, and holds the newest 2 states of half its windows.
    args.extend(["--goal-target", "--bifurcation-weight", "3", "--history-hold", "2", "--init", c, "--out", named.to_str().unwrap(), "--epochs", "1"]);
    let out = ok(&args);
    let line = out.lines().find(|l| l.contains("set the tip for a bifurcation and weigh 3")).unwrap_or_else(|| panic!("{out}"));
    let weighted: usize = line.split_whitespace().next().and_then(|k| k.parse().ok()).unwrap_or_else(|| panic!("{line}"));
    assert!(weighted > 0, "{line}");
    let toml = std::fs::read_to_string(named.join("policy.toml")).unwrap();
    assert!(toml.contains("goal_target = true") && toml.contains("bifurcation_weight = 3") && toml.contains("history_hold = 2"), "{toml}");
    assert!(ok(&["inspect", named.to_str().unwrap()]).contains("goal target"));
    let out = ok(&["trial", "--checkpoint", named.to_str().unwrap(), "--targets", "P2", "--runs", "1", "--timeout-s", "1"]);
    assert!(out.contains("| P2 | 1 |"), "{out}");
    let mut args = vec!["train"];
    args.extend(common);
    let back = tmp.path().join("unnamed");
    args.extend(["--init", named.to_str().unwrap(), "--out", back.to_str().unwrap(), "--epochs", "1"]);
    let (good, _, err) = cathnav(&args);
    assert!(!good && err.contains("--goal-target"), "{err}");

    // The variant that also reads the rig's axis positions: trains, says so, evaluates and drives.
    let pos = tmp.path().join("positions");
    let pc = pos.to_str().unwrap();
    let mut args = vec!["train"];
    args.extend(common);
    // It also predicts the next 3 commands per window (the horizon), the
    // first weighing twice the others, with its own MLP that reads the goal too.
    args.extend(["--positions", "--horizon", "3", "--first-weight", "2", "--mlp", "24,12", "--goal-skip", "--out", pc, "--epochs", "2", "--lr", "2e-3"]);
    ok(&args);
    let toml = std::fs::read_to_string(pos.join("policy.toml")).unwrap();
    assert!(toml.contains("positions = true") && toml.contains("horizon = 3") && toml.contains("[position_stats]"), "{toml}");
    assert!(toml.contains("goal_skip = true") && toml.replace([' ', '\n'], "").contains("mlp=[24,12,]") && toml.contains("first_weight = 2"), "{toml}");
    let out = ok(&["inspect", pc]);
    assert!(out.contains("state input: commands and axis positions") && out.contains("predicts the next 3 commands") && out.contains("goal skip"), "{out}");
    // Ensembled trials, and on the recordings' view of the frames.
    let out = ok(&["trial", "--checkpoint", pc, "--targets", "P1", "--runs", "1", "--timeout-s", "2", "--ensemble", "0.2", "--frames-as-recorded"]);
    assert!(out.contains("| P1 | 1 |"), "{out}");
    let (good, _, err) = cathnav(&["trial", "--checkpoint", c, "--targets", "P1", "--runs", "1", "--ensemble", "0.2"]);
    assert!(!good && err.contains("horizon"), "a horizon-1 policy has nothing to ensemble: {err}");
    let out = ok(&["eval", "--checkpoint", pc, "--data", d, "--split", "episode", "--stride", "4"]);
    assert!(out.contains("| DINO-CVA | Translation |"), "{out}");
    let out = ok(&["trial", "--checkpoint", pc, "--targets", "P1", "--runs", "1", "--timeout-s", "2", "--out", tmp.path().join("pos-trials").to_str().unwrap()]);
    assert!(out.contains("| P1 | 1 |"), "{out}");
    // The depth also as waves, fine-tuned from it (their projection starts
    // at zero): trains, says so, drives; a fine-tune of it without them, and
    // waves without the positions, are refused.
    let waves = tmp.path().join("waves");
    let mut args = vec!["train"];
    args.extend(common);
    // The waves' projection at its own learning rate.
    args.extend(["--positions", "--horizon", "3", "--first-weight", "2", "--mlp", "24,12", "--goal-skip", "--depth-waves", "4", "--new-lr", "2e-3", "--init", pc, "--out", waves.to_str().unwrap(), "--epochs", "1"]);
    ok(&args);
    let toml = std::fs::read_to_string(waves.join("policy.toml")).unwrap();
    assert!(toml.contains("depth_waves = 4") && toml.contains("new_lr = 0.002"), "{toml}");
    assert!(ok(&["inspect", waves.to_str().unwrap()]).contains("depth waves"));
    let out = ok(&["trial", "--checkpoint", waves.to_str().unwrap(), "--targets", "P1", "--runs", "1", "--timeout-s", "2"]);
    assert!(out.contains("| P1 | 1 |"), "{out}");
    let mut args = vec!["train"];
    args.extend(common);
    let back = tmp.path().join("no-waves");
    args.extend(["--positions", "--horizon", "3", "--first-weight", "2", "--mlp", "24,12", "--goal-skip", "--init", waves.to_str().unwrap(), "--out", back.to_str().unwrap(), "--epochs", "1"]);
    let (good, _, err) = cathnav(&args);
    assert!(!good && err.contains("--depth-waves 4"), "{err}");
    let mut args = vec!["train"];
    args.extend(common);
    args.extend(["--depth-waves", "4", "--out", back.to_str().unwrap(), "--epochs", "1"]);
    let (good, _, err) = cathnav(&args);
    assert!(!good && err.contains("--positions"), "{err}");
    // A fine-tune that adds nothing has nothing for --new-lr.
    let mut args = vec!["train"];
    args.extend(common);
    args.extend(["--positions", "--horizon", "3", "--first-weight", "2", "--mlp", "24,12", "--goal-skip", "--depth-waves", "4", "--new-lr", "2e-3", "--init", waves.to_str().unwrap(), "--out", back.to_str().unwrap(), "--epochs", "1"]);
    let (good, _, err) = cathnav(&args);
    assert!(!good && err.contains("--new-lr") && err.contains("adds nothing"), "{err}");
    // A window at 10 fps of the 30 fps recordings: frames three ticks
    // apart, the policy planning 6 ticks; it evaluates and drives.
    let slow = tmp.path().join("ten-fps");
    let mut args = vec!["train"];
    args.extend(common);
    args.extend(["--window-fps", "10", "--horizon", "6", "--out", slow.to_str().unwrap(), "--epochs", "1", "--lr", "2e-3"]);
    ok(&args);
    assert!(ok(&["inspect", slow.to_str().unwrap()]).contains("at 10 fps"));
    let out = ok(&["trial", "--checkpoint", slow.to_str().unwrap(), "--targets", "P1", "--runs", "1", "--timeout-s", "2"]);
    assert!(out.contains("| P1 | 1 |") && out.contains("plans 10.0 per second"), "{out}");
    let out = ok(&["eval", "--checkpoint", slow.to_str().unwrap(), "--data", d, "--split", "episode", "--stride", "4"]);
    assert!(out.contains("| DINO-CVA | Translation |"), "{out}");
    // Free-running as it drives: a plan per window frame, its first 3
    // commands the states of the ticks up to the next; at the bifurcations too.
    let out = ok(&["eval", "--checkpoint", slow.to_str().unwrap(), "--data", d, "--split", "episode", "--stride", "4", "--free-running", "--ablations"]);
    assert!(out.contains("free-running (outputs fed back as states)") && out.contains("| DINO-CVA | free-running |"), "{out}");
    // A window at 10 fps planning 1 command cannot fill the 3 ticks between its frames.
    let short = tmp.path().join("ten-fps-one");
    let mut args = vec!["train"];
    args.extend(common);
    args.extend(["--window-fps", "10", "--out", short.to_str().unwrap(), "--epochs", "1"]);
    ok(&args);
    let (good, _, err) = cathnav(&["eval", "--checkpoint", short.to_str().unwrap(), "--data", d, "--split", "episode", "--free-running"]);
    assert!(!good && err.contains("free-running") && err.contains("10 fps") && err.contains("--horizon 3"), "{err}");
    let seven = tmp.path().join("seven");
    let mut args = vec!["train"];
    args.extend(common);
    args.extend(["--window-fps", "7", "--out", seven.to_str().unwrap(), "--epochs", "1"]);
    let (good, _, err) = cathnav(&args);
    assert!(!good && err.contains("--window-fps 7") && err.contains("whole multiple"), "{err}");
    // A plan of 6 replanned every 3 ticks in lockstep; R not a multiple of the window's step is refused.
    let out = ok(&["trial", "--checkpoint", pc, "--targets", "P1", "--runs", "1", "--timeout-s", "2", "--replan-every", "3"]);
    assert!(out.contains("plans 10.0 per second"), "{out}");
    let (good, _, err) = cathnav(&["trial", "--checkpoint", slow.to_str().unwrap(), "--targets", "P1", "--runs", "1", "--replan-every", "4"]);
    assert!(!good && err.contains("multiple"), "{err}");

    let refused = tmp.path().join("y");
    let mut args = vec!["train"];
    args.extend(common);
    args.extend(["--positions", "--model", "lstm", "--out", refused.to_str().unwrap(), "--epochs", "1"]);
    let (good, _, err) = cathnav(&args);
    assert!(!good && err.contains("--positions") && err.contains("LSTM"), "{err}");

    // A dataset without a validation split for the scenario protocol: one clear error.
    let (good, _, err) = cathnav(&["train", "--data", d, "--split", "scenario", "--preset", "small", "--out", tmp.path().join("x").to_str().unwrap()]);
    assert!(!good && err.contains("P5"), "{err}");
}

/// Issue 41, two stages through the binary: a perception records the
/// anatomies that trained it; `show-perception` says whether its test
/// anatomies are among them (a folder's `splits.toml` can make them so:
/// in-sample), and `train` on its tokens notes a head trained on the
/// perception's own anatomies, whose tokens are cleaner than any new
/// anatomy's (manual/results.md, s100).
#[test]
fn a_perception_records_its_anatomies_and_a_head_on_them_is_told() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let d = data.to_str().unwrap();
    ok(&["sim", "generate", "--episodes", "1", "--targets", "P1", "--anatomies", "0..4", "--seed", "5", "--out", d]);
    let p = tmp.path().join("p");
    ok(&["train-perception", "--data", d, "--split", "anatomy", "--epochs", "1", "--channels", "4", "--frame-step", "12", "--out", p.to_str().unwrap()]);
    let toml = std::fs::read_to_string(p.join("perception.toml")).unwrap();
    assert!(toml.contains("trained_on = [\n    0,\n    1,\n    2,\n]") || toml.contains("trained_on = [0, 1, 2]"), "{toml}");
    let png = tmp.path().join("seen.png");
    let out = ok(&["show-perception", "--data", d, "--perception", p.to_str().unwrap(), "--out", png.to_str().unwrap()]);
    assert!(out.contains("anatomies it never trained on"), "{out}");
    // The same frames, a test part the perception trained on.
    let inside = tmp.path().join("inside");
    std::fs::create_dir(&inside).unwrap();
    std::os::unix::fs::symlink(&data, inside.join("base")).unwrap();
    std::fs::write(inside.join("splits.toml"), "[anatomy]\nval = \"4\"\ntest = \"1..2\"\n").unwrap();
    let out = ok(&["show-perception", "--data", inside.to_str().unwrap(), "--perception", p.to_str().unwrap(), "--out", tmp.path().join("in.png").to_str().unwrap(), "--force"]);
    assert!(out.contains("anatomies 1..2 of them trained it: seen in-sample"), "{out}");
    let enc = format!("perception:{}", p.display());
    let out = ok(&["train", "--data", d, "--split", "anatomy", "--preset", "demo", "--encoder", &enc, "--window-stride", "16", "--val-stride", "32", "--threads", "2", "--epochs", "1", "--out", tmp.path().join("head").to_str().unwrap()]);
    assert!(out.contains("note: 3 of the head's training anatomies (0..2) also trained the perception"), "{out}");
}

/// A recipe (manual/recipes.md): the steps it stands for run in order into
/// its folder; a flag overrides its key, and its first training is the one
/// the same flags train; a killed recipe resumes at its step; the seeds that
/// report choose nothing; the policy carries its recipe.
#[test]
fn a_recipe_trains_as_its_flags_do_chooses_on_its_own_seeds_and_resumes_after_a_kill() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let d = data.to_str().unwrap();
    ok(&["sim", "generate", "--episodes", "2", "--targets", "P1", "--seed", "3", "--out", d]);
    let flags = tmp.path().join("flags");
    ok(&["train", "--data", d, "--split", "episode", "--preset", "small", "--window-stride", "4", "--val-stride", "4", "--threads", "2", "--epochs", "2", "--lr", "2e-3", "--out", flags.to_str().unwrap()]);

    // A window at 10 fps (every third tick) on a cache of every frame: its
    // windows' newest frames fall between the window's frames too; a cache
    // step that does not divide the window's is refused.
    let fine = tmp.path().join("fine");
    let mut args = vec!["train", "--data", d, "--split", "episode", "--preset", "small", "--window-stride", "4", "--val-stride", "4", "--epochs", "1", "--window-fps", "10", "--out", fine.to_str().unwrap()];
    let (good, _, err) = cathnav(&[args.as_slice(), &["--cache-step", "2"]].concat());
    assert!(!good && err.contains("--cache-step 2") && err.contains("a divisor of 3"), "{err}");
    args.extend(["--cache-step", "1"]);
    let (good, out, err) = cathnav(&args);
    assert!(good && !err.contains("encodes every"), "{out}\n{err}");

    let recipe = tmp.path().join("tour.toml");
    let text = r#"
name = "test tour"
[data]
split = "episode"
[[data.generate]]
episodes = 2
targets = "P1"
seed = 3
[model]
preset = "small"
[schedule]
epochs = 1
lr = 2e-3
window_stride = 4
val-stride = 4
[[round]]
rollouts = [{ targets = "missed", runs = 1, seed = 101, timeout_s = 2 }]
train = { epochs = 1 }
average = true
[choose]
seeds = [7]
targets = "P1"
timeout_s = 2
[report]
seeds = [301]
runs = 1
targets = "P1"
timeout_s = 2
"#;
    std::fs::write(&recipe, text).unwrap();
    let r = recipe.to_str().unwrap();
    let work = tmp.path().join("work");
    let w = work.to_str().unwrap();
    // A dry run lists the steps' commands and runs nothing.
    let out = ok(&["train", "--recipe", r, "--out", w, "--dry-run"]);
    assert!(out.contains("9 steps into") && out.contains("r1-rollouts-1 (rollouts): cathnav trial --checkpoint") && out.contains("(those missed on the choosing seeds)"), "{out}");
    assert!(!work.exists(), "a dry run writes nothing");
    // Killed while it trains its base: it resumes there, the steps before it not run again.
    let mut child = Command::new(env!("CARGO_BIN_EXE_cathnav")).args(["train", "--recipe", r, "--out", w, "--epochs", "2"]).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
    let state = work.join("recipe-state.json");
    let t0 = std::time::Instant::now();
    while !std::fs::read_to_string(&state).is_ok_and(|s| s.contains("gen-1")) && t0.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!work.join("policy").exists(), "killed before its end");
    let (good, out, err) = cathnav(&["train", "--recipe", r, "--out", w, "--epochs", "2"]);
    assert!(good, "{out}\n{err}");
    assert!(err.contains("step 1 of ") && err.contains("gen-1: done"), "the demonstrations are not made again:\n{err}");
    // The override (--epochs 2 over the recipe's 1) reached the base, which the same flags trained alike.
    let weights = |dir: &Path| std::fs::read(dir.join("policy.safetensors")).unwrap();
    assert!(weights(&work.join("base")) == weights(&flags), "a recipe and the flags it replaces train the same weights");
    // Every step ran: the round's rollouts, fine-tune, average and choices, the report.
    for dir in ["demos/r1-rollouts-1", "r1", "r1-avg", "trials/choose-base-s7", "trials/choose-r1-s7", "trials/choose-r1-avg-s7", "report/lockstep-s301", "policy"] {
        assert!(work.join(dir).is_dir(), "{dir} is missing");
    }
    // The seeds that choose never report and those that report never choose.
    let st: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    let choices = st["choices"].as_array().unwrap();
    assert_eq!(choices.len(), 1, "{st}");
    assert_eq!(choices[0]["seeds"], serde_json::json!([7]));
    assert!(!std::fs::read_dir(work.join("trials")).unwrap().any(|e| e.unwrap().file_name().to_string_lossy().contains("s301")), "a reporting seed chose");
    let report = std::fs::read_to_string(work.join("report.md")).unwrap();
    assert!(report.contains("Seeds that choose: 7") && report.contains("Seeds that report: 301") && report.contains("| r1 | 7 | r1-avg |"), "{report}");
    assert!(report.contains("lockstep, seeds 301:") && report.contains("of 1 runs reached"), "{report}");
    // inspect on the work folder says where the recipe stands.
    let out = ok(&["inspect", w]);
    assert!(out.contains("9 of 9 steps done") && out.contains("finished: the policy") && out.contains("round r1 on seeds 7: base 0 of 1") && out.contains("r1-avg goes on"), "{out}");
    // The policy carries its recipe, as resolved (the override in it); inspect says so.
    let kept = std::fs::read_to_string(work.join("policy/recipe.toml")).unwrap();
    assert!(kept.contains("epochs = 2"), "{kept}");
    let out = ok(&["inspect", work.join("policy").to_str().unwrap()]);
    assert!(out.contains("recipe: test tour") && out.contains("chosen on seeds 7; reported on seeds 301"), "{out}");
    // Run once more: nothing to do; with another override it is another recipe, refused.
    let (good, _, err) = cathnav(&["train", "--recipe", r, "--out", w, "--epochs", "2"]);
    assert!(good && !err.contains("so far"), "{err}");
    let (good, _, err) = cathnav(&["train", "--recipe", r, "--out", w]);
    assert!(!good && err.contains("another recipe") && err.contains("epochs"), "{err}");

    // A real rig's round: a recipe that starts from a policy and trains on
    // recorded folders (the console's takeovers), with nothing to choose or report.
    let rig = tmp.path().join("rig.toml");
    let start = work.join("policy");
    std::fs::write(
        &rig,
        format!("name = \"rig\"\nstart = \"{}\"\n[data]\nsplit = \"episode\"\n[model]\npreset = \"small\"\n[schedule]\nwindow_stride = 4\nval_stride = 4\n[[round]]\nrecorded = [\"{d}\"]\ntrain = {{ epochs = 1 }}\n", start.display()),
    )
    .unwrap();
    let rig_out = tmp.path().join("rig");
    let (good, out, err) = cathnav(&["train", "--recipe", rig.to_str().unwrap(), "--out", rig_out.to_str().unwrap()]);
    assert!(good, "{out}\n{err}");
    assert!(std::fs::read_link(rig_out.join("demos/r1-rec-1")).is_ok_and(|l| l == std::fs::canonicalize(&data).unwrap()), "the recorded folder is linked in");
    let toml = std::fs::read_to_string(rig_out.join("policy/policy.toml")).unwrap();
    assert!(toml.contains(&format!("init = \"{}\"", start.display())), "the round fine-tuned the start: {toml}");
    assert!(!rig_out.join("report").exists() && std::fs::read_to_string(rig_out.join("report.md")).unwrap().contains("Seeds that report: none"));

    // A reporting seed that chooses is refused before anything runs, naming the file.
    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, text.replace("seeds = [301]", "seeds = [7]")).unwrap();
    let fresh = tmp.path().join("fresh");
    let (good, _, err) = cathnav(&["train", "--recipe", bad.to_str().unwrap(), "--out", fresh.to_str().unwrap()]);
    assert!(!good && err.contains("bad.toml") && err.contains("[report] seed 7 is also a choosing seed"), "{err}");
    assert!(!fresh.exists());
    // A key a command does not have is named with its table, before anything runs.
    std::fs::write(&bad, text.replace("timeout_s = 2\n[report]", "timeout_s = 2\nwings = 3\n[report]")).unwrap();
    let (good, _, err) = cathnav(&["train", "--recipe", bad.to_str().unwrap(), "--out", fresh.to_str().unwrap()]);
    assert!(!good && err.contains("bad.toml") && err.contains("[choose]") && err.contains("`wings`"), "{err}");
    assert!(!fresh.exists());
}

/// The recipes the repository ships (the README's tour among them) stay
/// valid as the flags change: every key parses as its command's flag, the
/// reporting seeds choose nothing, and a dry run writes nothing.
#[test]
fn every_recipe_in_the_repository_passes_its_dry_run_and_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut recipes: Vec<_> = std::fs::read_dir(root.join("recipes")).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|x| x == "toml")).collect();
    recipes.sort();
    assert!(recipes.iter().any(|p| p.ends_with("tour.toml")), "the README's tour recipe is missing: {recipes:?}");
    for recipe in &recipes {
        let out = tmp.path().join(recipe.file_stem().unwrap());
        let (ok, stdout, stderr) = cathnav(&["train", "--recipe", recipe.to_str().unwrap(), "--out", out.to_str().unwrap(), "--dry-run"]);
        assert!(ok, "{}: the dry run failed:\n{stdout}\n{stderr}", recipe.display());
        assert!(stdout.contains("report-"), "{}: the dry run lists no report step:\n{stdout}", recipe.display());
        assert!(!out.exists(), "{}: the dry run wrote {}", recipe.display(), out.display());
    }
}
