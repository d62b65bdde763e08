import json

import onnx
import pytest

from export import export


def test_random_export_round_trip(tmp_path, episodes):
    for kind in ("lo", "vg"):
        out = tmp_path / kind
        diffs = export.export_random(kind, out)
        assert all(d <= 1e-5 for g, d in diffs.items() if g != "encoder_synthetic_T64"), diffs
        man = json.loads((out / "manifest.json").read_text())
        assert man["kind"] == kind and man["max_tokens"] == 64 and man["actions"] == ["MOVE", "LEFT", "RIGHT", "STOP"]
        expect = {"encoder": (["tokens"], ["states", "h0", "c0"]),
                  "decoder": ((["states", "mask", "v", "heading"] if kind == "vg" else ["states", "mask"])
                              + ["prev_action", "h", "c"], ["log_probs", "h_out", "c_out", "attention"])}
        if kind == "vg":
            expect["backbone"] = (["images"], ["features"])
            expect["head"] = (["u"], ["v"])
        assert set(man["graphs"]) == set(expect)
        for g, (ins, outs) in expect.items():
            m = onnx.load(out / man["graphs"][g]["file"])
            assert [i.name for i in m.graph.input] == ins == list(man["graphs"][g]["inputs"])
            assert [o.name for o in m.graph.output] == outs == list(man["graphs"][g]["outputs"])
            assert not any(n.op_type in ("LSTM", "Loop", "Scan", "If") for n in m.graph.node)
        dec = man["graphs"]["decoder"]
        assert dec["inputs"]["h"]["shape"] == ["B", 200] and dec["inputs"]["states"]["shape"] == [1, 64, 200]
        for fn, h in man["files"].items():
            assert export.sha256(out / fn) == h


@pytest.mark.parametrize("cnn", ["compact", "patch"])
def test_perception_heading_free_late_fusion_model_exports_to_the_same_contract(tmp_path, episodes, cnn):
    import numpy as np
    import onnxruntime as ort
    import torch
    from export import data
    from export.model import CNN_KERNEL, Navigator, Perception
    torch.manual_seed(0)
    vocab = data.Vocab.build(e["text"] for e in episodes["grid"][:50])
    bb = Perception([9, 4, 7], kernel=CNN_KERNEL[cnn])
    trained = Navigator("vg", len(vocab), bb.out_dim, heading=False, late=True)  # trained on posterior tables
    ck = {"name": "t", "kind": "vg", "heldout": "grid", "vocab": vocab.words, "feat_dim": bb.out_dim,
          "model": trained.state_dict(), "arch": "perception", "cnn": cnn, "backbone": bb.state_dict(),
          "head_sizes": [9, 4, 7],
          "image": export.default_image(), "heading": False, "late": True, "training": {"note": "test"}}
    torch.save(ck, tmp_path / "final.pt")
    diffs = export.export_checkpoint(tmp_path / "final.pt", tmp_path / "t")
    tmp_path = tmp_path / "t"
    assert all(d <= 1e-5 for g, d in diffs.items() if g != "encoder_synthetic_T64"), diffs
    man = json.loads((tmp_path / "manifest.json").read_text())
    # shipped: the backbone graph is the plain CNN (128 pooled features), the classifiers live in the head
    assert man["dims"]["feature"] == 128 and man["graphs"]["head"]["inputs"]["u"]["shape"] == ["B", 512]
    assert "heading" in man["graphs"]["decoder"]["inputs"]  # the contract keeps the input
    convs = [n for n in onnx.load(tmp_path / "backbone.onnx").graph.node if n.op_type == "Conv"]
    k = CNN_KERNEL[cnn]
    assert len(convs) == 5 and all([a.ints for a in c.attribute if a.name == "kernel_shape"] == [[k, k]] for c in convs)
    imgs = np.random.default_rng(0).standard_normal((4, 3, 64, 64)).astype(np.float32)
    feats = ort.InferenceSession(str(tmp_path / "backbone.onnx")).run(None, {"images": imgs})[0]
    v = ort.InferenceSession(str(tmp_path / "head.onnx")).run(None, {"u": feats.reshape(1, -1)})[0]
    with torch.no_grad():  # the same function as the trained pair: Perception's posteriors into the trained head
        ref = trained.head(bb(torch.from_numpy(imgs)).reshape(1, -1)).numpy()
    np.testing.assert_allclose(v, ref, atol=1e-5)
    sess = ort.InferenceSession(str(tmp_path / "decoder.onnx"))
    rng = np.random.default_rng(1)
    f = {"states": rng.standard_normal((1, 64, 200)).astype(np.float32),
         "mask": np.r_[np.ones(5), np.zeros(59)].astype(np.float32)[None],
         "v": rng.standard_normal((2, 100)).astype(np.float32), "heading": np.eye(4, dtype=np.float32)[[0, 1]],
         "prev_action": np.eye(4, dtype=np.float32)[[2, 3]],
         "h": rng.standard_normal((2, 200)).astype(np.float32), "c": rng.standard_normal((2, 200)).astype(np.float32)}
    a = sess.run(None, f)[0]
    b = sess.run(None, dict(f, heading=np.eye(4, dtype=np.float32)[[3, 2]]))[0]
    np.testing.assert_array_equal(a, b)  # the heading does not reach the decision
    c = sess.run(None, dict(f, v=f["v"] * 2))[0]
    assert np.abs(a - c).max() > 1e-4  # v does
