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
//!
//! `--ort` (feature `ort`) runs the same loop, navigator, beam and episodes on a second navigator
//! with the graphs on onnxruntime's C API (`native.rs`), the two engines taking turns episode by
//! episode, and puts the two side by side with the episodes whose actions differ.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::atlas::{Atlas, LiveWithAtlas};
use crate::beam::World;
use crate::dataset::split_episodes;
use crate::drive::DriveReport;
use crate::model::{Engine, Kind, Model};
use crate::observe::{Blind, MapFrameSet, MapFrames};
use crate::navigator::Navigator;
use crate::pose::{Heading, Pose};
use crate::probe::percentile;
use crate::sail::Sail;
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
    /// Also run the same loop on onnxruntime (the native peer; needs the `ort` feature).
    pub ort: bool,
    /// The onnxruntime library (default: `$ORT_DYLIB_PATH`, else the pinned wheel in `.venv`).
    pub ort_lib: Option<PathBuf>,
    /// `--ipc`: the daemon's busy-wait for the next frame set (`daemon --spin-us`).
    pub spin: Duration,
    /// The robot's pauses, not timed.
    pub pauses: Pauses,
}

/// Sleeps outside the timed steps, as a robot pauses: before each instruction (`--idle-ms`) and before each step
/// (`--wait-ms`: the camera's next frame set). On this VM a step after a pause runs slower.
#[derive(Clone, Copy, Debug, Default)]
pub struct Pauses {
    pub instruction: Duration,
    pub step: Duration,
}

impl BenchOptions {
    pub fn new() -> BenchOptions {
        BenchOptions {
            model: None,
            models_dir: PathBuf::from("models"),
            beam: None,
            steps: 300,
            warmup: 20,
            spin: crate::ipc::FRAMES_SPIN,
            pauses: Pauses::default(),
            heldout: None,
            // One thread: on an idle machine the compact model's products are too small to
            // gain from a second core (2.98 vs 3.99 ms per step); ResNet-sized backbones do gain.
            threads: 1,
            view_reuse: true,
            backbone_only: false,
            ort: false,
            ort_lib: None,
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
        let mut sorted = samples.to_vec();
        sorted.sort_unstable();
        let q = |q: f64| percentile(&sorted, q).as_secs_f64() * 1e3;
        let mean_ms = samples.iter().map(|d| d.as_secs_f64() * 1e3).sum::<f64>() / samples.len().max(1) as f64;
        Stage { p50_ms: q(0.5), p90_ms: q(0.9), p99_ms: q(0.99), max_ms: q(1.0), mean_ms }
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
    /// The sleep before each instruction (`--idle-ms`), outside the timed steps.
    pub idle_ms_before_instruction: f64,
    /// The sleep before each step (`--wait-ms`), outside the timed steps.
    pub wait_ms_before_step: f64,
    pub stages: Stages,
    pub steps_per_s: f64,
    pub rounds_per_step: f64,
    /// Rows the head and the decoder computed per step (the head's are distinct unseen poses).
    pub head_rows_per_step: f64,
    pub decoder_rows_per_step: f64,
    pub backbone_runs_per_step: f64,
    pub backbone_reused_per_step: f64,
    pub view_reuse: bool,
    /// Seconds from the bench's start (before the models load) to the end of the first and the last measured step:
    /// with `--ort` the two engines' spans overlap, as they take turns.
    pub measured_from_s: f64,
    pub measured_to_s: f64,
    pub allocations: Allocations,
    pub peak_rss_mib: f64,
    /// The tract plans' packed weights in bytes, and of them held once (not in the JSON: tract's plans only).
    #[serde(skip)]
    pub packed_weights: (usize, usize),
    pub machine: Machine,
    /// The committed action sequence of every episode run (names), to compare engines.
    pub actions: Vec<Vec<&'static str>>,
    /// The same run on onnxruntime (`--ort`), taking turns with this one episode by episode, in the same process.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub native: Option<Box<Peer>>,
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
    proc_status_mib("VmHWM:")
}

/// A kB field of /proc/self/status (`key` with its colon: "VmRSS:"), MiB; 0 when it cannot be read.
pub fn proc_status_mib(key: &str) -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0)
}

pub fn machine() -> Machine {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let cpu = info.lines().find_map(|l| l.strip_prefix("model name")).map(|v| v.trim_start_matches([' ', '\t', ':']).trim().to_string()).unwrap_or_default();
    Machine { cpu, cores: available_cores() }
}

fn model_info(model: &Model) -> (String, String) {
    let b = model.manifest.backbone.as_ref();
    let s = |k: &str| b.and_then(|b| b.get(k)).and_then(|v| v.as_str()).unwrap_or("").to_string();
    (s("arch"), s("weights"))
}

/// The engine of the native peer (`--ort`): onnxruntime loaded from `--ort-lib`,
/// `ORT_DYLIB_PATH` or the pinned wheel in `.venv`.
#[cfg(feature = "ort")]
fn native_engine(opts: &BenchOptions) -> Result<Engine> {
    let lib = crate::native::lib_path(opts.ort_lib.as_deref());
    Ok(Engine::Ort(crate::native::Ort::load(&lib, opts.threads)?))
}

#[cfg(not(feature = "ort"))]
fn native_engine(_: &BenchOptions) -> Result<Engine> {
    bail!("this runtime was built without the `ort` feature, so it has no onnxruntime peer: cargo build --release --features ort")
}

/// What both engines of a run share: the model's manifest, the beam, the map, its test half and
/// its rendered frames.
struct Setup<'a> {
    dir: PathBuf,
    manifest: crate::model::Manifest,
    beam: usize,
    heldout: &'static str,
    map: &'a crate::sail::Map,
    episodes: Vec<crate::world::Episode>,
    /// Every node × absolute direction of the map, rendered once: the camera runs ahead of the
    /// navigator, so a step's frame receive is the copy of its four views. None for a
    /// language-only model, which never looks.
    frames: Option<MapFrameSet<'a>>,
}

/// The native peer's run beside the runtime's: its report and whether it took the same actions.
#[derive(Clone, Debug, Serialize)]
pub struct Peer {
    #[serde(flatten)]
    pub report: BenchReport,
    /// Episodes both engines ran to the end (the last one of a run is cut at --steps).
    pub episodes_compared: usize,
    /// Of those, the ones whose committed actions differ from the runtime's, by index into
    /// `actions` (a float near-tie between two actions can flip one).
    pub episodes_differ: Vec<usize>,
}

pub fn bench_latency(sail: &Sail, opts: &BenchOptions) -> Result<BenchReport> {
    if opts.steps == 0 {
        bail!("--steps must be at least 1");
    }
    let dir = match &opts.model {
        Some(m) => m.clone(),
        None => default_model(&opts.models_dir)?,
    };
    // The peer's library first: a missing one fails before minutes of the runtime's run.
    let native = if opts.ort { Some(native_engine(opts)?) } else { None };
    crate::model::set_threads(opts.threads);
    let manifest = crate::model::Manifest::load(&dir)?;
    if manifest.kind != Kind::Vg && opts.backbone_only {
        bail!("{}: a language-only model has no backbone to bench (use a vg-* model)", dir.display());
    }
    let beam = manifest.beam(opts.beam, true);
    // A bench model exported with random weights holds out no map: any test half will do.
    let heldout = if manifest.heldout.is_none() && opts.heldout.is_none() { "jelly" } else { manifest.fold(opts.heldout.as_deref())? };
    let map = sail.map(heldout)?;
    let episodes = split_episodes(sail, heldout, Split::Test)?;
    let frames = manifest.image.as_ref().filter(|_| manifest.kind == Kind::Vg).map(|img| MapFrames::rendered(map, img.width).read()).transpose()?;
    let setup = Setup { dir, manifest, beam, heldout, map, episodes, frames };
    if setup.episodes.is_empty() {
        bail!("the {heldout} test half has no episodes to run");
    }
    let start = Instant::now();
    let mut meters = vec![Meter::new(&setup, &Engine::Tract, opts, start)?];
    if let Some(engine) = &native {
        meters.push(Meter::new(&setup, engine, opts, start)?);
    }
    // The engines take turns, an episode (backbone-only: a call) each, so both are timed in the same minutes: on a
    // shared VM the machine drifts more between two runs in a row than the engines differ (the eleventh session saw
    // onnxruntime's own step spread 1.68-2.66 ms between rounds run one after the other).
    if opts.backbone_only {
        let frames = setup.frames.as_ref().context("a language-only model has no frames")?;
        // Distinct poses in a cycle: every call sees new frames.
        let poses: Vec<Pose> = map.nodes.iter().flat_map(|n| Heading::ALL.map(|h| Pose::new(n.x, n.y, h))).collect();
        for &pose in poses.iter().cycle() {
            if meters.iter().all(|m| m.finished(opts)) {
                break;
            }
            for m in meters.iter_mut().filter(|m| !m.finished(opts)) {
                m.backbone_call(frames, pose, opts)?;
            }
        }
    } else {
        for ep in setup.episodes.iter().cycle() {
            if meters.iter().all(|m| m.finished(opts)) {
                break;
            }
            for m in meters.iter_mut().filter(|m| !m.finished(opts)) {
                m.episode(&setup, ep, opts)?;
            }
        }
    }
    let mut reports = meters.into_iter().map(|m| m.report(&setup, opts));
    let mut report = reports.next().expect("the runtime's meter is the first");
    if let Some(peer) = reports.next() {
        // Episodes run in the same order on both; only the last of each run may be cut short.
        let complete = report.actions.len().min(peer.actions.len()).saturating_sub(1);
        let differ = (0..complete).filter(|&i| report.actions[i] != peer.actions[i]).collect();
        report.native = Some(Box::new(Peer { report: peer, episodes_compared: complete, episodes_differ: differ }));
    }
    Ok(report)
}

/// One step of `run_steps`, as the caller sees it after the step.
pub struct StepDone {
    pub action: crate::world::Action,
    /// The four views in the navigator's buffer (their copy from the rendered map), from the step's start.
    pub t_recv: Duration,
    /// The whole step, frames included.
    pub wall: Duration,
    /// Allocations (count, bytes) during the step, when a counter is installed (`probe`).
    pub allocs: (u64, u64),
    /// The episode's first step.
    pub first: bool,
}

/// The robot's loop as `bench --latency` and `bench --soak` time it: the episodes in turn, cycling, each begun and
/// stepped until it stops, with four live frames at the robot's pose and the atlas for imagined poses (no frames for
/// a language-only model). `each` sees every step and says whether to go on. Its buffers are made before the first
/// step, so a loop of any length runs in the fixed heap.
pub fn run_steps(
    nav: &mut Navigator,
    episodes: &[crate::world::Episode],
    frames: Option<&MapFrameSet>,
    mut atlas: Option<&mut Atlas>,
    map: &crate::sail::Map,
    pauses: Pauses,
    mut each: impl FnMut(&Navigator, &StepDone) -> Result<bool>,
) -> Result<()> {
    if episodes.is_empty() {
        bail!("no episodes to run");
    }
    let mut live = vec![0u8; frames.map_or(0, |f| 4 * f.size * f.size * 3)];
    for ep in episodes.iter().cycle() {
        if !run_episode(nav, ep, frames, atlas.as_deref_mut(), map, pauses, &mut live, &mut each)? {
            return Ok(());
        }
    }
    unreachable!("a cycle over episodes that are not empty never ends")
}

/// One episode of `run_steps`, begun and stepped until it stops (true) or `each` says to stop (false). `live`: the
/// four views' buffer (4 · size² · 3 bytes; empty without frames).
#[allow(clippy::too_many_arguments)]
pub fn run_episode(
    nav: &mut Navigator,
    ep: &crate::world::Episode,
    frames: Option<&MapFrameSet>,
    mut atlas: Option<&mut Atlas>,
    map: &crate::sail::Map,
    pauses: Pauses,
    live: &mut [u8],
    each: &mut impl FnMut(&Navigator, &StepDone) -> Result<bool>,
) -> Result<bool> {
    if !pauses.instruction.is_zero() {
        std::thread::sleep(pauses.instruction);
    }
    let world = World::Known(map);
    nav.begin(&ep.text, ep.start).with_context(|| format!("episode {} ({})", ep.id, ep.map))?;
    let mut first = true;
    while !nav.stopped() {
        if !pauses.step.is_zero() {
            std::thread::sleep(pauses.step);
        }
        let pose = nav.pose();
        let a0 = crate::probe::allocs();
        let t0 = Instant::now();
        let (action, t_recv) = match frames {
            Some(f) => {
                f.pose_into(pose, live)?;
                let t_recv = t0.elapsed();
                let mut robot = LiveWithAtlas { pose, frames: live, atlas: atlas.as_deref_mut() };
                (nav.step(world, &mut robot)?, t_recv)
            }
            None => (nav.step(world, &mut Blind)?, Duration::ZERO),
        };
        let wall = t0.elapsed();
        let a1 = crate::probe::allocs();
        if !each(nav, &StepDone { action, t_recv, wall, allocs: (a1.0 - a0.0, a1.1 - a0.1), first })? {
            return Ok(false);
        }
        first = false;
    }
    Ok(true)
}

/// One engine's side of a bench run: its navigator (and atlas) and what its steps have measured so far.
struct Meter {
    engine: String,
    nav: Navigator,
    atlas: Option<Atlas>,
    live: Vec<u8>,
    /// The backbone's features (backbone-only).
    features: Vec<f32>,
    /// Steps (backbone-only: calls) run, warm-up included.
    done: usize,
    /// Per measured step, in `STAGES` order.
    samples: [Vec<Duration>; 7],
    /// Per measured step: allocations, bytes, of which inside tract.
    allocs: Vec<(u64, u64, u64)>,
    counts: Counts,
    actions: Vec<Vec<&'static str>>,
    measured_wall: Duration,
    /// The bench's start (the same for both engines), and the first and last measured step's end since then.
    start: Instant,
    window: Option<(Duration, Duration)>,
}

/// Sums over the measured steps.
#[derive(Default)]
struct Counts {
    rounds: usize,
    backbone_runs: usize,
    reused: usize,
    head_rows: usize,
    decoder_rows: usize,
}

/// A measured span `window` extended to `at`.
fn seen(window: Option<(Duration, Duration)>, at: Duration) -> (Duration, Duration) {
    (window.map_or(at, |w| w.0), at)
}

impl Meter {
    /// The model loaded on `engine`, and its atlas when the beam imagines poses.
    fn new(setup: &Setup, engine: &Engine, opts: &BenchOptions, start: Instant) -> Result<Meter> {
        let mut nav = Navigator::new(Model::load_on(&setup.dir, setup.manifest.clone(), setup.beam, engine)?)?;
        nav.set_view_reuse(opts.view_reuse && !opts.backbone_only);
        // Each engine imagines other poses through its own backbone, as it would on the robot.
        let atlas = if !opts.backbone_only && setup.beam > 1 && setup.frames.is_some() { Some(Atlas::build(&mut nav.model, setup.map)?) } else { None };
        let total = opts.warmup + opts.steps;
        let features = if opts.backbone_only { vec![0.0f32; 4 * nav.model.feature_width()] } else { Vec::new() };
        Ok(Meter {
            engine: engine.name(),
            nav,
            atlas,
            live: vec![0u8; setup.frames.as_ref().map_or(0, |f| 4 * f.size * f.size * 3)],
            features,
            done: 0,
            samples: std::array::from_fn(|_| Vec::with_capacity(total)),
            allocs: Vec::with_capacity(total),
            counts: Counts::default(),
            actions: Vec::new(),
            measured_wall: Duration::ZERO,
            start,
            window: None,
        })
    }

    fn finished(&self, opts: &BenchOptions) -> bool {
        self.done >= opts.warmup + opts.steps
    }

    /// One backbone call on the four views at `pose` (backbone-only).
    fn backbone_call(&mut self, frames: &MapFrameSet, pose: Pose, opts: &BenchOptions) -> Result<()> {
        let t0 = Instant::now();
        frames.pose_into(pose, &mut self.live)?;
        let t_recv = t0.elapsed();
        let a0 = crate::probe::allocs();
        let call = self.nav.model.backbone_features(&self.live, &mut self.features)?;
        let a1 = crate::probe::allocs();
        let total = t0.elapsed();
        if self.done >= opts.warmup {
            self.measured_wall += total;
            for (s, d) in self.samples.iter_mut().zip([t_recv, call.preprocess, call.backbone, Duration::ZERO, Duration::ZERO, Duration::ZERO, total]) {
                s.push(d);
            }
            self.allocs.push((a1.0 - a0.0, a1.1 - a0.1, call.tract_allocs.0));
            self.counts.backbone_runs += 1;
            self.window = Some(seen(self.window, self.start.elapsed()));
        }
        self.done += 1;
        Ok(())
    }

    /// One episode of the robot's loop, or as much of it as the step budget leaves.
    fn episode(&mut self, setup: &Setup, ep: &crate::world::Episode, opts: &BenchOptions) -> Result<()> {
        let total = opts.warmup + opts.steps;
        let Meter { nav, atlas, live, done, samples, allocs, counts, actions, measured_wall, start, window, .. } = self;
        run_episode(nav, ep, setup.frames.as_ref(), atlas.as_mut(), setup.map, opts.pauses, live, &mut |nav, step| {
            if step.first {
                actions.push(Vec::with_capacity(32));
            }
            actions.last_mut().expect("pushed at the episode's first step").push(step.action.name());
            if *done >= opts.warmup {
                let st = nav.stats();
                let rest = st.total.saturating_sub(st.preprocess + st.backbone + st.head);
                for (s, d) in samples.iter_mut().zip([step.t_recv, st.preprocess, st.backbone, st.head, st.decoder, rest, step.t_recv + st.total]) {
                    s.push(d);
                }
                *measured_wall += step.wall;
                allocs.push((step.allocs.0, step.allocs.1, st.tract_allocs.0));
                counts.rounds += nav.beam.rounds();
                counts.head_rows += st.head_rows as usize;
                counts.decoder_rows += st.decoder_rows as usize;
                counts.backbone_runs += st.backbone_runs as usize;
                counts.reused += st.backbone_reused as usize;
                *window = Some(seen(*window, start.elapsed()));
            }
            *done += 1;
            Ok(*done < total)
        })?;
        Ok(())
    }

    fn report(self, setup: &Setup, opts: &BenchOptions) -> BenchReport {
        let (dir, beam, heldout) = (setup.dir.as_path(), setup.beam, setup.heldout);
        let Meter { engine, nav, samples, allocs, counts, actions, measured_wall, window, .. } = self;
        let img = nav.model.image().cloned();
        let (arch, weights) = model_info(&nav.model);
        let counted = crate::probe::allocs() != (0, 0);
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
        BenchReport {
            schema: SCHEMA,
            engine,
            threads: opts.threads,
            model: nav.model.manifest.name.clone(),
            model_dir: dir.display().to_string(),
            backbone: arch,
            backbone_weights: weights,
            image: img.as_ref().map_or([0, 0], |i| [i.height, i.width]),
            mode: if opts.backbone_only { "backbone-only" } else { "step" }.to_string(),
            observation: if opts.backbone_only {
                "4 live frames per call".to_string()
            } else if setup.frames.is_none() {
                format!("no frames (language only), receding-horizon beam {beam} over the known map")
            } else if beam > 1 {
                format!("live frames at the robot's pose, atlas elsewhere (receding-horizon beam {beam})")
            } else {
                "live frames (greedy)".to_string()
            },
            beam,
            heldout: heldout.to_string(),
            split: "test".to_string(),
            episodes: actions.len(),
            warmup_steps: opts.warmup,
            idle_ms_before_instruction: opts.pauses.instruction.as_secs_f64() * 1e3,
            wait_ms_before_step: opts.pauses.step.as_secs_f64() * 1e3,
            steps: opts.steps,
            stages: Stages { frame_receive, preprocess, backbone, head, decoder, decoder_beam, total },
            steps_per_s: n / measured_wall.as_secs_f64().max(1e-9),
            rounds_per_step: counts.rounds as f64 / n,
            head_rows_per_step: counts.head_rows as f64 / n,
            decoder_rows_per_step: counts.decoder_rows as f64 / n,
            backbone_runs_per_step: counts.backbone_runs as f64 / n,
            backbone_reused_per_step: counts.reused as f64 / n,
            view_reuse: opts.view_reuse && !opts.backbone_only,
            measured_from_s: window.map_or(0.0, |w| w.0.as_secs_f64()),
            measured_to_s: window.map_or(0.0, |w| w.1.as_secs_f64()),
            allocations,
            peak_rss_mib: peak_rss_mib(),
            packed_weights: nav.model.packed_weights,
            machine: machine(),
            actions,
            native: None,
        }
    }
}

impl std::fmt::Display for BenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let r = self;
        let random = if r.backbone_weights.starts_with("random") { ", random weights" } else { "" };
        let perception = match r.image {
            [0, 0] => String::new(),
            [h, w] => format!(" ({} backbone{random}, {h}x{w})", r.backbone),
        };
        writeln!(
            f,
            "bench {}{perception}, {} on {} {} ({} episodes), {} steps after {} warm-up, {} thread(s), {}",
            r.model, r.observation, r.heldout, r.split, r.episodes, r.steps, r.warmup_steps, r.threads, r.engine
        )?;
        if r.idle_ms_before_instruction > 0.0 {
            writeln!(f, "idle {:.1} ms before each instruction (not timed)", r.idle_ms_before_instruction)?;
        }
        if r.wait_ms_before_step > 0.0 {
            writeln!(f, "waiting {:.3} ms before each step (not timed)", r.wait_ms_before_step)?;
        }
        writeln!(f, "{:<14} {:>9} {:>9} {:>9} {:>9} {:>9}", "stage (ms)", "p50", "p90", "p99", "max", "mean")?;
        let st = &r.stages;
        for (name, x) in STAGES.iter().zip([&st.frame_receive, &st.preprocess, &st.backbone, &st.head, &st.decoder, &st.decoder_beam, &st.total]) {
            writeln!(f, "{name:<14} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3}", x.p50_ms, x.p90_ms, x.p99_ms, x.max_ms, x.mean_ms)?;
        }
        writeln!(
            f,
            "{:.1} steps/s; {:.2} beam rounds, {:.2} backbone runs, {:.2} reused frame sets, {:.1} head rows, {:.1} decoder rows per step",
            r.steps_per_s, r.rounds_per_step, r.backbone_runs_per_step, r.backbone_reused_per_step, r.head_rows_per_step, r.decoder_rows_per_step
        )?;
        let a = &r.allocations;
        if a.counted {
            writeln!(
                f,
                "heap allocations per step: mean {:.1} (min {}, max {}), {:.0} bytes; inside tract {:.1}; the runtime's own code at most {}",
                a.per_step_mean, a.per_step_min, a.per_step_max, a.bytes_per_step_mean, a.tract_per_step_mean, a.own_per_step_max
            )?;
        } else {
            writeln!(f, "heap allocations: not counted (no counting allocator installed)")?;
        }
        let both = if r.native.is_some() { " (the process's, both engines loaded)" } else { "" };
        writeln!(f, "peak RSS {:.1} MiB{both}; {} ({} cores)", r.peak_rss_mib, r.machine.cpu, r.machine.cores)?;
        let (planned, held) = r.packed_weights;
        if planned > 0 {
            let mib = |b: usize| b as f64 / (1 << 20) as f64;
            writeln!(f, "packed weights: {:.1} MiB held for the plans, which would hold {:.1} MiB apart", mib(held), mib(planned))?;
        }
        if let Some(p) = &r.native {
            side_by_side(f, r, p)?;
        }
        Ok(())
    }
}

/// The runtime beside its native peer, stage by stage, p50 / p99 (the columns of
/// `export.bench --compare`).
fn side_by_side(f: &mut std::fmt::Formatter<'_>, rt: &BenchReport, peer: &Peer) -> std::fmt::Result {
    let ort = &peer.report;
    writeln!(f, "native peer, same process, the engines taking turns episode by episode: {}", ort.engine)?;
    writeln!(f, "{:<14} {:>20} {:>20} {:>11}", "stage", "tract p50/p99 ms", "ort p50/p99 ms", "tract/ort")?;
    let (a, b) = (&rt.stages, &ort.stages);
    let pairs = [
        (&a.frame_receive, &b.frame_receive),
        (&a.preprocess, &b.preprocess),
        (&a.backbone, &b.backbone),
        (&a.head, &b.head),
        (&a.decoder, &b.decoder),
        (&a.decoder_beam, &b.decoder_beam),
        (&a.total, &b.total),
    ];
    let ratio = |x: f64, y: f64| if y > 0.0 { format!("{:.2}", x / y) } else { "-".to_string() };
    for (name, (x, y)) in STAGES.iter().zip(pairs) {
        writeln!(f, "{name:<14} {:>9.3}/{:<10.3} {:>9.3}/{:<10.3} {:>11}", x.p50_ms, x.p99_ms, y.p50_ms, y.p99_ms, ratio(x.p50_ms, y.p50_ms))?;
    }
    writeln!(f, "{:<14} {:>20.1} {:>20.1} {:>11}", "steps/s", rt.steps_per_s, ort.steps_per_s, ratio(rt.steps_per_s, ort.steps_per_s))?;
    writeln!(
        f,
        "{:<14} {:>20.2} {:>20.2}   (per step; head {:.1} / {:.1} rows, decoder {:.1} / {:.1} rows)",
        "backbone runs", rt.backbone_runs_per_step, ort.backbone_runs_per_step, rt.head_rows_per_step, ort.head_rows_per_step, rt.decoder_rows_per_step, ort.decoder_rows_per_step
    )?;
    let d = &peer.episodes_differ;
    writeln!(f, "episodes with the runtime's actions on onnxruntime: {} of {} ({} differ{})", peer.episodes_compared - d.len(), peer.episodes_compared, d.len(), if d.is_empty() { String::new() } else { format!(": {d:?}") })?;
    writeln!(f, "(peak RSS is the process's, both engines loaded: {:.1} MiB)", ort.peak_rss_mib)
}

/// `bench --latency --ipc`: the robot's loop across processes, as `runtime drive` runs it: `sim`
/// renders and publishes the four views, `daemon` takes them from shared memory and answers. The
/// daemon stamps every action with its step latency (frame set taken → action published) and
/// the handoff (capture → the daemon has it); per-stage splits stay in-process (`bench_latency`).
#[derive(Clone, Debug, Serialize)]
pub struct IpcBenchReport {
    pub schema: &'static str,
    /// Actions the daemon emitted over all episodes.
    pub steps: usize,
    #[serde(flatten)]
    pub drive: DriveReport,
}

pub fn bench_ipc(sail_dir: &Path, opts: &BenchOptions) -> Result<IpcBenchReport> {
    let dir = match &opts.model {
        Some(m) => m.clone(),
        None => default_model(&opts.models_dir)?,
    };
    let heldout = crate::model::Manifest::load(&dir)?.fold(opts.heldout.as_deref())?;
    // Test-half episodes average about four actions: --steps N runs about N / 4 of them.
    let d = crate::drive::DriveOptions {
        sail: sail_dir.to_path_buf(),
        model: dir,
        map: heldout.to_string(),
        split: Split::Test,
        beam: opts.beam,
        atlas: None,
        heldout: Some(heldout.to_string()),
        limit: Some((opts.steps / 4).max(1)),
        robot: None,
        logs: PathBuf::from("build/bench-ipc"),
        progress: true,
        paragraphs: false,
        spin: opts.spin,
    };
    let drive = crate::drive::drive(&d)?;
    let steps = drive.episodes.iter().map(|e| e.actions.len()).sum();
    Ok(IpcBenchReport { schema: "sailnav-bench-ipc/1", steps, drive })
}

impl std::fmt::Display for IpcBenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let r = &self.drive;
        writeln!(
            f,
            "{} through sim + daemon (beam {}, {} episodes, {} steps): step p50 {:.2} ms, p99 {:.2} ms; handoff p50 {:.1} us, p99 {:.1} us",
            r.model, r.beam, r.episodes_run, self.steps, r.step_p50_ms, r.step_p99_ms, r.handoff_p50_us, r.handoff_p99_us
        )
    }
}

/// `runtime bench-ipc`: the frame handoff alone (published → the receiver has it), with a
/// receiver process that waits like the daemon while an instruction runs: asleep in the
/// frames-ready listener, woken by the publisher's notification.
#[derive(Clone, Debug, Serialize)]
pub struct HandoffReport {
    pub frames: usize,
    pub size: u32,
    pub bytes: usize,
    /// The receiver's busy-wait after each frame set (`--spin-us`), as the daemon's.
    pub spin_us: u64,
    /// Capture stamp → the receiver has the sample: the sum of the four parts below.
    pub handoff: Quantiles,
    /// Capture stamp → the frames written into the loaned sample and sent (the publisher's side).
    pub publish: Quantiles,
    /// Sent → the frames-ready listener notified (the publisher's side).
    pub notify: Quantiles,
    /// Notified → the receiver's wait returns (the kernel's wake-up of a sleeping receiver; about 0
    /// for a busy one, which can see the sample before the notification is out).
    pub wake: Quantiles,
    /// The wait returned → the sample is in hand (the daemon's `node.wait` and `receive`).
    pub take: Quantiles,
}

/// p50, p99 and max of a set of durations, µs.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Quantiles {
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

impl Quantiles {
    fn of_ns(mut ns: Vec<u64>) -> Quantiles {
        ns.sort_unstable();
        let us = |q: f64| percentile(&ns, q) as f64 / 1e3;
        Quantiles { p50_us: us(0.5), p99_us: us(0.99), max_us: us(1.0) }
    }
}

impl std::fmt::Display for Quantiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "p50 {:.1} us, p99 {:.1} us, max {:.1} us", self.p50_us, self.p99_us, self.max_us)
    }
}

/// The receiver side: takes frame sets like the daemon (same services, same wait) and answers
/// each with an `ActionMsg` whose `handoff_ns` is capture → received and whose `latency_ns` is
/// the part after the listener returned.
pub fn handoff_sink(robot: &str, spin: Duration) -> Result<()> {
    use crate::ipc::*;
    let names = Names::new(robot)?;
    let node = node(&format!("sailnav-bench-sink-{}", std::process::id()))?;
    let frames = ctx(frames_service(&node, &names)?.subscriber_builder().create(), "frames subscriber")?;
    let ready = ctx(wakeup_service(&node, &names)?.listener_builder().create(), "frames-ready listener")?;
    let actions = ctx(actions_service(&node, &names)?.publisher_builder().create(), "actions publisher")?;
    let mut spin_until = Instant::now();
    loop {
        wait_for_frames(&frames, &ready, spin_until, || false);
        let woke = now_ns();
        if node.wait(Duration::ZERO).is_err() {
            return Ok(());
        }
        while let Some(s) = ctx(frames.receive(), "frames receive")? {
            let recv = now_ns();
            let h = *s.user_header();
            let (handoff_ns, latency_ns) = (recv.saturating_sub(h.timestamp_ns), recv.saturating_sub(woke));
            let a = ActionMsg { frame_sequence: h.sequence, handoff_ns, latency_ns, ..Default::default() };
            let _ = actions.send_copy(a);
            spin_until = Instant::now() + spin;
        }
    }
}

pub fn bench_handoff(n: usize, size: u32, spin: Duration) -> Result<HandoffReport> {
    use crate::ipc::*;
    use iceoryx2::service::port_factory::PortFactory as _;
    let robot = format!("sailnav-bench-{}", std::process::id());
    let op = Operator::new(&robot, &format!("sailnav-bench-{}", std::process::id()))?;
    let publisher = frames_publisher(&op.frames, size, size)?;
    let ready = ctx(wakeup_service(&op.node, &op.names)?.notifier_builder().create(), "frames-ready notifier")?;
    let args = ["bench-ipc".into(), "--sink".into(), "--robot".into(), robot.clone(), "--spin-us".into(), spin.as_micros().to_string()];
    let mut sink = crate::drive::Proc::spawn("bench sink", &args, None)?;
    let t0 = Instant::now();
    while op.frames.dynamic_config().number_of_subscribers() == 0 {
        if t0.elapsed() > Duration::from_secs(60) || !sink.alive() {
            bail!("the bench sink did not subscribe");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let bytes = 4 * size as usize * size as usize * 3;
    let frames: Vec<u8> = (0..bytes).map(|i| (i % 251) as u8).collect();
    let mut parts: [Vec<u64>; 5] = std::array::from_fn(|_| Vec::with_capacity(n));
    let mut acts = Vec::new();
    for seq in 1..=(n as u64 + 20) {
        let h = publish_frames(&publisher, seq, 0, size, size, &frames)?;
        let sent = now_ns().saturating_sub(h.timestamp_ns);
        let _ = ready.notify();
        let notified = now_ns().saturating_sub(h.timestamp_ns);
        let t = Instant::now();
        loop {
            acts.clear();
            op.drain_actions(&mut acts)?;
            if let Some(a) = acts.iter().find(|a| a.frame_sequence == seq) {
                if seq > 20 {
                    // Clocks of one machine (CLOCK_MONOTONIC): what is neither side's is the wake-up.
                    let wake = a.handoff_ns.saturating_sub(notified + a.latency_ns);
                    for (v, x) in parts.iter_mut().zip([a.handoff_ns, sent, notified - sent, wake, a.latency_ns]) {
                        v.push(x);
                    }
                }
                break;
            }
            if t.elapsed() > Duration::from_secs(10) {
                bail!("no answer for frame set {seq}");
            }
            std::hint::spin_loop();
        }
        // Spread the frames out like a camera would (and let the sink go back to sleep).
        std::thread::sleep(Duration::from_millis(2));
    }
    let _ = sink.terminate(Duration::from_secs(5));
    let frames = parts[0].len();
    let [handoff, publish, notify, wake, take] = parts.map(Quantiles::of_ns);
    Ok(HandoffReport { frames, size, bytes, spin_us: spin.as_micros() as u64, handoff, publish, notify, wake, take })
}

impl std::fmt::Display for HandoffReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "bench-ipc: {} frame sets of 4 x {}x{}x3 = {} bytes, publish + notify -> the receiver, waiting like the running daemon (busy for {} us after each frame set, then asleep in its listener), has it: {}",
            self.frames, self.size, self.size, self.bytes, self.spin_us, self.handoff
        )?;
        writeln!(f, "  publish (stamp -> written and sent): {}", self.publish)?;
        writeln!(f, "  notify (sent -> the listener notified): {}", self.notify)?;
        writeln!(f, "  wake-up (notified -> the receiver sees it: listener or busy-wait): {}", self.wake)?;
        writeln!(f, "  take (the wait returned -> the sample in hand): {}", self.take)
    }
}

/// `runtime profile`: where tract spends one run of each graph, node by node.
#[derive(Debug, Serialize)]
pub struct ProfileReport {
    pub model: String,
    pub runs: usize,
    pub graphs: Vec<GraphProfile>,
}

#[derive(Debug, Serialize)]
pub struct GraphProfile {
    pub graph: String,
    /// Rows of the plan profiled (`--rows` for the head and decoder, the four views for the backbone).
    pub rows: usize,
    /// The decoder's planned tokens (its token rung); None for the other graphs.
    pub tokens: Option<usize>,
    /// Sum of the nodes' mean times, seconds per run.
    pub seconds: f64,
    pub nodes: Vec<crate::plan::NodeTime>,
    /// The nodes that run once per instruction instead (the decoder's work on the encoder states and mask alone).
    pub once_per_instruction: Vec<crate::plan::NodeTime>,
}

impl GraphProfile {
    /// (op, seconds per run, nodes), slowest first.
    pub fn by_op(&self) -> Vec<(String, f64, usize)> {
        let mut ops: Vec<(String, f64, usize)> = Vec::new();
        for n in &self.nodes {
            match ops.iter_mut().find(|o| o.0 == n.op) {
                Some(o) => {
                    o.1 += n.seconds;
                    o.2 += 1;
                }
                None => ops.push((n.op.clone(), n.seconds, 1)),
            }
        }
        ops.sort_by(|a, b| b.1.total_cmp(&a.1));
        ops
    }
}

pub const GRAPHS: [&str; 4] = ["encoder", "backbone", "head", "decoder"];

/// Profiles `graph` (every graph of the model when None) of the model in `dir`, `rows` rows for the
/// head and decoder, the decoder planned for `tokens` tokens (its token rung; None: max_tokens), over
/// `runs` runs after `runs / 10` warm-up runs, on zero inputs (the graphs have no data-dependent
/// branches, so their cost does not depend on the values).
pub fn profile(dir: &Path, graph: Option<&str>, rows: usize, tokens: Option<usize>, runs: usize) -> Result<ProfileReport> {
    if rows == 0 || runs == 0 {
        bail!("--rows and --runs must be at least 1");
    }
    if let Some(g) = graph.filter(|g| !GRAPHS.contains(g)) {
        bail!("unknown graph {g:?}: use one of {}", GRAPHS.join(", "));
    }
    // The widest rung of the head and decoder ladders is planned for exactly `rows`.
    let mut model = Model::load(dir, rows)?;
    let max = model.manifest.max_tokens;
    let tr = match tokens {
        Some(t) if t == 0 || t > max => bail!("--tokens {t} is outside 1..={max} (the model's max_tokens)"),
        Some(t) => model.token_rung(t),
        None => model.token_rung(max),
    };
    let plan_tokens = model.tokens_of(tr);
    let mut graphs = Vec::new();
    for name in GRAPHS.iter().filter(|g| graph.is_none_or(|want| want == **g)) {
        let (g, plan_rows) = match *name {
            "encoder" => (Some(&mut model.encoder), 1),
            "backbone" => (model.backbone.as_mut(), 4),
            "head" => (model.heads.last_mut(), rows),
            _ => (model.decoders[tr].last_mut(), rows),
        };
        let Some(g) = g else {
            if graph.is_some() {
                bail!("{}: a language-only model has no {name} graph", dir.display());
            }
            continue;
        };
        g.profile(runs / 10)?;
        let (once_per_instruction, nodes): (Vec<_>, Vec<_>) = g.profile(runs)?.into_iter().partition(|n| n.once_per_instruction);
        let tokens = (*name == "decoder").then_some(plan_tokens);
        let seconds = nodes.iter().map(|n| n.seconds).sum();
        graphs.push(GraphProfile { graph: name.to_string(), rows: plan_rows, tokens, seconds, nodes, once_per_instruction });
    }
    Ok(ProfileReport { model: dir.display().to_string(), runs, graphs })
}

impl std::fmt::Display for ProfileReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "profile of {} ({} runs per graph, tract {}, zero inputs; the backbone's rows are its four views)", self.model, self.runs, env!("TRACT_VERSION"))?;
        for g in &self.graphs {
            let tokens = g.tokens.map(|t| format!(", {t} tokens")).unwrap_or_default();
            writeln!(f, "{} at {} rows{tokens}: {:.1} us per run over {} nodes", g.graph, g.rows, g.seconds * 1e6, g.nodes.len())?;
            for (op, s, n) in g.by_op().iter().take(8) {
                writeln!(f, "  {op:<28} {:8.1} us {:5.1} %  ({n} nodes)", s * 1e6, 100.0 * s / g.seconds.max(1e-12))?;
            }
            let mut slow: Vec<&crate::plan::NodeTime> = g.nodes.iter().collect();
            slow.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
            for n in slow.iter().take(5) {
                writeln!(f, "    #{:<3} {:<24} {:8.1} us  {}", n.id, n.op, n.seconds * 1e6, n.name)?;
            }
            if !g.once_per_instruction.is_empty() {
                let once = &g.once_per_instruction;
                let names: Vec<&str> = once.iter().map(|n| n.name.as_str()).collect();
                writeln!(f, "  once per instruction instead: {:.1} us over {} nodes ({})", once.iter().map(|n| n.seconds).sum::<f64>() * 1e6, once.len(), names.join(", "))?;
            }
        }
        Ok(())
    }
}
