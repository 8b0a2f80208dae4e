# Fast preset: a quick look on a laptop CPU. Half-resolution training, every other frame, short
# schedule with learning rates raised for it.
masks: pred
scene:
  width: 427
  max_frames: 0
splat:
  width: 214
  frame_stride: 2
  init:
    stride: 3
    max_points: 30000
  train:
    iterations: 1500
    sh_degree: 1
    sh_increase_every: 500
    lr_means: 4.0e-4
    lr_means_final: 4.0e-6
    lr_sh0: 5.0e-3
    lr_scales: 1.0e-2
    densify:
      start: 300
      every: 100
      reset_every: 0
      stop_fraction: 0.6
      max_gaussians: 120000
