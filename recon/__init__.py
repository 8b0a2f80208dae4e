"""recon: from video frames to point tracks, cameras (intrinsics + poses) and dense depth."""

from recon.types import Cameras, Depth, Masks, Tracks, Video

__all__ = ["Cameras", "Depth", "Masks", "Tracks", "Video"]
