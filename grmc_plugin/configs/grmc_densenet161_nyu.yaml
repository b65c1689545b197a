# GRMC pretraining as in the paper (Implementation Details): densenet161, NYU Depth v2
# training images (DenseDepth's nyu_data.zip, depth ignored), 480x640 crops,
# batch 64, queue K = 16384, tau = 0.07, SGD lr 0.015 / momentum 0.9 / wd 1e-4.
# Keys map one-to-one onto GradMoCo(...) (model), DataConfig (data) and
# TrainerConfig (trainer). Run:  grmc pretrain --config grmc_densenet161_nyu --data /path/to/nyu_data.zip
method: grmc
model:
  arch: densenet161
  input_size: [480, 640]
  batch_size: 64
  queue_size: 16384
  temperature: 0.07
  key_momentum: 0.999
  proj_hidden_dim: 2048
  proj_out_dim: 128
  proj_batch_norm: true   # BatchNorm after each projection-head layer
  lr: 0.015
  momentum: 0.9
  weight_decay: 0.0001
  lr_schedule: cosine
  low: 50
  high: 200
  crop_scale: [0.5, 1.0]
  hflip_prob: 0.5
  shuffle_bn: true
  bn_splits: 8            # one device: 8 groups of 8 with their own BatchNorm (ignored under DDP)
data:
  path: null          # set with --data: nyu_data.zip, nyu_depth_v2_labeled.mat or an image folder
  num_workers: 8
  on_bad_image: skip
trainer:
  run_dir: runs/grmc_densenet161_nyu
  max_epochs: 200
  device: auto
  devices: 1
  precision: 32-true
  seed: 0
  checkpoint_every_n_steps: 500
