"""segmentation: feature trajectories, the static/dynamic trajectory classifier, and mask refinement."""
