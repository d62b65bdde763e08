import json

import onnx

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
