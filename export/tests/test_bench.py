"""export/bench.py prints the same fields as `runtime bench --json` (schema sailnav-bench/1), with sane numbers
(positive, p50 <= p90 <= p99 <= max); not how fast they are. Small --steps."""
import json

import pytest

from export import bench, data

MODELS = data.ROOT / "models"


def vg_model():
    dirs = sorted(p for p in MODELS.glob("vg-*") if (p / "manifest.json").exists())
    if not dirs:
        pytest.skip("no vg model in models/")
    return dirs[0]


def check(r, steps, mode):
    assert r["schema"] == bench.SCHEMA
    for k in ["engine", "model", "model_dir", "backbone", "backbone_weights", "mode", "observation", "heldout",
              "split"]:
        assert isinstance(r[k], str), k
    assert r["mode"] == mode and r["steps"] == steps and r["threads"] >= 1 and len(r["image"]) == 2
    assert set(r["stages"]) == set(bench.STAGES)
    for k, s in r["stages"].items():
        assert set(s) == {"p50_ms", "p90_ms", "p99_ms", "max_ms", "mean_ms"}, k
        assert 0 <= s["p50_ms"] <= s["p90_ms"] <= s["p99_ms"] <= s["max_ms"], (k, s)
    assert r["stages"]["total"]["p50_ms"] > 0 and r["stages"]["backbone"]["p50_ms"] > 0
    assert r["steps_per_s"] > 0 and r["peak_rss_mib"] > 1 and r["machine"]["cores"] >= 1
    assert r["allocations"]["counted"] is False
    for k in ["rounds_per_step", "backbone_runs_per_step", "backbone_reused_per_step", "view_reuse", "actions",
              "episodes", "warmup_steps", "beam"]:
        assert k in r, k


@pytest.mark.parametrize("engine", ["ort", "torch"])
def test_step_fields(engine):
    r = bench.run_bench(vg_model(), engine, beam=2, steps=6, warmup=1, threads=1)
    check(r, 6, "step")
    assert r["stages"]["decoder"]["p50_ms"] > 0 and r["rounds_per_step"] >= 1
    assert r["backbone_runs_per_step"] == 1.0
    assert sum(len(a) for a in r["actions"]) == 7
    json.dumps(r)


def test_backbone_only_fields():
    r = bench.run_bench(vg_model(), "ort", steps=4, warmup=1, threads=1, backbone_only=True)
    check(r, 4, "backbone-only")


def test_same_keys_as_runtime():
    binary = data.runtime_bin()
    if not binary.exists():
        pytest.skip("runtime binary not built")
    rt = bench.run_runtime(vg_model(), 2, 4, 1, 1, False)
    py = bench.run_bench(vg_model(), "ort", beam=2, steps=4, warmup=1, threads=1)
    assert set(rt) == set(py)
    assert set(rt["stages"]) == set(py["stages"]) and set(rt["allocations"]) == set(py["allocations"])
    assert rt["rounds_per_step"] > 0


def test_macs_counter_on_known_graph():
    m = vg_model()
    man = json.loads((m / "manifest.json").read_text())
    f = man["dims"]["feature"]
    import onnx
    from onnx import numpy_helper
    g = onnx.load(str(m / "head.onnx")).graph
    init = {t.name: numpy_helper.to_array(t) for t in g.initializer}
    # every product of the head is a Gemm with weight [out, in]; one over each view's F features (a perception
    # head classifies every view, model.PerceptionHead: 4 rows per hypothesis), the rest over a hypothesis' row
    per_row = 0
    for n in g.node:
        if n.op_type == "Gemm":
            out_, in_ = init[n.input[1]].shape
            per_row += (4 if in_ == f else 1) * in_ * out_
    assert per_row > 4 * f * 500 // 10
    assert bench.graph_macs(m / "head.onnx", 1) == per_row
    assert bench.graph_macs(m / "head.onnx", 3) == 3 * per_row
    assert bench.graph_macs(m / "backbone.onnx") > 0


def test_peer_takes_the_runtimes_actions():
    """The peer decodes with export/beam.py, the spec beam: on the same episodes it must take the actions that
    `runtime bench` took (a peer that diverged would time different work)."""
    if not data.runtime_bin().exists():
        pytest.skip("runtime binary not built (cargo build --release)")
    rt = bench.run_runtime(vg_model(), 3, 40, 0, 1, False)
    peer = bench.run_bench(vg_model(), "ort", beam=3, steps=40, warmup=0, threads=1)
    assert rt["actions"] and rt["actions"] == peer["actions"]


def test_the_peers_16_token_decoder_gives_the_full_length_decoders_numbers():
    # The runtime plans the decoder per token rung (runtime/src/model.rs); the peers' sessions must run the
    # same algorithm: onnxruntime on a copy whose token axis is 16 gives what the file gives on 16 tokens.
    import numpy as np
    import onnxruntime as ort
    d = vg_model()
    T = json.loads((d / "manifest.json").read_text())["max_tokens"]
    assert bench.token_rungs(T) == [16, T] and bench.plan_tokens(16, T) == 16 and bench.plan_tokens(17, T) == T
    full = ort.InferenceSession(bench.token_rung_model(d / "decoder.onnx", T, T), providers=["CPUExecutionProvider"])
    short = ort.InferenceSession(bench.token_rung_model(d / "decoder.onnx", 16, T), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(1)
    rows, n = 3, 11
    feeds = {k: rng.standard_normal((rows, w)).astype(np.float32)
             for k, w in (("v", 100), ("heading", 4), ("prev_action", 4), ("h", 200), ("c", 200))}
    states = rng.standard_normal((1, T, 200)).astype(np.float32)  # padding states too: the mask hides them
    mask = (np.arange(T) < n).astype(np.float32)[None]
    a = full.run(None, dict(feeds, states=states, mask=mask))
    b = short.run(None, dict(feeds, states=states[:, :16], mask=mask[:, :16]))
    for x, y in zip(a[:3], b[:3]):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a[3][:, :16], b[3])
    assert not a[3][:, 16:].any()
