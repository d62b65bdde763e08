//! `runtime eval`: the paper's protocol over a split, with the offline beam (every hypothesis
//! observes its own pose through the world model), and the Table 1 layout over the six models.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::atlas::Atlas;
use crate::beam::World;
use crate::dataset::gold;
use crate::model::{Kind, Model};
use crate::navigator::Navigator;
use crate::observe::{Observation, Observer};
use crate::sail::{check_map_name, Sail, MAP_NAMES};
use crate::world::{position_success, split_of, success, Action, Episode, Pose, Split};

/// The paper's Table 1 (success, position and heading, averaged over the three folds).
pub const PAPER_LANGUAGE_ONLY: f64 = 60.50;
pub const PAPER_VISUALLY_GROUNDED: f64 = 65.45;

/// Observer for language-only models, which never look.
pub struct Blind;

impl Observer for Blind {
    fn observe(&mut self, pose: Pose) -> Result<Observation<'_>> {
        bail!("a language-only model asked for an observation at {pose}")
    }
}

#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub model: PathBuf,
    pub split: Split,
    pub beam: usize,
    /// Fold override (default: the manifest's `heldout`).
    pub heldout: Option<String>,
    /// Evaluate only the first N episodes of the split.
    pub limit: Option<usize>,
    pub draw: Option<PathBuf>,
    pub progress: bool,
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
}

#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub model: String,
    pub kind: String,
    pub heldout: String,
    pub split: Split,
    pub beam: usize,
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

/// Episodes of one split of the fold that holds out `heldout`, in file order.
pub fn split_episodes(sail: &Sail, heldout: &str, split: Split) -> Result<Vec<Episode>> {
    let g = gold(sail);
    if let Some(f) = g.failures.first() {
        bail!("a gold path does not replay: {f}");
    }
    let mut out = Vec::new();
    for (m, name) in MAP_NAMES.iter().enumerate() {
        let n = sail.instructions[m].len();
        for (i, ep) in g.episodes[m].iter().enumerate() {
            if split_of(heldout, name, i, n) == split {
                out.push(ep.clone());
            }
        }
    }
    Ok(out)
}

fn percentile(sorted: &[Duration], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i].as_secs_f64() * 1e3
}

pub fn eval_model(sail: &Sail, opts: &EvalOptions) -> Result<EvalReport> {
    let t_start = Instant::now();
    let model = Model::load(&opts.model, opts.beam)?;
    let heldout = match (&opts.heldout, &model.manifest.heldout) {
        (Some(h), _) | (None, Some(h)) => check_map_name(h)?,
        (None, None) => bail!("{} names no held-out map; pass --heldout MAP", opts.model.display()),
    };
    let mut episodes = split_episodes(sail, heldout, opts.split)?;
    if let Some(n) = opts.limit {
        episodes.truncate(n);
    }
    let kind = model.kind();
    let name = model.manifest.name.clone();
    let mut nav = Navigator::new(model)?;
    // One atlas per map the split touches, built from the renderer's frames.
    let mut atlases: Vec<Option<Atlas>> = MAP_NAMES.iter().map(|_| None).collect();
    if kind == Kind::Vg {
        for (m, map) in sail.maps.iter().enumerate() {
            if episodes.iter().any(|e| e.map == map.name) {
                atlases[m] = Some(Atlas::build(&mut nav.model, map)?);
            }
        }
    }
    if let Some(dir) = &opts.draw {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let bar = if opts.progress { indicatif::ProgressBar::new(episodes.len() as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({eta})").unwrap());
    bar.set_message(format!("eval {name} {:?} beam {}", opts.split, opts.beam));
    let mut results = Vec::with_capacity(episodes.len());
    let mut rounds = Vec::new();
    let mut blind = Blind;
    for ep in &episodes {
        let m = MAP_NAMES.iter().position(|n| *n == ep.map).unwrap();
        let map = &sail.maps[m];
        let observer: &mut dyn Observer = match &mut atlases[m] {
            Some(a) => a,
            None => &mut blind,
        };
        nav.begin(&ep.text, ep.start).with_context(|| format!("episode {} ({})", ep.id, ep.map))?;
        while !nav.round(World::Known(map), observer)? {
            rounds.push(nav.stats().total);
        }
        rounds.push(nav.stats().total);
        let best = nav.beam.answer().clone();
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
        };
        if let Some(dir) = &opts.draw {
            crate::report::draw_episode(dir, &mut nav, map, observer, &r)?;
        }
        results.push(r);
        bar.inc(1);
    }
    bar.finish_and_clear();
    rounds.sort();
    let n = results.len().max(1) as f64;
    Ok(EvalReport {
        model: name,
        kind: format!("{kind:?}").to_lowercase(),
        heldout: heldout.to_string(),
        split: opts.split,
        beam: opts.beam,
        episodes_run: results.len(),
        success: 100.0 * results.iter().filter(|r| r.success).count() as f64 / n,
        position_success: 100.0 * results.iter().filter(|r| r.position_success).count() as f64 / n,
        rounds: rounds.len(),
        round_p50_ms: percentile(&rounds, 0.5),
        round_p99_ms: percentile(&rounds, 0.99),
        wall_s: t_start.elapsed().as_secs_f64(),
        reference_success: if opts.limit.is_none() { reference_success(&opts.model, opts.split, opts.beam) } else { None },
        episodes: results,
    })
}

/// The six fold models `models/{lo,vg}-{grid,jelly,l}` on their test halves.
pub fn eval_all(sail: &Sail, models: &Path, beam: usize, progress: bool) -> Result<Vec<EvalReport>> {
    let mut out = Vec::new();
    for kind in ["lo", "vg"] {
        for map in MAP_NAMES {
            let dir = models.join(format!("{kind}-{map}"));
            if !dir.join("manifest.json").exists() {
                bail!("{} is missing: --all needs the six fold models (train them with export/)", dir.display());
            }
            let opts = EvalOptions { model: dir, split: Split::Test, beam, heldout: None, limit: None, draw: None, progress };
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
    s
}
