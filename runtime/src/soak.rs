//! `runtime bench --soak N`: the robot's step loop (`bench --latency`'s: live frames at the robot's pose, the
//! atlas elsewhere, the receding-horizon beam) for N steps over the test half's episodes, cycling, with the
//! heap's high-water, the resident set, minor page faults and the step's p50 / p99 / max reported per window
//! of 100 000 steps (issue 10 item 9). The loop's own buffers are made before the first step and reused, so a
//! soak of any length runs in the fixed heap.

use std::time::{Duration, Instant};

use anyhow::{bail, Result};

use crate::atlas::Atlas;
use crate::bench::{default_model, peak_rss_mib, proc_status_mib, run_steps, BenchOptions};
use crate::dataset::split_episodes;
use crate::model::{Kind, Model};
use crate::navigator::Navigator;
use crate::observe::MapFrames;
use crate::probe::percentile;
use crate::sail::Sail;
use crate::world::Split;

pub const WINDOW: usize = 100_000;

#[derive(Clone, Debug, serde::Serialize)]
pub struct SoakWindow {
    /// Steps before this window's end.
    pub steps: u64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    /// The heap's high-water since start and what is in use at the window's end, MiB.
    pub heap_high_water_mib: f64,
    pub heap_in_use_mib: f64,
    /// Resident set at the window's end (VmRSS) and its peak so far (VmHWM), MiB.
    pub rss_mib: f64,
    pub peak_rss_mib: f64,
    /// Minor page faults in the window.
    pub minor_faults: u64,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct SoakReport {
    pub model: String,
    pub heldout: String,
    pub beam: usize,
    pub steps: u64,
    pub instructions: u64,
    pub window: usize,
    pub seconds: f64,
    pub heap: crate::heap::HeapReport,
    pub windows: Vec<SoakWindow>,
}

fn ms(sorted: &[Duration], q: f64) -> f64 {
    percentile(sorted, q).as_secs_f64() * 1e3
}

/// Runs the soak: `steps` steps after `opts.warmup` warm-up steps, reported per `window` steps (`WINDOW` from
/// the command line); `progress` gets each window as it ends.
pub fn soak(sail: &Sail, opts: &BenchOptions, steps: u64, window_steps: usize, progress: &mut dyn FnMut(&SoakWindow)) -> Result<SoakReport> {
    if steps == 0 || window_steps == 0 {
        bail!("--soak must be at least 1 step");
    }
    let dir = match &opts.model {
        Some(m) => m.clone(),
        None => default_model(&opts.models_dir)?,
    };
    crate::model::set_threads(opts.threads);
    let manifest = crate::model::Manifest::load(&dir)?;
    let beam = manifest.beam(opts.beam, true);
    let heldout = manifest.fold(opts.heldout.as_deref())?;
    let map = sail.map(heldout)?;
    let episodes = split_episodes(sail, heldout, Split::Test)?;
    let frames = manifest.image.as_ref().filter(|_| manifest.kind == Kind::Vg).map(|img| MapFrames::rendered(map, img.width).read()).transpose()?;
    let mut nav = Navigator::new(Model::load_with(&dir, manifest.clone(), beam)?)?;
    let mut atlas = if beam > 1 && frames.is_some() { Some(Atlas::build(&mut nav.model, map)?) } else { None };
    nav.model.run_every_plan()?;
    let mut window: Vec<Duration> = Vec::with_capacity(window_steps);
    let mut windows: Vec<SoakWindow> = Vec::with_capacity((steps as usize).div_ceil(window_steps));
    let (mut done, mut instructions, mut faults_at) = (0u64, 0u64, crate::heap::minor_faults());
    let total = opts.warmup as u64 + steps;
    let t_start = Instant::now();
    run_steps(&mut nav, &episodes, frames.as_ref(), atlas.as_mut(), map, crate::bench::Pauses::default(), |_, step| {
        instructions += step.first as u64;
        done += 1;
        if done == opts.warmup as u64 {
            faults_at = crate::heap::minor_faults();
        }
        if done > opts.warmup as u64 {
            window.push(step.wall);
            if window.len() == window_steps || done == total {
                window.sort_unstable();
                let h = crate::heap::report();
                let mib = |b: usize| b as f64 / (1 << 20) as f64;
                let faults = crate::heap::minor_faults();
                let w = SoakWindow {
                    steps: done - opts.warmup as u64,
                    p50_ms: ms(&window, 0.5),
                    p99_ms: ms(&window, 0.99),
                    max_ms: ms(&window, 1.0),
                    heap_high_water_mib: mib(h.high_water_since_start),
                    heap_in_use_mib: mib(h.in_use),
                    rss_mib: proc_status_mib("VmRSS:"),
                    peak_rss_mib: peak_rss_mib(),
                    minor_faults: faults - faults_at,
                };
                faults_at = faults;
                progress(&w);
                windows.push(w);
                window.clear();
            }
        }
        Ok(done < total)
    })?;
    Ok(SoakReport {
        model: dir.display().to_string(),
        heldout: heldout.to_string(),
        beam,
        steps,
        instructions,
        window: window_steps,
        seconds: t_start.elapsed().as_secs_f64(),
        heap: crate::heap::report(),
        windows,
    })
}

impl std::fmt::Display for SoakReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "soak {} (beam {}) on {} test, {} steps over {} instructions in {:.0} s; per window of {} steps:", self.model, self.beam, self.heldout, self.steps, self.instructions, self.seconds, self.window)?;
        writeln!(f, "{:>9} {:>8} {:>8} {:>8} {:>11} {:>9} {:>8} {:>9} {:>7}", "steps", "p50 ms", "p99 ms", "max ms", "heap hw MiB", "in use", "RSS MiB", "peak RSS", "faults")?;
        for w in &self.windows {
            writeln!(f, "{:>9} {:>8.3} {:>8.3} {:>8.3} {:>11.2} {:>9.2} {:>8.1} {:>9.1} {:>7}", w.steps, w.p50_ms, w.p99_ms, w.max_ms, w.heap_high_water_mib, w.heap_in_use_mib, w.rss_mib, w.peak_rss_mib, w.minor_faults)?;
        }
        writeln!(f, "{}", self.heap)
    }
}
