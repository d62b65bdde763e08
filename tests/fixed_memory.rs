//! Fixed memory, on the runtime binary's own allocator: the TLSF heap (`sailnav::heap`) over a
//! region reserved and faulted in at start. 10 000 navigator rounds per mode (greedy on a camera's
//! frames and on frames that never change, beam 10 over the atlas alone and with a camera at the
//! start pose, language-only beam 10) after a warm-up; in the steady rounds:
//! - the region's high-water mark (bytes in use at most) and its furthest offset reached do not
//!   move;
//! - the runtime's own code allocates nothing;
//! - tract allocates the same number of blocks in every round of the same batch-ladder rungs
//!   (the decoder's, and the head's or none when every head output was cached);
//! - no round (nor the encoder run of a new instruction between rounds) takes a minor page fault
//!   (`getrusage`).
//!
//! No test harness (`harness = false`): the allocation and page-fault counts are the process's, and
//! libtest's own threads allocate (its "has been running for over 60 seconds" notice landed inside
//! a measured round once), so this runs alone on the main thread.

use std::path::Path;

use sailnav::atlas::Atlas;
use sailnav::beam::World;
use sailnav::heap::{self, FixedHeap};
use sailnav::model::{Kind, Model};
use sailnav::navigator::Navigator;
use sailnav::observe::{Live, Observation, Observer};
use sailnav::sail::{sail_dir, Sail};
use sailnav::pose::{Heading, Pose};

#[global_allocator]
static HEAP: FixedHeap = FixedHeap::new();

/// Steady rounds per mode, as issue 10 asks (10–15 s per mode on this 2-core machine).
const STEPS: usize = 10_000;
/// Rounds before the steady window: enough for every instruction below to run to its end at least
/// twice in every mode (a beam episode is at most 30 rounds).
const WARMUP: usize = 300;

#[derive(Clone, Copy)]
struct Round {
    /// All allocations in the round, and tract's part of them.
    total: u64,
    tract: u64,
    /// The decoder's rung and the head's (None: every head output came from the cache).
    rung: (usize, Option<usize>),
    /// Minor page faults from the end of the previous round to the end of this one (the encoder
    /// run of a new instruction included).
    faults: u64,
}

/// A camera: its frames at `pose` are never twice the same (one byte moves per observation, as sensor
/// noise moves them), so neither view reuse nor the head cache serves them, as on a robot. Elsewhere
/// the atlas, if any, imagines the pose.
struct Camera<'a> {
    pose: Pose,
    frames: Vec<u8>,
    n: u8,
    atlas: Option<&'a mut Atlas>,
}

impl Observer for Camera<'_> {
    fn observe(&mut self, pose: Pose) -> anyhow::Result<Observation<'_>> {
        match self.atlas.as_deref_mut() {
            Some(a) if pose != self.pose => a.observe(pose),
            _ => {
                self.n = self.n.wrapping_add(1);
                self.frames[0] = self.n;
                Ok(Observation::Frames(&self.frames))
            }
        }
    }
}

/// Runs WARMUP + STEPS rounds, restarting the instruction whenever the beam is done. Returns the
/// steady rounds; asserts that the heap's high-water mark and furthest offset do not move in them.
fn run(label: &str, nav: &mut Navigator, world: World, obs: &mut dyn Observer, start: Pose) -> Vec<Round> {
    let texts = ["go forward to the chair and turn left", "turn right and walk down the brick hall to the lamp", "face the easel"];
    let mut out = Vec::with_capacity(WARMUP + STEPS);
    let mut k = 0;
    nav.begin(texts[0], start).unwrap();
    // The load's peak is far above the loop's: measure the loop's own high-water from here.
    heap::reset_high_water();
    let mut warm = heap::report();
    let mut faults = heap::minor_faults();
    while out.len() < WARMUP + STEPS {
        if out.len() == WARMUP {
            warm = heap::report();
        }
        let (a0, _) = heap::counted();
        let done = nav.round(world, obs).unwrap();
        let (a1, _) = heap::counted();
        let st = nav.stats();
        if done {
            k += 1;
            nav.begin(texts[k % texts.len()], start).unwrap();
        }
        let f = heap::minor_faults();
        out.push(Round { total: a1 - a0, tract: st.tract_allocs.0, rung: (st.rung, st.head_rung), faults: f - faults });
        faults = heap::minor_faults();
    }
    let end = heap::report();
    eprintln!(
        "{label}: loop high-water {} bytes after warm-up, {} at the end; furthest offset {} -> {}; {} instructions",
        warm.high_water, end.high_water, warm.region_top, end.region_top, k
    );
    assert_eq!(end.high_water, warm.high_water, "{label}: the heap's high-water mark moved over {STEPS} steady rounds");
    assert_eq!(end.region_top, warm.region_top, "{label}: the heap's furthest offset moved over {STEPS} steady rounds (fragmentation)");
    out.split_off(WARMUP)
}

fn check(label: &str, steady: &[Round]) {
    let own_max = steady.iter().map(|r| r.total - r.tract).max().unwrap();
    let faults: u64 = steady.iter().map(|r| r.faults).sum();
    let faulting = steady.iter().filter(|r| r.faults > 0).count();
    eprintln!("{label}: {} steady rounds: own allocations at most {own_max}; {faults} minor page faults in {faulting} rounds", steady.len());
    assert_eq!(own_max, 0, "{label}: the runtime's own code allocated in the step loop");
    assert_eq!(faults, 0, "{label}: {faulting} of {} steady rounds took minor page faults ({faults} in all)", steady.len());
    // Each rung of the batch ladder is its own plan; within a pair of rungs (decoder, head) tract's
    // count is exact.
    let mut rungs: Vec<(usize, Option<usize>)> = steady.iter().map(|r| r.rung).collect();
    rungs.sort();
    rungs.dedup();
    for rung in rungs {
        let at: Vec<u64> = steady.iter().filter(|r| r.rung == rung).map(|r| r.tract).collect();
        let (min, max) = (*at.iter().min().unwrap(), *at.iter().max().unwrap());
        let (d, h) = rung;
        let h = h.map_or("none".to_string(), |h| h.to_string());
        eprintln!("  rungs decoder {d} head {h}: {} rounds, tract allocates {min}..={max} blocks per round", at.len());
        assert_eq!(min, max, "{label}: tract's allocations per round at rungs decoder {d} head {h} vary from {min} to {max}");
    }
}

fn first_model(kind: Kind) -> Option<std::path::PathBuf> {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let mut dirs: Vec<_> = std::fs::read_dir(models).ok()?.flatten().map(|e| e.path()).filter(|p| p.join("manifest.json").exists()).collect();
    dirs.sort();
    dirs.into_iter().find(|d| {
        let n = d.file_name().unwrap().to_string_lossy().to_string();
        n.starts_with(match kind {
            Kind::Vg => "vg-",
            Kind::Lo => "lo-",
        })
    })
}

fn main() {
    steady_state_loop_has_a_fixed_footprint();
    a_soak_holds_its_high_water_and_takes_no_faults_after_its_first_window();
    eprintln!("fixed_memory: ok");
}

/// `runtime bench --soak` in small: the robot's loop (vg-jelly, live frames and the atlas, beam 10) over
/// six windows of 500 steps; after the first window the heap's high-water and the peak RSS do not move and
/// no window takes a minor page fault. (The README's soak is 1 000 000 steps in windows of 100 000.)
fn a_soak_holds_its_high_water_and_takes_no_faults_after_its_first_window() {
    let sail = Sail::load(&sail_dir(None)).unwrap();
    let mut o = sailnav::bench::BenchOptions::new();
    o.model = Some(first_model(Kind::Vg).unwrap());
    let r = sailnav::soak::soak(&sail, &o, 3_000, 500, &mut |_| {}).unwrap();
    assert_eq!(r.windows.len(), 6);
    assert_eq!(r.windows.last().unwrap().steps, 3_000);
    let first = &r.windows[0];
    for w in &r.windows[1..] {
        assert_eq!(w.heap_high_water_mib, first.heap_high_water_mib, "soak: the heap's high-water moved: {:?}", r.windows);
        assert_eq!(w.peak_rss_mib, first.peak_rss_mib, "soak: the peak RSS moved: {:?}", r.windows);
        assert_eq!(w.minor_faults, 0, "soak: minor page faults: {:?}", r.windows);
        assert!(0.0 < w.p50_ms && w.p50_ms <= w.p99_ms && w.p99_ms <= w.max_ms, "{w:?}");
    }
}

fn steady_state_loop_has_a_fixed_footprint() {
    // What the runtime binary reserves for a vg model (heap::default_bytes), with room to spare.
    // Room for a failing assertion's backtrace too (RUST_BACKTRACE=1 reads the debug info).
    heap::reserve(&HEAP, 384 << 20, false).unwrap();
    sailnav::probe::install_counter(heap::counted);
    let sail = Sail::load(&sail_dir(None)).unwrap();
    let map = sail.map("jelly").unwrap();
    let start = Pose::new(18, 19, Heading::East);

    let vg = first_model(Kind::Vg).expect("models/ holds no visually grounded model");
    // Greedy on live frames: the robot's loop (backbone every step).
    let mut nav = Navigator::new(Model::load(&vg, 1).unwrap()).unwrap();
    let size = nav.model.image().unwrap().width as u32;
    let views = sailnav::render::render_pose(map, start, size);
    // A camera's frames differ every step: the backbone and the head run on every step, the worst
    // case. The same frames every step are reused without a backbone run, and their head output
    // comes from the cache: the best case.
    let mut camera = Camera { pose: start, frames: views.concat(), n: 0, atlas: None };
    let l = "vg greedy, a camera, backbone and head every round";
    check(l, &run(l, &mut nav, World::Unknown, &mut camera, start));
    let mut live = Live { frames: views.concat() };
    let l = "vg greedy, the same frames, views reused";
    check(l, &run(l, &mut nav, World::Unknown, &mut live, start));
    drop(nav);

    // Beam of 10 over the atlas: the paper's offline decoding; then the robot's, a camera at the
    // start pose and the atlas imagining the rest (the head runs in the rounds that reach the start).
    let mut nav = Navigator::new(Model::load(&vg, 10).unwrap()).unwrap();
    let mut atlas = Atlas::build(&mut nav.model, map).unwrap();
    let l = "vg beam 10, atlas";
    check(l, &run(l, &mut nav, World::Known(map), &mut atlas, start));
    let mut camera = Camera { pose: start, frames: views.concat(), n: 0, atlas: Some(&mut atlas) };
    let l = "vg beam 10, a camera at the start, atlas elsewhere";
    let steady = run(l, &mut nav, World::Known(map), &mut camera, start);
    check(l, &steady);
    assert!(steady.iter().any(|r| r.rung.1.is_some()) && steady.iter().any(|r| r.rung.1.is_none()), "{l}: expected rounds with and without a head run");
    drop((nav, atlas));

    let lo = first_model(Kind::Lo).expect("models/ holds no language-only model");
    let mut nav = Navigator::new(Model::load(&lo, 10).unwrap()).unwrap();
    let l = "lo beam 10";
    check(l, &run(l, &mut nav, World::Known(map), &mut sailnav::observe::Blind, start));
    eprintln!("{}", heap::report());
}
