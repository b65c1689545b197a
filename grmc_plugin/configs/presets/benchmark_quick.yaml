# grmc benchmark --quick: every cell of every table in a few CPU minutes; the numbers mean nothing.
# 200 training scenes make 1 % two labels: at 32x32 the deepest features are 1x1, and BatchNorm
# cannot train on a batch of one such map.
arch: resnet18
input_size: [32, 32]
pretrain:
  model: {batch_size: 8, queue_size: 16, key_momentum: 0.99, bn_splits: 2}
  trainer: {max_steps: 3, max_epochs: null, checkpoint_every_n_steps: 500}
  data: {num_workers: 0}
finetune:
  model: {lr: 1.0e-4}
  trainer: {max_steps: 3, max_epochs: null, checkpoint_every_n_steps: 500}
  data: {batch_size: 4, num_workers: 0}
synthetic_unlabeled: 16
synthetic_train: 200
synthetic_test: 8
share_pretraining: true
keep_checkpoints: false
threads: 1
