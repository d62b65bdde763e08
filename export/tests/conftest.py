import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
torch.set_num_threads(1)


def runtime_available():
    from export import data
    return data.runtime_bin().exists()


@pytest.fixture(scope="session")
def episodes():
    from export import data
    if not (data.ROOT / "build" / "data" / "l.episodes.json").exists() and not runtime_available():
        pytest.skip("no build/data and no ./target/release/runtime (cargo build --release first)")
    return data.load_episodes()
