# Default preset: the quality setting for longer runs (and GPUs). Values not listed here take the
# defaults of the config dataclasses (stillsplat/pipeline.py and the stage modules).
masks: pred
scene:
  width: 427
splat:
  width: 0
  frame_stride: 1
  init:
    stride: 4
    max_points: 80000
  train:
    iterations: 7000
    sh_degree: 3
    sh_increase_every: 1000
    densify:
      start: 500
      every: 100
      reset_every: 3000
      stop_fraction: 0.6
