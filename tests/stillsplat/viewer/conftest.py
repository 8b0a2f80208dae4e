import shutil

import pytest

from stillsplat.viewer.synthetic import write_synthetic_out


@pytest.fixture(scope="session")
def synthetic_out(tmp_path_factory):
    """A small synthetic OUT folder (3k Gaussians, 4 cameras with frames, masks, renders);
    read-only."""
    return write_synthetic_out(
        tmp_path_factory.mktemp("viewer") / "out", n_gaussians=3000, n_cameras=4
    )


@pytest.fixture
def out_copy(synthetic_out, tmp_path):
    """A copy of the synthetic OUT folder that a test may change."""
    return shutil.copytree(synthetic_out, tmp_path / "out")
