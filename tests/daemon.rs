//! Multi-process end-to-end tests of `runtime daemon` over iceoryx2: the daemon (and `runtime
//! sim`) run as separate processes (CARGO_BIN_EXE_runtime); the test process is the operator and,
//! where a test needs a camera it controls, the camera. Every test has its own robot prefix
//! (pid + counter), so tests run in parallel without seeing each other; children get SIGTERM
//! (then SIGKILL) when the test ends, pass or fail. No timing assertions: timeouts are generous.
//!
//! The model is the committed language-only `models/lo-grid` on map grid (fast, always there):
//! it never looks at frames, but the daemon checks and answers frame sets exactly the same way.
//! `vg_daemon_with_atlas_drives_the_sim` also runs a visually grounded model when one exists.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::service::port_factory::PortFactory as _;
use sailnav::drive::Proc;
use sailnav::ipc::*;
use sailnav::sail::sail_dir;
use sailnav::pose::{Heading, Pose};

static COUNTER: AtomicUsize = AtomicUsize::new(0);
const T: Duration = Duration::from_secs(60);
const SIZE: u32 = 16;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn exe() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_runtime"))
}

fn robot(test: &str) -> String {
    format!("sailnav-test-{}-{}-{test}", std::process::id(), COUNTER.fetch_add(1, Ordering::SeqCst))
}

fn sail() -> String {
    let d = sail_dir(None);
    if d.is_absolute() { d } else { std::env::current_dir().unwrap().join(d) }.display().to_string()
}

fn log_path(robot: &str, what: &str) -> PathBuf {
    let dir = std::env::temp_dir().join("sailnav-daemon-tests");
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(format!("{robot}-{what}.log"))
}

struct Daemon {
    proc: Proc,
    log: PathBuf,
}

/// The daemon's command line for `model` on `map` under `robot`.
fn daemon_args(robot: &str, model: &str, map: &str, extra: &[&str]) -> Vec<String> {
    let model = root().join(model).display().to_string();
    let mut args: Vec<String> = vec!["--sail".into(), sail(), "daemon".into(), "--model".into(), model, "--map".into(), map.into(), "--robot".into(), robot.into(), "--size".into(), SIZE.to_string()];
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

fn daemon(robot: &str, model: &str, map: &str, extra: &[&str]) -> Daemon {
    let n = COUNTER.fetch_add(1, Ordering::SeqCst);
    let log = log_path(robot, &format!("daemon{n}"));
    Daemon { proc: Proc::spawn_exe(&exe(), "daemon", &daemon_args(robot, model, map, extra), Some(&log)).unwrap(), log }
}

fn sim(robot: &str, map: &str, extra: &[&str]) -> Proc {
    let mut args: Vec<String> = vec!["--sail".into(), sail(), "sim".into(), "--map".into(), map.into(), "--robot".into(), robot.into()];
    if !extra.contains(&"--size") {
        args.extend(["--size".into(), SIZE.to_string()]);
    }
    args.extend(extra.iter().map(|s| s.to_string()));
    let n = COUNTER.fetch_add(1, Ordering::SeqCst);
    Proc::spawn_exe(&exe(), "sim", &args, Some(&log_path(robot, &format!("sim{n}")))).unwrap()
}

fn operator(robot: &str) -> Operator {
    Operator::new(robot, &format!("sailnav-test-op-{}-{}", std::process::id(), COUNTER.fetch_add(1, Ordering::SeqCst))).unwrap()
}

/// Waits for the READY event of a daemon started after `after_ns`.
fn wait_ready(op: &Operator, d: &mut Daemon, seen: &mut Vec<StatusMsg>, after_ns: u64) {
    let r = op.wait_status(seen, Duration::from_secs(120), |s| s.kind() == Some(StatusKind::Ready) && s.timestamp_ns >= after_ns);
    if let Err(e) = r {
        panic!("daemon not ready: {e:#}; alive {}; log:\n{}", d.proc.alive(), std::fs::read_to_string(&d.log).unwrap_or_default());
    }
}

/// A start pose and an instruction of map grid.
fn grid_episode() -> (String, Pose) {
    let sail = sailnav::sail::Sail::load(&sail_dir(None)).unwrap();
    let ep = &sailnav::dataset::gold(&sail).episodes[0][0];
    (ep.text.clone(), ep.start)
}

/// A grid episode on which lo-grid's greedy decode takes at least `min` actions (the daemon runs
/// with `--beam 1` where a test needs the instruction to last: greedy on the robot is exactly the
/// offline greedy decode).
fn long_grid_episode(min: usize) -> (String, Pose) {
    use sailnav::beam::World;
    let sail = sailnav::sail::Sail::load(&sail_dir(None)).unwrap();
    let model = sailnav::model::Model::load(&root().join("models/lo-grid"), 1).unwrap();
    let mut nav = sailnav::navigator::Navigator::new(model).unwrap();
    let map = sail.map("grid").unwrap();
    for ep in &sailnav::dataset::gold(&sail).episodes[0] {
        let d = nav.decode(&ep.text, ep.start, World::Known(map), &mut sailnav::observe::Blind).unwrap();
        if d.actions.len() >= min {
            return (ep.text.clone(), ep.start);
        }
    }
    panic!("no grid episode takes {min} greedy actions");
}

fn frames(fill: u8) -> Vec<u8> {
    vec![fill; 4 * SIZE as usize * SIZE as usize * 3]
}

fn header(seq: u64) -> FrameHeader {
    FrameHeader { sequence: seq, timestamp_ns: now_ns(), layout_version: LAYOUT_VERSION, heading: HEADING_UNKNOWN, width: SIZE, height: SIZE }
}

fn wait_action(op: &Operator, acts: &mut Vec<ActionMsg>, seq: u64) -> ActionMsg {
    let t0 = Instant::now();
    loop {
        op.drain_actions(acts).unwrap();
        if let Some(a) = acts.iter().find(|a| a.frame_sequence == seq) {
            return *a;
        }
        assert!(t0.elapsed() < T, "no action for frame set {seq}");
        std::thread::sleep(Duration::from_micros(200));
    }
}

fn wait_rejection(op: &Operator, seen: &mut Vec<StatusMsg>, seq: u64, why: Refusal) -> StatusMsg {
    let from = seen.len();
    let s = op.wait_status_from(seen, from, T, |s| s.kind() == Some(StatusKind::FrameRejected) && s.frame_sequence == seq).unwrap();
    assert_eq!(Refusal::from_u32(s.code), Some(why), "frame set {seq}: {}", s.message());
    s
}

/// Every action answers a distinct frame set, and the answered frame sets are exactly `valid`.
fn assert_one_action_per_valid_frame(acts: &[ActionMsg], id: u64, valid: &[u64]) {
    let mut seqs: Vec<u64> = acts.iter().filter(|a| a.instruction_id == id).map(|a| a.frame_sequence).collect();
    let n = seqs.len();
    seqs.sort_unstable();
    seqs.dedup();
    assert_eq!(n, seqs.len(), "an action was emitted twice for one frame set: {acts:?}");
    let mut v = valid.to_vec();
    v.sort_unstable();
    assert_eq!(seqs, v, "actions do not answer exactly the valid frame sets");
}

/// A daemon under a fresh robot prefix and the operator that watched it come up: the set-up the
/// tests share.
struct Rig {
    // Dropped first: the daemon gets SIGTERM while the operator still exists, as with locals.
    d: Daemon,
    op: Operator,
    seen: Vec<StatusMsg>,
    robot: String,
}

impl Rig {
    /// The daemon just started (not waited for: start-up tests).
    fn spawn(test: &str, model: &str, map: &str, extra: &[&str]) -> Rig {
        let robot = robot(test);
        let op = operator(&robot);
        let d = daemon(&robot, model, map, extra);
        Rig { d, op, seen: Vec::new(), robot }
    }

    /// A ready daemon.
    fn new(test: &str, model: &str, map: &str, extra: &[&str]) -> Rig {
        let t0 = now_ns();
        let mut rig = Rig::spawn(test, model, map, extra);
        wait_ready(&rig.op, &mut rig.d, &mut rig.seen, t0);
        rig
    }

    /// `runtime sim` on `map` at `start` (and `extra` arguments), once it serves.
    fn sim(&self, map: &str, start: Pose, extra: &[&str]) -> Proc {
        let pose = format!("{},{},{}", start.x, start.y, start.heading);
        let mut args = vec!["--start", &pose];
        args.extend_from_slice(extra);
        let s = sim(&self.robot, map, &args);
        wait_for_server(&self.op.node, &sim_service(&self.op.node, &self.op.names).unwrap(), T, "sim").unwrap();
        s
    }

    /// A camera the test controls (see `lock_step`).
    fn camera(&self) -> FramesPublisher {
        frames_publisher(&self.op.frames, SIZE, SIZE).unwrap()
    }

    /// Starts `text` at `start`, which must be accepted; its instruction id.
    fn start(&self, text: &str, start: Pose) -> u64 {
        let resp = self.op.start(text, Some(start), T).unwrap();
        assert_eq!(resp.accepted, 1, "{}", resp.message());
        resp.instruction_id
    }

    /// Waits for instruction `id` to end, which must be FINISHED (not DROPPED).
    fn finished(&mut self, id: u64, timeout: Duration) -> StatusMsg {
        let end = self.op.wait_status(&mut self.seen, timeout, |s| s.instruction_id == id && matches!(s.kind(), Some(StatusKind::Finished | StatusKind::Dropped))).unwrap();
        assert_eq!(end.kind(), Some(StatusKind::Finished), "{}", end.message());
        end
    }

    /// The SENTENCE events of instruction `id` seen so far.
    fn sentences(&self, id: u64) -> Vec<&StatusMsg> {
        self.seen.iter().filter(|s| s.instruction_id == id && s.kind() == Some(StatusKind::Sentence)).collect()
    }

    /// Asks STATE until `pred` holds for the answer (once the server exists), reading status
    /// events into `seen` meanwhile, as a client that listens does.
    fn state_until(&mut self, pred: impl Fn(&InstructionResponse) -> bool) -> InstructionResponse {
        let t0 = Instant::now();
        loop {
            self.op.drain_status(&mut self.seen).unwrap();
            if self.op.instruction.dynamic_config().number_of_servers() > 0 {
                let r = self.op.state(T).unwrap();
                assert_eq!(r.accepted, 1, "STATE is always answered: {}", r.message());
                if pred(&r) {
                    return r;
                }
            }
            assert!(t0.elapsed() < Duration::from_secs(180) && self.d.proc.alive(), "no such STATE answer; log:\n{}", std::fs::read_to_string(&self.d.log).unwrap_or_default());
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

/// Publishes lock-step frame sets (a camera the test controls) until `until` says stop, given
/// each action; returns the actions.
fn lock_step(op: &Operator, camera: &FramesPublisher, seq: &mut u64, acts: &mut Vec<ActionMsg>, mut until: impl FnMut(&ActionMsg) -> bool) -> Vec<ActionMsg> {
    let good = frames(100);
    let mut mine = Vec::new();
    loop {
        *seq += 1;
        publish_frames_with(camera, header(*seq), &good).unwrap();
        let a = wait_action(op, acts, *seq);
        mine.push(a);
        if until(&a) {
            return mine;
        }
        assert!(mine.len() < 200, "no end after 200 actions");
    }
}

#[test]
fn sim_and_daemon_run_an_instruction_to_the_end() {
    let mut rig = Rig::new("e2e", "models/lo-grid", "grid", &[]);
    let ready = rig.seen.iter().find(|s| s.kind() == Some(StatusKind::Ready)).unwrap();
    assert_eq!(Mode::from_u32(ready.code), Some(Mode::RecedingHorizon), "{}", ready.message());
    let (text, start) = grid_episode();
    let s = rig.sim("grid", start, &[]);
    let simc = ctx(sim_service(&rig.op.node, &rig.op.names).unwrap().client_builder().create(), "sim client").unwrap();
    let id = rig.start(&text, start);
    let end = rig.finished(id, Duration::from_secs(120));
    let mut acts = Vec::new();
    let t = Instant::now();
    loop {
        rig.op.drain_actions(&mut acts).unwrap();
        if acts.iter().any(|a| a.last == 1) || t.elapsed() > T {
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let mine: Vec<ActionMsg> = acts.iter().filter(|a| a.instruction_id == id).copied().collect();
    assert_eq!(mine.len() as u64, end.counters.actions);
    assert_eq!(end.counters.frames_valid, end.counters.actions, "{:?}", end.counters);
    assert!(mine.iter().enumerate().all(|(i, a)| a.step == i as u32 + 1));
    let seqs: Vec<u64> = mine.iter().map(|a| a.frame_sequence).collect();
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    // The sim applied them all and is where the daemon thinks.
    let last = mine.last().unwrap();
    let t = Instant::now();
    loop {
        let w = call(&rig.op.node, &simc, SimRequest { op: SimOp::Where as u32, ..Default::default() }, T).unwrap();
        if w.actions_applied >= mine.len() as u64 {
            assert_eq!((w.x, w.y, w.heading), (last.x, last.y, last.heading));
            break;
        }
        assert!(t.elapsed() < T, "the sim applied {} of {} actions", w.actions_applied, mine.len());
        std::thread::sleep(Duration::from_millis(5));
    }
    drop(s);
    assert!(rig.d.proc.terminate(Duration::from_secs(20)).is_some_and(|s| s.success()), "daemon did not exit cleanly on SIGTERM");
    let sd = rig.op.wait_status(&mut rig.seen, T, |s| s.kind() == Some(StatusKind::Shutdown)).unwrap();
    assert_eq!(sd.counters.instructions_finished, 1);
}

#[test]
fn camera_death_mid_instruction_drops_it_and_the_daemon_keeps_serving() {
    // A long frame timeout: the drop must come from noticing the dead camera process.
    let mut rig = Rig::new("camdeath", "models/lo-grid", "grid", &["--quiet", "--beam", "1", "--frame-timeout-ms", "600000"]);
    let (text, start) = long_grid_episode(4);
    // A camera that hangs after 2 frame sets (idle frames count too: period 0 = none).
    let mut cam = rig.sim("grid", start, &["--period-ms", "0", "--max-frames", "2"]);
    // The sim publishes its first frame set at start, before the instruction: stale or idle.
    let id = rig.start(&text, start);
    let mut acts = Vec::new();
    let t = Instant::now();
    while !acts.iter().any(|a: &ActionMsg| a.instruction_id == id) {
        rig.op.drain_actions(&mut acts).unwrap();
        assert!(t.elapsed() < T, "no action before the camera hung");
        std::thread::sleep(Duration::from_millis(1));
    }
    assert!(acts.iter().all(|a| a.last == 0), "the instruction ended before the camera hung");
    cam.signal(libc::SIGKILL);
    let _ = cam.child.wait();
    let end = rig.op.wait_status(&mut rig.seen, Duration::from_secs(60), |s| s.instruction_id == id && matches!(s.kind(), Some(StatusKind::Finished | StatusKind::Dropped))).unwrap();
    assert_eq!(end.kind(), Some(StatusKind::Dropped), "{}", end.message());
    assert_eq!(DropReason::from_u32(end.code), Some(DropReason::CameraGone), "{}", end.message());
    // Still serving: a new camera, a new instruction, to the end.
    let _cam2 = sim(&rig.robot, "grid", &["--start", &format!("{},{},{}", start.x, start.y, start.heading)]);
    let t = Instant::now();
    while rig.op.frames.dynamic_config().number_of_publishers() == 0 {
        assert!(t.elapsed() < T);
        std::thread::sleep(Duration::from_millis(5));
    }
    let id2 = rig.start(&text, start);
    assert!(id2 > id);
    rig.finished(id2, Duration::from_secs(120));
    assert!(rig.d.proc.alive());
}

#[test]
fn daemon_restarts_while_the_camera_keeps_publishing() {
    let r = robot("restart");
    let op = operator(&r);
    let mut seen = Vec::new();
    let (text, start) = grid_episode();
    // The camera publishes every 20 ms whenever no instruction runs, whatever the daemon does.
    let _cam = sim(&r, "grid", &["--start", &format!("{},{},{}", start.x, start.y, start.heading), "--period-ms", "20"]);
    let simsvc = sim_service(&op.node, &op.names).unwrap();
    let simc = ctx(simsvc.client_builder().create(), "sim client").unwrap();
    wait_for_server(&op.node, &simsvc, T, "sim").unwrap();
    let published = || call(&op.node, &simc, SimRequest { op: SimOp::Where as u32, ..Default::default() }, T).unwrap().frames_published;
    let teleport = || {
        let r = call(&op.node, &simc, SimRequest { op: SimOp::Teleport as u32, x: start.x, y: start.y, heading: start.heading.degrees().into() }, T).unwrap();
        assert_eq!(r.ok, 1);
    };
    for round in 0..3 {
        let t0 = now_ns();
        let mut d = daemon(&r, "models/lo-grid", "grid", &["--quiet"]);
        wait_ready(&op, &mut d, &mut seen, t0);
        teleport();
        let resp = op.start(&text, Some(start), T).unwrap();
        assert_eq!(resp.accepted, 1, "round {round}: {}", resp.message());
        let id = resp.instruction_id;
        assert_eq!(id, 1, "a fresh daemon numbers instructions from 1");
        let end = op.wait_status(&mut seen, Duration::from_secs(120), |s| s.instruction_id == id && s.timestamp_ns >= t0 && matches!(s.kind(), Some(StatusKind::Finished | StatusKind::Dropped))).unwrap();
        assert_eq!(end.kind(), Some(StatusKind::Finished), "round {round}: {}", end.message());
        assert_eq!(end.counters.frames_valid, end.counters.actions);
        let before = published();
        if round == 0 {
            // Clean stop.
            assert!(d.proc.terminate(Duration::from_secs(20)).is_some_and(|s| s.success()));
        } else {
            // Crash.
            d.proc.signal(libc::SIGKILL);
            let _ = d.proc.child.wait();
        }
        // The camera keeps publishing into the daemon-less service.
        let t = Instant::now();
        while published() < before + 3 {
            assert!(t.elapsed() < T, "the camera stopped publishing");
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

#[test]
fn bad_frame_sets_are_rejected_with_a_reason_and_counted() {
    let mut rig = Rig::new("badframes", "models/lo-grid", "grid", &["--quiet", "--beam", "1", "--max-frame-age-ms", "2000"]);
    let camera = rig.camera();
    let (text, start) = long_grid_episode(4);
    let good = frames(100);
    let mut acts = Vec::new();
    let mut valid = Vec::new();

    // Before any instruction: a well-formed frame set is ignored (idle), not answered (or, if the
    // daemon sees it only after the instruction request, stale).
    publish_frames_with(&camera, header(1), &good).unwrap();
    let before_accept = header(0).timestamp_ns;
    let id = rig.start(&text, start);

    // Captured before the instruction was accepted.
    publish_frames_with(&camera, FrameHeader { timestamp_ns: before_accept, ..header(2) }, &good).unwrap();
    wait_rejection(&rig.op, &mut rig.seen, 2, Refusal::Stale);
    // Wrong size: header says 8x8, and a payload of the wrong length.
    publish_frames_with(&camera, FrameHeader { width: 8, height: 8, ..header(3) }, &vec![0; 4 * 8 * 8 * 3]).unwrap();
    wait_rejection(&rig.op, &mut rig.seen, 3, Refusal::Size);
    publish_frames_with(&camera, header(4), &good[..good.len() - 1]).unwrap();
    wait_rejection(&rig.op, &mut rig.seen, 4, Refusal::Size);
    // Valid.
    let ts5 = now_ns();
    publish_frames_with(&camera, FrameHeader { timestamp_ns: ts5, ..header(5) }, &good).unwrap();
    valid.push(5);
    let a = wait_action(&rig.op, &mut acts, 5);
    assert_eq!((a.instruction_id, a.step, a.last), (id, 1, 0));
    // Repeated and old sequence numbers (fresh timestamps).
    publish_frames_with(&camera, header(5), &good).unwrap();
    wait_rejection(&rig.op, &mut rig.seen, 5, Refusal::Sequence);
    publish_frames_with(&camera, header(2), &good).unwrap();
    wait_rejection(&rig.op, &mut rig.seen, 2, Refusal::Sequence);
    // Stale: captured before the last action was published, and too old.
    publish_frames_with(&camera, FrameHeader { timestamp_ns: ts5, ..header(6) }, &good).unwrap();
    wait_rejection(&rig.op, &mut rig.seen, 6, Refusal::Stale);
    publish_frames_with(&camera, FrameHeader { timestamp_ns: now_ns() - 10_000_000_000, ..header(7) }, &good).unwrap();
    wait_rejection(&rig.op, &mut rig.seen, 7, Refusal::Stale);
    // Other layout version, impossible heading.
    publish_frames_with(&camera, FrameHeader { layout_version: 99, ..header(8) }, &good).unwrap();
    wait_rejection(&rig.op, &mut rig.seen, 8, Refusal::Layout);
    publish_frames_with(&camera, FrameHeader { heading: 45, ..header(9) }, &good).unwrap();
    wait_rejection(&rig.op, &mut rig.seen, 9, Refusal::Heading);
    // Then lock-step to the end, a duplicate after every valid frame set: each valid one gets
    // exactly one action, the duplicates none.
    let mut seq = 10;
    loop {
        publish_frames_with(&camera, header(seq), &good).unwrap();
        valid.push(seq);
        let a = wait_action(&rig.op, &mut acts, seq);
        publish_frames_with(&camera, header(seq), &good).unwrap();
        wait_rejection(&rig.op, &mut rig.seen, seq, Refusal::Sequence);
        seq += 1;
        if a.last == 1 {
            break;
        }
    }
    let end = rig.finished(id, T);
    // After the end: a valid frame set is idle again.
    publish_frames_with(&camera, header(seq), &good).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    rig.op.drain_actions(&mut acts).unwrap();
    assert_one_action_per_valid_frame(&acts, id, &valid);
    assert!(acts.iter().all(|a| a.instruction_id == id));
    let c = end.counters;
    // Duplicates of the lock-step phase, less the last one (rejected after FINISHED was sent).
    let dups = valid.len() as u64 - 2;
    // Frame set 1 is idle if the daemon took it before the instruction request, else stale.
    assert_eq!(c.rejected_stale + c.frames_idle, 4, "{c:?}");
    assert!(c.frames_idle <= 1, "{c:?}");
    assert_eq!(c.rejected_size, 2, "{c:?}");
    assert_eq!(c.rejected_sequence, 2 + dups, "{c:?}");
    assert_eq!(c.rejected_layout, 1, "{c:?}");
    assert_eq!(c.rejected_heading, 1, "{c:?}");
    assert_eq!(c.frames_valid, valid.len() as u64, "{c:?}");
    assert_eq!(c.actions, valid.len() as u64, "{c:?}");
}

#[test]
fn bad_instructions_are_rejected_in_the_response() {
    let mut rig = Rig::new("badtext", "models/lo-grid", "grid", &["--quiet"]);
    let op = &rig.op;
    let (text, start) = grid_episode();
    let expect = |req: InstructionRequest, why: Reject| {
        let resp = op.request(req, T).unwrap();
        assert_eq!((resp.accepted, resp.reject()), (0, Some(why)), "{}", resp.message());
        assert!(!resp.message().is_empty());
    };
    expect(InstructionRequest::start(b"", Some(start)), Reject::Empty);
    expect(InstructionRequest::start(b"  ,.;! ", Some(start)), Reject::Empty);
    expect(InstructionRequest::start("go ".repeat(65).as_bytes(), Some(start)), Reject::TooLong);
    let mut long = InstructionRequest::start(b"go", Some(start));
    long.text_len = MAX_TEXT as u32 + 1;
    expect(long, Reject::TooLong);
    expect(InstructionRequest::start(b"go to the \xff\xfe sofa", Some(start)), Reject::NotUtf8);
    expect(InstructionRequest::start(b"go\x07 forward", Some(start)), Reject::ControlCharacter);
    expect(InstructionRequest::start(text.as_bytes(), None), Reject::BadStart);
    expect(InstructionRequest::start(text.as_bytes(), Some(Pose::new(-5, -5, Heading::North))), Reject::BadStart);
    expect(InstructionRequest { start_heading: 45, ..InstructionRequest::start(text.as_bytes(), Some(start)) }, Reject::BadStart);
    expect(InstructionRequest { op: 77, ..InstructionRequest::start(text.as_bytes(), Some(start)) }, Reject::BadOp);
    expect(InstructionRequest::cancel(), Reject::NotRunning);
    // A camera that is there but sends nothing: the first instruction stays running (with no
    // frames publisher at all the daemon would drop it as "camera gone" within 100 ms, and the
    // next request could race that); a second one is rejected, not queued.
    let _silent_camera = rig.camera();
    let id = rig.start(&text, start);
    expect(InstructionRequest::start(text.as_bytes(), Some(start)), Reject::Busy);
    let c = op.request(InstructionRequest::cancel(), T).unwrap();
    assert_eq!((c.accepted, c.instruction_id), (1, id));
    let dropped = op.wait_status(&mut rig.seen, T, |s| s.instruction_id == id && s.kind() == Some(StatusKind::Dropped)).unwrap();
    assert_eq!(DropReason::from_u32(dropped.code), Some(DropReason::Cancelled));
    // Serving again.
    rig.start(&text, start);
    assert_eq!(dropped.counters.instructions_rejected, 12, "{:?}", dropped.counters);
}

#[test]
fn vg_daemon_with_atlas_drives_the_sim() {
    // Visually grounded: frames through the backbone, atlas for imagined poses (models/vg-jelly
    // is committed; its absence is a failure, not a skip).
    let (model, map) = ("models/vg-jelly".to_string(), "jelly".to_string());
    assert!(root().join(&model).join("manifest.json").exists(), "{model} is missing");
    let size = sailnav::model::Manifest::load(&root().join(&model)).unwrap().image.unwrap().height.to_string();
    let mut rig = Rig::new("vg", &model, &map, &["--quiet", "--beam", "3"]);
    let sail = sailnav::sail::Sail::load(&sail_dir(None)).unwrap();
    let m = sailnav::sail::MAP_NAMES.iter().position(|n| *n == map).unwrap();
    let ep = sailnav::dataset::gold(&sail).episodes[m][0].clone();
    let _cam = rig.sim(&map, ep.start, &["--size", &size]);
    let id = rig.start(&ep.text, ep.start);
    let end = rig.finished(id, Duration::from_secs(300));
    assert_eq!(end.counters.frames_valid, end.counters.actions);
}

#[test]
fn a_paragraph_runs_sentence_by_sentence_through_the_sim_as_eval_does() {
    use sailnav::beam::World;
    use sailnav::paragraph::{run_paragraph, split_paragraphs};
    // A test-half grid paragraph of at least three sentences, and what eval --paragraphs does
    // with it (library call: receding-horizon beam 10, each sentence from where the last ended).
    let sail = sailnav::sail::Sail::load(&sail_dir(None)).unwrap();
    let p = split_paragraphs(&sail, "grid", sailnav::world::Split::Test).unwrap().into_iter().find(|p| p.split.len() >= 3).unwrap();
    let map = sail.map("grid").unwrap();
    let mut nav = sailnav::navigator::Navigator::new(sailnav::model::Model::load(&root().join("models/lo-grid"), 10).unwrap()).unwrap();
    let sents: Vec<&str> = p.split.iter().map(String::as_str).collect();
    let (want, want_pose, _, _) = run_paragraph(&mut nav, World::Known(map), None, None, p.start, &sents).unwrap();
    let want_flat: Vec<u32> = want.iter().flatten().map(|a| a.index() as u32).collect();

    let mut rig = Rig::new("paragraph", "models/lo-grid", "grid", &["--quiet"]);
    let _s = rig.sim("grid", p.start, &[]);
    let id = rig.start(&p.text, p.start);
    let end = rig.finished(id, Duration::from_secs(120));
    // One SENTENCE event per sentence run, in order, each naming its sentence.
    let events = rig.sentences(id);
    assert_eq!(events.len(), want.len(), "{:?}", events.iter().map(|e| e.message()).collect::<Vec<_>>());
    for (k, e) in events.iter().enumerate() {
        assert_eq!(e.code as usize, k + 1);
        assert!(e.message().starts_with(&format!("sentence {} of {}: {}", k + 1, sents.len(), &sents[k][..sents[k].len().min(20)])), "{}", e.message());
    }
    let mut acts = Vec::new();
    let t = Instant::now();
    while !acts.iter().any(|a: &ActionMsg| a.instruction_id == id && a.last == 1) {
        rig.op.drain_actions(&mut acts).unwrap();
        assert!(t.elapsed() < T);
        std::thread::sleep(Duration::from_millis(1));
    }
    let mine: Vec<&ActionMsg> = acts.iter().filter(|a| a.instruction_id == id).collect();
    let got: Vec<u32> = mine.iter().map(|a| a.action).collect();
    assert_eq!(got, want_flat, "drive and eval --paragraphs differ");
    // Only the paragraph's last action has last = 1; the STOPs before it end sentences.
    assert!(mine[..mine.len() - 1].iter().all(|a| a.last == 0));
    let last = mine.last().unwrap();
    assert_eq!((last.x, last.y, last.heading as u16), (want_pose.x, want_pose.y, want_pose.heading.degrees()));
    assert_eq!(end.counters.frames_valid, end.counters.actions);
}

#[test]
fn a_sentence_over_64_words_is_rejected_naming_it_and_the_daemon_keeps_serving() {
    let mut rig = Rig::new("longsentence", "models/lo-grid", "grid", &["--quiet"]);
    let op = &rig.op;
    let (_, start) = grid_episode();
    // 3 sentences, the second 65 words: the paragraph fits the 1024-byte request.
    let text = format!("turn left. {}. turn right.", "go ".repeat(65).trim());
    assert!(text.len() <= MAX_TEXT);
    let resp = op.request(InstructionRequest::start(text.as_bytes(), Some(start)), T).unwrap();
    assert_eq!((resp.accepted, resp.reject()), (0, Some(Reject::TooLong)), "{}", resp.message());
    assert!(resp.message().contains("sentence 2 of 3") && resp.message().contains("65 words"), "{}", resp.message());
    // The same 65 words as three sentences are fine (no sentence over 64), and so is the
    // whole 1024-byte request.
    let ok = format!("{}. {}. {}.", "go ".repeat(30).trim(), "go ".repeat(30).trim(), "go ".repeat(5).trim());
    let _camera = rig.camera();
    rig.start(&ok, start);
    let c = op.request(InstructionRequest::cancel(), T).unwrap();
    assert_eq!(c.accepted, 1, "{}", c.message());
    let mut full = "turn left. ".repeat(MAX_TEXT / 11);
    full.push_str(&" ".repeat(MAX_TEXT - full.len()));
    assert_eq!(full.len(), MAX_TEXT);
    rig.start(&full, start);
    assert!(rig.d.proc.alive());
}

#[test]
fn an_empty_sentence_between_two_dots_is_skipped() {
    let mut rig = Rig::new("emptysentence", "models/lo-grid", "grid", &["--quiet", "--beam", "1"]);
    let camera = rig.camera();
    let (_, start) = grid_episode();
    let id = rig.start("turn left. . turn right.", start);
    let (mut seq, mut acts) = (0, Vec::new());
    let mine = lock_step(&rig.op, &camera, &mut seq, &mut acts, |a| a.last == 1);
    let end = rig.finished(id, T);
    let events: Vec<String> = rig.sentences(id).iter().map(|s| format!("{} {}", s.code, s.message())).collect();
    // Two sentences, not three, and the second is "turn right".
    assert_eq!(events.len(), 2, "{events:?}");
    assert!(events[1].starts_with("2 sentence 2 of 2: turn right"), "{events:?}");
    let stops = mine.iter().filter(|a| a.action == 3).count();
    if Finish::from_u32(end.code) == Some(Finish::Stop) {
        assert_eq!(stops, 2, "{mine:?}");
    }
    assert_eq!(mine.iter().filter(|a| a.last == 1).count(), 1);
}

#[test]
fn cancel_between_sentences_ends_the_paragraph_and_the_daemon_keeps_serving() {
    let mut rig = Rig::new("cancelsentence", "models/lo-grid", "grid", &["--quiet", "--beam", "1"]);
    let camera = rig.camera();
    let (text, start) = grid_episode();
    let id = rig.start("turn left. turn right. turn left. turn right.", start);
    let (mut seq, mut acts) = (0, Vec::new());
    // Up to the STOP that ends sentence 1.
    let first = lock_step(&rig.op, &camera, &mut seq, &mut acts, |a| a.action == 3 || a.last == 1);
    assert_eq!(first.last().unwrap().last, 0, "sentence 1 ended the paragraph: {first:?}");
    let s2 = rig.op.wait_status(&mut rig.seen, T, |s| s.instruction_id == id && s.kind() == Some(StatusKind::Sentence) && s.code == 2).unwrap();
    assert_eq!(s2.frame_sequence, seq, "{}", s2.message());
    let c = rig.op.request(InstructionRequest::cancel(), T).unwrap();
    assert_eq!((c.accepted, c.instruction_id), (1, id), "{}", c.message());
    let dropped = rig.op.wait_status(&mut rig.seen, T, |s| s.instruction_id == id && s.kind() == Some(StatusKind::Dropped)).unwrap();
    assert_eq!(DropReason::from_u32(dropped.code), Some(DropReason::Cancelled));
    // A frame set after the cancel is idle: no action, and no SENTENCE 3.
    seq += 1;
    publish_frames_with(&camera, header(seq), &frames(100)).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    rig.op.drain_actions(&mut acts).unwrap();
    assert!(!acts.iter().any(|a| a.frame_sequence == seq), "an action after CANCEL");
    rig.op.drain_status(&mut rig.seen).unwrap();
    assert!(!rig.sentences(id).iter().any(|s| s.code == 3));
    // Serving: a new instruction runs to the end.
    let again = rig.start(&text, start);
    lock_step(&rig.op, &camera, &mut seq, &mut acts, |a| a.last == 1);
    let end = rig.finished(again, T);
    assert_eq!(end.counters.instructions_dropped, 1, "{:?}", end.counters);
}

#[test]
fn a_sentence_that_hits_max_steps_ends_the_paragraph_with_its_own_code() {
    // models/lo-grid with max steps 2 (a copy; the graphs do not depend on it): "go forward two
    // segments" cannot finish with STOP inside 2 actions unless the model stops at once.
    let dir = std::env::temp_dir().join(format!("sailnav-maxsteps-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for f in std::fs::read_dir(root().join("models/lo-grid")).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, dir.join(f.file_name().unwrap())).unwrap();
    }
    let mut m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    m["max_steps"] = 2.into();
    std::fs::write(dir.join("manifest.json"), serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    let mut rig = Rig::new("maxsteps", dir.to_str().unwrap(), "grid", &["--quiet", "--beam", "1"]);
    let camera = rig.camera();
    let start = Pose::new(3, 5, Heading::South);
    let id = rig.start("go forward two segments to the end of the hall and turn left. turn right.", start);
    let (mut seq, mut acts) = (0, Vec::new());
    let mine = lock_step(&rig.op, &camera, &mut seq, &mut acts, |a| a.last == 1);
    let end = rig.finished(id, T);
    let sentences = rig.sentences(id).len();
    // lo-grid's first action for this sentence is MOVE (a STOP here would run sentence 2).
    assert_eq!(mine.len(), 2, "{mine:?}");
    assert_ne!(mine[1].action, 3, "{mine:?}");
    assert_eq!(Finish::from_u32(end.code), Some(Finish::SentenceMaxSteps), "{}", end.message());
    assert!(end.message().contains("sentence 1 of 2 reached max steps"), "{}", end.message());
    assert_eq!(sentences, 1, "sentence 2 must not run");
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------------
// Start-up, state and the protocol's edges (issue 10 item 7).

/// Waits for a child to exit (SIGKILL after `timeout`, which fails the test).
fn exit_status(p: &mut Proc, timeout: Duration, log: &Path) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(s) = p.child.try_wait().unwrap() {
            return s;
        }
        if t0.elapsed() > timeout {
            let _ = p.child.kill();
            panic!("the daemon did not exit within {timeout:?}; log:\n{}", std::fs::read_to_string(log).unwrap_or_default());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// A FIFO for `--atlas`: the daemon's start-up blocks reading it until the test writes, so the
/// test holds the daemon in start-up for as long as it needs.
fn fifo(name: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("sailnav-fifo-{}-{}-{name}", std::process::id(), COUNTER.fetch_add(1, Ordering::SeqCst)));
    let _ = std::fs::remove_file(&p);
    let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
    // SAFETY: mkfifo(3) on a NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0, "mkfifo {}", p.display());
    p
}

/// vg-jelly on jelly, just started (its model takes seconds to load), with `--atlas atlas`
/// when given (else start-up builds the atlas).
fn vg_starting(test: &str, atlas: Option<&Path>) -> Rig {
    let mut extra = vec!["--quiet"];
    if let Some(a) = atlas {
        extra.extend(["--atlas", a.to_str().unwrap()]);
    }
    Rig::spawn(test, "models/vg-jelly", "jelly", &extra)
}

/// Sends `sig` to a daemon in start-up, which must answer SHUTDOWN (code SIGNAL, no READY
/// before it) with a message that begins `shutting down (SIG...) during start-up, while {stage}`,
/// and exit with status 0; the SHUTDOWN event.
fn signal_during_start_up(rig: &mut Rig, sig: i32, stage: &str) -> StatusMsg {
    let name = match sig {
        libc::SIGINT => "SIGINT",
        libc::SIGTERM => "SIGTERM",
        _ => panic!("signal {sig}"),
    };
    rig.d.proc.signal(sig);
    let sd = rig.op.wait_status(&mut rig.seen, T, |s| matches!(s.kind(), Some(StatusKind::Shutdown | StatusKind::Ready))).unwrap();
    assert_eq!(sd.kind(), Some(StatusKind::Shutdown), "start-up finished before the signal was handled: {}", sd.message());
    assert_eq!(ShutdownCode::from_u32(sd.code), Some(ShutdownCode::Signal), "{}", sd.message());
    assert!(sd.message().starts_with(&format!("shutting down ({name}) during start-up, while {stage}")), "{}", sd.message());
    let code = exit_status(&mut rig.d.proc, T, &rig.d.log).code();
    assert_eq!(code, Some(0), "log:\n{}", std::fs::read_to_string(&rig.d.log).unwrap_or_default());
    sd
}

#[test]
fn a_signal_right_after_spawn_ends_the_daemon_with_exit_0_and_the_documented_line() {
    use std::os::unix::process::CommandExt;
    // The child starts with SIGINT/SIGTERM blocked (the mask survives exec), so the signal sent
    // right after spawn is pending from the process's first instruction on: it arrives the moment
    // the daemon's handler is in place, before the status service exists.
    for (sig, name) in [(libc::SIGTERM, "SIGTERM"), (libc::SIGINT, "SIGINT")] {
        let r = robot("earlysignal");
        let log = log_path(&r, "daemon");
        let mut cmd = std::process::Command::new(exe());
        cmd.args(daemon_args(&r, "models/lo-grid", "grid", &[])).stdin(std::process::Stdio::null()).stdout(std::process::Stdio::null()).stderr(std::fs::File::create(&log).unwrap());
        // SAFETY: only async-signal-safe calls between fork and exec.
        unsafe {
            cmd.pre_exec(|| {
                let mut set: libc::sigset_t = std::mem::zeroed();
                libc::sigemptyset(&mut set);
                libc::sigaddset(&mut set, libc::SIGINT);
                libc::sigaddset(&mut set, libc::SIGTERM);
                libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut());
                Ok(())
            });
        }
        let mut p = Proc { child: cmd.spawn().unwrap(), what: "daemon".into() };
        p.signal(sig);
        let st = exit_status(&mut p, T, &log);
        let text = std::fs::read_to_string(&log).unwrap();
        assert_eq!(st.code(), Some(0), "{name}: {st:?}; log:\n{text}");
        assert!(text.contains(&format!("daemon: shutting down ({name}) during start-up, before the status service existed")), "{name}: log:\n{text}");
    }
}

#[test]
fn start_up_answers_state_refuses_start_and_a_signal_while_the_model_loads_sends_shutdown() {
    // vg-jelly's model takes seconds to load, and the atlas is a FIFO nobody writes: the daemon
    // stays in start-up until the signal.
    let atlas = fifo("atlas");
    let mut rig = vg_starting("loading", Some(&atlas));
    let st = rig.state_until(|_| true);
    assert_eq!(st.state(), Some(DaemonState::Starting), "{}", st.message());
    assert!(st.message().starts_with("starting: "), "{}", st.message());
    // The first status event says start-up began.
    let first = rig.op.wait_status(&mut rig.seen, T, |_| true).unwrap();
    assert_eq!(first.kind(), Some(StatusKind::Starting), "{}", first.message());
    assert!(first.message().contains(&format!("pid {}", rig.d.proc.child.id())), "{}", first.message());
    // START and CANCEL before READY: refused at once, naming the state; unknown ops: BAD_OP.
    let (text, start) = grid_episode();
    let op = &rig.op;
    let resp = op.start(&text, Some(start), T).unwrap();
    assert_eq!((resp.accepted, resp.reject(), resp.state()), (0, Some(Reject::NotReady), Some(DaemonState::Starting)), "{}", resp.message());
    assert!(resp.message().contains("starting") && resp.message().contains("READY"), "{}", resp.message());
    let resp = op.request(InstructionRequest::cancel(), T).unwrap();
    assert_eq!(resp.reject(), Some(Reject::NotReady), "{}", resp.message());
    let resp = op.request(InstructionRequest { op: 77, ..InstructionRequest::state() }, T).unwrap();
    assert_eq!(resp.reject(), Some(Reject::BadOp), "{}", resp.message());
    let rejected = op.wait_status(&mut rig.seen, T, |s| s.kind() == Some(StatusKind::InstructionRejected) && Reject::from_u32(s.code) == Some(Reject::NotReady)).unwrap();
    assert!(rejected.message().contains("starting"), "{}", rejected.message());
    // SIGTERM while STATE says the model loads (or, if it finished loading meanwhile, while the
    // daemon waits for the atlas): SHUTDOWN, exit 0, never READY.
    let st = rig.state_until(|_| true);
    assert!(st.message().contains("loading the model") || st.message().contains("reading the atlas"), "{}", st.message());
    let sd = signal_during_start_up(&mut rig, libc::SIGTERM, "");
    assert_eq!(sd.counters.instructions_rejected, 3, "{:?}", sd.counters);
    rig.op.drain_status(&mut rig.seen).unwrap();
    assert!(!rig.seen.iter().any(|s| s.kind() == Some(StatusKind::Ready)), "READY during start-up");
    let _ = std::fs::remove_file(&atlas);
}

#[test]
fn a_signal_while_the_atlas_is_read_or_built_sends_shutdown_and_exit_0() {
    // Reading: the daemon blocks on the FIFO once the model has loaded.
    let atlas = fifo("atlas-read");
    let mut rig = vg_starting("atlasread", Some(&atlas));
    rig.state_until(|s| s.message().contains("reading the atlas"));
    signal_during_start_up(&mut rig, libc::SIGINT, "reading the atlas");
    let _ = std::fs::remove_file(&atlas);

    // Building (no --atlas): the build stops between two nodes; no READY.
    let mut rig = vg_starting("atlasbuild", None);
    rig.state_until(|s| s.message().contains("building the atlas"));
    signal_during_start_up(&mut rig, libc::SIGTERM, "building the atlas of map jelly");
}

#[test]
fn a_start_up_that_fails_says_so_on_status_and_exits_1() {
    // An atlas that is not one: SHUTDOWN with START_FAILED naming the file, exit status 1.
    let atlas = fifo("atlas-bad");
    let mut rig = vg_starting("badatlas", Some(&atlas));
    rig.state_until(|s| s.message().contains("reading the atlas"));
    // The daemon has the FIFO open for reading (or is about to): a non-blocking open for writing
    // succeeds once it has.
    let c = std::ffi::CString::new(atlas.to_str().unwrap()).unwrap();
    let t0 = Instant::now();
    let fd = loop {
        // SAFETY: open(2) on a NUL-terminated path.
        let fd = unsafe { libc::open(c.as_ptr(), libc::O_WRONLY | libc::O_NONBLOCK) };
        if fd >= 0 {
            break fd;
        }
        assert!(t0.elapsed() < T, "the daemon never opened the atlas");
        std::thread::sleep(Duration::from_millis(5));
    };
    // SAFETY: write(2)/close(2) on the descriptor opened above.
    unsafe {
        libc::write(fd, b"garbage\n".as_ptr().cast(), 8);
        libc::close(fd);
    }
    let sd = rig.op.wait_status(&mut rig.seen, T, |s| s.kind() == Some(StatusKind::Shutdown)).unwrap();
    assert_eq!(ShutdownCode::from_u32(sd.code), Some(ShutdownCode::StartFailed), "{}", sd.message());
    assert!(sd.message().contains("not a sailnav atlas") && sd.message().contains(atlas.file_name().unwrap().to_str().unwrap()), "{}", sd.message());
    assert_eq!(exit_status(&mut rig.d.proc, T, &rig.d.log).code(), Some(1));
    let _ = std::fs::remove_file(&atlas);
}

#[test]
fn a_late_client_learns_the_daemon_state_at_once() {
    let mut rig = Rig::new("state", "models/lo-grid", "grid", &["--quiet", "--beam", "1"]);
    // A client that starts after READY was sent: it never sees READY, STATE tells it.
    let late = operator(&rig.robot);
    let mut seen = Vec::new();
    let st = late.state(T).unwrap();
    assert_eq!((st.accepted, st.reject(), st.state(), st.instruction_id), (1, Some(Reject::None), Some(DaemonState::Idle), 0), "{}", st.message());
    assert!(st.message().starts_with("idle, ready for an instruction; mode: greedy (width 1) on map grid"), "{}", st.message());
    let _camera = rig.camera();
    let (text, start) = long_grid_episode(4);
    let resp = late.start(&text, Some(start), T).unwrap();
    assert_eq!((resp.accepted, resp.state()), (1, Some(DaemonState::Running)), "{}", resp.message());
    let st = late.state(T).unwrap();
    assert_eq!((st.state(), st.instruction_id), (Some(DaemonState::Running), resp.instruction_id), "{}", st.message());
    assert!(st.message().starts_with(&format!("running instruction {}: 0 steps, sentence 1 of 1", resp.instruction_id)), "{}", st.message());
    let c = late.request(InstructionRequest::cancel(), T).unwrap();
    assert_eq!((c.accepted, c.state()), (1, Some(DaemonState::Idle)), "{}", c.message());
    assert_eq!(late.state(T).unwrap().state(), Some(DaemonState::Idle));
    // STATE is a question, not an instruction: no status event, no counter.
    late.drain_status(&mut seen).unwrap();
    let dropped = late.wait_status(&mut seen, T, |s| s.kind() == Some(StatusKind::Dropped)).unwrap();
    assert_eq!((dropped.counters.instructions_accepted, dropped.counters.instructions_rejected), (1, 0), "{:?}", dropped.counters);
    assert!(rig.d.proc.alive());
    // No daemon at all: the request is refused at once, naming the service.
    let nobody = operator(&robot("nodaemon"));
    let e = nobody.state(T).unwrap_err().to_string();
    assert!(e.contains("no daemon serves") && e.contains("/instruction"), "{e}");
}

#[test]
fn frame_sets_from_the_future_beyond_the_tolerance_are_stale() {
    let mut rig = Rig::new("future", "models/lo-grid", "grid", &["--quiet", "--beam", "1"]);
    let camera = rig.camera();
    let (text, start) = long_grid_episode(4);
    let id = rig.start(&text, start);
    let good = frames(100);
    let mut acts = Vec::new();
    // 0.5 s and 5 s ahead: stale (the old rule took anything under 1 s).
    publish_frames_with(&camera, FrameHeader { timestamp_ns: now_ns() + 500_000_000, ..header(1) }, &good).unwrap();
    let s = wait_rejection(&rig.op, &mut rig.seen, 1, Refusal::Stale);
    assert!(s.message().contains("in the future") && s.message().contains("tolerance 1 ms"), "{}", s.message());
    publish_frames_with(&camera, FrameHeader { timestamp_ns: now_ns() + 5_000_000_000, ..header(2) }, &good).unwrap();
    wait_rejection(&rig.op, &mut rig.seen, 2, Refusal::Stale);
    // Within the tolerance (half of it ahead when published, less when taken): answered.
    publish_frames_with(&camera, FrameHeader { timestamp_ns: now_ns() + FUTURE_TOLERANCE_NS / 2, ..header(3) }, &good).unwrap();
    let a = wait_action(&rig.op, &mut acts, 3);
    assert_eq!((a.instruction_id, a.step), (id, 1));
    // A probe (repeated number) carries the counters.
    publish_frames_with(&camera, header(3), &good).unwrap();
    let s = wait_rejection(&rig.op, &mut rig.seen, 3, Refusal::Sequence);
    assert_eq!((s.counters.rejected_stale, s.counters.frames_valid), (2, 1), "{:?}", s.counters);
}

#[test]
fn sequence_gaps_count_only_numbers_never_received() {
    let mut rig = Rig::new("gaps", "models/lo-grid", "grid", &["--quiet", "--beam", "1"]);
    let camera = rig.camera();
    let good = frames(100);
    // The last number again is refused (SEQUENCE) and its event carries the counters.
    let gaps = |rig: &mut Rig, seq: u64| {
        publish_frames_with(&camera, header(seq), &good).unwrap();
        wait_rejection(&rig.op, &mut rig.seen, seq, Refusal::Sequence).counters.sequence_gaps
    };
    // Idle; 2, 3 and 4 are refused (layout, heading, size) but were received: no gap.
    publish_frames_with(&camera, header(1), &good).unwrap();
    publish_frames_with(&camera, FrameHeader { layout_version: 99, ..header(2) }, &good).unwrap();
    wait_rejection(&rig.op, &mut rig.seen, 2, Refusal::Layout);
    publish_frames_with(&camera, FrameHeader { heading: 45, ..header(3) }, &good).unwrap();
    wait_rejection(&rig.op, &mut rig.seen, 3, Refusal::Heading);
    publish_frames_with(&camera, header(4), &good[1..]).unwrap();
    wait_rejection(&rig.op, &mut rig.seen, 4, Refusal::Size);
    publish_frames_with(&camera, header(5), &good).unwrap();
    assert_eq!(gaps(&mut rig, 5), 0);
    // 6 and 7 never come: 2 gaps; 7 arriving late takes one back (refused, but received).
    publish_frames_with(&camera, header(8), &good).unwrap();
    assert_eq!(gaps(&mut rig, 8), 2);
    publish_frames_with(&camera, header(7), &good).unwrap();
    let s = wait_rejection(&rig.op, &mut rig.seen, 7, Refusal::Sequence);
    assert_eq!(s.counters.sequence_gaps, 1, "{}", s.message());
    assert!(s.message().contains("no longer"), "{}", s.message());
    publish_frames_with(&camera, header(7), &good).unwrap();
    assert_eq!(wait_rejection(&rig.op, &mut rig.seen, 7, Refusal::Sequence).counters.sequence_gaps, 1);
    // 9..=99 never come: 91 more.
    publish_frames_with(&camera, header(100), &good).unwrap();
    assert_eq!(gaps(&mut rig, 100), 92);
    // While an instruction runs: a stale frame set's number is received too.
    let (text, start) = long_grid_episode(4);
    rig.start(&text, start);
    publish_frames_with(&camera, FrameHeader { timestamp_ns: now_ns() - 10_000_000_000, ..header(101) }, &good).unwrap();
    wait_rejection(&rig.op, &mut rig.seen, 101, Refusal::Stale);
    publish_frames_with(&camera, header(102), &good).unwrap();
    wait_action(&rig.op, &mut Vec::new(), 102);
    assert_eq!(gaps(&mut rig, 102), 92);
    // A new camera (publisher) starts its own count: its first number is no gap.
    drop(camera);
    let camera2 = rig.camera();
    publish_frames_with(&camera2, header(500), &good).unwrap();
    publish_frames_with(&camera2, header(500), &good).unwrap();
    assert_eq!(wait_rejection(&rig.op, &mut rig.seen, 500, Refusal::Sequence).counters.sequence_gaps, 92);
}

#[test]
fn the_daemon_wakes_a_sleeping_base_after_each_status_event_and_action() {
    // The sim and operators sleep in the actions-ready listener instead of polling: the daemon
    // notifies after it publishes, so what woke them is there to read at once.
    let mut rig = Rig::new("wakebase", "models/lo-grid", "grid", &["--quiet", "--beam", "1"]);
    let camera = rig.camera();
    let (text, start) = long_grid_episode(4);
    let quiet = |op: &Operator| op.ready.try_wait(|_| {}).unwrap();
    let woken = |op: &Operator| {
        let mut n = 0;
        op.ready.timed_wait(|_| n += 1, T).unwrap();
        n
    };
    rig.op.drain_status(&mut rig.seen).unwrap();
    quiet(&rig.op);
    let id = rig.start(&text, start);
    assert!(woken(&rig.op) > 0, "no actions-ready notification within {T:?} after START");
    let from = rig.seen.len();
    rig.op.drain_status(&mut rig.seen).unwrap();
    assert!(rig.seen[from..].iter().any(|s| s.instruction_id == id && s.kind() == Some(StatusKind::Accepted)), "woken before ACCEPTED was published");
    let good = frames(100);
    for seq in 1..=3 {
        quiet(&rig.op);
        publish_frames_with(&camera, header(seq), &good).unwrap();
        assert!(woken(&rig.op) > 0, "no actions-ready notification within {T:?} after frame set {seq}");
        let mut acts = Vec::new();
        rig.op.drain_actions(&mut acts).unwrap();
        assert!(acts.iter().any(|a| a.instruction_id == id && a.frame_sequence == seq), "woken before the action for frame set {seq} was published: {acts:?}");
    }
}

#[test]
fn state_cancel_and_sigterm_are_handled_while_the_daemon_busy_waits_for_frames() {
    // A 60 s busy-wait after START and a camera that publishes nothing: a request or a signal must
    // end the wait at once, not when it runs out (each wait below gives up after 10 s).
    let mut rig = Rig::new("spinreq", "models/lo-grid", "grid", &["--quiet", "--beam", "1", "--spin-us", "60000000"]);
    let _camera = rig.camera();
    let (text, start) = long_grid_episode(4);
    let id = rig.start(&text, start);
    let wait = Duration::from_secs(10);
    let st = rig.op.state(wait).expect("STATE during the busy-wait");
    assert_eq!((st.state(), st.instruction_id), (Some(DaemonState::Running), id), "{}", st.message());
    let c = rig.op.request(InstructionRequest::cancel(), wait).expect("CANCEL during the busy-wait");
    assert_eq!(c.accepted, 1, "{}", c.message());
    rig.op.wait_status(&mut rig.seen, wait, |s| s.instruction_id == id && s.kind() == Some(StatusKind::Dropped)).unwrap();
    rig.start(&text, start);
    let t0 = Instant::now();
    let exit = rig.d.proc.terminate(Duration::from_secs(30));
    assert!(exit.is_some_and(|s| s.success()), "the daemon did not exit cleanly on SIGTERM");
    assert!(t0.elapsed() < wait, "SIGTERM took {:?}: it waited for the busy-wait", t0.elapsed());
}

/// CPU seconds (user + system) process `pid` has used so far.
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // The fields after the command name, which is in parentheses and may hold spaces.
    let rest: Vec<&str> = stat[stat.rfind(')').unwrap() + 2..].split(' ').collect();
    let ticks: f64 = rest[11].parse::<f64>().unwrap() + rest[12].parse::<f64>().unwrap();
    ticks / unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64
}

/// After an instruction's last action the daemon stays awake for `--idle-spin-ms` (it uses the
/// core, and answers a request at once), then sleeps; with 0 it sleeps at once.
fn cpu_after_last_action(test: &str, idle_spin_ms: &str) -> (f64, Duration) {
    let mut rig = Rig::new(test, "models/lo-grid", "grid", &["--quiet", "--beam", "1", "--idle-spin-ms", idle_spin_ms]);
    let camera = rig.camera();
    let (text, start) = grid_episode();
    let id = rig.start(&text, start);
    let (mut seq, mut acts) = (0, Vec::new());
    lock_step(&rig.op, &camera, &mut seq, &mut acts, |a| a.last == 1);
    rig.finished(id, T);
    let pid = rig.d.proc.child.id();
    let (c0, t0) = (cpu_seconds(pid), Instant::now());
    let st = rig.op.state(T).unwrap();
    let answered = t0.elapsed();
    assert_eq!(st.state(), Some(DaemonState::Idle), "{}", st.message());
    std::thread::sleep(Duration::from_millis(1500).saturating_sub(t0.elapsed()));
    (cpu_seconds(pid) - c0, answered)
}

#[test]
fn the_daemon_stays_awake_for_idle_spin_after_an_instruction_then_sleeps() {
    let (awake, answered) = cpu_after_last_action("idlespin", "5000");
    assert!(awake > 0.4, "with --idle-spin-ms 5000 the daemon used {awake:.2} s of CPU in the 1.5 s after FINISHED: it slept");
    assert!(answered < Duration::from_millis(500), "STATE during the idle busy-wait took {answered:?}");
    let (asleep, _) = cpu_after_last_action("idlesleep", "0");
    assert!(asleep < 0.25, "with --idle-spin-ms 0 the daemon used {asleep:.2} s of CPU in the 1.5 s after FINISHED: it did not sleep");
}

/// Voluntary context switches of process `pid`'s main thread so far.
fn voluntary_switches(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status.lines().find_map(|l| l.strip_prefix("voluntary_ctxt_switches:")).unwrap().trim().parse().unwrap()
}

#[test]
fn the_daemon_never_sleeps_between_the_steps_of_an_instruction_while_it_busy_waits() {
    // A busy-wait longer than the test: every wait for the camera is a spin. A sleep anywhere in
    // the loop shows as a voluntary context switch of the daemon's main thread.
    let mut rig = Rig::new("nosleep", "models/lo-grid", "grid", &["--quiet", "--beam", "1", "--spin-us", "60000000"]);
    let camera = rig.camera();
    let (text, start) = long_grid_episode(6);
    let id = rig.start(&text, start);
    let pid = rig.d.proc.child.id();
    let before = voluntary_switches(pid);
    let (mut seq, mut acts) = (0, Vec::new());
    let mine = lock_step(&rig.op, &camera, &mut seq, &mut acts, |a| a.last == 1);
    let slept = voluntary_switches(pid) - before;
    rig.finished(id, T);
    assert!(mine.len() >= 6, "{} steps", mine.len());
    assert!(slept < mine.len() as u64 / 2, "the daemon slept {slept} times in {} steps", mine.len());
}
