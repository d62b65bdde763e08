//! `runtime worlds`: procedural SAIL-like worlds, rendered with pose and photometric
//! randomisation, for training a vision backbone on maps that are none of SAIL's three.
//!
//! A world follows SAIL's rules: nodes on an integer grid, every edge joins grid neighbours, the
//! graph is connected, an item (one of six kinds) at some nodes, one floor and one wall painting
//! per edge. Hallways grow as straight corridors from existing nodes (a spanning tree), then some
//! loop edges close cycles; floors and paintings are mostly one per maximal straight hallway run,
//! as in SAIL, with some per-edge changes. Everything is drawn from a seeded SplitMix64, so one
//! seed gives one world, and `worlds_job` gives the same bytes for the same arguments.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use rayon::prelude::*;
use serde::Serialize;

use crate::dataset::WorldFile;
use crate::math::Rng;
use crate::photometric::Photometric;
use crate::pose::Heading;
use crate::render::{progress, random_view, view_label, ItemCoverage, LabelsFile, Scene, ViewRecord};
use crate::sail::{Edge, Floor, Item, Map, Node, Wall};

/// The `name` of every generated map (and `labels.json`'s `map`).
pub const NAME: &str = "generated";
pub const MIN_NODES: usize = 12;
pub const MAX_NODES: usize = 40;
/// Grid sides are 4..=MAX_SIDE nodes.
pub const MAX_SIDE: usize = 8;
/// Loop edges added to the spanning tree: up to this share of the node count.
pub const MAX_LOOP_SHARE: f64 = 0.45;
/// Share of nodes with an item: drawn per world in this range.
pub const ITEM_SHARE: (f64, f64) = (0.2, 0.6);
/// Chance that an edge gets its own floor (painting) instead of its run's.
pub const EDGE_FLOOR_CHANGE: f64 = 0.12;
pub const EDGE_WALL_CHANGE: f64 = 0.12;
/// Frame sizes `worlds_job` accepts.
pub const SIZES: (u32, u32) = (8, 1024);
/// Pose jitter of generated views: position within ±JITTER_POS / K of the node (K cells per
/// segment), yaw within ±JITTER_YAW degrees of the labelled direction.
pub const JITTER_POS: f64 = 0.3;
pub const JITTER_YAW: f64 = 10.0;
/// Share of views taken along a hallway (the rest at a node facing one of the four directions).
pub const HALLWAY_SHARE: f64 = 0.25;

/// The seed of world `k` of a run with seed `seed`.
pub fn world_seed(seed: u64, k: usize) -> u64 {
    let mut r = Rng::new(seed ^ (k as u64).wrapping_mul(0xd1b5_4a32_d192_ed03));
    r.next_u64();
    r.next_u64()
}

/// Union-find root with path halving.
fn root(parent: &mut [usize], mut i: usize) -> usize {
    while parent[i] != i {
        parent[i] = parent[parent[i]];
        i = parent[i];
    }
    i
}

/// Picks an index with probability proportional to its (positive) integer weight.
fn weighted(rng: &mut Rng, weights: &[u32]) -> usize {
    let total: u32 = weights.iter().sum();
    let mut t = rng.below(total as usize) as u32;
    for (i, &w) in weights.iter().enumerate() {
        if t < w {
            return i;
        }
        t -= w;
    }
    weights.len() - 1
}

/// A SAIL-like world drawn from `seed`: 12–40 nodes on a grid of at most 8 × 8, connected.
pub fn generate(seed: u64) -> Map {
    let mut rng = Rng::new(seed);
    let target = MIN_NODES + rng.below(MAX_NODES - MIN_NODES + 1);
    // Not every grid point becomes a node: the grid holds at least 1.25 × the nodes.
    let (w, h) = loop {
        let (w, h) = (4 + rng.below(MAX_SIDE - 3), 4 + rng.below(MAX_SIDE - 3));
        if 4 * w * h >= 5 * target {
            break (w, h);
        }
    };
    let (ox, oy) = (rng.below(20) as i32, rng.below(20) as i32);
    let mut occ: Vec<Option<usize>> = vec![None; w * h];
    let mut pos: Vec<(usize, usize)> = Vec::new();
    // Per node, per heading index (0, 90, 180, 270): the neighbour joined that way.
    let mut links: Vec<[Option<usize>; 4]> = Vec::new();
    let step = |(x, y): (usize, usize), d: usize| -> Option<(usize, usize)> {
        let (dx, dy) = Heading::ALL[d].delta();
        let (nx, ny) = (x as i32 + dx, y as i32 + dy);
        (nx >= 0 && ny >= 0 && (nx as usize) < w && (ny as usize) < h).then_some((nx as usize, ny as usize))
    };
    let start = (rng.below(w), rng.below(h));
    occ[start.1 * w + start.0] = Some(0);
    pos.push(start);
    links.push([None; 4]);
    // The spanning tree: straight corridors grown from existing nodes into free grid points,
    // preferring to continue a hallway straight on.
    while pos.len() < target {
        let mut cands = Vec::new();
        let mut weights = Vec::new();
        for (i, &p) in pos.iter().enumerate() {
            for d in 0..4 {
                if let Some(q) = step(p, d) {
                    if occ[q.1 * w + q.0].is_none() {
                        cands.push((i, d));
                        weights.push(if links[i][(d + 2) % 4].is_some() { 4 } else { 1 });
                    }
                }
            }
        }
        if cands.is_empty() {
            break; // the grid is full (cannot happen: it holds more than `target` points)
        }
        let (mut cur, d) = cands[weighted(&mut rng, &weights)];
        let len = 1 + if rng.unit() < 0.4 { rng.below(2) } else { rng.below(6) };
        for _ in 0..len {
            if pos.len() >= target {
                break;
            }
            let Some(q) = step(pos[cur], d) else { break };
            if occ[q.1 * w + q.0].is_some() {
                break;
            }
            let n = pos.len();
            occ[q.1 * w + q.0] = Some(n);
            pos.push(q);
            links.push([None; 4]);
            links[cur][d] = Some(n);
            links[n][(d + 2) % 4] = Some(cur);
            cur = n;
        }
    }
    // Loop edges between grid-neighbour nodes not yet joined, preferring ones that extend a
    // straight hallway.
    let loops = rng.below((pos.len() as f64 * MAX_LOOP_SHARE) as usize + 1);
    for _ in 0..loops {
        let mut cands = Vec::new();
        let mut weights = Vec::new();
        for (i, &p) in pos.iter().enumerate() {
            for d in [1, 2] {
                let Some(q) = step(p, d) else { continue };
                let Some(j) = occ[q.1 * w + q.0] else { continue };
                if links[i][d].is_none() {
                    let straight = links[i][(d + 2) % 4].is_some() || links[j][d].is_some();
                    cands.push((i, d, j));
                    weights.push(if straight { 3 } else { 1 });
                }
            }
        }
        if cands.is_empty() {
            break;
        }
        let (i, d, j) = cands[weighted(&mut rng, &weights)];
        links[i][d] = Some(j);
        links[j][(d + 2) % 4] = Some(i);
    }
    // Edges in node order, each once (from the node it leaves east or south).
    let mut ends = Vec::new();
    for (i, l) in links.iter().enumerate() {
        for d in [1, 2] {
            if let Some(j) = l[d] {
                ends.push((i, j, d));
            }
        }
    }
    // Maximal straight runs: edges meeting head-on at a node are one run.
    let edge_of = |i: usize, d: usize| -> Option<usize> {
        let j = links[i][d]?;
        let (a, b, dd) = if d == 1 || d == 2 { (i, j, d) } else { (j, i, (d + 2) % 4) };
        ends.iter().position(|&e| e == (a, b, dd))
    };
    let mut parent: Vec<usize> = (0..ends.len()).collect();
    for i in 0..pos.len() {
        for d in [1, 2] {
            if let (Some(e), Some(f)) = (edge_of(i, d), edge_of(i, (d + 2) % 4)) {
                let (re, rf) = (root(&mut parent, e), root(&mut parent, f));
                parent[re.max(rf)] = re.min(rf);
            }
        }
    }
    let mut run_style: Vec<Option<(Floor, Wall)>> = vec![None; ends.len()];
    let mut edges = Vec::with_capacity(ends.len());
    for (k, &(a, b, _)) in ends.iter().enumerate() {
        let r = root(&mut parent, k);
        let (mut floor, mut wall) = *run_style[r].get_or_insert_with(|| (Floor::ALL[rng.below(Floor::ALL.len())], Wall::ALL[rng.below(Wall::ALL.len())]));
        if rng.unit() < EDGE_FLOOR_CHANGE {
            floor = Floor::ALL[rng.below(Floor::ALL.len())];
        }
        if rng.unit() < EDGE_WALL_CHANGE {
            wall = Wall::ALL[rng.below(Wall::ALL.len())];
        }
        edges.push(Edge { a, b, wall, floor });
    }
    let share = rng.range(ITEM_SHARE.0, ITEM_SHARE.1);
    let nodes = pos
        .iter()
        .map(|&(x, y)| {
            let item = if rng.unit() < share { Item::ALL[1 + rng.below(Item::ALL.len() - 1)] } else { Item::Empty };
            Node { x: ox + x as i32, y: oy + y as i32, item }
        })
        .collect();
    Map::new(NAME, nodes, edges).expect("generated maps join grid neighbours once each")
}

/// One generated view: a continuous pose, the node and direction it is labelled with, and the
/// seed of its photometric randomisation.
#[derive(Clone, Debug, PartialEq)]
pub struct GeneratedView {
    pub x: f32,
    pub y: f32,
    pub yaw: f32,
    pub node: (i32, i32),
    pub direction: u16,
    pub photo_seed: u64,
}

/// `count` seeded views of `map`: most inside a node's square (within ±0.3/K of its centre)
/// facing one of the four directions, the rest (`HALLWAY_SHARE`) on a segment between a node and
/// the segment's midpoint facing along it, like `runtime render --augment`; yaw within ±10° of
/// the labelled direction. Labelled with the nearest node and direction.
pub fn view_poses(map: &Map, count: usize, seed: u64) -> Vec<GeneratedView> {
    let mut rng = Rng::new(seed);
    (0..count)
        .map(|_| {
            let v = random_view(map, &mut rng, HALLWAY_SHARE, JITTER_POS, JITTER_YAW);
            GeneratedView { x: v.x, y: v.y, yaw: v.yaw, node: v.node, direction: v.direction, photo_seed: rng.next_u64() }
        })
        .collect()
}

/// Renders a generated view: the photometrically randomised frame, and the item coverage of the
/// clean frame (photometry moves no pixel).
pub fn render_generated(scene: &Scene, v: &GeneratedView, size: u32) -> (Vec<u8>, ItemCoverage) {
    let (mut rgb, cover) = scene.render_with_items(v.x, v.y, v.yaw, size);
    Photometric::random(v.photo_seed).apply(&mut rgb, size);
    (rgb, cover)
}

/// The seed of world `world`'s views (poses and photometry), from the world's seed.
pub fn views_seed(world_seed: u64) -> u64 {
    world_seed ^ 0x5851_f42d_4c95_7f2d
}

/// PNG file name of view `v` of world `k`.
pub fn view_file(k: usize, v: usize) -> String {
    format!("w{k:04}_v{v:04}.png")
}

pub struct WorldsOptions {
    pub seed: u64,
    pub count: usize,
    pub views: usize,
    pub size: u32,
    pub out: PathBuf,
}

#[derive(Debug, Clone, Serialize)]
pub struct WorldsReport {
    pub out: std::path::PathBuf,
    pub size: u32,
    pub worlds: usize,
    pub frames: usize,
    pub nodes: usize,
    pub edges: usize,
    pub seconds: f64,
}

#[derive(Serialize)]
struct WorldEntry<'a> {
    world: usize,
    seed: u64,
    #[serde(flatten)]
    map: WorldFile<'a>,
}

#[derive(Serialize)]
struct WorldsFile<'a> {
    seed: u64,
    worlds: Vec<WorldEntry<'a>>,
}

/// Generates `count` worlds from `seed` (world k from `world_seed(seed, k)`), renders `views`
/// randomised views of each in parallel, and writes `w{k:04}_v{v:04}.png`, `labels.json` (the
/// schema of `runtime render`'s, each view with its `world`) and `worlds.json` into `out`.
pub fn worlds_job(o: &WorldsOptions) -> Result<WorldsReport> {
    anyhow::ensure!(o.count > 0, "--count must be at least 1");
    anyhow::ensure!(o.views > 0, "--views must be at least 1");
    anyhow::ensure!(o.size >= SIZES.0 && o.size <= SIZES.1, "--size must be between {} and {}, not {}", SIZES.0, SIZES.1, o.size);
    write_worlds(o, &o.out)
}

fn write_worlds(o: &WorldsOptions, out: &Path) -> Result<WorldsReport> {
    let t0 = Instant::now();
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let seeds: Vec<u64> = (0..o.count).map(|k| world_seed(o.seed, k)).collect();
    let maps: Vec<Map> = seeds.par_iter().map(|&s| generate(s)).collect();
    let scenes: Vec<Scene> = maps.par_iter().map(Scene::new).collect();
    let jobs: Vec<(usize, usize, GeneratedView)> = maps
        .iter()
        .enumerate()
        .flat_map(|(k, m)| view_poses(m, o.views, views_seed(seeds[k])).into_iter().enumerate().map(move |(v, g)| (k, v, g)))
        .collect();
    // Write the world file first: an unwritable folder fails before any rendering.
    let worlds = WorldsFile {
        seed: o.seed,
        worlds: maps.iter().enumerate().map(|(k, m)| WorldEntry { world: k, seed: seeds[k], map: WorldFile { name: m.name, nodes: &m.nodes, edges: &m.edges } }).collect(),
    };
    let p = out.join("worlds.json");
    std::fs::write(&p, serde_json::to_vec_pretty(&worlds)?).with_context(|| format!("cannot write {}", p.display()))?;
    let pb = progress(jobs.len(), &format!("worlds {}", o.count));
    let records: Vec<Result<ViewRecord>> = jobs
        .par_iter()
        .map(|(k, v, g)| {
            let (rgb, cover) = render_generated(&scenes[*k], g, o.size);
            let file = view_file(*k, *v);
            let img = image::RgbImage::from_raw(o.size, o.size, rgb).expect("frame has size × size × 3 bytes");
            let p = out.join(&file);
            img.save_with_format(&p, image::ImageFormat::Png).with_context(|| format!("cannot write {}", p.display()))?;
            pb.inc(1);
            Ok(ViewRecord {
                file,
                x: g.x,
                y: g.y,
                yaw: g.yaw,
                node: [g.node.0, g.node.1],
                direction: g.direction,
                label: view_label(&maps[*k], g.node.0, g.node.1, g.direction, &cover),
                world: Some(*k),
            })
        })
        .collect();
    pb.finish();
    let views = records.into_iter().collect::<Result<Vec<_>>>()?;
    let frames = views.len();
    let labels = LabelsFile { map: NAME, size: o.size, perturb: None, views };
    let p = out.join("labels.json");
    std::fs::write(&p, serde_json::to_vec_pretty(&labels)?).with_context(|| format!("cannot write {}", p.display()))?;
    Ok(WorldsReport {
        out: o.out.clone(),
        size: o.size,
        worlds: maps.len(),
        frames,
        nodes: maps.iter().map(|m| m.nodes.len()).sum(),
        edges: maps.iter().map(|m| m.edges.len()).sum(),
        seconds: t0.elapsed().as_secs_f64(),
    })
}

impl std::fmt::Display for WorldsReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let r = self;
        writeln!(
            f,
            "wrote {} frames of {} generated worlds ({} nodes, {} edges) at {s}x{s}, labels.json and worlds.json to {} in {:.1} s ({:.1} frames/s)",
            r.frames, r.worlds, r.nodes, r.edges, r.out.display(), r.seconds, r.frames as f64 / r.seconds, s = r.size
        )
    }
}
