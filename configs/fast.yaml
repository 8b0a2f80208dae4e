# Fast preset: a quick look on a laptop CPU (and the recon benchmark's preset). Trains at the
# working width (427 px) on every frame, coarse to fine: 40% of the 1000 iterations at a quarter of
# the size, 40% at half size, the last 20% at full size, with at most 40,000 Gaussians; learning
# rates raised for the short schedule.
masks: pred
scene:
  width: 427
splat:
  width: 0
  frame_stride: 1
  init:
    stride: 3
    max_points: 20000
  train:
    iterations: 1000
    sh_degree: 1
    sh_increase_every: 300
    lr_means: 4.0e-4
    lr_means_final: 4.0e-6
    lr_sh0: 5.0e-3
    lr_scales: 1.0e-2
    resolution_schedule: [[0.25, 0.4], [0.5, 0.8]]
    densify:
      start: 200
      every: 100
      reset_every: 0
      stop_fraction: 0.6
      grad_threshold: 0.0004
      prune_opacity: 0.01
      max_gaussians: 40000
