"""A Python client of the Rust daemon (`runtime daemon`) over iceoryx2 (Python package iceoryx2==0.10.0,
matching the Rust crate 0.10).

The ctypes structures mirror runtime/src/ipc.rs byte for byte (README, "IPC wire format"); the type
names are the Rust `#[type_name(...)]`s, so the services open with identical type details.

    from export.ipc_client import Robot
    robot = Robot("sailnav")
    resp = robot.start("go forward to the sofa", start=(18, 19, 90))   # accepted or rejected
    seq = robot.publish_frames(frames, heading=90)   # 4 x H x W x 3 uint8 (FRONT, LEFT, BACK, RIGHT)
    action = robot.wait_action(seq)                  # exactly one per valid frame set

A client that starts after the daemon never sees its READY event (the status service keeps no history):
`robot.state()` asks the daemon (STATE, answered at once, also while it starts) and `wait_for_daemon()` uses it.
Before READY the daemon refuses START and CANCEL with NOT_READY.

A paragraph is one instruction (up to 1024 bytes, each sentence at most 64 words): the daemon splits it at
. ! ? (export/paragraphs.py: split_sentences, the same rule), runs the sentences in order, sends a SENTENCE
event (code = its 1-based index) as each begins, and ends every sentence but the last with a STOP whose
`last` is 0: keep publishing frame sets until an action has `last` = 1.

Command line (publishes PNGs rendered by `runtime render --map M --out DIR --size N` and follows the
daemon's actions through the map, lock-step):

    python -m export.ipc_client --robot sailnav --frames DIR --start 18,19,90 "go forward to the sofa"
"""

from __future__ import annotations

import argparse
import ctypes
import json
import sys
import time
from pathlib import Path

import iceoryx2 as iox2
import numpy as np

LAYOUT_VERSION = 1
HEADING_UNKNOWN = 0xFFFFFFFF
MAX_TEXT = 1024
MAX_MESSAGE = 256
ACTIONS = ["MOVE", "LEFT", "RIGHT", "STOP"]
# Wire codes: runtime/src/ipc.rs's wire_enum! lists (export/tests/test_ipc.py checks the two agree).
OP_START, OP_CANCEL, OP_STATE = 1, 2, 3
REJECT = ["NONE", "EMPTY", "TOO_LONG", "NOT_UTF8", "CONTROL_CHARACTER", "BUSY", "BAD_START", "BAD_OP", "NOT_RUNNING", "ERROR",
          "NOT_READY"]
STATUS = {1: "READY", 2: "ACCEPTED", 3: "FINISHED", 4: "DROPPED", 5: "FRAME_REJECTED", 6: "SHUTDOWN", 7: "INSTRUCTION_REJECTED",
          8: "SENTENCE", 9: "STARTING"}
# InstructionResponse.state: the daemon's state once it handled the request (0: a daemon older than the field).
STATE = {1: "STARTING", 2: "IDLE", 3: "RUNNING"}
MODE = {1: "GREEDY", 2: "RECEDING_HORIZON"}
# FINISHED codes: STOP; max steps; a sentence before the last reached max steps (the rest not run).
FINISH = {1: "STOP", 2: "MAX_STEPS", 3: "SENTENCE_MAX_STEPS"}
DROP = {1: "CAMERA_GONE", 2: "FRAME_TIMEOUT", 3: "CANCELLED", 4: "ERROR"}
REFUSAL = {1: "SIZE", 2: "LAYOUT", 3: "SEQUENCE", 4: "STALE", 5: "HEADING"}
# SHUTDOWN codes: a signal (exit status 0); start-up failed (exit status 1).
SHUTDOWN = {0: "SIGNAL", 1: "START_FAILED"}
SIM_OP = {1: "WHERE", 2: "TELEPORT"}
# Service limits (ipc.rs declares them; iceoryx2 0.10's defaults), set on every service this client opens.
FRAMES_BUFFER, ACTIONS_BUFFER, STATUS_BUFFER = 8, 32, 256
MAX_PUBLISHERS, MAX_SUBSCRIBERS, SUBSCRIBER_MAX_BORROWED, HISTORY, MAX_NODES = 2, 8, 2, 0, 20
MAX_SERVERS, MAX_CLIENTS, MAX_ACTIVE_REQUESTS, RESPONSE_BUFFER = 2, 8, 4, 2
MAX_LISTENERS, MAX_NOTIFIERS, EVENT_MAX_NODES, EVENT_ID_MAX = 16, 16, 36, 255
# A frame set may be stamped at most this far ahead of the daemon's clock (CLOCK_MONOTONIC, ns); later is STALE.
FUTURE_TOLERANCE_NS = 1_000_000


def now_ns() -> int:
    """CLOCK_MONOTONIC ns: the clock of every timestamp on the wire."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


class FrameHeader(ctypes.Structure):
    _fields_ = [
        ("sequence", ctypes.c_uint64),
        ("timestamp_ns", ctypes.c_uint64),
        ("layout_version", ctypes.c_uint32),
        ("heading", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "SailnavFrameHeader"


class ActionMsg(ctypes.Structure):
    _fields_ = [
        ("instruction_id", ctypes.c_uint64),
        ("frame_sequence", ctypes.c_uint64),
        ("latency_ns", ctypes.c_uint64),
        ("handoff_ns", ctypes.c_uint64),
        ("step", ctypes.c_uint32),
        ("action", ctypes.c_uint32),
        ("x", ctypes.c_int32),
        ("y", ctypes.c_int32),
        ("heading", ctypes.c_uint32),
        ("last", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "SailnavAction"


class InstructionRequest(ctypes.Structure):
    _fields_ = [
        ("op", ctypes.c_uint32),
        ("text_len", ctypes.c_uint32),
        ("has_start", ctypes.c_uint32),
        ("start_x", ctypes.c_int32),
        ("start_y", ctypes.c_int32),
        ("start_heading", ctypes.c_uint32),
        ("text", ctypes.c_uint8 * MAX_TEXT),
    ]

    @staticmethod
    def type_name() -> str:
        return "SailnavInstructionRequest"


class InstructionResponse(ctypes.Structure):
    _fields_ = [
        ("instruction_id", ctypes.c_uint64),
        ("accepted", ctypes.c_uint32),
        ("reason", ctypes.c_uint32),
        ("message_len", ctypes.c_uint32),
        ("message", ctypes.c_uint8 * MAX_MESSAGE),
        ("state", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "SailnavInstructionResponse"


COUNTER_NAMES = [
    "frames_received", "frames_valid", "frames_idle", "rejected_size", "rejected_layout", "rejected_sequence",
    "rejected_stale", "rejected_heading", "sequence_gaps", "actions", "instructions_accepted",
    "instructions_rejected", "instructions_finished", "instructions_dropped", "heading_mismatches", "_reserved",
]


class Counters(ctypes.Structure):
    _fields_ = [(n, ctypes.c_uint64) for n in COUNTER_NAMES]

    @staticmethod
    def type_name() -> str:
        return "SailnavCounters"


class StatusMsg(ctypes.Structure):
    _fields_ = [
        ("timestamp_ns", ctypes.c_uint64),
        ("instruction_id", ctypes.c_uint64),
        ("frame_sequence", ctypes.c_uint64),
        ("kind", ctypes.c_uint32),
        ("code", ctypes.c_uint32),
        ("counters", Counters),
        ("message_len", ctypes.c_uint32),
        ("_reserved", ctypes.c_uint32),
        ("message", ctypes.c_uint8 * MAX_MESSAGE),
    ]

    @staticmethod
    def type_name() -> str:
        return "SailnavStatus"


for _t, _n in [(FrameHeader, 32), (ActionMsg, 56), (InstructionRequest, 1048), (InstructionResponse, 280), (Counters, 128), (StatusMsg, 424)]:
    assert ctypes.sizeof(_t) == _n, (_t.__name__, ctypes.sizeof(_t), _n)


def _text(buf, n: int) -> str:
    return bytes(buf[: min(n, len(buf))]).decode("utf-8", "replace")


class Robot:
    """Operator + camera of one robot prefix: instruction client, frames publisher, actions and status subscribers."""

    def __init__(self, robot: str = "sailnav", width: int = 64, height: int = 64):
        self.robot, self.width, self.height = robot, width, height
        self.node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)

        def name(what):
            return iox2.ServiceName.new(f"{robot}/{what}")

        def limits(builder, buffer):
            # The limits ipc.rs sets: whichever process creates a service, it has the same ones.
            return (builder.subscriber_max_buffer_size(buffer).max_publishers(MAX_PUBLISHERS).max_subscribers(MAX_SUBSCRIBERS)
                    .subscriber_max_borrowed_samples(SUBSCRIBER_MAX_BORROWED).history_size(HISTORY).max_nodes(MAX_NODES))

        frames = limits(self.node.service_builder(name("frames")).publish_subscribe(iox2.Slice[ctypes.c_uint8]).user_header(FrameHeader),
                        FRAMES_BUFFER).open_or_create()
        self.frames = frames.publisher_builder().initial_max_slice_len(4 * width * height * 3).create()

        def event(what):
            return (self.node.service_builder(name(what)).event().max_listeners(MAX_LISTENERS).max_notifiers(MAX_NOTIFIERS)
                    .max_nodes(EVENT_MAX_NODES).event_id_max_value(EVENT_ID_MAX).open_or_create())

        # Wakes the daemon after each frame set (without it the daemon still finds the frames
        # within its 1 ms fallback); the daemon wakes this client after each action and status event.
        self.ready = event("frames-ready").notifier_builder().create()
        self.daemon_out = event("actions-ready").listener_builder().create()
        actions = limits(self.node.service_builder(name("actions")).publish_subscribe(ActionMsg), ACTIONS_BUFFER).open_or_create()
        self.actions = actions.subscriber_builder().create()
        status = limits(self.node.service_builder(name("status")).publish_subscribe(StatusMsg), STATUS_BUFFER).open_or_create()
        self.status = status.subscriber_builder().create()
        self.instruction_service = (
            self.node.service_builder(name("instruction")).request_response(InstructionRequest, InstructionResponse)
            .max_servers(MAX_SERVERS).max_clients(MAX_CLIENTS).max_active_requests_per_client(MAX_ACTIVE_REQUESTS)
            .max_response_buffer_size(RESPONSE_BUFFER).max_nodes(MAX_NODES).open_or_create()
        )
        self.client = self.instruction_service.client_builder().create()
        self.sequence = 0
        self.received_actions: list[dict] = []
        self.events: list[dict] = []

    # -- instructions --------------------------------------------------------------------------
    def serving(self) -> bool:
        """True when a daemon serves this robot's instruction service (it may still be starting)."""
        return self.instruction_service.dynamic_config.number_of_servers > 0

    def request(self, req: InstructionRequest, timeout: float = 30.0) -> dict:
        """Sends one request and returns the response. A request without a server reaches nobody:
        refused here at once (ConnectionError) when no daemon serves the robot."""
        if not self.serving():
            raise ConnectionError(f"no daemon serves {self.robot}/instruction (no server): start one, or wait_for_daemon()")
        pending = self.client.send_copy(req)
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            r = pending.receive()
            if r is not None:
                c = r.payload().contents
                reason = REJECT[c.reason] if c.reason < len(REJECT) else str(c.reason)
                return {"instruction_id": c.instruction_id, "accepted": bool(c.accepted), "reason": reason,
                        "message": _text(c.message, c.message_len), "state": STATE.get(c.state, str(c.state))}
            time.sleep(0.0002)
        raise TimeoutError(f"no response from the daemon of robot {self.robot!r} within {timeout} s")

    def state(self, timeout: float = 30.0) -> dict:
        """The daemon's state, answered at once: {"state": STARTING | IDLE | RUNNING, "instruction_id": the running one
        or 0, "message": what it does (starting: what loads; idle: the mode; running: step and sentence)}."""
        r = self.request(InstructionRequest(op=OP_STATE), timeout)
        return {"state": r["state"], "instruction_id": r["instruction_id"], "message": r["message"]}

    def start(self, text: str | bytes, start: tuple[int, int, int] | None = None, timeout: float = 30.0) -> dict:
        raw = text.encode("utf-8") if isinstance(text, str) else bytes(text)
        req = InstructionRequest(op=OP_START, text_len=min(len(raw), MAX_TEXT))
        ctypes.memmove(req.text, raw, req.text_len)
        if start is not None:
            req.has_start, (req.start_x, req.start_y, req.start_heading) = 1, start
        return self.request(req, timeout)

    def cancel(self, timeout: float = 30.0) -> dict:
        return self.request(InstructionRequest(op=OP_CANCEL), timeout)

    def wait_for_daemon(self, timeout: float = 120.0) -> None:
        """Waits until the daemon is ready: a READY event (a daemon that started after this client subscribed), or a
        STATE answer other than STARTING (a daemon that was there first). Raises when start-up ends in SHUTDOWN."""
        t0, seen = time.monotonic(), len(self.events)
        while time.monotonic() - t0 < timeout:
            new = self.drain_status()[seen:]
            if any(e["kind"] == "READY" for e in new):
                return
            down = [e for e in new if e["kind"] == "SHUTDOWN"]
            if down:
                raise RuntimeError(f"the daemon of robot {self.robot!r} shut down: {down[-1]['message']}")
            if self.serving() and self.state(timeout=max(0.1, timeout - (time.monotonic() - t0)))["state"] in ("IDLE", "RUNNING"):
                return
            time.sleep(0.005)
        raise TimeoutError(f"no ready daemon on robot {self.robot!r} within {timeout} s")

    # -- camera --------------------------------------------------------------------------------
    def publish_frames(self, frames: np.ndarray | bytes, heading: int = HEADING_UNKNOWN, sequence: int | None = None,
                       timestamp_ns: int | None = None, width: int | None = None, height: int | None = None) -> int:
        """Publishes one frame set (4 x H x W x 3 uint8, views FRONT, LEFT, BACK, RIGHT); returns its sequence number.
        Capture the frames after the instruction is accepted and after each action: earlier ones are stale."""
        data = np.ascontiguousarray(frames, dtype=np.uint8).tobytes() if not isinstance(frames, bytes) else frames
        if sequence is None:
            self.sequence += 1
            sequence = self.sequence
        sample = self.frames.loan_slice_uninit(len(data))
        h = sample.user_header().contents
        h.sequence, h.layout_version, h.heading = sequence, LAYOUT_VERSION, heading
        h.width, h.height = width or self.width, height or self.height
        h.timestamp_ns = timestamp_ns if timestamp_ns is not None else now_ns()
        ctypes.memmove(sample.payload().as_ptr(), data, len(data))
        sample.assume_init().send()
        self.ready.notify()
        return sequence

    # -- actions and status --------------------------------------------------------------------
    def drain_actions(self) -> list[dict]:
        while True:
            s = self.actions.receive()
            if s is None:
                return self.received_actions
            a = s.payload().contents
            self.received_actions.append({f: getattr(a, f) for f, _ in ActionMsg._fields_} | {"name": ACTIONS[a.action]})

    def wait_action(self, sequence: int, timeout: float = 60.0) -> dict:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            for a in self.drain_actions():
                if a["frame_sequence"] == sequence:
                    return a
            self.daemon_out.timed_wait(iox2.Duration.from_millis(1))  # until the daemon publishes (1 ms at most)
        raise TimeoutError(f"no action for frame set {sequence}")

    def drain_status(self) -> list[dict]:
        while True:
            s = self.status.receive()
            if s is None:
                return self.events
            m = s.payload().contents
            kind = STATUS.get(m.kind, str(m.kind))
            self.events.append({
                "kind": kind, "code": REFUSAL.get(m.code, m.code) if kind == "FRAME_REJECTED" else m.code,
                "instruction_id": m.instruction_id, "frame_sequence": m.frame_sequence, "timestamp_ns": m.timestamp_ns,
                "message": _text(m.message, m.message_len),
                "counters": {n: getattr(m.counters, n) for n in COUNTER_NAMES if not n.startswith("_")},
            })


def load_frame_set(folder: Path, x: int, y: int, heading: int, size: int) -> np.ndarray:
    """The four views of a pose from `runtime render` PNGs ({x}_{y}_{dir}.png)."""
    from PIL import Image

    views = []
    for d in (heading % 360, (heading + 270) % 360, (heading + 180) % 360, (heading + 90) % 360):
        img = np.asarray(Image.open(folder / f"{x}_{y}_{d}.png").convert("RGB"), dtype=np.uint8)
        assert img.shape == (size, size, 3), f"{folder}/{x}_{y}_{d}.png is {img.shape}, expected {size}x{size}"
        views.append(img)
    return np.stack(views)


def follow(robot: Robot, text: str, start: tuple[int, int, int], frames_dir: Path, world: dict | None = None, timeout: float = 120.0) -> dict:
    """Runs one instruction (a sentence or a paragraph) lock-step with PNG frames: publish the view of the pose,
    read the action, move, repeat until an action has `last` = 1 (a STOP with `last` = 0 ends one sentence).
    `world` (a build/data/<map>.world.json dict) is used to apply MOVE along edges; without it MOVE follows the heading."""
    resp = robot.start(text, start)
    if not resp["accepted"]:
        return {"response": resp, "actions": [], "final": start}
    x, y, h = start
    actions = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        seq = robot.publish_frames(load_frame_set(frames_dir, x, y, h, robot.width), heading=h)
        a = robot.wait_action(seq, timeout)
        actions.append(a["name"])
        if a["name"] == "MOVE":
            dx, dy = {0: (0, -1), 90: (1, 0), 180: (0, 1), 270: (-1, 0)}[h]
            x, y = x + dx, y + dy
        elif a["name"] == "LEFT":
            h = (h + 270) % 360
        elif a["name"] == "RIGHT":
            h = (h + 90) % 360
        if a["last"]:
            break
    return {"response": resp, "actions": actions, "final": (x, y, h)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("text")
    p.add_argument("--robot", default="sailnav")
    p.add_argument("--frames", type=Path, required=True, help="folder written by `runtime render --map M --out DIR --size N`")
    p.add_argument("--start", required=True, help="x,y,heading")
    args = p.parse_args(argv)
    size = json.loads((args.frames / "labels.json").read_text())["size"]
    robot = Robot(args.robot, size, size)
    start = tuple(int(v) for v in args.start.split(","))
    out = follow(robot, args.text, start, args.frames)
    print(json.dumps(out))
    return 0 if out["response"]["accepted"] else 1


if __name__ == "__main__":
    sys.exit(main())
