# Stage 1, dilated labels: as backbone.yaml, but a query is occupied when it lies within
# label_dilate_m of a solid (the solids grown by 3 cm), so a one-sided scan's surface is occupied on
# both sides. Fine-tuned from the point-in-solid backbone:
#   data:  python -m tools.train.make_data --config tools/train/configs/backbone_dilated.yaml --split train --shards 160
#          python -m tools.train.make_data --config tools/train/configs/backbone_dilated.yaml --split val --shards 4
#   train: python -m tools.train.train_backbone --config tools/train/configs/backbone_dilated.yaml --minutes 60 \
#            --resume --from runs/backbone/last.pt   (later sessions: --resume)
stage: backbone
seed: 0
out_dir: runs/backbone_dilated
threads: 2            # torch CPU threads (ignored on GPU)
amp: auto             # autocast dtype: auto (bf16 where the device runs it natively, else fp32) | bf16 | fp16 | none
device: auto          # auto = cuda when available, else cpu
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
    train:
      kind: backbone
      seed_base: 1000
      scene_kinds: [room, apartment]
      windows_per_shard: 24
      multi_scan_prob: 0.4
      max_scans: 5
      frame_stride: [2, 8]
      deploy_fraction: 0.05
      deploy_prob: 0.5
      min_fraction: 0.01
      max_fraction: 0.20
      max_crops_per_window: 12
    val:                 # held-out scenes, single scans at the deployment setting (5%)
      kind: backbone
      seed_base: 900000
      scene_kinds: [room, apartment]
      windows_per_shard: 24
      multi_scan_prob: 0.0
      deploy_fraction: 0.05
      deploy_prob: 1.0
      max_crops_per_window: 12
train:
  train_split: train
  val_split: val
  batch_size: 8
  lr: 5.0e-4
  warmup_steps: 100
  lr_milestones: [[2100, 1.5e-4], [7600, 7.5e-5], [12000, 3.75e-5], [13000, 1.5e-5]]   # [global step, lr]: as backbone.yaml,
                        # then halved (session 4), then annealed on the 160-shard set (session 9)
  grad_clip: 1.0
  max_steps: null
  log_every: 10
  val_every: 200
  ckpt_every: 100
  refresh_every: 250
  reserve_s: 45         # leave this much of --minutes for the final validation + checkpoint
  max_crops_in_memory: 60000
  val_batch_size: 16
  val_max_crops: 384
  thresholds: [0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]
ship:
  checkpoint: models/default/checkpoints/backbone.pt
