//! `runtime eval`: the paper's protocol over a split, with the offline beam (every hypothesis
//! observes its own pose through the world model), and the Table 1 layout over the six models.
//!
//! Observations come from the renderer or from a folder of frames (`--frames`), optionally
//! with a camera change (`--perturb`), through one path: per map, an atlas is built from the
//! source's frames of every node and direction, and each episode's observer serves the source's
//! live frames at the start pose (where the whole route is decoded from: the robot's pose) and
//! the atlas at every imagined pose (`atlas::LiveWithAtlas`). `robustness` runs every vg model
//! clean and under each named change.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use serde::Serialize;

use crate::atlas::{Atlas, LiveWithAtlas};
use crate::beam::World;
use crate::dataset::split_episodes;
use crate::model::Kind;
use crate::navigator::Navigator;
use crate::observe::{Blind, FrameSource, MapFrameSet, MapFrames, Observer};
use crate::perturb::Perturb;
use crate::pose::Pose;
use crate::probe::percentile;
use crate::run::Run;
use crate::sail::{Sail, MAP_NAMES};
use crate::world::{position_success, success, Action, Split};

/// The paper's Table 1 (success, position and heading, averaged over the three folds).
pub const PAPER_LANGUAGE_ONLY: f64 = 60.50;
pub const PAPER_VISUALLY_GROUNDED: f64 = 65.45;

#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub model: PathBuf,
    pub split: Split,
    pub beam: usize,
    /// Fold override (default: the manifest's `heldout`).
    pub heldout: Option<String>,
    /// Evaluate only the first N episodes of the split.
    pub limit: Option<usize>,
    /// Keep the attention of every answer's steps (`EpisodeResult::attention`, for
    /// `report::draw_episodes`).
    pub attention: bool,
    pub progress: bool,
    /// Read frames from this folder instead of the renderer: `render`'s layout for the one map
    /// the split touches, or one subfolder per map (`DIR/grid`, `DIR/jelly`, `DIR/l`; used
    /// whenever `DIR/<map>` exists, required when the split touches several maps).
    /// Language-only models ignore it.
    pub frames: Option<PathBuf>,
    /// Camera change applied to every frame before the backbone (live and atlas frames).
    /// Language-only models ignore it.
    pub perturb: Option<Perturb>,
}

impl EvalOptions {
    /// Test half, beam 10, renderer frames, no progress bar.
    pub fn new(model: PathBuf) -> EvalOptions {
        EvalOptions { model, split: Split::Test, beam: 10, heldout: None, limit: None, attention: false, progress: false, frames: None, perturb: None }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct EpisodeResult {
    pub id: String,
    pub map: String,
    pub text: String,
    pub start: Pose,
    pub goal: Pose,
    pub gold: Vec<Action>,
    pub actions: Vec<Action>,
    pub final_pose: Pose,
    pub score: f64,
    pub finished: bool,
    pub success: bool,
    pub position_success: bool,
    /// With `EvalOptions::attention`: per action of the answer, the attention over the
    /// instruction's words.
    #[serde(skip)]
    pub attention: Option<Vec<Vec<f32>>>,
}

#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub model: String,
    pub kind: String,
    pub heldout: String,
    pub split: Split,
    pub beam: usize,
    /// Where the frames came from: "renderer", the folder(s), or "none (language only)".
    pub observations: String,
    /// The camera change applied to every frame ("noise (seed 0)"), if any.
    pub perturb: Option<String>,
    pub episodes_run: usize,
    /// Percent, position and heading.
    pub success: f64,
    /// Percent, position only.
    pub position_success: f64,
    pub rounds: usize,
    pub round_p50_ms: f64,
    pub round_p99_ms: f64,
    pub wall_s: f64,
    /// What export/ reported for the same split and beam width (training.json), percent.
    pub reference_success: Option<f64>,
    pub episodes: Vec<EpisodeResult>,
}

/// The test/dev success export/ recorded in the model's training.json for this beam width
/// (it records K = 1 and K = 10).
fn reference_success(dir: &Path, split: Split, beam: usize) -> Option<f64> {
    let text = std::fs::read_to_string(dir.join("training.json")).ok()?;
    let t: serde_json::Value = serde_json::from_str(&text).ok()?;
    let split = match split {
        Split::Test => "test",
        Split::Dev => "dev",
        Split::Train => return None,
    };
    let decoding = match beam {
        1 => "greedy",
        10 => "beam",
        _ => return None,
    };
    t["results"][format!("{split}_{decoding}")]["success"].as_f64().map(|v| 100.0 * v)
}

/// The frames folder of `map`: `root/<map>` when that folder exists, else `root` itself when
/// the split touches only this map.
pub fn frames_folder(root: &Path, map: &str, maps_touched: usize) -> Result<PathBuf> {
    let sub = root.join(map);
    if sub.is_dir() {
        return Ok(sub);
    }
    if maps_touched > 1 {
        bail!(
            "the episodes are on {maps_touched} maps: --frames {} needs one subfolder per map ({} is missing)",
            root.display(),
            sub.display()
        );
    }
    Ok(root.to_path_buf())
}

pub fn eval_model(sail: &Sail, opts: &EvalOptions) -> Result<EvalReport> {
    let bar = if opts.progress { indicatif::ProgressBar::new(0) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({eta})").unwrap());
    let r = eval_model_with(sail, opts, &bar, true);
    bar.finish_and_clear();
    r
}

/// `eval_model`, advancing `bar` by one per episode; with `own_bar` it also sets the bar's
/// length and message (else the caller does, e.g. one bar over many runs).
pub fn eval_model_with(sail: &Sail, opts: &EvalOptions, bar: &indicatif::ProgressBar, own_bar: bool) -> Result<EvalReport> {
    let t_start = Instant::now();
    let Run { model, heldout, episodes } = Run::resolve(&opts.model, opts.beam, opts.heldout.as_deref(), opts.split, opts.limit, |h, split| split_episodes(sail, h, split))?;
    let kind = model.kind();
    let name = model.manifest.name.clone();
    let size = model.image().map(|i| i.width);
    let mut nav = Navigator::new(model)?;
    // Per map the split touches: where its frames come from, and the atlas built from them.
    let touched: Vec<bool> = sail.maps.iter().map(|map| episodes.iter().any(|e| e.map == map.name)).collect();
    let n_touched = touched.iter().filter(|t| **t).count();
    let mut frames: Vec<Option<MapFrameSet>> = sail.maps.iter().map(|_| None).collect();
    let mut atlases: Vec<Option<Atlas>> = MAP_NAMES.iter().map(|_| None).collect();
    let mut folders = Vec::new();
    if kind == Kind::Vg {
        let img = nav.model.image().context("a visually grounded model has an image spec")?;
        ensure!(img.height == img.width, "frames are square; {} wants {}x{}", name, img.width, img.height);
        let size = size.unwrap();
        for (m, map) in sail.maps.iter().enumerate() {
            if !touched[m] {
                continue;
            }
            let source = match &opts.frames {
                None => FrameSource::Renderer,
                Some(root) => {
                    let d = frames_folder(root, map.name, n_touched)?;
                    folders.push(d.display().to_string());
                    FrameSource::Folder(d)
                }
            };
            // Every frame of the map is read (and perturbed) once: the atlas and the live
            // frames are the same bytes.
            let what = format!("frames of map {} for {name} from {} ({{x}}_{{y}}_{{dir}}.png, {size}x{size})", map.name, source.describe());
            let f = MapFrames::new(map, source, size, opts.perturb)?.read().context(what)?;
            atlases[m] = Some(Atlas::from_frames(&mut nav.model, &f).with_context(|| format!("building the atlas of map {} for {name}", map.name))?);
            frames[m] = Some(f);
        }
    }
    let observations = match (kind, folders.is_empty()) {
        (Kind::Lo, _) => "none (language only)".to_string(),
        (_, true) => "renderer".to_string(),
        (_, false) => folders.join(", "),
    };
    let perturb = if kind == Kind::Vg { opts.perturb.map(|p| p.label()) } else { None };
    if own_bar {
        bar.set_length(episodes.len() as u64);
        bar.set_message(format!("eval {name} {:?} beam {}", opts.split, opts.beam));
    }
    let mut results = Vec::with_capacity(episodes.len());
    let mut rounds = Vec::new();
    let mut blind = Blind;
    for ep in &episodes {
        let m = MAP_NAMES.iter().position(|n| *n == ep.map).unwrap();
        let map = &sail.maps[m];
        // The robot's live frames at the start pose; imagined poses from the atlas.
        let live = match &frames[m] {
            Some(f) => f.pose(ep.start).with_context(|| format!("episode {} ({}): live frames at {}", ep.id, ep.map, ep.start))?,
            None => Vec::new(),
        };
        let mut robot;
        let observer: &mut dyn Observer = match &mut atlases[m] {
            Some(a) => {
                robot = LiveWithAtlas { pose: ep.start, frames: &live, atlas: Some(a) };
                &mut robot
            }
            None => &mut blind,
        };
        nav.begin(&ep.text, ep.start).with_context(|| format!("episode {} ({})", ep.id, ep.map))?;
        while !nav.round(World::Known(map), observer)? {
            rounds.push(nav.stats().total);
        }
        rounds.push(nav.stats().total);
        let best = nav.beam.answer().clone();
        // The attention of the answer's own steps, recomputed along its actions.
        let attention = match opts.attention {
            true => Some(nav.force(&ep.text, ep.start, &best.actions, World::Known(map), observer)?.attention),
            false => None,
        };
        let r = EpisodeResult {
            id: ep.id.clone(),
            map: ep.map.to_string(),
            text: ep.text.clone(),
            start: ep.start,
            goal: ep.goal,
            gold: ep.actions.clone(),
            actions: best.actions.to_vec(),
            final_pose: best.pose,
            score: best.score as f64,
            finished: best.finished,
            success: success(best.pose, ep.goal),
            position_success: position_success(best.pose, ep.goal),
            attention,
        };
        results.push(r);
        bar.inc(1);
    }
    rounds.sort();
    let n = results.len().max(1) as f64;
    let clean = opts.frames.is_none() && opts.perturb.is_none();
    Ok(EvalReport {
        model: name,
        kind: format!("{kind:?}").to_lowercase(),
        heldout: heldout.to_string(),
        split: opts.split,
        beam: opts.beam,
        observations,
        perturb,
        episodes_run: results.len(),
        success: 100.0 * results.iter().filter(|r| r.success).count() as f64 / n,
        position_success: 100.0 * results.iter().filter(|r| r.position_success).count() as f64 / n,
        rounds: rounds.len(),
        round_p50_ms: percentile(&rounds, 0.5).as_secs_f64() * 1e3,
        round_p99_ms: percentile(&rounds, 0.99).as_secs_f64() * 1e3,
        wall_s: t_start.elapsed().as_secs_f64(),
        // export/ evaluated on the renderer's clean frames only.
        reference_success: if opts.limit.is_none() && (clean || kind == Kind::Lo) { reference_success(&opts.model, opts.split, opts.beam) } else { None },
        episodes: results,
    })
}

/// The six fold models `models/{lo,vg}-{grid,jelly,l}` on their test halves. With `frames`,
/// each vg model reads `frames/<its held-out map>` (one subfolder per map); `perturb` changes
/// every vg model's frames. Language-only models ignore both.
pub fn eval_all(sail: &Sail, models: &Path, beam: usize, progress: bool, frames: Option<&Path>, perturb: Option<Perturb>) -> Result<Vec<EvalReport>> {
    // Check the frames folders before running anything.
    if let Some(root) = frames {
        for map in MAP_NAMES {
            let d = root.join(map);
            ensure!(d.is_dir(), "--all --frames {} needs one subfolder per map (grid, jelly, l): {} is missing", root.display(), d.display());
        }
    }
    let mut out = Vec::new();
    for kind in ["lo", "vg"] {
        for map in MAP_NAMES {
            let dir = models.join(format!("{kind}-{map}"));
            if !dir.join("manifest.json").exists() {
                bail!("{} is missing: --all needs the six fold models (train them with export/)", dir.display());
            }
            let frames = frames.filter(|_| kind == "vg").map(|root| root.join(map));
            let opts = EvalOptions { model: dir, split: Split::Test, beam, heldout: None, limit: None, attention: false, progress, frames, perturb };
            out.push(eval_model(sail, &opts)?);
        }
    }
    Ok(out)
}

/// Table 1 of the paper beside ours.
pub fn table(reports: &[EvalReport]) -> String {
    let mut s = String::new();
    let k = reports.first().map_or(0, |r| r.beam);
    s.push_str(&format!("{:<20} {:>8} {:>8} {:>8} {:>8} {:>8}   {:>10}\n", format!("test success, K={k}"), "grid", "jelly", "l", "average", "paper", "pos. only"));
    for (kind, label, paper) in [("lo", "language only", PAPER_LANGUAGE_ONLY), ("vg", "visually grounded", PAPER_VISUALLY_GROUNDED)] {
        let rows: Vec<&EvalReport> = reports.iter().filter(|r| r.kind == kind).collect();
        let cell = |m: &str| rows.iter().find(|r| r.heldout == m).map(|r| r.success);
        let vals: Vec<f64> = MAP_NAMES.iter().filter_map(|m| cell(m)).collect();
        let avg = vals.iter().sum::<f64>() / vals.len().max(1) as f64;
        let pos = rows.iter().map(|r| r.position_success).sum::<f64>() / rows.len().max(1) as f64;
        let fmt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
        s.push_str(&format!(
            "{label:<20} {:>8} {:>8} {:>8} {:>8.2} {:>8.2}   {:>10.2}\n",
            fmt(cell("grid")),
            fmt(cell("jelly")),
            fmt(cell("l")),
            avg,
            paper,
            pos
        ));
        let refcell = |m: &str| rows.iter().find(|r| r.heldout == m).and_then(|r| r.reference_success);
        s.push_str(&format!("{:<20} {:>8} {:>8} {:>8}\n", "  export/ reported", fmt(refcell("grid")), fmt(refcell("jelly")), fmt(refcell("l"))));
    }
    let differ: Vec<String> = reports
        .iter()
        .filter_map(|r| r.reference_success.map(|x| (r, x)))
        .map(|(r, x)| format!("{} {}", r.model, ((r.success - x).abs() * r.episodes_run as f64 / 100.0).round()))
        .collect();
    s.push_str(&format!("episodes whose success differs from export/ (net, per model): {}\n", differ.join(", ")));
    if reports.iter().any(|r| r.perturb.is_some() || (r.kind == "vg" && r.observations != "renderer")) {
        s.push_str("language-only models ignore --frames and --perturb; export/ reported clean renderer frames only\n");
    }
    s
}

impl std::fmt::Display for EvalReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let r = self;
        let perturbed = r.perturb.as_ref().map_or(String::new(), |p| format!(", perturbed: {p}"));
        writeln!(f, "observations: {}{perturbed}", r.observations)?;
        writeln!(
            f,
            "{} on {} {:?} ({} episodes, beam {}): success {:.2} %, position only {:.2} %; round p50 {:.2} ms, p99 {:.2} ms; {:.1} s",
            r.model, r.heldout, r.split, r.episodes_run, r.beam, r.success, r.position_success, r.round_p50_ms, r.round_p99_ms, r.wall_s
        )?;
        if let Some(x) = r.reference_success {
            writeln!(f, "export/ reported {x:.2} % for the same split and beam width")?;
        }
        Ok(())
    }
}
