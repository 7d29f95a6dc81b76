//! The plant's hardware boundary as a library, so that `trms rig` (calibration on the lab PC)
//! and the tests open a board exactly as the plant does. The plant service itself is
//! `main.rs`.

pub mod rig;
