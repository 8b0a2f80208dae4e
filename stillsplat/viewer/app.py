"""The viser scene and control panel for a loaded ``ViewerScene``.

Scene tree: ``/splats/static`` (the static Gaussians), ``/splats/dynamic`` (the Gaussians judged
dynamic, in ``DYNAMIC_RGB``, hidden until the panel's toggle shows them), ``/sfm_points``,
``/cameras/NNNNN`` (frustums with the frame images; click one to look through it) and
``/selected_camera`` (the frame chosen with the slider, highlighted).
"""

from __future__ import annotations

import contextlib
import io
import math
import threading
from typing import Any

import numpy as np

from stillsplat.viewer.load import (
    DYNAMIC_BELOW,
    ViewerConfig,
    ViewerScene,
    camera_pose,
    look_distance,
    vertical_fov,
)

DYNAMIC_RGB = (1.0, 0.0, 1.0)  # magenta: dynamic Gaussians and mask overlays
SELECTED_RGB = (255, 140, 0)
FRUSTUM_RGB = (40, 40, 40)
MASK_ALPHA = 0.6
INITIAL_PULL_BACK = 0.6  # the first view sits this share of the look distance behind camera 0

# frustum image modes -> the thumbnails each needs
IMAGE_MODES = {
    "frame": ("frame",),
    "frame + dynamic mask": ("frame", "mask"),
    "frame + coarse mask": ("frame", "mask_coarse"),
    "render": ("render",),
    "none": (),
}


def available_image_modes(scene: ViewerScene) -> list[str]:
    """The frustum image modes the scene has thumbnails for (always ends with "none")."""
    return [m for m, kinds in IMAGE_MODES.items() if all(k in scene.thumbnails for k in kinds)]


def compose_image(scene: ViewerScene, mode: str, i: int) -> np.ndarray | None:
    """Thumbnail [h, w, 3] uint8 of camera ``i`` in ``mode`` (mask overlaid in magenta), or None."""
    kinds = IMAGE_MODES[mode]
    if not kinds:
        return None
    base = scene.thumbnails[kinds[0]][i]
    if base is None or len(kinds) == 1:
        return base
    mask = scene.thumbnails[kinds[1]][i]
    if mask is None:
        return base
    a = (MASK_ALPHA * mask)[..., None]  # [h, w, 1]
    out = base.astype(np.float32) * (1 - a) + a * 255.0 * np.asarray(DYNAMIC_RGB, np.float32)
    return out.round().astype(np.uint8)


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        return f"{v:.4g}"
    s = str(v)
    return s if len(s) <= 60 else s[:57] + "..."


def metric_rows(metrics: dict[str, Any], *, limit: int = 40) -> list[tuple[str, str]]:
    """(dotted key, formatted value) rows of the scalars in ``metrics``; numeric lists are
    summarised."""
    rows: list[tuple[str, str]] = []

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        elif isinstance(value, (list, tuple)):
            nums = [v for v in value if isinstance(v, (int, float)) and not isinstance(v, bool)]
            if value and len(nums) == len(value):
                rows.append((prefix, f"{len(value)} values, last {_fmt(value[-1])}"))
        elif value is None or isinstance(value, (int, float, str)):
            rows.append((prefix, _fmt(value) if value is not None else "-"))

    walk("", metrics)
    if len(rows) > limit:
        rows = rows[:limit] + [("...", f"{len(rows) - limit} more in metrics.json")]
    return rows


def _esc(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def summary_markdown(scene: ViewerScene, shown: int | None = None) -> str:
    """The panel text: scene name, counts, level-of-detail note and what is absent or adjusted.

    ``shown``: Gaussians drawn now (the panel's slider may show fewer than were loaded).
    """
    s = scene.splats
    shown = len(s) if shown is None else shown
    rows = [("Gaussians in file", f"{s.num_in_file:,}")]
    if s.has_staticness:
        rows.append(("judged dynamic", f"{s.num_dynamic_in_file:,} (staticness < {DYNAMIC_BELOW})"))
    rows.append(("shown", f"{shown:,}"))
    if scene.cameras is not None:
        rows.append(
            ("cameras", f"{len(scene.cameras):,} ({scene.cameras.width}x{scene.cameras.height})")
        )
    for kind, label in (("frame", "frames"), ("mask", "masks"), ("render", "renders")):
        if kind in scene.thumbnails:
            rows.append((label, f"{sum(t is not None for t in scene.thumbnails[kind]):,}"))
    if scene.points is not None:
        rows.append(("SfM points", f"{scene.num_points_in_file:,}"))
    lines = [f"**{_esc(scene.name)}**", "", "| | |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in rows]
    notes = []
    drawable = s.num_in_file - s.num_invalid - s.num_transparent
    if shown < drawable:
        more = (
            "raise --max-splats to show more" if shown == len(s) else "the slider above shows more"
        )
        notes.append(
            f"Level of detail: showing {shown:,} of {drawable:,} Gaussians "
            f"(random subsample); {more}."
        )
    if s.num_invalid:
        notes.append(f"{s.num_invalid:,} Gaussians with non-finite values are not shown.")
    if s.num_transparent:
        notes.append(f"{s.num_transparent:,} Gaussians with opacity < 1/255 are not shown.")
    if s.num_clamped:
        notes.append(
            f"{s.num_clamped:,} Gaussians had their size clamped to what the viewer can draw."
        )
    notes += [n[0].upper() + n[1:] + ("" if n.endswith(".") else ".") for n in scene.notes]
    if notes:
        lines += [""] + [f"- {_esc(n)}" for n in notes]
    return "\n".join(lines)


def metrics_markdown(metrics: dict[str, Any]) -> str:
    """A two-column table of the figures in metrics.json."""
    lines = ["| | |", "|---|---|"]
    lines += [f"| {_esc(k)} | {_esc(v)} |" for k, v in metric_rows(metrics)]
    return "\n".join(lines)


def _wxyz(R: np.ndarray) -> np.ndarray:
    import viser.transforms as vtf

    return vtf.SO3.from_matrix(R).wxyz


class Viewer:
    """A running viser server showing ``scene``; ``stop()`` shuts it down.

    The panel's controls are attributes (``show_dynamic``, ``show_static``, ``num_shown``,
    ``show_points``, ``show_frustums``, ``image_mode``, ``frame``, ``follow``) so scripts can drive
    them too.
    """

    def __init__(self, scene: ViewerScene, config: ViewerConfig | None = None) -> None:
        import viser

        self.scene = scene
        self.config = config or ViewerConfig()
        with self._quiet():
            self.server = viser.ViserServer(
                host=self.config.host, port=self.config.port, verbose=self.config.verbose
            )
        self._lock = threading.Lock()
        self._order = np.random.default_rng(self.config.seed).permutation(len(scene.splats))
        self.static_splats: Any = None
        self.dynamic_splats: Any = None
        self._frustums: dict[int, Any] = {}
        self._selected: Any = None
        self._selected_index = 0
        self._through: int | None = None  # camera the view looks through: its frustum is hidden
        try:
            self.server.scene.set_up_direction(tuple(float(v) for v in scene.up))
            self._add_points()
            self._build_gui()
            self._add_cameras()
            self._set_initial_camera()
        except BaseException:
            self.stop()
            raise

    def _quiet(self) -> contextlib.AbstractContextManager:
        """viser prints its banner and stop message whatever ``verbose`` says: swallow them when
        quiet."""
        return (
            contextlib.nullcontext()
            if self.config.verbose
            else contextlib.redirect_stdout(io.StringIO())
        )

    # -- scene ---------------------------------------------------------------------------------

    def _add_splats(self, shown: int) -> None:
        """(Re)create the splat nodes from the first ``shown`` Gaussians of a fixed random order."""
        s = self.scene.splats
        for handle in (self.static_splats, self.dynamic_splats):
            if handle is not None:
                handle.remove()
        self.static_splats = self.dynamic_splats = None
        self.shown = shown
        keep = np.zeros(len(s), bool)
        keep[self._order[:shown]] = True
        for name, sel, dynamic in (
            ("static", keep & ~s.dynamic, False),
            ("dynamic", keep & s.dynamic, True),
        ):
            if not sel.any():
                continue
            rgbs = (
                np.broadcast_to(np.asarray(DYNAMIC_RGB, np.float32), (int(sel.sum()), 3))
                if dynamic
                else s.rgbs[sel]
            )
            handle = self.server.scene.add_gaussian_splats(
                f"/splats/{name}",
                centers=s.centers[sel],
                covariances=s.covariances[sel],
                rgbs=np.ascontiguousarray(rgbs),
                opacities=s.opacities[sel],
                visible=self.show_dynamic.value if dynamic else self.show_static.value,
            )
            setattr(self, f"{name}_splats", handle)

    def _add_points(self) -> None:
        self.points = None
        if self.scene.points is not None and len(self.scene.points):
            self.points = self.server.scene.add_point_cloud(
                "/sfm_points",
                points=self.scene.points,
                colors=self.scene.point_colors,
                point_size=0.01 * self.scene.radius,
                visible=False,
            )

    def _frustum_scale(self) -> float:
        return 0.06 * self.scene.radius

    def _add_frustum(self, name: str, i: int, *, color: tuple[int, int, int], scale: float) -> Any:
        cams = self.scene.cameras
        assert cams is not None
        R, C = camera_pose(cams, i)
        handle = self.server.scene.add_camera_frustum(
            name,
            fov=vertical_fov(cams, i),
            aspect=cams.width / cams.height,
            scale=scale,
            thickness=0.02 * scale,
            color=color,
            image=compose_image(self.scene, self.image_mode.value, i),
            wxyz=_wxyz(R),
            position=C,
            visible=self.show_frustums.value and i != self._through,
        )

        @handle.on_click
        def _(event: Any) -> None:
            self.frame.value = i
            self.go_to_camera(i, event.client)

        return handle

    def _add_cameras(self) -> None:
        cams = self.scene.cameras
        if cams is None:
            return
        step = max(1, math.ceil(len(cams) / self.config.max_frustums))
        for i in range(0, len(cams), step):
            self._frustums[i] = self._add_frustum(
                f"/cameras/{i:05d}", i, color=FRUSTUM_RGB, scale=self._frustum_scale()
            )
        self._select(int(self.frame.value))

    def _refresh_frustums(self) -> None:
        """Frustums are visible when the toggle says so, except the one the view looks through
        (its image would cover the whole view)."""
        on = self.show_frustums.value
        for i, h in self._frustums.items():
            h.visible = on and i != self._through
        if self._selected is not None:
            self._selected.visible = on and self._selected_index != self._through

    def _select(self, i: int) -> None:
        """Highlight camera ``i`` (the slider's frame) and show its image on the panel."""
        with self._lock:
            if self._selected is not None:
                self._selected.remove()
            self._through = None
            self._selected_index = i
            self._selected = self._add_frustum(
                "/selected_camera", i, color=SELECTED_RGB, scale=1.3 * self._frustum_scale()
            )
            self._refresh_frustums()
        image = compose_image(self.scene, self.image_mode.value, i)
        if image is not None:
            self.preview.image = image
        self.preview.visible = image is not None

    def _set_initial_camera(self) -> None:
        """Look at the scene from just behind the first camera (its frustum stays in view), or,
        without cameras, from the -z side of the Gaussians (OpenCV/COLMAP axes)."""
        cam = self.server.initial_camera
        sc = self.scene
        if sc.cameras is not None:
            R, C = camera_pose(sc.cameras, 0)
            d = look_distance(sc.splats, R, C, fallback=sc.radius)
            cam.fov = vertical_fov(sc.cameras, 0)
            cam.position = tuple(
                C - R[:, 2] * (INITIAL_PULL_BACK * d) + sc.up * (0.25 * INITIAL_PULL_BACK * d)
            )
            cam.look_at = tuple(C + R[:, 2] * d)
        else:
            forward = np.cross(sc.up, [1.0, 0.0, 0.0])  # +z when up is -y
            norm = np.linalg.norm(forward)
            forward = forward / norm if norm > 1e-6 else np.array([0.0, 0.0, 1.0])
            cam.position = tuple(sc.center - 1.8 * sc.radius * forward)
            cam.look_at = tuple(sc.center)
        cam.up = tuple(sc.up)

    def go_to_camera(self, i: int, client: Any | None = None) -> None:
        """Move one client's view (all clients when None) to look through camera ``i``."""
        cams = self.scene.cameras
        if cams is None:
            return
        R, C = camera_pose(cams, i)
        d = look_distance(self.scene.splats, R, C, fallback=self.scene.radius)
        with self._lock:
            self._through = i
            self._refresh_frustums()
        clients = [client] if client is not None else list(self.server.get_clients().values())
        for c in clients:
            with c.atomic():
                c.camera.fov = vertical_fov(cams, i)
                c.camera.position = C
                c.camera.look_at = C + R[:, 2] * d
                c.camera.up_direction = -R[:, 1]

    # -- panel ---------------------------------------------------------------------------------

    def _build_gui(self) -> None:
        gui = self.server.gui
        sc = self.scene
        gui.configure_theme(control_width="large")
        s = sc.splats
        with gui.add_folder("Show"):
            self.show_static = gui.add_checkbox(
                "Static Gaussians", True, disabled=not (~s.dynamic).any()
            )
            has_dynamic = bool(s.dynamic.any())
            self.show_dynamic = gui.add_checkbox(
                "Dynamic Gaussians",
                False,
                disabled=not has_dynamic,
                hint=f"Gaussians with sigmoid(staticness) < {DYNAMIC_BELOW}, drawn in magenta"
                if has_dynamic
                else "no Gaussian is judged dynamic",
            )
            self.num_shown = gui.add_slider(
                "Gaussians shown",
                min(1000, len(s)),
                max(len(s), 1),
                max(1, len(s) // 100),
                len(s),
                disabled=len(s) <= 1000,
                hint="fewer keeps a slow browser responsive (a random subset)",
            )
            self.show_points = gui.add_checkbox("SfM points", False, disabled=self.points is None)
            self.show_frustums = gui.add_checkbox(
                "Camera frustums", sc.cameras is not None, disabled=sc.cameras is None
            )
        self._add_splats(len(s))
        modes = available_image_modes(sc)
        n = len(sc.cameras) if sc.cameras is not None else 1
        with gui.add_folder("Frames", visible=sc.cameras is not None):
            self.image_mode = gui.add_dropdown(
                "Frustum images", tuple(modes), initial_value=modes[0]
            )
            self.frame = gui.add_slider("Frame", 0, max(n - 1, 1), 1, 0, disabled=n < 2)
            self.follow = gui.add_checkbox(
                "View through frame", False, hint="move the view with the slider"
            )
            self.go = gui.add_button("Go to frame's camera", hint="or click a frustum")
            self.preview = gui.add_image(
                np.zeros((2, 2, 3), np.uint8), label="selected frame", visible=False
            )
        with gui.add_folder("Scene"):
            self.info = gui.add_markdown(summary_markdown(sc))
        if sc.metrics:
            with gui.add_folder("metrics.json"):
                self.metrics = gui.add_markdown(metrics_markdown(sc.metrics))

        for box, node in (
            (self.show_static, "static_splats"),
            (self.show_dynamic, "dynamic_splats"),
            (self.show_points, "points"),
        ):
            self._bind_visibility(box, node)

        @self.num_shown.on_update
        def _(_: Any) -> None:
            shown = int(min(max(self.num_shown.value, 1), len(s)))
            if shown != self.shown:
                self._add_splats(shown)
                self.info.content = summary_markdown(sc, shown)

        @self.show_frustums.on_update
        def _(_: Any) -> None:
            with self._lock:
                self._refresh_frustums()

        @self.image_mode.on_update
        def _(_: Any) -> None:
            for i, h in self._frustums.items():
                h.image = compose_image(self.scene, self.image_mode.value, i)
            self._select(int(self.frame.value))

        @self.frame.on_update
        def _(_: Any) -> None:
            i = min(int(self.frame.value), n - 1)
            if sc.cameras is not None:
                self._select(i)
                if self.follow.value:
                    self.go_to_camera(i)

        @self.go.on_click
        def _(event: Any) -> None:
            self.go_to_camera(min(int(self.frame.value), n - 1), event.client)

    def _bind_visibility(self, box: Any, node: str) -> None:
        """Checkbox ``box`` shows/hides the scene node held in attribute ``node`` (may be None)."""

        @box.on_update
        def _(_: Any) -> None:
            handle = getattr(self, node)
            if handle is not None:
                handle.visible = box.value

    # -- lifetime ------------------------------------------------------------------------------

    @property
    def url(self) -> str:
        host = self.server.get_host()
        host = "127.0.0.1" if host in ("0.0.0.0", "") else host
        return f"http://{host}:{self.server.get_port()}"

    def stop(self) -> None:
        with self._quiet():
            self.server.stop()

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
