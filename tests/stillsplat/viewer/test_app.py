import numpy as np
import pytest
import torch

from splatting.gaussians import new_params, save_ply
from stillsplat.viewer.app import (
    DYNAMIC_RGB,
    Viewer,
    available_image_modes,
    compose_image,
    metric_rows,
    summary_markdown,
)
from stillsplat.viewer.browser import free_port
from stillsplat.viewer.load import ViewerConfig, camera_pose, load_viewer_scene

QUIET = ViewerConfig(verbose=False)


@pytest.fixture
def scene(synthetic_out):
    return load_viewer_scene(synthetic_out, QUIET)


@pytest.fixture
def viewer(scene):
    v = Viewer(scene, ViewerConfig(port=free_port(), verbose=False))
    yield v
    v.stop()


def test_compose_image_overlays_the_mask(scene):
    frame = scene.thumbnails["frame"][1]
    mask = scene.thumbnails["mask"][1]
    out = compose_image(scene, "frame + dynamic mask", 1)
    assert out.shape == frame.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(out[mask == 0], frame[mask == 0])
    magenta = np.asarray(DYNAMIC_RGB) * 255
    full = mask == 1
    assert full.any()
    closer = np.abs(out[full] - magenta).sum(1) < np.abs(frame[full].astype(float) - magenta).sum(1)
    assert closer.mean() > 0.9
    assert compose_image(scene, "none", 1) is None
    np.testing.assert_array_equal(compose_image(scene, "render", 2), scene.thumbnails["render"][2])


def test_available_image_modes(scene):
    assert available_image_modes(scene) == [
        "frame",
        "frame + dynamic mask",
        "frame + coarse mask",
        "render",
        "none",
    ]
    scene.thumbnails = {"render": scene.thumbnails["render"]}
    assert available_image_modes(scene) == ["render", "none"]


def test_metric_rows_flatten_and_summarise():
    rows = dict(
        metric_rows(
            {
                "time": {"recon": 1.23456, "train": 10},
                "curve": [3.0, 2.0, 1.5],
                "ok": True,
                "x": [{"a": 1}],
            }
        )
    )
    assert rows == {
        "time.recon": "1.235",
        "time.train": "10",
        "curve": "3 values, last 1.5",
        "ok": "true",
    }
    many = metric_rows({f"k{i}": i for i in range(50)}, limit=10)
    assert len(many) == 11 and many[-1] == ("...", "40 more in metrics.json")


def test_summary_names_counts_and_level_of_detail(synthetic_out):
    text = summary_markdown(
        load_viewer_scene(synthetic_out, ViewerConfig(max_splats=1000, verbose=False))
    )
    assert "**synthetic**" in text
    assert "| Gaussians in file | 3,000 |" in text and "| shown | 1,000 |" in text
    assert "| cameras | 4 (192x144) |" in text
    assert "Level of detail: showing 1,000 of 3,000 Gaussians" in text and "--max-splats" in text


def test_viewer_builds_the_scene_and_panel(viewer, scene):
    assert viewer.server.get_host() == "127.0.0.1"
    assert viewer.static_splats.visible and not viewer.dynamic_splats.visible
    assert len(viewer._frustums) == 4 and viewer.points is not None and not viewer.points.visible
    viewer.show_dynamic.value = True
    assert viewer.dynamic_splats.visible
    viewer.show_static.value = False
    assert not viewer.static_splats.visible
    viewer.show_points.value = True
    assert viewer.points.visible
    viewer.show_frustums.value = False
    assert not any(h.visible for h in viewer._frustums.values()) and not viewer._selected.visible
    viewer.show_frustums.value = True
    assert all(h.visible for h in viewer._frustums.values())


def test_frustum_images_follow_the_mode(viewer, scene):
    first = viewer._frustums[0].image.copy()
    np.testing.assert_array_equal(first, scene.thumbnails["frame"][0])
    viewer.image_mode.value = "frame + dynamic mask"
    assert not np.array_equal(viewer._frustums[0].image, first)
    viewer.image_mode.value = "none"
    assert viewer._frustums[0].image is None and not viewer.preview.visible


def test_frame_slider_selects_a_camera(viewer, scene):
    viewer.frame.value = 2
    _, C = camera_pose(scene.cameras, 2)
    np.testing.assert_allclose(viewer._selected.position, C)
    np.testing.assert_array_equal(viewer.preview.image, scene.thumbnails["frame"][2])
    viewer.go_to_camera(3)  # no client connected: only hides the frustum looked through
    assert not viewer._frustums[3].visible and viewer._frustums[2].visible
    viewer.frame.value = 1
    assert all(h.visible for h in viewer._frustums.values())


def test_initial_view_is_behind_the_first_camera(viewer, scene):
    R, C = camera_pose(scene.cameras, 0)
    cam = viewer.server.initial_camera
    assert (cam.position - C) @ R[:, 2] < 0  # behind camera 0
    assert (cam.look_at - C) @ R[:, 2] > 0  # looking where it looks
    np.testing.assert_allclose(cam.up, scene.up)


def test_max_frustums_draws_every_kth_camera(synthetic_out):
    scene = load_viewer_scene(synthetic_out, QUIET)
    with Viewer(scene, ViewerConfig(port=free_port(), max_frustums=2, verbose=False)) as v:
        assert sorted(v._frustums) == [0, 2]


def test_viewer_of_a_bare_ply_without_dynamic_gaussians(tmp_path):
    p = new_params(torch.randn(300, 3), torch.rand(300, 3), torch.full((300, 3), 0.05))
    save_ply(p, tmp_path / "g.ply")
    scene = load_viewer_scene(tmp_path / "g.ply", QUIET)
    with Viewer(scene, ViewerConfig(port=free_port(), verbose=False)) as v:
        assert v.dynamic_splats is None and v.show_dynamic.disabled
        assert v._frustums == {} and v.points is None
        assert np.linalg.norm(v.server.initial_camera.look_at - scene.center) < 1e-6


def test_quiet_viewer_prints_no_banner(tmp_path, capsys):
    p = new_params(torch.randn(50, 3), torch.rand(50, 3), torch.full((50, 3), 0.05))
    save_ply(p, tmp_path / "g.ply")
    scene = load_viewer_scene(tmp_path / "g.ply", QUIET)
    capsys.readouterr()
    with Viewer(scene, ViewerConfig(port=free_port(), verbose=False)):
        pass
    assert "viser" not in capsys.readouterr().out
    with Viewer(scene, ViewerConfig(port=free_port(), verbose=True)):
        pass
    assert "viser" in capsys.readouterr().out  # the banner, when not quiet


def test_gaussians_shown_slider_resamples(viewer, scene):
    n = len(scene.splats)
    viewer.show_dynamic.value = True
    viewer.num_shown.value = 1000
    assert viewer.shown == 1000
    counts = [len(h.centers) for h in (viewer.static_splats, viewer.dynamic_splats)]
    assert sum(counts) == 1000 and viewer.dynamic_splats.visible
    assert (
        f"showing 1,000 of {n:,} Gaussians" in viewer.info.content
        and "slider" in viewer.info.content
    )
    viewer.num_shown.value = n
    assert viewer.shown == n and "Level of detail" not in viewer.info.content
