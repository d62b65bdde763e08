//! The `runtime` command: argument parsing and dispatch only; every job is a library function.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use sailnav::eval;
use sailnav::perturb::{Perturb, Perturbation};
use sailnav::sail::{sail_dir, Sail};
use sailnav::world::Split;


// The fixed-footprint TLSF heap (heap.rs); its region is reserved in `main` once the job is known.
#[global_allocator]
static HEAP: sailnav::heap::FixedHeap = sailnav::heap::FixedHeap::new();

#[derive(Parser)]
#[command(name = "runtime", about = "sailnav: follow route instructions from camera frames")]
struct Cli {
    /// SAIL data directory (default: $SAIL_DIR, else ../shared/sail).
    #[arg(long, global = true)]
    sail: Option<PathBuf>,
    #[command(flatten)]
    heap: sailnav::heap::HeapArgs,
    #[command(subcommand)]
    job: Job,
}

#[derive(Subcommand)]
enum Job {
    /// Check the SAIL data: counts, gold action sequences and their replay.
    Check,
    /// Write the maps and gold episodes as JSON for export/ (training, fixtures).
    Dataset {
        #[arg(long, default_value = "build/data")]
        out: PathBuf,
    },
    /// Run the paper's protocol over a split: success (position and heading, position only).
    Eval {
        /// Model folder.
        #[arg(long, default_value = "models/vg-jelly")]
        model: PathBuf,
        /// train, dev or test.
        #[arg(long, default_value = "test")]
        split: String,
        /// Beam width K (1 = greedy).
        #[arg(long, default_value_t = 10)]
        beam: usize,
        /// Fold override (default: the model's held-out map).
        #[arg(long)]
        heldout: Option<String>,
        /// Only the first N episodes of the split.
        #[arg(long)]
        limit: Option<usize>,
        /// Write the report (every episode's actions and final pose) as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write per-episode pictures (map with gold and predicted route, attention) here.
        #[arg(long)]
        draw: Option<PathBuf>,
        /// Run the six fold models under models/ and print Table 1.
        #[arg(long)]
        all: bool,
        /// Folder holding the fold models (for --all).
        #[arg(long, default_value = "models")]
        models: PathBuf,
        /// Read frames from this folder (`render`'s layout, the model's image size) instead of
        /// the renderer; with --all (or a split over several maps) one subfolder per map:
        /// DIR/grid, DIR/jelly, DIR/l. Language-only models ignore it.
        #[arg(long)]
        frames: Option<PathBuf>,
        /// Camera change on every frame: dark, bright, tint, blur or noise (all of them:
        /// `runtime robustness`). Language-only models ignore it.
        #[arg(long)]
        perturb: Option<String>,
        /// Seed of --perturb noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Paragraphs of the held-out map, sentence by sentence (receding-horizon beam), with
        /// SAIL's P-k sentences and with the splitter (issue 11); with --all the six models.
        #[arg(long)]
        paragraphs: bool,
    },
    /// Every vg-* model under --models on its test half, clean and under each camera change
    /// (dark, bright, tint, blur, noise): success and the drop from clean.
    Robustness {
        #[arg(long, default_value = "models")]
        models: PathBuf,
        #[arg(long, default_value_t = 10)]
        beam: usize,
        /// Seed of the noise change.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Frames folder with one subfolder per map (DIR/grid, DIR/jelly, DIR/l) instead of
        /// the renderer.
        #[arg(long)]
        frames: Option<PathBuf>,
        /// Only the first N test episodes per model (a quick look; not the reported figures).
        #[arg(long)]
        limit: Option<usize>,
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Precompute a map's backbone features (every node x direction) for a model.
    Atlas {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        map: String,
        /// Output file (default: build/atlas/<model>-<map>.atlas).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Render every node x 4 absolute directions of a map (PNG + labels.json), plus optional
    /// seeded augmented views.
    Render {
        #[arg(long)]
        map: String,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 224)]
        size: u32,
        /// Extra views from random continuous poses along hallways (aug_00000.png, ...).
        #[arg(long, default_value_t = 0)]
        augment: usize,
        /// Seed of the augmented views and of --perturb noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Camera change on every frame written: dark, bright, tint, blur or noise (as
        /// `eval --perturb` applies it).
        #[arg(long)]
        perturb: Option<String>,
    },
    /// Generate seeded SAIL-like worlds and render randomised views of them (PNG, labels.json
    /// in `render`'s schema, worlds.json) for training a backbone on unseen maps.
    Worlds {
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Number of worlds.
        #[arg(long, default_value_t = 100)]
        count: usize,
        /// Views per world.
        #[arg(long, default_value_t = 40)]
        views: usize,
        #[arg(long, default_value_t = 64)]
        size: u32,
        #[arg(long)]
        out: PathBuf,
    },
    /// Draw a top-down picture of a map, optionally with a route "[(x, y, h), ...]".
    Map {
        #[arg(long)]
        map: String,
        #[arg(long)]
        path: Option<String>,
        #[arg(long, default_value = "build/map.png")]
        out: PathBuf,
    },
    /// The on-robot daemon: instructions in, one action per valid frame set out, over iceoryx2.
    Daemon {
        #[arg(long)]
        model: PathBuf,
        /// Known map: receding-horizon beam over it (greedy without).
        #[arg(long)]
        map: Option<String>,
        /// Atlas file of the map (`runtime atlas`); built at start when missing.
        #[arg(long)]
        atlas: Option<PathBuf>,
        /// Service prefix.
        #[arg(long, default_value = sailnav::ipc::DEFAULT_ROBOT)]
        robot: String,
        /// Beam width (default: the manifest's with --map, 1 without).
        #[arg(long)]
        beam: Option<usize>,
        /// Frame size for language-only models (vg models: the manifest's image size).
        #[arg(long, default_value_t = 64)]
        size: u32,
        /// Frame sets older than this are stale.
        #[arg(long, default_value_t = 2000)]
        max_frame_age_ms: u64,
        /// Drop an instruction after this long without a valid frame set.
        #[arg(long, default_value_t = 30000)]
        frame_timeout_ms: u64,
        /// No per-step log lines.
        #[arg(long)]
        quiet: bool,
    },
    /// A simulated robot: renders its four views, publishes them, applies received actions.
    Sim {
        #[arg(long)]
        map: String,
        #[arg(long, default_value = sailnav::ipc::DEFAULT_ROBOT)]
        robot: String,
        #[arg(long, default_value_t = 64)]
        size: u32,
        /// Start pose "x,y,heading" (default: the first node, heading 0).
        #[arg(long)]
        start: Option<String>,
        /// Camera period while no instruction runs, ms (0: only when needed).
        #[arg(long, default_value_t = 100)]
        period_ms: u64,
        /// Publish at most N frame sets, then stay silent (a hung camera, for tests).
        #[arg(long)]
        max_frames: Option<u64>,
    },
    /// The sentence splitter (issue 11): with TEXT, print its sentences; without, compare it
    /// with SAIL's segmentation of every paragraph (the P-k single sentences).
    Split {
        text: Option<String>,
        /// Also list the paragraphs split differently from SAIL.
        #[arg(long)]
        verbose: bool,
    },
    /// Run a split through `sim` + `daemon` as separate processes; success like `eval`.
    Drive {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        map: String,
        #[arg(long, default_value = "test")]
        split: String,
        /// Beam width (default: the manifest's).
        #[arg(long)]
        beam: Option<usize>,
        #[arg(long)]
        atlas: Option<PathBuf>,
        #[arg(long)]
        heldout: Option<String>,
        #[arg(long)]
        limit: Option<usize>,
        #[arg(long)]
        robot: Option<String>,
        /// Also run the offline `eval` beam and list the episodes that differ (with
        /// --paragraphs: `eval --paragraphs`, the splitter segmentation).
        #[arg(long)]
        compare: bool,
        /// The held-out map's paragraphs, each sent whole: the daemon splits and runs them.
        #[arg(long)]
        paragraphs: bool,
        #[arg(long)]
        json: Option<PathBuf>,
        #[arg(long, default_value = "build/drive")]
        logs: PathBuf,
    },
    /// Benchmark the IPC handoff latency of a frame set (published -> the receiver has it).
    BenchIpc {
        #[arg(long, default_value_t = 2000)]
        frames: usize,
        #[arg(long, default_value_t = 64)]
        size: u32,
        /// Internal: run as the receiving process.
        #[arg(long, hide = true)]
        sink: bool,
        #[arg(long, default_value = sailnav::ipc::DEFAULT_ROBOT)]
        robot: String,
    },
    /// Per-step latency by stage, allocations and peak RSS on real episodes, as on the robot.
    Bench {
        /// The robot's step loop (live frames + atlas with a beam); the default mode.
        #[arg(long)]
        latency: bool,
        /// Preprocessing + backbone alone, four frames per call (e.g. build/bench-resnet152).
        #[arg(long)]
        backbone_only: bool,
        /// Model folder (default: models/vg-jelly, else the first models/vg-*).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Beam width (default: the manifest's; 1 = greedy on live frames).
        #[arg(long)]
        beam: Option<usize>,
        #[arg(long, default_value_t = 300)]
        steps: usize,
        #[arg(long, default_value_t = 20)]
        warmup: usize,
        /// Map whose test half to run (default: the manifest's held-out map).
        #[arg(long)]
        heldout: Option<String>,
        /// Threads for tract's matrix products (default 1; more helps ResNet-sized backbones).
        #[arg(long)]
        threads: Option<usize>,
        /// Always run the backbone, even when the four views are the last run's.
        #[arg(long)]
        no_view_reuse: bool,
        /// Measure through the daemon with the simulated camera in another process.
        #[arg(long)]
        ipc: bool,
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Benchmark: render all node x direction frames of the three maps, multithreaded.
    BenchRender {
        #[arg(long, default_value_t = 224)]
        size: u32,
    },
}

fn main() {
    let cli = Cli::parse();
    // The daemon takes SIGINT/SIGTERM before anything else (the heap region below takes a while
    // to touch): a signal at any moment of its start-up ends it cleanly, with exit status 0.
    if matches!(cli.job, Job::Daemon { .. }) {
        if let Err(e) = sailnav::signal::install() {
            eprintln!("error: {e:#}");
            std::process::exit(1);
        }
    }
    let heap = cli.heap.clone();
    let r = sailnav::heap::start(&HEAP, &heap, job_model(&cli.job)).and_then(|_| run(cli));
    if heap.heap_report {
        eprintln!("{}", sailnav::heap::report());
    }
    if let Err(e) = r {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

/// The model (or folder of models) whose size sets the heap region's default.
fn job_model(job: &Job) -> sailnav::heap::Sizing {
    use sailnav::heap::Sizing;
    match job {
        Job::Eval { all: true, models, .. } | Job::Robustness { models, .. } => Sizing::Models(models.clone()),
        Job::Eval { model, .. } | Job::Atlas { model, .. } | Job::Daemon { model, .. } | Job::Drive { model, .. } => Sizing::Model(model.clone()),
        Job::Bench { model, .. } => Sizing::Model(model.clone().or_else(|| sailnav::bench::default_model(std::path::Path::new("models")).ok()).unwrap_or_default()),
        Job::Check | Job::Map { .. } | Job::Sim { .. } | Job::BenchIpc { .. } => Sizing::Small,
        // render, worlds, dataset, bench-render, and any job added later: the roomy default.
        _ => Sizing::Offline,
    }
}

fn run(cli: Cli) -> Result<()> {
    sailnav::probe::install_counter(sailnav::heap::counted);
    let dir = sail_dir(cli.sail.as_deref());
    match cli.job {
        Job::Bench { latency: _, backbone_only, model, beam, steps, warmup, heldout, threads, no_view_reuse, ipc, json } => {
            let sail = Sail::load(&dir)?;
            let mut o = sailnav::bench::BenchOptions::new();
            o.model = model;
            o.beam = beam;
            o.steps = steps;
            o.warmup = warmup;
            o.heldout = heldout;
            o.threads = threads.unwrap_or(o.threads);
            o.view_reuse = !no_view_reuse;
            o.backbone_only = backbone_only;
            o.ipc = ipc;
            if ipc {
                let r = sailnav::bench::bench_ipc(&dir, &o)?;
                println!(
                    "{} through sim + daemon (beam {}, {} episodes, {} steps): step p50 {:.2} ms, p99 {:.2} ms; handoff p50 {:.1} us, p99 {:.1} us",
                    r.model, r.beam, r.episodes, r.steps, r.step_p50_ms, r.step_p99_ms, r.handoff_p50_us, r.handoff_p99_us
                );
                if let Some(path) = json {
                    std::fs::write(&path, serde_json::to_vec_pretty(&r)?).with_context(|| format!("cannot write {}", path.display()))?;
                    println!("wrote {}", path.display());
                }
                return Ok(());
            }
            let r = sailnav::bench::bench_latency(&sail, &o)?;
            print!("{}", sailnav::bench::format_report(&r));
            if let Some(path) = json {
                std::fs::write(&path, serde_json::to_vec_pretty(&r)?).with_context(|| format!("cannot write {}", path.display()))?;
                println!("wrote {}", path.display());
            }
        }
        Job::Check => {
            let sail = Sail::load(&dir)?;
            let gold = sailnav::dataset::gold(&sail);
            print_check(&sail, &gold);
        }
        Job::Dataset { out } => {
            let sail = Sail::load(&dir)?;
            let gold = sailnav::dataset::write_dataset(&sail, &out)?;
            print_check(&sail, &gold);
            println!("wrote {}", out.display());
        }
        Job::Eval { model, split, beam, heldout, limit, json, draw, all, models, frames, perturb, seed, paragraphs } => {
            let split = Split::parse(&split).with_context(|| format!("unknown split {split:?}: use train, dev or test"))?;
            if paragraphs {
                anyhow::ensure!(frames.is_none() && perturb.is_none() && draw.is_none(), "--paragraphs runs on the renderer's clean frames: it takes no --frames, --perturb or --draw");
                let sail = Sail::load(&dir)?;
                let reports = if all {
                    sailnav::paragraph::eval_paragraphs_all(&sail, &models, split, beam)?
                } else {
                    sailnav::paragraph::eval_paragraphs(&sail, &sailnav::paragraph::ParagraphOptions { model, split, beam, heldout, limit })?
                };
                print!("{}", sailnav::paragraph::table(&reports));
                if let Some(path) = json {
                    std::fs::write(&path, serde_json::to_vec_pretty(&reports)?).with_context(|| format!("cannot write {}", path.display()))?;
                    println!("wrote {}", path.display());
                }
                return Ok(());
            }
            let perturb = perturb.map(|p| Perturbation::from_arg(&p).map(|k| Perturb::new(k, seed))).transpose()?;
            let sail = Sail::load(&dir)?;
            let reports = if all {
                let reports = eval::eval_all(&sail, &models, beam, true, frames.as_deref(), perturb)?;
                print!("{}", eval::table(&reports));
                if frames.is_some() || perturb.is_some() {
                    println!("language-only models ignore --frames and --perturb; export/ reported clean renderer frames only");
                }
                reports
            } else {
                let opts = eval::EvalOptions { model, split, beam, heldout, limit, draw, progress: true, frames, perturb };
                let r = eval::eval_model(&sail, &opts)?;
                println!("observations: {}{}", r.observations, r.perturb.as_ref().map_or(String::new(), |p| format!(", perturbed: {p}")));
                if r.kind == "lo" && (opts.frames.is_some() || opts.perturb.is_some()) {
                    println!("{} is language-only: --frames and --perturb do not affect it", r.model);
                }
                println!(
                    "{} on {} {:?} ({} episodes, beam {}): success {:.2} %, position only {:.2} %; round p50 {:.2} ms, p99 {:.2} ms; {:.1} s",
                    r.model, r.heldout, r.split, r.episodes_run, r.beam, r.success, r.position_success, r.round_p50_ms, r.round_p99_ms, r.wall_s
                );
                if let Some(x) = r.reference_success {
                    println!("export/ reported {x:.2} % for the same split and beam width");
                }
                vec![r]
            };
            if let Some(path) = json {
                std::fs::write(&path, serde_json::to_vec_pretty(&reports)?).with_context(|| format!("cannot write {}", path.display()))?;
                println!("wrote {}", path.display());
            }
        }
        Job::Atlas { model, map, out } => {
            let sail = Sail::load(&dir)?;
            let map = sail.map(&map)?;
            let mut m = sailnav::model::Model::load(&model, 1)?;
            let atlas = sailnav::atlas::Atlas::build(&mut m, map)?;
            let out = out.unwrap_or_else(|| PathBuf::from(format!("build/atlas/{}-{}.atlas", m.manifest.name, map.name)));
            if let Some(parent) = out.parent() {
                std::fs::create_dir_all(parent)?;
            }
            atlas.save(&out)?;
            println!("wrote {} ({} nodes x 4 directions x {} features)", out.display(), map.nodes.len(), atlas.feature);
        }
        Job::Render { map, out, size, augment, seed, perturb } => {
            let perturb = perturb.map(|p| Perturbation::from_arg(&p).map(|k| Perturb::new(k, seed))).transpose()?;
            let map = sailnav::sail::load_map(&dir, &map)?;
            let n = sailnav::render::render_map_job_with(&map, &out, size, augment, seed, perturb)?;
            let how = perturb.map_or(String::new(), |p| format!(", perturbed: {}", p.label()));
            println!("wrote {n} frames of {} at {size}x{size}{how} and labels.json to {}", map.name, out.display());
        }
        Job::Robustness { models, beam, seed, frames, limit, json } => {
            let sail = Sail::load(&dir)?;
            let o = sailnav::robustness::RobustnessOptions { models, beam, seed, frames, limit, progress: true };
            let r = sailnav::robustness::robustness(&sail, &o)?;
            print!("{}", sailnav::robustness::table(&r));
            if limit.is_some() {
                println!("(--limit {}: first episodes only)", limit.unwrap());
            }
            println!("{:.1} s", r.wall_s);
            if let Some(path) = json {
                std::fs::write(&path, serde_json::to_vec_pretty(&r)?).with_context(|| format!("cannot write {}", path.display()))?;
                println!("wrote {}", path.display());
            }
        }
        Job::Worlds { seed, count, views, size, out } => {
            let o = sailnav::worlds::WorldsOptions { seed, count, views, size, out };
            let r = sailnav::worlds::worlds_job(&o)?;
            println!(
                "wrote {} frames of {} generated worlds ({} nodes, {} edges) at {size}x{size}, labels.json and worlds.json to {} in {:.1} s ({:.1} frames/s)",
                r.frames, r.worlds, r.nodes, r.edges, o.out.display(), r.seconds, r.frames as f64 / r.seconds
            );
        }
        Job::Map { map, path, out } => {
            let map = sailnav::sail::load_map(&dir, &map)?;
            let path = path.map(|p| sailnav::sail::parse_path(&p).map_err(|e| anyhow::anyhow!("--path: {e}"))).transpose()?;
            sailnav::draw::map_job(&map, path, &out)?;
            println!("wrote {}", out.display());
        }
        Job::Daemon { model, map, atlas, robot, beam, size, max_frame_age_ms, frame_timeout_ms, quiet } => {
            let mut o = sailnav::daemon::DaemonOptions::new(model);
            o.map = map.map(|m| sailnav::daemon::load_map(&dir, &m)).transpose()?;
            o.atlas = atlas;
            o.robot = robot;
            o.beam = beam;
            o.frame_size = size;
            o.max_frame_age = std::time::Duration::from_millis(max_frame_age_ms);
            o.frame_timeout = std::time::Duration::from_millis(frame_timeout_ms);
            o.log_steps = !quiet;
            sailnav::daemon::run_daemon(&o)?;
        }
        Job::Sim { map, robot, size, start, period_ms, max_frames } => {
            let map = sailnav::sail::load_map(&dir, &map)?;
            let start = start.map(|s| sailnav::sail::parse_path(&format!("[({s})]")).map_err(|e| anyhow::anyhow!("--start: {e}"))).transpose()?.map(|p| p[0]);
            let o = sailnav::sim::SimOptions { robot, size, start, period: std::time::Duration::from_millis(period_ms), max_frames };
            sailnav::sim::run_sim(&map, &o)?;
        }
        Job::Split { text, verbose } => match text {
            Some(t) => {
                for (k, s) in sailnav::paragraph::sentences(&t).enumerate() {
                    println!("{}\t{s}", k + 1);
                }
            }
            None => {
                let sail = Sail::load(&dir)?;
                let all = sailnav::paragraph::load_all(&sail)?;
                let r = sailnav::paragraph::splitter_report(&all);
                for (m, e, c) in &r.per_map {
                    println!("{m}: {e} of {c} paragraphs split exactly as SAIL did");
                }
                println!(
                    "all: {} of {} ({:.2} %); {} of {} paragraphs have gaps in their P-k sentences and are not compared",
                    r.exact, r.complete, r.share, r.with_gaps, r.paragraphs
                );
                if verbose {
                    for p in all.iter().flatten().filter(|p| !p.gold_gaps && !p.split_matches_gold()) {
                        println!("{} {}: SAIL {:?}\n  splitter {:?}", p.map, p.id, p.gold.iter().map(|g| &g.1).collect::<Vec<_>>(), p.split);
                    }
                }
            }
        },
        Job::Drive { model, map, split, beam, atlas, heldout, limit, robot, compare, json, logs, paragraphs } => {
            let split = Split::parse(&split).with_context(|| format!("unknown split {split:?}: use train, dev or test"))?;
            let o = sailnav::drive::DriveOptions { sail: dir.clone(), model: model.clone(), map, split, beam, atlas, heldout: heldout.clone(), limit, robot, logs, progress: true, paragraphs };
            let r = sailnav::drive::drive(&o)?;
            println!(
                "drive {} on {} {:?} ({} episodes, beam {}, sim + daemon over iceoryx2): success {:.2} %, position only {:.2} %; step p50 {:.2} ms, p99 {:.2} ms; handoff p50 {:.1} us, p99 {:.1} us; {} frame sets rejected; {:.1} s",
                r.model, r.map, r.split, r.episodes_run, r.beam, r.success, r.position_success, r.step_p50_ms, r.step_p99_ms, r.handoff_p50_us, r.handoff_p99_us, r.counters.rejected(), r.wall_s
            );
            if compare && paragraphs {
                let sail = Sail::load(&dir)?;
                let opts = sailnav::paragraph::ParagraphOptions { model, split, beam: r.beam, heldout, limit };
                let reports = sailnav::paragraph::eval_paragraphs(&sail, &opts)?;
                let e = reports.iter().find(|x| x.segmentation == sailnav::paragraph::Segmentation::Split).context("eval --paragraphs gave no splitter report")?;
                let diff = sailnav::drive::paragraph_differences(&r, e);
                println!("eval --paragraphs (splitter) {} on {} {:?} ({} paragraphs, beam {}): success {:.2} %, position only {:.2} %", e.model, e.heldout, e.split, e.paragraphs_run, e.beam, e.success, e.position_success);
                println!("{} of {} paragraphs have different action sequences or final poses ({} change success)", diff.len(), r.episodes_run, diff.iter().filter(|d| d.3 != d.4).count());
                for (id, ea, da, _, _) in diff.iter().take(20) {
                    let names = |v: &[sailnav::world::Action]| v.iter().map(|a| a.name()).collect::<Vec<_>>().join(" ");
                    println!("  {id}: eval [{}], drive [{}]", names(ea), names(da));
                }
            } else if compare {
                let sail = Sail::load(&dir)?;
                let opts = eval::EvalOptions { model, split, beam: r.beam, heldout, limit, draw: None, progress: true, frames: None, perturb: None };
                let e = eval::eval_model(&sail, &opts)?;
                let diff = sailnav::drive::differences(&r, &e);
                println!("eval (offline beam) {} on {} {:?} ({} episodes, beam {}): success {:.2} %, position only {:.2} %", e.model, e.heldout, e.split, e.episodes_run, e.beam, e.success, e.position_success);
                let flips = diff.iter().filter(|d| d.3 != d.4).count();
                println!("{} of {} episodes have different action sequences ({} change success)", diff.len(), r.episodes_run, flips);
                for (id, ea, da, es, ds) in diff.iter().take(20) {
                    let names = |v: &[sailnav::world::Action]| v.iter().map(|a| a.name()).collect::<Vec<_>>().join(" ");
                    println!("  {id}: eval [{}] ({}), drive [{}] ({})", names(ea), if *es { "success" } else { "fail" }, names(da), if *ds { "success" } else { "fail" });
                }
            }
            if let Some(path) = json {
                std::fs::write(&path, serde_json::to_vec_pretty(&r)?).with_context(|| format!("cannot write {}", path.display()))?;
                println!("wrote {}", path.display());
            }
        }
        Job::BenchIpc { frames, size, sink, robot } => {
            if sink {
                sailnav::drive::bench_sink(&robot)?;
            } else {
                let r = sailnav::drive::bench_ipc(frames, size)?;
                println!(
                    "bench-ipc: {} frame sets of 4 x {}x{}x3 = {} bytes, publish -> receiver has it (receiver polls every 50 us like the running daemon): p50 {:.1} us, p99 {:.1} us, max {:.1} us",
                    r.frames, r.size, r.size, r.bytes, r.p50_us, r.p99_us, r.max_us
                );
            }
        }
        Job::BenchRender { size } => {
            let maps = sailnav::sail::MAP_NAMES.iter().map(|m| sailnav::sail::load_map(&dir, m)).collect::<Result<Vec<_>, _>>()?;
            let r = sailnav::render::bench_render(&maps, size);
            println!(
                "bench-render: {} frames at {}x{} on {} threads in {:.3} s: {:.1} frames/s, median {:.2} ms per frame (one thread)",
                r.frames, r.size, r.size, r.threads, r.seconds, r.frames_per_second, r.median_frame_ms
            );
        }
    }
    Ok(())
}

fn print_check(sail: &Sail, gold: &sailnav::dataset::Gold) {
    let mut total = 0;
    for (m, map) in sail.maps.iter().enumerate() {
        let n = sail.instructions[m].len();
        total += n;
        println!("{:>5}: {} nodes, {} edges, {} instructions, {} replay", map.name, map.nodes.len(), map.edges.len(), n, gold.episodes[m].len());
    }
    let ok: usize = gold.episodes.iter().map(Vec::len).sum();
    println!("replay: {ok} of {total} gold action sequences reproduce their path");
    for f in &gold.failures {
        println!("  does not replay: {f}");
    }
}
