"""segmentation: feature trajectories, the static/dynamic trajectory classifier, and mask
refinement (the paper's Algorithm 1).

    from segmentation import segment_video, SegmentationConfig
    masks = segment_video(video, tracks, cameras, depth, SegmentationConfig())

Plug-ins: a feature backbone (``register_backbone``) and a promptable segmenter
(``PromptSegmenter``) for the refinement.
"""

from segmentation.backbone import register_backbone
from segmentation.masks import SegmentationConfig, load_classifier, segment_video
from segmentation.metrics import sequence_metrics
from segmentation.refine import PromptSegmenter, RefineConfig, refine_masks

__all__ = [
    "PromptSegmenter",
    "RefineConfig",
    "SegmentationConfig",
    "load_classifier",
    "refine_masks",
    "register_backbone",
    "segment_video",
    "sequence_metrics",
]
