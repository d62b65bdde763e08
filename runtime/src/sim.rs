//! `runtime sim`: a simulated robot (camera + base in one process). It renders every node's views
//! once at start; for its pose it publishes the four views on `P/frames` with a sequence number, applies
//! every action it receives on `P/actions`, and answers where it is on `P/sim` (which also
//! teleports it, for `drive`).
//!
//! It follows the daemon's lock-step protocol: while no instruction runs it publishes at the
//! camera rate (`--period-ms`); when one is accepted it makes sure a frame set captured after the
//! acceptance exists, then publishes exactly one new frame set after each action it applied.

use std::time::{Duration, Instant};

use anyhow::{bail, Result};

use crate::ipc::{self, *};
use crate::observe::MapFrames;
use crate::pose::{Heading, Pose};
use crate::sail::Map;
use crate::world;

#[derive(Clone, Debug)]
pub struct SimOptions {
    pub robot: String,
    pub size: u32,
    pub start: Option<Pose>,
    /// Camera period while no instruction runs (0: publish only when needed).
    pub period: Duration,
    /// Publish at most this many frame sets, then stay silent (a camera that hangs; tests).
    pub max_frames: Option<u64>,
}

pub fn run_sim(map: &Map, opts: &SimOptions) -> Result<()> {
    let names = Names::new(&opts.robot)?;
    let node = ipc::node(&format!("sailnav-sim-{}", std::process::id()))?;
    let publisher = frames_publisher(&frames_service(&node, &names)?, opts.size, opts.size)?;
    // Wakes the daemon's listener after each frame set (ipc::wakeup_service).
    let ready = wakeup_service(&node, &names)?.notifier_builder().create().map_err(|e| anyhow::anyhow!("frames-ready notifier: {e:?}"))?;
    let actions = ctx(actions_service(&node, &names)?.subscriber_builder().create(), "actions subscriber")?;
    let status = ctx(status_service(&node, &names)?.subscriber_builder().create(), "status subscriber")?;
    let server = ctx(sim_service(&node, &names)?.server_builder().create(), "sim server")?;
    // Woken by the daemon's actions and status events; `P/sim` requests wait for BASE_FALLBACK.
    let daemon_out = ctx(actions_ready_service(&node, &names)?.listener_builder().create(), "actions-ready listener")?;
    let mut pose = match opts.start {
        Some(p) => p,
        None => {
            let n = &map.nodes[0];
            Pose::new(n.x, n.y, Heading::North)
        }
    };
    if map.node_at(pose.x, pose.y).is_none() {
        bail!("start {pose} is not a node of map {}", map.name);
    }
    // Every node's four directions rendered once, before serving: a step's frame set is then a copy,
    // as a camera's would be. Rendering on demand (20 ms a new pose at 64x64) kept a core busy
    // and the caches full of textures while the daemon stepped.
    let t = Instant::now();
    let frames = MapFrames::rendered(map, opts.size as usize).read()?;
    eprintln!("sim: rendered {} views of map {} in {:.1} s", frames.frames.len(), map.name, t.elapsed().as_secs_f64());
    let mut buf = vec![0u8; 4 * (opts.size * opts.size * 3) as usize];
    let mut seq = 0u64;
    let mut last_pub_ns = 0u64;
    let mut last_pub = Instant::now() - Duration::from_secs(3600);
    let mut busy = false;
    let mut publish_now = true;
    let (mut published, mut applied, mut blocked) = (0u64, 0u64, 0u64);
    eprintln!("sim: robot {:?}, map {}, {}x{} frames, at {pose}", opts.robot, map.name, opts.size, opts.size);
    while node.wait(Duration::ZERO).is_ok() {
        while let Some(req) = ctx(server.receive(), "sim receive")? {
            let r = *req.payload();
            let mut ok = 1;
            if r.op == SimOp::Teleport as u32 {
                match pose_of(r.x, r.y, r.heading) {
                    Ok(p) if map.node_at(p.x, p.y).is_some() => {
                        pose = p;
                        busy = false;
                        publish_now = true;
                    }
                    _ => ok = 0,
                }
            }
            let resp = SimResponse { ok, x: pose.x, y: pose.y, heading: pose.heading.degrees().into(), frames_published: published, actions_applied: applied, blocked_moves: blocked };
            let _ = req.send_copy(resp);
        }
        while let Some(s) = ctx(status.receive(), "status receive")? {
            match s.kind() {
                Some(StatusKind::Accepted) => {
                    busy = true;
                    // Lock-step: one frame set captured after the acceptance, unless the camera
                    // already published one.
                    if last_pub_ns <= s.timestamp_ns {
                        publish_now = true;
                    }
                }
                Some(StatusKind::Finished | StatusKind::Dropped | StatusKind::Shutdown) => busy = false,
                _ => {}
            }
        }
        while let Some(a) = ctx(actions.receive(), "actions receive")? {
            let Some(action) = action_from_u32(a.action) else { continue };
            applied += 1;
            match world::step(map, pose, action) {
                Ok(p) => pose = p,
                Err(_) => blocked += 1,
            }
            // A STOP with last = 0 ends one sentence of a paragraph: the next one needs frames.
            if a.last == 0 {
                publish_now = true;
            } else {
                busy = false;
            }
        }
        if !busy && !opts.period.is_zero() && last_pub.elapsed() >= opts.period {
            publish_now = true;
        }
        if publish_now && opts.max_frames.is_some_and(|m| published >= m) {
            publish_now = false;
        }
        if publish_now {
            publish_now = false;
            frames.pose_into(pose, &mut buf)?;
            seq += 1;
            let h = publish_frames(&publisher, seq, pose.heading.degrees().into(), opts.size, opts.size, &buf)?;
            let _ = ready.notify();
            last_pub_ns = h.timestamp_ns;
            last_pub = Instant::now();
            published += 1;
        }
        // Everything that came is handled: sleep until the daemon publishes again. A notification
        // that came while the loop ran is still pending, so the sleep ends at once.
        let _ = daemon_out.timed_wait(|_| {}, BASE_FALLBACK);
    }
    eprintln!("sim: shutting down; {published} frame sets published, {applied} actions applied ({blocked} blocked moves)");
    Ok(())
}
