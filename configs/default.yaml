# Default preset (used when no --config is given): the quality a CPU still finishes in 10 to 20
# minutes for a 40-frame clip. The working width (427 px), every frame, 3200 iterations coarse to
# fine (a quarter of the size until 25%, half size until 62.5%, then full size), spherical
# harmonics up to degree 3, at most 100,000 Gaussians.
masks: pred
scene:
  width: 427
splat:
  width: 0
  frame_stride: 1
  init:
    stride: 2
    max_points: 40000
  train:
    iterations: 3200
    sh_degree: 3
    sh_increase_every: 640
    lr_means: 4.0e-4
    lr_means_final: 4.0e-6
    lr_sh0: 5.0e-3
    lr_scales: 1.0e-2
    resolution_schedule: [[0.25, 0.25], [0.5, 0.625]]
    densify:
      start: 200
      every: 100
      reset_every: 0
      stop_fraction: 0.7
      grad_threshold: 0.0002
      prune_opacity: 0.01
      max_gaussians: 100000
