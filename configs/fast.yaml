# Fast preset: a quick look on a laptop CPU (and the recon benchmark's preset). Half-resolution
# training on every other frame, a short schedule with learning rates raised for it, and a
# capped model size (the cost of an iteration grows with the number of Gaussians per pixel).
masks: pred
scene:
  width: 427
splat:
  width: 214
  frame_stride: 2
  init:
    stride: 3
    max_points: 12000
  train:
    iterations: 800
    sh_degree: 1
    sh_increase_every: 300
    lr_means: 4.0e-4
    lr_means_final: 4.0e-6
    lr_sh0: 5.0e-3
    lr_scales: 1.0e-2
    densify:
      start: 200
      every: 100
      reset_every: 0
      stop_fraction: 0.6
      grad_threshold: 0.0004
      prune_opacity: 0.01
      max_gaussians: 15000
