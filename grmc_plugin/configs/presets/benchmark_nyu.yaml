# grmc benchmark --nyu FILE: the paper's Implementation Details on NYU Depth v2.
# Pretraining at the native 480x640 (input_size null), batch 64, a queue of 16384 keys,
# key momentum 0.999, 200 epochs; fine-tuning Adam 1e-4, batch 4, 20 epochs (DenseDepth's).
# One device emulates shuffle-BN with 8 groups of 8 (bn_splits; ignored under DDP).
input_size: null
pretrain:
  model: {batch_size: 64, queue_size: 16384, key_momentum: 0.999, bn_splits: 8}
  trainer: {max_steps: null, max_epochs: 200, checkpoint_every_n_steps: 2000}
  data: {num_workers: 8}
finetune:
  model: {lr: 1.0e-4}
  trainer: {max_steps: null, max_epochs: 20, checkpoint_every_n_steps: 2000}
  data: {batch_size: 4, num_workers: 8}
