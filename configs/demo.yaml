# The built-in demo (apps/reconstruct.py --demo): a synthetic 24-frame orbit around a room with two
# moving objects (320x180, generated at the working width; see DemoConfig in stillsplat/demo.py),
# trained at 214 px wide, sized to finish in a few minutes on 2 CPU cores. Values not listed take
# the defaults of the config dataclasses.
masks: pred
demo:
  num_frames: 24
  camera_motion: orbit
  num_objects: 2
scene:
  width: 320
splat:
  width: 214
  frame_stride: 1
  init:
    stride: 3
    max_points: 10000
  train:
    iterations: 1000
    sh_degree: 1
    sh_increase_every: 400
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
