//! The console's own figures (`cathnav bench console`): how long a full
//! redraw takes, and how many bytes the terminal receives per second with
//! the camera view on. Both run the real `update` and `draw` on the
//! simulated rig's expert episode, without a terminal.

use std::io::{self, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use ratatui::backend::{CrosstermBackend, TestBackend};
use ratatui::layout::Rect;
use ratatui::{Terminal, TerminalOptions, Viewport};

use super::app::{App, AppSetup, Msg, RecordingEntry, update};
use super::keys::KeyMap;
use super::theme::ColourDepth;
use super::view;
use crate::control::Fault;
use crate::control::session::{EpisodeOutcome, Health, PolicyStatus, RecordingStatus, ReplayStatus, TickUpdate};
use crate::rig::{CommandSource, Event, EventKind, JoystickState, Mode, Target, Timestamp};
use crate::sim::{ExpertEpisode, Phantom, SimConfig};

/// A writer that only counts (the count is shared: the backend keeps the writer).
#[derive(Clone, Default)]
pub struct Counter(pub Arc<AtomicU64>);

impl Write for Counter {
    fn write(&mut self, b: &[u8]) -> io::Result<usize> {
        self.0.fetch_add(b.len() as u64, Ordering::Relaxed);
        Ok(b.len())
    }
    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// The expert's episode to P3 (seed 1) as the session would publish it.
pub struct Feed {
    ep: ExpertEpisode,
}

impl Feed {
    pub fn new() -> Option<Self> {
        let ep = ExpertEpisode::new(SimConfig::default(), Arc::new(Phantom::default()), Target::new(3).ok()?, 1, true).ok()?;
        Some(Self { ep })
    }

    /// The next tick's snapshot (None once the episode is over).
    pub fn next(&mut self, mode: Mode) -> Option<TickUpdate> {
        let t = self.ep.next_tick()?;
        let mut record = t.record();
        record.mode = mode;
        record.source = match mode {
            Mode::Manual => CommandSource::Operator,
            Mode::Autonomous => CommandSource::Policy,
            Mode::Replay => CommandSource::Replay,
            Mode::Stopped => CommandSource::None,
        };
        if mode == Mode::Stopped {
            record.commanded = JoystickState::ZERO;
        }
        let s = record.time.seconds();
        Some(TickUpdate {
            record,
            wanted: t.command,
            goal: Target::new(3).ok(),
            goal_reached: t.reached,
            frame: t.frame.map(Arc::new),
            health: Health { rig: "sim".into(), rig_ok: true, camera_fps: 30.0, pad: None, jitter_p50_ms: 0.2, jitter_p99_ms: 0.9, overruns: 0, log_file: Some(PathBuf::from("~/.local/state/cathnav/logs/cathnav.log")) },
            last_reason: (mode == Mode::Stopped).then_some(Fault::OperatorStop),
            recording: RecordingStatus {
                open: (mode == Mode::Manual).then(|| PathBuf::from("recordings/ep-0004.mcap")),
                elapsed_s: s,
                closed: 3,
                last: Some(PathBuf::from("recordings/ep-0003.mcap")),
                free_disk_bytes: Some(123_400_000_000),
                last_outcome: Default::default(),
                folder: PathBuf::from("recordings"),
            },
            replay: (mode == Mode::Replay).then(|| ReplayStatus { path: PathBuf::from("recordings/ep-0002.mcap"), tick: record.tick, ticks: 300, speed: 1.0, paused: false, playing: true, to_rig: false, recorded: Some(record) }),
            policy: (mode == Mode::Autonomous).then(|| PolicyStatus {
                checkpoint: PathBuf::from("policies/demo"),
                proposal: Some(t.command),
                latency_p50_ms: 4.2,
                latency_p99_ms: 7.9,
                kept_up_ticks: record.tick,
                window: 50,
                warm: 50,
                rate_hz: 30.0,
                planned_ahead: 14,
                age_ms: 33.0,
                engaging: None,
                window_s: 2.0,
            }),
            faults: Vec::new(),
            contact: false,
            marks: None,
            trial: None,
        })
    }
}

/// A console in `mode` after `ticks` ticks of the expert's episode, at `w`x`h`:
/// the same every run (the snapshots and the benchmarks use it).
pub fn fixture(mode: Mode, w: u16, h: u16, ticks: u64) -> App {
    let setup = AppSetup { goal: Target::new(3).unwrap_or_else(|_| unreachable!()), log_file: None, ..Default::default() };
    let mut app = App::new(setup, KeyMap::default());
    app.depth = ColourDepth::TrueColour;
    update(&mut app, Msg::Resize { width: w, height: h });
    update(
        &mut app,
        Msg::Recordings(
            (1..=3)
                .rev()
                .map(|i| RecordingEntry { name: format!("ep-000{i}.mcap"), path: format!("recordings/ep-000{i}.mcap").into(), bytes: 4_200_000 * i, outcome: if i == 2 { EpisodeOutcome::Succeeded } else { EpisodeOutcome::Unmarked } })
                .collect(),
        ),
    );
    let Some(mut feed) = Feed::new() else { return app };
    let mut last = None;
    for i in 0..ticks {
        let Some(u) = feed.next(mode) else { break };
        if i == 20
            && let Some(f) = &u.frame
        {
            update(&mut app, Msg::GoalImage(Target::new(3).unwrap_or_else(|_| unreachable!()), f.clone()));
        }
        last = Some(u.record.time);
        update(&mut app, Msg::Update(Box::new(u)));
    }
    let t = last.unwrap_or_default();
    let ev = |kind, text: &str, dt: u64| Event::new(Timestamp { monotonic_ns: t.monotonic_ns.saturating_sub(dt), wall_ns: 0 }, kind, text);
    for e in [
        ev(EventKind::Info, "simulated rig ready (seed 1)", 2_000_000_000),
        ev(EventKind::Recording, "recording recordings/ep-0004.mcap", 1_500_000_000),
        ev(EventKind::ModeChange, &format!("{} -> {}", if mode == Mode::Manual { "STOPPED" } else { "MANUAL" }, mode.banner()), 500_000_000),
    ] {
        update(&mut app, Msg::Event(e));
    }
    update(&mut app, Msg::Tick { now_s: t.seconds() });
    app
}

/// Median and worst microseconds of one full redraw (a fresh buffer every
/// time, so every cell is drawn and diffed).
pub fn redraw_us(w: u16, h: u16, iterations: usize) -> (f64, f64) {
    let app = fixture(Mode::Autonomous, w, h, 60);
    let mut times = Vec::with_capacity(iterations);
    let Ok(mut term) = Terminal::new(TestBackend::new(w, h));
    for _ in 0..iterations {
        let t = Instant::now();
        let _ = term.clear();
        let _ = term.draw(|f| view::draw(&app, f));
        times.push(t.elapsed().as_secs_f64() * 1e6);
    }
    let [p50, max] = crate::stats::percentiles(times, [50.0, 100.0]);
    (p50, max)
}

/// Bytes the terminal receives per second over `seconds` of the expert's
/// episode at 30 ticks a second, redrawing every tick as the console does.
pub fn bytes_per_second(w: u16, h: u16, seconds: f64, camera_fps: f64, show_camera: bool, depth: ColourDepth) -> f64 {
    let setup = AppSetup { goal: Target::new(3).unwrap_or_else(|_| unreachable!()), camera_fps, show_camera, ..Default::default() };
    let mut app = App::new(setup, KeyMap::default());
    app.depth = depth;
    update(&mut app, Msg::Resize { width: w, height: h });
    let Some(mut feed) = Feed::new() else { return f64::NAN };
    let opts = TerminalOptions { viewport: Viewport::Fixed(Rect::new(0, 0, w, h)) };
    let count = Counter::default();
    let Ok(mut term) = Terminal::with_options(CrosstermBackend::new(count.clone()), opts) else { return f64::NAN };
    let ticks = (seconds * 30.0) as u64;
    let mut warm = 0;
    for i in 0..ticks + 30 {
        let Some(u) = feed.next(Mode::Manual) else { break };
        let now = u.record.time.seconds();
        update(&mut app, Msg::Update(Box::new(u)));
        update(&mut app, Msg::Tick { now_s: now });
        let _ = term.draw(|f| view::draw(&app, f));
        if i == 29 {
            // The first second paints the whole screen once: not the steady rate.
            warm = count.0.load(Ordering::Relaxed);
        }
    }
    (count.0.load(Ordering::Relaxed) - warm) as f64 / seconds
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_camera_view_costs_bytes_and_the_cap_limits_them() {
        let off = bytes_per_second(160, 48, 2.0, 5.0, false, ColourDepth::TrueColour);
        let five = bytes_per_second(160, 48, 2.0, 5.0, true, ColourDepth::TrueColour);
        let thirty = bytes_per_second(160, 48, 2.0, 30.0, true, ColourDepth::TrueColour);
        assert!(off < five && five < thirty, "off {off} five {five} thirty {thirty}");
    }
}
