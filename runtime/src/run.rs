//! One way in for an evaluation run (`eval`, `eval --paragraphs`): the model loaded once, its
//! fold's held-out map and the episodes of one split.

use std::path::Path;

use anyhow::{bail, Result};

use crate::model::Model;
use crate::sail::check_map_name;
use crate::world::Split;

pub struct Run<E> {
    /// Loaded with its manifest (`model.manifest`), for beam width `beam`.
    pub model: Model,
    /// The fold: the override, else the manifest's `heldout`.
    pub heldout: &'static str,
    /// The split's episodes in file order, cut to `limit`.
    pub episodes: Vec<E>,
}

impl<E> Run<E> {
    /// `episodes(heldout, split)` lists the split's episodes of that fold (sentences or
    /// paragraphs).
    pub fn resolve(
        dir: &Path,
        beam: usize,
        heldout: Option<&str>,
        split: Split,
        limit: Option<usize>,
        episodes: impl FnOnce(&'static str, Split) -> Result<Vec<E>>,
    ) -> Result<Run<E>> {
        let model = Model::load(dir, beam)?;
        let heldout = match (heldout, model.manifest.heldout.as_deref()) {
            (Some(h), _) | (None, Some(h)) => check_map_name(h)?,
            (None, None) => bail!("{} names no held-out map; pass --heldout MAP", dir.display()),
        };
        let mut episodes = episodes(heldout, split)?;
        if let Some(n) = limit {
            episodes.truncate(n);
        }
        Ok(Run { model, heldout, episodes })
    }
}
