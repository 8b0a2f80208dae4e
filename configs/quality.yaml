# Quality preset: full working resolution, every frame, a long schedule (best on a GPU).
masks: pred
scene:
  width: 854
splat:
  width: 0
  frame_stride: 1
  init:
    stride: 2
    max_points: 200000
  train:
    iterations: 30000
    sh_degree: 3
    densify:
      start: 500
      every: 100
      reset_every: 3000
      stop_fraction: 0.5
