//! `runtime bench --latency`: real episodes (the test half of the model's held-out map), step
//! by step as on the robot — live frames at the robot's pose, the atlas for imagined poses when
//! the beam is wider than one — with per-stage latency percentiles, steps per second, heap
//! allocations per step and peak RSS. `export/bench.py` prints the same fields for onnxruntime
//! and PyTorch; the JSON schema (`SCHEMA`) is shared.
//!
//! Stages of one step: frame receive (the four views into the buffer the navigator reads),
//! preprocessing (u8 → normalised f32, and the comparison with the last run's views),
//! backbone, head, decoder (the tract calls), decoder + beam (everything of the step that is not
//! frames, preprocessing, backbone or head: decoder calls, atlas look-ups, beam bookkeeping),
//! total.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::atlas::{Atlas, LiveWithAtlas};
use crate::beam::World;
use crate::eval::split_episodes;
use crate::model::{Kind, Model};
use crate::navigator::Navigator;
use crate::pose::{Heading, Pose};
use crate::sail::{check_map_name, Sail};
use crate::world::Split;

pub const SCHEMA: &str = "sailnav-bench/1";

#[derive(Clone, Debug)]
pub struct BenchOptions {
    /// Model folder (default: models/vg-jelly, else the first models/vg-*).
    pub model: Option<PathBuf>,
    pub models_dir: PathBuf,
    /// Beam width (default: the manifest's).
    pub beam: Option<usize>,
    pub steps: usize,
    pub warmup: usize,
    /// Fold override (default: the manifest's `heldout`; jelly for models without one).
    pub heldout: Option<String>,
    /// Threads tract's matrix products may use.
    pub threads: usize,
    /// Reuse backbone features when the four views are the last run's (turns in place).
    pub view_reuse: bool,
    /// Time preprocessing + backbone alone on frame sets of distinct poses.
    pub backbone_only: bool,
    pub ipc: bool,
}

impl BenchOptions {
    pub fn new() -> BenchOptions {
        BenchOptions {
            model: None,
            models_dir: PathBuf::from("models"),
            beam: None,
            steps: 300,
            warmup: 20,
            heldout: None,
            // One thread: on an idle machine the compact model's products are too small to
            // gain from a second core (2.98 vs 3.99 ms per step); ResNet-sized backbones do gain.
            threads: 1,
            view_reuse: true,
            backbone_only: false,
            ipc: false,
        }
    }
}

impl Default for BenchOptions {
    fn default() -> Self {
        Self::new()
    }
}

/// The cores this process may run on (reported; the bench runs on one thread unless told).
fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Percentiles of one stage, milliseconds.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Stage {
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub mean_ms: f64,
}

impl Stage {
    pub fn of(samples: &[Duration]) -> Stage {
        let mut ms: Vec<f64> = samples.iter().map(|d| d.as_secs_f64() * 1e3).collect();
        ms.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let q = |q: f64| if ms.is_empty() { 0.0 } else { ms[((ms.len() - 1) as f64 * q).round() as usize] };
        Stage { p50_ms: q(0.5), p90_ms: q(0.9), p99_ms: q(0.99), max_ms: q(1.0), mean_ms: ms.iter().sum::<f64>() / ms.len().max(1) as f64 }
    }
}

/// Stage names in report order (same keys in export/bench.py).
pub const STAGES: [&str; 7] = ["frame_receive", "preprocess", "backbone", "head", "decoder", "decoder_beam", "total"];

#[derive(Clone, Debug, Default, Serialize)]
pub struct Stages {
    pub frame_receive: Stage,
    pub preprocess: Stage,
    pub backbone: Stage,
    pub head: Stage,
    pub decoder: Stage,
    pub decoder_beam: Stage,
    pub total: Stage,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct Allocations {
    /// Whether a counting allocator was installed (`probe::install`); else all zeros.
    pub counted: bool,
    pub per_step_mean: f64,
    pub per_step_min: u64,
    pub per_step_max: u64,
    pub bytes_per_step_mean: f64,
    /// Of which inside tract's calls.
    pub tract_per_step_mean: f64,
    /// The runtime's own code (everything outside tract): the most in any measured step.
    pub own_per_step_max: u64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Machine {
    pub cpu: String,
    pub cores: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub schema: &'static str,
    pub engine: String,
    pub threads: usize,
    pub model: String,
    pub model_dir: String,
    pub backbone: String,
    pub backbone_weights: String,
    pub image: [usize; 2],
    /// "step" (the robot's loop) or "backbone-only".
    pub mode: String,
    pub observation: String,
    pub beam: usize,
    pub heldout: String,
    pub split: String,
    pub episodes: usize,
    pub warmup_steps: usize,
    pub steps: usize,
    pub stages: Stages,
    pub steps_per_s: f64,
    pub rounds_per_step: f64,
    /// Rows the head and the decoder computed per step (the head's are distinct unseen poses).
    pub head_rows_per_step: f64,
    pub decoder_rows_per_step: f64,
    pub backbone_runs_per_step: f64,
    pub backbone_reused_per_step: f64,
    pub view_reuse: bool,
    pub allocations: Allocations,
    pub peak_rss_mib: f64,
    pub machine: Machine,
    /// The committed action sequence of every episode run (names), to compare engines.
    pub actions: Vec<Vec<&'static str>>,
}

/// The model to bench when none is named: models/vg-jelly, else the first vg model.
pub fn default_model(models: &Path) -> Result<PathBuf> {
    let jelly = models.join("vg-jelly");
    if jelly.join("manifest.json").exists() {
        return Ok(jelly);
    }
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(models)
        .with_context(|| format!("cannot read {}", models.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("manifest.json").exists() && p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("vg-")))
        .collect();
    dirs.sort();
    dirs.into_iter().next().with_context(|| format!("{} holds no visually grounded model (vg-*); pass --model", models.display()))
}

/// Peak resident set size (VmHWM), MiB.
pub fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0)
}

pub fn machine() -> Machine {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let cpu = info.lines().find_map(|l| l.strip_prefix("model name")).map(|v| v.trim_start_matches([' ', '\t', ':']).trim().to_string()).unwrap_or_default();
    Machine { cpu, cores: available_cores() }
}

/// Every node × absolute direction of a map, rendered once: the camera runs ahead of the
/// navigator, so a step's frame receive is the copy of its four views.
struct Frames {
    n: usize,
    views: std::collections::HashMap<(i32, i32, u16), Vec<u8>>,
}

impl Frames {
    fn render(map: &crate::sail::Map, size: u32) -> Frames {
        use rayon::prelude::*;
        let jobs: Vec<(i32, i32, u16)> = map.nodes.iter().flat_map(|n| Heading::ALL.map(|d| (n.x, n.y, d.degrees()))).collect();
        let views = jobs.par_iter().map(|&(x, y, d)| ((x, y, d), crate::render::render_node_direction(map, x, y, d, size))).collect();
        Frames { n: (size * size * 3) as usize, views }
    }

    /// The four views of `pose` into `buf` (FRONT, LEFT, BACK, RIGHT).
    fn receive(&self, pose: Pose, buf: &mut [u8]) -> Result<()> {
        let n = self.n;
        for (v, d) in pose.heading.views().into_iter().enumerate() {
            let src = self.views.get(&(pose.x, pose.y, d.degrees())).with_context(|| format!("pose {pose} is not a node"))?;
            buf[v * n..(v + 1) * n].copy_from_slice(src);
        }
        Ok(())
    }
}

fn model_info(model: &Model) -> (String, String) {
    let b = model.manifest.backbone.as_ref();
    let s = |k: &str| b.and_then(|b| b.get(k)).and_then(|v| v.as_str()).unwrap_or("").to_string();
    (s("arch"), s("weights"))
}

pub fn bench_latency(sail: &Sail, opts: &BenchOptions) -> Result<BenchReport> {
    if opts.ipc {
        bail!("--ipc runs through bench_ipc (separate processes), not bench_latency");
    }
    if opts.steps == 0 {
        bail!("--steps must be at least 1");
    }
    let dir = match &opts.model {
        Some(m) => m.clone(),
        None => default_model(&opts.models_dir)?,
    };
    crate::model::set_threads(opts.threads);
    let manifest = crate::model::Manifest::load(&dir)?;
    if manifest.kind != Kind::Vg {
        bail!("{}: a language-only model has no frames to bench (use a vg-* model)", dir.display());
    }
    let beam = opts.beam.unwrap_or(manifest.beam_width);
    let heldout = match (&opts.heldout, &manifest.heldout) {
        (Some(h), _) | (None, Some(h)) => check_map_name(h)?.to_string(),
        (None, None) => "jelly".to_string(),
    };
    let map = sail.map(&heldout)?;
    let mut nav = Navigator::new(Model::load(&dir, beam)?)?;
    nav.set_view_reuse(opts.view_reuse && !opts.backbone_only);
    let img = nav.model.image().context("vg model without image spec")?.clone();
    let size = img.width as u32;
    let (arch, weights) = model_info(&nav.model);
    let episodes = split_episodes(sail, &heldout, Split::Test)?;
    let frames = Frames::render(map, size);
    let mut live = vec![0u8; 4 * frames.n];
    let total_steps = opts.warmup + opts.steps;

    let mut samples: [Vec<Duration>; 7] = Default::default();
    for s in samples.iter_mut() {
        s.reserve(total_steps);
    }
    let mut allocs: Vec<(u64, u64, u64)> = Vec::with_capacity(total_steps);
    let (mut rounds, mut runs, mut reused, mut head_rows, mut decoder_rows) = (0usize, 0usize, 0usize, 0usize, 0usize);
    let mut actions: Vec<Vec<&'static str>> = Vec::new();
    let mut measured_wall = Duration::ZERO;
    let counted = crate::probe::allocs() != (0, 0);

    if opts.backbone_only {
        let f4 = 4 * nav.model.feature_width();
        let mut out = vec![0.0f32; f4];
        // Distinct poses in a cycle: every call sees new frames.
        let poses: Vec<Pose> = map.nodes.iter().flat_map(|n| Heading::ALL.map(|h| Pose::new(n.x, n.y, h))).collect();
        for i in 0..total_steps {
            let t0 = Instant::now();
            frames.receive(poses[i % poses.len()], &mut live)?;
            let t_recv = t0.elapsed();
            let a0 = crate::probe::allocs();
            let call = nav.model.backbone_features(&live, &mut out)?;
            let a1 = crate::probe::allocs();
            let total = t0.elapsed();
            if i >= opts.warmup {
                measured_wall += total;
                for (s, d) in samples.iter_mut().zip([t_recv, call.preprocess, call.backbone, Duration::ZERO, Duration::ZERO, Duration::ZERO, total]) {
                    s.push(d);
                }
                allocs.push((a1.0 - a0.0, a1.1 - a0.1, call.tract_allocs.0));
                runs += 1;
            }
        }
    } else {
        let mut atlas = if beam > 1 { Some(Atlas::build(&mut nav.model, map)?) } else { None };
        let world = World::Known(map);
        let mut done = 0usize;
        'episodes: for ep in episodes.iter().cycle() {
            nav.begin(&ep.text, ep.start).with_context(|| format!("episode {} ({})", ep.id, ep.map))?;
            let mut taken: Vec<&'static str> = Vec::with_capacity(32);
            while !nav.stopped() {
                let pose = nav.pose();
                let a0 = crate::probe::allocs();
                let t0 = Instant::now();
                frames.receive(pose, &mut live)?;
                let t_recv = t0.elapsed();
                let mut robot = LiveWithAtlas { pose, frames: &live, atlas: atlas.as_mut() };
                let action = nav.step(world, &mut robot)?;
                let wall = t0.elapsed();
                let a1 = crate::probe::allocs();
                taken.push(action.name());
                if done >= opts.warmup {
                    let st = nav.stats();
                    let rest = st.total.saturating_sub(st.preprocess + st.backbone + st.head);
                    for (s, d) in samples.iter_mut().zip([t_recv, st.preprocess, st.backbone, st.head, st.decoder, rest, t_recv + st.total]) {
                        s.push(d);
                    }
                    measured_wall += wall;
                    allocs.push((a1.0 - a0.0, a1.1 - a0.1, st.tract_allocs.0));
                    rounds += nav.beam.rounds();
                    head_rows += st.head_rows as usize;
                    decoder_rows += st.decoder_rows as usize;
                    runs += st.backbone_runs as usize;
                    reused += st.backbone_reused as usize;
                }
                done += 1;
                if done >= total_steps {
                    actions.push(taken);
                    break 'episodes;
                }
            }
            actions.push(taken);
        }
    }

    let n = opts.steps as f64;
    let [frame_receive, preprocess, backbone, head, decoder, decoder_beam, total] = samples.map(|s| Stage::of(&s));
    let allocations = Allocations {
        counted,
        per_step_mean: allocs.iter().map(|a| a.0).sum::<u64>() as f64 / n,
        per_step_min: allocs.iter().map(|a| a.0).min().unwrap_or(0),
        per_step_max: allocs.iter().map(|a| a.0).max().unwrap_or(0),
        bytes_per_step_mean: allocs.iter().map(|a| a.1).sum::<u64>() as f64 / n,
        tract_per_step_mean: allocs.iter().map(|a| a.2).sum::<u64>() as f64 / n,
        own_per_step_max: allocs.iter().map(|a| a.0 - a.2.min(a.0)).max().unwrap_or(0),
    };
    Ok(BenchReport {
        schema: SCHEMA,
        engine: format!("tract {} (sailnav runtime)", env!("TRACT_VERSION")),
        threads: opts.threads,
        model: nav.model.manifest.name.clone(),
        model_dir: dir.display().to_string(),
        backbone: arch,
        backbone_weights: weights,
        image: [img.height, img.width],
        mode: if opts.backbone_only { "backbone-only" } else { "step" }.to_string(),
        observation: if opts.backbone_only {
            "4 live frames per call".to_string()
        } else if beam > 1 {
            format!("live frames at the robot's pose, atlas elsewhere (receding-horizon beam {beam})")
        } else {
            "live frames (greedy)".to_string()
        },
        beam,
        heldout,
        split: "test".to_string(),
        episodes: actions.len(),
        warmup_steps: opts.warmup,
        steps: opts.steps,
        stages: Stages { frame_receive, preprocess, backbone, head, decoder, decoder_beam, total },
        steps_per_s: n / measured_wall.as_secs_f64().max(1e-9),
        rounds_per_step: rounds as f64 / n,
        head_rows_per_step: head_rows as f64 / n,
        decoder_rows_per_step: decoder_rows as f64 / n,
        backbone_runs_per_step: runs as f64 / n,
        backbone_reused_per_step: reused as f64 / n,
        view_reuse: opts.view_reuse && !opts.backbone_only,
        allocations,
        peak_rss_mib: peak_rss_mib(),
        machine: machine(),
        actions,
    })
}

/// The human-readable table of a report.
pub fn format_report(r: &BenchReport) -> String {
    let mut s = format!(
        "bench {} ({} backbone{}, {}x{}), {} on {} {} ({} episodes), {} steps after {} warm-up, {} thread(s), {}\n",
        r.model,
        r.backbone,
        if r.backbone_weights.starts_with("random") { ", random weights" } else { "" },
        r.image[0],
        r.image[1],
        r.observation,
        r.heldout,
        r.split,
        r.episodes,
        r.steps,
        r.warmup_steps,
        r.threads,
        r.engine
    );
    s.push_str(&format!("{:<14} {:>9} {:>9} {:>9} {:>9} {:>9}\n", "stage (ms)", "p50", "p90", "p99", "max", "mean"));
    let st = &r.stages;
    for (name, x) in STAGES.iter().zip([&st.frame_receive, &st.preprocess, &st.backbone, &st.head, &st.decoder, &st.decoder_beam, &st.total]) {
        s.push_str(&format!("{name:<14} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3}\n", x.p50_ms, x.p90_ms, x.p99_ms, x.max_ms, x.mean_ms));
    }
    s.push_str(&format!(
        "{:.1} steps/s; {:.2} beam rounds, {:.2} backbone runs, {:.2} reused frame sets, {:.1} head rows, {:.1} decoder rows per step\n",
        r.steps_per_s, r.rounds_per_step, r.backbone_runs_per_step, r.backbone_reused_per_step, r.head_rows_per_step, r.decoder_rows_per_step
    ));
    let a = &r.allocations;
    if a.counted {
        s.push_str(&format!(
            "heap allocations per step: mean {:.1} (min {}, max {}), {:.0} bytes; inside tract {:.1}; the runtime's own code at most {}\n",
            a.per_step_mean, a.per_step_min, a.per_step_max, a.bytes_per_step_mean, a.tract_per_step_mean, a.own_per_step_max
        ));
    } else {
        s.push_str("heap allocations: not counted (no counting allocator installed)\n");
    }
    s.push_str(&format!("peak RSS {:.1} MiB; {} ({} cores)\n", r.peak_rss_mib, r.machine.cpu, r.machine.cores));
    s
}

/// `bench --latency --ipc`: the robot's loop across processes, as `runtime drive` runs it: `sim`
/// renders and publishes the four views, `daemon` takes them from shared memory and answers. The
/// daemon stamps every action with its step latency (frame set taken → action published) and
/// the handoff (capture → the daemon has it); per-stage splits stay in-process (`bench_latency`).
#[derive(Clone, Debug, Serialize)]
pub struct IpcBenchReport {
    pub schema: &'static str,
    pub model: String,
    pub beam: usize,
    pub heldout: String,
    pub episodes: usize,
    pub steps: usize,
    pub step_p50_ms: f64,
    pub step_p99_ms: f64,
    pub handoff_p50_us: f64,
    pub handoff_p99_us: f64,
    pub success: f64,
    pub wall_s: f64,
}

pub fn bench_ipc(sail_dir: &Path, opts: &BenchOptions) -> Result<IpcBenchReport> {
    let dir = match &opts.model {
        Some(m) => m.clone(),
        None => default_model(&opts.models_dir)?,
    };
    let manifest = crate::model::Manifest::load(&dir)?;
    let heldout = match (&opts.heldout, &manifest.heldout) {
        (Some(h), _) | (None, Some(h)) => check_map_name(h)?.to_string(),
        (None, None) => bail!("{} names no held-out map; pass --heldout MAP", dir.display()),
    };
    // Test-half episodes average about four actions: --steps N runs about N / 4 of them.
    let d = crate::drive::DriveOptions {
        sail: sail_dir.to_path_buf(),
        model: dir,
        map: heldout.clone(),
        split: Split::Test,
        beam: opts.beam,
        atlas: None,
        heldout: Some(heldout.clone()),
        limit: Some((opts.steps / 4).max(1)),
        robot: None,
        logs: PathBuf::from("build/bench-ipc"),
        progress: true,
        paragraphs: false,
    };
    let r = crate::drive::drive(&d)?;
    Ok(IpcBenchReport {
        schema: "sailnav-bench-ipc/1",
        model: r.model,
        beam: r.beam,
        heldout,
        episodes: r.episodes_run,
        steps: r.episodes.iter().map(|e| e.actions.len()).sum(),
        step_p50_ms: r.step_p50_ms,
        step_p99_ms: r.step_p99_ms,
        handoff_p50_us: r.handoff_p50_us,
        handoff_p99_us: r.handoff_p99_us,
        success: r.success,
        wall_s: r.wall_s,
    })
}
