"""The shipped models are what today's exporter writes from their own reference.pt: no drift between export.py
and models/ (an exporter change must re-export them, `python -m export.export --reexport models/M --out models/M`).
The one exception is the parity record (training.json's parity_max_abs_diff, hence the manifest's hash of
training.json): it measures this CPU's and thread count's float rounding of ONNX against PyTorch, not the exporter,
and it moves between machines (lo-grid's decoder: 2.9e-6 where it was exported, 5.7e-6 on another CPU)."""
import json

import pytest

from export import data
from export.export import reexport

PARITY_TOLERANCE = 1e-4  # what export.py itself demands of every graph


def without_parity(training, manifest):
    t = json.loads(training)
    parity = t.pop("parity_max_abs_diff")
    m = json.loads(manifest)
    m["files"].pop("training.json")
    return t, m, parity


@pytest.mark.parametrize("name", ["lo-grid", "vg-jelly"])
def test_reexport_gives_the_shipped_bytes(tmp_path, name):
    src = data.ROOT / "models" / name
    out = tmp_path / name
    reexport(src, out)
    shipped = sorted(p.name for p in src.iterdir())
    assert sorted(p.name for p in out.iterdir()) == shipped
    differ = [f for f in shipped if f not in ("training.json", "manifest.json")
              and (src / f).read_bytes() != (out / f).read_bytes()]
    assert not differ, f"{name}: {differ} differ from what export.py writes now"
    t0, m0, p0 = without_parity(*((src / f).read_text() for f in ("training.json", "manifest.json")))
    t1, m1, p1 = without_parity(*((out / f).read_text() for f in ("training.json", "manifest.json")))
    assert t1 == t0 and m1 == m0, f"{name}: training.json or manifest.json differ beyond the parity record"
    assert p1.keys() == p0.keys() and max(p1.values()) <= PARITY_TOLERANCE, p1
