//! What the conformance tests share: the project root and the fixture files' types
//! (`fixtures/<model>/episodes.json`, written by `python -m export.fixtures`).
#![allow(dead_code)] // each test crate reads the fields it checks

use std::path::{Path, PathBuf};

use sailnav::pose::Pose;
use sailnav::world::Action;
use serde::Deserialize;

pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[derive(Deserialize)]
pub struct Decode {
    pub actions: Vec<Action>,
    #[serde(rename = "final")]
    pub final_pose: Pose,
    pub score: f64,
}

#[derive(Deserialize)]
pub struct Episode {
    pub id: String,
    pub map: String,
    pub text: String,
    pub tokens: Vec<i64>,
    pub start: Pose,
    pub gold: Vec<Action>,
    pub teacher_log_probs: Vec<[f32; 4]>,
    pub greedy: Decode,
    pub beam: Decode,
}

#[derive(Deserialize)]
pub struct Episodes {
    pub model: String,
    pub beam_width: usize,
    pub episodes: Vec<Episode>,
}
