//! The operator's configuration file: `$XDG_CONFIG_HOME/cathnav/config.toml`
//! (usually `~/.config/cathnav/config.toml`). Every key is optional; a file
//! that is missing is the defaults. A bad file gets one error that names the
//! file, the key and the fix.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::devices::pad::PadMapping;

/// Which devices a session opens, as strings the session parses:
/// `rig` is `sim`, `emulator` or `serial:/dev/ttyACM0`; `camera` is `sim`,
/// `v4l:0`, `v4l:NAME` or `file:RECORDING`; `pad` is `auto` or `none`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Devices {
    pub rig: String,
    pub camera: String,
    pub pad: String,
}

impl Default for Devices {
    fn default() -> Self {
        Self { rig: "sim".into(), camera: "sim".into(), pad: "auto".into() }
    }
}

/// How the camera view is drawn.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraView {
    /// `auto` asks the terminal (sixel or kitty where it has them),
    /// `halfblocks` never asks (safe everywhere, the default over SSH).
    pub protocol: String,
    /// The view's refresh cap, frames per second (keeps it light over SSH).
    pub fps: f64,
    /// Shown at start (the camera key hides and shows it).
    pub show: bool,
}

impl Default for CameraView {
    fn default() -> Self {
        Self { protocol: "halfblocks".into(), fps: 5.0, show: true }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// A built-in theme (`default`, `high-contrast`, `light`, `colour-blind`)
    /// or the name of a file `<name>.toml` in the config folder's `themes/`.
    pub theme: String,
    /// Where episodes are recorded and where replay looks for them.
    pub recordings: PathBuf,
    /// The policy checkpoint autonomy loads.
    pub policy: PathBuf,
    /// Where goal images are kept, one folder per rig.
    pub goals: Option<PathBuf>,
    /// The operator's name written into recordings.
    pub operator: Option<String>,
    pub devices: Devices,
    pub camera: CameraView,
    /// Action name -> keys, e.g. `advance = ["w", "Up"]`. Actions left out keep their defaults.
    pub keys: BTreeMap<String, Vec<String>>,
    /// The pad map (axes, dead zone, buttons), as the session reads it.
    pub pad: PadMapping,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            theme: "default".into(),
            recordings: default_recordings(),
            policy: PathBuf::from("policies/demo"),
            goals: None,
            operator: None,
            devices: Devices::default(),
            camera: CameraView::default(),
            keys: BTreeMap::new(),
            pad: PadMapping::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{file}: cannot read: {source}")]
    Read { file: PathBuf, source: std::io::Error },
    #[error("{file}: {message}")]
    Parse { file: PathBuf, message: String },
    #[error("{file}: {key} = {value}: {problem}; fix: {fix}")]
    Value { file: PathBuf, key: String, value: String, problem: String, fix: String },
}

/// `$XDG_CONFIG_HOME/cathnav` (or `~/.config/cathnav`).
pub fn config_dir() -> PathBuf {
    dirs::config_dir().unwrap_or_else(std::env::temp_dir).join("cathnav")
}

/// Where episodes go unless the config or `--recordings` says:
/// `$XDG_DATA_HOME/cathnav/recordings` (usually
/// `~/.local/share/cathnav/recordings`), not the folder the console
/// happens to be started in (run from a checkout, it wrote into it).
pub fn default_recordings() -> PathBuf {
    dirs::data_dir().unwrap_or_else(std::env::temp_dir).join("cathnav").join("recordings")
}

pub fn default_path() -> PathBuf {
    config_dir().join("config.toml")
}

impl Config {
    /// Reads `path`; a missing file at the default place is the defaults.
    pub fn load(path: &Path, must_exist: bool) -> Result<Self, ConfigError> {
        let text = match crate::files::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound && !must_exist => return Ok(Self::default()),
            Err(e) => return Err(ConfigError::Read { file: path.to_path_buf(), source: e }),
        };
        Self::parse(&text, path)
    }

    /// Parses and checks a config file's text; `file` names it in errors.
    pub fn parse(text: &str, file: &Path) -> Result<Self, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse { file: file.to_path_buf(), message: format!("{}; fix: correct that line (every key is listed in manual/console.md)", e.to_string().trim_end()) })?;
        cfg.check(file)?;
        Ok(cfg)
    }

    fn check(&self, file: &Path) -> Result<(), ConfigError> {
        let bad = |key: String, value: String, problem: String, fix: String| ConfigError::Value { file: file.to_path_buf(), key, value, problem, fix };
        let fps = crate::ranges::config("console.camera.fps");
        if !fps.holds(self.camera.fps) {
            return Err(bad("camera.fps".into(), self.camera.fps.to_string(), "out of range".into(), format!("{} frames per second (default 5)", fps.words())));
        }
        if !["auto", "halfblocks", "sixel", "kitty"].contains(&self.camera.protocol.as_str()) {
            return Err(bad("camera.protocol".into(), format!("\"{}\"", self.camera.protocol), "unknown protocol".into(), "one of \"halfblocks\" (default), \"auto\", \"sixel\", \"kitty\"".into()));
        }
        let dead = crate::ranges::config("console.pad.dead_zone");
        if !dead.holds(f64::from(self.pad.dead_zone)) {
            return Err(bad("pad.dead_zone".into(), self.pad.dead_zone.to_string(), "out of range".into(), format!("{} (a deflection; default 0.1)", dead.words())));
        }
        // The keyboard's stop is the one action that must keep a key.
        if self.keys.get("stop").is_some_and(|k| k.iter().all(|k| k.trim().is_empty())) {
            return Err(bad("keys.stop".into(), "[]".into(), "leaves the keyboard with no stop".into(), "bind at least one key, e.g. stop = [\"Space\"] (the default)".into()));
        }
        Ok(())
    }

    /// The folder of goal images for `rig`.
    pub fn goal_dir(&self, rig: &str) -> PathBuf {
        let base = self.goals.clone().unwrap_or_else(|| dirs::data_dir().unwrap_or_else(std::env::temp_dir).join("cathnav").join("goals"));
        let safe: String = rig.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect();
        base.join(safe)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(t: &str) -> Result<Config, ConfigError> {
        Config::parse(t, Path::new("/home/op/.config/cathnav/config.toml"))
    }

    #[test]
    fn an_empty_file_is_the_defaults() {
        let c = parse("").unwrap();
        assert_eq!(c, Config::default());
        assert_eq!(c.devices.rig, "sim");
        assert_eq!(c.policy, PathBuf::from("policies/demo"));
    }

    #[test]
    fn keys_and_devices_are_read() {
        let c = parse("theme = \"light\"\n[devices]\nrig = \"serial:/dev/ttyACM0\"\n[keys]\nadvance = [\"i\"]\n").unwrap();
        assert_eq!(c.theme, "light");
        assert_eq!(c.devices.rig, "serial:/dev/ttyACM0");
        assert_eq!(c.devices.pad, "auto");
        assert_eq!(c.keys["advance"], vec!["i".to_string()]);
    }

    #[test]
    fn a_bad_file_names_file_key_and_fix() {
        let e = parse("[camera]\nfps = 0\n").unwrap_err().to_string();
        assert!(e.contains("config.toml") && e.contains("camera.fps") && e.contains("fix:"), "{e}");
        let e = parse("colour = \"red\"\n").unwrap_err().to_string();
        assert!(e.contains("config.toml") && e.contains("colour") && e.contains("fix:"), "{e}");
        let e = parse("[pad]\nstop = \"launch\"\n").unwrap_err().to_string();
        assert!(e.contains("config.toml") && e.contains("launch") && e.contains("fix:"), "{e}");
        let e = parse("[keys]\nstop = []\n").unwrap_err().to_string();
        assert!(e.contains("keys.stop") && e.contains("no stop") && e.contains("fix:"), "{e}");
        let e = parse("[camera]\nfps = nan\n").unwrap_err().to_string();
        assert!(e.contains("camera.fps") && e.contains("from 0.5 to 60"), "{e}");
        let c = parse("[pad]\nstop = \"x\"\n").unwrap();
        assert_eq!(c.pad.stop, crate::devices::pad::PadButton::X);
    }

    #[test]
    fn a_missing_file_is_the_defaults_unless_named() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("config.toml");
        assert_eq!(Config::load(&p, false).unwrap(), Config::default());
        let e = Config::load(&p, true).unwrap_err().to_string();
        assert!(e.contains("config.toml") && e.contains("cannot read"), "{e}");
    }
}
