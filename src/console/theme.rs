//! Themes: TOML files built into the binary with `include_str!`.

use std::str::FromStr;

use ratatui::style::Color;
use serde::Deserialize;

pub const DEFAULT_TOML: &str = include_str!("../../themes/default.toml");

#[derive(Clone, Debug, PartialEq)]
pub struct Theme {
    pub name: String,
    pub text: Color,
    pub dim: Color,
    pub border: Color,
    pub title: Color,
    pub banner_manual: (Color, Color),
    pub banner_stopped: (Color, Color),
    pub bar_positive: Color,
    pub bar_negative: Color,
    pub position: Color,
    pub warning: Color,
    pub good: Color,
    pub key: Color,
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
    dim: String,
    border: String,
    title: String,
    banner_manual_fg: String,
    banner_manual_bg: String,
    banner_stopped_fg: String,
    banner_stopped_bg: String,
    bar_positive: String,
    bar_negative: String,
    position: String,
    warning: String,
    good: String,
    key: String,
}

impl Theme {
    /// Parses a theme file; the error names the key and the bad value.
    pub fn parse(text: &str) -> Result<Self, String> {
        let f: ThemeFile = toml::from_str(text).map_err(|e| e.to_string())?;
        let c = &f.colours;
        let col = |key: &str, v: &str| Color::from_str(v).map_err(|_| format!("colour {key} = \"{v}\" is not a colour name, #rrggbb or 0-255"));
        Ok(Self {
            name: f.name.clone(),
            text: col("text", &c.text)?,
            dim: col("dim", &c.dim)?,
            border: col("border", &c.border)?,
            title: col("title", &c.title)?,
            banner_manual: (col("banner_manual_fg", &c.banner_manual_fg)?, col("banner_manual_bg", &c.banner_manual_bg)?),
            banner_stopped: (col("banner_stopped_fg", &c.banner_stopped_fg)?, col("banner_stopped_bg", &c.banner_stopped_bg)?),
            bar_positive: col("bar_positive", &c.bar_positive)?,
            bar_negative: col("bar_negative", &c.bar_negative)?,
            position: col("position", &c.position)?,
            warning: col("warning", &c.warning)?,
            good: col("good", &c.good)?,
            key: col("key", &c.key)?,
        })
    }

    pub fn builtin_default() -> Self {
        // The built-in theme is tested to parse.
        Self::parse(DEFAULT_TOML).unwrap_or_else(|_| Self::fallback())
    }

    fn fallback() -> Self {
        Self {
            name: "fallback".into(),
            text: Color::Reset,
            dim: Color::Reset,
            border: Color::Reset,
            title: Color::Reset,
            banner_manual: (Color::Black, Color::Green),
            banner_stopped: (Color::White, Color::Red),
            bar_positive: Color::Reset,
            bar_negative: Color::Reset,
            position: Color::Reset,
            warning: Color::Reset,
            good: Color::Reset,
            key: Color::Reset,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_theme_parses() {
        let t = Theme::parse(DEFAULT_TOML).unwrap();
        assert_eq!(t.name, "default");
        assert_eq!(t.banner_manual.1, Color::Green);
    }

    #[test]
    fn a_bad_colour_is_named() {
        let bad = DEFAULT_TOML.replace("title = \"cyan\"", "title = \"ultraviolet\"");
        let e = Theme::parse(&bad).unwrap_err();
        assert!(e.contains("title") && e.contains("ultraviolet"), "{e}");
    }
}
