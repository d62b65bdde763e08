//! Backbone features of every (node, absolute direction) of a known map, computed once from
//! the rendered frames (or a folder of frames, `observe::MapFrames`): the observation of imagined poses in the beam, and a fast observer for
//! evaluation (identical to rendering each step, since the renderer is deterministic).

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use tract_onnx::prelude::tract_ndarray::{s, Array3, Axis};

use crate::model::Model;
use crate::observe::{MapFrameSet, MapFrames, Observation, Observer};
use crate::pose::Pose;
use crate::sail::Map;

const MAGIC: &[u8; 8] = b"SNATLAS1";

pub struct Atlas {
    pub map: String,
    /// sha256 of the backbone graph the features come from.
    pub backbone_sha256: String,
    pub feature: usize,
    index: HashMap<(i32, i32), usize>,
    /// [node, absolute direction (0, 90, 180, 270), feature].
    data: Array3<f32>,
    buf: Vec<f32>,
}

impl Atlas {
    /// Renders every node × direction of `map` at the model's image size and runs the backbone.
    pub fn build(model: &mut Model, map: &Map) -> Result<Atlas> {
        Atlas::build_with(model, map, &mut |_, _| true)
    }

    /// `build`, telling `progress` (nodes done, nodes) before the render and after each node;
    /// when it returns false the build stops with an error (the daemon's start-up, cancelled by a
    /// signal).
    pub fn build_with(model: &mut Model, map: &Map, progress: &mut dyn FnMut(usize, usize) -> bool) -> Result<Atlas> {
        let img = model.image().context("a language-only model needs no atlas")?.clone();
        ensure!(img.height == img.width, "the renderer makes square frames; the model wants {}x{}", img.width, img.height);
        ensure!(progress(0, map.nodes.len()), "the atlas build of map {} was cancelled before it began", map.name);
        Atlas::from_frames_with(model, &MapFrames::rendered(map, img.width).read()?, progress)
    }

    /// Runs the backbone over every node × direction of `frames` (rendered or read from a folder,
    /// perturbed or not), four at a time.
    pub fn from_frames(model: &mut Model, frames: &MapFrameSet) -> Result<Atlas> {
        Atlas::from_frames_with(model, frames, &mut |_, _| true)
    }

    fn from_frames_with(model: &mut Model, frames: &MapFrameSet, progress: &mut dyn FnMut(usize, usize) -> bool) -> Result<Atlas> {
        let img = model.image().context("a language-only model needs no atlas")?.clone();
        ensure!(
            img.height == frames.size && img.width == frames.size,
            "frames of map {} are {}x{}, the model wants {}x{}",
            frames.map.name,
            frames.size,
            frames.size,
            img.width,
            img.height
        );
        let map = frames.map;
        let f = model.feature_width();
        let n = img.height * img.width * 3;
        let all = &frames.frames;
        let mut data = Array3::zeros((map.nodes.len(), 4, f));
        let mut set = vec![0u8; 4 * n];
        for (i, mut node) in data.axis_iter_mut(Axis(0)).enumerate() {
            for d in 0..4 {
                set[d * n..(d + 1) * n].copy_from_slice(&all[i * 4 + d]);
            }
            model.backbone_features(&set, node.as_slice_mut().expect("a node's rows are contiguous"))?;
            ensure!(progress(i + 1, map.nodes.len()), "the atlas build of map {} was cancelled after {} of {} nodes", map.name, i + 1, map.nodes.len());
        }
        let backbone = &model.manifest.graphs["backbone"].file;
        Ok(Atlas::from_parts(map, model.manifest.files[backbone].clone(), f, data))
    }

    fn from_parts(map: &Map, backbone_sha256: String, feature: usize, data: Array3<f32>) -> Atlas {
        let index = map.nodes.iter().enumerate().map(|(i, n)| ((n.x, n.y), i)).collect();
        Atlas { map: map.name.to_string(), backbone_sha256, feature, index, data, buf: vec![0.0; 4 * feature] }
    }

    /// Features of one view: node (x, y) looking in an absolute direction.
    pub fn view(&self, x: i32, y: i32, direction: u16) -> Option<&[f32]> {
        let i = *self.index.get(&(x, y))?;
        Some(self.row(i, (direction / 90) as usize))
    }

    fn row(&self, node: usize, direction: usize) -> &[f32] {
        self.data.slice(s![node, direction, ..]).to_slice().expect("an atlas row is contiguous")
    }

    /// Writes the atlas: magic, a JSON header line, then little-endian f32 data.
    pub fn save(&self, path: &Path) -> Result<()> {
        let header = serde_json::json!({"map": self.map, "backbone_sha256": self.backbone_sha256, "feature": self.feature, "nodes": self.index.len()});
        let mut out = Vec::with_capacity(self.data.len() * 4 + 256);
        out.extend_from_slice(MAGIC);
        writeln!(out, "{header}")?;
        for v in self.data.iter() {
            out.extend_from_slice(&v.to_le_bytes());
        }
        std::fs::write(path, out).with_context(|| format!("cannot write {}", path.display()))
    }

    /// Reads an atlas written by `save`, refusing one made for another map or backbone.
    pub fn load(path: &Path, model: &Model, map: &Map) -> Result<Atlas> {
        let bytes = std::fs::read(path).with_context(|| format!("cannot read atlas {}", path.display()))?;
        let what = |w: &str| anyhow::anyhow!("{}: {w} (rebuild it with `runtime atlas`)", path.display());
        if !bytes.starts_with(MAGIC) {
            return Err(what("not a sailnav atlas"));
        }
        let nl = bytes.iter().position(|&b| b == b'\n').ok_or_else(|| what("no header"))?;
        let header: serde_json::Value = serde_json::from_slice(&bytes[MAGIC.len()..nl]).map_err(|_| what("malformed header"))?;
        let backbone = model.manifest.graphs.get("backbone").map(|g| &g.file).context("a language-only model needs no atlas")?;
        if header["map"] != map.name {
            return Err(what(&format!("made for map {}, not {}", header["map"], map.name)));
        }
        if header["backbone_sha256"] != model.manifest.files[backbone].as_str() {
            return Err(what(&format!("made with another backbone than {}'s", model.manifest.name)));
        }
        let f = model.feature_width();
        let data: Vec<f32> = bytes[nl + 1..].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        let n = data.len();
        let Ok(data) = Array3::from_shape_vec((map.nodes.len(), 4, f), data) else {
            bail!(what(&format!("holds {n} values, expected {} nodes x 4 x {f}", map.nodes.len())));
        };
        Ok(Atlas::from_parts(map, model.manifest.files[backbone].clone(), f, data))
    }
}

impl Observer for Atlas {
    fn observe(&mut self, pose: Pose) -> Result<Observation<'_>> {
        let f = self.feature;
        let i = *self.index.get(&(pose.x, pose.y)).with_context(|| format!("pose {pose} is not a node of map {}", self.map))?;
        for (v, dir) in pose.heading.views().into_iter().enumerate() {
            let row = self.data.slice(s![i, dir.index(), ..]);
            self.buf[v * f..(v + 1) * f].copy_from_slice(row.as_slice().expect("an atlas row is contiguous"));
        }
        Ok(Observation::Features(&self.buf))
    }
}

/// The receding-horizon observer on a robot: the live frames (borrowed, e.g. straight from
/// shared memory) at the robot's own pose, the atlas's precomputed features at imagined poses.
/// Without an atlas only the robot's pose can be observed (greedy). Allocates nothing.
pub struct LiveWithAtlas<'a> {
    pub pose: Pose,
    pub frames: &'a [u8],
    pub atlas: Option<&'a mut Atlas>,
}

impl Observer for LiveWithAtlas<'_> {
    fn observe(&mut self, pose: Pose) -> Result<Observation<'_>> {
        if pose == self.pose {
            return Ok(Observation::Frames(self.frames));
        }
        match self.atlas.as_deref_mut() {
            Some(a) => a.observe(pose),
            None => bail!("pose {pose} is not the robot's ({}) and there is no atlas to imagine it", self.pose),
        }
    }
}
