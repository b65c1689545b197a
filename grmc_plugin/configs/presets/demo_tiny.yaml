# grmc demo --tiny: a seconds-long smoke run (the tests use it); its numbers mean nothing.
input_size: [32, 32]
unlabeled_images: 8
pretrain:
  model: {batch_size: 4, queue_size: 8, bn_splits: 2}
  trainer: {max_steps: 2}
  probe: {every_n_steps: 1}
train_images: 20
labels: [2, 4]
finetune:
  trainer: {max_epochs: 1, min_steps: 2, val_every_n_steps: 1}
  data: {batch_size: 2, val_images: 4}
seeds: [0, 1]
pretrain_seeds: [0]
test_images: 4
