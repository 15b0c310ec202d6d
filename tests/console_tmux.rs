//! The console as an operator meets it: in a real terminal (tmux), keys in,
//! screen out.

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
        let ok = tmux(&name)
            .args(["new-session", "-d", "-s", &name, "-x", &w.to_string(), "-y", &h.to_string()])
            .arg(cmd)
            .status()
            .unwrap()
            .success();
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
        let t = Instant::now();
        loop {
            let s = self.screen();
            if s.contains(what) {
                return s;
            }
            assert!(t.elapsed() < Duration::from_secs(60), "waited for {what:?}; screen:\n{s}");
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

#[test]
fn console_opens_on_the_simulated_rig_takes_keys_and_quits() {
    let logs = tempfile::tempdir().unwrap();
    let cmd = format!(
        "env -u LD_LIBRARY_PATH CATHNAV_LOG_DIR={} {} console --target P4; sleep 30",
        logs.path().display(),
        env!("CARGO_BIN_EXE_cathnav")
    );
    let Some(t) = Tmux::start(&cmd, 100, 30) else { return };
    t.wait_for("MANUAL · simulated rig · goal P4");
    // The first frame may still be on its way to the pane: wait for all of it.
    let s = t.wait_for("right femoral");
    assert!(s.contains("translation"), "{s}");
    // Choose another goal; hold "advance" by repeating the key.
    t.keys(&["7"]);
    t.wait_for("goal P7");
    for _ in 0..15 {
        t.keys(&["w"]);
        sleep(Duration::from_millis(60));
    }
    let s = t.screen();
    let depth_line = s.lines().find(|l| l.contains(" mm") && l.contains('●')).unwrap_or_default().to_string();
    assert!(!depth_line.contains("    0.0 mm"), "translation did not move: {depth_line}\n{s}");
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

#[test]
fn sigterm_and_sighup_restore_the_terminal() {
    for sig in ["TERM", "HUP"] {
        let logs = tempfile::tempdir().unwrap();
        let marker = format!("--seed {}", 4000 + std::process::id() % 1000 + if sig == "HUP" { 1 } else { 0 });
        let cmd = format!(
            "env -u LD_LIBRARY_PATH CATHNAV_LOG_DIR={} {} console {marker}; echo console exit=$?; sleep 30",
            logs.path().display(),
            env!("CARGO_BIN_EXE_cathnav")
        );
        let name = format!("cathnav-sig-{sig}-{}", std::process::id());
        let Some(t) = Tmux::start_named(&name, &cmd, 90, 28) else { return };
        t.wait_for("MANUAL");
        // Anchored: the tmux server's own command line holds the same words.
        let pattern = format!("^{} console {marker}$", env!("CARGO_BIN_EXE_cathnav"));
        let pids = Command::new("pgrep").args(["-f", &pattern]).output().unwrap();
        let pids = String::from_utf8_lossy(&pids.stdout).split_whitespace().map(String::from).collect::<Vec<_>>();
        assert!(!pids.is_empty(), "console process not found");
        for pid in &pids {
            Command::new("kill").args([&format!("-{sig}"), pid]).status().unwrap();
        }
        // The shell around the console prints how it ended, on the main screen.
        let s = t.wait_for("console exit=");
        assert!(s.contains("console exit=0"), "SIG{sig}: the console exits cleanly:\n{s}");
        let s = t.screen();
        assert!(!s.contains("MANUAL"), "SIG{sig}: the alternate screen was not left:\n{s}");
    }
}
