# grmc benchmark (no --nyu, --quick or --profile): CPU-sized, on the embedded synthetic scenes;
# hours on a laptop for the full grid of Tables 1-3.
input_size: [96, 128]
pretrain:
  model: {batch_size: 32, queue_size: 1024, key_momentum: 0.99, bn_splits: 4}
  trainer: {max_steps: 1000, max_epochs: null, checkpoint_every_n_steps: 500}
  data: {num_workers: 2}
finetune:
  model: {lr: 1.0e-4}
  trainer: {max_steps: 500, max_epochs: null, checkpoint_every_n_steps: 500}
  data: {batch_size: 8, num_workers: 2}
synthetic_unlabeled: 2000
synthetic_train: 1000
synthetic_test: 200
