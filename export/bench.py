"""Peer benchmark of `runtime bench --latency`: the same model, the same episodes (test half of the held-out
map), the same receding-horizon beam, step by step, in Python with onnxruntime (the exported .onnx files) or
PyTorch eager (models/<name>/reference.pt via export/model.py). Same JSON schema ("sailnav-bench/1") and
stage names as runtime/src/bench.rs.

python -m export.bench --model models/vg-jelly --engine ort --steps 300 [--json F]
python -m export.bench --model models/vg-jelly --compare            # runtime (tract) vs onnxruntime vs PyTorch
python -m export.bench --model build/bench-resnet152 --backbone-only --compare --steps 10
python -m export.bench --model models/vg-jelly --flops              # FLOPs per stage and this machine's peak

Stages of one step: frame_receive (the four views into the input buffer), preprocess (u8 -> normalised f32
NCHW), backbone, head, decoder (summed over the beam rounds), decoder_beam (step minus preprocess, backbone
and head: decoder calls, atlas look-ups, beam bookkeeping), total. The peer computes the live frames'
features once per step (no view reuse) and, like the runtime, the head once per pose and features seen (the
runtime's head cache, kept across instructions); heap allocations are not counted in Python.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from . import data
from .beam import beam_search

SCHEMA = "sailnav-bench/1"
STAGES = ["frame_receive", "preprocess", "backbone", "head", "decoder", "decoder_beam", "total"]
HEAD_CACHE = 256  # entries before the head cache starts afresh (navigator.rs HeadCache: half its 512 slots)


# ---------------------------------------------------------------- common

def stage(samples_s):
    ms = sorted(s * 1e3 for s in samples_s)
    if not ms:
        return {"p50_ms": 0.0, "p90_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0, "mean_ms": 0.0}
    q = lambda p: ms[int(round((len(ms) - 1) * p))]  # nearest rank, as runtime/src/bench.rs
    return {"p50_ms": q(0.5), "p90_ms": q(0.9), "p99_ms": q(0.99), "max_ms": ms[-1], "mean_ms": sum(ms) / len(ms)}


def peak_rss_mib():
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return 0.0


def machine():
    cpu = ""
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    return {"cpu": cpu, "cores": len(os.sched_getaffinity(0))}


def load_frames(m, size):
    """Every node x absolute direction of map m (the renderer's PNGs, identical bytes to the runtime's)."""
    d = data.ensure_frames(m, size)
    w = data.load_worlds()[m]
    return {(x, y, dr): data.load_png(d / f"{x}_{y}_{dr}.png") for (x, y) in w.nodes for dr in data.HEADINGS}


# ---------------------------------------------------------------- engines

# The decoder's token rungs below max_tokens (runtime/src/model.rs TOKEN_RUNGS, TOKEN_AXES): an instruction
# runs the shortest decoder that holds its tokens, in every engine, so the engines run one algorithm.
TOKEN_RUNGS = (16,)
TOKEN_AXES = ("states", "mask", "attention")


def token_rungs(max_tokens):
    return [t for t in TOKEN_RUNGS if t < max_tokens] + [max_tokens]


def plan_tokens(n, max_tokens):
    return next(t for t in token_rungs(max_tokens) if t >= n)


def token_rung_model(path, t, max_tokens):
    """The decoder file (a path), or its bytes with the token axis fixed at t < max_tokens."""
    if t == max_tokens:
        return str(path)
    import onnx
    m = onnx.load(str(path))
    for v in list(m.graph.input) + list(m.graph.output):
        if v.name in TOKEN_AXES:
            v.type.tensor_type.shape.dim[1].dim_value = t
    return m.SerializeToString()


class OrtEngine:
    def __init__(self, model_dir, manifest, threads):
        import onnxruntime as ort
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.name = (f"onnxruntime {ort.__version__} (CPUExecutionProvider, intra_op_num_threads={threads}, "
                     f"inter_op_num_threads=1, sequential, ORT_ENABLE_ALL)")
        g = manifest["graphs"]
        sess = lambda k: ort.InferenceSession(str(Path(model_dir) / g[k]["file"]), so,
                                              providers=["CPUExecutionProvider"]) if k in g else None
        self.enc, self.bb, self.hd = sess("encoder"), sess("backbone"), sess("head")
        # One decoder session per token rung, as the runtime plans them: onnxruntime refuses inputs shorter
        # than the file's fixed token axis, so the shorter rungs get a copy whose axis says their length.
        T = manifest["max_tokens"]
        self.dec = {t: ort.InferenceSession(token_rung_model(Path(model_dir) / g["decoder"]["file"], t, T), so,
                                            providers=["CPUExecutionProvider"]) for t in token_rungs(T)}

    def encoder(self, tokens):
        return self.enc.run(None, {"tokens": tokens})

    def backbone(self, x):
        return self.bb.run(None, {"images": x})[0]

    def head(self, u):
        return self.hd.run(None, {"u": u})[0]

    def decoder(self, feeds):
        return self.dec[feeds["states"].shape[1]].run(None, feeds)


class TorchEngine:
    def __init__(self, model_dir, manifest, threads):
        import torch
        from .model import (CNN_KERNEL, DecoderGraphVG, EncoderGraph, Navigator, fold_batchnorm, load_navigator,
                            make_backbone)
        torch.set_num_threads(threads)
        self.torch = torch
        self.name = f"PyTorch {torch.__version__} eager (torch.set_num_threads({threads}), no_grad)"
        ref = Path(model_dir) / "reference.pt"
        arch = (manifest.get("backbone") or {}).get("arch", "compact")
        if ref.exists():
            ck = torch.load(ref, map_location="cpu", weights_only=False)
            nav = load_navigator(ck)
            bb = make_backbone(ck.get("arch", "compact"), ck.get("head_sizes"))
            bb.load_state_dict(ck["backbone"])
        else:  # random-weight latency models (export.export --random): same architecture, fresh random weights
            torch.manual_seed(0)
            bb = make_backbone(arch)
            nav = Navigator("vg", len(json.loads((Path(model_dir) / "vocab.json").read_text())["words"]), bb.out_dim)
            self.name += ", random weights"
        self.bb = fold_batchnorm(bb.eval()) if arch not in CNN_KERNEL else bb.eval()
        self.enc = EncoderGraph(nav.encoder).eval()
        self.hd = nav.head.eval()
        self.dec = DecoderGraphVG(nav.decoder, nav.use_heading).eval()

    def _run(self, f, *xs):
        with self.torch.no_grad():
            out = f(*[self.torch.from_numpy(x) for x in xs])
        return [o.numpy() for o in out] if isinstance(out, tuple) else out.numpy()

    def encoder(self, tokens):
        return self._run(self.enc, tokens)

    def backbone(self, x):
        return self._run(self.bb, x)

    def head(self, u):
        return self._run(self.hd, u)

    def decoder(self, feeds):
        return self._run(self.dec, *[feeds[k] for k in ("states", "mask", "v", "heading", "prev_action", "h", "c")])


# ---------------------------------------------------------------- the step loop

class Timer:
    def __init__(self):
        self.t = dict.fromkeys(STAGES, 0.0)


def run_bench(model_dir, engine="ort", beam=None, steps=300, warmup=20, threads=None, heldout=None,
              backbone_only=False):
    model_dir = Path(model_dir)
    manifest = json.loads((model_dir / "manifest.json").read_text())
    assert manifest["kind"] == "vg", f"{model_dir}: a language-only model has no frames to bench"
    threads = threads or len(os.sched_getaffinity(0))
    K = beam or manifest["beam_width"]
    heldout = heldout or manifest.get("heldout") or "jelly"
    img = manifest["image"]
    H, W = img["height"], img["width"]
    F = manifest["dims"]["feature"]
    V = manifest["dims"]["visual"]
    mean = np.array(img["mean"], np.float32).reshape(1, 3, 1, 1)
    std = np.array(img["std"], np.float32).reshape(1, 3, 1, 1)
    scale = np.float32(img["scale"])
    t_start = time.perf_counter()  # before the model loads, as the runtime's bench counts
    span = []  # the ends of the first and the last measured step, seconds since t_start

    def measured(t):
        span[:] = [span[0] if span else t - t_start, t - t_start]

    eng = (OrtEngine if engine == "ort" else TorchEngine)(model_dir, manifest, threads)
    world = data.load_worlds()[heldout]
    frames = load_frames(heldout, H)
    live = np.zeros((4, H, W, 3), np.uint8)

    def receive(pose):
        for v, dr in enumerate(data.view_directions(pose[2])):
            live[v] = frames[(pose[0], pose[1], dr)]

    def preprocess():
        x = live.transpose(0, 3, 1, 2).astype(np.float32)
        return np.ascontiguousarray((x * scale - mean) / std, dtype=np.float32)

    samples = {k: [] for k in STAGES}
    report = {"schema": SCHEMA, "engine": eng.name, "threads": threads, "model": manifest["name"],
              "model_dir": str(model_dir), "backbone": (manifest.get("backbone") or {}).get("arch", ""),
              "backbone_weights": (manifest.get("backbone") or {}).get("weights", ""), "image": [H, W],
              "beam": K, "heldout": heldout, "split": "test", "warmup_steps": warmup, "steps": steps,
              "idle_ms_before_instruction": 0.0, "wait_ms_before_step": 0.0, "view_reuse": False}
    total_steps = warmup + steps
    rounds = runs = head_rows = decoder_rows = 0
    actions_all = []
    wall = 0.0

    if backbone_only:
        poses = [(x, y, h) for (x, y) in world.nodes for h in data.HEADINGS]
        for i in range(total_steps):
            t0 = time.perf_counter()
            receive(poses[i % len(poses)])
            t1 = time.perf_counter()
            x = preprocess()
            t2 = time.perf_counter()
            eng.backbone(x)
            t3 = time.perf_counter()
            if i >= warmup:
                for k, v in zip(STAGES, [t1 - t0, t2 - t1, t3 - t2, 0.0, 0.0, 0.0, t3 - t0]):
                    samples[k].append(v)
                wall += t3 - t0
                runs += 1
                measured(t3)
        report.update(mode="backbone-only", observation="4 live frames per call", episodes=0)
    else:
        # The atlas: features of every node x direction with this engine's backbone, 4 at a time.
        atlas = {}
        for (x, y) in world.nodes:  # one call per node covers its four absolute directions
            receive((x, y, 0))
            f = eng.backbone(preprocess())
            for v, dr in enumerate(data.view_directions(0)):
                atlas[(x, y, dr)] = f[v]
        _, _, test = data.splits(data.load_episodes(), heldout)
        vocab = data.Vocab.from_json(json.loads((model_dir / manifest["tokenizer"]["vocab"]).read_text()))
        T = manifest["max_tokens"]
        eye = np.eye(4, dtype=np.float32)
        done = 0
        ep_i = 0
        seen = {}  # pose -> (features, head output), kept across instructions as navigator.rs HeadCache keeps it
        while done < total_steps:
            ep = test[ep_i % len(test)]
            ep_i += 1
            ids = vocab.encode(ep["text"])
            tok = np.zeros((1, T), np.int64)
            tok[0, :len(ids)] = ids
            states, h0, c0 = eng.encoder(tok)
            mask = (tok != 0).astype(np.float32)
            tp = plan_tokens(len(ids), T)
            states, mask = states[:, :tp], mask[:, :tp]
            pose, prev, h, c, n_steps = ep["start_pose"], None, h0[0], c0[0], 0
            taken = []
            while True:
                tm = dict.fromkeys(STAGES, 0.0)
                t0 = time.perf_counter()
                receive(pose)
                t1 = time.perf_counter()
                tm["frame_receive"] = t1 - t0
                live_u = None
                first = []

                def score(poses, prevs, hs, cs):
                    nonlocal live_u, n_rounds, n_head_rows, n_dec_rows
                    n_rounds += 1
                    u = np.empty((len(poses), 4 * F), np.float32)
                    for r, p in enumerate(poses):
                        if p == pose:
                            if live_u is None:  # the robot's own frames: backbone once per step
                                a = time.perf_counter()
                                x = preprocess()
                                b = time.perf_counter()
                                live_u = eng.backbone(x).reshape(-1)
                                tm["preprocess"] += b - a
                                tm["backbone"] += time.perf_counter() - b
                            u[r] = live_u
                        else:
                            u[r] = np.concatenate([atlas[(p[0], p[1], dr)] for dr in data.view_directions(p[2])])
                    a = time.perf_counter()
                    # The runtime's head cache (navigator.rs HeadCache): the head runs once per pose whose
                    # features were not seen at that pose before, in this instruction or an earlier one.
                    v = np.empty((len(poses), V), np.float32)
                    fresh = {}
                    for r, p in enumerate(poses):
                        hit = seen.get(p)
                        if hit is not None and np.array_equal(hit[0], u[r]):
                            v[r] = hit[1]
                        else:
                            fresh.setdefault(p, []).append(r)
                    if fresh:
                        out = eng.head(u[[rs[0] for rs in fresh.values()]])
                        for (p, rs), o in zip(fresh.items(), out):
                            v[rs] = o
                            if p not in seen and len(seen) >= HEAD_CACHE:
                                seen.clear()  # half of the runtime's 512 slots: it starts afresh too
                            seen[p] = (u[rs[0]].copy(), o)
                    n_head_rows += len(fresh)
                    n_dec_rows += len(poses)
                    b = time.perf_counter()
                    feeds = {"states": states, "mask": mask, "v": v,
                             "heading": eye[[data.HEADINGS.index(p[2]) for p in poses]],
                             "prev_action": np.stack([eye[a] if a is not None else np.zeros(4, np.float32)
                                                      for a in prevs]),
                             "h": np.stack(hs), "c": np.stack(cs)}
                    lp, ho, co, _ = eng.decoder(feeds)
                    tm["head"] += b - a
                    tm["decoder"] += time.perf_counter() - b
                    if not first:
                        first.append((ho[0], co[0]))
                    return lp, ho, co

                n_rounds = n_head_rows = n_dec_rows = 0
                ans = beam_search(score, world.can_move, world.step, pose, h, c, K, data.MAX_STEPS - n_steps, prev)
                t2 = time.perf_counter()
                action = ans.actions[0]
                h, c = first[0]
                prev = action
                pose = world.step(pose, action)
                n_steps += 1
                taken.append(data.ACTIONS[action])
                if done >= warmup:
                    step_t = t2 - t1
                    tm["decoder_beam"] = max(0.0, step_t - tm["preprocess"] - tm["backbone"] - tm["head"])
                    tm["total"] = t2 - t0
                    for k in STAGES:
                        samples[k].append(tm[k])
                    wall += t2 - t0
                    measured(t2)
                    rounds += n_rounds
                    head_rows += n_head_rows
                    decoder_rows += n_dec_rows
                    runs += 1 if live_u is not None else 0
                done += 1
                if action == data.STOP or n_steps >= data.MAX_STEPS or done >= total_steps:
                    break
            actions_all.append(taken)
        report.update(mode="step", episodes=len(actions_all),
                      observation=(f"live frames at the robot's pose, atlas elsewhere (receding-horizon beam {K})"
                                   if K > 1 else "live frames (greedy)"))
    report["stages"] = {k: stage(samples[k]) for k in STAGES}
    report["steps_per_s"] = steps / wall if wall else 0.0
    report["rounds_per_step"] = rounds / steps
    report["head_rows_per_step"] = head_rows / steps
    report["decoder_rows_per_step"] = decoder_rows / steps
    report["backbone_runs_per_step"] = runs / steps
    report["backbone_reused_per_step"] = 0.0
    report["measured_from_s"], report["measured_to_s"] = span or [0.0, 0.0]
    report["allocations"] = {"counted": False, "per_step_mean": None, "per_step_min": None, "per_step_max": None,
                             "bytes_per_step_mean": None, "tract_per_step_mean": None, "own_per_step_max": None}
    report["peak_rss_mib"] = peak_rss_mib()
    report["machine"] = machine()
    report["actions"] = actions_all
    return report


# ---------------------------------------------------------------- FLOPs and peak

def graph_macs(path, batch=1):
    """Multiply-accumulates of Conv, MatMul and Gemm in an ONNX graph (shapes by onnx shape inference; the
    symbolic batch axis "B" set to `batch`). Element-wise ops, pooling and activations are not counted."""
    import onnx
    m = onnx.load(str(path))
    for v in list(m.graph.input) + list(m.graph.output):
        for d in v.type.tensor_type.shape.dim:
            if d.dim_param:
                d.ClearField("dim_param")
                d.dim_value = batch
    m = onnx.shape_inference.infer_shapes(m, data_prop=True)  # data_prop: Reshape(-1, F) in the perception head
    shapes = {}
    for v in list(m.graph.input) + list(m.graph.output) + list(m.graph.value_info):
        shapes[v.name] = [d.dim_value for d in v.type.tensor_type.shape.dim]
    for t in m.graph.initializer:
        shapes[t.name] = list(t.dims)
    macs = {"Conv": 0, "MatMul": 0, "Gemm": 0}
    for n in m.graph.node:
        if n.op_type == "Conv":
            w, out = shapes[n.input[1]], shapes[n.output[0]]
            macs["Conv"] += int(np.prod(out)) * int(np.prod(w[1:]))
        elif n.op_type == "MatMul":
            a, out = shapes[n.input[0]], shapes[n.output[0]]
            macs["MatMul"] += int(np.prod(out)) * a[-1]
        elif n.op_type == "Gemm":
            a, out = shapes[n.input[0]], shapes[n.output[0]]
            trans_a = any(at.name == "transA" and at.i for at in n.attribute)
            macs["Gemm"] += int(np.prod(out)) * (a[0] if trans_a else a[-1])
    return sum(macs.values())


def measure_peak(threads, n=2048, reps=5):
    """Best of `reps` large f32 GEMMs (numpy's BLAS, `threads` threads via threadpoolctl-free env set before
    import is not possible here, so numpy uses its own default) and onnxruntime MatMul at `threads` threads."""
    import onnxruntime as ort
    from onnx import TensorProto, helper
    a = np.random.default_rng(0).standard_normal((n, n), dtype=np.float32)
    b = np.random.default_rng(1).standard_normal((n, n), dtype=np.float32)
    best_np = min(_timed(lambda: a @ b) for _ in range(reps))
    g = helper.make_graph([helper.make_node("MatMul", ["a", "b"], ["c"])], "gemm",
                          [helper.make_tensor_value_info("a", TensorProto.FLOAT, [n, n]),
                           helper.make_tensor_value_info("b", TensorProto.FLOAT, [n, n])],
                          [helper.make_tensor_value_info("c", TensorProto.FLOAT, [n, n])])
    mdl = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    res = {}
    for th in sorted({1, threads}):
        so = ort.SessionOptions()
        so.intra_op_num_threads = th
        s = ort.InferenceSession(mdl.SerializeToString(), so, providers=["CPUExecutionProvider"])
        s.run(None, {"a": a, "b": b})
        res[th] = 2 * n ** 3 / min(_timed(lambda: s.run(None, {"a": a, "b": b})) for _ in range(reps)) / 1e9
    return {"numpy_gflops": 2 * n ** 3 / best_np / 1e9, "onnxruntime_gflops": res}


def _timed(f):
    t = time.perf_counter()
    f()
    return time.perf_counter() - t


def theoretical_peak():
    """cores x FMA units x f32 lanes x 2 flops x clock, from /proc/cpuinfo (the FMA-unit count is an assumption:
    2 for AVX-512 server parts, 2 for AVX2)."""
    info = Path("/proc/cpuinfo").read_text()
    flags = next((l.split(":", 1)[1].split() for l in info.splitlines() if l.startswith("flags")), [])
    mhz = next((float(l.split(":", 1)[1]) for l in info.splitlines() if l.startswith("cpu MHz")), 0.0)
    cores = len(os.sched_getaffinity(0))
    lanes = 16 if "avx512f" in flags else 8 if "avx2" in flags else 4
    units = 2
    gflops = cores * units * lanes * 2 * mhz / 1e3
    return {"cores": cores, "lanes_f32": lanes, "fma_units_assumed": units, "clock_mhz": mhz, "gflops": gflops,
            "how": f"{cores} cores x {units} FMA units x {lanes} f32 lanes ({'AVX-512' if lanes == 16 else 'AVX2'})"
                   f" x 2 flops x {mhz / 1e3:.2f} GHz (cpu MHz of /proc/cpuinfo)"}


def flops_report(model_dir, beam=None, runtime_report=None, threads=None):
    model_dir = Path(model_dir)
    man = json.loads((model_dir / "manifest.json").read_text())
    K = beam or man["beam_width"]
    g = man["graphs"]
    per = {"backbone": graph_macs(model_dir / g["backbone"]["file"]) * 2,
           "head_row": graph_macs(model_dir / g["head"]["file"], 1) * 2,
           "decoder_row": graph_macs(model_dir / g["decoder"]["file"], 1) * 2}
    out = {"flops": per, "theoretical": theoretical_peak(), "measured": measure_peak(threads or 2)}
    if runtime_report:
        r = runtime_report
        out["per_step"] = {  # the rows actually computed (a plan rung's padding rows not counted)
            "backbone": per["backbone"] * r["backbone_runs_per_step"],
            "head": per["head_row"] * r["head_rows_per_step"],
            "decoder": per["decoder_row"] * r["decoder_rows_per_step"]}
        out["per_step"]["total"] = sum(out["per_step"].values())
    return out


# ---------------------------------------------------------------- side by side

def run_runtime(model, beam, steps, warmup, threads, backbone_only, extra=()):
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "r.json"
        cmd = ["bench", "--backbone-only" if backbone_only else "--latency", "--model", model, "--steps", steps,
               "--warmup", warmup, "--json", out]
        if beam:
            cmd += ["--beam", beam]
        if threads:
            cmd += ["--threads", threads]
        cmd += list(extra)
        data.runtime(*cmd, stdout=subprocess.DEVNULL)
        return json.loads(out.read_text())


def run_peer(engine, model, beam, steps, warmup, threads, backbone_only):
    """Each peer in its own process, so its peak RSS is its own."""
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "p.json"
        cmd = [sys.executable, "-m", "export.bench", "--engine", engine, "--model", str(model), "--steps", str(steps),
               "--warmup", str(warmup), "--json", str(out), "--quiet"]
        if beam:
            cmd += ["--beam", str(beam)]
        if threads:
            cmd += ["--threads", str(threads)]
        if backbone_only:
            cmd.append("--backbone-only")
        subprocess.run(cmd, check=True, cwd=data.ROOT)
        return json.loads(out.read_text())


def format_one(r):
    lines = [f"{r['engine']}: {r['model']} ({r['backbone']}, {r['image'][0]}x{r['image'][1]}), {r['observation']}, "
             f"{r['heldout']} {r['split']}, {r['steps']} steps after {r['warmup_steps']} warm-up",
             f"{'stage (ms)':<14} {'p50':>9} {'p90':>9} {'p99':>9} {'max':>9} {'mean':>9}"]
    for k in STAGES:
        s = r["stages"][k]
        lines.append(f"{k:<14} {s['p50_ms']:>9.3f} {s['p90_ms']:>9.3f} {s['p99_ms']:>9.3f} {s['max_ms']:>9.3f} "
                     f"{s['mean_ms']:>9.3f}")
    lines.append(f"{r['steps_per_s']:.1f} steps/s; {r['rounds_per_step']:.2f} rounds, "
                 f"{r['backbone_runs_per_step']:.2f} backbone runs, {r['head_rows_per_step']:.1f} head rows, "
                 f"{r['decoder_rows_per_step']:.1f} decoder rows per step; peak RSS {r['peak_rss_mib']:.1f} MiB")
    return "\n".join(lines)


def format_compare(rt, ort_r, pt_r, fl=None):
    L = []
    L.append(f"{rt['model']} ({rt['backbone']} backbone{', random weights' if rt['backbone_weights'].startswith('random') else ''}, "
             f"{rt['image'][0]}x{rt['image'][1]}), {rt['observation']}, {rt['heldout']} {rt['split']}, "
             f"{rt['steps']} steps after {rt['warmup_steps']} warm-up; {rt['machine']['cpu']}, {rt['machine']['cores']} cores")
    L.append(f"  runtime = {rt['engine']}, {rt['threads']} threads, view reuse {'on' if rt['view_reuse'] else 'off'}")
    L.append(f"  ort     = {ort_r['engine']}")
    L.append(f"  torch   = {pt_r['engine']}")
    hdr = f"{'stage':<14} {'runtime p50/p99 ms':>20} {'ort p50/p99 ms':>20} {'torch p50/p99 ms':>20} {'rt/ort p50':>10} {'rt/torch p50':>12}"
    if fl:
        hdr += f" {'limit ms':>9}"
    L.append(hdr)
    lim = {}
    if fl and "per_step" in fl:
        peak = max(fl["measured"]["onnxruntime_gflops"].values()) * 1e9
        lim = {k: v / peak * 1e3 for k, v in fl["per_step"].items()}
    ratio = lambda a, b: f"{a / b:.2f}" if b > 0 else "-"
    for k in STAGES:
        a, b, c = rt["stages"][k], ort_r["stages"][k], pt_r["stages"][k]
        row = (f"{k:<14} {a['p50_ms']:>9.3f}/{a['p99_ms']:<10.3f} {b['p50_ms']:>9.3f}/{b['p99_ms']:<10.3f} "
               f"{c['p50_ms']:>9.3f}/{c['p99_ms']:<10.3f} {ratio(a['p50_ms'], b['p50_ms']):>10} "
               f"{ratio(a['p50_ms'], c['p50_ms']):>12}")
        if fl:
            row += f" {lim[k]:>9.3f}" if k in lim else f" {'':>9}"
        L.append(row)
    L.append(f"{'steps/s':<14} {rt['steps_per_s']:>20.1f} {ort_r['steps_per_s']:>20.1f} {pt_r['steps_per_s']:>20.1f} "
             f"{ratio(ort_r['steps_per_s'], rt['steps_per_s']):>10} {ratio(pt_r['steps_per_s'], rt['steps_per_s']):>12}")
    L.append(f"{'peak RSS MiB':<14} {rt['peak_rss_mib']:>20.1f} {ort_r['peak_rss_mib']:>20.1f} {pt_r['peak_rss_mib']:>20.1f} "
             f"{ratio(rt['peak_rss_mib'], ort_r['peak_rss_mib']):>10} {ratio(rt['peak_rss_mib'], pt_r['peak_rss_mib']):>12}")
    L.append(f"{'backbone runs':<14} {rt['backbone_runs_per_step']:>20.2f} {ort_r['backbone_runs_per_step']:>20.2f} "
             f"{pt_r['backbone_runs_per_step']:>20.2f}   (per step)")
    a = rt["allocations"]
    if a.get("counted"):
        L.append(f"runtime heap allocations per step: mean {a['per_step_mean']:.1f} (min {a['per_step_min']}, max "
                 f"{a['per_step_max']}), {a['bytes_per_step_mean']:.0f} bytes, {a['tract_per_step_mean']:.1f} inside "
                 f"tract, runtime's own code at most {a['own_per_step_max']}")
    if rt.get("actions") and ort_r.get("actions"):
        same = sum(x == y for x, y in zip(rt["actions"], ort_r["actions"]))
        L.append(f"episodes with identical actions runtime vs ort: {same} of {min(len(rt['actions']), len(ort_r['actions']))}; "
                 f"vs torch: {sum(x == y for x, y in zip(rt['actions'], pt_r['actions']))}")
    if fl:
        t = fl["theoretical"]
        L.append(f"limit = FLOPs per step / measured peak {max(fl['measured']['onnxruntime_gflops'].values()):.0f} GFLOP/s "
                 f"(onnxruntime {fl['measured']['onnxruntime_gflops']}, numpy {fl['measured']['numpy_gflops']:.0f}); "
                 f"theoretical {t['gflops']:.0f} GFLOP/s = {t['how']}")
        L.append(f"FLOPs: backbone {fl['flops']['backbone'] / 1e6:.2f} M per run (4 views), head "
                 f"{fl['flops']['head_row'] / 1e6:.3f} M and decoder {fl['flops']['decoder_row'] / 1e6:.3f} M per row")
    return "\n".join(L)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=None)
    ap.add_argument("--engine", choices=["ort", "torch"], default="ort")
    ap.add_argument("--beam", type=int)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--threads", type=int)
    ap.add_argument("--heldout")
    ap.add_argument("--backbone-only", action="store_true")
    ap.add_argument("--compare", action="store_true", help="runtime (Rust, --json) vs onnxruntime vs PyTorch")
    ap.add_argument("--flops", action="store_true", help="FLOPs per stage and this machine's peak FLOP/s")
    ap.add_argument("--runtime-arg", action="append", default=[], help="extra argument for `runtime bench`")
    ap.add_argument("--json")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args()
    model = a.model or (data.ROOT / "models" / "vg-jelly")
    if a.compare:
        rt = run_runtime(model, a.beam, a.steps, a.warmup, a.threads, a.backbone_only, a.runtime_arg)
        o = run_peer("ort", model, a.beam, a.steps, a.warmup, a.threads, a.backbone_only)
        p = run_peer("torch", model, a.beam, a.steps, a.warmup, a.threads, a.backbone_only)
        fl = flops_report(model, a.beam, rt if not a.backbone_only else None, a.threads) if a.flops else None
        if fl and a.backbone_only:
            fl["per_step"] = {"backbone": fl["flops"]["backbone"], "total": fl["flops"]["backbone"]}
        print(format_compare(rt, o, p, fl))
        if a.json:
            Path(a.json).write_text(json.dumps({"runtime": rt, "onnxruntime": o, "pytorch": p, "flops": fl}, indent=1))
        return
    if a.flops:
        print(json.dumps(flops_report(model, a.beam, None, a.threads), indent=1))
        return
    r = run_bench(model, a.engine, a.beam, a.steps, a.warmup, a.threads, a.heldout, a.backbone_only)
    if not a.quiet:
        print(format_one(r))
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1))


if __name__ == "__main__":
    main()
