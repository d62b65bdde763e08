import filecmp

import pytest

from export import data, fixtures

MODELS = data.ROOT / "models"
FIXTURES = data.ROOT / "fixtures"


@pytest.mark.parametrize("name", ["lo-jelly", "vg-jelly"])
def test_fixture_determinism(tmp_path, name, episodes):
    if not (MODELS / name / "reference.pt").exists() or not (FIXTURES / name).exists():
        pytest.skip(f"models/{name} or fixtures/{name} not committed")
    if name.startswith("vg") and not data.runtime_bin().exists() and \
            not (data.ROOT / "build" / "frames" / "l" / "labels.json").exists():
        pytest.skip("vg fixtures need rendered frames (cargo build --release)")
    out = fixtures.write_model_fixtures(MODELS / name, tmp_path)
    cmp = filecmp.dircmp(out, FIXTURES / name)
    files = ["episodes.json"] + (["frames.json"] if name.startswith("vg") else [])
    for fn in files:
        assert (out / fn).read_bytes() == (FIXTURES / name / fn).read_bytes(), fn
    assert not cmp.left_only and not cmp.right_only
    if name.startswith("vg"):
        for p in (out / "frames").iterdir():
            assert p.read_bytes() == (FIXTURES / name / "frames" / p.name).read_bytes()
