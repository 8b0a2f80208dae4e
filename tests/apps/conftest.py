import pytest

from stillsplat.viewer.synthetic import write_synthetic_out


@pytest.fixture(scope="session")
def browser_out(tmp_path_factory):
    """A synthetic OUT folder for the browser tests (12k Gaussians, 5 cameras); read-only."""
    return write_synthetic_out(
        tmp_path_factory.mktemp("view") / "out", n_gaussians=12_000, n_cameras=5
    )
