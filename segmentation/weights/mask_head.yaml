seed: 0
steps: 1000
batch: 8
lr: 0.002
min_lr: 2.0e-05
warmup: 50
weight_decay: 0.0001
crop:
- 192
- 320
davis_share: 0.5
coarse_gamma: 0.4
dice_weight: 1.0
synthetic_clips: 120
synthetic_seed: 3000000
synthetic_frames: 4
width: 427
max_frames: 50
threads: 1
cache: out/mask_head_cache
out: segmentation/weights/mask_head.pt
network:
  sem_channels: 176
  dim: 48
  fine: 16
  dilations:
  - 1
  - 2
  - 4
  - 8
  flow_cue: true
  flow_cue_unit: 0.0035
data:
  num_frames: 10
  computed_lead_frames: 5
  grid:
  - 72
  - 40
  computed_tracks_share: 0.5
  estimated_depth_share: 0.3
  degraded_depth_share: 0.4
  no_depth_share: 0.15
  perturbed_camera_share: 0.5
  rotation_only_share: 0.15
  rot_noise_deg: 0.3
  focal_noise: 0.1
  jitter_px:
  - 0.0
  - 0.5
  drift_px:
  - 0.0
  - 0.3
  dropout:
  - 0.0
  - 0.1
  bleed_share: 0.5
  texture_motion_share: 0.2
  synthetic: {}
