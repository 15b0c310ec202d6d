//! Input and sensing devices: the keyboard stick (for SSH sessions without a
//! pad); the pad and the camera come with the rig-link work.

pub mod keyboard;
