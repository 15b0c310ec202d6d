//! `cathnav report`: a trial's table from its files alone (issue 42). A
//! folder of episodes (a console trial's `episodes/`, or any recordings)
//! counts each marked episode as an attempt at its scenario: reached when
//! marked succeeded, takeovers from the ticks' intervention flags, time to
//! the goal from the first autonomous tick, wall contacts from the events.
//! A `cathnav trial --out` folder gives the same rows from its
//! `trials.csv`. One table for both, with Wilson intervals.

use std::path::{Path, PathBuf};

use plotters::prelude::*;

use super::plots::wilson;
use super::trial::csv_fields;
use super::{LearnError, Result};
use crate::record::EpisodeOutcome;
use crate::record::reader::{EpisodeReader, Item};
use crate::rig::{EventKind, Mode, Target};

/// One attempt, as its files tell it.
#[derive(Clone, Debug, PartialEq)]
pub struct AttemptRow {
    pub target: Target,
    pub reached: bool,
    pub takeovers: u32,
    /// From the first autonomous tick to the goal (or the end), s; NaN when never autonomous.
    pub time_s: f64,
    pub wall_contacts: u32,
    /// Hand-backs for a fault (not the operator's takeovers).
    pub hand_backs: u32,
    pub source: PathBuf,
}

/// What a folder held: the attempts, and what was not counted (and why).
#[derive(Clone, Debug, Default)]
pub struct Attempts {
    pub rows: Vec<AttemptRow>,
    pub skipped: Vec<(PathBuf, String)>,
    /// `episodes` or `trials.csv`.
    pub kind: &'static str,
}

/// Reads `dir`: its `trials.csv` if it has one (a simulated trial), else
/// every recording under it.
pub fn read(dir: &Path) -> Result<Attempts> {
    if !dir.is_dir() {
        return Err(LearnError::file(dir, "not a folder: give a trial's folder (a console trial, or `cathnav trial --out`) or a folder of recordings"));
    }
    let csv = dir.join("trials.csv");
    if csv.is_file() {
        return read_trials_csv(&csv);
    }
    let mut out = Attempts { kind: "episodes", ..Default::default() };
    let partial = |p: &Path| p.to_string_lossy().ends_with(".mcap.partial");
    let keep = |p: &Path| p.extension().is_some_and(|e| e == "mcap") || partial(p);
    let (files, others) = crate::files::walk(dir, &keep).map_err(|e| LearnError::file(dir, format!("cannot read the folder: {e}")))?;
    for f in others {
        out.skipped.push((f, "not a regular file".into()));
    }
    for f in files {
        if partial(&f) {
            out.skipped.push((f, "never closed (a crash cut it): not counted".into()));
            continue;
        }
        match episode(&f) {
            Ok(Some(r)) => out.rows.push(r),
            Ok(None) => out.skipped.push((f, "unmarked (cut, or never marked): not counted".into())),
            Err(e) => out.skipped.push((f, format!("unreadable: {e}"))),
        }
    }
    if out.rows.is_empty() && out.skipped.is_empty() {
        return Err(LearnError::file(dir, "holds no recordings (.mcap) and no trials.csv: give a trial's folder"));
    }
    Ok(out)
}

/// One recording as an attempt; None when it carries no mark.
fn episode(path: &Path) -> std::result::Result<Option<AttemptRow>, String> {
    let outcome = crate::record::outcome_of(path);
    if outcome == EpisodeOutcome::Unmarked {
        return Ok(None);
    }
    let mut r = EpisodeReader::open(path).map_err(|e| e.to_string())?;
    let target = r.meta().scenario;
    let (mut takeovers, mut contacts, mut hand_backs) = (0u32, 0u32, 0u32);
    let (mut engaged_ns, mut goal_ns, mut last_ns) = (None, None, 0u64);
    while let Some(item) = r.next_item() {
        match item.map_err(|e| e.to_string())? {
            Item::Tick(t) => {
                last_ns = t.time.monotonic_ns;
                takeovers += u32::from(t.intervention);
                if t.mode == Mode::Autonomous && engaged_ns.is_none() {
                    engaged_ns = Some(t.time.monotonic_ns);
                }
            }
            Item::Event(e) => {
                if e.kind == EventKind::GoalReached && goal_ns.is_none() {
                    goal_ns = Some(e.time.monotonic_ns);
                }
                if e.kind == EventKind::Warning && e.text.starts_with("wall contact") {
                    contacts += 1;
                }
                // A fault's hand-back (the operator's shows as an intervention).
                if e.kind == EventKind::ModeChange && e.text.starts_with("AUTONOMOUS -> ") && e.text.contains(": ") {
                    hand_backs += 1;
                }
            }
            Item::Frame(_) => {}
        }
    }
    let end = goal_ns.unwrap_or(last_ns);
    let time_s = engaged_ns.map_or(f64::NAN, |e| end.saturating_sub(e) as f64 / 1e9);
    Ok(Some(AttemptRow { target, reached: outcome == EpisodeOutcome::Succeeded, takeovers, time_s, wall_contacts: contacts, hand_backs, source: path.to_path_buf() }))
}

fn read_trials_csv(path: &Path) -> Result<Attempts> {
    let text = crate::files::read_to_string(path).map_err(|e| LearnError::file(path, format!("cannot read it: {e}")))?;
    let mut lines = text.lines();
    let head = csv_fields(lines.next().unwrap_or_default());
    let col = |name: &str| head.iter().position(|h| h == name).ok_or_else(|| LearnError::file(path, format!("has no `{name}` column: not a `cathnav trial --out` table")));
    let (ct, cr, cs, cw, ch) = (col("target")?, col("reached")?, col("time_s")?, col("wall_contacts")?, col("handed_back")?);
    let mut out = Attempts { kind: "trials.csv", ..Default::default() };
    for (i, line) in lines.enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let f = csv_fields(line);
        let get = |c: usize| f.get(c).map(String::as_str).unwrap_or_default();
        let bad = |what: &str| LearnError::file(path, format!("line {}: {what}", i + 2));
        let target: Target = get(ct).parse().map_err(|_| bad("no target"))?;
        let reached = get(cr) == "true";
        let time_s: f64 = get(cs).parse().map_err(|_| bad("time_s is not a number"))?;
        let wall_contacts: u32 = get(cw).parse().map_err(|_| bad("wall_contacts is not a count"))?;
        out.rows.push(AttemptRow { target, reached, takeovers: 0, time_s, wall_contacts, hand_backs: u32::from(!get(ch).is_empty()), source: path.to_path_buf() });
    }
    Ok(out)
}

/// One target's line of the table (target None: all).
#[derive(Clone, Debug, PartialEq)]
pub struct ReportRow {
    pub target: Option<Target>,
    pub attempts: usize,
    pub reached: usize,
    pub lo: f64,
    pub hi: f64,
    /// Reached with at least one takeover on the way.
    pub after_takeover: usize,
    pub takeovers: u32,
    /// Mean time to the goal of the reached attempts (NaN: none).
    pub mean_time_s: f64,
    pub wall_contacts: u32,
    pub hand_backs: u32,
}

impl ReportRow {
    pub fn rate(&self) -> f64 {
        if self.attempts == 0 { f64::NAN } else { self.reached as f64 / self.attempts as f64 }
    }
    pub fn name(&self) -> String {
        self.target.map_or_else(|| "all".into(), |t| t.to_string())
    }
}

/// Per target (in target order), then all.
pub fn table(rows: &[AttemptRow]) -> Vec<ReportRow> {
    let mut targets: Vec<Target> = rows.iter().map(|r| r.target).collect();
    targets.sort();
    targets.dedup();
    let line = |t: Option<Target>| {
        let rs: Vec<&AttemptRow> = rows.iter().filter(|r| t.is_none_or(|t| r.target == t)).collect();
        let reached = rs.iter().filter(|r| r.reached).count();
        let times: Vec<f64> = rs.iter().filter(|r| r.reached && r.time_s.is_finite()).map(|r| r.time_s).collect();
        let (lo, hi) = wilson(reached, rs.len());
        ReportRow {
            target: t,
            attempts: rs.len(),
            reached,
            lo,
            hi,
            after_takeover: rs.iter().filter(|r| r.reached && r.takeovers > 0).count(),
            takeovers: rs.iter().map(|r| r.takeovers).sum(),
            mean_time_s: if times.is_empty() { f64::NAN } else { times.iter().sum::<f64>() / times.len() as f64 },
            wall_contacts: rs.iter().map(|r| r.wall_contacts).sum(),
            hand_backs: rs.iter().map(|r| r.hand_backs).sum(),
        }
    };
    targets.iter().map(|t| line(Some(*t))).chain(std::iter::once(line(None))).collect()
}

fn per(n: u32, of: usize) -> String {
    if of == 0 { "-".into() } else { format!("{:.2}", n as f64 / of as f64) }
}

fn cells(r: &ReportRow) -> Vec<String> {
    let time = if r.mean_time_s.is_finite() { format!("{:.1}", r.mean_time_s) } else { "-".into() };
    vec![
        r.attempts.to_string(),
        r.reached.to_string(),
        format!("{:.1} % ({:.0}-{:.0})", 100.0 * r.rate(), 100.0 * r.lo, 100.0 * r.hi),
        r.after_takeover.to_string(),
        per(r.takeovers, r.attempts),
        time,
        per(r.wall_contacts, r.attempts),
        r.hand_backs.to_string(),
    ]
}

const COLUMNS: [&str; 8] = ["Attempts", "Reached", "Success (95 % Wilson)", "Reached after a takeover", "Takeovers per attempt", "Time to goal (s)", "Wall contacts per attempt", "Hand-backs"];

/// The table in Markdown: one report, or two side by side (`against`).
pub fn markdown(title: &str, a: (&str, &[ReportRow]), against: Option<(&str, &[ReportRow])>) -> String {
    let mut s = format!("**{title}**\n\n");
    match against {
        None => {
            s += &format!("| Target | {} |\n|---|{}\n", COLUMNS.join(" | "), "---:|".repeat(COLUMNS.len()));
            for r in a.1 {
                let name = if r.target.is_none() { format!("**{}**", r.name()) } else { r.name() };
                s += &format!("| {name} | {} |\n", cells(r).join(" | "));
            }
        }
        Some(b) => {
            let short = ["Attempts", "Reached", "Success (95 % Wilson)", "Takeovers per attempt", "Time to goal (s)"];
            let head: Vec<String> = [a.0, b.0].iter().flat_map(|n| short.iter().map(move |c| format!("{n}: {c}"))).collect();
            s += &format!("| Target | {} |\n|---|{}\n", head.join(" | "), "---:|".repeat(head.len()));
            let mut targets: Vec<Option<Target>> = a.1.iter().chain(b.1).map(|r| r.target).filter(|t| t.is_some()).collect();
            targets.sort();
            targets.dedup();
            targets.push(None);
            for t in targets {
                let pick = |rows: &[ReportRow]| -> Vec<String> {
                    match rows.iter().find(|r| r.target == t) {
                        Some(r) => {
                            let c = cells(r);
                            vec![c[0].clone(), c[1].clone(), c[2].clone(), c[4].clone(), c[5].clone()]
                        }
                        None => vec!["-".into(); 5],
                    }
                };
                let name = t.map_or_else(|| "**all**".into(), |t| t.to_string());
                s += &format!("| {name} | {} | {} |\n", pick(a.1).join(" | "), pick(b.1).join(" | "));
            }
        }
    }
    s
}

/// The table as CSV (one report per `label`).
pub fn csv(reports: &[(&str, &[ReportRow])]) -> String {
    let mut s = String::from("report,target,attempts,reached,success,success_lo,success_hi,reached_after_takeover,takeovers,mean_time_to_goal_s,wall_contacts,hand_backs\n");
    for (label, rows) in reports {
        for r in *rows {
            let time = if r.mean_time_s.is_finite() { format!("{:.3}", r.mean_time_s) } else { String::new() };
            s += &format!("{},{},{},{},{:.4},{:.4},{:.4},{},{},{time},{},{}\n", quote(label), r.name(), r.attempts, r.reached, r.rate(), r.lo, r.hi, r.after_takeover, r.takeovers, r.wall_contacts, r.hand_backs);
        }
    }
    s
}

fn quote(s: &str) -> String {
    if s.contains([',', '"', '\n']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_string() }
}

/// Success per target as bars with their 95 % intervals, one colour per report.
pub fn plot(reports: &[(&str, &[ReportRow])], title: &str, path: &Path) -> Result<()> {
    let text = super::plots::font_ready();
    let err = |e: &dyn std::fmt::Display| LearnError::file(path, format!("cannot draw the figure: {e}"));
    let mut names: Vec<Option<Target>> = reports.iter().flat_map(|(_, rows)| rows.iter().map(|r| r.target)).filter(|t| t.is_some()).collect();
    names.sort();
    names.dedup();
    names.push(None);
    let k = reports.len().max(1) as f64;
    {
        let root = BitMapBackend::new(path, (960, 540)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let mut b = ChartBuilder::on(&root);
        b.margin(16).x_label_area_size(if text { 36 } else { 0 }).y_label_area_size(if text { 50 } else { 0 });
        if text {
            b.caption(title, ("sans-serif", 18));
        }
        let n = names.len() as f64;
        let mut c = b.build_cartesian_2d(0.0..n, 0.0..105.0f64).map_err(|e| err(&e))?;
        if text {
            let labels = names.clone();
            c.configure_mesh()
                .disable_x_mesh()
                .light_line_style(WHITE)
                .y_desc("attempts reaching the goal (%)")
                .x_labels(names.len() * 2 + 1)
                .x_label_formatter(&|x| {
                    let i = x.floor() as usize;
                    if (x - i as f64 - 0.5).abs() < 0.26 { labels.get(i).map_or(String::new(), |t| t.map_or_else(|| "all".into(), |t| t.to_string())) } else { String::new() }
                })
                .draw()
                .map_err(|e| err(&e))?;
        }
        let colours = [RGBColor(30, 90, 200), RGBColor(200, 90, 30), RGBColor(20, 140, 60)];
        for (j, (label, rows)) in reports.iter().enumerate() {
            let colour = colours[j % colours.len()];
            let w = 0.8 / k;
            let bars: Vec<(f64, &ReportRow)> = names.iter().enumerate().filter_map(|(i, t)| rows.iter().find(|r| r.target == *t).map(|r| (i as f64 + 0.1 + w * j as f64, r))).collect();
            c.draw_series(bars.iter().map(|(x, r)| Rectangle::new([(*x, 0.0), (*x + w * 0.9, 100.0 * r.rate())], colour.mix(0.75).filled())))
                .map_err(|e| err(&e))?
                .label(label.to_string())
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], colour.filled()));
            for (x, r) in &bars {
                let mid = x + w * 0.45;
                c.draw_series(std::iter::once(PathElement::new(vec![(mid, 100.0 * r.lo), (mid, 100.0 * r.hi)], BLACK.stroke_width(1)))).map_err(|e| err(&e))?;
            }
        }
        if text && reports.len() > 1 {
            c.configure_series_labels().position(SeriesLabelPosition::UpperRight).border_style(BLACK).background_style(WHITE.mix(0.8)).draw().map_err(|e| err(&e))?;
        }
        root.present().map_err(|e| err(&e))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(t: u8, reached: bool, takeovers: u32, time_s: f64) -> AttemptRow {
        AttemptRow { target: Target::new(t).unwrap(), reached, takeovers, time_s, wall_contacts: 1, hand_backs: 0, source: PathBuf::new() }
    }

    #[test]
    fn the_table_counts_per_target_with_wilson_intervals() {
        let rows = [row(1, true, 0, 10.0), row(1, true, 2, 20.0), row(3, false, 1, 40.0)];
        let t = table(&rows);
        assert_eq!(t.len(), 3);
        assert_eq!((t[0].attempts, t[0].reached, t[0].after_takeover, t[0].takeovers), (2, 2, 1, 2));
        assert!((t[0].mean_time_s - 15.0).abs() < 1e-9);
        assert!(t[1].mean_time_s.is_nan(), "no reached attempt, no time to goal");
        let all = &t[2];
        assert_eq!((all.attempts, all.reached, all.wall_contacts), (3, 2, 3));
        assert!(all.lo < 2.0 / 3.0 && all.hi > 2.0 / 3.0);
        let md = markdown("t", ("a", &t), None);
        assert!(md.contains("| P1 | 2 | 2 | 100.0 % (34-100) | 1 | 1.00 | 15.0 | 1.00 | 0 |"), "{md}");
        let two = markdown("t", ("a", &t), Some(("b", &t[..1])));
        assert!(two.contains("| P3 | 1 | 0 | 0.0 % (0-79) | 1.00 | - | - | - | - | - | - |"), "{two}");
        assert_eq!(csv(&[("a", &t)]).lines().count(), 4);
        assert_eq!(csv_fields("P2,0,1,false,\"left, external\",3"), ["P2", "0", "1", "false", "left, external", "3"]);
    }
}
