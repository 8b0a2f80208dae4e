"""apps/view.py: command line, and the viewer driven in headless Chromium (skipped without one)."""

import importlib.util
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from splatting.gaussians import new_params, save_ply
from stillsplat.viewer import browser
from stillsplat.viewer.app import Viewer
from stillsplat.viewer.load import ViewerConfig, camera_pose, load_viewer_scene

APP = Path(__file__).resolve().parents[2] / "apps" / "view.py"
BROWSER_MISSING = browser.unavailable_reason()
needs_browser = pytest.mark.skipif(
    BROWSER_MISSING is not None, reason=f"browser test skipped: {BROWSER_MISSING}"
)


def load_app():
    sys.path.insert(0, str(APP.parent))
    try:
        spec = importlib.util.spec_from_file_location("view_app", APP)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(APP.parent))
    return module


def test_help_explains_the_options():
    out = subprocess.run(
        [sys.executable, str(APP), "--help"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    for option in ("--host", "--port", "--max-splats", "--screenshot", "127.0.0.1", "staticness"):
        assert option in out.stdout


def test_binds_localhost_by_default():
    args = load_app().build_parser().parse_args(["out"])
    assert (args.host, args.port) == ("127.0.0.1", 8080)


def test_errors_name_the_file(tmp_path):
    app = load_app()
    with pytest.raises(SystemExit, match=r"error: .*nothing does not exist"):
        app.main([str(tmp_path / "nothing")])
    tmp_path.joinpath("empty").mkdir()
    with pytest.raises(SystemExit, match=r"error: .*empty/gaussians\.ply does not exist"):
        app.main([str(tmp_path / "empty")])
    with pytest.raises(SystemExit, match="--max-splats must be >= 1"):
        app.main([str(tmp_path), "--max-splats", "0"])


def test_frustum_images_need_the_files(tmp_path):
    save_ply(
        new_params(torch.randn(100, 3), torch.rand(100, 3), torch.full((100, 3), 0.05)),
        tmp_path / "g.ply",
    )
    args = [
        str(tmp_path / "g.ply"),
        "--port",
        str(browser.free_port()),
        "--quiet",
        "--frustum-images",
        "render",
    ]
    with pytest.raises(SystemExit, match="available: \\['none'\\]"):
        load_app().main(args)


# ---------------------------------------------------------------------------------------------
# in a real browser


def magenta_share(render: np.ndarray) -> float:
    r, g, b, a = (render[..., i].astype(int) for i in range(4))
    return float(((r > 180) & (g < 90) & (b > 180) & (a > 0)).mean())


def wait_until(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(0.05)


def frustum_pixel(viewer: Viewer, client, i: int) -> tuple[float, float]:
    """Canvas pixel of the centre of camera i's frustum image, seen by the client's camera."""
    import viser.transforms as vtf

    R_cam, C = camera_pose(viewer.scene.cameras, i)
    h = viewer._frustums[i]
    point = C + R_cam[:, 2] * (0.99 * h.compute_canonical_frustum_size()[2] * h.scale)
    cam = client.camera
    p = vtf.SO3(cam.wxyz).as_matrix().T @ (point - cam.position)  # OpenCV axes
    f = 0.5 * cam.image_height / np.tan(0.5 * cam.fov)
    return 0.5 * cam.image_width + f * p[0] / p[2], 0.5 * cam.image_height + f * p[1] / p[2]


@pytest.mark.browser
@needs_browser
def test_viewer_in_headless_chromium(browser_out):
    scene = load_viewer_scene(browser_out, ViewerConfig(verbose=False))
    with (
        Viewer(scene, ViewerConfig(port=browser.free_port(), verbose=False)) as viewer,
        browser.headless_page(viewer.url, width=1000, height=700, timeout_s=90) as page,
    ):
        client = browser.wait_for_client(viewer.server, timeout_s=60)

        # the splats alone (frustums switched off in the page) cover a sensible share of the frame
        page.get_by_label("Camera frustums").uncheck()
        wait_until(lambda: not viewer.show_frustums.value, 30, "the frustum checkbox")
        static = browser.wait_for_render(client, min_coverage=0.15, timeout_s=120)
        assert 0.15 <= browser.coverage(static) <= 0.99
        covered = static[static[..., 3] > 0][:, :3].astype(float)
        assert covered.std(axis=0).mean() > 15  # textured scene, not a flat fill
        assert magenta_share(static) < 0.002

        # the dynamic toggle adds the figure in magenta
        page.get_by_label("Dynamic Gaussians").check()
        wait_until(lambda: viewer.show_dynamic.value, 30, "the dynamic checkbox")
        # (wait for a frame that has both: the first frame with magenta can be a partial one)
        full = browser.coverage(static) - 0.01
        both = browser.wait_for_render(
            client,
            check=lambda r: magenta_share(r) > 0.005 and browser.coverage(r) >= full,
            timeout_s=60,
        )
        assert magenta_share(both) > 0.005  # the figure covers about 1.5% of this view
        assert browser.coverage(both) >= full

        # clicking a frustum moves the view into that camera and selects its frame
        page.get_by_label("Camera frustums").check()
        wait_until(lambda: viewer.show_frustums.value, 30, "the frustum checkbox")
        viewer.frame.value = 2
        browser.wait_for_render(client, timeout_s=60)  # let the page draw the frustums
        x, y = frustum_pixel(viewer, client, 0)
        page.mouse.click(x, y)
        _, C0 = camera_pose(scene.cameras, 0)
        wait_until(
            lambda: np.linalg.norm(client.camera.position - C0) < 1e-3 * scene.radius,
            30,
            "the camera move",
        )
        assert viewer.frame.value == 0


@pytest.mark.browser
@needs_browser
def test_screenshot_command(browser_out, tmp_path):
    import cv2

    png = tmp_path / "viewer.png"
    args = [
        str(browser_out),
        "--screenshot",
        str(png),
        "--size",
        "900x560",
        "--show-dynamic",
        "--quiet",
    ]
    assert load_app().main([*args, "--timeout", "120"]) == 0
    img = cv2.imread(str(png))
    assert img is not None and img.shape == (560, 900, 3)
    b, g, r = (img[..., i].astype(int) for i in range(3))
    assert ((r > 180) & (g < 90) & (b > 180)).mean() > 0.005  # the dynamic figure in magenta
    assert (img.min(axis=2) < 200).mean() > 0.2  # not a blank page
