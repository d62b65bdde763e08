//! Scene labels: what a correct perception reports for a node and absolute direction. Training
//! targets for a vision backbone only, never an input at inference.

use serde::{Deserialize, Serialize};

use crate::sail::Map;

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

/// `direction` rounded to the nearest multiple of 90, in 0..360.
pub fn snap_direction(direction: f32) -> u16 {
    let d = (direction / 90.0).round() as i64;
    (d.rem_euclid(4) * 90) as u16
}

/// The label of node (x, y) facing absolute `direction` (rounded to a multiple of 90). A point
/// that is not a node of the map gets an all-closed label with no item.
pub fn scene_label(map: &Map, x: i32, y: i32, direction: u16) -> SceneLabel {
    let dir = snap_direction(direction as f32);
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
        open_left: map.edge_ahead(x, y, (dir + 270) % 360).is_some(),
        open_right: map.edge_ahead(x, y, (dir + 90) % 360).is_some(),
        steps_to_wall: steps,
    }
}
