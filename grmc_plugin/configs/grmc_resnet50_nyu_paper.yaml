# GRMC pretraining with the paper's protocol where it differs from our defaults (docs/protocol.md):
# the RGB query in [0, 1] without standardization (the paper
# normalizes query and key to [0, 1]), the lr x0.1 every 30 epochs of the authors' code
# instead of cosine, and the paper's projection head without BatchNorm. Otherwise as grmc_resnet50_nyu: resnet50, NYU Depth v2 training images,
# 480x640 crops, batch 64, queue K = 16384, tau = 0.07, SGD lr 0.015 / momentum 0.9 / wd 1e-4.
# Keys map one-to-one onto GradMoCo(...) (model), DataConfig (data) and
# TrainerConfig (trainer). Run:  grmc pretrain --config grmc_resnet50_nyu_paper --data /path/to/nyu_data.zip
method: grmc
model:
  arch: resnet50
  input_size: [480, 640]
  batch_size: 64
  queue_size: 16384
  temperature: 0.07
  key_momentum: 0.999
  proj_hidden_dim: 2048
  proj_out_dim: 128
  proj_batch_norm: false   # the paper's head: 2 FC layers + ReLU, no BatchNorm
  lr: 0.015
  momentum: 0.9
  weight_decay: 0.0001
  lr_schedule: step       # x lr_step_gamma every lr_step_epochs epochs
  lr_step_epochs: 30
  lr_step_gamma: 0.1
  input_standardize: false # RGB in [0, 1]; fine-tuning the export follows it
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
  run_dir: runs/grmc_resnet50_nyu_paper
  max_epochs: 200
  device: auto
  devices: 1
  precision: 32-true
  seed: 0
  checkpoint_every_n_steps: 500
