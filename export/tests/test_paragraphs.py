"""Paragraphs (issue 11): the Python splitter against its rules, against the runtime's splitter on every SAIL
paragraph and against SAIL's segmentation; the reference paragraph run against `runtime eval --paragraphs`,
paragraph by paragraph."""
import json
import subprocess

import pytest

from export import data
from export.agent import Agent
from export import paragraphs as P


def test_splitter_rules():
    assert P.split_sentences("Turn left. . Go forward!Stop?") == ["Turn left", "Go forward", "Stop"]
    assert P.split_sentences(" .. ,; . ") == []
    assert P.split_sentences("Turn left. This is Position 4. Walk on.") == ["Turn left", "Walk on"]
    for label in ["This is Position 4", "this is 7", "that is pos 1", "this is p-2", "THIS IS POSTION two"]:
        assert P.is_position_label(label), label
    for s in ["this is the sofa", "this is position", "position 4", "go to 4", "this is position 4 again"]:
        assert not P.is_position_label(s), s


@pytest.fixture(scope="module")
def paragraphs():
    if not data.runtime_bin().exists():
        pytest.skip("no ./target/release/runtime (cargo build --release first)")
    return P.load_paragraphs()


def test_python_and_runtime_split_every_paragraph_alike_and_as_sail_did(paragraphs):
    n = 0
    for m, ps in paragraphs.items():
        for p in ps:
            assert P.split_sentences(p["text"]) == p["split"], (m, p["id"])
            n += 1
    assert n == 706
    exact, compared = P.splitter_share(paragraphs)
    assert compared == n - sum(p["gold_gaps"] for ps in paragraphs.values() for p in ps)
    assert 100 * exact / compared > 95, (exact, compared)


@pytest.mark.parametrize("name,limit", [("lo-grid", 15), ("vg-l", 6)])
def test_runtime_equals_reference_paragraph_by_paragraph(paragraphs, tmp_path, name, limit):
    from export.fixtures import feature_table, load_reference
    out = tmp_path / "p.json"
    subprocess.run([str(data.runtime_bin()), "eval", "--paragraphs", "--model", f"models/{name}", "--limit", str(limit),
                    "--json", str(out)], check=True, cwd=data.ROOT, capture_output=True)
    reports = json.loads(out.read_text())
    ck, model, vocab, backbone = load_reference(data.ROOT / "models" / name)
    worlds = data.load_worlds()
    feats = feature_table(backbone, ck["image"], worlds) if ck["kind"] == "vg" else None
    agent = Agent(model, vocab, worlds, feats)
    heldout = reports[0]["heldout"]
    test = P.halves(paragraphs[heldout])["test"][:limit]
    assert [r["segmentation"] for r in reports] == P.SEGMENTATIONS
    sentences_run = 0
    for r in reports:
        assert [e["id"] for e in r["paragraphs"]] == [p["id"] for p in test]
        for p, e in zip(test, r["paragraphs"]):
            sents = P.sentences_of(p, r["segmentation"])
            assert e["sentences"] == sents
            acts, pose, end, _ = P.run_paragraph(agent, heldout, p["start_pose"], sents, r["beam"])
            assert [[data.ACTIONS[a] for a in s] for s in acts] == e["actions"], (r["segmentation"], p["id"])
            assert list(pose) == [e["final_pose"]["x"], e["final_pose"]["y"], e["final_pose"]["heading"]]
            assert end == e["end"]
            sentences_run += len(acts)
    assert sentences_run > 2 * limit  # paragraphs of several sentences were compared
