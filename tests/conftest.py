"""Shared test setup: CPU, one intra-op thread (deterministic and fast for small tensors)."""

import os
from pathlib import Path

import pytest
import torch

torch.set_num_threads(int(os.environ.get("STILLSPLAT_TEST_THREADS", "1")))

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def davis_root() -> Path:
    """The DAVIS-2016 development data ($DAVIS_ROOT or ../shared/data/davis2016); skips if absent."""
    root = Path(os.environ.get("DAVIS_ROOT", REPO.parent / "shared" / "data" / "davis2016"))
    if not (root / "JPEGImages").is_dir():
        pytest.skip(f"DAVIS data not found at {root} (set DAVIS_ROOT)")
    return root
