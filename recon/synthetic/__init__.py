"""Synthetic dynamic scenes with exact ground truth (frames, cameras, depth, masks, tracks).

from recon.synthetic import make_clip
clip = make_clip(0, camera_motion="sideways", num_objects=2)
"""

from recon.synthetic.clip import SyntheticClip, SyntheticConfig, make_clip, write_clip
from recon.synthetic.world import CAMERA_MOTIONS, OBJECT_KINDS, TRANSLATING_MOTIONS

__all__ = [
    "CAMERA_MOTIONS",
    "OBJECT_KINDS",
    "TRANSLATING_MOTIONS",
    "SyntheticClip",
    "SyntheticConfig",
    "make_clip",
    "write_clip",
]
