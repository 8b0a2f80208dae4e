import json
import math

import numpy as np
import pytest
import torch

from recon.types import Cameras
from splatting.gaussians import covariances, load_ply, new_params, save_ply
from stillsplat.viewer.load import (
    STD_RANGE,
    ViewerConfig,
    ViewerInputError,
    display_scale_for,
    load_viewer_scene,
    read_points3d_txt,
    scene_extent,
    splats_from_params,
    up_from_cameras,
)
from stillsplat.viewer.synthetic import look_at_cameras

QUIET = ViewerConfig(verbose=False)


def test_load_synthetic_out_reads_every_part(synthetic_out):
    scene = load_viewer_scene(synthetic_out, QUIET)
    assert scene.name == "synthetic"  # from metrics.json
    s = scene.splats
    assert len(s) == s.num_in_file == 3000 and not s.subsampled
    assert s.has_staticness and s.num_dynamic_in_file == int(s.dynamic.sum()) == 375
    assert s.centers.shape == (3000, 3) and s.covariances.shape == (3000, 3, 3)
    assert s.rgbs.shape == (3000, 3) and s.opacities.shape == (3000, 1)
    assert len(scene.cameras) == 4
    assert set(scene.thumbnails) == {"frame", "render", "mask", "mask_coarse"}
    frame = scene.thumbnails["frame"][0]
    mask = scene.thumbnails["mask"][0]
    assert frame.dtype == np.uint8 and frame.shape == (
        144,
        192,
        3,
    )  # thumb width 256 > 192: full size
    assert mask.dtype == np.float32 and mask.shape == (144, 192) and 0 < mask.mean() < 0.5
    assert (
        scene.points.shape == (scene.num_points_in_file, 3) and scene.point_colors.dtype == np.uint8
    )
    assert scene.metrics["frames"] == 4
    assert scene.display_scale == 1.0 and scene.notes == []
    # the synthetic cameras have OpenCV axes with world y down: up is close to -y
    assert scene.up @ np.array([0.0, -1.0, 0.0]) > 0.95


def test_thumbnails_are_downscaled_to_thumb_width(synthetic_out):
    scene = load_viewer_scene(synthetic_out, ViewerConfig(thumb_width=96, verbose=False))
    assert scene.thumbnails["frame"][1].shape == (72, 96, 3)
    assert scene.thumbnails["mask_coarse"][1].shape == (72, 96)


def test_splats_activate_like_the_gaussian_module():
    g = torch.Generator().manual_seed(0)
    p = new_params(
        torch.randn(50, 3, generator=g),
        torch.rand(50, 3, generator=g),
        torch.rand(50, 3, generator=g) + 0.1,
    )
    p["quats"] = torch.randn(50, 4, generator=g)
    p["opacities"] = torch.randn(50, generator=g)
    p["staticness"] = torch.linspace(-3, 3, 50)
    s = splats_from_params(p, max_splats=100)
    keep = torch.sigmoid(p["opacities"]) >= 1 / 255
    assert len(s) == int(keep.sum())
    expected = covariances(p["quats"][keep], torch.exp(p["scales"][keep]))
    np.testing.assert_allclose(s.covariances, expected.numpy(), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(
        s.rgbs, (0.5 + 0.28209479 * p["sh0"][keep, 0]).clamp(0, 1).numpy(), atol=1e-6
    )
    np.testing.assert_allclose(
        s.opacities[:, 0], torch.sigmoid(p["opacities"][keep]).numpy(), atol=1e-6
    )
    np.testing.assert_array_equal(s.dynamic, (torch.sigmoid(p["staticness"][keep]) < 0.5).numpy())


def test_invalid_and_transparent_gaussians_are_dropped():
    p = new_params(torch.zeros(6, 3), torch.full((6, 3), 0.5), torch.full((6, 3), 0.1), opacity=0.5)
    p["means"][0, 1] = float("nan")
    p["scales"][1, 0] = float("inf")
    p["quats"][2] = 0.0
    p["opacities"][3] = -20.0  # sigmoid ~ 2e-9
    s = splats_from_params(p, max_splats=10)
    assert (len(s), s.num_invalid, s.num_transparent) == (2, 3, 1)
    assert np.isfinite(s.covariances).all()


def test_level_of_detail_cap_subsamples_and_is_seeded():
    p = new_params(torch.randn(1000, 3), torch.rand(1000, 3), torch.full((1000, 3), 0.05))
    a = splats_from_params(p, max_splats=100, seed=3)
    b = splats_from_params(p, max_splats=100, seed=3)
    assert len(a) == 100 and a.subsampled and a.num_in_file == 1000
    np.testing.assert_array_equal(a.centers, b.centers)
    assert not splats_from_params(p, max_splats=1000).subsampled
    with pytest.raises(ViewerInputError, match="max_splats"):
        splats_from_params(p, max_splats=0)


def test_tiny_scene_is_scaled_and_sizes_fit_float16(tmp_path):
    # a scene 1e-3 units across with Gaussians of 1e-9: float16 variances underflow even when scaled
    # up
    p = new_params(torch.randn(500, 3) * 1e-3, torch.rand(500, 3), torch.full((500, 3), 1e-9))
    save_ply(p, tmp_path / "tiny.ply")
    scene = load_viewer_scene(tmp_path / "tiny.ply", QUIET)
    assert scene.display_scale == 1e4
    assert 1.0 <= scene.radius <= 100.0
    assert scene.splats.num_clamped == 500
    var = np.linalg.eigvalsh(scene.splats.covariances.astype(np.float64))
    assert var.min() >= 0.99 * STD_RANGE[0] ** 2
    assert np.all(np.float16(scene.splats.covariances[:, 0, 0]) > 0)
    assert any("shown at 10000x" in n for n in scene.notes)


def test_display_scale_and_extent():
    assert display_scale_for(5.0) == 1.0
    assert display_scale_for(0.01) == 1000.0
    assert display_scale_for(5000.0) == 0.001
    pts = np.random.default_rng(0).normal(size=(2000, 3)) + [10.0, 0.0, 0.0]
    center, radius = scene_extent(pts)
    assert np.allclose(center, [10, 0, 0], atol=0.1) and 2.0 < radius < 3.0
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        scene_extent(pts[:, :2])


def test_up_from_cameras():
    cams = look_at_cameras(2, 64, 48)
    assert up_from_cameras(cams) @ np.array([0.0, -1.0, 0.0]) > 0.95
    T = cams.T_cam_world.copy()
    T[1, :3, :] = np.diag([-1.0, -1.0, 1.0]) @ T[1, :3, :]  # camera 1 rolled upside down
    assert up_from_cameras(Cameras(cams.K, T, 64, 48)) is None  # the two cameras' ups cancel


def test_bare_ply_with_and_without_staticness(tmp_path):
    from plyfile import PlyData, PlyElement

    p = new_params(
        torch.randn(200, 3), torch.rand(200, 3), torch.full((200, 3), 0.05), staticness=0.1
    )
    save_ply(p, tmp_path / "with.ply")
    scene = load_viewer_scene(tmp_path / "with.ply", QUIET)
    assert scene.name == "with" and scene.cameras is None and scene.points is None
    assert scene.splats.has_staticness and scene.splats.dynamic.all()
    assert np.allclose(scene.up, [0, -1, 0])

    v = PlyData.read(str(tmp_path / "with.ply"))["vertex"]
    names = [n for n in v.data.dtype.names if n != "staticness"]
    stripped = np.empty(len(v.data), dtype=[(n, "f4") for n in names])
    for n in names:
        stripped[n] = v.data[n]
    PlyData([PlyElement.describe(stripped, "vertex")]).write(str(tmp_path / "without.ply"))
    scene = load_viewer_scene(tmp_path / "without.ply", QUIET)
    assert not scene.splats.has_staticness and not scene.splats.dynamic.any()
    assert any("no staticness" in n for n in scene.notes)


def test_optional_parts_may_be_absent(out_copy):
    import shutil

    for name in ("frames", "masks", "colmap"):
        shutil.rmtree(out_copy / name)
    (out_copy / "metrics.json").unlink()
    scene = load_viewer_scene(out_copy, QUIET)
    assert set(scene.thumbnails) == {"render", "mask_coarse"}
    assert scene.points is None and scene.metrics is None and scene.name == "out"
    assert any("points3D" in n for n in scene.notes)

    (out_copy / "cameras.json").unlink()
    scene = load_viewer_scene(out_copy, QUIET)
    assert scene.cameras is None and scene.thumbnails == {}
    assert any("renders/ is not shown" in n for n in scene.notes)


def test_scene_name_is_the_last_part_of_the_recorded_scene(out_copy):
    (out_copy / "metrics.json").write_text(
        json.dumps({"scene": "data/JPEGImages/480p/dog/", "frames": 4})
    )
    assert load_viewer_scene(out_copy, QUIET).name == "dog"


def test_partial_frames_are_matched_by_index(out_copy):
    (out_copy / "masks" / "00002.png").unlink()
    scene = load_viewer_scene(out_copy, QUIET)
    masks = scene.thumbnails["mask"]
    assert masks[2] is None and all(m is not None for i, m in enumerate(masks) if i != 2)
    assert any("masks/ has 3 of 4 frames" in n for n in scene.notes)
    (out_copy / "renders" / "00000.png").rename(out_copy / "renders" / "00009.png")
    scene = load_viewer_scene(out_copy, QUIET)
    assert scene.thumbnails["render"][0] is None
    assert any("renders/ has 1 images beyond the 4 cameras" in n for n in scene.notes)


@pytest.mark.parametrize(
    "setup, match",
    [
        (lambda out: (out / "gaussians.ply").unlink(), r"gaussians\.ply does not exist"),
        (
            lambda out: (out / "gaussians.ply").write_bytes(b"not a ply"),
            r"gaussians\.ply is not a readable PLY",
        ),
        (lambda out: (out / "cameras.json").write_text("{"), r"cameras\.json is not valid JSON"),
        (
            lambda out: (out / "cameras.json").write_text('{"frames": 3}'),
            r"cameras\.json is not a valid cameras\.json",
        ),
        (
            lambda out: (out / "metrics.json").write_text("[1, 2]"),
            r"metrics\.json must hold a JSON object",
        ),
        (lambda out: (out / "metrics.json").write_text("{,}"), r"metrics\.json is not valid JSON"),
        (
            lambda out: (out / "masks" / "00001.png").write_bytes(b"\x89PNG broken"),
            r"00001\.png is not a readable image",
        ),
        (
            lambda out: (out / "colmap" / "sparse" / "0" / "points3D.txt").write_text(
                "1 0.5 x 2 3 4 5 0.1\n"
            ),
            r"points3D\.txt:1 is not a COLMAP points3D line",
        ),
    ],
)
def test_malformed_out_names_the_file(out_copy, setup, match):
    setup(out_copy)
    with pytest.raises(ViewerInputError, match=match):
        load_viewer_scene(out_copy, QUIET)


def test_a_damaged_model_of_an_output_folder_says_to_rerun_its_splat_stage(out_copy):
    ply = out_copy / "gaussians.ply"
    ply.write_bytes(ply.read_bytes()[: ply.stat().st_size // 2])  # a write cut off half way
    with pytest.raises(ViewerInputError, match="run the reconstruction again into it") as e:
        load_viewer_scene(out_copy, QUIET)
    assert f"--out {out_copy}" in str(e.value) and "splat stage" in str(e.value)


def test_empty_ply_is_an_error(tmp_path):
    save_ply(
        new_params(torch.zeros(0, 3), torch.zeros(0, 3), torch.ones(0, 3)), tmp_path / "empty.ply"
    )
    with pytest.raises(ViewerInputError, match=r"empty\.ply holds no Gaussians"):
        load_viewer_scene(tmp_path / "empty.ply", QUIET)


def test_bad_paths(tmp_path):
    with pytest.raises(ViewerInputError, match="does not exist"):
        load_viewer_scene(tmp_path / "nothing", QUIET)
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(ViewerInputError, match="neither an output folder nor a .ply"):
        load_viewer_scene(tmp_path / "notes.txt", QUIET)


def test_reads_only_inside_out(out_copy, tmp_path):
    outside = tmp_path / "elsewhere.png"
    (out_copy / "masks" / "00000.png").rename(outside)
    (out_copy / "masks" / "00000.png").symlink_to(outside)
    with pytest.raises(ViewerInputError, match="outside"):
        load_viewer_scene(out_copy, QUIET)


def test_read_points3d_txt(tmp_path):
    f = tmp_path / "points3D.txt"
    f.write_text("# comment\n\n7 1.0 2.0 3.0 255 0 10 0.5 1 2 3 4\n8 -1 -2 -3 1 2 3 0.1 1 1\n")
    xyz, rgb = read_points3d_txt(f)
    np.testing.assert_array_equal(xyz, [[1, 2, 3], [-1, -2, -3]])
    np.testing.assert_array_equal(rgb, [[255, 0, 10], [1, 2, 3]])
    f.write_text("7 1.0 2.0 3.0 255 0\n")
    with pytest.raises(ViewerInputError, match=":1 "):
        read_points3d_txt(f)


def test_synthetic_out_layout(synthetic_out):
    for rel in (
        "gaussians.ply",
        "cameras.json",
        "colmap/sparse/0/points3D.txt",
        "depth.npz",
        "config.yaml",
    ):
        assert (synthetic_out / rel).is_file(), rel
    for folder in ("frames", "masks", "masks_coarse", "renders"):
        assert len(list((synthetic_out / folder).iterdir())) == 4, folder
    params = load_ply(synthetic_out / "gaussians.ply")
    metrics = json.loads((synthetic_out / "metrics.json").read_text())
    assert int((torch.sigmoid(params["staticness"]) < 0.5).sum()) == metrics["dynamic_gaussians"]
    cams = Cameras.load(synthetic_out / "cameras.json")
    fov = 2 * math.atan(cams.height / (2 * cams.K[0, 1, 1]))
    assert 0.3 < fov < 1.5
