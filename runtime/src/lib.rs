//! sailnav: a step-wise runtime for robots that follow spoken route instructions from what
//! their cameras see.
//!
//! The modules follow the data: poses → SAIL data → world → renderer → frames → model (tract graphs)
//! → beam → navigator → eval / daemon.

pub mod pose;
pub mod sail;
pub mod world;
pub mod dataset;
pub mod tokenizer;
pub mod kernels;
pub mod plan;
pub mod lstm;
pub mod softmax;
pub mod morton;
#[cfg(feature = "ort")]
pub mod native;
pub mod model;
pub mod beam;
pub mod observe;
pub(crate) mod math;
pub mod photometric;
pub mod perturb;
pub mod atlas;
pub mod navigator;
pub mod probe;
pub mod rng;
pub mod heap;
pub mod render;
pub mod worlds;
pub mod draw;
pub mod run;
pub mod eval;
pub mod paragraph;
pub mod robustness;
pub mod report;
pub mod signal;
pub mod ipc;
pub mod gate;
pub mod daemon;
pub mod fuzz;
pub mod sim;
pub mod drive;
pub mod bench;
pub mod soak;
