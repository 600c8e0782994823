# Stage 2 for the dilated-label backbone (backbone_dilated.yaml): as fusion.yaml, with L_rec on the
# same dilated labels (label_dilate_m) and that backbone frozen.
#   data:  python -m tools.train.make_data --config tools/train/configs/fusion_dilated.yaml --split fusion_train --shards 60
#          python -m tools.train.make_data --config tools/train/configs/fusion_dilated.yaml --split fusion_val --shards 2
#   train: python -m tools.train.train_fusion --config tools/train/configs/fusion_dilated.yaml --minutes 10 [--resume]
stage: fusion
seed: 0
out_dir: runs/fusion_dilated
threads: 2
amp: auto             # autocast dtype: auto (bf16 where the device runs it natively, else fp32) | bf16 | fp16 | none
device: auto
# first existing one is the frozen backbone
backbone_checkpoints: [runs/backbone_dilated/best.pt, runs/backbone_dilated/last.pt, models/default/checkpoints/backbone.pt]
tau_occ: null         # null = the backbone's validated tau_occ
data:
  root: runs/data_dilated
  intrinsics: primesense
  seed: 0
  crops:
    voxel_size_m: 1.0
    input_margin_m: 0.1
    depth_trunc_m: 3.0
    update_fraction: 0.05
    min_points: 32
    max_points: 4096
    n_uniform: 1024
    n_surface: 1024
    surface_sigmas_m: [0.01, 0.04]
    label_dilate_m: 0.03
  splits:
    fusion_train:
      kind: fusion
      seed_base: 500000
      scene_kinds: [room, apartment]
      windows_per_shard: 8
      window_scans: 8
      frame_stride: [3, 10]
      deploy_fraction: 0.05
      deploy_prob: 0.7
      min_fraction: 0.02
      max_fraction: 0.20
      max_crops_per_window: 16
    fusion_val:
      kind: fusion
      seed_base: 950000
      scene_kinds: [room, apartment]
      windows_per_shard: 8
      window_scans: 8
      frame_stride: [3, 10]
      deploy_fraction: 0.05
      deploy_prob: 1.0
      max_crops_per_window: 16
train:
  train_split: fusion_train
  val_split: fusion_val
  batch_size: 4
  lr: 1.0e-5             # small: the net starts as the identity (plain averaging)
  grad_clip: 1.0
  max_steps: null
  log_every: 2
  val_every: 100
  ckpt_every: 100
  refresh_every: 200
  reserve_s: 40
  max_crops_in_memory: 30000
  val_batch_size: 8
  val_max_crops: 32
ship:
  checkpoint: models/default/checkpoints/fusion.pt
