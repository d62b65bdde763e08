import json

import numpy as np
import pytest

from export import camera, data
from export.train import PERCEPTION_HEADS, load_frames

from .conftest import runtime_available


@pytest.fixture(scope="module")
def shipped_table():
    if not runtime_available():
        pytest.skip("no ./target/release/runtime (cargo build --release first)")
    return camera.table(*camera.load_backbone("models/vg-l"), changes=["bright"])


def test_the_clean_column_is_the_recognition_the_shipped_backbone_was_trained_to(shipped_table):
    record = json.loads((data.ROOT / "models" / "vg-l" / "training.json").read_text())["backbone"]
    assert {m: by["clean"] for m, by in shipped_table.items()} == record["sail_node_frame_recognition"]


def test_a_change_is_rendered_into_its_own_frames_with_the_clean_labels(shipped_table):
    for m in data.MAPS:
        xc, yc, _ = load_frames(data.ensure_frames(m), PERCEPTION_HEADS)
        xb, yb, _ = load_frames(data.ensure_frames(m, change="bright"), PERCEPTION_HEADS)
        assert (yc == yb).all() and xc.shape == xb.shape
        assert xb.astype(float).mean() > xc.astype(float).mean() + 10  # x 1.3 + 20, clamped at 255


def test_a_missing_backbone_is_named():
    with pytest.raises(SystemExit, match="no-such.pt: no such backbone"):
        camera.load_backbone("build/no-such.pt")


def test_a_model_without_a_backbone_is_refused_by_name():
    with pytest.raises(SystemExit, match="models/lo-l has no perception backbone \\(a lo model"):
        camera.load_backbone(data.ROOT / "models" / "lo-l")


def test_the_changed_frames_account_for_every_head_s_change_in_accuracy(shipped_table):
    """camera.changed lists frame by frame what camera.table sums: per head, the frames it lists that turn right minus
    those that turn wrong is the change in correct frames between the clean and the changed column."""
    net, image = camera.load_backbone("models/vg-l")
    frames = camera.changed(net, image, "grid", "bright")
    n = len(load_frames(data.ensure_frames("grid"), PERCEPTION_HEADS)[1])
    assert 0 < len(frames) < n
    for h in PERCEPTION_HEADS:
        moved = sum(k - c for _, _, heads in frames for head, c, k in heads if head == h)
        by = shipped_table["grid"]
        assert moved == round((by["bright"][h]["accuracy"] - by["clean"][h]["accuracy"]) * n)
    assert all(heads for _, _, heads in frames)  # a frame is listed only where some head's answer changed
