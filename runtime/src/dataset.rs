//! `runtime dataset`: the SAIL world and its gold episodes as plain JSON for `export/`, so the
//! Python side never parses SAIL itself and both sides agree on every gold action.

use std::path::Path;

use anyhow::{Context, Result};
use serde::Serialize;

use crate::sail::{Map, Sail, MAP_NAMES};
use crate::world::{replay, Episode, GoldError};

/// A map as `<map>.world.json` holds it (and `runtime worlds`' worlds.json, per world): nodes
/// with x, y, item; edges with a, b (indices into nodes), wall, floor.
#[derive(Serialize)]
pub(crate) struct WorldFile<'a> {
    pub name: &'a str,
    pub nodes: &'a [crate::sail::Node],
    pub edges: &'a [crate::sail::Edge],
}

/// Gold episodes of every map, and the instances whose path cannot be replayed, with why.
pub struct Gold {
    pub episodes: Vec<Vec<Episode>>,
    pub failures: Vec<GoldError>,
}

/// Derives every gold action sequence and checks that replaying it reproduces the path.
pub fn gold(sail: &Sail) -> Gold {
    let mut episodes = Vec::new();
    let mut failures = Vec::new();
    for (m, map) in sail.maps.iter().enumerate() {
        let mut eps = Vec::new();
        for ins in &sail.instructions[m] {
            match Episode::from_instruction(map, ins).and_then(|ep| check_replay(map, ins, ep)) {
                Ok(ep) => eps.push(ep),
                Err(e) => failures.push(e),
            }
        }
        episodes.push(eps);
    }
    Gold { episodes, failures }
}

fn check_replay(map: &Map, ins: &crate::sail::Instruction, ep: Episode) -> Result<Episode, GoldError> {
    let poses = replay(map, ep.start, &ep.actions).expect("gold actions are legal by construction");
    // The replayed poses must contain the path in order (a 180° turn adds one pose between).
    let mut it = poses.iter();
    for (i, p) in ins.path.iter().enumerate() {
        if !it.any(|q| q == p) {
            return Err(GoldError { id: ins.id.clone(), map: ins.map, index: i, from: ins.path[0], to: *p, why: "replay does not reach this pose".into() });
        }
    }
    Ok(ep)
}

/// A paragraph as `<map>.paragraphs.json` holds it: the text as SAIL has it (whitespace
/// collapsed), the start and goal poses, and the splitter's sentences (`paragraph::split`),
/// so export/ can check its own splitter against the runtime's.
#[derive(Serialize)]
struct ParagraphFile<'a> {
    id: &'a str,
    map: &'a str,
    text: &'a str,
    start: crate::pose::Pose,
    goal: crate::pose::Pose,
    split: &'a [String],
}

/// Writes `<map>.world.json`, `<map>.episodes.json` and `<map>.paragraphs.json` for every map
/// into `out`.
pub fn write_dataset(sail: &Sail, out: &Path) -> Result<Gold> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let gold = gold(sail);
    for (m, name) in MAP_NAMES.iter().enumerate() {
        let map = &sail.maps[m];
        let world = WorldFile { name, nodes: &map.nodes, edges: &map.edges };
        let p = out.join(format!("{name}.world.json"));
        std::fs::write(&p, serde_json::to_vec_pretty(&world)?).with_context(|| format!("cannot write {}", p.display()))?;
        let p = out.join(format!("{name}.episodes.json"));
        std::fs::write(&p, serde_json::to_vec(&gold.episodes[m])?).with_context(|| format!("cannot write {}", p.display()))?;
        let paragraphs = crate::paragraph::paragraphs_of(&crate::sail::load_paragraphs(&sail.dir, name)?, &sail.instructions[m]);
        let rows: Vec<ParagraphFile> =
            paragraphs.iter().map(|p| ParagraphFile { id: &p.id, map: p.map, text: &p.text, start: p.start, goal: p.goal, split: &p.split }).collect();
        let p = out.join(format!("{name}.paragraphs.json"));
        std::fs::write(&p, serde_json::to_vec(&rows)?).with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(gold)
}
