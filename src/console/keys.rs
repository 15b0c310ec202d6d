//! The key map: which action each key stands for. Every action has a name
//! (the config file's `[keys]` table) and default keys; the help overlay and
//! the manual list the same table.

use std::collections::BTreeMap;

use ratatui::crossterm::event::{KeyCode, KeyEvent, KeyEventKind, KeyModifiers};

use crate::rig::StickKey;
use crate::rig::{Axis, Target};

/// What the operator asked for, from a key.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Action {
    /// A keyboard stick key: the axis and its deflection (pressed or released).
    Stick(Axis, f32),
    /// Let go of the stick at once.
    Centre,
    /// The stop key: zero command, latched until re-armed. Not an e-stop.
    Stop,
    /// Leave the stopped mode (a deliberate act); also says yes to a question.
    ReArm,
    Goal(Target),
    /// The current goal's image becomes the newest camera frame.
    CaptureGoal,
    /// A fresh episode (the simulated rig back at its entry).
    Reset,
    /// Home every axis (a rig with homing, in manual).
    Home,
    /// Start a recording, or stop the open one.
    Record,
    MarkSucceeded,
    MarkFailed,
    /// Delete the last episode (asks first).
    Discard,
    /// Delete the last episode and record it again (asks first).
    ReRecord,
    /// In manual: choose a recording to replay. In replay: pause or resume.
    Replay,
    ReplayStep,
    ReplaySlower,
    ReplayFaster,
    /// Hand the catheter to the policy (asks first).
    Engage,
    /// Back to manual from autonomy or replay.
    Disengage,
    /// Yes to the question on screen.
    Confirm,
    ToggleCamera,
    /// The events pane: older, newer, back to the newest.
    EventsOlder,
    EventsNewer,
    EventsNewest,
    ToggleHelp,
    /// Close what is open (help, a question, the list).
    Back,
    Quit,
}

/// Every action's config name, its default keys and what it does, in the
/// order the help shows them.
pub fn table() -> Vec<(String, Action, Vec<&'static str>, &'static str)> {
    use Action::*;
    let mut t: Vec<(String, Action, Vec<&'static str>, &'static str)> = vec![
        ("advance".into(), Stick(Axis::Translation, 1.0), vec!["w", "W", "Up"], "advance (translation +)"),
        ("retract".into(), Stick(Axis::Translation, -1.0), vec!["s", "S", "Down"], "retract (translation -)"),
        ("rotate-minus".into(), Stick(Axis::Rotation, -1.0), vec!["a", "A", "Left"], "rotate -"),
        ("rotate-plus".into(), Stick(Axis::Rotation, 1.0), vec!["d", "D", "Right"], "rotate +"),
        ("knob-minus".into(), Stick(Axis::Knob, -1.0), vec!["j", "J", "z", "Z"], "knob - (bend)"),
        ("knob-plus".into(), Stick(Axis::Knob, 1.0), vec!["l", "L", "x", "X"], "knob + (bend)"),
        ("centre".into(), Centre, vec!["0", "Backspace"], "let go of the stick"),
        ("stop".into(), Stop, vec!["Space"], "STOP (latched; not e-stop)"),
        ("rearm".into(), ReArm, vec!["Enter"], "re-arm; yes to a question"),
    ];
    const GOAL_KEYS: [&str; 9] = ["1", "2", "3", "4", "5", "6", "7", "8", "9"];
    for t_ in Target::all() {
        t.push((format!("goal-{}", t_.number()), Goal(t_), vec![GOAL_KEYS[t_.index()]], "choose the goal P1..P9"));
    }
    t.extend([
        ("capture-goal".into(), CaptureGoal, vec!["g", "G"], "goal image := this frame"),
        ("reset".into(), Reset, vec!["n", "N"], "new episode from the entry"),
        ("home".into(), Home, vec!["Home", "o", "O"], "home every axis (real rig)"),
        ("record".into(), Record, vec!["r"], "start / stop recording"),
        ("mark-succeeded".into(), MarkSucceeded, vec!["+", "="], "mark last episode ok"),
        ("mark-failed".into(), MarkFailed, vec!["-"], "mark last episode failed"),
        ("discard".into(), Discard, vec!["u", "U"], "discard last episode"),
        ("rerecord".into(), ReRecord, vec!["R"], "discard + record again"),
        ("replay".into(), Replay, vec!["p", "P"], "replay: choose / pause"),
        ("replay-step".into(), ReplayStep, vec!["."], "replay: one tick (paused)"),
        ("replay-slower".into(), ReplaySlower, vec!["["], "replay: slower"),
        ("replay-faster".into(), ReplayFaster, vec!["]"], "replay: faster"),
        ("engage".into(), Engage, vec!["e", "E"], "engage autonomy (asks)"),
        ("disengage".into(), Disengage, vec!["m", "M"], "back to manual"),
        ("confirm".into(), Confirm, vec!["y", "Y"], "yes to the question"),
        ("camera".into(), ToggleCamera, vec!["c", "C"], "show / hide the camera"),
        ("events-older".into(), EventsOlder, vec!["PageUp"], "events: scroll to older"),
        ("events-newer".into(), EventsNewer, vec!["PageDown"], "events: scroll to newer"),
        ("events-newest".into(), EventsNewest, vec!["End"], "events: back to the newest"),
        ("help".into(), ToggleHelp, vec!["?", "h", "F1"], "this help"),
        ("back".into(), Back, vec!["Esc"], "close overlay; else quit"),
        ("quit".into(), Quit, vec!["q", "Q", "Ctrl-c"], "quit (rig stopped first)"),
    ]);
    t
}

/// A key as the map knows it: the code and whether Ctrl is held.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct KeySpec {
    pub code: KeyCodeOrd,
    pub ctrl: bool,
}

/// `KeyCode` is not ordered; the map only needs these.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum KeyCodeOrd {
    Char(char),
    F(u8),
    Up,
    Down,
    Left,
    Right,
    Enter,
    Esc,
    Backspace,
    Tab,
    Delete,
    Insert,
    Home,
    End,
    PageUp,
    PageDown,
}

impl KeyCodeOrd {
    fn from_code(c: KeyCode) -> Option<Self> {
        Some(match c {
            KeyCode::Char(c) => Self::Char(c),
            KeyCode::F(n) => Self::F(n),
            KeyCode::Up => Self::Up,
            KeyCode::Down => Self::Down,
            KeyCode::Left => Self::Left,
            KeyCode::Right => Self::Right,
            KeyCode::Enter => Self::Enter,
            KeyCode::Esc => Self::Esc,
            KeyCode::Backspace => Self::Backspace,
            KeyCode::Tab => Self::Tab,
            KeyCode::Delete => Self::Delete,
            KeyCode::Insert => Self::Insert,
            KeyCode::Home => Self::Home,
            KeyCode::End => Self::End,
            KeyCode::PageUp => Self::PageUp,
            KeyCode::PageDown => Self::PageDown,
            _ => return None,
        })
    }
}

impl KeySpec {
    /// Parses a key name: one character (`w`, `?`, `+`), `Space`, `Enter`,
    /// `Esc`, `Backspace`, `Tab`, `Delete`, `Insert`, `Home`, `End`,
    /// `PageUp`, `PageDown`, `Up`, `Down`, `Left`, `Right`, `F1`..`F12`,
    /// and `Ctrl-<char>`.
    pub fn parse(s: &str) -> Option<Self> {
        if let Some(rest) = s.strip_prefix("Ctrl-").or_else(|| s.strip_prefix("ctrl-")) {
            let mut cs = rest.chars();
            let (Some(c), None) = (cs.next(), cs.next()) else { return None };
            return Some(Self { code: KeyCodeOrd::Char(c.to_ascii_lowercase()), ctrl: true });
        }
        let mut cs = s.chars();
        if let (Some(c), None) = (cs.next(), cs.clone().next()) {
            if c == ' ' {
                return Some(Self { code: KeyCodeOrd::Char(' '), ctrl: false });
            }
            return Some(Self { code: KeyCodeOrd::Char(c), ctrl: false });
        }
        use KeyCodeOrd::*;
        let code = match s {
            "Space" | "space" => Char(' '),
            "Enter" | "Return" => Enter,
            "Esc" | "Escape" => Esc,
            "Backspace" => Backspace,
            "Tab" => Tab,
            "Delete" | "Del" => Delete,
            "Insert" => Insert,
            "Home" => Home,
            "End" => End,
            "PageUp" => PageUp,
            "PageDown" => PageDown,
            "Up" => Up,
            "Down" => Down,
            "Left" => Left,
            "Right" => Right,
            f if f.starts_with('F') => match f[1..].parse::<u8>() {
                Ok(n @ 1..=12) => F(n),
                _ => return None,
            },
            _ => return None,
        };
        Some(Self { code, ctrl: false })
    }

    pub fn from_event(k: &KeyEvent) -> Option<Self> {
        let ctrl = k.modifiers.contains(KeyModifiers::CONTROL);
        let code = match k.code {
            KeyCode::Char(c) if ctrl => KeyCodeOrd::Char(c.to_ascii_lowercase()),
            c => KeyCodeOrd::from_code(c)?,
        };
        Some(Self { code, ctrl })
    }

    /// The name the help shows.
    pub fn name(&self) -> String {
        use KeyCodeOrd::*;
        let base = match self.code {
            Char(' ') => "Space".to_string(),
            Char(c) => c.to_string(),
            F(n) => format!("F{n}"),
            other => format!("{other:?}"),
        };
        if self.ctrl { format!("Ctrl-{base}") } else { base }
    }
}

/// A config error in the `[keys]` table.
#[derive(Debug, PartialEq)]
pub struct KeyError {
    pub action: String,
    pub value: String,
    pub problem: String,
    pub fix: String,
}

#[derive(Clone, Debug)]
pub struct KeyMap {
    map: BTreeMap<KeySpec, Action>,
    /// Per action in help order: its name, keys and description.
    rows: Vec<(String, Vec<KeySpec>, &'static str)>,
}

impl Default for KeyMap {
    fn default() -> Self {
        Self::from_config(&BTreeMap::new()).unwrap_or_else(|_| Self { map: BTreeMap::new(), rows: Vec::new() })
    }
}

impl KeyMap {
    /// The defaults with the config's `[keys]` table over them (an action
    /// named there gets exactly the keys given; `[]` unbinds it).
    pub fn from_config(keys: &BTreeMap<String, Vec<String>>) -> Result<Self, KeyError> {
        let table = table();
        for name in keys.keys() {
            if !table.iter().any(|(n, ..)| n == name) {
                return Err(KeyError { action: name.clone(), value: format!("{:?}", keys[name]), problem: "no such action".into(), fix: "use one of the action names in manual/console.md (advance, retract, stop, record, engage, ...)".into() });
            }
        }
        let mut map = BTreeMap::new();
        let mut owner: BTreeMap<KeySpec, String> = BTreeMap::new();
        let mut rows = Vec::new();
        for (name, action, defaults, what) in table {
            let given: Vec<String> = match keys.get(&name) {
                Some(v) => v.clone(),
                None => defaults.iter().map(|s| s.to_string()).collect(),
            };
            let mut specs = Vec::new();
            for k in &given {
                let spec = KeySpec::parse(k).ok_or_else(|| KeyError {
                    action: name.clone(),
                    value: format!("\"{k}\""),
                    problem: "not a key name".into(),
                    fix: "one character, Space, Enter, Esc, Backspace, Tab, Delete, Up, Down, Left, Right, F1-F12 or Ctrl-<char>".into(),
                })?;
                if let Some(other) = owner.get(&spec) {
                    return Err(KeyError { action: name.clone(), value: format!("\"{k}\""), problem: format!("the key is also bound to {other}"), fix: format!("bind a different key, or rebind {other} under [keys]") });
                }
                owner.insert(spec, name.clone());
                map.insert(spec, action);
                specs.push(spec);
            }
            rows.push((name, specs, what));
        }
        Ok(Self { map, rows })
    }

    /// The action of a key event. Releases count only for stick keys (the
    /// keyboard stick is hold-to-move where the terminal reports them).
    pub fn action(&self, key: &KeyEvent) -> Option<(Action, bool)> {
        let spec = KeySpec::from_event(key)?;
        let release = key.kind == KeyEventKind::Release;
        let a = *self.map.get(&spec)?;
        match a {
            Action::Stick(..) => Some((a, release)),
            _ if release => None,
            _ => Some((a, false)),
        }
    }

    /// The stick key event for a stick action.
    pub fn stick_key(action: Action, release: bool) -> Option<StickKey> {
        match action {
            Action::Stick(axis, v) if release => Some(StickKey::Release(axis, v)),
            Action::Stick(axis, v) => Some(StickKey::Press(axis, v)),
            _ => None,
        }
    }

    /// Help rows, goals folded into one: keys and what they do.
    pub fn help_rows(&self) -> Vec<(String, &'static str)> {
        let mut out: Vec<(String, &'static str)> = Vec::new();
        for (name, keys, what) in &self.rows {
            let names: Vec<String> = keys.iter().map(|k| k.name()).collect();
            // Upper-case twins of letters say nothing new.
            let shown: Vec<&String> = names
                .iter()
                .filter(|n| {
                    let mut c = n.chars();
                    match (c.next(), c.next()) {
                        (Some(ch), None) if ch.is_ascii_uppercase() => !names.contains(&ch.to_ascii_lowercase().to_string()),
                        _ => true,
                    }
                })
                .collect();
            let keys = shown.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(" ");
            if name.starts_with("goal-") && name != "goal-1" {
                if name == "goal-9"
                    && let Some((k, _)) = out.last_mut()
                {
                    *k = format!("{k} .. {keys}");
                }
                continue;
            }
            out.push((if keys.is_empty() { "(unbound)".into() } else { keys }, what));
        }
        out
    }

    /// The first key bound to `name`, for hints on screen.
    pub fn first_key(&self, name: &str) -> String {
        self.rows.iter().find(|(n, ..)| n == name).and_then(|(_, k, _)| k.first()).map(|k| k.name()).unwrap_or_else(|| "(unbound)".into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ev(c: KeyCode) -> KeyEvent {
        KeyEvent::from(c)
    }

    #[test]
    fn defaults_cover_every_action_without_clashes() {
        let m = KeyMap::default();
        assert_eq!(m.action(&ev(KeyCode::Char('w'))), Some((Action::Stick(Axis::Translation, 1.0), false)));
        assert_eq!(m.action(&ev(KeyCode::Up)), Some((Action::Stick(Axis::Translation, 1.0), false)));
        assert_eq!(m.action(&ev(KeyCode::Char(' '))), Some((Action::Stop, false)));
        assert_eq!(m.action(&ev(KeyCode::Char('3'))), Some((Action::Goal(Target::new(3).unwrap()), false)));
        assert_eq!(m.action(&KeyEvent::new(KeyCode::Char('c'), KeyModifiers::CONTROL)), Some((Action::Quit, false)));
        assert_eq!(m.action(&ev(KeyCode::Char('c'))), Some((Action::ToggleCamera, false)));
        let mut release = ev(KeyCode::Char('w'));
        release.kind = KeyEventKind::Release;
        assert_eq!(m.action(&release), Some((Action::Stick(Axis::Translation, 1.0), true)));
        release.code = KeyCode::Char('r');
        assert_eq!(m.action(&release), None, "only stick keys act on release");
        let help = m.help_rows();
        assert!(help.iter().any(|(k, w)| k == "1 .. 9" && w.contains("goal")), "{help:?}");
        assert!(help.iter().any(|(k, _)| k == "w Up"), "{help:?}");
    }

    #[test]
    fn remapped_keys_replace_the_defaults_and_clashes_are_named() {
        let mut keys = BTreeMap::new();
        keys.insert("advance".to_string(), vec!["i".to_string(), "F5".to_string()]);
        let m = KeyMap::from_config(&keys).unwrap();
        assert_eq!(m.action(&ev(KeyCode::Char('i'))).map(|a| a.0), Some(Action::Stick(Axis::Translation, 1.0)));
        assert_eq!(m.action(&ev(KeyCode::F(5))).map(|a| a.0), Some(Action::Stick(Axis::Translation, 1.0)));
        assert_eq!(m.action(&ev(KeyCode::Char('w'))), None);
        keys.insert("advance".to_string(), vec!["r".to_string()]);
        let e = KeyMap::from_config(&keys).unwrap_err();
        assert_eq!(e.action, "record");
        assert!(e.problem.contains("advance"), "{e:?}");
        keys.insert("advance".to_string(), vec!["Meta-x".to_string()]);
        assert_eq!(KeyMap::from_config(&keys).unwrap_err().problem, "not a key name");
    }
}
