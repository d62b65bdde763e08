//! The 3D world of one map and the per-pixel ray caster.
//!
//! Geometry (units = hallway widths): the map is laid on a grid of unit cells. Node (x, y) is the
//! cell (PAD + (x - min_x)·K, PAD + (y - min_y)·K), so grid neighbours are K = 3 cells apart and a
//! hallway segment is the K - 1 cells between them: three hallway widths from node centre to
//! node centre. Everything that is not a node or an edge cell is solid wall, WALL_H high. Paintings
//! hang on both side walls in the middle of each segment; each item stands inside its node square,
//! against a wall where there is one.

use crate::math::{clamp01, exp_neg, mix, scale, v3, Rgb, V3};
use super::objects::{self, Hit, Object};
use super::textures;
use crate::pose::Heading;
use crate::sail::{Floor, Item, Map};

/// Cells per map unit (node centre to node centre).
pub const K: i32 = 3;
/// Solid cells around the map.
const PAD: i32 = 2;
pub const EYE_H: f32 = 0.62;
pub const WALL_H: f32 = 1.6;
/// Painting: half width along the wall, bottom and top of the frame.
const PAINT_HW: f32 = 0.48;
const PAINT_Y0: f32 = 0.42;
const PAINT_Y1: f32 = 1.12;
const FRAME_W: f32 = 0.045;
const FOG_D: f32 = 16.0;
const FOG: Rgb = [0.60, 0.62, 0.66];
const LIGHT: V3 = v3(0.37, 0.80, 0.47);

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Cell {
    Solid,
    Node(u16),
    Edge(u16),
}

pub struct Scene {
    w: i32,
    h: i32,
    min_x: i32,
    min_y: i32,
    cells: Vec<Cell>,
    /// Per cell: the object whose bounding circle overlaps it.
    cell_obj: Vec<Option<u16>>,
    objects: Vec<Object>,
    /// Per object: the item it shows.
    object_items: Vec<Item>,
    /// Per node, per direction (0, 90, 180, 270): the edge leaving that way.
    node_edges: Vec<[Option<u16>; 4]>,
    node_centre: Vec<(f32, f32)>,
    /// Per edge: horizontal (along x)?, midpoint along its axis, floor, wall painting.
    edge_info: Vec<(bool, f32, Floor, crate::sail::Wall)>,
}

impl Scene {
    pub fn new(map: &Map) -> Scene {
        let (min_x, min_y, max_x, max_y) = map.bounds();
        let w = (max_x - min_x) * K + 1 + 2 * PAD;
        let h = (max_y - min_y) * K + 1 + 2 * PAD;
        let mut s = Scene {
            w,
            h,
            min_x,
            min_y,
            cells: vec![Cell::Solid; (w * h) as usize],
            cell_obj: vec![None; (w * h) as usize],
            objects: Vec::new(),
            object_items: Vec::new(),
            node_edges: vec![[None; 4]; map.nodes.len()],
            node_centre: Vec::new(),
            edge_info: Vec::new(),
        };
        for (i, n) in map.nodes.iter().enumerate() {
            let (cx, cz) = s.node_cell(n.x, n.y);
            s.set(cx, cz, Cell::Node(i as u16));
            s.node_centre.push((cx as f32 + 0.5, cz as f32 + 0.5));
            for (k, hd) in Heading::ALL.into_iter().enumerate() {
                if let Some((e, _)) = map.edge_ahead(n.x, n.y, hd) {
                    let ei = map.edges.iter().position(|x| std::ptr::eq(x, e)).unwrap();
                    s.node_edges[i][k] = Some(ei as u16);
                }
            }
        }
        for (ei, e) in map.edges.iter().enumerate() {
            let (a, b) = (&map.nodes[e.a], &map.nodes[e.b]);
            let (ca, cb) = (s.node_cell(a.x, a.y), s.node_cell(b.x, b.y));
            let horizontal = ca.1 == cb.1;
            let (lo, hi) = if horizontal { (ca.0.min(cb.0), ca.0.max(cb.0)) } else { (ca.1.min(cb.1), ca.1.max(cb.1)) };
            for t in lo + 1..hi {
                if horizontal { s.set(t, ca.1, Cell::Edge(ei as u16)) } else { s.set(ca.0, t, Cell::Edge(ei as u16)) }
            }
            s.edge_info.push((horizontal, (lo + hi) as f32 * 0.5 + 0.5, e.floor, e.wall));
        }
        for (i, n) in map.nodes.iter().enumerate() {
            let open: Vec<bool> = (0..4).map(|k| s.node_edges[i][k].is_some()).collect();
            if let Some(obj) = place_object(n.item, s.node_centre[i], &open) {
                let oi = s.objects.len() as u16;
                let (ox, oz, r) = (obj.cx, obj.cz, obj.radius);
                for cz in (oz - r).floor() as i32..=(oz + r).floor() as i32 {
                    for cx in (ox - r).floor() as i32..=(ox + r).floor() as i32 {
                        if s.cell(cx, cz) != Cell::Solid {
                            s.cell_obj[(cz * w + cx) as usize] = Some(oi);
                        }
                    }
                }
                s.objects.push(obj);
                s.object_items.push(n.item);
            }
        }
        s
    }

    fn node_cell(&self, x: i32, y: i32) -> (i32, i32) {
        (PAD + (x - self.min_x) * K, PAD + (y - self.min_y) * K)
    }

    /// World position (cell units) of a continuous SAIL position.
    pub fn world_pos(&self, x: f32, y: f32) -> (f32, f32) {
        (PAD as f32 + (x - self.min_x as f32) * K as f32 + 0.5, PAD as f32 + (y - self.min_y as f32) * K as f32 + 0.5)
    }

    fn set(&mut self, cx: i32, cz: i32, c: Cell) {
        let w = self.w;
        self.cells[(cz * w + cx) as usize] = c;
    }

    fn cell(&self, cx: i32, cz: i32) -> Cell {
        if cx < 0 || cz < 0 || cx >= self.w || cz >= self.h { Cell::Solid } else { self.cells[(cz * self.w + cx) as usize] }
    }

    /// Colour seen along the ray o + t d (|d| = 1); `pix` is the angular size of one sample.
    pub fn trace(&self, o: V3, d: V3, pix: f32) -> Rgb {
        self.trace_hit(o, d, pix).0
    }

    /// The item kind of object `oi` (an index `trace_hit` returns).
    pub fn object_item(&self, oi: u16) -> Item {
        self.object_items[oi as usize]
    }

    /// Like `trace` (the same colour, bit for bit), and the object the ray hits first, if it
    /// hits one before the floor, a wall or the sky.
    pub fn trace_hit(&self, o: V3, d: V3, pix: f32) -> (Rgb, Option<u16>) {
        let (mut cx, mut cz) = (o.x.floor() as i32, o.z.floor() as i32);
        if self.cell(cx, cz) == Cell::Solid {
            return ([0.12, 0.11, 0.10], None);
        }
        const INF: f32 = f32::INFINITY;
        let sx: i32 = if d.x > 0.0 { 1 } else { -1 };
        let sz: i32 = if d.z > 0.0 { 1 } else { -1 };
        let dtx = if d.x != 0.0 { 1.0 / d.x.abs() } else { INF };
        let dtz = if d.z != 0.0 { 1.0 / d.z.abs() } else { INF };
        let mut tmx = if d.x > 0.0 { (cx as f32 + 1.0 - o.x) / d.x } else if d.x < 0.0 { (cx as f32 - o.x) / d.x } else { INF };
        let mut tmz = if d.z > 0.0 { (cz as f32 + 1.0 - o.z) / d.z } else if d.z < 0.0 { (cz as f32 - o.z) / d.z } else { INF };
        let t_floor = if d.y < 0.0 { o.y / -d.y } else { INF };
        let mut t_enter = 0.0f32;
        for _ in 0..4096 {
            let t_exit = tmx.min(tmz);
            let t_end = t_exit.min(t_floor);
            if let Some(oi) = self.cell_obj[(cz * self.w + cx) as usize] {
                if let Some(hit) = self.objects[oi as usize].hit(o, d, t_enter.max(1e-4), t_end) {
                    return (fog(shade_object(&hit, d), hit.t), Some(oi));
                }
            }
            if t_floor <= t_exit {
                let p = o + d * t_floor;
                let foot = t_floor * pix / (-d.y).max(0.02);
                return (fog(self.floor(cx, cz, p, foot), t_floor), None);
            }
            let prev = self.cell(cx, cz);
            let along_x = tmx < tmz;
            if along_x {
                cx += sx;
                t_enter = tmx;
                tmx += dtx;
            } else {
                cz += sz;
                t_enter = tmz;
                tmz += dtz;
            }
            if self.cell(cx, cz) == Cell::Solid {
                let p = o + d * t_enter;
                if p.y >= WALL_H {
                    return (sky(d), None);
                }
                let n = if along_x { v3(-sx as f32, 0.0, 0.0) } else { v3(0.0, 0.0, -sz as f32) };
                return (fog(self.wall(prev, p, n), t_enter), None);
            }
        }
        (sky(d), None)
    }

    fn floor(&self, cx: i32, cz: i32, p: V3, foot: f32) -> Rgb {
        let edge = match self.cell(cx, cz) {
            Cell::Edge(e) => Some(e),
            Cell::Node(n) => {
                let (ux, uz) = (p.x - self.node_centre[n as usize].0, p.z - self.node_centre[n as usize].1);
                let side = if ux.abs() > uz.abs() { if ux > 0.0 { 1 } else { 3 } } else if uz < 0.0 { 0 } else { 2 };
                let es = &self.node_edges[n as usize];
                es[side].or(es[(side + 2) % 4]).or(es.iter().flatten().next().copied())
            }
            Cell::Solid => None,
        };
        let mut c = match edge {
            Some(e) => {
                let (horizontal, _, floor, _) = self.edge_info[e as usize];
                let (a, b) = if horizontal { (p.x, p.z) } else { (p.z, p.x) };
                textures::floor_color(floor, a, b, foot)
            }
            None => textures::PLAIN_FLOOR,
        };
        // Contact shadow along the foot of the walls.
        let (fx, fz) = (p.x - cx as f32, p.z - cz as f32);
        let mut dmin = 1.0f32;
        if self.cell(cx - 1, cz) == Cell::Solid {
            dmin = dmin.min(fx);
        }
        if self.cell(cx + 1, cz) == Cell::Solid {
            dmin = dmin.min(1.0 - fx);
        }
        if self.cell(cx, cz - 1) == Cell::Solid {
            dmin = dmin.min(fz);
        }
        if self.cell(cx, cz + 1) == Cell::Solid {
            dmin = dmin.min(1.0 - fz);
        }
        let ao = 1.0 - 0.35 * clamp01(1.0 - dmin / 0.18);
        c = scale(c, ao);
        c
    }

    fn wall(&self, from: Cell, p: V3, n: V3) -> Rgb {
        let along = if n.x != 0.0 { p.z } else { p.x };
        let side = if n.x != 0.0 { 0.80 } else { 0.95 };
        let mut c = textures::wall_color(p.y, along);
        if let Cell::Edge(e) = from {
            let (_, mid, _, wall) = self.edge_info[e as usize];
            let s = along - mid;
            if s.abs() < PAINT_HW && p.y > PAINT_Y0 && p.y < PAINT_Y1 {
                if s.abs() > PAINT_HW - FRAME_W || p.y < PAINT_Y0 + FRAME_W || p.y > PAINT_Y1 - FRAME_W {
                    c = textures::FRAME;
                } else {
                    // u runs left to right for a viewer facing the wall (facing -n).
                    let right = if n.x != 0.0 { -n.x } else { n.z };
                    let iw = PAINT_HW - FRAME_W;
                    let u = 0.5 + s * right / (2.0 * iw);
                    let v = (p.y - PAINT_Y0 - FRAME_W) / (PAINT_Y1 - PAINT_Y0 - 2.0 * FRAME_W);
                    c = textures::painting(wall, u, v);
                }
            }
        }
        scale(c, side)
    }
}

fn shade_object(hit: &Hit, d: V3) -> Rgb {
    if hit.glow {
        return hit.color;
    }
    let n = if hit.n.dot(d) > 0.0 { -hit.n } else { hit.n };
    let l = LIGHT.norm();
    let k = 0.55 + 0.45 * n.dot(l).max(0.0);
    scale(hit.color, k)
}

fn fog(c: Rgb, t: f32) -> Rgb {
    mix(FOG, c, exp_neg(t / FOG_D))
}

fn sky(d: V3) -> Rgb {
    mix([0.80, 0.84, 0.90], [0.55, 0.68, 0.88], clamp01(d.y * 2.0))
}

/// Where an item stands in its node square (centre (ncx, ncz)) given which sides are open
/// (N, E, S, W): against a closed side, preferring one whose opposite side is open (so the item
/// is seen down that hallway from the neighbouring node); in a corner where all four are open.
fn place_object(item: crate::sail::Item, (ncx, ncz): (f32, f32), open: &[bool]) -> Option<Object> {
    let dirs = [(0.0f32, -1.0f32), (1.0, 0.0), (0.0, 1.0), (-1.0, 0.0)];
    let mut best: Option<(i32, usize)> = None;
    for k in 0..4 {
        if !open[k] {
            let score = if open[(k + 2) % 4] { 2 } else { 1 };
            if best.is_none_or(|b| score > b.0) {
                best = Some((score, k));
            }
        }
    }
    match best {
        Some((_, k)) => {
            let (dx, dz) = dirs[k];
            let off = 0.30;
            // Face into the node; where the hallway runs past (not away from the wall), turn
            // 45° towards it so the item is not seen edge-on from the neighbouring nodes.
            let mut face = (-dx, -dz);
            if !open[(k + 2) % 4] {
                if let Some(j) = [(k + 1) % 4, (k + 3) % 4].into_iter().filter(|&j| open[j]).min() {
                    face = ((face.0 + dirs[j].0) * 0.707_106_77, (face.1 + dirs[j].1) * 0.707_106_77);
                }
            }
            objects::build(item, ncx + dx * off, ncz + dz * off, face, 1.2)
        }
        None => {
            let off = 0.26;
            objects::build(item, ncx + off, ncz - off, (-0.707_106_77, 0.707_106_77), 0.8)
        }
    }
}
