"""The whole pipeline: video -> geometry -> dynamic masks -> static 3DGS -> renders -> metrics.

Stages and what they write into OUT (see DESIGN.md):

    frames     OUT/frames/00000.jpg, OUT/scene.json   input frames at the working resolution
    tracks     OUT/tracks.npz                         dense point tracks
    cameras    OUT/cameras.json, OUT/colmap/sparse/0  intrinsics + poses, sparse points
    depth      OUT/depth.npz                          depth + confidence
    masks      OUT/masks/, OUT/masks_coarse/          dynamic masks (predicted, GT or none)
    splat      OUT/gaussians.ply                      the static scene (staticness-aware 3DGS)
    renders    OUT/renders/00000.png                  static-scene renders at the input views
    metrics    OUT/metrics.json                       timings, memory, curve, quality figures

Every stage is resumable (``stillsplat.stages``); training also checkpoints inside its stage.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import torch

from common.atomic import (
    atomic_dir,
    atomic_save_npz,
    atomic_write_image,
    atomic_write_json,
    describe_os_error,
    read_json,
    remove_leftovers,
)
from common.caches import route_library_caches
from common.config import save_config, to_dict
from common.threads import warm_up as warm_up_threads
from recon.depth import DepthConfig, estimate_depth
from recon.morphology import dilate_masks
from recon.pose_checks import track_support_of
from recon.scene_io import Scene, SceneConfig, load_scene
from recon.sfm import CameraConfig, estimate_cameras
from recon.tracks import TrackConfig, compute_tracks
from recon.types import Cameras, Depth, Masks, SparsePoints, Tracks, Video
from segmentation.head import head_weights_path
from segmentation.masks import SegmentationConfig, segment_video, weights_digest
from segmentation.metrics import sequence_metrics
from splatting.gaussians import load_ply, save_ply
from splatting.init import InitConfig, init_from_depth, off_mask
from splatting.losses import psnr, ssim
from splatting.trainer import TrainConfig, TrainViews, render_views, train
from stillsplat.stages import StageRunner, fingerprint

MaskMode = Literal["pred", "gt", "none"]


@dataclass
class SplatConfig:
    width: int = 0  # training/render width (0 = the working width)
    frame_stride: int = 1  # train on every k-th frame (renders cover every frame)
    mask_dilate_px: int = 2  # grow dynamic masks by this much before excluding their pixels
    use_sparse_points: bool = True  # add the SfM points to the depth initialisation
    init: InitConfig = field(default_factory=InitConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


@dataclass
class PipelineConfig:
    masks: str = "pred"  # pred | gt | none (plain 3DGS)
    seed: int = 0
    scene: SceneConfig = field(default_factory=SceneConfig)
    tracks: TrackConfig = field(default_factory=TrackConfig)
    cameras: CameraConfig = field(default_factory=CameraConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    splat: SplatConfig = field(default_factory=SplatConfig)


# the cameras stage warns when a fitted fundamental matrix explains this share of the tracks more
# than the cameras do (recon.pose_checks.track_support; docs/cameras.md)
TRACK_SUPPORT_GAP = 0.2
LONG_CLIP_FRAMES = 150  # above this many frames the pipeline suggests keeping fewer
# the masks stage warns when the predicted masks cover at least this share of the image border
# and at least twice their share of the whole image: what moves against the cameras then
# surrounds the frame, as the static background does when the cameras follow a moving object that
# fills most of it (moving objects themselves rarely cover the border: at most 11% of it in the
# ground truth of the DAVIS-2016 sequences)
BORDER_MASK_SHARE = 0.4
BORDER_BAND = 0.05  # the border: the pixels within this share of max(W, H) of an edge


class PipelineError(RuntimeError):
    """A failure the user can act on (the message says what to do)."""


# ---------------------------------------------------------------------------------------------
# small IO helpers


def _write_frames(folder: Path, images: np.ndarray, ext: str) -> None:
    with atomic_dir(folder) as tmp:
        for i, img in enumerate(images):
            atomic_write_image(tmp / f"{i:05d}{ext}", img)


def read_images(folder: Path, n: int, ext: str, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    out = []
    for i in range(n):
        path = folder / f"{i:05d}{ext}"
        img = cv2.imread(str(path), flags)
        if img is None:
            raise PipelineError(f"{path} is missing or unreadable; rerun with --force")
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img)
    return np.stack(out)


def resize_stack(a: np.ndarray, width: int, height: int, interp: int) -> np.ndarray:
    if a.shape[2] == width and a.shape[1] == height:
        return a
    return np.stack([cv2.resize(x, (width, height), interpolation=interp) for x in a])


def border_share(masks: np.ndarray) -> tuple[float, float]:
    """(share of the border pixels, share of all pixels) that ``masks`` [N, H, W] cover, over
    all frames; the border is the band of ``BORDER_BAND`` x max(W, H) along the edges."""
    n, h, w = masks.shape
    r = max(1, int(round(BORDER_BAND * max(h, w))))
    band = np.zeros((h, w), bool)
    band[:r] = band[-r:] = True
    band[:, :r] = band[:, -r:] = True
    return float(masks[:, band].mean()), float(masks.mean())


def prepare_output_folder(out: Path) -> None:
    """Create ``out`` and its ``cache/`` and check that files can be written there; a
    :class:`PipelineError` that says what is wrong otherwise."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise PipelineError(
            f"the output folder {out} is a file: give --out a folder (it is created if missing)"
        )
    try:
        (out / "cache").mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check.", suffix=".tmp", dir=out / "cache")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise PipelineError(
            f"cannot write the output folder {out}: {describe_os_error(e)}; choose another --out "
            "or make it writable"
        ) from e


# ---------------------------------------------------------------------------------------------
# the pipeline


@dataclass
class Pipeline:
    scene_path: Path
    out: Path
    cfg: PipelineConfig
    force: bool = False
    quiet: bool = False
    geometry_from: Path | None = None  # reuse tracks/cameras/depth of another OUT (same frames)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.scene_path = Path(self.scene_path)
        if self.cfg.masks not in ("pred", "gt", "none"):
            raise PipelineError(f"masks must be pred, gt or none, got {self.cfg.masks!r}")
        self.runner = StageRunner(self.out, force=self.force, log=self._log, warn=self._warn)
        self.fp: dict[str, str] = {}
        self.flows: dict = {}  # optical flows computed by the tracks stage, reused by depth

    def _log(self, msg: str) -> None:
        if not self.quiet:
            print(msg, flush=True)

    def _warn(self, msg: str) -> None:
        """What the user must see, also with ``quiet``: on stderr."""
        print(msg, file=sys.stderr, flush=True)

    # -- stages ---------------------------------------------------------------------------------

    def run(self) -> dict:
        route_library_caches()  # before torch's optimisers import torch._dynamo (common/caches.py)
        warm_up_threads()  # before any stage's torch work (common/threads.py)
        # everything that can be checked is checked before anything is written
        scene = self._load_scene()
        self._prepare_out()
        save_config(self.cfg, self.out / "config.yaml")
        video = self.stage_frames(scene)
        tracks = self.stage_tracks(video)
        cameras, points = self.stage_cameras(video, tracks)
        depth = self.stage_depth(video, cameras)
        masks = self.stage_masks(video, tracks, cameras, depth)
        self.stage_splat(video, cameras, points, depth, masks)
        self.stage_renders(cameras)
        return self.stage_metrics(video, cameras, masks)

    def _load_scene(self) -> Scene:
        """The scene, checked against the run's settings (it is read before OUT is touched)."""
        scene = load_scene(self.scene_path, self.cfg.scene)
        video = scene.video
        if len(video) < 2:
            raise PipelineError(f"{self.scene_path}: need at least 2 frames, got {len(video)}")
        if self.cfg.masks == "gt" and video.gt_masks is None:
            raise PipelineError(
                f"--masks gt needs ground-truth masks, but {self.scene_path} has none "
                "(expected masks/ beside images/, or a DAVIS Annotations folder)"
            )
        return scene

    def _prepare_out(self) -> None:
        """Create OUT (and check that it can be written), then remove what killed writers left."""
        prepare_output_folder(self.out)
        # the folders the stages write into (what is written inside a temporary folder goes with it)
        leftovers = remove_leftovers(self.out) + remove_leftovers(self.out / "cache")
        if leftovers:
            self._log(f"[out] removed {len(leftovers)} temporary file(s) of an interrupted run")

    def stage_frames(self, scene: Scene) -> Video:
        video = scene.video
        # the content, not the folder's path: a scene rewritten in place must not reuse stages, and
        # a scene moved or copied elsewhere (same frames, masks and COLMAP model) reuses them all
        content = hashlib.sha1(np.ascontiguousarray(video.frames).data)
        if video.gt_masks is not None:
            content.update(np.packbits(video.gt_masks).data)
        if scene.cameras is not None:
            for a in (scene.cameras.K, scene.cameras.T_cam_world):
                content.update(np.ascontiguousarray(a, np.float64).data)
        if scene.points is not None:
            content.update(np.ascontiguousarray(scene.points.xyz, np.float64).data)
        fp = fingerprint(
            "frames",
            to_dict(self.cfg.scene),
            video.names,
            content.hexdigest(),
        )
        self.fp["frames"] = fp
        self._scene = scene

        # what depends on where the scene is now (rewritten below when the stage is reused)
        current = {"source": str(self.scene_path), "notes": scene.notes}

        def run() -> dict:
            _write_frames(self.out / "frames", video.frames, ".jpg")
            atomic_write_json(
                self.out / "scene.json",
                {
                    **current,
                    "names": video.names,
                    "width": video.width,
                    "height": video.height,
                    "full_size": list(video.full_size)
                    if video.full_size
                    else [video.width, video.height],
                    "has_gt_masks": video.gt_masks is not None,
                },
            )
            return {"frames": len(video)}  # the notes are in scene.json, which follows a move

        outputs = [self.out / "frames", self.out / "scene.json"]
        self.runner.run("frames", fp, outputs, run)
        for note in scene.notes:  # conversions and choices made while loading (also in scene.json)
            self._log(f"[frames] {note}")
        if len(video) > LONG_CLIP_FRAMES:
            self._log(
                f"[frames] {len(video)} frames: the time of every stage grows with the frame count "
                "(a 50-frame clip takes about 5 minutes on 2 CPU cores with configs/fast.yaml); "
                "for a first look keep fewer with --set scene.stride=K or --set scene.max_frames=N"
            )
        info = read_json(self.out / "scene.json")
        if any(info.get(k) != v for k, v in current.items()):  # reused from the scene's old place
            atomic_write_json(self.out / "scene.json", {**info, **current})
            self.runner.refresh("frames", outputs)
        return video

    def _geometry_source(self, name: str, files: list[str]) -> bool:
        """Copy a geometry stage's outputs from ``geometry_from`` (shared cameras across runs)."""
        if self.geometry_from is None:
            return False
        src = Path(self.geometry_from)
        for f in files:
            s, d = src / f, self.out / f
            if not s.exists():
                raise PipelineError(
                    f"--geometry-from {src}: {s} is missing; run the pipeline there first"
                )
            if d.exists():
                shutil.rmtree(d) if d.is_dir() else d.unlink()
            shutil.copytree(s, d) if s.is_dir() else shutil.copy2(s, d)
        return True

    def stage_tracks(self, video: Video) -> Tracks:
        fp = fingerprint(
            "tracks", self.fp["frames"], to_dict(self.cfg.tracks), str(self.geometry_from)
        )
        self.fp["tracks"] = fp
        path = self.out / "tracks.npz"

        def run() -> dict:
            if self._geometry_source("tracks", ["tracks.npz"]):
                return {"copied_from": str(self.geometry_from)}
            tr = compute_tracks(
                video.frames, self.cfg.tracks, flows=self.flows, progress=not self.quiet
            )
            atomic_save_npz(path, xy=tr.xy, visible=tr.visible)
            return {"tracks": int(tr.xy.shape[1])}

        self.runner.run("tracks", fp, [path], run)
        with np.load(path) as d:
            return Tracks(xy=d["xy"], visible=d["visible"])

    def stage_cameras(self, video: Video, tracks: Tracks) -> tuple[Cameras, SparsePoints]:
        """The cameras. With ``cameras.masks_pass`` (predicted masks), a first estimate in
        ``OUT/cache/cameras_first``; when it is approximate (no structure-from-motion path passed
        its checks), the depth and masks on it and a second estimate without what moves. The
        final cameras' stage depends on the masks' settings only in that case."""
        if not self._masks_pass():
            cams, pts = self._estimate_cameras(video, tracks, "cameras", self.out)
            self._camera_notes(cams)  # also when the stage is reused
            return cams, pts
        first_dir = self.out / "cache" / "cameras_first"
        first, first_pts = self._estimate_cameras(video, tracks, "cameras_first", first_dir)
        again = first.info.get("reliable") is False
        fp = fingerprint(
            "cameras",
            self.fp["cameras_first"],
            [self.fp["tracks"], to_dict(self.cfg.depth), *self._segmentation_parts()]
            if again
            else None,
        )
        self.fp["cameras"] = fp

        def run() -> dict:
            cams, pts = first, first_pts
            if again:
                cams, pts = self._cameras_without_moving(video, tracks, first, first_pts)
            return self._write_cameras(cams, pts, tracks, self.out, colmap=True)

        self.runner.run("cameras", fp, self._camera_files(self.out, colmap=True), run)
        cams, pts = self._read_cameras(self.out)
        self._camera_notes(cams)
        return cams, pts

    @staticmethod
    def _camera_files(folder: Path, *, colmap: bool) -> list[Path]:
        files = [folder / "cameras.json", folder / "points.npz"]
        return files + [folder / "colmap"] if colmap else files

    @staticmethod
    def _read_cameras(folder: Path) -> tuple[Cameras, SparsePoints]:
        cams = Cameras.load(folder / "cameras.json")
        with np.load(folder / "points.npz") as d:
            return cams, SparsePoints(xyz=d["xyz"], rgb=d["rgb"], error=d["error"])

    def _write_cameras(
        self, cams: Cameras, pts: SparsePoints, tracks: Tracks, folder: Path, *, colmap: bool
    ) -> dict:
        from recon.colmap_io import write_colmap_text

        support = track_support_of(tracks.xy, tracks.visible, cams.K, cams.T_cam_world, pts.xyz)
        cams.info["track_support"] = support
        folder.mkdir(parents=True, exist_ok=True)
        cams.save(folder / "cameras.json")
        atomic_save_npz(folder / "points.npz", xyz=pts.xyz, rgb=pts.rgb, error=pts.error)
        if colmap:
            with atomic_dir(folder / "colmap") as tmp:
                write_colmap_text(tmp / "sparse" / "0", cams, pts)
        return {
            "path": cams.info.get("path"),
            "points": len(pts.xyz),
            "track_ba": cams.info.get("track_ba"),
            "track_support": {k: support[k] for k in ("cameras", "fundamental")},
        }

    def _estimate_cameras(
        self, video: Video, tracks: Tracks, name: str, folder: Path
    ) -> tuple[Cameras, SparsePoints]:
        """The stage ``name`` that estimates the cameras (or takes the scene's, or copies them
        from ``geometry_from``) into ``folder``."""
        use_gt = self.cfg.masks == "gt" and self.geometry_from is None
        fp = fingerprint(
            "cameras",
            self.fp["frames"],
            to_dict(self.cfg.cameras),
            use_gt,
            str(self.geometry_from),
            self.fp["tracks"] if self.cfg.cameras.track_ba.enabled else None,
        )
        self.fp[name] = fp
        colmap = folder == self.out

        def run() -> dict:
            if self._geometry_source("cameras", ["cameras.json", "points.npz", "colmap"]):
                return {"copied_from": str(self.geometry_from)}
            scene = self._scene
            if scene.cameras is not None:
                cams, pts = scene.cameras, scene.points
                cams.info.setdefault("path", "colmap_model")
            else:
                cams, pts = self._sfm(video, tracks, video.gt_masks if use_gt else None)
            return self._write_cameras(cams, pts, tracks, folder, colmap=colmap)

        self.runner.run(name, fp, self._camera_files(folder, colmap=colmap), run)
        return self._read_cameras(folder)

    def _sfm(
        self, video: Video, tracks: Tracks, masks: np.ndarray | None
    ) -> tuple[Cameras, SparsePoints]:
        """``estimate_cameras`` with COLMAP's scratch folder in OUT/cache, named as the other
        temporary files so that a later run removes it when a kill leaves it behind."""
        scratch = tempfile.TemporaryDirectory(prefix=".sfm.", suffix=".tmp", dir=self.out / "cache")
        with scratch as workdir:
            return estimate_cameras(
                video,
                self.cfg.cameras,
                masks=masks,
                workdir=workdir,
                progress=not self.quiet,
                tracks=tracks,
            )

    def _masks_pass(self) -> bool:
        """Whether approximate cameras are estimated again with the predicted masks."""
        return (
            self.cfg.cameras.masks_pass
            and self.cfg.masks == "pred"
            and self.geometry_from is None
            and self._scene.cameras is None
        )

    def _segmentation_parts(self) -> list:
        """What predicted masks depend on besides their inputs: the settings and the weights'
        content, not only their path (retrained weights replace the shipped file)."""
        seg = self.cfg.segmentation
        return [
            to_dict(seg),
            weights_digest(seg.weights),
            weights_digest(head_weights_path(seg.head)) if seg.head.enabled else None,
        ]

    def _cameras_without_moving(
        self, video: Video, tracks: Tracks, first: Cameras, first_pts: SparsePoints
    ) -> tuple[Cameras, SparsePoints]:
        """No structure-from-motion path passed its checks: the depth and masks on the first
        (approximate) poses, then the cameras again without what those masks mark as moving.
        The second estimate is kept when it passes its checks; ``cameras.json`` records both."""
        self._log("[cameras] no path passed its checks: estimating again without what moves")
        same_flow = self.cfg.depth.flow == self.cfg.tracks.flow
        depth = estimate_depth(
            video.frames, first, self.cfg.depth, flows=self.flows if same_flow else None
        )
        masks = segment_video(video, tracks, first, depth, self.cfg.segmentation).final
        cams, pts = self._sfm(video, tracks, masks)
        accepted = cams.info.get("reliable") is not False
        record = {
            "why": "no structure-from-motion path passed its checks without masks",
            "dynamic_frac": round(float(masks.mean()), 4),
            "accepted": accepted,
            "first": {k: first.info.get(k) for k in ("path", "reason")},
            "second": {k: cams.info.get(k) for k in ("path", "reason")},
        }
        if not accepted:
            first.info["masks_pass"] = record
            return first, first_pts
        cams.info["masks_pass"] = record
        return cams, pts

    def _camera_notes(self, cams: Cameras) -> None:
        """What the user should know about the cameras, computed or reused: a camera that does
        not translate, the estimate's warnings, and poses that explain the tracks poorly."""
        info = cams.info
        kind = info.get("motion_kind")
        if kind in ("still", "rotation"):
            self._log(
                f"[cameras] {info.get('reason')}: the scene is seen from one point, so nothing is "
                "triangulated; the static model is a panorama on a far shell (depth and parallax "
                "are not observable)"
            )
        for warning in info.get("warnings", []):
            self._warn(f"[cameras] warning: {warning}")
        support = info.get("track_support") or {}
        c, f = support.get("cameras"), support.get("fundamental")
        if c is not None and f is not None and f - c > TRACK_SUPPORT_GAP:
            self._warn(
                f"[cameras] warning: the poses explain {c:.0%} of the tracks between frame pairs, "
                f"a rigid two-view model {f:.0%}: static structure with parallax may be masked as "
                "moving (docs/cameras.md)"
            )

    def stage_depth(self, video: Video, cameras: Cameras) -> Depth:
        fp = fingerprint("depth", self.fp["cameras"], self.fp["tracks"], to_dict(self.cfg.depth))
        self.fp["depth"] = fp
        path = self.out / "depth.npz"

        def run() -> dict:
            if self._geometry_source("depth", ["depth.npz"]):
                return {"copied_from": str(self.geometry_from)}
            same_flow = self.cfg.depth.flow == self.cfg.tracks.flow
            flows = self.flows if same_flow else None
            d = estimate_depth(
                video.frames, cameras, self.cfg.depth, flows=flows, progress=not self.quiet
            )
            self.flows.clear()
            atomic_save_npz(
                path, depth=d.depth.astype(np.float32), confidence=d.confidence.astype(np.float32)
            )
            valid = d.depth > 0
            return {
                "valid_frac": float(valid.mean()),
                "mean_confidence": float(d.confidence[valid].mean()) if valid.any() else 0.0,
            }

        self.runner.run("depth", fp, [path], run)
        with np.load(path) as d:
            return Depth(depth=d["depth"], confidence=d["confidence"])

    def stage_masks(self, video: Video, tracks: Tracks, cameras: Cameras, depth: Depth) -> Masks:
        mode = self.cfg.masks
        parts = self._segmentation_parts() if mode == "pred" else [None, None, None]
        fp = fingerprint("masks", mode, self.fp["depth"], *parts)
        self.fp["masks"] = fp
        n, H, W = len(video), video.height, video.width
        files = [self.out / "masks", self.out / "masks_coarse", self.out / "masks.npz"]

        def run() -> dict:
            if mode == "pred":
                m = segment_video(
                    video, tracks, cameras, depth, self.cfg.segmentation, progress=not self.quiet
                )
            elif mode == "gt":
                gt = video.gt_masks.astype(bool)
                m = Masks(coarse=gt.astype(np.float32), final=gt)
            else:
                m = Masks(coarse=np.zeros((n, H, W), np.float32), final=np.zeros((n, H, W), bool))
            _write_frames(self.out / "masks", m.final, ".png")
            _write_frames(
                self.out / "masks_coarse", (np.clip(m.coarse, 0, 1) * 255).astype(np.uint8), ".png"
            )
            atomic_save_npz(
                self.out / "masks.npz", coarse=m.coarse.astype(np.float16), final=m.final
            )
            moving = m.motion if m.motion is not None else m.final
            return {
                "mode": mode,
                "dynamic_frac": float(m.final.mean()),
                "moving_border_share": list(border_share(moving)),
            }

        rec = self.runner.run("masks", fp, files, run)
        with np.load(self.out / "masks.npz") as d:
            masks = Masks(coarse=d["coarse"].astype(np.float32), final=d["final"])
        if mode == "pred":
            shares = rec.get("info", {}).get("moving_border_share")
            self._mask_notes(*(shares if shares else border_share(masks.final)))
        return masks

    def _mask_notes(self, border: float, whole: float) -> None:
        """A warning when what moves against the cameras surrounds the frame (computed or reused
        masks alike): ``border`` and ``whole`` are its shares of the image border and image."""
        if border >= BORDER_MASK_SHARE and border >= 2 * whole:
            self._warn(
                f"[masks] warning: the masks cover {border:.0%} of the image border but "
                f"{whole:.0%} of the image: what moves against the cameras surrounds the frame. "
                "If that is the static background, the cameras followed a moving object that "
                "fills most of the frame and the static model holds that object; give masks "
                "(masks/ beside images/, 255 = moving) or a clip that shows more of the static "
                "scene"
            )

    def _train_size(self, video: Video) -> tuple[int, int]:
        w = self.cfg.splat.width or video.width
        w = min(w, video.width)
        h = int(round(video.height * w / video.width))
        return w, h

    def stage_splat(
        self, video: Video, cameras: Cameras, points: SparsePoints, depth: Depth, masks: Masks
    ) -> None:
        sc = self.cfg.splat
        fp = fingerprint("splat", self.fp["masks"], to_dict(sc), self.cfg.seed)
        self.fp["splat"] = fp
        path = self.out / "gaussians.ply"
        ckpt = self.out / "cache" / f"train-{fp}.pt"

        # splat.train.seed is added to the top-level seed: it varies the training alone
        seed = self.cfg.seed + sc.train.seed

        def run() -> dict:
            # poses refined by an earlier run of this folder must not reach this run's renders
            (self.out / "cameras_refined.json").unlink(missing_ok=True)
            torch.manual_seed(seed)
            W, H = self._train_size(video)
            cams = cameras.scaled(W, H)
            frames = resize_stack(video.frames, W, H, cv2.INTER_AREA)
            dyn = dilate_masks(
                resize_stack(masks.final.astype(np.uint8), W, H, cv2.INTER_NEAREST) > 0,
                sc.mask_dilate_px,
            )
            static = (~dyn).astype(np.float32)
            dep = resize_stack(depth.depth, W, H, cv2.INTER_NEAREST)
            conf = resize_stack(depth.confidence, W, H, cv2.INTER_NEAREST)
            extra = None
            sparse_kept = 0
            if sc.use_sparse_points and len(points.xyz):
                keep = off_mask(points.xyz, cams.K, cams.T_cam_world, dyn)
                extra = (points.xyz[keep], points.rgb[keep])
                sparse_kept = int(keep.sum())
            params = init_from_depth(
                frames,
                dep,
                conf,
                cams.K,
                cams.T_cam_world,
                static,
                sc.init,
                seed=seed,
                extra_points=extra,
            )
            ids = list(range(0, len(video), max(1, sc.frame_stride)))
            views = TrainViews(
                images=torch.from_numpy(frames[ids]),  # uint8: made floats view by view
                K=torch.from_numpy(cams.K[ids]).float(),
                T_cam_world=torch.from_numpy(cams.T_cam_world[ids]).float(),
                weights=torch.from_numpy(static[ids]),
            )
            tcfg = dataclasses.replace(sc.train, seed=seed)
            ckpt.parent.mkdir(parents=True, exist_ok=True)
            if ckpt.is_file():
                self._log(f"[splat] resuming the interrupted training from {ckpt}")
            res = train(params, views, tcfg, checkpoint=ckpt, progress=not self.quiet, desc="splat")
            if res.resumed_from:
                self._log(
                    f"[splat] the training went on from step {res.resumed_from} of "
                    f"{tcfg.iterations}"
                )
            save_ply(res.params, path)
            if tcfg.pose_refine:
                # the trained views get their refined poses, the frames skipped by
                # splat.frame_stride keep theirs
                T = cams.T_cam_world.copy()
                T[ids] = res.T_cam_world.double().numpy()
                refined = Cameras(
                    cams.K,
                    T,
                    W,
                    H,
                    cams.names,
                    {**cams.info, "pose_refined": True},
                )
                refined.scaled(video.width, video.height).save(self.out / "cameras_refined.json")
            # its checkpoint, and those that interrupted runs with other settings left behind
            for stale in ckpt.parent.glob("train-*.pt"):
                stale.unlink(missing_ok=True)
            return {
                "gaussians": int(res.params["means"].shape[0]),
                "init_gaussians": int(params["means"].shape[0]),
                "sparse_points": [
                    sparse_kept,
                    len(points.xyz),
                ],  # used, of all (the rest were on dynamic pixels)
                "train_size": [W, H],
                "train_views": len(ids),
                "curve": res.curve,
                # whole training, also when it resumed from a checkpoint of an interrupted run
                # (the stage's own wall_s / cpu_s count this process only)
                "train_wall_s": round(res.seconds, 2),
                "train_cpu_s": round(res.cpu_seconds, 2),
                "resumed_from_step": res.resumed_from,
            }

        self.runner.run("splat", fp, [path], run)

    def stage_renders(self, cameras: Cameras) -> None:
        fp = fingerprint("renders", self.fp["splat"])
        self.fp["renders"] = fp
        folder = self.out / "renders"

        def run() -> dict:
            W, H = self._train_size_from(cameras)
            imgs = self._render(cameras, W, H)
            _write_frames(folder, (imgs.numpy() * 255 + 0.5).astype(np.uint8), ".png")
            return {"renders": len(imgs), "size": [W, H]}

        self.runner.run("renders", fp, [folder], run)

    def _render(self, cameras: Cameras, W: int, H: int) -> torch.Tensor:
        """[N, H, W, 3] the trained model seen from every frame's camera (the refined ones when
        the training refined them), at W x H."""
        params = load_ply(self.out / "gaussians.ply")
        refined = self.out / "cameras_refined.json"
        cams = (Cameras.load(refined) if refined.is_file() else cameras).scaled(W, H)
        return render_views(
            params,
            torch.from_numpy(cams.T_cam_world).float(),
            torch.from_numpy(cams.K).float(),
            W,
            H,
            background=torch.tensor(self.cfg.splat.train.background, dtype=torch.float32),
        )

    def _train_size_from(self, cams: Cameras) -> tuple[int, int]:
        w = min(self.cfg.splat.width or cams.width, cams.width)
        return w, int(round(cams.height * w / cams.width))

    def stage_metrics(self, video: Video, cameras: Cameras, masks: Masks) -> dict:
        """metrics.json: stage timings, training curve, camera path, quality figures."""
        n = len(video)
        W, H = self._train_size_from(cameras)
        renders = read_images(self.out / "renders", n, ".png").astype(np.float32) / 255.0
        frames = resize_stack(video.frames, W, H, cv2.INTER_AREA).astype(np.float32) / 255.0
        metrics: dict[str, Any] = {
            "scene": str(self.scene_path),
            "frames": n,
            "masks": self.cfg.masks,
        }
        metrics["stages"] = {
            k: {x: v[x] for x in ("wall_s", "cpu_s", "peak_rss_mb")}
            for k, v in self.runner.records.items()
        }
        metrics["total_wall_s"] = round(sum(v["wall_s"] for v in metrics["stages"].values()), 2)
        metrics["total_cpu_s"] = round(sum(v["cpu_s"] for v in metrics["stages"].values()), 2)
        metrics["peak_rss_mb"] = max(v["peak_rss_mb"] for v in metrics["stages"].values())
        splat = self.runner.records.get("splat", {}).get("info", {})
        metrics["training_curve"] = splat.get("curve", [])
        metrics["gaussians"] = splat.get("gaussians")
        metrics["cameras"] = {
            k: cameras.info.get(k)
            for k in ("path", "reason", "checks", "f_over_w", "registered", "track_support")
            if k in cameras.info
        }
        # photometric agreement with the input on static pixels (GT-static when known), at the
        # training size and, when the model was trained smaller, at the video's working size
        static_src = video.gt_masks if video.gt_masks is not None else masks.final
        metrics.update(_static_agreement(torch.from_numpy(renders), frames, static_src))
        if W < cameras.width:
            w, h = cameras.width, cameras.height
            full = resize_stack(video.frames, w, h, cv2.INTER_AREA).astype(np.float32) / 255.0
            metrics["at_working_size"] = {
                "size": [w, h],
                **_static_agreement(self._render(cameras, w, h), full, static_src),
            }
        metrics["static_pixels"] = "gt" if video.gt_masks is not None else "predicted"
        if video.gt_masks is not None and self.cfg.masks == "pred":
            gt_full = video.masks_for_scoring
            size = (gt_full.shape[2], gt_full.shape[1])
            pred_full = np.stack(
                [
                    cv2.resize(m.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
                    for m in masks.final
                ]
            )
            coarse_full = np.stack(
                [cv2.resize(c, size, interpolation=cv2.INTER_LINEAR) for c in masks.coarse]
            )
            metrics["mask_metrics"] = {
                "refined": sequence_metrics(pred_full, gt_full),
                "coarse": sequence_metrics(coarse_full > self.cfg.segmentation.threshold, gt_full),
            }
        atomic_write_json(self.out / "metrics.json", metrics)
        return metrics


def _static_agreement(renders: torch.Tensor, frames: np.ndarray, dynamic: np.ndarray) -> dict:
    """Mean PSNR and SSIM of renders [N, H, W, 3] against frames [N, H, W, 3] (floats in [0, 1])
    over the pixels where the masks ``dynamic`` [N, h, w] (any size) are False."""
    N, H, W = frames.shape[:3]
    static = torch.from_numpy(
        ~(resize_stack(dynamic.astype(np.uint8), W, H, cv2.INTER_NEAREST) > 0)
    )
    t_f = torch.from_numpy(frames)
    return {
        "psnr_static_vs_input": round(
            float(np.nanmean([psnr(r, f, m) for r, f, m in zip(renders, t_f, static)])), 3
        ),
        "ssim_static_vs_input": round(
            float(
                np.nanmean(
                    [
                        float(ssim(r, f, m.float())) if m.any() else np.nan
                        for r, f, m in zip(renders, t_f, static)
                    ]
                )
            ),
            4,
        ),
    }


def run_pipeline(scene: str | Path, out: str | Path, cfg: PipelineConfig, **kw) -> dict:
    return Pipeline(Path(scene), Path(out), cfg, **kw).run()
