"""The Python client against the Rust daemon: starts ./target/release/runtime daemon (its own robot prefix),
publishes PNG frame sets rendered by `runtime render`, and drives one instruction to its end."""

import os
import re
import subprocess
import time

import pytest

from export import data

pytest.importorskip("iceoryx2")
from export import ipc_client  # noqa: E402

SIZE = 16


@pytest.fixture()
def daemon(tmp_path):
    exe = data.runtime_bin()
    if not exe.exists():
        pytest.skip("no ./target/release/runtime (cargo build --release first)")
    robot = f"sailnav-pytest-{os.getpid()}-{time.monotonic_ns()}"
    frames = tmp_path / "frames"
    subprocess.run([str(exe), "render", "--map", "grid", "--out", str(frames), "--size", str(SIZE)], check=True, capture_output=True, cwd=data.ROOT)
    client = ipc_client.Robot(robot, SIZE, SIZE)  # subscribe first: the daemon's READY event is not missed
    log = open(tmp_path / "daemon.log", "w")
    proc = subprocess.Popen(
        [str(exe), "daemon", "--model", "models/lo-grid", "--map", "grid", "--robot", robot, "--size", str(SIZE), "--beam", "1"],
        cwd=data.ROOT, stdout=subprocess.DEVNULL, stderr=log,
    )
    try:
        client.wait_for_daemon(timeout=120)
        yield client, frames, proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


def test_python_client_drives_one_instruction(daemon):
    client, frames, proc = daemon
    text, start = "go forward two segments to the end of the hall and turn left", (3, 5, 180)
    if (data.data_dir() / "grid.episodes.json").exists():
        ep = data.load_episodes()["grid"][0]
        text, start = ep["text"], (ep["start"]["x"], ep["start"]["y"], ep["start"]["heading"])

    # Bad instructions are refused in the response.
    assert client.start("", start)["reason"] == "EMPTY"
    assert client.start(b"go \xff\xfe", start)["reason"] == "NOT_UTF8"
    assert client.start(text, None)["reason"] == "BAD_START"

    out = ipc_client.follow(client, text, start, frames, timeout=120)
    assert out["response"]["accepted"], out
    acts = [a for a in client.drain_actions() if a["instruction_id"] == out["response"]["instruction_id"]]
    assert len(acts) == len(out["actions"]) >= 1
    assert len({a["frame_sequence"] for a in acts}) == len(acts), "two actions for one frame set"
    assert acts[-1]["last"] == 1
    # The client's own dead reckoning agrees with the daemon's pose.
    assert (acts[-1]["x"], acts[-1]["y"], acts[-1]["heading"]) == tuple(out["final"])
    t0 = time.monotonic()
    while time.monotonic() - t0 < 30:
        done = [e for e in client.drain_status() if e["kind"] == "FINISHED" and e["instruction_id"] == out["response"]["instruction_id"]]
        if done:
            break
        time.sleep(0.01)
    assert done, client.events
    c = done[0]["counters"]
    assert c["frames_valid"] == c["actions"] == len(acts)

    # A repeated sequence number is refused with a reason.
    r = client.start(text, start)
    assert r["accepted"]
    seq = client.publish_frames(ipc_client.load_frame_set(frames, *start, SIZE), heading=start[2])
    client.wait_action(seq)
    client.publish_frames(ipc_client.load_frame_set(frames, *start, SIZE), heading=start[2], sequence=seq)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 30:
        rej = [e for e in client.drain_status() if e["kind"] == "FRAME_REJECTED" and e["frame_sequence"] == seq]
        if rej:
            break
        time.sleep(0.01)
    assert rej and rej[0]["code"] == "SEQUENCE", client.events[-5:]
    assert proc.poll() is None


def test_python_client_drives_a_paragraph(daemon):
    client, frames, proc = daemon
    start = (3, 5, 180)
    # The empty sentence between the two dots is no sentence; the position label is dropped.
    out = ipc_client.follow(client, "turn left. . turn right. This is position 4.", start, frames, timeout=120)
    assert out["response"]["accepted"], out
    iid = out["response"]["instruction_id"]
    t0 = time.monotonic()
    while time.monotonic() - t0 < 30:
        ev = [e for e in client.drain_status() if e["instruction_id"] == iid]
        if any(e["kind"] == "FINISHED" for e in ev):
            break
        time.sleep(0.01)
    sentences = [e for e in ev if e["kind"] == "SENTENCE"]
    assert [e["code"] for e in sentences] == [1, 2], ev
    assert sentences[1]["message"] == "sentence 2 of 2: turn right", sentences
    acts = [a for a in client.drain_actions() if a["instruction_id"] == iid]
    assert [a["last"] for a in acts] == [0] * (len(acts) - 1) + [1]
    finished = [e for e in ev if e["kind"] == "FINISHED"][0]
    if ipc_client.FINISH[finished["code"]] == "STOP":
        assert out["actions"].count("STOP") == 2, out
    # A sentence over 64 words is refused, naming it.
    r = client.start("turn left. " + "go " * 70 + ".", start)
    assert r["reason"] == "TOO_LONG" and "sentence 2 of 2" in r["message"], r


def test_wire_codes_and_limits_mirror_ipc_rs():
    """Every wire_enum! of runtime/src/ipc.rs, and every service limit it declares, as the client has them."""
    src = (data.ROOT / "runtime" / "src" / "ipc.rs").read_text()
    enums = {}
    for m in re.finditer(r"wire_enum!\(\s*(.*?)\n\s*\);", src, re.S):
        body = re.sub(r"//[^\n]*", "", m.group(1))
        name = re.match(r"\s*(\w+)\s*\{", body).group(1)
        enums[name] = {re.sub(r"(?<!^)(?=[A-Z])", "_", v).upper(): int(n) for v, n in re.findall(r"(\w+)\s*=\s*(\d+)", body)}
    c = ipc_client
    assert enums["Op"] == {"START": c.OP_START, "CANCEL": c.OP_CANCEL, "STATE": c.OP_STATE}
    assert enums["Reject"] == {n: i for i, n in enumerate(c.REJECT)}
    for rust, py in [("StatusKind", c.STATUS), ("DaemonState", c.STATE), ("Mode", c.MODE), ("Finish", c.FINISH), ("DropReason", c.DROP),
                     ("Refusal", c.REFUSAL), ("ShutdownCode", c.SHUTDOWN), ("SimOp", c.SIM_OP)]:
        assert enums.pop(rust) == {n: v for v, n in py.items()}, rust
    assert set(enums) == {"Op", "Reject"}, f"a wire_enum the client does not mirror: {set(enums) - {'Op', 'Reject'}}"
    consts = {n: int(v.replace("_", "")) for n, v in re.findall(r"pub const (\w+): (?:usize|u64) = ([\d_]+);", src)}
    for n in ["FRAMES_BUFFER", "ACTIONS_BUFFER", "STATUS_BUFFER", "MAX_PUBLISHERS", "MAX_SUBSCRIBERS", "SUBSCRIBER_MAX_BORROWED", "HISTORY",
              "MAX_NODES", "MAX_SERVERS", "MAX_CLIENTS", "MAX_ACTIVE_REQUESTS", "RESPONSE_BUFFER", "MAX_LISTENERS", "MAX_NOTIFIERS",
              "EVENT_MAX_NODES", "EVENT_ID_MAX", "FUTURE_TOLERANCE_NS", "MAX_TEXT", "MAX_MESSAGE"]:
        assert consts[n] == getattr(c, n), n


def test_a_late_python_client_learns_the_state_at_once(daemon):
    client, frames, proc = daemon
    # Started after READY was sent: it never sees READY; STATE answers.
    late = ipc_client.Robot(client.robot, SIZE, SIZE)
    st = late.state()
    assert st["state"] == "IDLE" and st["instruction_id"] == 0, st
    assert st["message"].startswith("idle, ready for an instruction; mode: greedy (width 1) on map grid"), st
    late.wait_for_daemon(timeout=10)  # a ready daemon: returns at once, without a READY event
    r = late.start("go forward two segments to the end of the hall and turn left", (3, 5, 180))
    assert r["accepted"] and r["state"] == "RUNNING", r
    st = late.state()
    assert st["state"] == "RUNNING" and st["instruction_id"] == r["instruction_id"], st
    c = late.cancel()
    assert c["accepted"] and c["state"] == "IDLE", c
    assert late.state()["state"] == "IDLE"
    # No daemon: refused at once, naming the service.
    with pytest.raises(ConnectionError, match="no daemon serves .*/instruction"):
        ipc_client.Robot(f"{client.robot}-nobody", SIZE, SIZE).state()
    assert proc.poll() is None


def test_python_client_before_ready_gets_starting_not_ready_and_shutdown(tmp_path):
    """A daemon held in start-up (its --atlas is a FIFO nobody writes): STATE says STARTING, START is refused with
    NOT_READY, SIGTERM ends it with a SHUTDOWN event and exit status 0."""
    exe = data.runtime_bin()
    if not exe.exists():
        pytest.skip("no ./target/release/runtime (cargo build --release first)")
    robot = f"sailnav-pytest-{os.getpid()}-{time.monotonic_ns()}"
    atlas = tmp_path / "atlas.fifo"
    os.mkfifo(atlas)
    client = ipc_client.Robot(robot, 64, 64)
    log = open(tmp_path / "daemon.log", "w")
    proc = subprocess.Popen([str(exe), "daemon", "--model", "models/vg-jelly", "--map", "jelly", "--robot", robot, "--atlas", str(atlas)],
                            cwd=data.ROOT, stdout=subprocess.DEVNULL, stderr=log)
    try:
        t0 = time.monotonic()
        while not any(e["kind"] == "STARTING" for e in client.drain_status()):
            assert time.monotonic() - t0 < 60 and proc.poll() is None, (tmp_path / "daemon.log").read_text()
            time.sleep(0.002)
        st = client.state()
        assert st["state"] == "STARTING" and st["message"].startswith("starting: "), st
        r = client.start("go forward to the sofa", (18, 19, 90))
        assert not r["accepted"] and r["reason"] == "NOT_READY" and r["state"] == "STARTING", r
        proc.terminate()
        assert proc.wait(timeout=30) == 0, (tmp_path / "daemon.log").read_text()
        t0 = time.monotonic()
        while not any(e["kind"] == "SHUTDOWN" for e in client.drain_status()):
            assert time.monotonic() - t0 < 5, client.events
            time.sleep(0.002)
        down = [e for e in client.events if e["kind"] == "SHUTDOWN"][0]
        assert ipc_client.SHUTDOWN[down["code"]] == "SIGNAL" and "during start-up" in down["message"], down
        assert not any(e["kind"] == "READY" for e in client.events)
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
