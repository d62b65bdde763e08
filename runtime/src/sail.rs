//! SAIL data as distributed for the single-sentence task: maps (XML) and instructions (JSON).
//!
//! Read from `../shared/sail` by default (`--sail DIR` or `SAIL_DIR` override); never copied
//! into the project.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::pose::{Heading, Pose};

/// The three SAIL maps, in the order every table of this project uses.
pub const MAP_NAMES: [&str; 3] = ["grid", "jelly", "l"];

#[derive(Debug, thiserror::Error)]
pub enum SailError {
    #[error("cannot read {path}: {source} (is the SAIL data there? set --sail DIR or SAIL_DIR)")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {what}")]
    Malformed { path: PathBuf, what: String },
    #[error("unknown map {0:?}: expected one of grid, jelly, l")]
    UnknownMap(String),
}

fn malformed(path: &Path, what: impl Into<String>) -> SailError {
    SailError::Malformed { path: path.to_path_buf(), what: what.into() }
}

/// The SAIL directory: explicit argument, else `SAIL_DIR`, else `../shared/sail`.
pub fn sail_dir(explicit: Option<&Path>) -> PathBuf {
    if let Some(p) = explicit {
        return p.to_path_buf();
    }
    if let Some(p) = std::env::var_os("SAIL_DIR") {
        return PathBuf::from(p);
    }
    // Relative to the workspace root, which is where cargo, CI and the README run from;
    // fall back to the crate's own location for tests run from `runtime/`.
    let cwd = PathBuf::from("../shared/sail");
    if cwd.exists() {
        return cwd;
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/sail")
}

pub fn check_map_name(name: &str) -> Result<&'static str, SailError> {
    MAP_NAMES.iter().copied().find(|m| *m == name.to_ascii_lowercase()).ok_or_else(|| SailError::UnknownMap(name.to_string()))
}

/// A closed set of names: `ALL`, `name`, `parse`, `index`, `Display` and lowercase serde names.
/// Also used outside this module (`perturb::Perturbation`).
macro_rules! named_enum {
    ($(#[$m:meta])* $name:ident { $($var:ident = $s:literal),* $(,)? }) => {
        $(#[$m])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, ::serde::Serialize)]
        #[serde(rename_all = "lowercase")]
        pub enum $name { $($var),* }
        impl $name {
            pub const ALL: &'static [$name] = &[$($name::$var),*];
            pub fn name(self) -> &'static str { match self { $($name::$var => $s),* } }
            pub fn parse(s: &str) -> Option<$name> { match s { $($s => Some($name::$var),)* _ => None } }
            pub fn index(self) -> usize { self as usize }
        }
        impl ::std::fmt::Display for $name {
            fn fmt(&self, f: &mut ::std::fmt::Formatter<'_>) -> ::std::fmt::Result { f.write_str(self.name()) }
        }
    };
}
pub(crate) use named_enum;

named_enum!(
    /// What stands at a node. `Empty` is the XML's `item=""`.
    Item { Empty = "", Barstool = "barstool", Chair = "chair", Easel = "easel", Hatrack = "hatrack", Lamp = "lamp", Sofa = "sofa" }
);
named_enum!(
    /// Floor pattern of a hallway segment.
    Floor { Blue = "blue", Brick = "brick", Concrete = "concrete", Flower = "flower", Grass = "grass", Gravel = "gravel", Wood = "wood", Yellow = "yellow" }
);
named_enum!(
    /// Painting hung on the walls of a hallway segment.
    Wall { Butterfly = "butterfly", Fish = "fish", Tower = "tower" }
);

#[derive(Clone, Debug, Serialize)]
pub struct Node {
    pub x: i32,
    pub y: i32,
    pub item: Item,
}

/// A hallway segment between two grid-neighbour nodes (indices into `Map::nodes`).
#[derive(Clone, Debug, Serialize)]
pub struct Edge {
    pub a: usize,
    pub b: usize,
    pub wall: Wall,
    pub floor: Floor,
}

#[derive(Clone, Debug)]
pub struct Map {
    pub name: &'static str,
    pub nodes: Vec<Node>,
    pub edges: Vec<Edge>,
    at: HashMap<(i32, i32), usize>,
    between: HashMap<(usize, usize), usize>,
}

impl Map {
    /// Builds a map from parts, checking that edges join grid neighbours and are not repeated.
    pub fn new(name: &'static str, nodes: Vec<Node>, edges: Vec<Edge>) -> Result<Map, String> {
        let mut at = HashMap::new();
        for (i, n) in nodes.iter().enumerate() {
            if at.insert((n.x, n.y), i).is_some() {
                return Err(format!("node ({},{}) appears twice", n.x, n.y));
            }
        }
        let mut between = HashMap::new();
        for (k, e) in edges.iter().enumerate() {
            let (p, q) = (&nodes[e.a], &nodes[e.b]);
            if (p.x - q.x).abs() + (p.y - q.y).abs() != 1 {
                return Err(format!("edge ({},{})-({},{}) does not join grid neighbours", p.x, p.y, q.x, q.y));
            }
            if between.insert((e.a, e.b), k).is_some() || between.insert((e.b, e.a), k).is_some() {
                return Err(format!("edge ({},{})-({},{}) appears twice", p.x, p.y, q.x, q.y));
            }
        }
        Ok(Map { name, nodes, edges, at, between })
    }

    pub fn node_at(&self, x: i32, y: i32) -> Option<usize> {
        self.at.get(&(x, y)).copied()
    }

    /// The edge joining two nodes, if any.
    pub fn edge_between(&self, a: usize, b: usize) -> Option<&Edge> {
        self.between.get(&(a, b)).map(|&k| &self.edges[k])
    }

    /// The edge leaving (x, y) in the given absolute heading, and the node it reaches.
    pub fn edge_ahead(&self, x: i32, y: i32, heading: Heading) -> Option<(&Edge, usize)> {
        let a = self.node_at(x, y)?;
        let (dx, dy) = heading.delta();
        let b = self.node_at(x + dx, y + dy)?;
        self.edge_between(a, b).map(|e| (e, b))
    }

    /// Bounding box of the node coordinates: (min_x, min_y, max_x, max_y).
    pub fn bounds(&self) -> (i32, i32, i32, i32) {
        let xs = self.nodes.iter().map(|n| n.x);
        let ys = self.nodes.iter().map(|n| n.y);
        (xs.clone().min().unwrap_or(0), ys.clone().min().unwrap_or(0), xs.max().unwrap_or(0), ys.max().unwrap_or(0))
    }
}

pub fn map_path(dir: &Path, name: &str) -> PathBuf {
    dir.join("maps").join(format!("{name}.xml"))
}

pub fn load_map(dir: &Path, name: &str) -> Result<Map, SailError> {
    let name = check_map_name(name)?;
    let path = map_path(dir, name);
    let text = std::fs::read_to_string(&path).map_err(|source| SailError::Io { path: path.clone(), source })?;
    parse_map(&path, name, &text)
}

/// Parses a map's XML. Every error names the file, the line and the element.
pub fn parse_map(path: &Path, name: &'static str, text: &str) -> Result<Map, SailError> {
    let doc = roxmltree::Document::parse(text).map_err(|e| malformed(path, format!("not well-formed XML: {e}")))?;
    let at = |n: roxmltree::Node| {
        let pos = doc.text_pos_at(n.range().start);
        format!("line {}: <{}>", pos.row, n.tag_name().name())
    };
    let attr = |n: roxmltree::Node, a: &str| -> Result<String, SailError> {
        n.attribute(a).map(str::to_string).ok_or_else(|| malformed(path, format!("{}: missing attribute {a:?}", at(n))))
    };
    let int = |n: roxmltree::Node, s: &str| -> Result<i32, SailError> {
        s.trim().parse().map_err(|_| malformed(path, format!("{}: {s:?} is not an integer", at(n))))
    };
    let mut nodes = Vec::new();
    for n in doc.descendants().filter(|n| n.has_tag_name("node")) {
        let item_s = attr(n, "item")?;
        let item = Item::parse(&item_s).ok_or_else(|| {
            malformed(path, format!("{}: unknown item {item_s:?} (expected one of barstool, chair, easel, hatrack, lamp, sofa or empty)", at(n)))
        })?;
        nodes.push(Node { x: int(n, &attr(n, "x")?)?, y: int(n, &attr(n, "y")?)?, item });
    }
    if nodes.is_empty() {
        return Err(malformed(path, "no <node> elements"));
    }
    let index: HashMap<(i32, i32), usize> = nodes.iter().enumerate().map(|(i, n)| ((n.x, n.y), i)).collect();
    let mut edges = Vec::new();
    for e in doc.descendants().filter(|n| n.has_tag_name("edge")) {
        let mut ends = [0usize; 2];
        for (k, key) in ["node1", "node2"].iter().enumerate() {
            let s = attr(e, key)?;
            let (x, y) = s.split_once(',').ok_or_else(|| malformed(path, format!("{}: {key}={s:?} is not \"x,y\"", at(e))))?;
            let (x, y) = (int(e, x)?, int(e, y)?);
            ends[k] = *index.get(&(x, y)).ok_or_else(|| malformed(path, format!("{}: {key}=({x},{y}) is not a node of the map", at(e))))?;
        }
        let wall_s = attr(e, "wall")?;
        let wall = Wall::parse(&wall_s)
            .ok_or_else(|| malformed(path, format!("{}: unknown wall painting {wall_s:?} (expected butterfly, fish or tower)", at(e))))?;
        let floor_s = attr(e, "floor")?;
        let floor = Floor::parse(&floor_s).ok_or_else(|| {
            malformed(path, format!("{}: unknown floor {floor_s:?} (expected blue, brick, concrete, flower, grass, gravel, wood or yellow)", at(e)))
        })?;
        edges.push(Edge { a: ends[0], b: ends[1], wall, floor });
    }
    Map::new(name, nodes, edges).map_err(|what| malformed(path, what))
}

/// One single-sentence (or paragraph) instruction with its gold path.
#[derive(Clone, Debug, Serialize)]
pub struct Instruction {
    pub id: String,
    pub map: &'static str,
    pub text: String,
    /// First element is the start pose; each next element follows one action.
    pub path: Vec<Pose>,
}

pub fn instructions_path(dir: &Path, kind: &str, map: &str) -> PathBuf {
    dir.join("instructions").join(format!("{kind}.{map}.json"))
}

/// Single-sentence instructions of a map, in file order.
pub fn load_instructions(dir: &Path, map: &str) -> Result<Vec<Instruction>, SailError> {
    load_instruction_file(dir, "SingleSentence", map)
}

/// Paragraph instructions of a map, in file order.
pub fn load_paragraphs(dir: &Path, map: &str) -> Result<Vec<Instruction>, SailError> {
    load_instruction_file(dir, "Paragraph", map)
}

fn load_instruction_file(dir: &Path, kind: &str, map: &str) -> Result<Vec<Instruction>, SailError> {
    let map = check_map_name(map)?;
    let path = instructions_path(dir, kind, map);
    let text = std::fs::read_to_string(&path).map_err(|source| SailError::Io { path: path.clone(), source })?;
    parse_instructions(&path, map, &text)
}

/// `"x"` or `{"__text": "x", ...}`: SAIL stores some fields one way, some the other.
fn text_field(v: &serde_json::Value) -> Option<&str> {
    v.as_str().or_else(|| v.get("__text").and_then(|t| t.as_str()))
}

pub fn parse_instructions(path: &Path, map: &'static str, text: &str) -> Result<Vec<Instruction>, SailError> {
    let doc: serde_json::Value = serde_json::from_str(text).map_err(|e| malformed(path, format!("not valid JSON: {e}")))?;
    let examples = doc
        .pointer("/examples/example")
        .and_then(|v| v.as_array())
        .ok_or_else(|| malformed(path, "missing the array examples.example"))?;
    let mut out = Vec::with_capacity(examples.len());
    for (i, ex) in examples.iter().enumerate() {
        let id = ex.get("_id").and_then(|v| v.as_str()).unwrap_or("?").to_string();
        let at = format!("example {i} (id {id})");
        let text = ex.get("instruction").and_then(text_field).ok_or_else(|| malformed(path, format!("{at}: missing instruction text")))?;
        let p = ex.get("path").and_then(text_field).ok_or_else(|| malformed(path, format!("{at}: missing path")))?;
        let path_poses = parse_path(p).map_err(|e| malformed(path, format!("{at}: path {e}")))?;
        out.push(Instruction { id, map, text: text.split_whitespace().collect::<Vec<_>>().join(" "), path: path_poses });
    }
    Ok(out)
}

/// Parses `[(x, y, heading), ...]`.
pub fn parse_path(s: &str) -> Result<Vec<Pose>, String> {
    let s = s.trim();
    let inner = s.strip_prefix('[').and_then(|s| s.strip_suffix(']')).ok_or_else(|| format!("{s:?} is not a [...] list"))?;
    let mut poses = Vec::new();
    for tuple in inner.split(')').map(str::trim).filter(|t| !t.is_empty()) {
        let tuple = tuple.trim_start_matches(',').trim().strip_prefix('(').ok_or_else(|| format!("{tuple:?} is not a (x, y, heading) tuple"))?;
        let parts: Vec<&str> = tuple.split(',').map(str::trim).collect();
        if parts.len() != 3 {
            return Err(format!("({tuple}) does not have three numbers"));
        }
        let nums: Result<Vec<i32>, _> = parts.iter().map(|p| p.parse::<i32>()).collect();
        let nums = nums.map_err(|_| format!("({tuple}) has a non-integer"))?;
        // Any multiple of 90 names a heading (-90 is 270, 450 is 90).
        let heading = Heading::from_degrees(nums[2].rem_euclid(360) as u16).map_err(|_| format!("({tuple}) heading is not a multiple of 90"))?;
        poses.push(Pose::new(nums[0], nums[1], heading));
    }
    if poses.is_empty() {
        return Err("is empty".into());
    }
    Ok(poses)
}

/// All three maps and their single-sentence instructions.
pub struct Sail {
    pub dir: PathBuf,
    pub maps: Vec<Map>,
    pub instructions: Vec<Vec<Instruction>>,
}

impl Sail {
    pub fn load(dir: &Path) -> Result<Sail, SailError> {
        let mut maps = Vec::new();
        let mut instructions = Vec::new();
        for m in MAP_NAMES {
            maps.push(load_map(dir, m)?);
            instructions.push(load_instructions(dir, m)?);
        }
        Ok(Sail { dir: dir.to_path_buf(), maps, instructions })
    }

    pub fn map(&self, name: &str) -> Result<&Map, SailError> {
        let name = check_map_name(name)?;
        Ok(&self.maps[MAP_NAMES.iter().position(|m| *m == name).unwrap()])
    }

    pub fn instructions_of(&self, name: &str) -> Result<&[Instruction], SailError> {
        let name = check_map_name(name)?;
        Ok(&self.instructions[MAP_NAMES.iter().position(|m| *m == name).unwrap()])
    }
}
