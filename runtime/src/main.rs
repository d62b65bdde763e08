//! The `runtime` command: argument parsing and dispatch only; every job is a library function.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use sailnav::eval;
use sailnav::sail::{sail_dir, Sail};
use sailnav::world::Split;

#[derive(Parser)]
#[command(name = "runtime", about = "sailnav: follow route instructions from camera frames")]
struct Cli {
    /// SAIL data directory (default: $SAIL_DIR, else ../shared/sail).
    #[arg(long, global = true)]
    sail: Option<PathBuf>,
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
        #[arg(long, default_value_t = 0)]
        seed: u64,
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
    /// Benchmark: render all node x direction frames of the three maps, multithreaded.
    BenchRender {
        #[arg(long, default_value_t = 224)]
        size: u32,
    },
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    let dir = sail_dir(cli.sail.as_deref());
    match cli.job {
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
        Job::Eval { model, split, beam, heldout, limit, json, draw, all, models } => {
            let sail = Sail::load(&dir)?;
            let split = Split::parse(&split).with_context(|| format!("unknown split {split:?}: use train, dev or test"))?;
            let reports = if all {
                let reports = eval::eval_all(&sail, &models, beam, true)?;
                print!("{}", eval::table(&reports));
                reports
            } else {
                let opts = eval::EvalOptions { model, split, beam, heldout, limit, draw, progress: true };
                let r = eval::eval_model(&sail, &opts)?;
                println!(
                    "{} on {} {:?} ({} episodes, beam {}): success {:.2} %, position only {:.2} %; round p50 {:.2} ms, p99 {:.2} ms; {:.1} s",
                    r.model, r.heldout, r.split, r.episodes_run, r.beam, r.success, r.position_success, r.round_p50_ms, r.round_p99_ms, r.wall_s
                );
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
        Job::Render { map, out, size, augment, seed } => {
            let map = sailnav::sail::load_map(&dir, &map)?;
            let n = sailnav::render::render_map_job(&map, &out, size, augment, seed)?;
            println!("wrote {n} frames of {} at {size}x{size} and labels.json to {}", map.name, out.display());
        }
        Job::Map { map, path, out } => {
            let map = sailnav::sail::load_map(&dir, &map)?;
            let path = path.map(|p| sailnav::sail::parse_path(&p).map_err(|e| anyhow::anyhow!("--path: {e}"))).transpose()?;
            sailnav::draw::map_job(&map, path, &out)?;
            println!("wrote {}", out.display());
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
