"""Drive headless Chromium (Debian's package, through Python playwright) against a running viewer.

Used for ``apps/view.py --screenshot`` and the browser tests. Software WebGL needs ANGLE's
SwiftShader backend (``--use-angle=swiftshader``); playwright must not download its own browser,
so the system Chromium is launched by path (``$STILLSPLAT_CHROMIUM`` or ``chromium`` on PATH).
Every call is bounded by a timeout.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
CHROMIUM_FLAGS = (
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)
# hides viser's "software WebGL detected" notice in screenshots
HIDE_NOTICES_CSS = (
    ".mantine-Notifications-root, .mantine-Notification-root { display: none !important; }"
)


def find_chromium() -> str | None:
    """Path of a Chromium executable: ``$STILLSPLAT_CHROMIUM``, else the first on PATH, else
    None."""
    env = os.environ.get("STILLSPLAT_CHROMIUM")
    if env:
        return env if os.path.isfile(env) else None
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def unavailable_reason() -> str | None:
    """Why a headless browser cannot be driven here (None when it can)."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "Python playwright is not installed (pip install 'stillsplat[browser]')"
    if find_chromium() is None:
        return (
            "no Chromium found (apt-get install chromium chromium-headless-shell "
            "fonts-liberation, or set STILLSPLAT_CHROMIUM)"
        )
    return None


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def headless_page(
    url: str, *, width: int = 1280, height: int = 800, timeout_s: float = 60.0
) -> Iterator[Any]:
    """A playwright page of headless Chromium showing ``url``, its canvas present and
    "Connected"."""
    from playwright.sync_api import sync_playwright

    reason = unavailable_reason()
    if reason:
        raise RuntimeError(reason)
    ms = timeout_s * 1000.0
    with sync_playwright() as p:  # playwright gives the browser a fresh, empty profile
        browser = p.chromium.launch(
            executable_path=find_chromium(), headless=True, args=list(CHROMIUM_FLAGS), timeout=ms
        )
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.set_default_timeout(ms)
            page.goto(url, timeout=ms)
            page.wait_for_selector("canvas", timeout=ms)
            page.get_by_text("Connected", exact=True).first.wait_for(timeout=ms)
            yield page
        finally:
            browser.close()


def wait_for_client(server: Any, *, timeout_s: float = 60.0) -> Any:
    """The first client connected to a viser ``server``; TimeoutError after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        clients = server.get_clients()
        if clients:
            return next(iter(clients.values()))
        time.sleep(0.05)
    raise TimeoutError(f"no browser connected to the viewer within {timeout_s:.0f} s")


def coverage(render: np.ndarray) -> float:
    """Share of pixels a PNG render [H, W, 4] covers (alpha > 0; the background is transparent)."""
    if render.ndim != 3 or render.shape[2] != 4:
        raise ValueError(f"coverage needs an RGBA render [H, W, 4], got {render.shape}")
    return float((render[..., 3] > 0).mean())


def wait_for_render(
    client: Any,
    *,
    height: int = 240,
    width: int = 320,
    min_coverage: float = 0.05,
    timeout_s: float = 120.0,
    check: Any = None,
) -> np.ndarray:
    """Poll ``client.get_render`` (RGBA) until coverage >= ``min_coverage`` and ``check(render)``
    (when given) holds; returns that render, TimeoutError with the last coverage otherwise."""
    deadline = time.monotonic() + timeout_s
    last = None
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        try:
            last = client.get_render(height, width, transport_format="png", timeout=max(1.0, left))
        except TimeoutError:
            break
        if coverage(last) >= min_coverage and (check is None or check(last)):
            return last
        time.sleep(0.2)
    got = "no frame" if last is None else f"last coverage {coverage(last):.3f}"
    raise TimeoutError(
        f"the browser did not render the expected frame within {timeout_s:.0f} s ({got})"
    )


PANEL_WIDTH = 420  # viser's control panel on the right of the page, left out of page coverage


def page_coverage(page: Any, *, timeout_s: float = 60.0) -> tuple[float, np.ndarray]:
    """Share of the page left of the panel that is not background white, and the screenshot
    [H, W, 3] (BGR) it was measured on. Unlike ``client.get_render``, this sees what the page
    shows even while a large scene is still being sorted."""
    import cv2

    png = page.screenshot(type="png", timeout=timeout_s * 1000.0)
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    h, w = img.shape[:2]
    region = img[:, : max(1, w - PANEL_WIDTH)].copy()
    region[max(0, h - 90) :, :90] = 255  # the axes gizmo
    return float((region.min(axis=2) < 235).mean()), img


def wait_for_page_frame(
    page: Any, *, min_coverage: float = 0.02, timeout_s: float = 180.0
) -> float:
    """Wait until the page shows a drawn scene that has settled: coverage >= ``min_coverage`` and
    two screenshots 0.5 s apart nearly equal. Returns the coverage; TimeoutError otherwise."""
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        cov, img = page_coverage(page, timeout_s=timeout_s)
        if (
            cov >= min_coverage
            and last is not None
            and np.abs(img.astype(np.int16) - last).mean() < 1.0
        ):
            return cov
        last = img.astype(np.int16) if cov >= min_coverage else None
        time.sleep(0.5)
    raise TimeoutError(f"the page did not show a settled frame within {timeout_s:.0f} s")


def screenshot(
    viewer: Any,
    path: str,
    *,
    width: int = 1400,
    height: int = 800,
    min_coverage: float = 0.02,
    timeout_s: float = 180.0,
) -> dict[str, float]:
    """Open ``viewer`` in headless Chromium, wait until the drawn scene settles, save a PNG of the
    page.

    Returns wall-clock seconds from the call: ``connect_s`` (page connected) and ``frame_s``
    (settled frame covering ``min_coverage`` of the page left of the panel).
    """
    from common.atomic import atomic_path

    t0 = time.monotonic()
    with headless_page(viewer.url, width=width, height=height, timeout_s=timeout_s) as page:
        page.add_style_tag(content=HIDE_NOTICES_CSS)
        wait_for_client(viewer.server, timeout_s=timeout_s)
        connect_s = time.monotonic() - t0
        wait_for_page_frame(page, min_coverage=min_coverage, timeout_s=timeout_s)
        frame_s = time.monotonic() - t0
        with atomic_path(path) as tmp:
            page.screenshot(path=str(tmp), type="png", timeout=timeout_s * 1000.0)
    return {"connect_s": connect_s, "frame_s": frame_s}
