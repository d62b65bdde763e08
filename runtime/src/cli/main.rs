//! The `runtime` command: argument parsing and dispatch only; every job is a library function.

mod args;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Parser;

use args::{Cli, Job};
use sailnav::perturb::{Perturb, Perturbation};
use sailnav::sail::{sail_dir, Sail};
use sailnav::world::Split;
use sailnav::{bench, daemon, drive, eval, paragraph, robustness};

// The fixed-footprint TLSF heap (heap.rs); its region is reserved in `main` once the job is known.
#[global_allocator]
static HEAP: sailnav::heap::FixedHeap = sailnav::heap::FixedHeap::new();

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
        Job::Eval { model, .. } | Job::Atlas { model, .. } | Job::Daemon { model, .. } | Job::Drive { model, .. } | Job::Profile { model, .. } => Sizing::Model(model.clone()),
        Job::Bench { model, .. } => Sizing::Model(model.clone().or_else(|| sailnav::bench::default_model(std::path::Path::new("models")).ok()).unwrap_or_default()),
        Job::Check | Job::Map { .. } | Job::Sim { .. } | Job::BenchIpc { .. } => Sizing::Small,
        // render, worlds, dataset, bench-render, and any job added later: the roomy default.
        _ => Sizing::Offline,
    }
}

fn run(cli: Cli) -> Result<()> {
    sailnav::probe::install_counter(sailnav::heap::counted);
    let dir = sail_dir(cli.sail.as_deref());
    let split = |s: &str| Split::parse(s).with_context(|| format!("unknown split {s:?}: use train, dev or test"));
    let perturbation = |p: Option<String>, seed| p.map(|p| Perturbation::from_arg(&p).map(|k| Perturb::new(k, seed))).transpose();
    match cli.job {
        Job::Bench { latency: _, backbone_only, model, beam, steps, warmup, heldout, threads, no_view_reuse, idle_ms, wait_ms, ipc, spin_us, ort, ort_lib, soak, json } => {
            let mut o = bench::BenchOptions::new();
            (o.model, o.beam, o.steps, o.warmup, o.heldout) = (model, beam, steps, warmup, heldout);
            o.threads = threads.unwrap_or(o.threads);
            (o.view_reuse, o.backbone_only, o.ort, o.ort_lib) = (!no_view_reuse, backbone_only, ort, ort_lib);
            o.spin = spin_us.map_or(o.spin, std::time::Duration::from_micros);
            for (flag, ms) in [("--idle-ms", idle_ms), ("--wait-ms", wait_ms)] {
                if !(0.0..=60_000.0).contains(&ms) {
                    anyhow::bail!("{flag} {ms}: give 0 to 60000 ms");
                }
            }
            o.pauses = bench::Pauses { instruction: std::time::Duration::from_secs_f64(idle_ms / 1e3), step: std::time::Duration::from_secs_f64(wait_ms / 1e3) };
            if let Some(n) = soak {
                let r = sailnav::soak::soak(&Sail::load(&dir)?, &o, n, sailnav::soak::WINDOW, &mut |w| {
                    eprintln!("soak: {} steps, p99 {:.3} ms, heap high-water {:.2} MiB, RSS {:.1} MiB, {} faults", w.steps, w.p99_ms, w.heap_high_water_mib, w.rss_mib, w.minor_faults)
                })?;
                return report(&r, json.as_deref());
            }
            match ipc {
                true => report(&bench::bench_ipc(&dir, &o)?, json.as_deref())?,
                false => report(&bench::bench_latency(&Sail::load(&dir)?, &o)?, json.as_deref())?,
            }
        }
        Job::Check => {
            let sail = Sail::load(&dir)?;
            print!("{}", sailnav::dataset::gold(&sail).summary(&sail));
        }
        Job::Dataset { out } => {
            let sail = Sail::load(&dir)?;
            print!("{}", sailnav::dataset::write_dataset(&sail, &out)?.summary(&sail));
            println!("wrote {}", out.display());
        }
        Job::Eval { model, split: s, beam, heldout, limit, json, draw, all, models, frames, perturb, seed, paragraphs } => {
            let (split, sail) = (split(&s)?, Sail::load(&dir)?);
            if paragraphs {
                anyhow::ensure!(frames.is_none() && perturb.is_none() && draw.is_none(), "--paragraphs runs on the renderer's clean frames: it takes no --frames, --perturb or --draw");
                let reports = match all {
                    true => paragraph::eval_paragraphs_all(&sail, &models, split, beam)?,
                    false => paragraph::eval_paragraphs(&sail, &paragraph::ParagraphOptions { model, split, beam, heldout, limit })?,
                };
                print!("{}", paragraph::table(&reports));
                return write_json(&reports, json.as_deref());
            }
            let perturb = perturbation(perturb, seed)?;
            if all {
                let reports = eval::eval_all(&sail, &models, beam, true, frames.as_deref(), perturb)?;
                print!("{}", eval::table(&reports));
                return write_json(&reports, json.as_deref());
            }
            let opts = eval::EvalOptions { model, split, beam, heldout, limit, attention: draw.is_some(), progress: true, frames, perturb };
            let r = eval::eval_model(&sail, &opts)?;
            if let Some(d) = &draw {
                sailnav::report::draw_episodes(&sail, d, &r)?;
                println!("wrote a picture and an attention page per episode to {}", d.display());
            }
            report(&r, None)?;
            write_json(&[r], json.as_deref())?;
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
            let perturb = perturbation(perturb, seed)?;
            let map = sailnav::sail::load_map(&dir, &map)?;
            let n = sailnav::render::render_map_job_with(&map, &out, size, augment, seed, perturb)?;
            let how = perturb.map_or(String::new(), |p| format!(", perturbed: {}", p.label()));
            println!("wrote {n} frames of {} at {size}x{size}{how} and labels.json to {}", map.name, out.display());
        }
        Job::Robustness { models, beam, split: s, seed, frames, limit, json } => {
            let o = robustness::RobustnessOptions { models, beam, split: split(&s)?, seed, frames, limit, progress: true };
            report(&robustness::robustness(&Sail::load(&dir)?, &o)?, json.as_deref())?;
        }
        Job::Worlds { seed, count, views, size, out } => {
            report(&sailnav::worlds::worlds_job(&sailnav::worlds::WorldsOptions { seed, count, views, size, out })?, None)?;
        }
        Job::Map { map, path, out } => {
            let map = sailnav::sail::load_map(&dir, &map)?;
            let path = path.map(|p| sailnav::sail::parse_path(&p).map_err(|e| anyhow::anyhow!("--path: {e}"))).transpose()?;
            sailnav::draw::map_job(&map, path, &out)?;
            println!("wrote {}", out.display());
        }
        Job::Daemon { model, map, atlas, robot, beam, size, max_frame_age_ms, frame_timeout_ms, spin_us, idle_spin_ms, quiet } => {
            let mut o = daemon::DaemonOptions::new(model);
            o.map = map.map(|m| daemon::load_map(&dir, &m)).transpose()?;
            (o.atlas, o.robot, o.beam, o.frame_size, o.log_steps) = (atlas, robot, beam, size, !quiet);
            o.max_frame_age = std::time::Duration::from_millis(max_frame_age_ms);
            o.frame_timeout = std::time::Duration::from_millis(frame_timeout_ms);
            o.spin = std::time::Duration::from_micros(spin_us);
            o.idle_spin = std::time::Duration::from_millis(idle_spin_ms);
            daemon::run_daemon(&o)?;
        }
        Job::Sim { map, robot, size, start, period_ms, max_frames } => {
            let map = sailnav::sail::load_map(&dir, &map)?;
            let start = start.map(|s| sailnav::sail::parse_path(&format!("[({s})]")).map_err(|e| anyhow::anyhow!("--start: {e}"))).transpose()?.map(|p| p[0]);
            let o = sailnav::sim::SimOptions { robot, size, start, period: std::time::Duration::from_millis(period_ms), max_frames };
            sailnav::sim::run_sim(&map, &o)?;
        }
        Job::Split { text: Some(t), .. } => {
            for (k, s) in paragraph::sentences(&t).enumerate() {
                println!("{}\t{s}", k + 1);
            }
        }
        Job::Split { text: None, verbose } => {
            let all = paragraph::load_all(&Sail::load(&dir)?)?;
            print!("{}", paragraph::splitter_report(&all));
            for p in all.iter().flatten().filter(|p| verbose && !p.gold_gaps && !p.split_matches_gold()) {
                println!("{} {}: SAIL {:?}\n  splitter {:?}", p.map, p.id, p.gold.iter().map(|g| &g.1).collect::<Vec<_>>(), p.split);
            }
        }
        Job::Drive { model, map, split: s, beam, atlas, heldout, limit, robot, compare, json, logs, paragraphs } => {
            let o = drive::DriveOptions { sail: dir.clone(), model, map, split: split(&s)?, beam, atlas, heldout, limit, robot, logs, progress: true, paragraphs, spin: sailnav::ipc::FRAMES_SPIN };
            let r = drive::drive(&o)?;
            print!("{r}");
            if compare {
                print!("{}", drive::compare(&o, &r)?);
            }
            write_json(&r, json.as_deref())?;
        }
        Job::BenchIpc { sink: true, robot, spin_us, .. } => bench::handoff_sink(&robot, std::time::Duration::from_micros(spin_us))?,
        Job::BenchIpc { frames, size, spin_us, json, .. } => report(&bench::bench_handoff(frames, size, std::time::Duration::from_micros(spin_us))?, json.as_deref())?,
        Job::Fuzz { cases, seed, target, model, json } => {
            let r = sailnav::fuzz::fuzz(&target, cases, seed, &dir, &model, &mut |t| eprintln!("fuzz {}: {} cases, {} failures ({:.1} s)", t.target, t.cases, t.failures, t.seconds))?;
            report(&r, json.as_deref())?;
            if r.failures() > 0 {
                anyhow::bail!("{} fuzz cases failed (the first failure of each target is above)", r.failures());
            }
        }
        Job::Profile { model, graph, rows, tokens, runs, json } => report(&bench::profile(&model, graph.as_deref(), rows, tokens, runs)?, json.as_deref())?,
        Job::BenchRender { size } => {
            let maps = sailnav::sail::MAP_NAMES.iter().map(|m| sailnav::sail::load_map(&dir, m)).collect::<Result<Vec<_>, _>>()?;
            report(&sailnav::render::bench_render(&maps, size), None)?;
        }
    }
    Ok(())
}

/// Prints a report, and writes it as JSON where `--json` asks.
fn report<R: std::fmt::Display + serde::Serialize>(r: &R, json: Option<&Path>) -> Result<()> {
    print!("{r}");
    write_json(r, json)
}

fn write_json<R: serde::Serialize + ?Sized>(r: &R, json: Option<&Path>) -> Result<()> {
    if let Some(path) = json {
        std::fs::write(path, serde_json::to_vec_pretty(r)?).with_context(|| format!("cannot write {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
