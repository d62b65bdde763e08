//! One way in for an evaluation run (`eval`, `eval --paragraphs`): the model loaded once, its
//! fold's held-out map and the episodes of one split.

use std::path::Path;

use anyhow::Result;

use crate::model::Model;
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
        let heldout = model.manifest.fold(heldout)?;
        let mut episodes = episodes(heldout, split)?;
        if let Some(n) = limit {
            episodes.truncate(n);
        }
        Ok(Run { model, heldout, episodes })
    }
}
