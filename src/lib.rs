//! cathnav: the operator console for a three-axis robotic catheter rig and
//! its learned pilot, DINO-CVA. See DESIGN.md in the shared folder and
//! `manual/` for the operator's view.

#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod atomic;
pub mod cli;
pub mod config;
pub mod console;
pub mod control;
pub mod devices;
pub mod files;
pub mod learn;
pub mod logging;
pub mod output;
pub mod policy;
pub mod ranges;
pub mod record;
pub mod rig;
pub mod sim;
pub mod stats;
pub mod worker;

#[cfg(test)]
mod fuzz;
