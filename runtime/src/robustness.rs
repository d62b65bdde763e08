//! `runtime robustness`: every visually grounded model under `models/` (each `vg-*` folder) on
//! its test half (or dev, to choose among models without looking at test), clean and under each
//! named camera change (`perturb::Perturbation`), with the drop from clean in points.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::dataset::split_episodes;
use crate::eval::{eval_model_with, EvalOptions, EvalReport};
use crate::model::{Kind, Manifest};
use crate::perturb::{Perturb, Perturbation};
use crate::sail::{check_map_name, Sail};
use crate::world::Split;

#[derive(Clone, Debug)]
pub struct RobustnessOptions {
    /// Folder holding the models (every `vg-*` subfolder is run).
    pub models: PathBuf,
    pub beam: usize,
    /// The held-out map's half: test (the reported figures) or dev (for choosing).
    pub split: Split,
    /// Seed of the `noise` change.
    pub seed: u64,
    /// Frames folder with one subfolder per map (`DIR/grid`, ...) instead of the renderer.
    pub frames: Option<PathBuf>,
    /// Only the first N episodes of the half per model (for tests; reported figures use all).
    pub limit: Option<usize>,
    pub progress: bool,
}

impl RobustnessOptions {
    pub fn new(models: PathBuf) -> RobustnessOptions {
        RobustnessOptions { models, beam: 10, split: Split::Test, seed: 0, frames: None, limit: None, progress: false }
    }
}

/// One model under one condition.
#[derive(Clone, Debug, Serialize)]
pub struct Condition {
    /// "clean" or the change's name.
    pub change: String,
    pub description: String,
    /// Percent, position and heading.
    pub success: f64,
    /// Percent, position only.
    pub position_success: f64,
    /// Clean success minus this one, in points (0 for clean).
    pub drop: f64,
    /// Episodes whose action sequence differs from the clean run's.
    pub actions_changed: usize,
    /// Episodes that succeed clean and fail here, and the reverse.
    pub lost: usize,
    pub gained: usize,
    /// Two-sided exact sign test of `lost` against `gained` (1 for clean): how often chance alone,
    /// each changed outcome a fair coin, splits them at least this unevenly.
    pub sign_p: f64,
    pub wall_s: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct ModelRobustness {
    pub model: String,
    pub folder: String,
    pub heldout: String,
    pub episodes: usize,
    /// Clean first, then `Perturbation::CHANGES` in order.
    pub conditions: Vec<Condition>,
}

#[derive(Clone, Debug, Serialize)]
pub struct RobustnessReport {
    pub split: Split,
    pub beam: usize,
    pub noise_seed: u64,
    /// "renderer" or the frames folder.
    pub observations: String,
    pub models: Vec<ModelRobustness>,
    /// `vg-*` folders without a manifest.json, not run.
    pub skipped: Vec<String>,
    /// Only the first N episodes of the half per model (a quick look).
    pub limit: Option<usize>,
    pub wall_s: f64,
}

/// Every `vg-*` folder under `models` with a manifest, sorted by name; folders without one are
/// returned second. A `vg-*` manifest of another kind is an error.
pub fn vg_models(models: &Path) -> Result<(Vec<PathBuf>, Vec<PathBuf>)> {
    let entries = std::fs::read_dir(models).with_context(|| format!("cannot read models folder {}", models.display()))?;
    let mut dirs: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.is_dir() && p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("vg-")))
        .collect();
    dirs.sort();
    let (with, without): (Vec<PathBuf>, Vec<PathBuf>) = dirs.into_iter().partition(|d| d.join("manifest.json").exists());
    for d in &with {
        let m = Manifest::load(d)?;
        if m.kind != Kind::Vg {
            bail!("{} is named vg-* but its manifest says kind {:?}", d.display(), m.kind);
        }
    }
    if with.is_empty() {
        bail!("no vg-* model folder with a manifest.json under {}", models.display());
    }
    Ok((with, without))
}

fn condition(change: String, description: String, r: &EvalReport, clean: Option<&EvalReport>, wall_s: f64) -> Condition {
    let (mut changed, mut lost, mut gained) = (0, 0, 0);
    if let Some(c) = clean {
        for (a, b) in c.episodes.iter().zip(&r.episodes) {
            changed += (a.actions != b.actions) as usize;
            lost += (a.success && !b.success) as usize;
            gained += (!a.success && b.success) as usize;
        }
    }
    Condition {
        change,
        description,
        success: r.success,
        position_success: r.position_success,
        drop: clean.map_or(0.0, |c| c.success - r.success),
        actions_changed: changed,
        lost,
        gained,
        sign_p: sign_test(lost, gained),
        wall_s,
    }
}

/// Two-sided exact sign test: P(|X − n/2| ≥ |a − n/2|) for X ~ Binomial(n = a + b, 1/2), twice
/// the lower tail P(X ≤ min(a, b)). The terms go in log space, so no half's size overflows f64.
pub fn sign_test(a: usize, b: usize) -> f64 {
    let n = a + b;
    // ln P(X = i), from ln P(X = 0) = −n ln 2 by the ratio (n − i) / (i + 1).
    let mut ln_p = -(n as f64) * std::f64::consts::LN_2;
    let mut tail = 0.0;
    for i in 0..=a.min(b) {
        tail += ln_p.exp();
        ln_p += ((n - i) as f64).ln() - ((i + 1) as f64).ln();
    }
    (2.0 * tail).min(1.0)
}

/// Runs every vg model clean and under each change, one progress bar over all runs.
pub fn robustness(sail: &Sail, o: &RobustnessOptions) -> Result<RobustnessReport> {
    let t0 = Instant::now();
    let (dirs, skipped) = vg_models(&o.models)?;
    if o.split == Split::Train {
        bail!("robustness runs a held-out half: --split dev or test");
    }
    // The bar's length: every model's half, six times.
    let mut total = 0;
    let mut heldouts = Vec::new();
    for d in &dirs {
        let m = Manifest::load(d)?;
        let h = m.heldout.as_deref().with_context(|| format!("{} names no held-out map", d.display()))?;
        let h = check_map_name(h)?;
        let n = split_episodes(sail, h, o.split)?.len();
        total += o.limit.map_or(n, |l| l.min(n));
        heldouts.push(h);
    }
    let runs = 1 + Perturbation::CHANGES.len();
    let bar = if o.progress { indicatif::ProgressBar::new((total * runs) as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(indicatif::ProgressStyle::with_template("{msg:<28} [{bar:40}] {pos}/{len} ({elapsed_precise}, eta {eta})").unwrap());
    let mut models = Vec::new();
    for (d, heldout) in dirs.iter().zip(heldouts) {
        let frames = match &o.frames {
            Some(root) => {
                let f = root.join(heldout);
                if !f.is_dir() {
                    bail!("--frames {} needs one subfolder per map: {} (for {}) is missing", root.display(), f.display(), d.display());
                }
                Some(f)
            }
            None => None,
        };
        let name = d.file_name().unwrap().to_string_lossy().to_string();
        let mut opts = EvalOptions::new(d.clone());
        opts.beam = o.beam;
        opts.split = o.split;
        opts.limit = o.limit;
        opts.frames = frames;
        bar.set_message(format!("{name} clean"));
        let t = Instant::now();
        let clean = eval_model_with(sail, &opts, &bar, false)?;
        let mut conditions = vec![condition("clean".into(), "unchanged frames".into(), &clean, None, t.elapsed().as_secs_f64())];
        for kind in Perturbation::CHANGES {
            bar.set_message(format!("{name} {kind}"));
            opts.perturb = Some(Perturb::new(kind, o.seed));
            let t = Instant::now();
            let r = eval_model_with(sail, &opts, &bar, false).with_context(|| format!("{name} under {kind}"))?;
            conditions.push(condition(kind.name().into(), kind.describe().into(), &r, Some(&clean), t.elapsed().as_secs_f64()));
        }
        models.push(ModelRobustness { model: clean.model.clone(), folder: d.display().to_string(), heldout: clean.heldout.clone(), episodes: clean.episodes_run, conditions });
    }
    bar.finish_and_clear();
    Ok(RobustnessReport {
        split: o.split,
        beam: o.beam,
        noise_seed: o.seed,
        observations: o.frames.as_ref().map_or("renderer".to_string(), |f| f.display().to_string()),
        models,
        skipped: skipped.iter().map(|d| d.display().to_string()).collect(),
        limit: o.limit,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// Model × change: success in %, and under each change the drop from clean in points.
pub fn table(r: &RobustnessReport) -> String {
    let mut s = String::new();
    let names: Vec<&str> = std::iter::once("clean").chain(Perturbation::CHANGES.iter().map(|p| p.name())).collect();
    s.push_str(&format!("{} success %, beam {} ({}; noise seed {}); in parentheses the change from clean in points (negative: a drop)\n", split_name(r.split), r.beam, r.observations, r.noise_seed));
    s.push_str(&format!("{:<12} {:>5} {:>6}", "model", "held", "n"));
    for n in &names {
        s.push_str(&format!(" {n:>15}"));
    }
    s.push('\n');
    let cell = |c: &Condition| if c.change == "clean" { format!("{:.2}", c.success) } else { format!("{:.2} ({:+.2})", c.success, -c.drop) };
    for m in &r.models {
        s.push_str(&format!("{:<12} {:>5} {:>6}", m.model, m.heldout, m.episodes));
        for c in &m.conditions {
            s.push_str(&format!(" {:>15}", cell(c)));
        }
        s.push('\n');
    }
    if r.models.len() > 1 {
        s.push_str(&format!("{:<12} {:>5} {:>6}", "average", "", ""));
        for (k, _) in names.iter().enumerate() {
            let avg = |f: fn(&Condition) -> f64| r.models.iter().map(|m| f(&m.conditions[k])).sum::<f64>() / r.models.len() as f64;
            let (succ, drop) = (avg(|c| c.success), avg(|c| c.drop));
            s.push_str(&format!(" {:>15}", if k == 0 { format!("{succ:.2}") } else { format!("{succ:.2} ({:+.2})", -drop) }));
        }
        s.push('\n');
    }
    s.push_str("episodes whose actions change from clean (lost / gained successes, two-sided sign test p):\n");
    for m in &r.models {
        let parts: Vec<String> = m.conditions[1..].iter().map(|c| format!("{} {} ({}/{}, p {:.3})", c.change, c.actions_changed, c.lost, c.gained, c.sign_p)).collect();
        s.push_str(&format!("  {:<10} {}\n", m.model, parts.join(", ")));
    }
    for d in &r.skipped {
        s.push_str(&format!("skipped {d}: no manifest.json\n"));
    }
    s
}

impl std::fmt::Display for RobustnessReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&table(self))?;
        if let Some(n) = self.limit {
            writeln!(f, "(--limit {n}: first episodes only)")?;
        }
        writeln!(f, "{:.1} s", self.wall_s)
    }
}

fn split_name(s: Split) -> &'static str {
    match s {
        Split::Train => "train",
        Split::Dev => "dev",
        Split::Test => "test",
    }
}

#[cfg(test)]
mod tests {
    use super::sign_test;

    /// The same tail by exact integer binomials (n ≤ 120 fits u128).
    fn exact(a: usize, b: usize) -> f64 {
        let n = a + b;
        let k = a.max(b);
        let choose = |n: u128, r: u128| (0..r).fold(1u128, |c, i| c * (n - i) / (i + 1));
        let tail: u128 = (k..=n).map(|i| choose(n as u128, i as u128)).sum();
        (2.0 * tail as f64 / 2f64.powi(n as i32)).min(1.0)
    }

    #[test]
    fn the_sign_test_gives_the_binomial_tails() {
        assert_eq!(sign_test(0, 0), 1.0, "nothing changed: no evidence");
        assert_eq!(sign_test(1, 0), 1.0);
        assert_eq!(sign_test(3, 3), 1.0);
        assert!((sign_test(10, 0) - 2.0 / 1024.0).abs() < 1e-15, "ten of ten one way: 2 / 2^10");
        assert!((sign_test(10, 4) - 2.0 * 1471.0 / 16384.0).abs() < 1e-12, "C(14, 10..14) = 1471");
        for a in 0..40 {
            for b in 0..40 {
                assert_eq!(sign_test(a, b), sign_test(b, a));
                assert!((sign_test(a, b) - exact(a, b)).abs() < 1e-12, "{a}/{b}");
            }
        }
        // A whole half's worth: still a probability, and the lopsided tail is 2^(1 − n).
        assert_eq!(sign_test(400, 400), 1.0);
        let p = sign_test(600, 0);
        assert!(p > 0.0 && (p.log2() - (1.0 - 600.0)).abs() < 1e-6, "{p}");
    }
}
