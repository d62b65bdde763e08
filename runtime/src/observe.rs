//! Where a step's observation comes from: four frames (FRONT, LEFT, BACK, RIGHT; 8-bit RGB,
//! H × W × 3 each) or backbone features precomputed for a known map (an atlas).

use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};

use crate::perturb::Perturb;
use crate::pose::{Heading, Pose};
use crate::sail::Map;

pub enum Observation<'a> {
    /// 4 × H × W × 3 bytes.
    Frames(&'a [u8]),
    /// 4 × F backbone features.
    Features(&'a [f32]),
}

pub trait Observer {
    fn observe(&mut self, pose: Pose) -> Result<Observation<'_>>;
}

/// Observer for language-only models, which never look.
pub struct Blind;

impl Observer for Blind {
    fn observe(&mut self, pose: Pose) -> Result<Observation<'_>> {
        bail!("a language-only model asked for an observation at {pose}")
    }
}

/// Renders the four views of each pose with the renderer.
pub struct Rendered<'a> {
    pub map: &'a Map,
    pub size: u32,
    buf: Vec<u8>,
}

impl<'a> Rendered<'a> {
    pub fn new(map: &'a Map, size: u32) -> Self {
        Rendered { map, size, buf: vec![0; 4 * (size * size * 3) as usize] }
    }
}

impl Observer for Rendered<'_> {
    fn observe(&mut self, pose: Pose) -> Result<Observation<'_>> {
        let n = (self.size * self.size * 3) as usize;
        for (v, dir) in pose.heading.views().into_iter().enumerate() {
            let img = crate::render::render_node_direction(self.map, pose.x, pose.y, dir.degrees(), self.size);
            self.buf[v * n..(v + 1) * n].copy_from_slice(&img);
        }
        Ok(Observation::Frames(&self.buf))
    }
}

/// Reads `{x}_{y}_{dir}.png` files from a folder (what `runtime render` writes).
pub struct PngFolder {
    pub dir: PathBuf,
    pub size: usize,
    buf: Vec<u8>,
}

impl PngFolder {
    pub fn new(dir: &Path, size: usize) -> Self {
        PngFolder { dir: dir.to_path_buf(), size, buf: vec![0; 4 * size * size * 3] }
    }
}

/// Decodes one PNG into RGB bytes, refusing any other size.
pub fn read_png(path: &Path, width: usize, height: usize) -> Result<Vec<u8>> {
    let img = image::open(path).with_context(|| format!("cannot read frame {}", path.display()))?.to_rgb8();
    if img.width() as usize != width || img.height() as usize != height {
        bail!("frame {} is {}x{}, the model needs {width}x{height}", path.display(), img.width(), img.height());
    }
    Ok(img.into_raw())
}

impl Observer for PngFolder {
    fn observe(&mut self, pose: Pose) -> Result<Observation<'_>> {
        let n = self.size * self.size * 3;
        for (v, dir) in pose.heading.views().into_iter().enumerate() {
            let path = self.dir.join(format!("{}_{}_{}.png", pose.x, pose.y, dir));
            let img = read_png(&path, self.size, self.size)?;
            self.buf[v * n..(v + 1) * n].copy_from_slice(&img);
        }
        Ok(Observation::Frames(&self.buf))
    }
}

/// Serves one fixed frame set whatever the pose: the live frames of the robot.
pub struct Live {
    pub frames: Vec<u8>,
}

impl Observer for Live {
    fn observe(&mut self, _pose: Pose) -> Result<Observation<'_>> {
        Ok(Observation::Frames(&self.frames))
    }
}

/// Where the frames of a known map's nodes come from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum FrameSource {
    /// The renderer (`render::render_node_direction`).
    Renderer,
    /// A folder in `runtime render`'s layout: `{x}_{y}_{dir}.png` for every node and absolute
    /// direction 0, 90, 180, 270, at the model's image size.
    Folder(PathBuf),
}

impl FrameSource {
    /// "renderer" or the folder.
    pub fn describe(&self) -> String {
        match self {
            FrameSource::Renderer => "renderer".to_string(),
            FrameSource::Folder(d) => d.display().to_string(),
        }
    }
}

/// The frames of every (node, absolute direction) of one map, from a source, optionally with a
/// camera change applied (after reading, before anything else sees them). What eval's atlas
/// is built from and what its live frames are read from.
pub struct MapFrames<'a> {
    pub map: &'a Map,
    pub source: FrameSource,
    /// Frames are `size` × `size` × 3.
    pub size: usize,
    pub perturb: Option<Perturb>,
}

impl<'a> MapFrames<'a> {
    /// Checks that a folder source exists (each file is checked when read).
    pub fn new(map: &'a Map, source: FrameSource, size: usize, perturb: Option<Perturb>) -> Result<MapFrames<'a>> {
        if let FrameSource::Folder(d) = &source {
            if !d.is_dir() {
                bail!(
                    "frames folder {} for map {} does not exist (write one with `runtime render --map {} --size {size} --out {}`)",
                    d.display(),
                    map.name,
                    map.name,
                    d.display()
                );
            }
        }
        Ok(MapFrames { map, source, size, perturb })
    }

    /// The rendered frames, unchanged.
    pub fn rendered(map: &'a Map, size: usize) -> MapFrames<'a> {
        MapFrames { map, source: FrameSource::Renderer, size, perturb: None }
    }

    /// The view from node (x, y) in absolute direction `dir`: RGB bytes, size × size × 3.
    pub fn frame(&self, x: i32, y: i32, dir: Heading) -> Result<Vec<u8>> {
        let mut rgb = match &self.source {
            FrameSource::Renderer => crate::render::render_node_direction(self.map, x, y, dir.degrees(), self.size as u32),
            FrameSource::Folder(d) => read_png(&d.join(format!("{x}_{y}_{dir}.png")), self.size, self.size)?,
        };
        if let Some(p) = &self.perturb {
            p.apply_node(&mut rgb, self.size as u32, self.map.name, x, y, dir.degrees());
        }
        Ok(rgb)
    }

    /// Every node (map order) × absolute direction (0, 90, 180, 270), read in parallel, once.
    /// The first missing or malformed file in that order is the error.
    pub fn read(&self) -> Result<MapFrameSet<'a>> {
        use rayon::prelude::*;
        let jobs: Vec<(i32, i32, Heading)> = self.map.nodes.iter().flat_map(|n| Heading::ALL.map(|d| (n.x, n.y, d))).collect();
        let frames: Vec<Result<Vec<u8>>> = jobs.par_iter().map(|&(x, y, d)| self.frame(x, y, d)).collect();
        let frames = frames.into_iter().collect::<Result<Vec<_>>>()?;
        let index = self.map.nodes.iter().enumerate().map(|(i, n)| ((n.x, n.y), i)).collect();
        Ok(MapFrameSet { map: self.map, size: self.size, frames, index })
    }
}

/// Every (node, absolute direction) frame of a map, read once (`MapFrames::read`).
pub struct MapFrameSet<'a> {
    pub map: &'a Map,
    pub size: usize,
    /// Node-major (map order), then directions 0, 90, 180, 270.
    pub frames: Vec<Vec<u8>>,
    index: std::collections::HashMap<(i32, i32), usize>,
}

impl MapFrameSet<'_> {
    /// The view from node (x, y) in absolute direction `dir`.
    pub fn view(&self, x: i32, y: i32, dir: Heading) -> Option<&[u8]> {
        let i = *self.index.get(&(x, y))?;
        self.frames.get(i * 4 + dir.index()).map(Vec::as_slice)
    }

    /// The four views of a pose in observation order (FRONT, LEFT, BACK, RIGHT), concatenated.
    pub fn pose(&self, pose: Pose) -> Result<Vec<u8>> {
        let mut out = vec![0u8; 4 * self.size * self.size * 3];
        self.pose_into(pose, &mut out)?;
        Ok(out)
    }

    /// `pose` into a caller's buffer of 4 × size × size × 3 bytes (a camera's frame set; no allocation).
    pub fn pose_into(&self, pose: Pose, buf: &mut [u8]) -> Result<()> {
        let n = self.size * self.size * 3;
        ensure!(buf.len() == 4 * n, "a frame set of {}x{} views is {} bytes, not {}", self.size, self.size, 4 * n, buf.len());
        for (v, dir) in pose.heading.views().into_iter().enumerate() {
            let view = self.view(pose.x, pose.y, dir).with_context(|| format!("pose {pose} is not a node of map {}", self.map.name))?;
            buf[v * n..(v + 1) * n].copy_from_slice(view);
        }
        Ok(())
    }
}
