"""recon: from video frames to point tracks, cameras (intrinsics + poses) and dense depth.

    from recon import load_scene, compute_tracks, estimate_cameras, estimate_depth

The stages exchange the plain dataclasses of ``recon.types``.
"""

from recon.depth import DepthConfig, estimate_depth
from recon.scene_io import SceneConfig, load_scene
from recon.sfm import CameraConfig, estimate_cameras, register_backend
from recon.tracks import TrackConfig, compute_tracks
from recon.types import Cameras, Depth, Masks, SparsePoints, Tracks, Video

__all__ = [
    "CameraConfig",
    "Cameras",
    "Depth",
    "DepthConfig",
    "Masks",
    "SceneConfig",
    "SparsePoints",
    "TrackConfig",
    "Tracks",
    "Video",
    "compute_tracks",
    "estimate_cameras",
    "estimate_depth",
    "load_scene",
    "register_backend",
]
