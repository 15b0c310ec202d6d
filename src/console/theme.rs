//! Themes: TOML files built into the binary with `include_str!`, or the
//! operator's own in the config folder's `themes/`. `NO_COLOR` gives a theme
//! without colours (the banner then stands out by reverse video and words).

use std::path::Path;
use std::str::FromStr;

use ratatui::style::{Color, Modifier, Style};
use serde::Deserialize;

pub const BUILTIN: [(&str, &str); 4] =
    [("default", include_str!("../../themes/default.toml")), ("high-contrast", include_str!("../../themes/high-contrast.toml")), ("light", include_str!("../../themes/light.toml")), ("colour-blind", include_str!("../../themes/colour-blind.toml"))];
pub const DEFAULT_TOML: &str = BUILTIN[0].1;

#[derive(Clone, Debug, PartialEq)]
pub struct Theme {
    pub name: String,
    pub text: Color,
    pub background: Color,
    pub dim: Color,
    pub border: Color,
    pub title: Color,
    pub banner_manual: (Color, Color),
    pub banner_autonomous: (Color, Color),
    pub banner_replay: (Color, Color),
    pub banner_stopped: (Color, Color),
    pub bar_positive: Color,
    pub bar_negative: Color,
    pub position: Color,
    pub warning: Color,
    pub good: Color,
    pub key: Color,
    pub recording: Color,
    /// No colours at all (NO_COLOR): emphasis by reverse video and bold.
    pub monochrome: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ThemeFile {
    name: String,
    colours: Colours,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Colours {
    text: String,
    #[serde(default = "reset")]
    background: String,
    dim: String,
    border: String,
    title: String,
    banner_manual_fg: String,
    banner_manual_bg: String,
    banner_autonomous_fg: String,
    banner_autonomous_bg: String,
    banner_replay_fg: String,
    banner_replay_bg: String,
    banner_stopped_fg: String,
    banner_stopped_bg: String,
    bar_positive: String,
    bar_negative: String,
    position: String,
    warning: String,
    good: String,
    key: String,
    recording: String,
}

fn reset() -> String {
    "reset".into()
}

/// How many colours the terminal shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ColourDepth {
    TrueColour,
    /// 256 colours: `#rrggbb` and camera pixels go to the nearest of the 6x6x6 cube or grey ramp.
    Ansi256,
}

impl ColourDepth {
    /// From `COLORTERM` (terminals with 24-bit colour set `truecolor` or `24bit`).
    pub fn from_env() -> Self {
        match std::env::var("COLORTERM").map(|v| v.to_ascii_lowercase()) {
            Ok(v) if v == "truecolor" || v == "24bit" => Self::TrueColour,
            _ => Self::Ansi256,
        }
    }
}

/// The nearest of xterm's 256 colours (cube 16..231, greys 232..255).
pub fn rgb_to_256(r: u8, g: u8, b: u8) -> u8 {
    let cube = |v: u8| -> u8 {
        if v < 48 {
            0
        } else if v < 115 {
            1
        } else {
            ((v as u16 - 35) / 40) as u8
        }
    };
    let level = |i: u8| -> u8 { if i == 0 { 0 } else { 55 + 40 * i } };
    let (cr, cg, cb) = (cube(r), cube(g), cube(b));
    let cube_rgb = (level(cr), level(cg), level(cb));
    let avg = (r as u16 + g as u16 + b as u16) / 3;
    let grey_i = if avg > 238 { 23 } else { (avg.saturating_sub(3) / 10) as u8 };
    let grey = 8 + 10 * grey_i;
    let d = |a: (u8, u8, u8)| {
        let f = |x: u8, y: u8| (x as i32 - y as i32).pow(2);
        f(a.0, r) + f(a.1, g) + f(a.2, b)
    };
    if d((grey, grey, grey)) < d(cube_rgb) { 232 + grey_i } else { 16 + 36 * cr + 6 * cg + cb }
}

/// A colour as the terminal can show it.
pub fn fit(c: Color, depth: ColourDepth) -> Color {
    match (c, depth) {
        (Color::Rgb(r, g, b), ColourDepth::Ansi256) => Color::Indexed(rgb_to_256(r, g, b)),
        (c, _) => c,
    }
}

impl Theme {
    /// Parses a theme file; the error names the key and the bad value.
    pub fn parse(text: &str) -> Result<Self, String> {
        let f: ThemeFile = toml::from_str(text).map_err(|e| e.to_string().trim_end().to_string())?;
        let c = &f.colours;
        let col = |key: &str, v: &str| Color::from_str(v).map_err(|_| format!("colours.{key} = \"{v}\" is not a colour name, #rrggbb or 0-255"));
        Ok(Self {
            name: f.name.clone(),
            text: col("text", &c.text)?,
            background: col("background", &c.background)?,
            dim: col("dim", &c.dim)?,
            border: col("border", &c.border)?,
            title: col("title", &c.title)?,
            banner_manual: (col("banner_manual_fg", &c.banner_manual_fg)?, col("banner_manual_bg", &c.banner_manual_bg)?),
            banner_autonomous: (col("banner_autonomous_fg", &c.banner_autonomous_fg)?, col("banner_autonomous_bg", &c.banner_autonomous_bg)?),
            banner_replay: (col("banner_replay_fg", &c.banner_replay_fg)?, col("banner_replay_bg", &c.banner_replay_bg)?),
            banner_stopped: (col("banner_stopped_fg", &c.banner_stopped_fg)?, col("banner_stopped_bg", &c.banner_stopped_bg)?),
            bar_positive: col("bar_positive", &c.bar_positive)?,
            bar_negative: col("bar_negative", &c.bar_negative)?,
            position: col("position", &c.position)?,
            warning: col("warning", &c.warning)?,
            good: col("good", &c.good)?,
            key: col("key", &c.key)?,
            recording: col("recording", &c.recording)?,
            monochrome: false,
        })
    }

    pub fn builtin_default() -> Self {
        // The built-in themes are tested to parse.
        Self::parse(DEFAULT_TOML).unwrap_or_else(|_| Self::monochrome())
    }

    /// Finds a theme by name: built-in first, then `<config_dir>/themes/<name>.toml`.
    /// A theme that is missing or broken gives the default and a warning to show.
    /// With `no_colour` (NO_COLOR set) the answer is the monochrome theme.
    pub fn load(name: &str, config_dir: &Path, no_colour: bool, depth: ColourDepth) -> (Self, Option<String>) {
        if no_colour {
            return (Self::monochrome(), None);
        }
        let (theme, warning) = if let Some((_, text)) = BUILTIN.iter().find(|(n, _)| *n == name) {
            match Self::parse(text) {
                Ok(t) => (t, None),
                Err(e) => (Self::builtin_default(), Some(format!("built-in theme {name}: {e}; using the default"))),
            }
        } else {
            let path = config_dir.join("themes").join(format!("{name}.toml"));
            match crate::files::read_to_string(&path) {
                Ok(text) => match Self::parse(&text) {
                    Ok(t) => (t, None),
                    Err(e) => (Self::builtin_default(), Some(format!("theme {}: {e}; using the default theme (fix the file, or copy themes/default.toml from the source)", path.display()))),
                },
                Err(e) => (Self::builtin_default(), Some(format!("theme \"{name}\": not built in ({}) and {} cannot be read ({e}); using the default", BUILTIN.map(|b| b.0).join(", "), path.display()))),
            }
        };
        (theme.fitted(depth), warning)
    }

    /// Every colour as the terminal can show it.
    pub fn fitted(mut self, depth: ColourDepth) -> Self {
        let f = |c: &mut Color| *c = fit(*c, depth);
        for c in [
            &mut self.text,
            &mut self.background,
            &mut self.dim,
            &mut self.border,
            &mut self.title,
            &mut self.banner_manual.0,
            &mut self.banner_manual.1,
            &mut self.banner_autonomous.0,
            &mut self.banner_autonomous.1,
            &mut self.banner_replay.0,
            &mut self.banner_replay.1,
            &mut self.banner_stopped.0,
            &mut self.banner_stopped.1,
            &mut self.bar_positive,
            &mut self.bar_negative,
            &mut self.position,
            &mut self.warning,
            &mut self.good,
            &mut self.key,
            &mut self.recording,
        ] {
            f(c);
        }
        self
    }

    pub fn monochrome() -> Self {
        let r = Color::Reset;
        Self {
            name: "no-colour".into(),
            text: r,
            background: r,
            dim: r,
            border: r,
            title: r,
            banner_manual: (r, r),
            banner_autonomous: (r, r),
            banner_replay: (r, r),
            banner_stopped: (r, r),
            bar_positive: r,
            bar_negative: r,
            position: r,
            warning: r,
            good: r,
            key: r,
            recording: r,
            monochrome: true,
        }
    }

    pub fn fg(&self, c: Color) -> Style {
        Style::default().fg(c)
    }

    /// The banner's style; without colours, reverse video (stopped also blinks).
    pub fn banner(&self, mode: crate::rig::Mode) -> Style {
        use crate::rig::Mode::*;
        let (fg, bg) = match mode {
            Manual => self.banner_manual,
            Autonomous => self.banner_autonomous,
            Replay => self.banner_replay,
            Stopped => self.banner_stopped,
        };
        let s = Style::default().add_modifier(Modifier::BOLD);
        if self.monochrome { s.add_modifier(Modifier::REVERSED) } else { s.fg(fg).bg(bg) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_themes_parse() {
        for (name, text) in BUILTIN {
            let t = Theme::parse(text).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(t.name, name);
        }
        assert_eq!(Theme::builtin_default().banner_manual.1, Color::Green);
    }

    #[test]
    fn a_bad_colour_is_named() {
        let bad = DEFAULT_TOML.replace("title = \"cyan\"", "title = \"ultraviolet\"");
        let e = Theme::parse(&bad).unwrap_err();
        assert!(e.contains("title") && e.contains("ultraviolet"), "{e}");
    }

    #[test]
    fn a_broken_user_theme_falls_back_with_a_warning() {
        let d = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(d.path().join("themes")).unwrap();
        std::fs::write(d.path().join("themes/mine.toml"), "name = \"mine\"\n[colours]\ntext = 3\n").unwrap();
        let (t, w) = Theme::load("mine", d.path(), false, ColourDepth::TrueColour);
        assert_eq!(t.name, "default");
        let w = w.unwrap();
        assert!(w.contains("mine.toml") && w.contains("default"), "{w}");
        let good = DEFAULT_TOML.replace("name = \"default\"", "name = \"mine\"");
        std::fs::write(d.path().join("themes/mine.toml"), good).unwrap();
        let (t, w) = Theme::load("mine", d.path(), false, ColourDepth::TrueColour);
        assert_eq!((t.name.as_str(), w), ("mine", None));
        let (t, w) = Theme::load("nosuch", d.path(), false, ColourDepth::TrueColour);
        assert!(t.name == "default" && w.unwrap().contains("nosuch"));
        let (t, _) = Theme::load("light", d.path(), true, ColourDepth::TrueColour);
        assert!(t.monochrome, "NO_COLOR wins");
    }

    #[test]
    fn colours_fall_back_to_256() {
        assert_eq!(rgb_to_256(255, 0, 0), 196);
        assert_eq!(rgb_to_256(0, 0, 0), 16);
        assert_eq!(rgb_to_256(128, 128, 128), 244);
        assert_eq!(fit(Color::Rgb(255, 255, 255), ColourDepth::Ansi256), Color::Indexed(231));
        assert_eq!(fit(Color::Green, ColourDepth::Ansi256), Color::Green);
        let t = Theme::load("colour-blind", Path::new("/nonexistent"), false, ColourDepth::Ansi256).0;
        assert!(!matches!(t.banner_autonomous.1, Color::Rgb(..)));
    }
}
