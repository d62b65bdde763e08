//! Paragraphs (issue 11): a whole route description, run sentence by sentence.
//!
//! **The splitter** (the same rule is `export/paragraphs.py: split_sentences`):
//! 1. a sentence ends at every `.`, `!` or `?`; the pieces are trimmed;
//! 2. a piece with no word (the tokenizer's words: runs of ASCII letters and digits) is dropped,
//!    so `". ."` or a trailing `.` make no sentence;
//! 3. a piece that is only a position label is dropped: its words are `this|that is N` or
//!    `this|that is position|postion|pos|p N`, N a digit 1–9 or a number word one–nine. SAIL's
//!    annotators closed most paragraphs with such a label ("This is Position 4."); it says
//!    nothing about where to go, and SAIL's own segmentation (the `P-k` sentences) leaves it out.
//!
//! **Paragraph episodes**: the paragraphs of a map (`Paragraph.<map>.json`) in file order, split
//! into dev (first half) and test (second half) like the sentences. The robot starts at the
//! paragraph path's first pose; each sentence starts where the robot ended; success = the final
//! pose equals the paragraph path's last pose (also position only).
//!
//! **Two segmentations**: `gold` runs SAIL's `P-k` single sentences in the order of k; `split`
//! runs the splitter on the paragraph text (what a robot gets). Missing sentences: SAIL has no
//! `P-k` for some k of some paragraphs (and none at all for 4). The gold segmentation runs the
//! sentences that exist, in order, and a paragraph with none is run as zero sentences (the robot
//! stays at the start, which fails unless the goal is the start); every paragraph is counted in
//! both segmentations, and the report counts those with gaps or no sentences.
//!
//! Each sentence runs with the receding-horizon beam exactly as the daemon does
//! (`Navigator::step`: plan from the robot's committed state, commit the first action), up to the
//! model's max steps. A sentence that ends by max steps (no STOP) ends the paragraph there.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use serde::Serialize;

use crate::atlas::{Atlas, LiveWithAtlas};
use crate::beam::World;
use crate::model::Kind;
use crate::navigator::Navigator;
use crate::observe::{Blind, FrameSource, MapFrameSet, MapFrames, Observer};
use crate::pose::Pose;
use crate::run::Run;
use crate::sail::{load_paragraphs, Instruction, Sail, MAP_NAMES};
use crate::tokenizer::words;
use crate::world::{position_success, split_of, success, Action, Split};

/// Published multi-sentence (paragraph) success on SAIL, percent: Artzi & Zettlemoyer (2013)
/// and Mei et al. (2016) report results in this range.
pub const PUBLISHED: (f64, f64) = (26.0, 35.0);

const NUMBERS: [&str; 18] = ["1", "2", "3", "4", "5", "6", "7", "8", "9", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine"];

/// Whether a sentence is only a position label (rule 3 of the splitter).
pub fn is_position_label(sentence: &str) -> bool {
    let mut w = [""; 5];
    let mut n = 0;
    for word in words(sentence) {
        if n == w.len() {
            return false;
        }
        w[n] = word;
        n += 1;
    }
    let is = |a: &str, b: &str| a.eq_ignore_ascii_case(b);
    let number = |s: &str| NUMBERS.iter().any(|x| is(s, x));
    let head = n >= 3 && (is(w[0], "this") || is(w[0], "that")) && is(w[1], "is") && number(w[n - 1]);
    match n {
        3 => head,
        4 => head && ["position", "postion", "pos", "p"].iter().any(|x| is(w[2], x)),
        _ => false,
    }
}

/// The sentences of `text` by the splitter's rule, as trimmed slices of `text`. Allocates
/// nothing (the daemon splits in its fixed-memory loop).
pub fn sentences(text: &str) -> impl Iterator<Item = &str> + Clone {
    text.split(['.', '!', '?']).map(str::trim).filter(|s| words(s).next().is_some() && !is_position_label(s))
}

/// `sentences` collected.
pub fn split(text: &str) -> Vec<String> {
    sentences(text).map(str::to_string).collect()
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Segmentation {
    /// SAIL's `P-k` single sentences.
    Gold,
    /// The splitter on the paragraph text.
    Split,
}

impl Segmentation {
    pub const ALL: [Segmentation; 2] = [Segmentation::Gold, Segmentation::Split];
    pub fn name(self) -> &'static str {
        match self {
            Segmentation::Gold => "gold",
            Segmentation::Split => "split",
        }
    }
}

/// One paragraph with both segmentations.
#[derive(Clone, Debug, Serialize)]
pub struct Paragraph {
    pub id: String,
    pub map: &'static str,
    pub text: String,
    pub start: Pose,
    pub goal: Pose,
    /// SAIL's `P-k` sentences that exist, in the order of k (k, text).
    pub gold: Vec<(u32, String)>,
    /// The splitter's sentences.
    pub split: Vec<String>,
    /// Some k below the largest one has no `P-k` (or there is no `P-k` at all).
    pub gold_gaps: bool,
}

impl Paragraph {
    pub fn sentences(&self, seg: Segmentation) -> Vec<&str> {
        match seg {
            Segmentation::Gold => self.gold.iter().map(|(_, s)| s.as_str()).collect(),
            Segmentation::Split => self.split.iter().map(String::as_str).collect(),
        }
    }

    /// Whether the splitter gives SAIL's segmentation: the same number of sentences, each with
    /// the same words (lower-cased; punctuation differs between the files).
    pub fn split_matches_gold(&self) -> bool {
        let toks = |s: &str| crate::tokenizer::tokenize(s);
        self.gold.len() == self.split.len() && self.gold.iter().zip(&self.split).all(|((_, g), s)| toks(g) == toks(s))
    }
}

/// The paragraphs of `map` with their gold sentences (from `singles`, the map's single-sentence
/// instructions) and the splitter's.
pub fn paragraphs_of(paragraphs: &[Instruction], singles: &[Instruction]) -> Vec<Paragraph> {
    paragraphs
        .iter()
        .map(|p| {
            let prefix = format!("{}-", p.id);
            let mut gold: Vec<(u32, String)> =
                singles.iter().filter_map(|s| s.id.strip_prefix(&prefix).and_then(|k| k.parse().ok()).map(|k| (k, s.text.clone()))).collect();
            gold.sort_by_key(|(k, _)| *k);
            let gold_gaps = gold.is_empty() || gold.iter().enumerate().any(|(i, (k, _))| *k != i as u32 + 1);
            Paragraph {
                id: p.id.clone(),
                map: p.map,
                text: p.text.clone(),
                start: p.path[0],
                goal: *p.path.last().unwrap(),
                split: split(&p.text),
                gold,
                gold_gaps,
            }
        })
        .collect()
}

/// Every map's paragraphs, in `MAP_NAMES` order.
pub fn load_all(sail: &Sail) -> Result<Vec<Vec<Paragraph>>> {
    let mut out = Vec::new();
    for (m, name) in MAP_NAMES.iter().enumerate() {
        let ps = load_paragraphs(&sail.dir, name)?;
        out.push(paragraphs_of(&ps, &sail.instructions[m]));
    }
    Ok(out)
}

/// How the splitter compares with SAIL's segmentation, over the paragraphs whose `P-k` are
/// complete (1..n without gaps), per map and in all.
#[derive(Clone, Debug, Serialize)]
pub struct SplitterReport {
    pub per_map: Vec<(String, usize, usize)>,
    pub exact: usize,
    pub complete: usize,
    pub paragraphs: usize,
    pub with_gaps: usize,
    pub share: f64,
}

impl std::fmt::Display for SplitterReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for (m, e, c) in &self.per_map {
            writeln!(f, "{m}: {e} of {c} paragraphs split exactly as SAIL did")?;
        }
        writeln!(
            f,
            "all: {} of {} ({:.2} %); {} of {} paragraphs have gaps in their P-k sentences and are not compared",
            self.exact, self.complete, self.share, self.with_gaps, self.paragraphs
        )
    }
}

pub fn splitter_report(all: &[Vec<Paragraph>]) -> SplitterReport {
    let mut per_map = Vec::new();
    let (mut exact, mut complete, mut n, mut gaps) = (0, 0, 0, 0);
    for (m, ps) in all.iter().enumerate() {
        let c: Vec<&Paragraph> = ps.iter().filter(|p| !p.gold_gaps).collect();
        let e = c.iter().filter(|p| p.split_matches_gold()).count();
        per_map.push((MAP_NAMES[m].to_string(), e, c.len()));
        exact += e;
        complete += c.len();
        n += ps.len();
        gaps += ps.len() - c.len();
    }
    SplitterReport { per_map, exact, complete, paragraphs: n, with_gaps: gaps, share: 100.0 * exact as f64 / complete.max(1) as f64 }
}

/// How a paragraph's run ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum End {
    /// Every sentence ended with STOP (or there was none to run).
    Stop,
    /// A sentence reached max steps without STOP; the sentences after it were not run.
    MaxSteps,
    /// A sentence the model cannot read (over its max tokens); the paragraph ends before it.
    Unreadable,
}

#[derive(Clone, Debug, Serialize)]
pub struct ParagraphResult {
    pub id: String,
    pub map: String,
    pub start: Pose,
    pub goal: Pose,
    pub sentences: Vec<String>,
    /// The committed actions of each sentence that ran.
    pub actions: Vec<Vec<Action>>,
    pub final_pose: Pose,
    pub end: End,
    /// 1-based index of the sentence that ended the paragraph early (max steps, unreadable).
    pub ended_at: Option<usize>,
    pub success: bool,
    pub position_success: bool,
}

/// Runs `sentences` one after the other from `start` with the receding-horizon beam, each from
/// where the last ended. `frames`: the map's frames for the live views (vg), else blind.
pub fn run_paragraph(
    nav: &mut Navigator,
    world: World,
    frames: Option<&MapFrameSet>,
    mut atlas: Option<&mut Atlas>,
    start: Pose,
    sentences: &[&str],
) -> Result<(Vec<Vec<Action>>, Pose, End, Option<usize>)> {
    let mut pose = start;
    let mut out = Vec::new();
    for (k, s) in sentences.iter().enumerate() {
        if let Err(e) = nav.begin(s, pose) {
            if e.downcast_ref::<crate::tokenizer::TokenError>().is_some() {
                return Ok((out, pose, End::Unreadable, Some(k + 1)));
            }
            return Err(e);
        }
        let mut acts = Vec::new();
        while !nav.stopped() {
            let p = nav.pose();
            let a = match frames {
                Some(f) => {
                    let live = f.pose(p)?;
                    let mut obs = LiveWithAtlas { pose: p, frames: &live, atlas: atlas.as_deref_mut() };
                    nav.step(world, &mut obs)?
                }
                None => nav.step(world, &mut Blind as &mut dyn Observer)?,
            };
            acts.push(a);
        }
        pose = nav.pose();
        let stopped = acts.last() == Some(&Action::Stop);
        out.push(acts);
        if !stopped {
            return Ok((out, pose, End::MaxSteps, Some(k + 1)));
        }
    }
    Ok((out, pose, End::Stop, None))
}

#[derive(Clone, Debug, Serialize)]
pub struct ParagraphReport {
    pub model: String,
    pub kind: String,
    pub heldout: String,
    pub split: Split,
    pub beam: usize,
    pub segmentation: Segmentation,
    pub paragraphs_run: usize,
    /// Percent, position and heading.
    pub success: f64,
    /// Percent, position only.
    pub position_success: f64,
    /// Paragraphs whose gold `P-k` have gaps (or are missing); counted in both segmentations.
    pub gold_gaps: usize,
    /// Paragraphs that ended early at max steps / at a sentence the model cannot read.
    pub max_steps: usize,
    pub unreadable: usize,
    pub sentences_run: usize,
    pub wall_s: f64,
    pub paragraphs: Vec<ParagraphResult>,
}

#[derive(Clone, Debug)]
pub struct ParagraphOptions {
    pub model: PathBuf,
    pub split: Split,
    pub beam: usize,
    pub heldout: Option<String>,
    pub limit: Option<usize>,
}

/// The paragraphs of one half of the held-out map (`split` = dev or test).
pub fn split_paragraphs(sail: &Sail, heldout: &str, split: Split) -> Result<Vec<Paragraph>> {
    ensure!(split != Split::Train, "paragraph evaluation runs on the held-out map's dev or test half, not train");
    let m = MAP_NAMES.iter().position(|n| *n == heldout).unwrap();
    let ps = paragraphs_of(&load_paragraphs(&sail.dir, heldout)?, &sail.instructions[m]);
    let n = ps.len();
    Ok(ps.into_iter().enumerate().filter(|(i, _)| split_of(heldout, heldout, *i, n) == split).map(|(_, p)| p).collect())
}

/// One model on one half, both segmentations (one model load and atlas for both).
pub fn eval_paragraphs(sail: &Sail, opts: &ParagraphOptions) -> Result<Vec<ParagraphReport>> {
    let Run { model, heldout, episodes: paragraphs } =
        Run::resolve(&opts.model, opts.beam, opts.heldout.as_deref(), opts.split, opts.limit, |h, split| split_paragraphs(sail, h, split))?;
    let kind = model.kind();
    let name = model.manifest.name.clone();
    let map = sail.map(heldout)?;
    let mut nav = Navigator::new(model)?;
    // vg: the renderer's frames of the map; the atlas is built from the same bytes, so live and
    // imagined views of a pose agree (as in `eval`).
    let (frames, mut atlas) = if kind == Kind::Vg {
        let size = nav.model.image().context("a visually grounded model has an image spec")?.width;
        let f = MapFrames::new(map, FrameSource::Renderer, size, None)?.read().with_context(|| format!("frames of map {}", map.name))?;
        let a = Atlas::from_frames(&mut nav.model, &f).with_context(|| format!("building the atlas of map {} for {name}", map.name))?;
        (Some(f), Some(a))
    } else {
        (None, None)
    };
    let mut out = Vec::new();
    for seg in Segmentation::ALL {
        let t0 = Instant::now();
        let mut results = Vec::with_capacity(paragraphs.len());
        for p in &paragraphs {
            let sents = p.sentences(seg);
            let (actions, final_pose, end, ended_at) = run_paragraph(&mut nav, World::Known(map), frames.as_ref(), atlas.as_mut(), p.start, &sents)
                .with_context(|| format!("paragraph {} ({}), {} segmentation", p.id, p.map, seg.name()))?;
            results.push(ParagraphResult {
                id: p.id.clone(),
                map: p.map.to_string(),
                start: p.start,
                goal: p.goal,
                sentences: sents.iter().map(|s| s.to_string()).collect(),
                actions,
                final_pose,
                end,
                ended_at,
                success: success(final_pose, p.goal),
                position_success: position_success(final_pose, p.goal),
            });
        }
        let n = results.len().max(1) as f64;
        out.push(ParagraphReport {
            model: name.clone(),
            kind: format!("{kind:?}").to_lowercase(),
            heldout: heldout.to_string(),
            split: opts.split,
            beam: opts.beam,
            segmentation: seg,
            paragraphs_run: results.len(),
            success: 100.0 * results.iter().filter(|r| r.success).count() as f64 / n,
            position_success: 100.0 * results.iter().filter(|r| r.position_success).count() as f64 / n,
            gold_gaps: paragraphs.iter().filter(|p| p.gold_gaps).count(),
            max_steps: results.iter().filter(|r| r.end == End::MaxSteps).count(),
            unreadable: results.iter().filter(|r| r.end == End::Unreadable).count(),
            sentences_run: results.iter().map(|r| r.actions.len()).sum(),
            wall_s: t0.elapsed().as_secs_f64(),
            paragraphs: results,
        });
    }
    Ok(out)
}

/// The six fold models `models/{lo,vg}-{grid,jelly,l}`, both segmentations, on `split`.
pub fn eval_paragraphs_all(sail: &Sail, models: &Path, split: Split, beam: usize) -> Result<Vec<ParagraphReport>> {
    let mut out = Vec::new();
    for kind in ["lo", "vg"] {
        for map in MAP_NAMES {
            let dir = models.join(format!("{kind}-{map}"));
            if !dir.join("manifest.json").exists() {
                bail!("{} is missing: --all needs the six fold models (train them with export/)", dir.display());
            }
            let opts = ParagraphOptions { model: dir, split, beam, heldout: None, limit: None };
            out.extend(eval_paragraphs(sail, &opts)?);
        }
    }
    Ok(out)
}

/// Success per model kind × segmentation, per held-out map, beside the published range.
pub fn table(reports: &[ParagraphReport]) -> String {
    let mut s = String::new();
    let (k, split) = reports.first().map_or((0, Split::Test), |r| (r.beam, r.split));
    let half = format!("{split:?}").to_lowercase();
    s.push_str(&format!(
        "{:<34} {:>8} {:>8} {:>8} {:>8}   {:>10}   {}\n",
        format!("paragraphs, {half} half, K={k}"),
        "grid",
        "jelly",
        "l",
        "average",
        "pos. only",
        "published"
    ));
    for (kind, label) in [("lo", "language only"), ("vg", "visually grounded")] {
        for seg in Segmentation::ALL {
            let rows: Vec<&ParagraphReport> = reports.iter().filter(|r| r.kind == kind && r.segmentation == seg).collect();
            if rows.is_empty() {
                continue;
            }
            let cell = |m: &str| rows.iter().find(|r| r.heldout == m).map_or("-".to_string(), |r| format!("{:.2}", r.success));
            let avg = rows.iter().map(|r| r.success).sum::<f64>() / rows.len() as f64;
            let pos = rows.iter().map(|r| r.position_success).sum::<f64>() / rows.len() as f64;
            let what = match seg {
                Segmentation::Gold => "gold P-k",
                Segmentation::Split => "splitter",
            };
            s.push_str(&format!(
                "{:<34} {:>8} {:>8} {:>8} {:>8.2}   {:>10.2}   {}-{} %\n",
                format!("{label}, {what}"),
                cell("grid"),
                cell("jelly"),
                cell("l"),
                avg,
                pos,
                PUBLISHED.0,
                PUBLISHED.1
            ));
        }
    }
    let mut seen = Vec::new();
    let n: Vec<String> = reports.iter().filter(|r| r.segmentation == Segmentation::Gold && !seen.contains(&r.heldout) && {
        seen.push(r.heldout.clone());
        true
    }).map(|r| format!("{} {} ({} with gaps in P-k)", r.heldout, r.paragraphs_run, r.gold_gaps)).collect();
    s.push_str(&format!("paragraphs: {}\n", n.join(", ")));
    let early: Vec<String> = reports.iter().filter(|r| r.max_steps + r.unreadable > 0).map(|r| format!("{} {}: {} max steps, {} unreadable", r.model, r.segmentation.name(), r.max_steps, r.unreadable)).collect();
    if !early.is_empty() {
        s.push_str(&format!("ended early: {}\n", early.join("; ")));
    }
    s
}
