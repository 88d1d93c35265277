//! The bottom of FusionLoc's stack, below the wire formats and the model:
//! [`sensor`] (what a robot measures: laser scans, planar poses in the
//! site's map frame, camera frames and their decoding within limits) and
//! [`fsutil`] (atomic file writes, shared by model files, checkpoints and
//! the registry). Depends on no other FusionLoc crate.

pub mod fsutil;
pub mod sensor;
