"""The shipped models are what today's exporter writes from their own reference.pt: no drift between export.py
and models/ (an exporter change must re-export them, `python -m export.export --reexport models/M --out models/M`)."""
import pytest

from export import data
from export.export import reexport


@pytest.mark.parametrize("name", ["lo-grid", "vg-jelly"])
def test_reexport_gives_the_shipped_bytes(tmp_path, name):
    src = data.ROOT / "models" / name
    out = tmp_path / name
    reexport(src, out)
    shipped = sorted(p.name for p in src.iterdir())
    assert sorted(p.name for p in out.iterdir()) == shipped
    differ = [f for f in shipped if (src / f).read_bytes() != (out / f).read_bytes()]
    assert not differ, f"{name}: {differ} differ from what export.py writes now"
