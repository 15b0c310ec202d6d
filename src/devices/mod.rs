//! Input and sensing devices: the camera, the Xbox pad, and the keyboard
//! stick (for SSH sessions without a pad). Each sits behind a small trait
//! with a scripted source for tests.

pub mod camera;
pub mod keyboard;
pub mod pad;
