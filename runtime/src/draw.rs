//! `runtime map`: a top-down picture of a SAIL map so a person can check a route at a glance.
//!
//! Hallways are drawn in their floor's own texture (the renderer's), paintings as small
//! thumbnails beside the middle of their segment, items as letters at their nodes, and up to two
//! routes with heading arrows (gold in red, a second one, e.g. predicted, in blue). A legend
//! names every floor, painting, item and route colour.

use std::path::Path;

use anyhow::{bail, Context, Result};
use image::{Rgb, RgbImage};

use crate::pose::Pose;
use crate::render::textures;
use crate::sail::{Floor, Item, Map, Wall};

const BG: [u8; 3] = [92, 94, 102];
const INK: [u8; 3] = [235, 235, 235];
const PATH1: [u8; 3] = [230, 30, 30];
const PATH2: [u8; 3] = [40, 110, 255];

fn to_u8(c: [f32; 3]) -> [u8; 3] {
    c.map(|v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8)
}

/// Letter drawn at a node for each item.
pub fn item_letter(item: Item) -> char {
    match item {
        Item::Empty => ' ',
        Item::Barstool => 'B',
        Item::Chair => 'C',
        Item::Easel => 'E',
        Item::Hatrack => 'H',
        Item::Lamp => 'L',
        Item::Sofa => 'S',
    }
}

struct Canvas {
    img: RgbImage,
}

impl Canvas {
    fn put(&mut self, x: i32, y: i32, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
            self.img.put_pixel(x as u32, y as u32, Rgb(c));
        }
    }
    fn rect(&mut self, x0: i32, y0: i32, x1: i32, y1: i32, c: [u8; 3]) {
        for y in y0..y1 {
            for x in x0..x1 {
                self.put(x, y, c);
            }
        }
    }
    fn disc(&mut self, cx: f32, cy: f32, r: f32, c: [u8; 3]) {
        for y in (cy - r).floor() as i32..=(cy + r).ceil() as i32 {
            for x in (cx - r).floor() as i32..=(cx + r).ceil() as i32 {
                let (dx, dy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
                if dx * dx + dy * dy <= r * r {
                    self.put(x, y, c);
                }
            }
        }
    }
    fn line(&mut self, a: (f32, f32), b: (f32, f32), w: f32, c: [u8; 3]) {
        let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()) * 2.0).ceil().max(1.0) as i32;
        for i in 0..=n {
            let t = i as f32 / n as f32;
            self.disc(a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t, w * 0.5, c);
        }
    }
    fn triangle(&mut self, p: [(f32, f32); 3], c: [u8; 3]) {
        let minx = p.iter().map(|q| q.0).fold(f32::MAX, f32::min).floor() as i32;
        let maxx = p.iter().map(|q| q.0).fold(f32::MIN, f32::max).ceil() as i32;
        let miny = p.iter().map(|q| q.1).fold(f32::MAX, f32::min).floor() as i32;
        let maxy = p.iter().map(|q| q.1).fold(f32::MIN, f32::max).ceil() as i32;
        let edge = |a: (f32, f32), b: (f32, f32), q: (f32, f32)| (b.0 - a.0) * (q.1 - a.1) - (b.1 - a.1) * (q.0 - a.0);
        for y in miny..=maxy {
            for x in minx..=maxx {
                let q = (x as f32 + 0.5, y as f32 + 0.5);
                let (e0, e1, e2) = (edge(p[0], p[1], q), edge(p[1], p[2], q), edge(p[2], p[0], q));
                if (e0 >= 0.0 && e1 >= 0.0 && e2 >= 0.0) || (e0 <= 0.0 && e1 <= 0.0 && e2 <= 0.0) {
                    self.put(x, y, c);
                }
            }
        }
    }
    /// Text in the built-in 5 × 7 font at integer scale `k`; returns the width drawn.
    fn text(&mut self, x: i32, y: i32, s: &str, k: i32, c: [u8; 3]) -> i32 {
        let mut cx = x;
        for ch in s.chars() {
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        self.rect(cx + col * k, y + row as i32 * k, cx + (col + 1) * k, y + (row as i32 + 1) * k, c);
                    }
                }
            }
            cx += 6 * k;
        }
        cx - x
    }
    fn painting(&mut self, x0: i32, y0: i32, size: i32, w: Wall) {
        self.rect(x0 - 1, y0 - 1, x0 + size + 1, y0 + size + 1, to_u8(textures::FRAME));
        for j in 0..size {
            for i in 0..size {
                let (u, v) = ((i as f32 + 0.5) / size as f32, 1.0 - (j as f32 + 0.5) / size as f32);
                self.put(x0 + i, y0 + j, to_u8(textures::painting(w, u, v)));
            }
        }
    }
}

pub fn text_width(s: &str, k: i32) -> i32 {
    s.chars().count() as i32 * 6 * k
}

/// Pixel centre of node (x, y).
struct Layout {
    s: f32,
    ox: f32,
    oy: f32,
    min_x: i32,
    min_y: i32,
}

impl Layout {
    fn at(&self, x: i32, y: i32) -> (f32, f32) {
        (self.ox + (x - self.min_x) as f32 * self.s + self.s * 0.5, self.oy + (y - self.min_y) as f32 * self.s + self.s * 0.5)
    }
}

enum Entry {
    Floor(Floor),
    Painting(Wall),
    Item(Item),
    Path([u8; 3], &'static str),
}

fn entry_label(e: &Entry) -> String {
    match e {
        Entry::Floor(f) => f.name().to_string(),
        Entry::Painting(w) => w.name().to_string(),
        Entry::Item(i) => i.name().to_string(),
        Entry::Path(_, s) => s.to_string(),
    }
}

/// Top-down picture of `map`, `scale` pixels per map unit (at least 16), with optional routes.
pub fn draw_map(map: &Map, path: Option<&[Pose]>, second_path: Option<&[Pose]>, scale: u32) -> RgbImage {
    let s = scale.max(16) as f32;
    let (min_x, min_y, max_x, max_y) = map.bounds();
    let margin = 22.0;
    let lay = Layout { s, ox: margin, oy: margin, min_x, min_y };
    let map_w = ((max_x - min_x + 1) as f32 * s + 2.0 * margin) as i32;
    let map_h = ((max_y - min_y + 1) as f32 * s + margin * 1.5) as i32;

    // Legend entries, laid out in rows that wrap at the picture's width (at least 360 px).
    let mut entries: Vec<Entry> = Floor::ALL.iter().map(|&f| Entry::Floor(f)).collect();
    entries.extend(Wall::ALL.iter().map(|&w| Entry::Painting(w)));
    entries.extend(Item::ALL.iter().filter(|&&i| i != Item::Empty).map(|&i| Entry::Item(i)));
    if path.is_some() {
        entries.push(Entry::Path(PATH1, if second_path.is_some() { "gold" } else { "route" }));
    }
    if second_path.is_some() {
        entries.push(Entry::Path(PATH2, "predicted"));
    }
    let width = map_w.max(360);
    let (row_h, swatch) = (14, 10);
    let mut pos = Vec::new();
    let (mut x, mut y) = (8, map_h + 6);
    for e in &entries {
        let w = swatch + 4 + text_width(&entry_label(e), 1) + 10;
        if x + w > width - 4 && x > 8 {
            x = 8;
            y += row_h;
        }
        pos.push((x, y));
        x += w;
    }
    let height = y + row_h + 6;
    let mut c = Canvas { img: RgbImage::from_pixel(width as u32, height as u32, Rgb(BG)) };

    // Coordinates.
    for gx in min_x..=max_x {
        let (px, _) = lay.at(gx, min_y);
        let t = gx.to_string();
        c.text(px as i32 - text_width(&t, 1) / 2, 6, &t, 1, [170, 170, 170]);
    }
    for gy in min_y..=max_y {
        let (_, py) = lay.at(min_x, gy);
        let t = gy.to_string();
        c.text(margin as i32 - 4 - text_width(&t, 1), py as i32 - 3, &t, 1, [170, 170, 170]);
    }

    // Hallways in their floor texture (hallway width = one texture unit).
    let hw = (s * 0.34).max(5.0);
    for e in &map.edges {
        let (a, b) = (&map.nodes[e.a], &map.nodes[e.b]);
        let (pa, pb) = (lay.at(a.x, a.y), lay.at(b.x, b.y));
        let horizontal = a.y == b.y;
        let (x0, x1) = if horizontal { (pa.0.min(pb.0), pa.0.max(pb.0)) } else { (pa.0 - hw / 2.0, pa.0 + hw / 2.0) };
        let (y0, y1) = if horizontal { (pa.1 - hw / 2.0, pa.1 + hw / 2.0) } else { (pa.1.min(pb.1), pa.1.max(pb.1)) };
        for py in y0.round() as i32..y1.round() as i32 {
            for px in x0.round() as i32..x1.round() as i32 {
                let (fx, fy) = ((px as f32 + 0.5) / hw, (py as f32 + 0.5) / hw);
                let (ta, tb) = if horizontal { (fx, fy) } else { (fy, fx) };
                c.put(px, py, to_u8(textures::floor_color(e.floor, ta, tb, 1.0 / hw)));
            }
        }
    }
    // Nodes, then paintings beside each segment's middle.
    for n in &map.nodes {
        let (px, py) = lay.at(n.x, n.y);
        let h = hw * 0.5;
        c.rect((px - h) as i32, (py - h) as i32, (px + h).ceil() as i32, (py + h).ceil() as i32, [90, 90, 96]);
        c.rect((px - h) as i32 + 1, (py - h) as i32 + 1, (px + h).ceil() as i32 - 1, (py + h).ceil() as i32 - 1, to_u8(textures::PLAIN_FLOOR));
    }
    let ps = (s * 0.26).max(7.0) as i32;
    for e in &map.edges {
        let (a, b) = (&map.nodes[e.a], &map.nodes[e.b]);
        let (pa, pb) = (lay.at(a.x, a.y), lay.at(b.x, b.y));
        let (mx, my) = ((pa.0 + pb.0) * 0.5, (pa.1 + pb.1) * 0.5);
        let gap = hw * 0.5 + 2.0;
        let (x0, y0) = if a.y == b.y { (mx - ps as f32 / 2.0, my - gap - ps as f32) } else { (mx - gap - ps as f32, my - ps as f32 / 2.0) };
        c.painting(x0 as i32, y0 as i32, ps, e.wall);
    }

    // Routes: a line through the nodes and an arrow per pose in its heading.
    let thick = (s / 16.0).max(2.0);
    let off = (s / 14.0).max(2.0);
    for (poses, col, o) in [(path, PATH1, -off), (second_path, PATH2, off)] {
        let Some(poses) = poses else { continue };
        let pt = |p: &Pose| {
            let q = lay.at(p.x, p.y);
            (q.0 + o, q.1 + o)
        };
        for w in poses.windows(2) {
            c.line(pt(&w[0]), pt(&w[1]), thick, col);
        }
        for p in poses {
            let (cx, cy) = pt(p);
            let (dx, dy) = p.heading.delta();
            let (dx, dy) = (dx as f32, dy as f32);
            let (l, wdt) = (s * 0.16 + 3.0, s * 0.08 + 2.0);
            let tip = (cx + dx * l, cy + dy * l);
            let base = (cx + dx * l * 0.2, cy + dy * l * 0.2);
            c.triangle([tip, (base.0 - dy * wdt, base.1 + dx * wdt), (base.0 + dy * wdt, base.1 - dx * wdt)], col);
        }
        if let (Some(first), Some(last)) = (poses.first(), poses.last()) {
            let (sx, sy) = pt(first);
            c.disc(sx, sy, thick * 2.2, col);
            c.disc(sx, sy, thick * 1.2, [255, 255, 255]);
            let (ex, ey) = pt(last);
            let r = thick * 2.0;
            c.rect((ex - r) as i32, (ey - r) as i32, (ex + r) as i32, (ey + r) as i32, col);
        }
    }
    // Items on top, legible over routes.
    let k = ((hw / 11.0) as i32).max(1);
    for n in &map.nodes {
        if n.item == Item::Empty {
            continue;
        }
        let (px, py) = lay.at(n.x, n.y);
        c.disc(px, py, 4.2 * k as f32 + 1.0, [255, 255, 255]);
        let mut t = [0u8; 4];
        c.text(px as i32 - (5 * k) / 2, py as i32 - (7 * k) / 2, item_letter(n.item).encode_utf8(&mut t), k, [0, 0, 0]);
    }

    // Legend.
    for (e, &(x, y)) in entries.iter().zip(&pos) {
        match e {
            Entry::Floor(f) => {
                c.rect(x - 1, y - 1, x + swatch + 1, y + swatch + 1, [200, 200, 200]);
                for j in 0..swatch {
                    for i in 0..swatch {
                        c.put(x + i, y + j, to_u8(textures::floor_color(*f, i as f32 / swatch as f32, j as f32 / swatch as f32, 0.1)));
                    }
                }
            }
            Entry::Painting(w) => c.painting(x, y, swatch, *w),
            Entry::Item(i) => {
                c.rect(x, y, x + swatch, y + swatch, [255, 255, 255]);
                let mut t = [0u8; 4];
                c.text(x + 3, y + 2, item_letter(*i).encode_utf8(&mut t), 1, [0, 0, 0]);
            }
            Entry::Path(col, _) => c.rect(x, y + 3, x + swatch, y + 7, *col),
        }
        c.text(x + swatch + 4, y + 2, &entry_label(e).to_ascii_uppercase(), 1, INK);
    }
    c.img
}

/// `runtime map`: checks that every pose of `path` is a node of `map`, then writes the picture.
pub fn map_job(map: &Map, path: Option<Vec<Pose>>, out: &Path) -> Result<()> {
    if let Some(p) = &path {
        for (i, pose) in p.iter().enumerate() {
            if map.node_at(pose.x, pose.y).is_none() {
                bail!("path pose {i} {pose} is not a node of map {}: the path leaves the map", map.name);
            }
        }
        for (i, w) in p.windows(2).enumerate() {
            let (a, b) = (map.node_at(w[0].x, w[0].y).unwrap(), map.node_at(w[1].x, w[1].y).unwrap());
            if a != b && map.edge_between(a, b).is_none() {
                bail!("path poses {i} {} and {} {}: no hallway joins them on map {}", w[0], i + 1, w[1], map.name);
            }
        }
    }
    let img = draw_map(map, path.as_deref(), None, 64);
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("cannot create {}", parent.display()))?;
    }
    img.save_with_format(out, image::ImageFormat::Png).with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}

/// 5 × 7 glyphs, one byte per row, bit 4 = leftmost column. Letters are upper case; anything
/// unknown is drawn as a box.
fn glyph(ch: char) -> [u8; 7] {
    let rows: [&str; 7] = match ch.to_ascii_uppercase() {
        'A' => [".###.", "#...#", "#...#", "#####", "#...#", "#...#", "#...#"],
        'B' => ["####.", "#...#", "#...#", "####.", "#...#", "#...#", "####."],
        'C' => [".###.", "#...#", "#....", "#....", "#....", "#...#", ".###."],
        'D' => ["####.", "#...#", "#...#", "#...#", "#...#", "#...#", "####."],
        'E' => ["#####", "#....", "#....", "####.", "#....", "#....", "#####"],
        'F' => ["#####", "#....", "#....", "####.", "#....", "#....", "#...."],
        'G' => [".###.", "#...#", "#....", "#.###", "#...#", "#...#", ".####"],
        'H' => ["#...#", "#...#", "#...#", "#####", "#...#", "#...#", "#...#"],
        'I' => [".###.", "..#..", "..#..", "..#..", "..#..", "..#..", ".###."],
        'J' => ["..###", "...#.", "...#.", "...#.", "...#.", "#..#.", ".##.."],
        'K' => ["#...#", "#..#.", "#.#..", "##...", "#.#..", "#..#.", "#...#"],
        'L' => ["#....", "#....", "#....", "#....", "#....", "#....", "#####"],
        'M' => ["#...#", "##.##", "#.#.#", "#.#.#", "#...#", "#...#", "#...#"],
        'N' => ["#...#", "#...#", "##..#", "#.#.#", "#..##", "#...#", "#...#"],
        'O' => [".###.", "#...#", "#...#", "#...#", "#...#", "#...#", ".###."],
        'P' => ["####.", "#...#", "#...#", "####.", "#....", "#....", "#...."],
        'Q' => [".###.", "#...#", "#...#", "#...#", "#.#.#", "#..#.", ".##.#"],
        'R' => ["####.", "#...#", "#...#", "####.", "#.#..", "#..#.", "#...#"],
        'S' => [".####", "#....", "#....", ".###.", "....#", "....#", "####."],
        'T' => ["#####", "..#..", "..#..", "..#..", "..#..", "..#..", "..#.."],
        'U' => ["#...#", "#...#", "#...#", "#...#", "#...#", "#...#", ".###."],
        'V' => ["#...#", "#...#", "#...#", "#...#", "#...#", ".#.#.", "..#.."],
        'W' => ["#...#", "#...#", "#...#", "#.#.#", "#.#.#", "#.#.#", ".#.#."],
        'X' => ["#...#", "#...#", ".#.#.", "..#..", ".#.#.", "#...#", "#...#"],
        'Y' => ["#...#", "#...#", ".#.#.", "..#..", "..#..", "..#..", "..#.."],
        'Z' => ["#####", "....#", "...#.", "..#..", ".#...", "#....", "#####"],
        '0' => [".###.", "#...#", "#..##", "#.#.#", "##..#", "#...#", ".###."],
        '1' => ["..#..", ".##..", "..#..", "..#..", "..#..", "..#..", ".###."],
        '2' => [".###.", "#...#", "....#", "...#.", "..#..", ".#...", "#####"],
        '3' => ["#####", "...#.", "..#..", "...#.", "....#", "#...#", ".###."],
        '4' => ["...#.", "..##.", ".#.#.", "#..#.", "#####", "...#.", "...#."],
        '5' => ["#####", "#....", "####.", "....#", "....#", "#...#", ".###."],
        '6' => ["..##.", ".#...", "#....", "####.", "#...#", "#...#", ".###."],
        '7' => ["#####", "....#", "...#.", "..#..", ".#...", ".#...", ".#..."],
        '8' => [".###.", "#...#", "#...#", ".###.", "#...#", "#...#", ".###."],
        '9' => [".###.", "#...#", "#...#", ".####", "....#", "...#.", ".##.."],
        '-' => [".....", ".....", ".....", "#####", ".....", ".....", "....."],
        '(' => ["...#.", "..#..", ".#...", ".#...", ".#...", "..#..", "...#."],
        ')' => [".#...", "..#..", "...#.", "...#.", "...#.", "..#..", ".#..."],
        ',' => [".....", ".....", ".....", ".....", ".##..", "..#..", ".#..."],
        '.' => [".....", ".....", ".....", ".....", ".....", ".##..", ".##.."],
        ':' => [".....", ".##..", ".##..", ".....", ".##..", ".##..", "....."],
        '/' => ["....#", "...#.", "...#.", "..#..", ".#...", ".#...", "#...."],
        ' ' => [".....", ".....", ".....", ".....", ".....", ".....", "....."],
        _ => ["#####", "#...#", "#...#", "#...#", "#...#", "#...#", "#####"],
    };
    rows.map(|r| r.bytes().fold(0u8, |acc, b| (acc << 1) | (b == b'#') as u8))
}
