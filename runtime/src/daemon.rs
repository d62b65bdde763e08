//! `runtime daemon`: the on-robot loop. Waits for an instruction on `P/instruction`, then answers
//! every valid frame set of `P/frames` with exactly one action on `P/actions`, until STOP or max
//! steps; then waits for the next instruction. Status events go to `P/status`.
//!
//! Protocol (lock-step, what a camera/base pair must do):
//! - after an instruction is accepted, and after each action, the camera captures one new frame
//!   set and publishes it with the next sequence number and its capture time;
//! - a frame set captured before the instruction was accepted or before the last action was
//!   published shows the robot where it no longer is: it is rejected as stale;
//! - a second instruction while one runs is rejected (`Busy`), not queued: cancel first.
//!
//! Start-up: the services exist first (within milliseconds of the process starting); the model
//! and the atlas load in a worker thread while the main thread answers STATE (`Starting`),
//! refuses START and CANCEL (`NotReady`) and watches for SIGINT/SIGTERM, which end start-up with
//! a SHUTDOWN event and exit status 0 (an atlas build stops between two nodes). READY follows
//! once everything is loaded.
//!
//! Paragraphs: an instruction is split into sentences (`paragraph::sentences`); every sentence
//! is checked before acceptance; they run in order, each from where the robot is, with a
//! SENTENCE event as each begins; a STOP that ends a sentence before the last has `last` = 0.
//!
//! Beam mode: with a known map (and, for visually grounded models, its atlas) the receding
//! horizon beam (width = the manifest's beam width unless `--beam`): each step plans from the
//! robot's committed state with the live frames at its pose and the atlas elsewhere, and commits
//! the first action. Without a map: greedy on the live frames.
//!
//! Fixed memory after start: the navigator's buffers are sized from the manifest at load; frame
//! sets are read in place from shared memory; messages are formatted into stack buffers.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering::SeqCst};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use crate::atlas::{Atlas, LiveWithAtlas};
use crate::beam::World;
use crate::gate::{Accepted, FrameGate, Refused, Window};
use crate::ipc::{self, *};
use crate::model::{Kind, Manifest, Model};
use crate::navigator::Navigator;
use crate::paragraph::sentences;
use crate::observe::Blind;
use crate::pose::{Heading, Pose};
use crate::sail::Map;
use crate::tokenizer::TokenError;
use crate::world::Action;
use crate::{msg, signal};
use iceoryx2::node::NodeWaitFailure;
use iceoryx2::service::port_factory::PortFactory as _;

#[derive(Clone, Debug)]
pub struct DaemonOptions {
    pub model: PathBuf,
    pub map: Option<Map>,
    pub atlas: Option<PathBuf>,
    pub robot: String,
    /// Beam width (default: the manifest's with a map, 1 without).
    pub beam: Option<usize>,
    /// Frame size for language-only models, which have no image spec (vg: the manifest's).
    pub frame_size: u32,
    /// Frame sets older than this are stale.
    pub max_frame_age: Duration,
    /// An instruction with no valid frame set for this long is dropped.
    pub frame_timeout: Duration,
    /// Log every step to stderr.
    pub log_steps: bool,
    /// Busy-wait this long for the next frame set after each action (`ipc::FRAMES_SPIN`; zero: sleep at once).
    pub spin: Duration,
    /// Busy-wait this long for the next request after an instruction's last action (`ipc::IDLE_SPIN`).
    pub idle_spin: Duration,
}

impl DaemonOptions {
    pub fn new(model: PathBuf) -> DaemonOptions {
        DaemonOptions {
            model,
            map: None,
            atlas: None,
            robot: DEFAULT_ROBOT.to_string(),
            beam: None,
            frame_size: 64,
            max_frame_age: Duration::from_secs(2),
            frame_timeout: Duration::from_secs(30),
            log_steps: true,
            spin: FRAMES_SPIN,
            idle_spin: IDLE_SPIN,
        }
    }
}

struct Running {
    id: u64,
    /// The instruction's text (a paragraph: its sentences are `paragraph::sentences` of it).
    text: [u8; MAX_TEXT],
    text_len: usize,
    /// The running sentence (0-based) and how many there are.
    sentence: usize,
    sentences: usize,
    /// Frame sets captured before this (acceptance, then each action's publish time) are stale.
    not_before_ns: u64,
    last_valid: Instant,
    steps: u32,
}

impl Running {
    /// What the frame gate needs of it, the navigator facing `heading`.
    fn window(&self, heading: Heading) -> Window {
        Window { not_before_ns: self.not_before_ns, steps: self.steps, heading }
    }
}

/// Where start-up is, for STATE answers; shared with the loader thread.
#[derive(Default)]
struct Startup {
    stage: AtomicU32,
    /// Atlas build: nodes done, nodes.
    done: AtomicU32,
    total: AtomicU32,
    /// Set on a signal: an atlas build stops at the next node.
    cancel: AtomicBool,
}

const STAGE_MODEL: u32 = 0;
const STAGE_ATLAS_READ: u32 = 1;
const STAGE_ATLAS_BUILD: u32 = 2;

impl Startup {
    fn describe(&self, opts: &DaemonOptions) -> ipc::Msg {
        let map = opts.map.as_ref().map_or("?", |m| m.name);
        match self.stage.load(SeqCst) {
            STAGE_MODEL => msg!("loading the model {}", opts.model.display()),
            STAGE_ATLAS_READ => msg!("reading the atlas {} of map {map}", opts.atlas.as_deref().unwrap_or(std::path::Path::new("?")).display()),
            _ => msg!("building the atlas of map {map} (node {} of {})", self.done.load(SeqCst), self.total.load(SeqCst)),
        }
    }
}

/// What start-up makes.
struct Loaded {
    model: Model,
    atlas: Option<Atlas>,
    width: usize,
    fw: u32,
    fh: u32,
}

/// The daemon's iceoryx2 ports, made first thing at start.
struct Ports {
    node: Node,
    frames_svc: FramesService,
    frames: FramesSubscriber,
    out: Outbox,
    server: InstructionServer,
    ready: WakeupListener,
    status_svc: StatusService,
}

impl Ports {
    fn new(names: &Names) -> Result<Ports> {
        let node = ipc::node(&format!("sailnav-daemon-{}", std::process::id()))?;
        let frames_svc = frames_service(&node, names)?;
        let frames = ctx(frames_svc.subscriber_builder().create(), "frames subscriber")?;
        let status_svc = status_service(&node, names)?;
        let out = Outbox {
            actions: ctx(actions_service(&node, names)?.publisher_builder().create(), "actions publisher")?,
            status: ctx(status_svc.publisher_builder().create(), "status publisher")?,
            notifier: ctx(actions_ready_service(&node, names)?.notifier_builder().create(), "actions-ready notifier")?,
        };
        let server = ctx(instruction_service(&node, names)?.server_builder().create(), "instruction server")?;
        let ready = ctx(wakeup_service(&node, names)?.listener_builder().create(), "frames-ready listener")?;
        Ok(Ports { node, frames_svc, frames, out, server, ready, status_svc })
    }
}

/// What the daemon publishes: every action and status event is followed by an actions-ready
/// notification, so that the base and operators sleep until there is something to read.
struct Outbox {
    actions: ActionsPublisher,
    status: StatusPublisher,
    notifier: WakeupNotifier,
}

impl Outbox {
    fn status(&self, s: StatusMsg) {
        let _ = self.status.send_copy(s);
        let _ = self.notifier.notify();
    }

    fn action(&self, a: ActionMsg) -> Result<()> {
        let sent = ctx(self.actions.send_copy(a), "actions publish");
        let _ = self.notifier.notify();
        sent.map(|_| ())
    }
}

/// After SHUTDOWN: keeps the ports a moment for status subscribers that have not received from
/// this daemon yet (`SHUTDOWN_LINGER`).
fn linger(status_svc: &StatusService) {
    if status_svc.dynamic_config().number_of_subscribers() > 0 {
        std::thread::sleep(SHUTDOWN_LINGER);
    }
}

/// The signal that ends the daemon, if one came: the flag of `signal::install`, or iceoryx2's
/// own record of SIGINT/SIGTERM (a process that did not install the flag's handler).
fn stop_signal(wait: std::result::Result<(), NodeWaitFailure>) -> Option<&'static str> {
    if let Some(s) = signal::requested() {
        return Some(signal::name(s));
    }
    match wait {
        Err(NodeWaitFailure::TerminationRequest) => Some("SIGINT or SIGTERM"),
        _ => None,
    }
}

fn log(m: &ipc::Msg) {
    eprintln!("daemon: {}", m.as_str());
}

pub fn run_daemon(opts: &DaemonOptions) -> Result<()> {
    let mut c = Counters::default();
    if let Some(sig) = signal::requested() {
        eprintln!("daemon: shutting down ({}) during start-up, before the status service existed: no SHUTDOWN event; exit status 0", signal::name(sig));
        return Ok(());
    }
    let names = Names::new(&opts.robot)?;
    let p = Ports::new(&names)?;
    let m = msg!("pid {}, robot {:?}: starting (loading the model {}); STATE is answered, START waits for READY", std::process::id(), opts.robot, opts.model.display());
    log(&m);
    p.out.status(StatusMsg::new(StatusKind::Starting, 0, 0, 0, c, m.as_str()));
    let startup = Arc::new(Startup::default());
    let loader = {
        let (o, s) = (opts.clone(), startup.clone());
        std::thread::Builder::new()
            .name("daemon-start".into())
            .spawn(move || {
                signal::block_in_this_thread();
                load(&o, &s)
            })
            .context("cannot start the loader thread")?
    };
    // Start-up: serve STATE, refuse the rest, watch for signals, until the loader is done.
    let mut wait = Ok(());
    let joined = loop {
        if let Some(sig) = stop_signal(wait) {
            startup.cancel.store(true, SeqCst);
            let m = msg!("shutting down ({sig}) during start-up, while {}; no instruction ran", startup.describe(opts).as_str());
            log(&m);
            p.out.status(StatusMsg::new(StatusKind::Shutdown, ShutdownCode::Signal as u32, 0, 0, c, m.as_str()));
            linger(&p.status_svc);
            // The loader is not waited for: it may be inside tract or a read that cannot be cut
            // short; the process ends with it.
            return Ok(());
        }
        while let Some(req) = ctx(p.server.receive(), "instruction receive")? {
            let r = *req.payload();
            let what = startup.describe(opts);
            let mut resp = match Op::from_u32(r.op) {
                Some(Op::State) => InstructionResponse::new(0, true, Reject::None, msg!("starting: {}", what.as_str()).as_str()),
                op => {
                    let (why, m) = match op {
                        None => (Reject::BadOp, msg!("unknown op {} (1 = start, 2 = cancel, 3 = state)", r.op)),
                        _ => (Reject::NotReady, msg!("the daemon is starting ({}): nothing is queued; send it again after READY (STATE tells)", what.as_str())),
                    };
                    c.instructions_rejected += 1;
                    p.out.status(StatusMsg::new(StatusKind::InstructionRejected, why as u32, 0, 0, c, m.as_str()));
                    log(&msg!("instruction request rejected ({why:?}): {}", m.as_str()));
                    InstructionResponse::new(0, false, why, m.as_str())
                }
            };
            resp.state = DaemonState::Starting as u32;
            if req.send_copy(resp).is_err() {
                log(&msg!("could not answer an instruction request (client gone)"));
            }
        }
        if loader.is_finished() {
            break loader.join();
        }
        wait = p.node.wait(Duration::from_millis(1));
    };
    let loaded = match joined {
        Ok(Ok(l)) => l,
        Ok(Err(e)) => {
            p.out.status(StatusMsg::new(StatusKind::Shutdown, ShutdownCode::StartFailed as u32, 0, 0, c, msg!("start-up failed: {e:#}").as_str()));
            linger(&p.status_svc);
            return Err(e);
        }
        Err(_) => {
            let m = "start-up failed: the loader thread panicked";
            p.out.status(StatusMsg::new(StatusKind::Shutdown, ShutdownCode::StartFailed as u32, 0, 0, c, m));
            linger(&p.status_svc);
            bail!("{m}");
        }
    };
    serve(opts, p, loaded, c)
}

/// Start-up's work, in the loader thread: the manifest, the model and (with a map, for a
/// visually grounded model) the atlas.
fn load(opts: &DaemonOptions, startup: &Startup) -> Result<Loaded> {
    let manifest = Manifest::load(&opts.model)?;
    let vg = manifest.kind == Kind::Vg;
    let width = manifest.beam(opts.beam, opts.map.is_some());
    if width > 1 && opts.map.is_none() && vg {
        bail!("--beam {width} plans over imagined poses: it needs --map (and its atlas); without a map the daemon is greedy");
    }
    let mut model = Model::load_with(&opts.model, manifest, width)?;
    let (fw, fh) = match model.image() {
        Some(img) => (img.width as u32, img.height as u32),
        None => (opts.frame_size, opts.frame_size),
    };
    let atlas = match (&opts.map, vg) {
        (Some(map), true) => Some(match &opts.atlas {
            Some(path) => {
                startup.stage.store(STAGE_ATLAS_READ, SeqCst);
                Atlas::load(path, &model, map)?
            }
            None => {
                startup.stage.store(STAGE_ATLAS_BUILD, SeqCst);
                eprintln!("daemon: no --atlas given; building the atlas of map {} (render + backbone)", map.name);
                Atlas::build_with(&mut model, map, &mut |done, total| {
                    startup.done.store(done as u32, SeqCst);
                    startup.total.store(total as u32, SeqCst);
                    !startup.cancel.load(SeqCst)
                })?
            }
        }),
        _ => None,
    };
    Ok(Loaded { model, atlas, width, fw, fh })
}

fn serve(opts: &DaemonOptions, p: Ports, loaded: Loaded, c: Counters) -> Result<()> {
    let Loaded { model, atlas, width, fw, fh } = loaded;
    let vg = model.kind() == Kind::Vg;
    let name = model.manifest.name.clone();
    let mut nav = Navigator::new(model)?;
    // The heap's first warm-up window: every plan run once, so the steady steps' high-water is
    // compared with the widest rung's even where the first steps' beams stayed narrow.
    let mut watch = crate::heap::LoopWatch::new(30);
    watch.begin();
    nav.model.run_every_plan()?;
    watch.end();
    let Ports { node, frames_svc, frames, out, server, ready, status_svc } = p;

    let mode = if width > 1 { Mode::RecedingHorizon } else { Mode::Greedy };
    let mode_text = match (mode, opts.map.as_ref(), vg) {
        (Mode::RecedingHorizon, Some(m), true) => msg!("receding-horizon beam (width {width}) on map {} with the atlas for imagined poses, live frames at the robot's", m.name),
        (Mode::RecedingHorizon, Some(m), false) => msg!("receding-horizon beam (width {width}) on map {} (language only: frames are not looked at)", m.name),
        (Mode::RecedingHorizon, None, _) => msg!("receding-horizon beam (width {width}) without a map (language only, dead reckoning)"),
        (_, Some(m), _) => msg!("greedy (width 1) on map {}", m.name),
        _ => msg!("greedy (width 1) without a map: live frames only, dead-reckoned pose"),
    };
    let gate: FrameGate = FrameGate::new(fw, fh, opts.max_frame_age);
    log(&msg!("model {name}, robot {:?}, frames {fw}x{fh} ({} bytes); mode: {}", opts.robot, gate.frame_bytes(), mode_text.as_str()));
    let scratch = vec![0i64; nav.model.manifest.max_tokens];
    let mut s = Serving {
        opts,
        nav,
        atlas,
        vg,
        mode_text,
        gate,
        running: None,
        next_id: 1,
        c,
        scratch,
        watch,
        spin_until: Instant::now(),
        out: &out,
    };
    s.send_status(StatusMsg::new(StatusKind::Ready, mode as u32, 0, 0, s.c, s.mode_text.as_str()));

    let mut housekeeping = Instant::now();
    // While an instruction runs the daemon busy-waits for the next frame set until `spin_until` (set
    // after each action), then sleeps in the frames-ready listener: a notifying camera wakes it at
    // once; one that does not is drained every FRAMES_FALLBACK. Idle, it polls every 1 ms, but only
    // once the busy-wait after the last action (`idle_spin`) is over: an instruction that follows
    // soon finds the core awake (ipc::IDLE_SPIN says why).
    let wait = |running: bool, spin_until: Instant| {
        if running || Instant::now() < spin_until {
            wait_for_frames(&frames, &ready, spin_until, || server.has_requests().unwrap_or(true) || signal::requested().is_some());
            stop_signal(node.wait(Duration::ZERO))
        } else {
            stop_signal(node.wait(Duration::from_millis(1)))
        }
    };
    let sig = loop {
        if let Some(sig) = wait(s.running.is_some(), s.spin_until) {
            break sig;
        }
        while let Some(req) = ctx(server.receive(), "instruction receive")? {
            let resp = s.request(req.payload());
            if req.send_copy(resp).is_err() {
                log(&msg!("could not answer an instruction request (client gone)"));
            }
        }
        while let Some(sample) = ctx(frames.receive(), "frames receive")? {
            let received = (Instant::now(), now_ns());
            s.frame_set(sample.user_header(), sample.payload(), sample.header().publisher_id(), received);
        }
        // Housekeeping: is the camera still there?
        if housekeeping.elapsed() > Duration::from_millis(100) {
            housekeeping = Instant::now();
            if s.running.is_some() {
                node.try_cleanup_dead_nodes();
                s.check_camera(frames_svc.dynamic_config().number_of_publishers() > 0);
            }
        }
    };
    s.shut_down(sig);
    linger(&status_svc);
    Ok(())
}

/// The serving loop's state after start-up: the navigator, the instruction that runs, the frame
/// gate and the counters. Each event of the loop (a request, a frame set, a camera check, the
/// shutdown) is one method.
struct Serving<'a> {
    opts: &'a DaemonOptions,
    nav: Navigator,
    atlas: Option<Atlas>,
    vg: bool,
    mode_text: ipc::Msg,
    gate: FrameGate,
    running: Option<Running>,
    next_id: u64,
    c: Counters,
    /// Token scratch for checking every sentence of a paragraph before accepting it.
    scratch: Vec<i64>,
    /// The heap's check of this loop (heap.rs), logged at shutdown; warm-up: one instruction's worth.
    watch: crate::heap::LoopWatch,
    /// The loop busy-waits for frames until then (`DaemonOptions::spin` after an action or a START).
    spin_until: Instant,
    out: &'a Outbox,
}

impl Serving<'_> {
    fn send_status(&self, s: StatusMsg) {
        self.out.status(s);
    }

    /// Ends the running instruction with a DROPPED event (and says why in the log).
    fn drop_running(&mut self, why: DropReason, frame_sequence: u64, m: &ipc::Msg) {
        let Some(run) = self.running.take() else { return };
        log(m);
        self.c.instructions_dropped += 1;
        self.send_status(StatusMsg::new(StatusKind::Dropped, why as u32, run.id, frame_sequence, self.c, m.as_str()));
    }

    /// One instruction request: its answer, with the state it leaves the daemon in.
    fn request(&mut self, r: &InstructionRequest) -> InstructionResponse {
        let mut resp = self.answer(r);
        resp.state = if self.running.is_some() { DaemonState::Running } else { DaemonState::Idle } as u32;
        if resp.accepted == 1 && r.op == Op::Start as u32 {
            log(&msg!("instruction {} accepted at {}: {:?}", resp.instruction_id, self.nav.pose(), text_prefix(r)));
        } else if resp.accepted == 0 {
            log(&msg!("instruction request rejected ({:?}): {}", resp.reject(), resp.message()));
        }
        resp
    }

    fn answer(&mut self, r: &InstructionRequest) -> InstructionResponse {
        let opts = self.opts;
        let reject = |s: &mut Self, why: Reject, m: ipc::Msg| {
            s.c.instructions_rejected += 1;
            s.send_status(StatusMsg::new(StatusKind::InstructionRejected, why as u32, 0, 0, s.c, m.as_str()));
            InstructionResponse::new(0, false, why, m.as_str())
        };
        match Op::from_u32(r.op) {
            Some(Op::State) => {
                return match self.running.as_ref() {
                    Some(run) => InstructionResponse::new(run.id, true, Reject::None, msg!("running instruction {}: {} steps, sentence {} of {}", run.id, run.steps, run.sentence + 1, run.sentences).as_str()),
                    None => InstructionResponse::new(0, true, Reject::None, msg!("idle, ready for an instruction; mode: {}", self.mode_text.as_str()).as_str()),
                };
            }
            Some(Op::Cancel) => {
                return match self.running.take() {
                    Some(run) => {
                        self.c.instructions_dropped += 1;
                        let m = msg!("instruction {} cancelled after {} steps", run.id, run.steps);
                        self.send_status(StatusMsg::new(StatusKind::Dropped, DropReason::Cancelled as u32, run.id, 0, self.c, m.as_str()));
                        InstructionResponse::new(run.id, true, Reject::None, m.as_str())
                    }
                    None => reject(self, Reject::NotRunning, msg!("nothing to cancel: no instruction is running")),
                };
            }
            Some(Op::Start) => {}
            None => return reject(self, Reject::BadOp, msg!("unknown op {} (1 = start, 2 = cancel, 3 = state)", r.op)),
        }
        if let Some(run) = self.running.as_ref() {
            let m = msg!("instruction {} is running (step {}); instructions are not queued: cancel it or wait until it finishes", run.id, run.steps);
            return reject(self, Reject::Busy, m);
        }
        let (text, start, n) = match read_start(r, opts.map.as_ref(), &self.nav.model.vocab, &mut self.scratch) {
            Ok(v) => v,
            Err((why, m)) => return reject(self, why, m),
        };
        let first = sentences(text).next().unwrap_or(text);
        if let Err(e) = self.nav.begin(first, start) {
            let (why, m) = match e.downcast_ref::<TokenError>() {
                Some(TokenError::Empty) => (Reject::Empty, msg!("{e}")),
                Some(TokenError::TooLong { .. }) => (Reject::TooLong, msg!("{e}")),
                Some(TokenError::Control(_)) => (Reject::ControlCharacter, msg!("{e}")),
                None => (Reject::Error, msg!("{e:#}")),
            };
            return reject(self, why, m);
        }
        let id = self.next_id;
        self.next_id += 1;
        self.c.instructions_accepted += 1;
        let accepted = StatusMsg::new(StatusKind::Accepted, 0, id, 0, self.c, text);
        let mut buf = [0u8; MAX_TEXT];
        buf[..text.len()].copy_from_slice(text.as_bytes());
        let run = Running { id, text: buf, text_len: text.len(), sentence: 0, sentences: n, not_before_ns: accepted.timestamp_ns, last_valid: Instant::now(), steps: 0 };
        self.send_status(accepted);
        send_sentence(self.out, &run, 0, self.c);
        self.running = Some(run);
        self.spin_until = Instant::now() + self.opts.spin;
        InstructionResponse::new(id, true, Reject::None, "accepted")
    }

    /// One frame set from the camera, received at `received` (monotonic, wall ns): through the
    /// gate, and a valid one while an instruction runs answered with exactly one action.
    fn frame_set(&mut self, h: &FrameHeader, payload: &[u8], origin: iceoryx2::identifiers::UniquePublisherId, received: (Instant, u64)) {
        let (t_recv, recv_ns) = received;
        self.c.frames_received += 1;
        let id = self.running.as_ref().map_or(0, |r| r.id);
        let window = self.running.as_ref().map(|r| r.window(self.nav.pose().heading));
        let heading_mismatch = match self.gate.check(h, origin, payload.len(), recv_ns, window, &mut self.c.sequence_gaps) {
            Ok(Accepted::Valid { heading_mismatch }) => heading_mismatch,
            Ok(Accepted::Idle) => {
                self.c.frames_idle += 1;
                return;
            }
            Err(Refused { why, message: m }) => {
                self.c.count_refusal(why);
                log(&msg!("frame set {} rejected ({why:?}): {}; rejected so far {}", h.sequence, m.as_str(), self.c.rejected()));
                self.send_status(StatusMsg::new(StatusKind::FrameRejected, why as u32, id, h.sequence, self.c, m.as_str()));
                return;
            }
        };
        // The gate answers Valid only while an instruction runs.
        if self.running.is_none() {
            return;
        }
        if heading_mismatch {
            self.c.heading_mismatches += 1;
        }
        self.c.frames_valid += 1;
        self.step(h, payload, t_recv, recv_ns);
    }

    /// The navigator's step on a valid frame set, and what follows from it: the next sentence,
    /// the action published, the instruction finished.
    fn step(&mut self, h: &FrameHeader, payload: &[u8], t_recv: Instant, recv_ns: u64) {
        // The heap's window is the step up to the action's publish (not the logging after it).
        self.watch.begin();
        let opts = self.opts;
        if let Some(run) = self.running.as_mut() {
            run.last_valid = Instant::now();
        }
        let pose = self.nav.pose();
        let world = match &opts.map {
            Some(m) => World::Known(m),
            None => World::Unknown,
        };
        let result = if self.vg {
            self.nav.step(world, &mut LiveWithAtlas { pose, frames: payload, atlas: self.atlas.as_mut() })
        } else {
            self.nav.step(world, &mut Blind)
        };
        let action = match result {
            Ok(a) => a,
            Err(e) => {
                self.watch.end();
                return self.drop_running(DropReason::Error, h.sequence, &msg!("step failed: {e:#}"));
            }
        };
        let Some(run) = self.running.as_mut() else { return };
        run.steps += 1;
        let after = self.nav.pose();
        // A STOP that ends a sentence before the last: the next sentence begins where the robot
        // is, and this action is not the instruction's last.
        let next_sentence = self.nav.stopped() && action == Action::Stop && run.sentence + 1 < run.sentences;
        if next_sentence {
            run.sentence += 1;
            let begun = match sentence_of(run, run.sentence) {
                Some(s) => self.nav.begin(s, after),
                None => Err(anyhow::anyhow!("sentence {} is missing", run.sentence + 1)),
            };
            if let Err(e) = begun {
                let m = msg!("sentence {} of {} failed to begin: {e:#}", run.sentence + 1, run.sentences);
                self.watch.end();
                return self.drop_running(DropReason::Error, h.sequence, &m);
            }
        }
        let last = self.nav.stopped();
        let pub_ns = now_ns();
        let latency_ns = t_recv.elapsed().as_nanos() as u64;
        let handoff_ns = recv_ns.saturating_sub(h.timestamp_ns);
        let a = ActionMsg {
            instruction_id: run.id,
            frame_sequence: h.sequence,
            latency_ns,
            handoff_ns,
            step: run.steps,
            action: action.index() as u32,
            x: after.x,
            y: after.y,
            heading: after.heading.degrees().into(),
            last: last as u32,
        };
        run.not_before_ns = pub_ns;
        match self.out.action(a) {
            Ok(()) => self.c.actions += 1,
            Err(e) => log(&msg!("could not publish the action: {e:#}")),
        }
        self.spin_until = Instant::now() + if last { opts.idle_spin } else { opts.spin };
        self.watch.end();
        if opts.log_steps {
            let st = self.nav.stats();
            log(&msg!(
                "instruction {} step {} frame {}: {} -> {} ({}); step {:.2} ms (navigator {:.2}: backbone {:.2}, head {:.2}, decoder {:.2}, {} backbone runs, {} head rows, {} decoder rows), handoff {:.3} ms",
                run.id,
                run.steps,
                h.sequence,
                pose,
                action.name(),
                after,
                latency_ns as f64 / 1e6,
                st.total.as_secs_f64() * 1e3,
                st.backbone.as_secs_f64() * 1e3,
                st.head.as_secs_f64() * 1e3,
                st.decoder.as_secs_f64() * 1e3,
                st.backbone_runs,
                st.head_rows,
                st.decoder_rows,
                handoff_ns as f64 / 1e6
            ));
        }
        if next_sentence {
            send_sentence(self.out, run, h.sequence, self.c);
        }
        if last {
            let code = if action == Action::Stop {
                Finish::Stop
            } else if run.sentence + 1 < run.sentences {
                Finish::SentenceMaxSteps
            } else {
                Finish::MaxSteps
            };
            self.c.instructions_finished += 1;
            let why = match code {
                Finish::Stop => msg!("STOP"),
                Finish::MaxSteps => msg!("max steps"),
                Finish::SentenceMaxSteps => msg!("sentence {} of {} reached max steps; sentences {}..{} not run", run.sentence + 1, run.sentences, run.sentence + 2, run.sentences),
            };
            let m = msg!("instruction {} finished after {} steps at {} ({})", run.id, run.steps, after, why.as_str());
            log(&m);
            let finished = StatusMsg::new(StatusKind::Finished, code as u32, run.id, h.sequence, self.c, m.as_str());
            self.running = None;
            self.send_status(finished);
        }
    }

    /// Every 100 ms while an instruction runs: drops it when the camera is gone or silent.
    fn check_camera(&mut self, camera_present: bool) {
        let Some(run) = &self.running else { return };
        let drop = if !camera_present {
            Some((DropReason::CameraGone, msg!("instruction {} dropped after {} steps: the camera is gone (no frames publisher)", run.id, run.steps)))
        } else if run.last_valid.elapsed() > self.opts.frame_timeout {
            Some((DropReason::FrameTimeout, msg!("instruction {} dropped after {} steps: no valid frame set for {} ms", run.id, run.steps, self.opts.frame_timeout.as_millis())))
        } else {
            None
        };
        if let Some((code, m)) = drop {
            self.drop_running(code, 0, &m);
            self.gate.reset();
        }
    }

    /// On a signal: the counters in the log, the running instruction dropped, SHUTDOWN.
    fn shut_down(mut self, sig: &str) {
        let c = &self.c;
        let m = msg!(
            "shutting down ({sig}); frames {} received, {} valid, {} idle, {} rejected (size {}, layout {}, sequence {}, stale {}, heading {}), {} gaps; {} actions; instructions {} accepted, {} rejected, {} finished, {} dropped",
            c.frames_received, c.frames_valid, c.frames_idle, c.rejected(), c.rejected_size, c.rejected_layout, c.rejected_sequence, c.rejected_stale, c.rejected_heading, c.sequence_gaps,
            c.actions, c.instructions_accepted, c.instructions_rejected, c.instructions_finished, c.instructions_dropped
        );
        log(&m);
        eprintln!("daemon: {}", self.watch);
        if let Some(run) = self.running.take() {
            self.c.instructions_dropped += 1;
            self.send_status(StatusMsg::new(StatusKind::Dropped, DropReason::Cancelled as u32, run.id, 0, self.c, "the daemon is shutting down"));
        }
        self.send_status(StatusMsg::new(StatusKind::Shutdown, ShutdownCode::Signal as u32, 0, 0, self.c, m.as_str()));
    }
}

/// Sentence `k` (0-based) of the running instruction.
fn sentence_of(run: &Running, k: usize) -> Option<&str> {
    let text = std::str::from_utf8(&run.text[..run.text_len]).ok()?;
    sentences(text).nth(k)
}

/// The SENTENCE event of the running sentence; `frame_sequence` = the frame set whose action
/// ended the one before (0 for the first).
fn send_sentence(out: &Outbox, run: &Running, frame_sequence: u64, c: Counters) {
    let m = msg!("sentence {} of {}: {}", run.sentence + 1, run.sentences, sentence_of(run, run.sentence).unwrap_or(""));
    out.status(StatusMsg::new(StatusKind::Sentence, run.sentence as u32 + 1, run.id, frame_sequence, c, m.as_str()));
}

/// What a START request asks, or why it is refused: its text (UTF-8 within the text field, no control
/// characters, at least one sentence with words, every sentence within the tokenizer's limits), its start
/// pose (on `map`'s nodes when the daemon knows a map; required then) and its sentence count. Pure: the
/// daemon's answer to a START and `runtime fuzz`'s request target call it alike.
pub fn read_start<'r>(r: &'r InstructionRequest, map: Option<&Map>, vocab: &crate::tokenizer::Vocab, scratch: &mut [i64]) -> Result<(&'r str, Pose, usize), (Reject, ipc::Msg)> {
    if r.text_len as usize > MAX_TEXT {
        return Err((Reject::TooLong, msg!("text_len {} exceeds the {MAX_TEXT}-byte text field", r.text_len)));
    }
    let text = std::str::from_utf8(&r.text[..r.text_len as usize])
        .map_err(|e| (Reject::NotUtf8, msg!("the text is not UTF-8 (invalid byte at {})", e.valid_up_to())))?;
    let heading = u16::try_from(r.start_heading).ok().and_then(|d| Heading::from_degrees(d).ok());
    let start = match (map, r.has_start == 1) {
        (Some(m), true) => {
            let Some(h) = heading.filter(|_| m.node_at(r.start_x, r.start_y).is_some()) else {
                return Err((Reject::BadStart, msg!("start ({}, {}, {}) is not a node and heading of map {}", r.start_x, r.start_y, r.start_heading, m.name)));
            };
            Pose::new(r.start_x, r.start_y, h)
        }
        (Some(m), false) => return Err((Reject::BadStart, msg!("the daemon knows map {}: the request needs a start pose (has_start = 1)", m.name))),
        (None, true) => {
            let Some(h) = heading else {
                return Err((Reject::BadStart, msg!("start heading {} is not 0, 90, 180 or 270", r.start_heading)));
            };
            Pose::new(r.start_x, r.start_y, h)
        }
        (None, false) => Pose::new(0, 0, Heading::North),
    };
    // A paragraph: every sentence must be readable before the first one runs.
    if let Some(i) = text.bytes().position(|b| b.is_ascii_control() && !b.is_ascii_whitespace()) {
        return Err((Reject::ControlCharacter, msg!("{}", TokenError::Control(i))));
    }
    let n = sentences(text).count();
    if n == 0 {
        return Err((Reject::Empty, msg!("the instruction is empty: no sentence has words (sentences end at . ! ?; a bare position label such as \"this is 4\" is not a sentence)")));
    }
    for (k, s) in sentences(text).enumerate() {
        if let Err(e) = vocab.encode_into(s, scratch) {
            let why = if matches!(e, TokenError::TooLong { .. }) { Reject::TooLong } else { Reject::Error };
            // The sentence's first 40 characters name it (no allocation: a slice).
            let head = &s[..s.char_indices().nth(40).map_or(s.len(), |(i, _)| i)];
            return Err((why, msg!("sentence {} of {n} ({head:?}...): {e}", k + 1)));
        }
    }
    Ok((text, start, n))
}

fn text_prefix(r: &InstructionRequest) -> &str {
    let b = &r.text[..(r.text_len as usize).min(MAX_TEXT).min(80)];
    match std::str::from_utf8(b) {
        Ok(s) => s,
        Err(e) => std::str::from_utf8(&b[..e.valid_up_to()]).unwrap_or(""),
    }
}

/// Loads the map named `name` (for `--map`).
pub fn load_map(sail: &std::path::Path, name: &str) -> Result<Map> {
    crate::sail::load_map(sail, name).with_context(|| format!("map {name}"))
}
