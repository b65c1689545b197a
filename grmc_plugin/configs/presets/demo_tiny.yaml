# grmc demo --tiny: a seconds-long smoke run (the tests use it); its numbers mean nothing.
input_size: [32, 32]
unlabeled_images: 8
pretrain_steps: 2
pretrain_batch_size: 4
pretrain_model: {queue_size: 8, bn_splits: 2}
probe_every: 1
train_images: 20
labels: [2, 4]
finetune_steps: 2
finetune_batch_size: 2
val_every: 1
val_images: 4
seeds: [0, 1]
pretrain_seeds: [0]
test_images: 4
finetune_epochs: 1
