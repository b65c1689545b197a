# grmc benchmark (no --nyu, --quick or --profile): CPU-sized, on the embedded synthetic scenes;
# hours on a laptop for the full grid of Tables 1-3.
input_size: [96, 128]
pretrain_batch_size: 32
pretrain_model:
  queue_size: 1024
  key_momentum: 0.99
  bn_splits: 4
pretrain_steps: 1000
pretrain_epochs: null
finetune_batch_size: 8
finetune_steps: 500
finetune_epochs: null
finetune_lr: 1.0e-4
synthetic_unlabeled: 2000
synthetic_train: 1000
synthetic_test: 200
num_workers: 2
checkpoint_every: 500
