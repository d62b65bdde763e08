//! The robot's shared-memory interface over iceoryx2 (0.10): every service name, sample type and
//! quality-of-service setting, declared once. The README's "IPC wire format" section documents
//! these types byte for byte; `export/ipc_client.py` mirrors them with ctypes.
//!
//! Services, under a robot prefix `P` (`--robot`, default "sailnav"):
//!
//! | service            | pattern           | payload                              | who → who            |
//! |--------------------|-------------------|--------------------------------------|----------------------|
//! | `P/frames`         | publish-subscribe | `[u8]` slice + user header `FrameHeader` | camera → daemon  |
//! | `P/actions`        | publish-subscribe | `ActionMsg`                          | daemon → base        |
//! | `P/instruction`    | request-response  | `InstructionRequest` → `InstructionResponse` | operator ↔ daemon |
//! | `P/status`         | publish-subscribe | `StatusMsg`                          | daemon → anyone      |
//! | `P/sim`            | request-response  | `SimRequest` → `SimResponse`         | driver ↔ simulated robot |
//! | `P/frames-ready`   | event             | —                                    | camera → daemon      |
//! | `P/actions-ready`  | event             | —                                    | daemon → base, operators |
//!
//! The two events let every process sleep until there is something to read (with a 1 ms fallback
//! for a peer that does not notify).
//!
//! Timestamps are CLOCK_MONOTONIC nanoseconds (Python: `time.clock_gettime_ns(time.CLOCK_MONOTONIC)`),
//! comparable between processes of one machine.

use std::fmt::Write as _;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use iceoryx2::service::port_factory::request_response::PortFactory as ReqResFactory;

use crate::pose::{BadHeading, Heading, Pose};
use crate::world::Action;

/// Version of the frame layout (header fields + 4 views FRONT, LEFT, BACK, RIGHT, each H × W × 3
/// RGB, row-major). A daemon rejects any other.
pub const LAYOUT_VERSION: u32 = 1;
/// `FrameHeader::heading` when the camera does not know the heading.
pub const HEADING_UNKNOWN: u32 = u32::MAX;
/// Capacity of an instruction's text, bytes of UTF-8.
pub const MAX_TEXT: usize = 1024;
/// Capacity of a response's or status event's message, bytes of UTF-8.
pub const MAX_MESSAGE: usize = 256;

pub const DEFAULT_ROBOT: &str = "sailnav";

/// Subscriber queue of the frames service: a lock-step camera has at most one frame set in
/// flight; the rest is slack for a camera that publishes too fast (gaps are counted).
pub const FRAMES_BUFFER: usize = 8;
pub const ACTIONS_BUFFER: usize = 32;
pub const STATUS_BUFFER: usize = 256;

// The services' limits, set explicitly on every service this crate opens or creates (and in
// `export/ipc_client.py`), so that whichever process creates a service first, it has these. They
// are iceoryx2 0.10's defaults: a process that opens the services without setting them (an
// older client) is compatible. The README's wire-format section lists them.

/// Publish-subscribe services (`P/frames`, `P/actions`, `P/status`): publishers at most (a
/// camera and a spare; the daemon and a spare).
pub const MAX_PUBLISHERS: usize = 2;
/// Subscribers at most per publish-subscribe service.
pub const MAX_SUBSCRIBERS: usize = 8;
/// Samples a subscriber holds at once (read and not yet released).
pub const SUBSCRIBER_MAX_BORROWED: usize = 2;
/// Samples a late subscriber gets on connecting: none. A client that starts after the daemon
/// learns its state with a STATE request, not from old status events.
pub const HISTORY: usize = 0;
/// Processes (iceoryx2 nodes) that may have one service open at once.
pub const MAX_NODES: usize = 20;
/// Request-response services (`P/instruction`, `P/sim`): servers at most (the daemon and a spare).
pub const MAX_SERVERS: usize = 2;
/// Clients at most per request-response service.
pub const MAX_CLIENTS: usize = 8;
/// Requests one client may have in flight (sent, response not yet taken).
pub const MAX_ACTIVE_REQUESTS: usize = 4;
/// Responses buffered per request.
pub const RESPONSE_BUFFER: usize = 2;
/// Event services (`P/frames-ready`, `P/actions-ready`): listeners and notifiers at most, and the largest event id.
pub const MAX_LISTENERS: usize = 16;
pub const MAX_NOTIFIERS: usize = 16;
pub const EVENT_MAX_NODES: usize = 36;
pub const EVENT_ID_MAX: usize = 255;

/// How far in the future a frame set's capture time may be and still be taken (ns). Capture
/// times are CLOCK_MONOTONIC, the one clock every process of the machine reads, and a camera
/// stamps a frame set before it publishes it, so the capture time is never after the daemon takes
/// the frame set; 1 ms only admits a camera whose clock counts whole milliseconds (rounded up).
/// Anything later is a clock or header error, rejected as stale.
pub const FUTURE_TOLERANCE_NS: u64 = 1_000_000;

/// How long the daemon keeps its ports after SHUTDOWN (when the status service has subscribers).
/// iceoryx2 connects a subscriber to a publisher when the subscriber receives, and the samples of
/// a publisher that is gone cannot be read: a subscriber that never received from this daemon
/// gets SHUTDOWN only if it receives within this time.
pub const SHUTDOWN_LINGER: Duration = Duration::from_millis(100);

/// A `u32` wire code declared once: the enum, its values, `ALL` and `from_u32`. The values are
/// the wire format (README, `export/ipc_client.py`): never renumber one.
macro_rules! wire_enum {
    ($(#[$m:meta])* $name:ident { $($(#[$vm:meta])* $var:ident = $v:literal),* $(,)? }) => {
        $(#[$m])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        #[repr(u32)]
        pub enum $name { $($(#[$vm])* $var = $v),* }
        impl $name {
            pub const ALL: &'static [$name] = &[$($name::$var),*];
            pub fn from_u32(v: u32) -> ::core::option::Option<$name> {
                match v { $($v => ::core::option::Option::Some($name::$var),)* _ => ::core::option::Option::None }
            }
        }
    };
}

// ---------------------------------------------------------------------------------------------
// Sample types. All `repr(C)`, little-endian on the machines we run on, no implicit padding.

/// Header of a frame set (the user header of `P/frames`; the payload is the `[u8]` slice of
/// 4 × height × width × 3 bytes). 32 bytes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("SailnavFrameHeader")]
#[repr(C)]
pub struct FrameHeader {
    /// Increases by one per frame set published by one camera (publisher).
    pub sequence: u64,
    /// Capture time, CLOCK_MONOTONIC ns.
    pub timestamp_ns: u64,
    /// `LAYOUT_VERSION`.
    pub layout_version: u32,
    /// The base's heading in degrees (0, 90, 180, 270), or `HEADING_UNKNOWN`.
    pub heading: u32,
    pub width: u32,
    pub height: u32,
}

/// One committed action (`P/actions`). 56 bytes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("SailnavAction")]
#[repr(C)]
pub struct ActionMsg {
    pub instruction_id: u64,
    /// `FrameHeader::sequence` of the frame set this action answers.
    pub frame_sequence: u64,
    /// The step's latency: frame set taken from shared memory → action published, ns.
    pub latency_ns: u64,
    /// IPC handoff: frame capture timestamp → the daemon has the frame set, ns.
    pub handoff_ns: u64,
    /// 1 for the instruction's first action.
    pub step: u32,
    /// 0 MOVE, 1 LEFT, 2 RIGHT, 3 STOP.
    pub action: u32,
    /// The pose the daemon expects after the action.
    pub x: i32,
    pub y: i32,
    pub heading: u32,
    /// 1 when this action ends the instruction (STOP, or max steps reached).
    pub last: u32,
}

wire_enum!(
    /// `InstructionRequest::op`.
    Op {
        Start = 1,
        /// Cancels the running instruction; the text is ignored.
        Cancel = 2,
        /// Answers at once with the daemon's state (`InstructionResponse::state`), also while it
        /// starts; the text is ignored. A client that starts after the daemon asks this.
        State = 3,
    }
);

/// Request of `P/instruction`. 1048 bytes.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("SailnavInstructionRequest")]
#[repr(C)]
pub struct InstructionRequest {
    /// `Op`.
    pub op: u32,
    /// Bytes of `text` used.
    pub text_len: u32,
    /// 1 when `start_*` hold the start pose (required when the daemon knows the map).
    pub has_start: u32,
    pub start_x: i32,
    pub start_y: i32,
    pub start_heading: u32,
    /// UTF-8, not NUL-terminated.
    pub text: [u8; MAX_TEXT],
}

impl Default for InstructionRequest {
    fn default() -> Self {
        InstructionRequest { op: Op::Start as u32, text_len: 0, has_start: 0, start_x: 0, start_y: 0, start_heading: 0, text: [0; MAX_TEXT] }
    }
}

impl InstructionRequest {
    /// A START request; text longer than `MAX_TEXT` is cut (the daemon then sees the cut text).
    pub fn start(text: &[u8], start: Option<Pose>) -> Self {
        let mut r = InstructionRequest::default();
        let n = text.len().min(MAX_TEXT);
        r.text[..n].copy_from_slice(&text[..n]);
        r.text_len = n as u32;
        if let Some(p) = start {
            r.has_start = 1;
            r.start_x = p.x;
            r.start_y = p.y;
            r.start_heading = p.heading.degrees().into();
        }
        r
    }

    pub fn cancel() -> Self {
        InstructionRequest { op: Op::Cancel as u32, ..Default::default() }
    }

    pub fn state() -> Self {
        InstructionRequest { op: Op::State as u32, ..Default::default() }
    }
}

wire_enum!(
/// Why an instruction request was refused (`InstructionResponse::reason`).
Reject {
    None = 0,
    Empty = 1,
    TooLong = 2,
    NotUtf8 = 3,
    ControlCharacter = 4,
    /// Another instruction is running (requests are not queued: cancel it, or wait for FINISHED).
    Busy = 5,
    /// Missing or impossible start pose.
    BadStart = 6,
    BadOp = 7,
    /// CANCEL with nothing running.
    NotRunning = 8,
    Error = 9,
    /// The daemon is still starting (loading the model or the atlas): START and CANCEL are
    /// refused until READY; ask STATE.
    NotReady = 10,
}
);

wire_enum!(
    /// `InstructionResponse::state`: the daemon's state once it has handled the request.
    DaemonState {
        /// Start-up: the model or the atlas is loading; only STATE is served.
        Starting = 1,
        /// Ready, no instruction running.
        Idle = 2,
        /// An instruction runs (`instruction_id` names it in a STATE response).
        Running = 3,
    }
);

/// Response of `P/instruction`. 280 bytes.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("SailnavInstructionResponse")]
#[repr(C)]
pub struct InstructionResponse {
    /// The id actions and status events carry (0 when rejected).
    pub instruction_id: u64,
    /// 1 accepted, 0 rejected.
    pub accepted: u32,
    /// `Reject` code.
    pub reason: u32,
    pub message_len: u32,
    pub message: [u8; MAX_MESSAGE],
    /// `DaemonState` once the request was handled (0 from a daemon older than the field, which
    /// was reserved).
    pub state: u32,
}

impl InstructionResponse {
    pub fn new(instruction_id: u64, accepted: bool, reason: Reject, message: &str) -> Self {
        let mut r = InstructionResponse { instruction_id, accepted: accepted as u32, reason: reason as u32, message_len: 0, message: [0; MAX_MESSAGE], state: 0 };
        r.message_len = copy_text(&mut r.message, message) as u32;
        r
    }

    pub fn message(&self) -> &str {
        text_of(&self.message, self.message_len)
    }

    pub fn reject(&self) -> Option<Reject> {
        Reject::from_u32(self.reason)
    }

    pub fn state(&self) -> Option<DaemonState> {
        DaemonState::from_u32(self.state)
    }
}

/// Counters of a daemon since it started (in every `StatusMsg`). 128 bytes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend, serde::Serialize)]
#[type_name("SailnavCounters")]
#[repr(C)]
pub struct Counters {
    pub frames_received: u64,
    /// Frame sets that got an action.
    pub frames_valid: u64,
    /// Well-formed frame sets received while no instruction ran (ignored, not answered).
    pub frames_idle: u64,
    pub rejected_size: u64,
    pub rejected_layout: u64,
    pub rejected_sequence: u64,
    pub rejected_stale: u64,
    pub rejected_heading: u64,
    /// Sequence numbers skipped by a camera (frame sets lost before the daemon had them).
    pub sequence_gaps: u64,
    pub actions: u64,
    pub instructions_accepted: u64,
    pub instructions_rejected: u64,
    pub instructions_finished: u64,
    pub instructions_dropped: u64,
    /// Valid frame sets whose heading differs from the navigator's (acted on anyway).
    pub heading_mismatches: u64,
    pub _reserved: u64,
}

impl Counters {
    pub fn rejected(&self) -> u64 {
        self.rejected_size + self.rejected_layout + self.rejected_sequence + self.rejected_stale + self.rejected_heading
    }

    /// Counts a refused frame set under its reason.
    pub fn count_refusal(&mut self, why: Refusal) {
        match why {
            Refusal::Size => self.rejected_size += 1,
            Refusal::Layout => self.rejected_layout += 1,
            Refusal::Sequence => self.rejected_sequence += 1,
            Refusal::Stale => self.rejected_stale += 1,
            Refusal::Heading => self.rejected_heading += 1,
        }
    }
}

wire_enum!(
/// `StatusMsg::kind`.
StatusKind {
    /// The daemon serves; `code` = `Mode`.
    Ready = 1,
    /// An instruction began (`instruction_id`); `timestamp_ns` is the acceptance time: frame sets
    /// captured before it are stale.
    Accepted = 2,
    /// The instruction ended normally; `code` = `Finish`.
    Finished = 3,
    /// The instruction was abandoned; `code` = `DropReason`.
    Dropped = 4,
    /// A frame set was refused; `code` = `Refusal`; `frame_sequence` names it.
    FrameRejected = 5,
    /// The daemon is going down; `code` = `ShutdownCode`. Also sent when a signal or a failure
    /// ends start-up (the status service exists from the first moments of start-up).
    Shutdown = 6,
    /// A request was refused (`code` = `Reject`).
    InstructionRejected = 7,
    /// A sentence of the running instruction begins (`code` = its 1-based index; the message
    /// says "sentence k of n: text"); `frame_sequence` = the frame set whose action ended the
    /// sentence before (0 for the first).
    Sentence = 8,
    /// The daemon's first event: start-up began (the message names the pid and the model);
    /// READY, or SHUTDOWN, follows.
    Starting = 9,
}
);

wire_enum!(
    /// `StatusMsg::code` of `Ready`.
    Mode { Greedy = 1, RecedingHorizon = 2 }
);
wire_enum!(
    /// `StatusMsg::code` of `Finished`.
    Finish {
        Stop = 1,
        MaxSteps = 2,
        /// A sentence before the last one reached max steps without STOP: the paragraph ends
        /// there and the sentences after it are not run.
        SentenceMaxSteps = 3,
    }
);
wire_enum!(
    /// `StatusMsg::code` of `Shutdown`.
    ShutdownCode {
        /// SIGINT or SIGTERM (exit status 0).
        Signal = 0,
        /// Start-up failed (the message says why; exit status 1).
        StartFailed = 1,
    }
);
wire_enum!(
    /// `StatusMsg::code` of `Dropped`.
    DropReason { CameraGone = 1, FrameTimeout = 2, Cancelled = 3, Error = 4 }
);

wire_enum!(
/// Why a frame set was refused (`StatusMsg::code` of `FrameRejected`).
Refusal {
    Size = 1,
    Layout = 2,
    /// Sequence number not above the last one of this camera (repeated or old).
    Sequence = 3,
    /// Older than the maximum age, captured before the instruction began or before the last
    /// action was published, or from the future (beyond `FUTURE_TOLERANCE_NS`).
    Stale = 4,
    Heading = 5,
}
);

/// One event of `P/status`. 424 bytes.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("SailnavStatus")]
#[repr(C)]
pub struct StatusMsg {
    pub timestamp_ns: u64,
    pub instruction_id: u64,
    pub frame_sequence: u64,
    /// `StatusKind`.
    pub kind: u32,
    pub code: u32,
    pub counters: Counters,
    pub message_len: u32,
    pub _reserved: u32,
    pub message: [u8; MAX_MESSAGE],
}

impl StatusMsg {
    pub fn new(kind: StatusKind, code: u32, instruction_id: u64, frame_sequence: u64, counters: Counters, message: &str) -> Self {
        let mut s = StatusMsg { timestamp_ns: now_ns(), instruction_id, frame_sequence, kind: kind as u32, code, counters, message_len: 0, _reserved: 0, message: [0; MAX_MESSAGE] };
        s.message_len = copy_text(&mut s.message, message) as u32;
        s
    }

    pub fn kind(&self) -> Option<StatusKind> {
        StatusKind::from_u32(self.kind)
    }

    pub fn message(&self) -> &str {
        text_of(&self.message, self.message_len)
    }
}

wire_enum!(
    /// `SimRequest::op`.
    SimOp {
        /// Report the pose.
        Where = 1,
        /// Put the robot at x, y, heading.
        Teleport = 2,
    }
);

/// Request of `P/sim` (the simulated robot). 16 bytes.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("SailnavSimRequest")]
#[repr(C)]
pub struct SimRequest {
    /// `SimOp`.
    pub op: u32,
    pub x: i32,
    pub y: i32,
    pub heading: u32,
}

/// Response of `P/sim`. 40 bytes.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("SailnavSimResponse")]
#[repr(C)]
pub struct SimResponse {
    /// 1 done, 0 refused (teleport to a pose that is not a node).
    pub ok: u32,
    pub x: i32,
    pub y: i32,
    pub heading: u32,
    pub frames_published: u64,
    pub actions_applied: u64,
    /// MOVE actions that had no edge ahead (the robot stayed).
    pub blocked_moves: u64,
}

// Layout checks: the README documents these sizes.
const _: () = assert!(std::mem::size_of::<FrameHeader>() == 32);
const _: () = assert!(std::mem::size_of::<ActionMsg>() == 56);
const _: () = assert!(std::mem::size_of::<InstructionRequest>() == 1048);
const _: () = assert!(std::mem::size_of::<InstructionResponse>() == 280);
const _: () = assert!(std::mem::size_of::<Counters>() == 128);
const _: () = assert!(std::mem::size_of::<StatusMsg>() == 424);
const _: () = assert!(std::mem::size_of::<SimRequest>() == 16);
const _: () = assert!(std::mem::size_of::<SimResponse>() == 40);
const _: () = assert!(std::mem::offset_of!(FrameHeader, width) == 24);
const _: () = assert!(std::mem::offset_of!(ActionMsg, step) == 32 && std::mem::offset_of!(ActionMsg, last) == 52);
const _: () = assert!(std::mem::offset_of!(InstructionRequest, text) == 24);
const _: () = assert!(std::mem::offset_of!(InstructionResponse, message) == 20 && std::mem::offset_of!(InstructionResponse, state) == 276);
const _: () = assert!(std::mem::offset_of!(StatusMsg, counters) == 32 && std::mem::offset_of!(StatusMsg, message_len) == 160 && std::mem::offset_of!(StatusMsg, message) == 168);
const _: () = assert!(std::mem::offset_of!(SimResponse, frames_published) == 16 && std::mem::offset_of!(SimResponse, blocked_moves) == 32);

/// Copies as much of `s` as fits, cut at a character boundary; returns the bytes written.
pub fn copy_text(dst: &mut [u8], s: &str) -> usize {
    let mut n = s.len().min(dst.len());
    while !s.is_char_boundary(n) {
        n -= 1;
    }
    dst[..n].copy_from_slice(&s.as_bytes()[..n]);
    n
}

fn text_of(buf: &[u8], len: u32) -> &str {
    let b = &buf[..(len as usize).min(buf.len())];
    std::str::from_utf8(b).unwrap_or("<not utf-8>")
}

/// A message formatted into a fixed stack buffer (no allocation; cut when full).
pub struct Msg {
    buf: [u8; MAX_MESSAGE],
    len: usize,
}

impl Default for Msg {
    fn default() -> Self {
        Msg { buf: [0; MAX_MESSAGE], len: 0 }
    }
}

impl Msg {
    pub fn as_str(&self) -> &str {
        std::str::from_utf8(&self.buf[..self.len]).unwrap_or("")
    }
}

impl std::fmt::Write for Msg {
    fn write_str(&mut self, s: &str) -> std::fmt::Result {
        let n = copy_text(&mut self.buf[self.len..], s);
        self.len += n;
        Ok(())
    }
}

/// Formats into a `Msg`.
#[macro_export]
macro_rules! msg {
    ($($t:tt)*) => {{
        let mut m = $crate::ipc::Msg::default();
        let _ = std::fmt::Write::write_fmt(&mut m, format_args!($($t)*));
        m
    }};
}

/// CLOCK_MONOTONIC in nanoseconds.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes the timespec it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

pub fn action_from_u32(v: u32) -> Option<Action> {
    Action::from_index(v as usize)
}

// ---------------------------------------------------------------------------------------------
// Services.

pub type Node = iceoryx2::node::Node<ipc::Service>;
pub type FramesService = PubSubFactory<ipc::Service, [u8], FrameHeader>;
pub type FramesPublisher = iceoryx2::port::publisher::Publisher<ipc::Service, [u8], FrameHeader>;
pub type FramesSubscriber = iceoryx2::port::subscriber::Subscriber<ipc::Service, [u8], FrameHeader>;
pub type ActionsService = PubSubFactory<ipc::Service, ActionMsg, ()>;
pub type StatusService = PubSubFactory<ipc::Service, StatusMsg, ()>;
pub type InstructionService = ReqResFactory<ipc::Service, InstructionRequest, (), InstructionResponse, ()>;
pub type WakeupService = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;
pub type SimService = ReqResFactory<ipc::Service, SimRequest, (), SimResponse, ()>;
pub type ActionsPublisher = iceoryx2::port::publisher::Publisher<ipc::Service, ActionMsg, ()>;
pub type StatusPublisher = iceoryx2::port::publisher::Publisher<ipc::Service, StatusMsg, ()>;
pub type InstructionServer = iceoryx2::port::server::Server<ipc::Service, InstructionRequest, (), InstructionResponse, ()>;
pub type WakeupListener = iceoryx2::port::listener::Listener<ipc::Service>;
pub type WakeupNotifier = iceoryx2::port::notifier::Notifier<ipc::Service>;

/// The names of one robot's services.
#[derive(Clone, Debug)]
pub struct Names {
    pub robot: String,
}

impl Names {
    pub fn new(robot: &str) -> Result<Names> {
        if robot.is_empty() || robot.len() > 128 || !robot.bytes().all(|b| b.is_ascii_alphanumeric() || b"-_./".contains(&b)) {
            bail!("robot name {robot:?}: use 1 to 128 characters of [A-Za-z0-9-_./]");
        }
        Ok(Names { robot: robot.to_string() })
    }

    fn service(&self, what: &str) -> Result<ServiceName> {
        let s = format!("{}/{what}", self.robot);
        ServiceName::new(&s).map_err(|e| anyhow!("service name {s:?}: {e:?}"))
    }
}

fn err<E: std::fmt::Debug>(what: &str) -> impl FnOnce(E) -> anyhow::Error + '_ {
    move |e| anyhow!("{what}: {e:?}")
}

/// A node that turns SIGINT/SIGTERM into a `wait` error (iceoryx2's signal handling).
pub fn node(name: &str) -> Result<Node> {
    // iceoryx2 warns that it runs with its built-in defaults (no config file): that is intended.
    set_log_level_from_env_or(LogLevel::Error);
    let name = NodeName::new(name).map_err(err("node name"))?;
    let node = NodeBuilder::new()
        .name(&name)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<ipc::Service>()
        .map_err(err("cannot create the iceoryx2 node"))?;
    // Resources of crashed processes (a killed camera or daemon) would otherwise stay
    // registered with the services.
    node.try_cleanup_dead_nodes();
    Ok(node)
}

pub fn frames_service(node: &Node, names: &Names) -> Result<FramesService> {
    node.service_builder(&names.service("frames")?)
        .publish_subscribe::<[u8]>()
        .user_header::<FrameHeader>()
        .subscriber_max_buffer_size(FRAMES_BUFFER)
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .subscriber_max_borrowed_samples(SUBSCRIBER_MAX_BORROWED)
        .history_size(HISTORY)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(err("frames service"))
}

/// `P/frames-ready`: an event a camera notifies after publishing a frame set, so that the daemon
/// sleeps in its listener instead of polling. A camera that does not notify is still served: the
/// daemon also wakes every `FRAMES_FALLBACK` and drains the frames service.
pub fn wakeup_service(node: &Node, names: &Names) -> Result<WakeupService> {
    event_service(node, names, "frames-ready")
}

/// `P/actions-ready`: an event the daemon notifies after publishing each action and each status
/// event, so that the base (the sim) and operators sleep in a listener until there is something
/// to read. Requests on `P/sim` come without an event: the sim also wakes every `BASE_FALLBACK`.
pub fn actions_ready_service(node: &Node, names: &Names) -> Result<WakeupService> {
    event_service(node, names, "actions-ready")
}

/// How long the sim and `Operator::wait_for_daemon_output` sleep at most in the actions-ready
/// listener: what bounds a `P/sim` request's answer, and the wait on a daemon that does not notify.
pub const BASE_FALLBACK: Duration = Duration::from_millis(1);

fn event_service(node: &Node, names: &Names, what: &str) -> Result<WakeupService> {
    node.service_builder(&names.service(what)?)
        .event()
        .max_listeners(MAX_LISTENERS)
        .max_notifiers(MAX_NOTIFIERS)
        .max_nodes(EVENT_MAX_NODES)
        .event_id_max_value(EVENT_ID_MAX)
        .open_or_create()
        .map_err(|e| anyhow!("{what} event service: {e:?}"))
}

/// How long the daemon sleeps at most while an instruction runs when no camera notifies.
pub const FRAMES_FALLBACK: std::time::Duration = std::time::Duration::from_millis(1);

/// How long the daemon busy-waits for the next frame set after each action (and after accepting an
/// instruction) before it sleeps in the listener (`daemon --spin-us`). A process that sleeps wakes
/// late: on the idle 2-core VM of runtime/PERFORMANCE.md a listener's wake-up is 57 µs at p50 and 230–270 µs at
/// p99, where a busy receiver has the frame set 10 / 26 µs after capture. A lockstep camera answers
/// an action within this window. The cost: up to this much of one core per step while an
/// instruction runs.
pub const FRAMES_SPIN: std::time::Duration = std::time::Duration::from_millis(5);

/// How long the daemon stays awake (busy-waiting for a request or frames) after an instruction's
/// last action (`daemon --idle-spin-ms`). On this VM a core that slept runs the next few steps
/// 1.3-1.5x slower (runtime/PERFORMANCE.md, "Seventh session"); a client that sends its next instruction within
/// this window finds the daemon awake. The cost: up to this much of one core per instruction.
pub const IDLE_SPIN: std::time::Duration = std::time::Duration::from_millis(50);

/// Waits for the next frame set while an instruction runs (and, idle, through the busy-wait after
/// its last action): busy until `spin_until` (the subscriber
/// is checked, nothing sleeps), then asleep in the frames-ready listener for up to `FRAMES_FALLBACK`.
/// Returns as soon as a frame set is there, a notification comes or (while busy) `other` says there
/// is something else to do (the daemon: an instruction request or a signal), so a CANCEL, a STATE
/// or a SIGTERM is handled at once, not after the busy-wait.
pub fn wait_for_frames(frames: &FramesSubscriber, ready: &WakeupListener, spin_until: std::time::Instant, other: impl Fn() -> bool) {
    while std::time::Instant::now() < spin_until {
        if other() {
            return;
        }
        if frames.has_samples().unwrap_or(true) {
            // The camera's notification for it is consumed, so the next sleep is not cut short.
            let _ = ready.try_wait(|_| {});
            return;
        }
    }
    let _ = ready.timed_wait(|_| {}, FRAMES_FALLBACK);
}

pub fn actions_service(node: &Node, names: &Names) -> Result<ActionsService> {
    node.service_builder(&names.service("actions")?)
        .publish_subscribe::<ActionMsg>()
        .subscriber_max_buffer_size(ACTIONS_BUFFER)
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .subscriber_max_borrowed_samples(SUBSCRIBER_MAX_BORROWED)
        .history_size(HISTORY)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(err("actions service"))
}

pub fn status_service(node: &Node, names: &Names) -> Result<StatusService> {
    node.service_builder(&names.service("status")?)
        .publish_subscribe::<StatusMsg>()
        .subscriber_max_buffer_size(STATUS_BUFFER)
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .subscriber_max_borrowed_samples(SUBSCRIBER_MAX_BORROWED)
        .history_size(HISTORY)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(err("status service"))
}

pub fn instruction_service(node: &Node, names: &Names) -> Result<InstructionService> {
    node.service_builder(&names.service("instruction")?)
        .request_response::<InstructionRequest, InstructionResponse>()
        .max_servers(MAX_SERVERS)
        .max_clients(MAX_CLIENTS)
        .max_active_requests_per_client(MAX_ACTIVE_REQUESTS)
        .max_response_buffer_size(RESPONSE_BUFFER)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(err("instruction service"))
}

pub fn sim_service(node: &Node, names: &Names) -> Result<SimService> {
    node.service_builder(&names.service("sim")?)
        .request_response::<SimRequest, SimResponse>()
        .max_servers(MAX_SERVERS)
        .max_clients(MAX_CLIENTS)
        .max_active_requests_per_client(MAX_ACTIVE_REQUESTS)
        .max_response_buffer_size(RESPONSE_BUFFER)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(err("sim service"))
}

/// A frames publisher for frame sets of `width × height`.
pub fn frames_publisher(service: &FramesService, width: u32, height: u32) -> Result<FramesPublisher> {
    service
        .publisher_builder()
        .initial_max_slice_len(4 * width as usize * height as usize * 3)
        .create()
        .map_err(err("frames publisher"))
}

/// Publishes one frame set (4 views, FRONT, LEFT, BACK, RIGHT) with a fresh timestamp.
pub fn publish_frames(publisher: &FramesPublisher, sequence: u64, heading: u32, width: u32, height: u32, frames: &[u8]) -> Result<FrameHeader> {
    let mut sample = publisher.loan_slice_uninit(frames.len()).map_err(err("cannot loan a frame sample"))?;
    let header = FrameHeader { sequence, timestamp_ns: now_ns(), layout_version: LAYOUT_VERSION, heading, width, height };
    *sample.user_header_mut() = header;
    let sample = sample.write_from_slice(frames);
    sample.send().map_err(err("cannot send frames"))?;
    Ok(header)
}

/// Publishes one frame set with a given header, as is (tests use it to send bad ones).
pub fn publish_frames_with(publisher: &FramesPublisher, header: FrameHeader, frames: &[u8]) -> Result<()> {
    let mut sample = publisher.loan_slice_uninit(frames.len()).map_err(err("cannot loan a frame sample"))?;
    *sample.user_header_mut() = header;
    sample.write_from_slice(frames).send().map_err(err("cannot send frames"))?;
    Ok(())
}

/// Sends one request and waits for its response.
pub fn call<Req, Res>(
    node: &Node,
    client: &iceoryx2::port::client::Client<ipc::Service, Req, (), Res, ()>,
    req: Req,
    timeout: Duration,
) -> Result<Res>
where
    Req: std::fmt::Debug + ZeroCopySend + Copy,
    Res: std::fmt::Debug + ZeroCopySend + Copy,
{
    let pending = client.send_copy(req).map_err(err("cannot send the request"))?;
    let t0 = Instant::now();
    loop {
        if let Some(r) = pending.receive().map_err(err("cannot receive the response"))? {
            return Ok(*r.payload());
        }
        if t0.elapsed() > timeout {
            bail!("no response within {timeout:?}");
        }
        node.wait(Duration::from_micros(200)).map_err(err("interrupted"))?;
    }
}

/// Waits until a request-response service has a server (the daemon or the sim is up).
pub fn wait_for_server(node: &Node, service: &ReqResFactory<ipc::Service, impl std::fmt::Debug + ZeroCopySend, (), impl std::fmt::Debug + ZeroCopySend, ()>, timeout: Duration, what: &str) -> Result<()> {
    let t0 = Instant::now();
    while service.dynamic_config().number_of_servers() == 0 {
        if t0.elapsed() > timeout {
            bail!("{what} did not come up within {timeout:?}");
        }
        node.wait(Duration::from_millis(5)).map_err(err("interrupted"))?;
    }
    Ok(())
}

/// The operator's side of a robot: instruction client, status and actions subscribers, and
/// optionally a camera (frames publisher). Tests, `drive` and the benchmark use it.
pub struct Operator {
    pub node: Node,
    pub names: Names,
    pub instruction: InstructionService,
    pub client: iceoryx2::port::client::Client<ipc::Service, InstructionRequest, (), InstructionResponse, ()>,
    pub status: iceoryx2::port::subscriber::Subscriber<ipc::Service, StatusMsg, ()>,
    pub actions: iceoryx2::port::subscriber::Subscriber<ipc::Service, ActionMsg, ()>,
    pub frames: FramesService,
    /// Woken by the daemon after each action and status event (`P/actions-ready`).
    pub ready: WakeupListener,
}

impl Operator {
    pub fn new(robot: &str, node_name: &str) -> Result<Operator> {
        let names = Names::new(robot)?;
        let node = node(node_name)?;
        let instruction = instruction_service(&node, &names)?;
        let client = instruction.client_builder().create().map_err(err("instruction client"))?;
        let status = status_service(&node, &names)?.subscriber_builder().create().map_err(err("status subscriber"))?;
        let actions = actions_service(&node, &names)?.subscriber_builder().create().map_err(err("actions subscriber"))?;
        let frames = frames_service(&node, &names)?;
        let ready = actions_ready_service(&node, &names)?.listener_builder().create().map_err(err("actions-ready listener"))?;
        Ok(Operator { node, names, instruction, client, status, actions, frames, ready })
    }

    /// Sleeps until the daemon publishes an action or a status event (its actions-ready
    /// notification), for `timeout` and `BASE_FALLBACK` at most; an error on SIGINT/SIGTERM.
    pub fn wait_for_daemon_output(&self, timeout: Duration) -> Result<()> {
        self.ready.timed_wait(|_| {}, timeout.min(BASE_FALLBACK)).map_err(err("actions-ready listener"))?;
        self.node.wait(Duration::ZERO).map_err(err("interrupted"))
    }

    /// Waits until the daemon serves and is ready (STATE answers Idle or Running): a server
    /// exists from the first moments of the daemon's start-up, READY comes once it has loaded.
    pub fn wait_for_daemon(&self, timeout: Duration) -> Result<()> {
        let t0 = Instant::now();
        wait_for_server(&self.node, &self.instruction, timeout, "the daemon")?;
        loop {
            let left = timeout.saturating_sub(t0.elapsed());
            let r = self.request(InstructionRequest::state(), left.min(Duration::from_secs(5)))?;
            match r.state() {
                Some(DaemonState::Starting) => {}
                Some(_) => return Ok(()),
                None => bail!("the daemon answered STATE without a state ({}): an older daemon?", r.message()),
            }
            if t0.elapsed() > timeout {
                bail!("the daemon did not become ready within {timeout:?}: {}", r.message());
            }
            self.node.wait(Duration::from_millis(5)).map_err(err("interrupted"))?;
        }
    }

    /// The daemon's state, at once (a STATE request).
    pub fn state(&self, timeout: Duration) -> Result<InstructionResponse> {
        self.request(InstructionRequest::state(), timeout)
    }

    /// Sends one request; refused at once, naming the service, when no daemon serves it (a
    /// request without a server reaches nobody).
    pub fn request(&self, req: InstructionRequest, timeout: Duration) -> Result<InstructionResponse> {
        if self.instruction.dynamic_config().number_of_servers() == 0 {
            bail!("no daemon serves {}/instruction (no server): start one, or wait for it (Operator::wait_for_daemon)", self.names.robot);
        }
        call(&self.node, &self.client, req, timeout)
    }

    pub fn start(&self, text: &str, start: Option<Pose>, timeout: Duration) -> Result<InstructionResponse> {
        self.request(InstructionRequest::start(text.as_bytes(), start), timeout)
    }

    /// Every status event received so far.
    pub fn drain_status(&self, out: &mut Vec<StatusMsg>) -> Result<()> {
        while let Some(s) = self.status.receive().map_err(err("status receive"))? {
            out.push(*s.payload());
        }
        Ok(())
    }

    pub fn drain_actions(&self, out: &mut Vec<ActionMsg>) -> Result<()> {
        while let Some(a) = self.actions.receive().map_err(err("actions receive"))? {
            out.push(*a.payload());
        }
        Ok(())
    }

    /// Waits for a status event matching `pred`, keeping every event seen in `seen`.
    pub fn wait_status(&self, seen: &mut Vec<StatusMsg>, timeout: Duration, pred: impl Fn(&StatusMsg) -> bool) -> Result<StatusMsg> {
        self.wait_status_from(seen, 0, timeout, pred)
    }

    /// Like `wait_status`, looking only at `seen[from..]`.
    pub fn wait_status_from(&self, seen: &mut Vec<StatusMsg>, from: usize, timeout: Duration, pred: impl Fn(&StatusMsg) -> bool) -> Result<StatusMsg> {
        let t0 = Instant::now();
        let mut checked = from;
        loop {
            self.drain_status(seen)?;
            if let Some(s) = seen[checked..].iter().find(|s| pred(s)) {
                return Ok(*s);
            }
            checked = seen.len();
            if t0.elapsed() > timeout {
                let mut m = String::new();
                for s in seen.iter().rev().take(5) {
                    let _ = write!(m, " [{:?} code {} id {}: {}]", s.kind(), s.code, s.instruction_id, s.message());
                }
                bail!("no matching status event within {timeout:?}; last events:{m}");
            }
            self.wait_for_daemon_output(timeout)?;
        }
    }
}

/// The pose of a sim request or response. Its heading is read as the sim always has: the low 16
/// bits, modulo 360 (450 is 90).
pub fn pose_of(x: i32, y: i32, heading: u32) -> Result<Pose, BadHeading> {
    Ok(Pose::new(x, y, Heading::from_degrees(heading as u16 % 360)?))
}

/// An error for iceoryx2 results, with context.
pub fn ctx<T, E: std::fmt::Debug>(r: std::result::Result<T, E>, what: &str) -> Result<T> {
    r.map_err(|e| anyhow!("{what}: {e:?}")).context("iceoryx2")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every variant with its value, as the README and `export/ipc_client.py` have them, and
    /// `from_u32` the inverse (unknown values: None).
    fn pin<E: Copy + PartialEq + std::fmt::Debug>(all: &[E], wire: fn(E) -> u32, from: fn(u32) -> Option<E>, want: &[(E, u32)]) {
        assert_eq!(all, want.iter().map(|w| w.0).collect::<Vec<_>>());
        for &(e, v) in want {
            assert_eq!((wire(e), from(v)), (v, Some(e)), "{e:?}");
        }
        assert_eq!(from(99), None);
    }

    #[test]
    fn wire_codes_are_the_documented_ones() {
        use {DropReason as D, Finish as F, Refusal as R, Reject as J, StatusKind as K};
        pin(Op::ALL, |e| e as u32, Op::from_u32, &[(Op::Start, 1), (Op::Cancel, 2), (Op::State, 3)]);
        assert_eq!(Op::from_u32(0), None);
        pin(J::ALL, |e| e as u32, J::from_u32, &[
            (J::None, 0), (J::Empty, 1), (J::TooLong, 2), (J::NotUtf8, 3), (J::ControlCharacter, 4),
            (J::Busy, 5), (J::BadStart, 6), (J::BadOp, 7), (J::NotRunning, 8), (J::Error, 9), (J::NotReady, 10),
        ]);
        pin(K::ALL, |e| e as u32, K::from_u32, &[
            (K::Ready, 1), (K::Accepted, 2), (K::Finished, 3), (K::Dropped, 4),
            (K::FrameRejected, 5), (K::Shutdown, 6), (K::InstructionRejected, 7), (K::Sentence, 8), (K::Starting, 9),
        ]);
        pin(Mode::ALL, |e| e as u32, Mode::from_u32, &[(Mode::Greedy, 1), (Mode::RecedingHorizon, 2)]);
        pin(F::ALL, |e| e as u32, F::from_u32, &[(F::Stop, 1), (F::MaxSteps, 2), (F::SentenceMaxSteps, 3)]);
        pin(D::ALL, |e| e as u32, D::from_u32, &[(D::CameraGone, 1), (D::FrameTimeout, 2), (D::Cancelled, 3), (D::Error, 4)]);
        pin(R::ALL, |e| e as u32, R::from_u32, &[(R::Size, 1), (R::Layout, 2), (R::Sequence, 3), (R::Stale, 4), (R::Heading, 5)]);
        pin(SimOp::ALL, |e| e as u32, SimOp::from_u32, &[(SimOp::Where, 1), (SimOp::Teleport, 2)]);
        pin(DaemonState::ALL, |e| e as u32, DaemonState::from_u32, &[(DaemonState::Starting, 1), (DaemonState::Idle, 2), (DaemonState::Running, 3)]);
        pin(ShutdownCode::ALL, |e| e as u32, ShutdownCode::from_u32, &[(ShutdownCode::Signal, 0), (ShutdownCode::StartFailed, 1)]);
    }
}
