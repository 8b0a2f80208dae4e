import numpy as np
import pytest

from recon.colmap_io import quat_wxyz_to_rotmat, read_colmap, rotmat_to_quat_wxyz, write_colmap_text
from recon.types import Cameras, SparsePoints


def _random_rotation(rng):
    q = rng.normal(size=4)
    return quat_wxyz_to_rotmat(q / np.linalg.norm(q))


def test_quaternion_round_trip_including_near_180_degrees():
    rng = np.random.default_rng(0)
    Rs = [_random_rotation(rng) for _ in range(50)]
    Rs.append(np.diag([1.0, -1.0, -1.0]))  # 180 degrees about x: trace = -1
    Rs.append(np.diag([-1.0, -1.0, 1.0]))
    for R in Rs:
        q = rotmat_to_quat_wxyz(R)
        assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        assert np.allclose(quat_wxyz_to_rotmat(q), R, atol=1e-12)


def _scene(rng, n=4, p=30, shared=True):
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    Ks = np.stack([K if shared or i % 2 == 0 else K * [[1.1], [1.2], [1]] for i in range(n)])
    T = np.stack([np.eye(4)] * n)
    for i in range(n):
        T[i, :3, :3] = _random_rotation(rng)
        T[i, :3, 3] = rng.normal(size=3)
    xyz = rng.normal(size=(p, 3))
    obs_f, obs_p, obs_xy = [], [], []
    for j in range(p):
        for f in rng.choice(n, size=rng.integers(2, n + 1), replace=False):
            obs_f.append(f)
            obs_p.append(j)
            obs_xy.append(rng.uniform(0, 320, 2))
    pts = SparsePoints(
        xyz,
        rng.integers(0, 256, (p, 3)),
        rng.uniform(0, 1, p),
        np.array(obs_f),
        np.array(obs_p),
        np.array(obs_xy),
    )
    cams = Cameras(Ks, T, 320, 240, [f"{i:05d}.jpg" for i in range(n)], {})
    return cams, pts


@pytest.mark.parametrize("shared", [True, False])
def test_text_round_trip_through_pycolmap(tmp_path, shared):
    rng = np.random.default_rng(1)
    cams, pts = _scene(rng, shared=shared)
    write_colmap_text(tmp_path / "sparse/0", cams, pts)
    assert sorted(p.name for p in (tmp_path / "sparse/0").iterdir()) == [
        "cameras.txt",
        "images.txt",
        "points3D.txt",
    ]
    n_cam_lines = sum(
        1
        for line in (tmp_path / "sparse/0/cameras.txt").read_text().splitlines()
        if not line.startswith("#")
    )
    assert n_cam_lines == (1 if shared else 2)
    cams2, pts2 = read_colmap(tmp_path / "sparse/0")
    assert cams2.names == cams.names and (cams2.width, cams2.height) == (320, 240)
    assert np.allclose(cams2.K, cams.K) and np.allclose(
        cams2.T_cam_world, cams.T_cam_world, atol=1e-9
    )
    assert np.allclose(pts2.xyz, pts.xyz) and np.array_equal(pts2.rgb, pts.rgb)
    assert np.allclose(pts2.error, pts.error, atol=1e-6)
    # the same set of observations (frame, point, xy), whatever the order
    a = sorted(zip(pts.obs_frame, pts.obs_point, map(tuple, np.round(pts.obs_xy, 3))))
    b = sorted(zip(pts2.obs_frame, pts2.obs_point, map(tuple, np.round(pts2.obs_xy, 3))))
    assert a == b
    assert "distortion" not in cams2.info


def test_points_without_observations_and_binary_model(tmp_path):
    import pycolmap

    rng = np.random.default_rng(2)
    cams, pts = _scene(rng)
    cloud = SparsePoints(pts.xyz, pts.rgb, pts.error)
    write_colmap_text(tmp_path / "t", cams, cloud)
    cams2, pts2 = read_colmap(tmp_path / "t")
    assert len(pts2) == len(cloud) and len(pts2.obs_frame) == 0
    # a binary model (as COLMAP writes it) reads the same
    rec = pycolmap.Reconstruction(str(tmp_path / "t"))
    (tmp_path / "b").mkdir()
    rec.write_binary(str(tmp_path / "b"))
    cams3, _ = read_colmap(tmp_path / "b")
    assert np.allclose(cams3.T_cam_world, cams.T_cam_world, atol=1e-9)


def test_distortion_recorded_and_errors(tmp_path):
    d = tmp_path / "m"
    d.mkdir()
    (d / "cameras.txt").write_text("1 SIMPLE_RADIAL 100 80 90 50 40 0.1\n")
    (d / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n2 1 0 0 0 1 0 0 1 b.png\n\n")
    (d / "points3D.txt").write_text("")
    cams, pts = read_colmap(d)
    assert cams.names == ["a.png", "b.png"] and len(pts) == 0
    assert cams.info["distortion"]["1"]["model"] == "SIMPLE_RADIAL"
    assert cams.K[0, 0, 0] == 90 and cams.T_cam_world[1, 0, 3] == 1
    with pytest.raises(FileNotFoundError, match="holds no COLMAP model"):
        read_colmap(tmp_path)
    bad = Cameras(np.eye(3)[None].repeat(1, 0), np.eye(4)[None], 10, 10, ["a b.png"])
    with pytest.raises(ValueError, match="whitespace"):
        write_colmap_text(tmp_path / "x", bad)
