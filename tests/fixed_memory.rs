//! Fixed memory: a counting global allocator runs 10 000 navigator steps and shows that the
//! runtime's own code allocates nothing in the steady-state loop and that total allocations per
//! step (tract's included) do not grow.

use std::path::Path;

use sailnav::atlas::Atlas;
use sailnav::beam::World;
use sailnav::model::{Kind, Model};
use sailnav::navigator::Navigator;
use sailnav::observe::{Live, Observer};
use sailnav::probe::{counted as counter, live_bytes};
use sailnav::sail::{sail_dir, Sail};
use sailnav::world::Pose;

#[global_allocator]
static A: sailnav::probe::Counting = sailnav::probe::Counting;

const STEPS: usize = 10_000;
const WARMUP: usize = 50;

/// Runs `STEPS` rounds, restarting the instruction whenever the beam is done, and returns per
/// round (total allocations, tract's allocations, plan rung). Checks that the heap does not grow.
fn run(nav: &mut Navigator, world: World, obs: &mut dyn Observer, start: Pose) -> Vec<(u64, u64, usize)> {
    let texts = ["go forward to the chair and turn left", "turn right and walk down the brick hall to the lamp", "face the easel"];
    let mut out = Vec::with_capacity(STEPS);
    let mut k = 0;
    nav.begin(texts[0], start).unwrap();
    let mut live_after_warmup = 0;
    while out.len() < STEPS {
        if out.len() == WARMUP {
            live_after_warmup = live_bytes();
        }
        let (a0, _) = counter();
        let done = nav.round(world, obs).unwrap();
        let (a1, _) = counter();
        out.push((a1 - a0, nav.stats().tract_allocs.0, nav.stats().rung));
        if done {
            k += 1;
            nav.begin(texts[k % texts.len()], start).unwrap();
        }
    }
    let grown = live_bytes() - live_after_warmup;
    eprintln!("  heap in use grew by {grown} bytes over {} rounds", STEPS - WARMUP);
    assert!(grown < 64 * 1024, "the heap grew by {grown} bytes over {STEPS} rounds");
    out
}

fn report(label: &str, rounds: &[(u64, u64, usize)]) {
    let steady = &rounds[WARMUP..];
    let own: Vec<u64> = steady.iter().map(|(t, tr, _)| t - tr).collect();
    let total: Vec<u64> = steady.iter().map(|(t, _, _)| *t).collect();
    let max_own = *own.iter().max().unwrap();
    eprintln!(
        "{label}: {} steady rounds: own allocations max {max_own}; total per round min {} max {} mean {:.1}",
        steady.len(),
        total.iter().min().unwrap(),
        total.iter().max().unwrap(),
        total.iter().sum::<u64>() as f64 / total.len() as f64
    );
    assert_eq!(max_own, 0, "{label}: the runtime's own code allocated in the step loop");
    // tract's allocations per round are constant up to a few from its thread pool: they must
    // not trend upwards.
    let n = steady.len() / 4;
    let first = total[..n].iter().sum::<u64>() as f64 / n as f64;
    let last = total[total.len() - n..].iter().sum::<u64>() as f64 / n as f64;
    assert!(last <= first * 1.01 + 1.0, "{label}: allocations per round grow: first quarter {first:.1}, last quarter {last:.1}");
    // Each rung of the batch ladder is its own plan with its own allocation count; within a rung
    // the count is constant up to a few from tract's thread pool.
    let mut rungs: Vec<usize> = steady.iter().map(|r| r.2).collect();
    rungs.sort();
    rungs.dedup();
    for rung in rungs {
        let at: Vec<u64> = steady.iter().filter(|r| r.2 == rung).map(|r| r.0).collect();
        let (min, max) = (*at.iter().min().unwrap(), *at.iter().max().unwrap());
        eprintln!("  rung {rung}: {} rounds, {min}..={max} allocations per round", at.len());
        assert!(max - min <= 16, "{label}: allocations per round at rung {rung} vary from {min} to {max}");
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

#[test]
fn steady_state_loop_allocates_nothing_of_its_own() {
    sailnav::probe::install();
    let sail = Sail::load(&sail_dir(None)).unwrap();
    let map = sail.map("jelly").unwrap();
    let start = Pose::new(18, 19, 90);

    let vg = first_model(Kind::Vg).expect("models/ holds no visually grounded model");
    // Greedy on live frames: the robot's loop (backbone every step).
    let mut nav = Navigator::new(Model::load(&vg, 1).unwrap()).unwrap();
    let size = nav.model.image().unwrap().width as u32;
    let views = sailnav::render::render_pose(map, start, size);
    let mut live = Live { frames: views.concat() };
    // The same frames every step would be reused without a backbone run: measure the worst
    // case, the backbone on every step, and then the reusing path.
    nav.model.set_view_reuse(false);
    report("vg greedy, live frames, backbone every step", &run(&mut nav, World::Unknown, &mut live, start));
    nav.model.set_view_reuse(true);
    report("vg greedy, live frames, views reused", &run(&mut nav, World::Unknown, &mut live, start));

    // Beam of 10 over the atlas: the paper's offline decoding.
    let mut nav = Navigator::new(Model::load(&vg, 10).unwrap()).unwrap();
    let mut atlas = Atlas::build(&mut nav.model, map).unwrap();
    report("vg beam 10, atlas", &run(&mut nav, World::Known(map), &mut atlas, start));

    let lo = first_model(Kind::Lo).expect("models/ holds no language-only model");
    let mut nav = Navigator::new(Model::load(&lo, 10).unwrap()).unwrap();
    report("lo beam 10", &run(&mut nav, World::Known(map), &mut sailnav::eval::Blind, start));
}
