//! `cathnav sim bench`: the simulator's speed on one core (this thread).

use std::sync::Arc;
use std::time::Instant;

use crate::rig::{Frame, Target};
use crate::sim::{ExpertEpisode, Phantom, SimConfig, SimRig};

#[derive(serde::Serialize)]
struct Figures {
    width: u32,
    height: u32,
    render_fps: f64,
    expert_step_fps: f64,
    kinematics_step_fps: f64,
}

/// Runs expert episodes over all nine targets until `frames` ticks are done.
fn expert_ticks(cfg: SimConfig, phantom: &Arc<Phantom>, frames: u64, seed: u64, render: bool) -> f64 {
    let start = Instant::now();
    let mut n = 0;
    let mut k = 0u64;
    while n < frames {
        let t = Target::new((k % 9) as u8 + 1).unwrap_or_else(|_| unreachable!());
        let Ok(mut ep) = ExpertEpisode::new(cfg, phantom.clone(), t, seed + k, render) else { break };
        while n < frames && ep.next_tick().is_some() {
            n += 1;
        }
        k += 1;
    }
    n as f64 / start.elapsed().as_secs_f64()
}

pub fn run(cfg: SimConfig, phantom: Arc<Phantom>, frames: u64, seed: u64, json: bool) -> anyhow::Result<()> {
    let frames = frames.max(100);
    // Render only: the catheter in a fixed pose, frame after frame.
    let mut rig = SimRig::new(cfg, phantom.clone(), seed)?;
    for _ in 0..200 {
        rig.apply(crate::rig::JoystickState::new(1.0, 0.0, 0.2));
    }
    let mut frame = Frame::default();
    rig.render(&mut frame); // warm up
    let start = Instant::now();
    for _ in 0..frames {
        rig.render(&mut frame);
    }
    let render_fps = frames as f64 / start.elapsed().as_secs_f64();
    let expert_step_fps = expert_ticks(cfg, &phantom, frames, seed, true);
    let kinematics_step_fps = expert_ticks(cfg, &phantom, frames * 10, seed, false);
    let f = Figures { width: cfg.camera.width, height: cfg.camera.height, render_fps, expert_step_fps, kinematics_step_fps };
    if json {
        println!("{}", serde_json::to_string_pretty(&f)?);
    } else {
        println!("simulator speed on one core, {}x{} frames:", f.width, f.height);
        println!("  render only:                 {:>9.0} frames/s", f.render_fps);
        println!("  expert step with rendering:  {:>9.0} ticks/s", f.expert_step_fps);
        println!("  expert step, kinematics only:{:>9.0} ticks/s", f.kinematics_step_fps);
        let paper = 26_244.0; // frames of the paper's 45 episodes (Table I)
        println!("  the paper-sized dataset ({paper} frames) renders in about {:.1} s", paper / f.expert_step_fps);
    }
    Ok(())
}
