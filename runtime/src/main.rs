//! The `runtime` command: argument parsing and dispatch only; every job is a library function.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};

use sailnav::sail::{sail_dir, Sail};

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
