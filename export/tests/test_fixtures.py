"""Fixture determinism: regenerating from the committed models changes no byte (same machine), and matches the
committed fixtures (bytes where the float kernels are the same; otherwise floats within 1e-5, actions equal)."""
import json

import pytest

from export import data, fixtures

MODELS = data.ROOT / "models"
FIXTURES = data.ROOT / "fixtures"


def close(a, b, path="$"):
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), path
        for k in a:
            close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            close(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert abs(a - b) <= 1e-5 * max(1.0, abs(a)), (path, a, b)
    else:
        assert a == b, (path, a, b)


@pytest.mark.parametrize("name", ["lo-jelly", "vg-grid"])
def test_fixture_determinism(tmp_path, name, episodes):
    if not (MODELS / name / "reference.pt").exists() or not (FIXTURES / name).exists():
        pytest.skip(f"models/{name} or fixtures/{name} not committed")
    if name.startswith("vg") and not data.runtime_bin().exists() and \
            not (data.ROOT / "build" / "frames" / "l" / "labels.json").exists():
        pytest.skip("vg fixtures need rendered frames (cargo build --release)")
    a = fixtures.write_model_fixtures(MODELS / name, tmp_path / "a")
    files = ["episodes.json"] + (["frames.json"] if name.startswith("vg") else [])
    if name.startswith("lo"):  # cheap: regenerate twice, byte for byte
        b = fixtures.write_model_fixtures(MODELS / name, tmp_path / "b")
        for fn in files:
            assert (a / fn).read_bytes() == (b / fn).read_bytes(), fn
    ref = FIXTURES / name
    assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in ref.iterdir())
    for fn in files:
        if (a / fn).read_bytes() != (ref / fn).read_bytes():
            close(json.loads((a / fn).read_text()), json.loads((ref / fn).read_text()))
    if name.startswith("vg"):
        for p in (a / "frames").iterdir():
            assert p.read_bytes() == (ref / "frames" / p.name).read_bytes()  # renderer output is deterministic
