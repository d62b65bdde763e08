//! Where a step's observation comes from: four frames (FRONT, LEFT, BACK, RIGHT; 8-bit RGB,
//! H × W × 3 each) or backbone features precomputed for a known map (an atlas).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use crate::sail::Map;
use crate::world::Pose;

pub enum Observation<'a> {
    /// 4 × H × W × 3 bytes.
    Frames(&'a [u8]),
    /// 4 × F backbone features.
    Features(&'a [f32]),
}

pub trait Observer {
    fn observe(&mut self, pose: Pose) -> Result<Observation<'_>>;
}

/// The absolute directions of the four views of a pose: heading, heading − 90, + 180, + 90.
pub fn view_directions(heading: u16) -> [u16; 4] {
    [heading % 360, (heading + 270) % 360, (heading + 180) % 360, (heading + 90) % 360]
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
        for (v, dir) in view_directions(pose.heading).into_iter().enumerate() {
            let img = crate::render::render_node_direction(self.map, pose.x, pose.y, dir, self.size);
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
        for (v, dir) in view_directions(pose.heading).into_iter().enumerate() {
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
