"""Shared test setup: one intra-op thread (deterministic and fast for small tensors), the DAVIS
data when it is there, and the devices to test tensor code on.

Tests that take the ``device`` fixture run once per device: the CPU always, CUDA wherever it is
available. ``--device cpu`` (or ``cuda``, or ``all``, the default) picks them, as in kornia.
"""

import os
from pathlib import Path

import pytest
import torch

torch.set_num_threads(int(os.environ.get("STILLSPLAT_TEST_THREADS", "1")))

REPO = Path(__file__).resolve().parents[1]


def pytest_addoption(parser):
    parser.addoption(
        "--device",
        default="all",
        choices=("all", "cpu", "cuda"),
        help="devices for the tests that take the device fixture (all = CPU, and CUDA if present)",
    )


def pytest_generate_tests(metafunc):
    if "device" in metafunc.fixturenames:
        wanted = metafunc.config.getoption("--device")
        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
        if wanted != "all":
            devices = [wanted]
        metafunc.parametrize("device", [torch.device(d) for d in devices], ids=devices)


@pytest.fixture(autouse=True)
def _skip_cuda_without_cuda(request):
    device = (
        request.node.callspec.params.get("device") if hasattr(request.node, "callspec") else None
    )
    if device is not None and device.type == "cuda" and not torch.cuda.is_available():
        pytest.skip("--device cuda: CUDA is not available")


@pytest.fixture(scope="session")
def davis_root() -> Path:
    """The DAVIS-2016 development data ($DAVIS_ROOT or ../shared/data/davis2016); skips if
    absent."""
    root = Path(os.environ.get("DAVIS_ROOT", REPO.parent / "shared" / "data" / "davis2016"))
    if not (root / "JPEGImages").is_dir():
        pytest.skip(f"DAVIS data not found at {root} (set DAVIS_ROOT)")
    return root
