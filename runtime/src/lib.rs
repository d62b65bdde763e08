//! sailnav: a step-wise runtime for robots that follow spoken route instructions from what
//! their cameras see.
//!
//! The modules follow the data: SAIL data → world → renderer → frames → model (tract graphs)
//! → beam → navigator → eval / daemon.

pub mod sail;
pub mod world;
pub mod dataset;
