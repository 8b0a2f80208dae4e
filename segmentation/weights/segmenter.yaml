seed: 0
val_seed: 1000000
train_clips: 200
val_clips: 20
steps: 1200
batch_windows: 4
max_tracks: 256
lr: 0.001
min_lr: 1.0e-05
warmup: 100
weight_decay: 0.05
grad_clip: 1.0
eval_every: 150
keep_best: true
threshold: 0.7
workers: 1
threads: 1
cache: out/segmenter_cache
out: segmentation/weights/segmenter.pt
network:
  dim: 128
  heads: 4
  clusters: 32
  sem_dim: 64
  enc_layers: 2
  dec_layers: 2
  sem_components: 16
  dropout: 0.1
  use_camera: true
  use_geometry: true
  use_aggregation: true
features:
  window: 10
  stride: 5
  min_visible: 3
  sem_components: 16
  residual_unit: 0.001
  ransac_share: 0.003
  sem_stride: 8
  max_tracks: 3000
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
