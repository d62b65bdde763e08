//! `runtime dataset`: the SAIL world and its gold episodes as plain JSON for `export/`, so the
//! Python side never parses SAIL itself and both sides agree on every gold action.

use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::sail::{Map, Sail, MAP_NAMES};
use crate::world::{replay, split_of, Episode, GoldError, Split};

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

impl Gold {
    /// `runtime check`'s report: per map its size and how many gold sequences replay.
    pub fn summary(&self, sail: &Sail) -> String {
        let mut s = String::new();
        let mut total = 0;
        for (m, map) in sail.maps.iter().enumerate() {
            let n = sail.instructions[m].len();
            total += n;
            s += &format!("{:>5}: {} nodes, {} edges, {} instructions, {} replay\n", map.name, map.nodes.len(), map.edges.len(), n, self.episodes[m].len());
        }
        let ok: usize = self.episodes.iter().map(Vec::len).sum();
        s += &format!("replay: {ok} of {total} gold action sequences reproduce their path\n");
        for f in &self.failures {
            s += &format!("  does not replay: {f}\n");
        }
        s
    }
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

/// Episodes of one split of the fold that holds out `heldout`, in file order.
pub fn split_episodes(sail: &Sail, heldout: &str, split: Split) -> Result<Vec<Episode>> {
    let g = gold(sail);
    if let Some(f) = g.failures.first() {
        bail!("a gold path does not replay: {f}");
    }
    let mut out = Vec::new();
    for (m, name) in MAP_NAMES.iter().enumerate() {
        let n = sail.instructions[m].len();
        for (i, ep) in g.episodes[m].iter().enumerate() {
            if split_of(heldout, name, i, n) == split {
                out.push(ep.clone());
            }
        }
    }
    Ok(out)
}
