//! The six SAIL objects as unions of ray-intersected primitives (oriented boxes, vertical
//! cylinders, spheres). Sizes are in hallway widths; an object stands in one corner of its node
//! square and fits inside it.

use crate::math::{v3, Rgb, V3};
use crate::sail::Item;

#[derive(Clone, Copy, Debug)]
pub enum Shape {
    /// Oriented box: centre, unit axes, half extents along them.
    Box { c: V3, ax: [V3; 3], half: [f32; 3] },
    /// Vertical cylinder with caps.
    Cyl { cx: f32, cz: f32, r: f32, y0: f32, y1: f32 },
    Sphere { c: V3, r: f32 },
}

#[derive(Clone, Copy, Debug)]
pub struct Prim {
    pub shape: Shape,
    pub color: Rgb,
    /// Emissive parts (the lamp's shade) ignore lighting.
    pub glow: bool,
}

/// An object placed in the world: its primitives and a bounding cylinder.
#[derive(Clone, Debug)]
pub struct Object {
    pub prims: Vec<Prim>,
    pub cx: f32,
    pub cz: f32,
    pub radius: f32,
    pub top: f32,
}

pub struct Hit {
    pub t: f32,
    pub n: V3,
    pub color: Rgb,
    pub glow: bool,
}

impl Shape {
    /// Nearest intersection with t in (tmin, tmax): (t, outward normal).
    fn hit(&self, o: V3, d: V3, tmin: f32, tmax: f32) -> Option<(f32, V3)> {
        match *self {
            Shape::Box { c, ax, half } => {
                let p = o - c;
                let (mut t0, mut t1) = (tmin, tmax);
                let mut n = v3(0.0, 1.0, 0.0);
                for k in 0..3 {
                    let e = ax[k].dot(p);
                    let f = ax[k].dot(d);
                    if f.abs() < 1e-9 {
                        if e.abs() > half[k] {
                            return None;
                        }
                        continue;
                    }
                    let (mut ta, mut tb) = ((-half[k] - e) / f, (half[k] - e) / f);
                    let mut sign = -1.0;
                    if ta > tb {
                        std::mem::swap(&mut ta, &mut tb);
                        sign = 1.0;
                    }
                    if ta > t0 {
                        t0 = ta;
                        n = ax[k] * sign;
                    }
                    if tb < t1 {
                        t1 = tb;
                    }
                    if t0 > t1 {
                        return None;
                    }
                }
                if t0 > tmin { Some((t0, n)) } else { None }
            }
            Shape::Cyl { cx, cz, r, y0, y1 } => {
                let mut best: Option<(f32, V3)> = None;
                let (px, pz) = (o.x - cx, o.z - cz);
                let a = d.x * d.x + d.z * d.z;
                if a > 1e-12 {
                    let b = px * d.x + pz * d.z;
                    let c = px * px + pz * pz - r * r;
                    let disc = b * b - a * c;
                    if disc >= 0.0 {
                        let t = (-b - disc.sqrt()) / a;
                        if t > tmin && t < tmax {
                            let y = o.y + d.y * t;
                            if y >= y0 && y <= y1 {
                                best = Some((t, v3((px + d.x * t) / r, 0.0, (pz + d.z * t) / r)));
                            }
                        }
                    }
                }
                if d.y.abs() > 1e-9 {
                    for (yc, ny) in [(y1, 1.0), (y0, -1.0)] {
                        let t = (yc - o.y) / d.y;
                        if t > tmin && t < tmax && best.is_none_or(|b| t < b.0) {
                            let (qx, qz) = (px + d.x * t, pz + d.z * t);
                            if qx * qx + qz * qz <= r * r {
                                best = Some((t, v3(0.0, ny, 0.0)));
                            }
                        }
                    }
                }
                best
            }
            Shape::Sphere { c, r } => {
                let p = o - c;
                let a = d.dot(d);
                let b = p.dot(d);
                let cc = p.dot(p) - r * r;
                let disc = b * b - a * cc;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                if t > tmin && t < tmax { Some((t, (p + d * t) * (1.0 / r))) } else { None }
            }
        }
    }
}

impl Object {
    /// Nearest hit of the ray o + t d (|d| = 1) with t in (tmin, tmax).
    pub fn hit(&self, o: V3, d: V3, tmin: f32, tmax: f32) -> Option<Hit> {
        // Bounding cylinder, horizontally: skip rays that pass wide of the object.
        let (px, pz) = (o.x - self.cx, o.z - self.cz);
        let a = d.x * d.x + d.z * d.z;
        if a > 1e-12 {
            let b = px * d.x + pz * d.z;
            let c = px * px + pz * pz - self.radius * self.radius;
            if c > 0.0 && (b >= 0.0 || b * b < a * c) {
                return None;
            }
        }
        if o.y > self.top && d.y >= 0.0 {
            return None;
        }
        let mut best: Option<Hit> = None;
        let mut tmax = tmax;
        for p in &self.prims {
            if let Some((t, n)) = p.shape.hit(o, d, tmin, tmax) {
                tmax = t;
                best = Some(Hit { t, n, color: p.color, glow: p.glow });
            }
        }
        best
    }
}

/// Builds objects in a local frame (x right, y up, z forward = the way the object faces).
struct Builder {
    c: V3,
    r: V3,
    f: V3,
    /// Uniform scale of the whole object.
    s: f32,
    prims: Vec<Prim>,
}

const UP: V3 = v3(0.0, 1.0, 0.0);

impl Builder {
    fn world(&self, x: f32, y: f32, z: f32) -> V3 {
        self.c + (self.r * x + UP * y + self.f * z) * self.s
    }
    #[allow(clippy::too_many_arguments)]
    fn boxed(&mut self, x: f32, y: f32, z: f32, hx: f32, hy: f32, hz: f32, color: Rgb) {
        let c = self.world(x, y, z);
        let s = self.s;
        self.prims.push(Prim { shape: Shape::Box { c, ax: [self.r, UP, self.f], half: [hx * s, hy * s, hz * s] }, color, glow: false });
    }
    /// A square beam of half-thickness `h` from local point p to local point q.
    fn beam(&mut self, p: (f32, f32, f32), q: (f32, f32, f32), h: f32, color: Rgb) {
        self.board(p, q, h, h, color);
    }
    /// A board from p to q: half width `hw` sideways (horizontal), half thickness `ht`.
    fn board(&mut self, p: (f32, f32, f32), q: (f32, f32, f32), hw: f32, ht: f32, color: Rgb) {
        let (a, b) = (self.world(p.0, p.1, p.2), self.world(q.0, q.1, q.2));
        let axis = (b - a).norm();
        let side = if axis.cross(UP).len() > 1e-3 { axis.cross(UP).norm() } else { self.r };
        let third = axis.cross(side).norm();
        let c = (a + b) * 0.5;
        self.prims.push(Prim { shape: Shape::Box { c, ax: [axis, side, third], half: [(b - a).len() * 0.5, hw * self.s, ht * self.s] }, color, glow: false });
    }
    fn cyl(&mut self, x: f32, z: f32, r: f32, y0: f32, y1: f32, color: Rgb, glow: bool) {
        let c = self.world(x, 0.0, z);
        let s = self.s;
        self.prims.push(Prim { shape: Shape::Cyl { cx: c.x, cz: c.z, r: r * s, y0: y0 * s, y1: y1 * s }, color, glow });
    }
    fn sphere(&mut self, x: f32, y: f32, z: f32, r: f32, color: Rgb) {
        let c = self.world(x, y, z);
        self.prims.push(Prim { shape: Shape::Sphere { c, r: r * self.s }, color, glow: false });
    }
}

const CHROME: Rgb = [0.78, 0.78, 0.82];
const DARK: Rgb = [0.10, 0.09, 0.09];

/// The object for `item` standing at floor point (cx, cz), facing horizontal unit vector `face`,
/// scaled by `scale`.
pub fn build(item: Item, cx: f32, cz: f32, face: (f32, f32), scale: f32) -> Option<Object> {
    let f = v3(face.0, 0.0, face.1).norm();
    let r = v3(-f.z, 0.0, f.x);
    let mut b = Builder { c: v3(cx, 0.0, cz), r, f, s: scale, prims: Vec::new() };
    let (radius, top);
    match item {
        Item::Empty => return None,
        Item::Barstool => {
            // Round red seat on a chrome pole with a foot ring and a round base.
            b.cyl(0.0, 0.0, 0.16, 0.0, 0.03, CHROME, false);
            b.cyl(0.0, 0.0, 0.025, 0.03, 0.62, CHROME, false);
            b.cyl(0.0, 0.0, 0.11, 0.30, 0.325, CHROME, false);
            b.cyl(0.0, 0.0, 0.17, 0.62, 0.70, [0.85, 0.08, 0.08], false);
            radius = 0.18;
            top = 0.71;
        }
        Item::Chair => {
            // Four legs, a seat, a backrest with two slats, all dark wood; a blue cushion.
            let wood = [0.42, 0.23, 0.10];
            for (x, z) in [(-0.15, -0.15), (0.15, -0.15), (-0.15, 0.15), (0.15, 0.15)] {
                b.boxed(x, 0.2, z, 0.02, 0.2, 0.02, wood);
            }
            b.boxed(0.0, 0.42, 0.0, 0.18, 0.025, 0.18, wood);
            b.boxed(0.0, 0.455, 0.01, 0.15, 0.012, 0.15, [0.15, 0.30, 0.75]);
            for x in [-0.15, 0.15] {
                b.boxed(x, 0.66, -0.16, 0.02, 0.22, 0.02, wood);
            }
            b.boxed(0.0, 0.82, -0.16, 0.17, 0.05, 0.02, wood);
            b.boxed(0.0, 0.64, -0.16, 0.15, 0.02, 0.015, wood);
            radius = 0.26;
            top = 0.88;
        }
        Item::Easel => {
            // A-frame of light wood, a rear leg, a ledge and a white canvas with a picture.
            let wood = [0.80, 0.62, 0.36];
            b.beam((-0.17, 0.0, 0.06), (-0.03, 1.02, -0.02), 0.018, wood);
            b.beam((0.17, 0.0, 0.06), (0.03, 1.02, -0.02), 0.018, wood);
            b.beam((0.0, 0.0, -0.20), (0.0, 0.95, -0.04), 0.016, wood);
            b.beam((-0.16, 0.40, 0.09), (0.16, 0.40, 0.09), 0.02, wood);
            b.beam((-0.20, 0.67, 0.06), (0.20, 0.67, 0.06), 0.012, [0.97, 0.97, 0.95]);
            // Canvas (a thin box tilted like the frame) and a picture on its face.
            b.board((0.0, 0.43, 0.085), (0.0, 0.93, 0.02), 0.20, 0.012, [0.97, 0.97, 0.95]);
            b.board((0.0, 0.47, 0.100), (0.0, 0.70, 0.071), 0.16, 0.006, [0.20, 0.60, 0.25]);
            b.board((0.0, 0.70, 0.071), (0.0, 0.89, 0.047), 0.16, 0.006, [0.45, 0.70, 0.95]);
            b.sphere(0.07, 0.80, 0.06, 0.035, [0.98, 0.85, 0.1]);
            radius = 0.25;
            top = 1.05;
        }
        Item::Hatrack => {
            // Tall black pole on a cross foot, hooks near the top, a hat on top.
            b.beam((-0.17, 0.02, 0.0), (0.17, 0.02, 0.0), 0.02, DARK);
            b.beam((0.0, 0.02, -0.17), (0.0, 0.02, 0.17), 0.02, DARK);
            b.cyl(0.0, 0.0, 0.025, 0.0, 1.10, DARK, false);
            for (x, z) in [(0.13, 0.0), (-0.13, 0.0), (0.0, 0.13), (0.0, -0.13)] {
                b.beam((0.0, 0.92, 0.0), (x, 1.02, z), 0.012, DARK);
                b.sphere(x, 1.02, z, 0.02, [0.75, 0.6, 0.2]);
            }
            b.cyl(0.0, 0.0, 0.13, 1.10, 1.12, [0.55, 0.12, 0.10], false);
            b.cyl(0.0, 0.0, 0.08, 1.12, 1.22, [0.55, 0.12, 0.10], false);
            // A coat hanging from one hook.
            b.boxed(0.0, 0.78, 0.09, 0.09, 0.17, 0.04, [0.20, 0.45, 0.30]);
            radius = 0.2;
            top = 1.23;
        }
        Item::Lamp => {
            // Floor lamp: dark base, brass pole, glowing cream shade.
            b.cyl(0.0, 0.0, 0.14, 0.0, 0.03, DARK, false);
            b.cyl(0.0, 0.0, 0.02, 0.03, 0.90, [0.75, 0.60, 0.25], false);
            b.cyl(0.0, 0.0, 0.17, 0.86, 1.12, [1.0, 0.93, 0.65], true);
            b.cyl(0.0, 0.0, 0.175, 1.12, 1.13, [0.75, 0.60, 0.25], false);
            radius = 0.18;
            top = 1.14;
        }
        Item::Sofa => {
            // Base, seat cushions, backrest, two armrests; red-violet upholstery on dark feet.
            let cloth = [0.55, 0.12, 0.35];
            let dark = [0.42, 0.08, 0.26];
            for (x, z) in [(-0.30, -0.1), (0.30, -0.1), (-0.30, 0.1), (0.30, 0.1)] {
                b.boxed(x, 0.025, z, 0.02, 0.025, 0.02, DARK);
            }
            b.boxed(0.0, 0.14, 0.0, 0.32, 0.09, 0.14, dark);
            b.boxed(-0.13, 0.25, 0.02, 0.125, 0.03, 0.12, cloth);
            b.boxed(0.13, 0.25, 0.02, 0.125, 0.03, 0.12, cloth);
            b.boxed(0.0, 0.40, -0.11, 0.32, 0.16, 0.04, cloth);
            b.boxed(-0.29, 0.31, 0.0, 0.04, 0.07, 0.14, dark);
            b.boxed(0.29, 0.31, 0.0, 0.04, 0.07, 0.14, dark);
            radius = 0.37;
            top = 0.57;
        }
    }
    Some(Object { prims: b.prims, cx, cz, radius: radius * scale, top: top * scale })
}
