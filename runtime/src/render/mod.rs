//! The renderer that plays Gazebo's role: first-person RGB frames of a SAIL map from any pose.
//!
//! A deterministic per-pixel ray caster (see `scene` for the geometry): camera at eye height,
//! pitched 30° down, 90° horizontal and vertical field of view (square frames), textured floors,
//! paintings on the hallway walls, the six items as 3D shapes, distance fog. Same inputs, same
//! bytes: per-pixel code uses only IEEE arithmetic and `sqrt`, and augmentation draws from a
//! seeded SplitMix64.

mod label;
mod objects;
mod scene;
pub mod textures;

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rayon::prelude::*;
use serde::Serialize;

pub use label::{scene_label, view_label, ItemCoverage, SceneLabel, ViewLabel, ITEM_VISIBLE_MIN};
pub use scene::{Scene, EYE_H, K as CELLS_PER_SEGMENT, WALL_H};

use crate::math::{sincos_deg, v3, Rng};
use crate::perturb::Perturb;
use crate::pose::{Heading, Pose};
use crate::sail::Map;

/// Camera pitch below the horizon, degrees.
pub const PITCH_DEG: f64 = 30.0;
/// Horizontal (and, frames being square, vertical) field of view, degrees.
pub const FOV_DEG: f64 = 90.0;

/// Samples per pixel side: small frames are supersampled so that floors and items stay legible
/// at the model's 64 × 64 input.
pub fn supersampling(size: u32) -> u32 {
    160u32.div_ceil(size.max(1)).clamp(1, 4)
}

impl Scene {
    /// RGB bytes (size × size × 3, row-major) seen from continuous SAIL position (x, y) facing
    /// `yaw_deg` (0 = −y, 90 = +x).
    pub fn render(&self, x: f32, y: f32, yaw_deg: f32, size: u32) -> Vec<u8> {
        self.render_inner(x, y, yaw_deg, size, None)
    }

    /// `render`'s bytes (identical) and which item kinds the primary rays hit first.
    pub fn render_with_items(&self, x: f32, y: f32, yaw_deg: f32, size: u32) -> (Vec<u8>, ItemCoverage) {
        let mut cover = ItemCoverage::new(size.max(1));
        let rgb = self.render_inner(x, y, yaw_deg, size, Some(&mut cover));
        (rgb, cover)
    }

    fn render_inner(&self, x: f32, y: f32, yaw_deg: f32, size: u32, mut cover: Option<&mut ItemCoverage>) -> Vec<u8> {
        let size = size.max(1);
        let (wx, wz) = self.world_pos(x, y);
        let o = v3(wx, EYE_H, wz);
        let (sy, cy) = sincos_deg(yaw_deg as f64);
        let (sp, cp) = sincos_deg(PITCH_DEG);
        let fwd = v3(sy as f32, 0.0, -cy as f32);
        let right = v3(cy as f32, 0.0, sy as f32);
        let up = v3(0.0, 1.0, 0.0);
        // Pitched camera basis.
        let f = fwd * cp as f32 - up * sp as f32;
        let u = fwd * sp as f32 + up * cp as f32;
        let half = (FOV_DEG.to_radians() / 2.0).tan() as f32; // 1.0 in f32 for 90°
        let ss = supersampling(size);
        let n = size * ss;
        let pix = 2.0 * half / n as f32;
        let inv = 1.0 / (ss * ss) as f32;
        let mut out = vec![0u8; (size * size * 3) as usize];
        for j in 0..size {
            for i in 0..size {
                let mut acc = [0.0f32; 3];
                let mut kinds = [0u32; crate::sail::Item::ALL.len()];
                for sj in 0..ss {
                    for si in 0..ss {
                        let px = (i * ss + si) as f32 + 0.5;
                        let py = (j * ss + sj) as f32 + 0.5;
                        let sx = px * pix - half;
                        let syy = half - py * pix;
                        let d = (f + right * sx + u * syy).norm();
                        let (c, hit) = self.trace_hit(o, d, pix);
                        acc[0] += c[0];
                        acc[1] += c[1];
                        acc[2] += c[2];
                        kinds[hit.map_or(0, |oi| self.object_item(oi).index())] += 1;
                    }
                }
                let k = ((j * size + i) * 3) as usize;
                for ch in 0..3 {
                    out[k + ch] = (acc[ch] * inv * 255.0 + 0.5).clamp(0.0, 255.0) as u8;
                }
                if let Some(cv) = cover.as_deref_mut() {
                    for (a, b) in cv.samples.iter_mut().zip(kinds) {
                        *a += b;
                    }
                    cv.total += ss * ss;
                    let on_items = ss * ss - kinds[0];
                    if 2 * on_items >= ss * ss {
                        // The kind with most samples (ties: the first); on_items > 0 here.
                        let best = (1..kinds.len()).fold(1, |b, q| if kinds[q] > kinds[b] { q } else { b });
                        cv.mask[(j * size + i) as usize] = best as u8;
                    }
                }
            }
        }
        out
    }
}

/// One view from a continuous pose: RGB, size × size × 3, row-major.
pub fn render_view(map: &Map, x: f32, y: f32, yaw_deg: f32, size: u32) -> Vec<u8> {
    Scene::new(map).render(x, y, yaw_deg, size)
}

/// The four views of a pose in the order FRONT, LEFT, BACK, RIGHT (absolute directions h, h−90,
/// h+180, h+90).
pub fn render_pose(map: &Map, pose: Pose, size: u32) -> [Vec<u8>; 4] {
    let scene = Scene::new(map);
    pose.heading.views().map(|d| scene.render(pose.x as f32, pose.y as f32, d.degrees() as f32, size))
}

/// The view from node (x, y) in absolute `direction` (degrees).
pub fn render_node_direction(map: &Map, x: i32, y: i32, direction: u16, size: u32) -> Vec<u8> {
    render_view(map, x as f32, y as f32, direction as f32, size)
}

/// One view of `labels.json` (`runtime render` and `runtime worlds`).
#[derive(Serialize)]
pub(crate) struct ViewRecord {
    pub file: String,
    pub x: f32,
    pub y: f32,
    pub yaw: f32,
    pub node: [i32; 2],
    pub direction: u16,
    pub label: ViewLabel,
    /// The generated world the view is of (`runtime worlds` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub world: Option<usize>,
}

/// `labels.json`, read by `export.data.load_labels`.
#[derive(Serialize)]
pub(crate) struct LabelsFile<'a> {
    pub map: &'a str,
    pub size: u32,
    /// The camera change applied to the frames (`render --perturb`); labels are the scene's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub perturb: Option<String>,
    pub views: Vec<ViewRecord>,
}

struct ViewJob {
    file: String,
    x: f32,
    y: f32,
    yaw: f32,
    node: (i32, i32),
    direction: u16,
    /// Index of an augmented view (None: the node's own view).
    aug: Option<usize>,
}

/// Every node × the four absolute directions, in map order, then directions 0, 90, 180, 270.
fn node_jobs(map: &Map) -> Vec<ViewJob> {
    let mut jobs = Vec::new();
    for n in &map.nodes {
        for d in Heading::ALL.map(Heading::degrees) {
            jobs.push(ViewJob { file: format!("{}_{}_{}.png", n.x, n.y, d), x: n.x as f32, y: n.y as f32, yaw: d as f32, node: (n.x, n.y), direction: d, aug: None });
        }
    }
    jobs
}

/// A random continuous view of a map, labelled with its nearest node and direction.
pub(crate) struct RandomView {
    pub x: f32,
    pub y: f32,
    pub yaw: f32,
    pub node: (i32, i32),
    pub direction: u16,
}

/// Draws one view: with probability `hallway_share` on a segment, between a node and the
/// segment's midpoint (so that node is the nearest) with a small sideways offset, facing along it;
/// otherwise inside a node square (within ±`pos_jitter`/K of its centre) facing one of the four
/// directions. Yaw within ±`yaw_jitter`° of the labelled direction.
pub(crate) fn random_view(map: &Map, rng: &mut Rng, hallway_share: f64, pos_jitter: f64, yaw_jitter: f64) -> RandomView {
    let k = scene::K as f64;
    let yaw_off = rng.range(-yaw_jitter, yaw_jitter);
    let (node, x, y, dir);
    if !map.edges.is_empty() && rng.unit() < hallway_share {
        let e = &map.edges[rng.below(map.edges.len())];
        let (a, b) = if rng.unit() < 0.5 { (e.a, e.b) } else { (e.b, e.a) };
        let (na, nb) = (&map.nodes[a], &map.nodes[b]);
        let t = rng.range(0.0, 0.45);
        let side = rng.range(-0.25, 0.25) / k;
        let (dx, dy) = ((nb.x - na.x) as f64, (nb.y - na.y) as f64);
        x = na.x as f64 + dx * t + dy.abs() * side;
        y = na.y as f64 + dy * t + dx.abs() * side;
        let toward = if dx > 0.0 { Heading::East } else if dx < 0.0 { Heading::West } else if dy > 0.0 { Heading::South } else { Heading::North };
        dir = if rng.unit() < 0.5 { toward } else { toward.back() };
        node = (na.x, na.y);
    } else {
        let n = &map.nodes[rng.below(map.nodes.len())];
        x = n.x as f64 + rng.range(-pos_jitter, pos_jitter) / k;
        y = n.y as f64 + rng.range(-pos_jitter, pos_jitter) / k;
        dir = Heading::ALL[rng.below(4)];
        node = (n.x, n.y);
    }
    let yaw = (dir.degrees() as f64 + yaw_off).rem_euclid(360.0);
    RandomView { x: x as f32, y: y as f32, yaw: yaw as f32, node, direction: dir.degrees() }
}

/// `count` seeded random views along hallways and near nodes, with yaw offsets up to ±15°.
///
/// Half are on a segment, between a node and the segment's midpoint (so that node is the nearest),
/// with a small sideways offset, facing along the segment; half are inside a node square facing
/// any of the four directions. Each is labelled with its nearest node and nearest direction.
fn augment_jobs(map: &Map, count: usize, seed: u64) -> Vec<ViewJob> {
    let mut rng = Rng::new(seed);
    let mut jobs = Vec::with_capacity(count);
    for i in 0..count {
        let RandomView { x, y, yaw, node, direction: dir } = random_view(map, &mut rng, 0.5, 0.3, 15.0);
        jobs.push(ViewJob { file: format!("aug_{i:05}.png"), x, y, yaw, node, direction: dir, aug: Some(i) });
    }
    jobs
}

pub(crate) fn progress(n: usize, what: &str) -> ProgressBar {
    let pb = ProgressBar::with_draw_target(Some(n as u64), ProgressDrawTarget::stderr());
    pb.set_style(ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}").unwrap().progress_chars("=> "));
    pb.set_message(what.to_string());
    pb
}

/// Writes `{x}_{y}_{dir}.png` for every node and absolute direction (and `aug_{k:05}.png` for
/// `augment` seeded random views) plus `labels.json` into `out`. Returns the number of frames.
pub fn render_map_job(map: &Map, out: &Path, size: u32, augment: usize, seed: u64) -> Result<usize> {
    render_map_job_with(map, out, size, augment, seed, None)
}

/// `render_map_job` with a camera change applied to every frame written (`render --perturb`;
/// its noise seeded by `perturb.seed`), exactly as `eval --perturb` applies it: evaluating the
/// folder with `eval --frames` equals `eval --perturb`.
pub fn render_map_job_with(map: &Map, out: &Path, size: u32, augment: usize, seed: u64, perturb: Option<Perturb>) -> Result<usize> {
    anyhow::ensure!(size > 0 && size <= 4096, "--size must be between 1 and 4096, not {size}");
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let scene = Scene::new(map);
    let mut jobs = node_jobs(map);
    jobs.extend(augment_jobs(map, augment, seed));
    let pb = progress(jobs.len(), &format!("render {}", map.name));
    let written: Vec<Result<ItemCoverage>> = jobs
        .par_iter()
        .map(|j| {
            let (mut rgb, mut cover) = scene.render_with_items(j.x, j.y, j.yaw, size);
            cover.mask = Vec::new(); // only the counts go into the labels
            if let Some(p) = &perturb {
                match j.aug {
                    None => p.apply_node(&mut rgb, size, map.name, j.node.0, j.node.1, j.direction),
                    Some(k) => p.apply(&mut rgb, size, crate::perturb::aug_frame_key(map.name, k)),
                }
            }
            let img = image::RgbImage::from_raw(size, size, rgb).expect("frame has size × size × 3 bytes");
            let p = out.join(&j.file);
            img.save_with_format(&p, image::ImageFormat::Png).with_context(|| format!("cannot write {}", p.display()))?;
            pb.inc(1);
            Ok(cover)
        })
        .collect();
    pb.finish();
    let covers = written.into_iter().collect::<Result<Vec<_>>>()?;
    let views = jobs
        .iter()
        .zip(&covers)
        .map(|(j, cover)| ViewRecord {
            file: j.file.clone(),
            x: j.x,
            y: j.y,
            yaw: j.yaw,
            node: [j.node.0, j.node.1],
            direction: j.direction,
            label: view_label(map, j.node.0, j.node.1, j.direction, cover),
            world: None,
        })
        .collect();
    let labels = LabelsFile { map: map.name, size, perturb: perturb.map(|p| p.label()), views };
    let p = out.join("labels.json");
    std::fs::write(&p, serde_json::to_vec_pretty(&labels)?).with_context(|| format!("cannot write {}", p.display()))?;
    Ok(jobs.len())
}

/// Result of `bench_render`.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub frames: usize,
    pub size: u32,
    pub threads: usize,
    pub seconds: f64,
    pub frames_per_second: f64,
    pub median_frame_ms: f64,
}

impl std::fmt::Display for BenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let r = self;
        writeln!(
            f,
            "bench-render: {} frames at {}x{} on {} threads in {:.3} s: {:.1} frames/s, median {:.2} ms per frame (one thread)",
            r.frames, r.size, r.size, r.threads, r.seconds, r.frames_per_second, r.median_frame_ms
        )
    }
}

/// Renders every node × 4 directions of the given maps, multithreaded, and times it (no files).
pub fn bench_render(maps: &[Map], size: u32) -> BenchReport {
    let scenes: Vec<Scene> = maps.iter().map(Scene::new).collect();
    let jobs: Vec<(usize, ViewJob)> = maps.iter().enumerate().flat_map(|(m, map)| node_jobs(map).into_iter().map(move |j| (m, j))).collect();
    let t0 = Instant::now();
    let mut per: Vec<f64> = jobs
        .par_iter()
        .map(|(m, j)| {
            let t = Instant::now();
            let f = scenes[*m].render(j.x, j.y, j.yaw, size);
            std::hint::black_box(&f);
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    let seconds = t0.elapsed().as_secs_f64();
    per.sort_by(f64::total_cmp);
    let median = if per.is_empty() { 0.0 } else { per[per.len() / 2] };
    BenchReport { frames: jobs.len(), size, threads: rayon::current_num_threads(), seconds, frames_per_second: jobs.len() as f64 / seconds, median_frame_ms: median }
}
