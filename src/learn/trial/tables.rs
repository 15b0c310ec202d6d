//! A trial's tables: per target, as markdown and CSV, the plan line, the tracks' plot.

use super::*;

/// Per target: runs, successes, mean time to target of the successful runs,
/// mean wall contacts and centreline distance.
#[derive(Clone, Debug, Serialize)]
pub struct TargetSummary {
    pub target: Target,
    pub runs: usize,
    pub reached: usize,
    pub success: f64,
    pub mean_time_s: Option<f64>,
    pub mean_contacts: f64,
    pub mean_centreline_mm: f64,
    pub handbacks: usize,
    /// Bifurcations passed into the right branch, of those the runs chose at.
    pub bifurcations_right: usize,
    pub bifurcations_tried: usize,
}

pub fn summarise(results: &[RunResult]) -> Vec<TargetSummary> {
    let mut by: BTreeMap<Target, Vec<&RunResult>> = BTreeMap::new();
    for r in results {
        by.entry(r.target).or_default().push(r);
    }
    by.into_iter()
        .map(|(target, rs)| {
            let ok: Vec<&&RunResult> = rs.iter().filter(|r| r.reached).collect();
            let n = rs.len().max(1) as f64;
            TargetSummary {
                target,
                runs: rs.len(),
                reached: ok.len(),
                success: ok.len() as f64 / n,
                mean_time_s: (!ok.is_empty()).then(|| ok.iter().map(|r| r.time_s).sum::<f64>() / ok.len() as f64),
                mean_contacts: rs.iter().map(|r| r.wall_contacts as f64).sum::<f64>() / n,
                mean_centreline_mm: rs.iter().map(|r| r.mean_centreline_mm).sum::<f64>() / n,
                handbacks: rs.iter().filter(|r| r.handed_back.is_some()).count(),
                bifurcations_right: rs.iter().map(|r| r.bifurcations_right).sum(),
                bifurcations_tried: rs.iter().map(|r| r.bifurcations_tried()).sum(),
            }
        })
        .collect()
}

/// The summary as a markdown table with a total row.
pub fn markdown(title: &str, s: &[TargetSummary]) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "**{title}**\n");
    let _ = writeln!(out, "| Target | Runs | Reached | Success | Time to target (s) | Wall contacts | Centreline (mm) | Hand-backs | Bifurcations right |");
    let _ = writeln!(out, "|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    let right = |r: usize, tried: usize| if tried == 0 { "-".to_string() } else { format!("{r} of {tried}") };
    for t in s {
        let time = t.mean_time_s.map(|v| format!("{v:.1}")).unwrap_or_else(|| "-".into());
        let _ = writeln!(out, "| {} | {} | {} | {:.0} % | {time} | {:.2} | {:.2} | {} | {} |", t.target, t.runs, t.reached, t.success * 100.0, t.mean_contacts, t.mean_centreline_mm, t.handbacks, right(t.bifurcations_right, t.bifurcations_tried));
    }
    let runs: usize = s.iter().map(|t| t.runs).sum();
    let reached: usize = s.iter().map(|t| t.reached).sum();
    let (br, bt): (usize, usize) = (s.iter().map(|t| t.bifurcations_right).sum(), s.iter().map(|t| t.bifurcations_tried).sum());
    let share = if bt == 0 { String::new() } else { format!(" ({:.0} %)", 100.0 * br as f64 / bt as f64) };
    let _ = writeln!(out, "| all | {runs} | {reached} | {:.1} % | | | | {} | {}{share} |", 100.0 * reached as f64 / runs.max(1) as f64, s.iter().map(|t| t.handbacks).sum::<usize>(), right(br, bt));
    out
}

/// The policy's plans over all runs: how many it made per second and
/// which entry of their chunks drove a tick, on average.
pub fn plan_line(results: &[RunResult]) -> String {
    let n = results.len().max(1) as f64;
    let rate = results.iter().map(|r| r.plans_per_s).sum::<f64>() / n;
    let entry = results.iter().map(|r| r.mean_plan_entry).sum::<f64>() / n;
    // Over runs: the median run's step and the worst run's tails.
    let p50 = crate::stats::median(&results.iter().map(|r| r.step_ms_p50).collect::<Vec<_>>());
    let worst = |f: fn(&RunResult) -> f64| results.iter().map(f).filter(|v| v.is_finite()).fold(0.0, f64::max);
    let stale = results.iter().filter(|r| r.handed_back.as_deref().is_some_and(|h| h.starts_with("StaleProposal") || h.starts_with("PolicyTooSlow"))).count();
    format!(
        "plans {rate:.1} per second on average; chunk entry driving a tick {entry:.2} on average, p95 at most {:.0} (0: each tick its newest plan's first command); policy step p50 {p50:.1} ms, p99 at most {:.1} ms; {stale} of {} runs handed back for a stale or slow plan",
        worst(|r| r.plan_entry_p95),
        worst(|r| r.step_ms_p99),
        results.len()
    )
}

/// Success per anatomy, a line each, and the spread over anatomies (for
/// trials over a range of them).
pub fn anatomy_lines(results: &[RunResult]) -> String {
    let mut anatomies: Vec<u64> = results.iter().map(|r| r.anatomy).collect();
    anatomies.sort_unstable();
    anatomies.dedup();
    let mut s = String::new();
    let mut rates = Vec::new();
    for a in &anatomies {
        let of: Vec<&RunResult> = results.iter().filter(|r| r.anatomy == *a).collect();
        let ok = of.iter().filter(|r| r.reached).count();
        let missed: Vec<String> = of.iter().filter(|r| !r.reached).map(|r| r.target.to_string()).collect();
        rates.push(ok as f64 / of.len().max(1) as f64 * 100.0);
        let _ = writeln!(s, "anatomy {a:>4}: {ok}/{} reached{}", of.len(), if missed.is_empty() { String::new() } else { format!(" (missed {})", missed.join(", ")) });
    }
    let [lo, mid] = crate::stats::percentiles(rates.clone(), [0.0, 50.0]);
    let all = results.iter().filter(|r| r.reached).count();
    let _ = writeln!(s, "over {} anatomies: {all}/{} reached ({:.1} %); per anatomy median {mid:.0} %, worst {lo:.0} %", anatomies.len(), results.len(), all as f64 / results.len().max(1) as f64 * 100.0);
    s
}

pub fn csv(results: &[RunResult]) -> String {
    // Text fields are quoted: a hand-back's reason holds commas.
    let quote = |t: &str| if t.is_empty() { String::new() } else { format!("\"{}\"", t.replace('"', "\"\"")) };
    let mut s = String::from(
        "target,run,seed,reached,time_s,wall_contacts,mean_centreline_mm,closest_mm,ended_near,wrong_branch,wrong_branch_s,bifurcations,bifurcations_right,handed_back,step_ms_p50,step_cpu_ms_p50,anatomy,plans_per_s,mean_plan_entry,plan_entry_p95,step_ms_p99\n",
    );
    for r in results {
        let near = r.ended_near.map(|t| t.to_string()).unwrap_or_default();
        let (wb, wb_s) = r.wrong_branch.as_ref().map(|(v, t)| (quote(v), format!("{t:.2}"))).unwrap_or_default();
        let hb = quote(r.handed_back.as_deref().unwrap_or(""));
        let cpu = if r.step_cpu_ms_p50.is_finite() { format!("{:.3}", r.step_cpu_ms_p50) } else { String::new() };
        let _ = writeln!(
            s,
            "{},{},{},{},{:.3},{},{:.3},{:.2},{near},{wb},{wb_s},{},{},{hb},{:.3},{cpu},{},{:.2},{:.2},{:.0},{:.3}",
            r.target, r.run, r.seed, r.reached, r.time_s, r.wall_contacts, r.mean_centreline_mm, r.closest_mm, r.bifurcations, r.bifurcations_right, r.step_ms_p50, r.anatomy, r.plans_per_s, r.mean_plan_entry, r.plan_entry_p95, r.step_ms_p99
        );
    }
    s
}

/// A `trials.csv` line's fields, as `csv` writes them (a quoted text may
/// hold commas and doubled quotes).
pub fn csv_fields(line: &str) -> Vec<String> {
    let (mut out, mut cur, mut quoted) = (Vec::new(), String::new(), false);
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '"' if quoted && chars.peek() == Some(&'"') => {
                cur.push('"');
                chars.next();
            }
            '"' => quoted = !quoted,
            ',' if !quoted => out.push(std::mem::take(&mut cur)),
            c => cur.push(c),
        }
    }
    out.push(cur);
    out
}

/// How many runs of a `trials.csv` (as `csv` writes it) reached their
/// target, of how many; an error names the line that is not one.
pub fn reached_in_csv(text: &str) -> std::result::Result<(usize, usize), String> {
    tally_of_csv(text).map(|t| (t.reached(), t.runs()))
}

/// A trial's runs as `trials.csv` has them: per target, reached and runs.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Tally {
    pub by_target: std::collections::BTreeMap<String, (usize, usize)>,
    pub handbacks: usize,
}

impl Tally {
    pub fn reached(&self) -> usize {
        self.by_target.values().map(|(k, _)| k).sum()
    }
    pub fn runs(&self) -> usize {
        self.by_target.values().map(|(_, n)| n).sum()
    }
    /// The targets with a run that missed.
    pub fn missed(&self) -> Vec<Target> {
        self.by_target.iter().filter(|(_, (k, n))| k < n).filter_map(|(t, _)| t.parse().ok()).collect()
    }
    pub fn add(&mut self, other: &Tally) {
        for (t, (k, n)) in &other.by_target {
            let e = self.by_target.entry(t.clone()).or_default();
            e.0 += k;
            e.1 += n;
        }
        self.handbacks += other.handbacks;
    }
}

/// Reads a `trials.csv` (as `trial --out` writes it) into a tally; the error names the line.
pub fn tally_of_csv(text: &str) -> std::result::Result<Tally, String> {
    let mut lines = text.lines();
    let header = lines.next().unwrap_or_default();
    if !header.starts_with("target,run,seed,reached,") {
        return Err("does not start with trials.csv's header (target,run,seed,reached,...)".into());
    }
    let handed = header.split(',').position(|h| h == "handed_back");
    let mut t = Tally::default();
    for (i, l) in lines.enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let f = crate::learn::trial::csv_fields(l);
        let reached = match f.get(3).map(String::as_str) {
            Some("true") => 1,
            Some("false") => 0,
            _ => return Err(format!("line {} has no reached field (true or false)", i + 2)),
        };
        let e = t.by_target.entry(f[0].clone()).or_default();
        e.0 += reached;
        e.1 += 1;
        if handed.and_then(|h| f.get(h)).is_some_and(|v| !v.is_empty()) {
            t.handbacks += 1;
        }
    }
    Ok(t)
}

/// Every trial's tip path over an ideal picture of the phantom.
pub fn plot(results: &[RunResult], sim: &SimConfig, title: &str, path: &Path) -> Result<()> {
    let cam = CameraConfig { width: 600, height: 600, ..CameraConfig::ideal() };
    let phantom = sim.phantom()?;
    let renderer = crate::sim::render::Renderer::new(&cam, sim.catheter.diameter_mm, &phantom, 0);
    let bg = renderer.background_rgb();
    let tracks: Vec<Track> = results.iter().map(|r| Track { points: r.track.iter().map(|p| renderer.pose.project(*p)).collect(), reached: r.reached }).collect();
    trajectories(&bg, cam.width, cam.height, &tracks, title, path)
}
