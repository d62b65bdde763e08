//! Procedural textures: the 8 floor patterns, the wall, and the 3 paintings.
//!
//! Floor coordinates are in hallway widths: `a` runs along the hallway, `b` across it. Painting
//! coordinates are `u` (left to right as a viewer facing the painting sees it) and `v` (bottom to
//! top), both in 0..1.

use std::sync::OnceLock;

use crate::math::{clamp01, hash2, mix, rand2, smoothstep, vnoise, Rgb};
use crate::sail::{Floor, Wall};

/// Floor of a node square on a side where no hallway leaves: plain pale stone.
pub const PLAIN_FLOOR: Rgb = [0.80, 0.78, 0.72];
pub const WALL: Rgb = [0.90, 0.87, 0.80];
pub const BASEBOARD: Rgb = [0.30, 0.22, 0.16];
pub const FRAME: Rgb = [0.28, 0.18, 0.08];

/// Characteristic feature size of each pattern (hallway widths): detail finer than a pixel's
/// footprint fades to the mean colour, which keeps distant floors from aliasing into noise.
pub fn feature_size(f: Floor) -> f32 {
    match f {
        Floor::Yellow => 0.30,
        Floor::Blue => 0.22,
        Floor::Brick => 0.10,
        Floor::Concrete => 0.5,
        Floor::Flower => 0.30,
        Floor::Grass => 0.06,
        Floor::Gravel => 0.06,
        Floor::Wood => 0.16,
    }
}

fn fract(x: f32) -> f32 {
    x - x.floor()
}

/// The pattern itself, without distance fading.
pub fn floor_pattern(f: Floor, a: f32, b: f32) -> Rgb {
    match f {
        Floor::Yellow => {
            // Octagon tiles with small dark square insets at their corners.
            let s = 0.30;
            let (dx, dy) = ((fract(a / s) - 0.5).abs(), (fract(b / s) - 0.5).abs());
            let m = dx.max(dy);
            let d = dx + dy;
            if m < 0.45 && d < 0.66 {
                let (ix, iy) = ((a / s).floor() as i32, (b / s).floor() as i32);
                let v = 0.92 + 0.08 * rand2(ix, iy, 11);
                [0.98 * v, 0.80 * v, 0.12 * v]
            } else if d > 0.74 {
                [0.15, 0.15, 0.18]
            } else {
                [0.55, 0.50, 0.35]
            }
        }
        Floor::Blue => {
            let s = 0.22;
            let (fa, fb) = (fract(a / s), fract(b / s));
            let g = 0.07;
            if fa < g || fb < g {
                [0.88, 0.90, 0.92]
            } else {
                let (ix, iy) = ((a / s).floor() as i32, (b / s).floor() as i32);
                let k = ((ix + iy) & 1) as f32;
                let v = 0.9 + 0.1 * rand2(ix, iy, 12);
                [(0.10 + 0.08 * k) * v, (0.30 + 0.12 * k) * v, (0.80 + 0.1 * k) * v]
            }
        }
        Floor::Brick => {
            // Running bond, bricks across the hallway.
            let (bw, bh) = (0.24, 0.10);
            let row = (a / bh).floor();
            let off = if (row as i32) & 1 == 1 { 0.5 } else { 0.0 };
            let col = (b / bw + off).floor();
            let (fa, fb) = (fract(a / bh), fract(b / bw + off));
            if fa < 0.14 || fb < 0.06 {
                [0.72, 0.70, 0.64]
            } else {
                let r = rand2(col as i32, row as i32, 13);
                let n = 0.9 + 0.1 * vnoise(a * 40.0, b * 40.0, 14);
                [(0.62 + 0.14 * r) * n, (0.16 + 0.06 * r) * n, (0.10 + 0.04 * r) * n]
            }
        }
        Floor::Concrete => {
            let n = 0.5 * vnoise(a * 6.0, b * 6.0, 15) + 0.3 * vnoise(a * 23.0, b * 23.0, 16) + 0.2 * vnoise(a * 70.0, b * 70.0, 17);
            let joint = fract(a / 1.0) < 0.02 || fract(b / 1.0) < 0.02;
            let g = if joint { 0.40 } else { 0.50 + 0.16 * n };
            [g, g, g * 1.02]
        }
        Floor::Flower => {
            // Pink carpet with rows of five-petal roses and small green leaves.
            let s = 0.30;
            let row = (a / s).floor();
            let off = if (row as i32) & 1 == 1 { 0.5 } else { 0.0 };
            let (cx, cy) = (fract(a / s) - 0.5, fract(b / s + off) - 0.5);
            let r2 = cx * cx + cy * cy;
            let mut c = [0.96, 0.62, 0.76];
            if r2 < 0.012 {
                return [0.98, 0.85, 0.25];
            }
            for p in PETALS.iter() {
                let (dx, dy) = (cx - p.0 * 0.2, cy - p.1 * 0.2);
                if dx * dx + dy * dy < 0.016 {
                    c = [0.84, 0.12, 0.40];
                }
            }
            if c[1] > 0.5 {
                for p in [(0.36, 0.30), (-0.36, -0.30)] {
                    let (dx, dy) = (cx - p.0, cy - p.1);
                    if dx * dx * 2.0 + dy * dy < 0.010 {
                        c = [0.25, 0.55, 0.25];
                    }
                }
            }
            c
        }
        Floor::Grass => {
            let blade = rand2((a / 0.02).floor() as i32, (b / 0.06).floor() as i32, 18);
            let n = vnoise(a * 5.0, b * 5.0, 19);
            let v = 0.65 + 0.35 * blade;
            [(0.20 + 0.10 * n) * v, (0.55 + 0.15 * n) * v, (0.14 + 0.05 * n) * v]
        }
        Floor::Gravel => {
            // Voronoi pebbles, dark gaps between.
            let s = 0.06;
            let (px, py) = (a / s, b / s);
            let (ix, iy) = (px.floor() as i32, py.floor() as i32);
            let (mut d1, mut d2, mut id) = (9.0f32, 9.0f32, 0u32);
            for j in -1..=1 {
                for i in -1..=1 {
                    let h = hash2(ix + i, iy + j, 20);
                    let ox = (h & 0xffff) as f32 / 65536.0;
                    let oy = (h >> 16) as f32 / 65536.0;
                    let (dx, dy) = ((ix + i) as f32 + ox - px, (iy + j) as f32 + oy - py);
                    let d = dx * dx + dy * dy;
                    if d < d1 {
                        d2 = d1;
                        d1 = d;
                        id = h;
                    } else if d < d2 {
                        d2 = d;
                    }
                }
            }
            let edge = d2.sqrt() - d1.sqrt();
            if edge < 0.08 {
                [0.04, 0.04, 0.05]
            } else {
                let g = 0.12 + 0.22 * ((id >> 7) & 0xff) as f32 / 255.0;
                let g = g * (0.85 + 0.3 * smoothstep(0.08, 0.5, edge));
                [g, g, g * 1.05]
            }
        }
        Floor::Wood => {
            // Planks along the hallway, staggered ends, grain.
            let w = 0.16;
            let plank = (b / w).floor();
            let len = 0.9;
            let shift = rand2(plank as i32, 0, 21) * len;
            let seg = ((a + shift) / len).floor();
            let (fb, fa) = (fract(b / w), fract((a + shift) / len));
            if fb < 0.07 || fa < 0.015 {
                [0.22, 0.12, 0.06]
            } else {
                let r = rand2(plank as i32, seg as i32, 22);
                let grain = vnoise(a * 3.0, b * 60.0, 23);
                let v = 0.8 + 0.2 * r + 0.15 * (grain - 0.5);
                [0.62 * v, 0.40 * v, 0.20 * v]
            }
        }
    }
}

/// Petal centres of the flower pattern (unit circle, five-fold).
const PETALS: [(f32, f32); 5] = [(0.0, 1.0), (0.951_056_5, 0.309_017), (0.587_785_3, -0.809_017), (-0.587_785_3, -0.809_017), (-0.951_056_5, 0.309_017)];

/// Mean colour of each pattern, sampled once over a patch.
pub fn floor_mean(f: Floor) -> Rgb {
    static MEANS: OnceLock<Vec<Rgb>> = OnceLock::new();
    MEANS.get_or_init(|| {
        Floor::ALL
            .iter()
            .map(|&f| {
                let n = 96;
                let mut acc = [0.0f64; 3];
                for j in 0..n {
                    for i in 0..n {
                        let c = floor_pattern(f, (i as f32 + 0.37) * 3.0 / n as f32, (j as f32 + 0.61) * 3.0 / n as f32);
                        for k in 0..3 {
                            acc[k] += c[k] as f64;
                        }
                    }
                }
                let m = (n * n) as f64;
                [(acc[0] / m) as f32, (acc[1] / m) as f32, (acc[2] / m) as f32]
            })
            .collect()
    })[f.index()]
}

/// The floor colour seen through a pixel whose footprint on the floor is `footprint` hallway
/// widths: the pattern, faded towards its mean as the footprint outgrows its features.
pub fn floor_color(f: Floor, a: f32, b: f32, footprint: f32) -> Rgb {
    let k = clamp01(footprint / feature_size(f) * 1.2 - 0.2);
    if k >= 1.0 {
        return floor_mean(f);
    }
    mix(floor_pattern(f, a, b), floor_mean(f), k)
}

fn ellipse(u: f32, v: f32, cu: f32, cv: f32, ru: f32, rv: f32) -> bool {
    let (du, dv) = ((u - cu) / ru, (v - cv) / rv);
    du * du + dv * dv < 1.0
}

/// The drawing inside a painting's frame.
pub fn painting(w: Wall, u: f32, v: f32) -> Rgb {
    match w {
        Wall::Butterfly => {
            let mut c = mix([0.70, 0.88, 0.98], [0.85, 0.95, 0.85], v);
            let du = (u - 0.5).abs();
            // Upper and lower wings (mirror-symmetric), spots, body, antennae.
            if ellipse(du, v, 0.22, 0.62, 0.20, 0.24) {
                c = [0.95, 0.50, 0.08];
                if ellipse(du, v, 0.27, 0.68, 0.06, 0.07) {
                    c = [0.15, 0.10, 0.25];
                }
            }
            if ellipse(du, v, 0.17, 0.32, 0.14, 0.16) {
                c = [0.60, 0.20, 0.70];
                if ellipse(du, v, 0.19, 0.30, 0.04, 0.05) {
                    c = [0.98, 0.90, 0.30];
                }
            }
            if ellipse(du, v, 0.0, 0.48, 0.035, 0.30) {
                c = [0.12, 0.08, 0.05];
            }
            if v > 0.76 && v < 0.92 {
                let t = (v - 0.76) / 0.16;
                if (du - 0.02 - 0.10 * t).abs() < 0.015 {
                    c = [0.12, 0.08, 0.05];
                }
            }
            c
        }
        Wall::Fish => {
            let mut c = mix([0.05, 0.25, 0.55], [0.35, 0.65, 0.90], v);
            // Body facing left, tail on the right, eye, fin, bubbles.
            if ellipse(u, v, 0.45, 0.5, 0.28, 0.17) {
                c = [1.0, 0.55, 0.10];
                if ((u - 0.45) * 18.0).rem_euclid(2.0) < 0.5 && ellipse(u, v, 0.48, 0.5, 0.18, 0.14) {
                    c = [1.0, 0.95, 0.9];
                }
                if ellipse(u, v, 0.26, 0.55, 0.035, 0.035) {
                    c = [0.05, 0.05, 0.05];
                }
            }
            let tu = u - 0.70;
            if tu > 0.0 && tu < 0.2 && (v - 0.5).abs() < tu * 1.2 {
                c = [0.95, 0.40, 0.05];
            }
            if ellipse(u, v, 0.22, 0.80, 0.03, 0.03) || ellipse(u, v, 0.17, 0.90, 0.02, 0.02) {
                c = [0.85, 0.95, 1.0];
            }
            c
        }
        Wall::Tower => {
            let mut c = mix([0.98, 0.85, 0.65], [0.65, 0.80, 0.98], v);
            if v < 0.08 {
                c = [0.30, 0.60, 0.25];
            }
            let du = (u - 0.5).abs();
            let (v0, v1) = (0.08, 0.92);
            if v >= v0 && v <= v1 {
                let t = (v - v0) / (v1 - v0);
                let half = 0.02 + 0.34 * (1.0 - t) * (1.0 - t);
                let mut solid = du < half;
                // The arch between the legs.
                if t < 0.22 && du < half - 0.09 && ellipse(du, t, 0.0, 0.0, half - 0.06, 0.22) {
                    solid = false;
                }
                // Lattice openings in the legs, platforms as bars.
                if solid && t > 0.05 && t < 0.7 && du > 0.02 && ((du * 40.0 + t * 40.0).rem_euclid(4.0) < 1.0) {
                    solid = (t * 40.0).rem_euclid(4.0) < 2.0;
                }
                if (t - 0.24).abs() < 0.02 && du < half + 0.03 || (t - 0.52).abs() < 0.015 && du < half + 0.02 {
                    solid = true;
                }
                if solid {
                    c = [0.30, 0.24, 0.20];
                }
            }
            c
        }
    }
}

/// Wall colour at height `h` (hallway widths), `s` along the wall.
pub fn wall_color(h: f32, s: f32) -> Rgb {
    if h < 0.07 {
        return BASEBOARD;
    }
    let n = vnoise(s * 8.0, h * 8.0, 30);
    let v = 0.95 + 0.05 * n;
    [WALL[0] * v, WALL[1] * v, WALL[2] * v]
}
