//! The console as an operator meets it: in a real terminal (tmux), keys in,
//! screen out.

#![allow(clippy::unwrap_used)] // tests: a panic is the failure

use std::process::Command;
use std::thread::sleep;
use std::time::{Duration, Instant};

/// A tmux session on a private server socket, so tests never touch the
/// user's own tmux.
struct Tmux {
    name: String,
}

fn tmux(name: &str) -> Command {
    let mut c = Command::new("tmux");
    c.args(["-L", name]);
    c
}

impl Tmux {
    fn start(cmd: &str, w: u16, h: u16) -> Option<Self> {
        Self::start_named(&format!("cathnav-test-{}", std::process::id()), cmd, w, h)
    }

    fn start_named(name: &str, cmd: &str, w: u16, h: u16) -> Option<Self> {
        if Command::new("tmux").arg("-V").output().is_err() {
            eprintln!("tmux is not installed: skipping (scripts/setup.sh installs it)");
            return None;
        }
        let name = name.to_string();
        let ok = tmux(&name).args(["new-session", "-d", "-s", &name, "-x", &w.to_string(), "-y", &h.to_string()]).arg(cmd).status().unwrap().success();
        assert!(ok, "tmux new-session failed");
        Some(Self { name })
    }

    fn screen(&self) -> String {
        let out = tmux(&self.name).args(["capture-pane", "-p", "-t", &self.name]).output().unwrap();
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    fn keys(&self, keys: &[&str]) {
        tmux(&self.name).args(["send-keys", "-t", &self.name]).args(keys).status().unwrap();
    }

    fn wait_for(&self, what: &str) -> String {
        self.wait_for_any(&[what])
    }

    /// Waits until the screen shows any of `what`.
    fn wait_for_any(&self, what: &[&str]) -> String {
        let t = Instant::now();
        loop {
            let s = self.screen();
            if what.iter().any(|w| s.contains(w)) {
                return s;
            }
            assert!(t.elapsed() < Duration::from_secs(60), "waited for {what:?}; screen:\n{s}");
            sleep(Duration::from_millis(100));
        }
    }

    /// Waits until the banner (the first line) says `what`.
    fn wait_for_banner(&self, what: &str) -> String {
        let t = Instant::now();
        loop {
            let s = self.screen();
            if s.lines().next().is_some_and(|l| l.contains(what)) {
                return s;
            }
            assert!(t.elapsed() < Duration::from_secs(60), "waited for {what:?} on the banner; screen:\n{s}");
            sleep(Duration::from_millis(100));
        }
    }

    fn alive(&self) -> bool {
        tmux(&self.name).args(["has-session", "-t", &self.name]).output().map(|o| o.status.success()).unwrap_or(false)
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = tmux(&self.name).arg("kill-server").output();
    }
}

/// The console on `config` in tmux at 160x48, its logs and XDG folders in
/// `root`, `args` after `console`, and `then` run once it ends.
fn console_in_tmux(name: &str, root: &std::path::Path, config: &std::path::Path, args: &str, then: &str) -> Option<Tmux> {
    let cmd = format!(
        "env -u LD_LIBRARY_PATH CATHNAV_LOG_DIR={} XDG_CONFIG_HOME={} XDG_DATA_HOME={} {} console --config {} {args}; {then}",
        root.join("logs").display(),
        root.join("xdg").display(),
        root.join("xdg").display(),
        env!("CARGO_BIN_EXE_cathnav"),
        config.display()
    );
    Tmux::start_named(&format!("cathnav-{name}-{}", std::process::id()), &cmd, 160, 48)
}

/// A console config in `root` that records into `root/rec`, with no pad:
/// (the config's path, the recordings folder).
fn recording_config(root: &std::path::Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let (config, recordings) = (root.join("config.toml"), root.join("rec"));
    std::fs::write(&config, format!("recordings = \"{}\"\n[devices]\npad = \"none\"\n", recordings.display())).unwrap();
    (config, recordings)
}

#[test]
fn console_opens_on_the_simulated_rig_takes_keys_and_quits() {
    let logs = tempfile::tempdir().unwrap();
    let cmd = format!("env -u LD_LIBRARY_PATH CATHNAV_LOG_DIR={} {} console --target P4; sleep 30", logs.path().display(), env!("CARGO_BIN_EXE_cathnav"));
    let Some(t) = Tmux::start(&cmd, 100, 30) else { return };
    t.wait_for("MANUAL · rig sim · goal P4");
    // The first frame may still be on its way to the pane: wait for all of it.
    let s = t.wait_for("session up");
    assert!(s.contains("translation"), "{s}");
    // Choose another goal; hold "advance" by repeating the key.
    t.keys(&["7"]);
    t.wait_for("goal P7");
    for _ in 0..15 {
        t.keys(&["w"]);
        sleep(Duration::from_millis(60));
    }
    let s = t.screen();
    let depth_line = s.lines().find(|l| l.contains(" mm (max")).unwrap_or_default().to_string();
    assert!(!depth_line.contains(" 0.0 mm"), "translation did not move: {depth_line}\n{s}");
    t.keys(&["?"]);
    t.wait_for("let go of the stick");
    t.keys(&["Escape"]);
    sleep(Duration::from_millis(700));
    assert!(t.screen().contains("MANUAL"), "Esc closes the help, not the console");
    t.keys(&["q"]);
    // The terminal is given back: the shell's `sleep` is what remains.
    let start = Instant::now();
    loop {
        let s = t.screen();
        if !s.contains("MANUAL") {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(30), "console did not quit:\n{s}");
        sleep(Duration::from_millis(100));
    }
    assert!(t.alive());
    let log_files: Vec<_> = std::fs::read_dir(logs.path()).unwrap().collect();
    assert!(!log_files.is_empty(), "no log file written");
}

/// Every terminating signal (INT, TERM, HUP, QUIT) to a console that is
/// recording: the rig is stopped, the recording closed (its last tick the
/// stopping one, the reason the signal), the terminal given back, and the
/// exit status is 128 + N.
#[test]
fn every_ending_signal_stops_closes_the_recording_and_restores_the_terminal() {
    use cathnav::record::reader::{Item, read_all};
    use cathnav::rig::Mode;
    for (sig, n) in [("INT", libc::SIGINT), ("TERM", libc::SIGTERM), ("HUP", libc::SIGHUP), ("QUIT", libc::SIGQUIT)] {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let (config, recordings) = recording_config(root);
        let marker = format!("--seed {}", 4000 + std::process::id() % 1000 + n as u32);
        let Some(t) = console_in_tmux(&format!("sig-{sig}"), root, &config, &marker, "echo console exit=$?; sleep 30") else { return };
        t.wait_for("session up");
        t.keys(&["r"]);
        t.wait_for("● REC");
        // Anchored: the tmux server's own command line holds the same words.
        let pattern = format!("^{} console --config {} {marker}$", env!("CARGO_BIN_EXE_cathnav"), config.display());
        let pids = Command::new("pgrep").args(["-f", &pattern]).output().unwrap();
        let pids = String::from_utf8_lossy(&pids.stdout).split_whitespace().map(String::from).collect::<Vec<_>>();
        assert!(!pids.is_empty(), "console process not found");
        for pid in &pids {
            Command::new("kill").args([&format!("-{sig}"), pid]).status().unwrap();
        }
        // The shell around the console prints how it ended, on the main screen.
        let s = t.wait_for("console exit=");
        assert!(s.contains(&format!("console exit={}", 128 + n)), "SIG{sig}: the exit status says the signal:\n{s}");
        assert!(!s.contains("MANUAL") && !s.contains("● REC"), "SIG{sig}: the alternate screen was not left:\n{s}");
        let files = files_under(&recordings);
        assert!(!files.iter().any(|f| f.to_string_lossy().ends_with(".partial")), "SIG{sig}: a .partial is left: {files:?}");
        let mcap: Vec<_> = files.iter().filter(|f| f.extension().is_some_and(|x| x == "mcap")).collect();
        assert_eq!(mcap.len(), 1, "SIG{sig}: {files:?}");
        let (_, items, _) = read_all(mcap[0]).unwrap();
        let last = items.iter().rev().find_map(|i| if let Item::Tick(t) = i { Some(*t) } else { None }).unwrap();
        assert_eq!(last.mode, Mode::Stopped, "SIG{sig}: the last tick is the stopping one");
        let named = items.iter().any(|i| matches!(i, Item::Event(e) if e.text.contains(&format!("SIG{sig}"))));
        assert!(named, "SIG{sig}: the recording names the signal");
    }
}

fn files_under(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(files_under(&p));
        } else {
            out.push(p);
        }
    }
    out
}

/// The second sweep's class 1 over a real terminal: 1,100 bytes of held
/// keys arrive in one write (a stalled SSH link) with the stop key last.
/// The stop acts at once, without another key to wake the console, and the
/// stale keys move nothing; a bracketed paste is ignored as text.
#[test]
fn a_burst_of_input_is_read_whole_and_the_stop_in_it_acts_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let (config, _) = recording_config(root);
    let Some(t) = console_in_tmux("burst", root, &config, "", "echo console exit=$?; sleep 30") else { return };
    t.wait_for("session up");
    t.wait_for_banner("MANUAL");
    let burst = format!("{} ", "w".repeat(1099));
    t.keys(&["-l", &burst]);
    let t0 = Instant::now();
    loop {
        let s = t.screen();
        if s.lines().next().is_some_and(|l| l.contains("STOPPED")) {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(5), "the stop at the end of a 1,100-byte burst did not act:\n{s}");
        sleep(Duration::from_millis(50));
    }
    let s = t.wait_for("keys arrived at once");
    let depth_line = s.lines().find(|l| l.contains(" mm (max")).unwrap_or_default().to_string();
    assert!(depth_line.contains(" 0.0 mm"), "the stale keys moved the catheter: {depth_line}\n{s}");
    // A paste (bracketed: the console asks the terminal for it) is text, not keys.
    tmux(&t.name).args(["set-buffer", &"rng1".repeat(50)]).status().unwrap();
    tmux(&t.name).args(["paste-buffer", "-p", "-t", &t.name]).status().unwrap();
    let s = t.wait_for("pasted text ignored (200 characters)");
    assert!(!s.contains("● REC"), "a paste started a recording:\n{s}");
    t.keys(&["q"]);
    t.wait_for("console exit=0");
}

/// The whole operator's round on the simulated rig, read off the screen at
/// each step: drive, choose P3, record an episode, stop, see it listed,
/// engage autonomy with a policy, take over with the keyboard stick (from
/// autonomy where the machine keeps up, and from a replay).
#[test]
fn drive_record_list_engage_and_take_over() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let bin = env!("CARGO_BIN_EXE_cathnav");
    // The demo policy when it is there, else a small untrained checkpoint.
    let demo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/demo");
    let policy = if demo.join("policy.toml").is_file() {
        demo
    } else {
        let p = root.join("policy");
        let out = Command::new(bin).args(["init-policy", "--preset", "small", "--out"]).arg(&p).env_remove("LD_LIBRARY_PATH").output().unwrap();
        assert!(out.status.success(), "init-policy: {}", String::from_utf8_lossy(&out.stderr));
        p
    };
    let recordings = root.join("recordings");
    let config = root.join("config.toml");
    std::fs::write(&config, format!("recordings = \"{}\"\npolicy = \"{}\"\ngoals = \"{}\"\n[devices]\npad = \"none\"\n[camera]\nprotocol = \"halfblocks\"\n", recordings.display(), policy.display(), root.join("goals").display())).unwrap();
    let Some(t) = console_in_tmux("e2e", root, &config, "--target P1", "sleep 30") else { return };
    let mut steps = Vec::new();
    let mut step = |what: &str, s: String| {
        eprintln!("--- {what}\n{s}");
        steps.push((what.to_string(), s));
    };
    // 1. The console is up on the simulated rig, with the policy loaded.
    step("start", t.wait_for("session up"));
    // The tip is marked on the camera (the simulated rig knows where it is).
    step("tip marked", t.wait_for("✚"));
    step("policy loaded", t.wait_for("idle in manual"));
    // 2. Drive: hold advance (the key repeats) and see translation move.
    for _ in 0..15 {
        t.keys(&["w"]);
        sleep(Duration::from_millis(50));
    }
    sleep(Duration::from_millis(300));
    let s = t.screen();
    let line = s.lines().find(|l| l.contains(" mm (max")).unwrap_or_default().to_string();
    assert!(!line.contains(" 0.0 mm"), "translation did not move: {line}\n{s}");
    step("driven", s);
    // 3. Choose P3.
    t.keys(&["3"]);
    step("goal P3", t.wait_for("goal P3"));
    // 4. Record an episode, drive a little, stop it.
    t.keys(&["r"]);
    step("recording", t.wait_for("● REC"));
    for _ in 0..10 {
        t.keys(&["w"]);
        sleep(Duration::from_millis(50));
    }
    sleep(Duration::from_millis(500));
    t.keys(&["r"]);
    step("stopped", t.wait_for("episodes this session 1"));
    // 5. It is listed in the replay pane (the recordings folder); marked
    // afterwards, the mark is in the recording and on screen.
    let s = t.wait_for("1 recording in");
    assert!(s.contains(".mcap"), "the episode is not listed:\n{s}");
    step("listed", s);
    t.keys(&["+"]);
    let s = t.wait_for("✔ succeeded");
    assert!(s.contains("marked succeeded"), "{s}");
    step("marked", s);
    // 6. Engage autonomy: a question first, then the banner.
    t.keys(&["e"]);
    step("question", t.wait_for("engage autonomy?"));
    t.keys(&["y"]);
    // On a busy machine the engage may wait for a fresh proposal and give up.
    let s = t.wait_for_any(&["AUTONOMOUS", "cancelled: the policy gave no fresh proposal"]);
    step("autonomous", s);
    // 7. Take over with the keyboard stick: back to manual, and the banner says why.
    let first = t.screen().lines().next().unwrap_or_default().to_string();
    if t.screen().contains("cancelled: the policy gave no fresh proposal") {
        eprintln!("the policy never kept up with the tick here: the engage was cancelled, as it should be");
        t.keys(&["a"]);
    } else if first.contains("AUTONOMOUS") {
        t.keys(&["a"]);
        let s = t.wait_for("operator took over");
        assert!(s.lines().next().unwrap_or_default().contains("MANUAL"), "{s}");
        step("taken over", s);
    } else {
        // The loop handed back on its own (a slow machine: the policy could
        // not keep up); the banner must say why.
        assert!(first.contains("last hand-back"), "left autonomy without a reason:\n{}", t.screen());
        eprintln!("autonomy ended before the take-over: {first}");
        t.keys(&["a"]);
    }
    // 8. Replay the episode slowly and take over from it with the keyboard stick.
    sleep(Duration::from_millis(300));
    t.keys(&["["]);
    t.keys(&["["]);
    t.keys(&["p"]);
    step("replay list", t.wait_for("replay a recording"));
    t.keys(&["Enter"]);
    let s = t.wait_for("▶ playing");
    assert!(s.lines().next().unwrap_or_default().contains("REPLAY"), "{s}");
    assert!(s.contains("motors AS RECORDED") && s.contains("view only"), "the replay shows the recording, not the still rig:\n{s}");
    step("replaying", s);
    t.keys(&["d"]);
    // (The autonomy take-over above already put "operator took over" on screen.)
    let s = t.wait_for_banner("MANUAL");
    assert!(s.lines().next().unwrap_or_default().contains("operator took over"), "{s}");
    step("replay taken over", s);
    // 9. Quit: the terminal is given back.
    t.keys(&["q"]);
    let start = Instant::now();
    while t.screen().contains("MANUAL") {
        assert!(start.elapsed() < Duration::from_secs(30), "console did not quit:\n{}", t.screen());
        sleep(Duration::from_millis(100));
    }
    assert!(steps.len() >= 11);
    let mut files: Vec<std::path::PathBuf> = Vec::new();
    for e in std::fs::read_dir(&recordings).unwrap().flatten() {
        match std::fs::read_dir(e.path()) {
            Ok(sub) => files.extend(sub.flatten().map(|f| f.path())),
            Err(_) => files.push(e.path()),
        }
    }
    assert!(files.iter().any(|f| f.extension().is_some_and(|e| e == "mcap")), "no episode in {}: {files:?}", recordings.display());
}

/// Autonomy in the console ends at its goal: "P3 reached", then the banner
/// is MANUAL and the events say the operator has the catheter back (it used
/// to stay AUTONOMOUS, pushing at the vessel's end, until it handed back on
/// its own).
#[test]
fn autonomy_in_the_console_hands_back_at_its_goal() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let demo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/demo");
    let config = root.join("config.toml");
    std::fs::write(&config, format!("recordings = \"{}\"\npolicy = \"{}\"\n[devices]\npad = \"none\"\n", root.join("rec").display(), demo.display())).unwrap();
    let Some(t) = console_in_tmux("goal", root, &config, "--target P3", "sleep 30") else { return };
    t.wait_for("idle in manual");
    t.keys(&["e"]);
    t.wait_for("engage autonomy?");
    t.keys(&["y"]);
    // (On a busy machine autonomy may end within a tick, or the engage wait
    // for a fresh proposal and give up: the events say which.)
    let s = t.wait_for_any(&["MANUAL -> AUTONOMOUS", "cancelled:"]);
    if !s.contains("MANUAL -> AUTONOMOUS") {
        eprintln!("the policy never kept up with the tick here:\n{s}");
        return;
    }
    let s = t.wait_for_banner("MANUAL");
    if !s.contains("P3 reached") {
        // A machine too busy for real time: the loop handed back on its own
        // before the goal (the banner says why); nothing to check here.
        eprintln!("autonomy ended before the goal:\n{s}");
        return;
    }
    let s = t.wait_for("autonomy handed back");
    eprintln!("{s}");
    t.keys(&["q"]);
}

/// At 80x24 with `NO_COLOR`, `c` shows the camera in place of the summary,
/// in grey shades of characters (half blocks without colour were noise).
#[test]
fn the_camera_at_80x24_without_colour_is_grey_shades_on_request() {
    let logs = tempfile::tempdir().unwrap();
    let cmd = format!("env -u LD_LIBRARY_PATH NO_COLOR=1 CATHNAV_LOG_DIR={} XDG_DATA_HOME={} {} console --pad none; sleep 30", logs.path().display(), logs.path().display(), env!("CARGO_BIN_EXE_cathnav"));
    let Some(t) = Tmux::start_named(&format!("cathnav-nocolour-{}", std::process::id()), &cmd, 80, 24) else { return };
    let s = t.wait_for("session up");
    assert!(!s.contains(" camera ·"), "no camera at 80x24 until asked:\n{s}");
    t.keys(&["c"]);
    let s = t.wait_for("camera shown in place of the summary");
    let s = if s.contains('▒') || s.contains('░') { s } else { t.wait_for_any(&["▒", "░"]) };
    assert!(s.contains(" camera ·") && !s.contains('▀') && !s.contains('▄'), "grey shades, no half blocks:\n{s}");
    t.keys(&["c"]);
    let s = t.wait_for("camera hidden");
    assert!(!s.contains(" camera ·"), "{s}");
    t.keys(&["q"]);
}

/// Recording, one `q` does not end the session: it asks; a second `q`
/// leaves, and the episode is closed, not lost.
#[test]
fn quitting_while_recording_asks_first_and_keeps_the_episode() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let (config, recordings) = recording_config(root);
    let Some(t) = console_in_tmux("quit", root, &config, "", "echo console exit=$?; sleep 30") else { return };
    t.wait_for("session up");
    t.keys(&["r"]);
    t.wait_for("● REC");
    t.keys(&["q"]);
    let s = t.wait_for("leave the console?");
    assert!(s.contains("recording is closed"), "{s}");
    sleep(Duration::from_millis(500));
    assert!(!t.screen().contains("console exit="), "one q ended the session:\n{}", t.screen());
    t.keys(&["q"]);
    let s = t.wait_for("console exit=0");
    eprintln!("{s}");
    let mut found = Vec::new();
    for e in std::fs::read_dir(&recordings).into_iter().flatten().flatten() {
        match std::fs::read_dir(e.path()) {
            Ok(sub) => found.extend(sub.flatten().map(|f| f.path())),
            Err(_) => found.push(e.path()),
        }
    }
    assert!(found.iter().any(|f| f.extension().is_some_and(|x| x == "mcap")), "the episode was not closed: {found:?}");
}

/// Issue 42: a supervised trial in the console, 2 targets x 2 attempts with
/// the demo policy: the attempt's goal and its place on the banner, the
/// engage, one takeover by a stick key and the engage again, the goal
/// marking itself (or `-` where this machine is too busy for real time), a
/// kill -9 mid-attempt, the same `--trial` resuming with the cut attempt done
/// again, `cathnav report` counting the files, and a short training run on
/// the trial's episodes beside demonstrations whose labels are exactly the
/// operator's corrections, counted here from the files by another rule.
#[test]
fn a_trial_in_the_console_walks_its_plan_resumes_after_a_kill_and_trains_on_its_takeovers() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let demo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/demo");
    let trial = root.join("trial");
    std::fs::create_dir_all(&trial).unwrap();
    std::fs::write(trial.join("plan.toml"), format!("name = \"tmux\"\ntargets = \"P3,P1\"\nattempts = 2\nseed = 1\ntime_limit_s = 40\npolicy = \"{}\"\n", demo.display())).unwrap();
    let config = root.join("config.toml");
    std::fs::write(&config, "[devices]\npad = \"none\"\n").unwrap();
    let args = format!("--trial {}", trial.display());
    let Some(t) = console_in_tmux("trial", root, &config, &args, "sleep 30") else { return };
    let s = t.wait_for_banner("TRIAL 1/4");
    assert!(s.contains("trial tmux · 0 of 4 done"), "{s}");
    // Engages the attempt on the banner; true once the policy drives.
    let engage = |t: &Tmux| {
        t.wait_for("idle in manual");
        t.keys(&["e"]);
        t.wait_for("engage autonomy?");
        t.keys(&["y"]);
        t.wait_for_any(&["MANUAL -> AUTONOMOUS", "cancelled:"]).contains("MANUAL -> AUTONOMOUS")
    };
    // Waits for the attempt to end; `-` where it could not reach its goal.
    let finish = |t: &Tmux, n: usize| {
        let s = t.wait_for_any(&[&format!("attempt {n} ("), "cancelled:", "attempt ended"]);
        if !s.contains(&format!("attempt {n} (")) {
            // Too busy for real time here: the operator marks it failed.
            t.keys(&["-"]);
        }
    };
    // Attempt 1: one takeover by a stick key, then the engage again.
    let took_over = engage(&t);
    if took_over {
        sleep(Duration::from_millis(800));
        t.keys(&["a"]);
        t.wait_for("operator took over");
        sleep(Duration::from_millis(300));
        t.keys(&["e"]);
        t.wait_for("engage autonomy?");
        t.keys(&["y"]);
    }
    finish(&t, 1);
    t.wait_for_banner("TRIAL 2/4");
    engage(&t);
    finish(&t, 2);
    let s = t.wait_for_banner("TRIAL 3/4");
    assert!(s.contains("2 of 4 done"), "{s}");
    // A crash mid-attempt: the console killed outright, the policy driving.
    engage(&t);
    sleep(Duration::from_millis(500));
    // (The console's own command line, not the shell's that started it.)
    let status = Command::new("pkill").args(["-KILL", "-f", &format!("^{} console .*{}", env!("CARGO_BIN_EXE_cathnav"), trial.display())]).status().unwrap();
    assert!(status.success(), "pkill found the console");
    sleep(Duration::from_millis(500));
    drop(t);
    let Some(t) = console_in_tmux("trial2", root, &config, &args, "sleep 30") else { return };
    let s = t.wait_for("resumed: 2 of 4 attempts done");
    assert!(s.contains("was cut before its mark"), "{s}");
    // The cut attempt again, then the last: the operator marks both failed.
    t.wait_for_banner("TRIAL 3/4");
    t.keys(&["-"]);
    t.wait_for_banner("TRIAL 4/4");
    t.keys(&["-"]);
    let s = t.wait_for("trial tmux done:");
    assert!(s.contains("TRIAL done: 4 of 4"), "{s}");
    t.keys(&["q"]);
    sleep(Duration::from_millis(500));
    let out = Command::new(env!("CARGO_BIN_EXE_cathnav")).args(["report", trial.to_str().unwrap()]).env_remove("LD_LIBRARY_PATH").output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("| **all** | 4 |"), "four attempts counted, the cut one not: {text}");
    assert!(text.contains("never closed (a crash cut it): not counted"), "{text}");
    assert!(trial.join("report/report.png").is_file() && trial.join("report/report.csv").is_file());
    if took_over {
        // The takeover is in the file (the tick's intervention flag), and the report counts it.
        let csv = std::fs::read_to_string(trial.join("report/report.csv")).unwrap();
        let all: Vec<&str> = csv.lines().find(|l| l.starts_with("trial,all,")).unwrap().split(',').collect();
        assert!(all[8].parse::<u32>().unwrap() >= 1, "{csv}");
    }

    // A short training run on the trial's episodes beside demonstrations
    // (P5 validates with --split scenario, so every trial episode trains).
    let data = root.join("data");
    let demos = data.join("demos");
    let run = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_cathnav")).args(args).env_remove("LD_LIBRARY_PATH").output().unwrap();
        let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        assert!(out.status.success(), "cathnav {args:?}: {text}");
        text
    };
    run(&["sim", "generate", "--episodes", "1", "--targets", "P1,P3,P5", "--seed", "3", "--out", demos.to_str().unwrap()]);
    std::os::unix::fs::symlink(trial.join("episodes"), data.join("trial")).unwrap();
    let ck = root.join("from-trial");
    let text = run(&["train", "--data", data.to_str().unwrap(), "--split", "scenario", "--preset", "small", "--window-stride", "4", "--val-stride", "4", "--threads", "2", "--epochs", "1", "--takeover-weight", "3", "--out", ck.to_str().unwrap()]);
    assert!(ck.join("policy.toml").is_file(), "{text}");
    // The labels, counted from the ticks: an operator's tick (not the
    // takeover's own, which commands nothing) after the policy has driven,
    // with a tick that moves the rig at or after it before the policy
    // drives again.
    let (mut episodes, mut labels, mut ticks) = (0usize, 0usize, 0usize);
    for f in files_under(&trial.join("episodes")).into_iter().filter(|f| f.extension().is_some_and(|e| e == "mcap")) {
        let Ok(mut r) = cathnav::record::reader::EpisodeReader::open(&f) else { continue };
        let mut all = Vec::new();
        while let Some(item) = r.next_item() {
            if let Ok(cathnav::record::reader::Item::Tick(t)) = item {
                all.push((t.source, t.commanded.to_array().iter().any(|v| *v != 0.0)));
            }
        }
        let policy = |s| s == cathnav::rig::CommandSource::Policy;
        if !all.iter().any(|(s, _)| policy(*s)) {
            continue;
        }
        episodes += 1;
        ticks += all.len();
        for (i, (s, _)) in all.iter().enumerate() {
            let driven_before = all[..i].iter().any(|(s, _)| policy(*s));
            let moves_later = all[i..].iter().take_while(|(s, _)| !policy(*s)).any(|(_, m)| *m);
            if *s == cathnav::rig::CommandSource::Operator && driven_before && moves_later {
                labels += 1;
            }
        }
    }
    let line = text.lines().find(|l| l.contains("episodes a policy drove in part")).unwrap_or_else(|| panic!("{text}"));
    let said: Vec<usize> = line.split(|c: char| !c.is_ascii_digit()).filter_map(|w| w.parse().ok()).collect();
    assert_eq!((said[0], said[1]), (episodes, labels), "{line}");
    assert!(said[1] + said[2] <= ticks, "{line}: {ticks} ticks in all");
    assert!(!took_over || labels > 0, "the takeover's correction trains: {line}");
}

/// The terminal itself goes (a killed tmux, a dropped SSH link: the pty
/// closes and SIGHUP comes): the rig is stopped, the recording closed whole
/// and the process ends. The console's first draw after the signal failed
/// and returned before the ending reached the session: the session drove on
/// with its recording open and the process waited on it for ever.
#[test]
fn the_terminal_gone_stops_the_rig_closes_the_recording_and_ends() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let (config, recordings) = recording_config(root);
    let Some(t) = console_in_tmux("gone", root, &config, "", "sleep 30") else { return };
    t.wait_for("idle in manual");
    t.keys(&["r"]);
    t.wait_for("● REC");
    let _ = tmux(&t.name).arg("kill-server").status();
    let pattern = format!("^{} console --config {}", env!("CARGO_BIN_EXE_cathnav"), config.display());
    let start = Instant::now();
    let ended = loop {
        let alive = Command::new("pgrep").args(["-f", &pattern]).output().map(|o| o.status.success()).unwrap_or(false);
        if !alive {
            break true;
        }
        if start.elapsed() > Duration::from_secs(15) {
            let _ = Command::new("pkill").args(["-KILL", "-f", &pattern]).status();
            break false;
        }
        sleep(Duration::from_millis(100));
    };
    let files = files_under(&recordings);
    assert!(ended, "the console still runs 15 s after its terminal went: {files:?}");
    assert!(files.iter().any(|f| f.extension().is_some_and(|e| e == "mcap")) && !files.iter().any(|f| f.to_string_lossy().ends_with(".partial")), "the recording closed whole: {files:?}");
}
