//! Scene labels: what a correct perception reports for a node and absolute direction. Training
//! targets for a vision backbone only, never an input at inference.

use serde::{Deserialize, Serialize};

use crate::pose::Heading;
use crate::sail::{Item, Map};

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SceneLabel {
    /// Floor of the hallway segment ahead; null where no hallway leaves ahead.
    pub floor_ahead: Option<String>,
    /// Painting on the walls of the segment ahead.
    pub wall_ahead: Option<String>,
    /// Item at the current node ("" = none).
    pub item_here: String,
    /// Item at the node ahead ("" = none); null where there is no node ahead.
    pub item_ahead: Option<String>,
    /// Floor of the segment after the one ahead, if the hallway continues straight.
    pub floor_ahead2: Option<String>,
    /// Item at the node two segments ahead, if the hallway continues straight.
    pub item_ahead2: Option<String>,
    /// Whether a hallway leaves the node ahead (MOVE is legal).
    pub continues: bool,
    pub open_left: bool,
    pub open_right: bool,
    /// Segments straight ahead before the hallway ends.
    pub steps_to_wall: u32,
}

/// The label of node (x, y) facing absolute `direction` (rounded to a multiple of 90). A point
/// that is not a node of the map gets an all-closed label with no item.
pub fn scene_label(map: &Map, x: i32, y: i32, direction: u16) -> SceneLabel {
    let dir = Heading::nearest(direction as f32);
    let item_here = map.node_at(x, y).map(|n| map.nodes[n].item.name()).unwrap_or("").to_string();
    let ahead = map.edge_ahead(x, y, dir);
    let (mut floor_ahead, mut wall_ahead, mut item_ahead, mut floor_ahead2, mut item_ahead2) = (None, None, None, None, None);
    if let Some((e, b)) = ahead {
        floor_ahead = Some(e.floor.name().to_string());
        wall_ahead = Some(e.wall.name().to_string());
        let nb = &map.nodes[b];
        item_ahead = Some(nb.item.name().to_string());
        if let Some((e2, c)) = map.edge_ahead(nb.x, nb.y, dir) {
            floor_ahead2 = Some(e2.floor.name().to_string());
            item_ahead2 = Some(map.nodes[c].item.name().to_string());
        }
    }
    let mut steps = 0u32;
    let (mut cx, mut cy) = (x, y);
    while let Some((_, b)) = map.edge_ahead(cx, cy, dir) {
        steps += 1;
        (cx, cy) = (map.nodes[b].x, map.nodes[b].y);
        if steps as usize > map.nodes.len() {
            break;
        }
    }
    SceneLabel {
        floor_ahead,
        wall_ahead,
        item_here,
        item_ahead,
        floor_ahead2,
        item_ahead2,
        continues: ahead.is_some(),
        open_left: map.edge_ahead(x, y, dir.left()).is_some(),
        open_right: map.edge_ahead(x, y, dir.right()).is_some(),
        steps_to_wall: steps,
    }
}

/// Smallest share of a frame's primary-ray samples an item must cover to count as visible.
pub const ITEM_VISIBLE_MIN: f32 = 0.01;

/// Which item kinds a rendered view's primary rays hit first (before floor, wall or sky).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ItemCoverage {
    /// Samples per `Item` index; index 0 (`Item::Empty`) counts the samples that hit no item.
    pub samples: [u32; Item::ALL.len()],
    /// All samples of the frame (size² × supersampling²).
    pub total: u32,
    /// Per pixel, row-major: the `Item` index of the kind hit by most of the pixel's samples
    /// where items cover at least half of them, else 0.
    pub mask: Vec<u8>,
}

impl ItemCoverage {
    pub fn new(size: u32) -> ItemCoverage {
        ItemCoverage { samples: [0; Item::ALL.len()], total: 0, mask: vec![0; (size * size) as usize] }
    }

    /// Share of the frame's samples that hit `item` (0 for `Item::Empty`).
    pub fn share(&self, item: Item) -> f32 {
        if item == Item::Empty || self.total == 0 { 0.0 } else { self.samples[item.index()] as f32 / self.total as f32 }
    }

    /// The item kind covering the largest share of the frame (ties: the first in `Item::ALL`)
    /// and that share; (`Item::Empty`, 0) where no ray hits an item.
    pub fn largest(&self) -> (Item, f32) {
        let mut best = (Item::Empty, 0u32);
        for &it in &Item::ALL[1..] {
            if self.samples[it.index()] > best.1 {
                best = (it, self.samples[it.index()]);
            }
        }
        (best.0, self.share(best.0))
    }

    /// The item a correct perception reports as seen: the largest if it covers at least
    /// `ITEM_VISIBLE_MIN` of the frame, else `Item::Empty`.
    pub fn visible(&self) -> Item {
        let (it, share) = self.largest();
        if share >= ITEM_VISIBLE_MIN { it } else { Item::Empty }
    }
}

/// What `labels.json` holds per view: the scene label of the view's node and snapped direction,
/// and what the frame itself shows of the items.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewLabel {
    #[serde(flatten)]
    pub scene: SceneLabel,
    /// The item kind covering the largest share of the frame's pixels if that share is at least
    /// 1 % ("" = none).
    pub item_visible: String,
    /// The largest share of the frame any one item kind covers, in 0..1 (also when below 1 %).
    pub item_pixels: f32,
}

/// The label of a rendered view labelled with node (x, y) and `direction`.
pub fn view_label(map: &Map, x: i32, y: i32, direction: u16, cover: &ItemCoverage) -> ViewLabel {
    ViewLabel { scene: scene_label(map, x, y, direction), item_visible: cover.visible().name().to_string(), item_pixels: cover.largest().1 }
}
