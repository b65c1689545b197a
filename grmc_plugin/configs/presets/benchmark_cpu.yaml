# grmc benchmark --profile cpu: Table 2 on the embedded scenes, on the protocol calibrated with
# random init and the prior alone on the validation scenes (benchmarks/calibrate.py).
# 1 / 10 / 100 % of a 1000-scene pool at 48x64; each budget trains 20 epochs of its labels (at
# least 150 steps) with Adam 1e-3 and a cosine decay. random, rotation, moco and grmc at 1 and
# 10 %, 5 fine-tuning seeds on 2 pretraining seeds, the frozen-encoder readout beside. 100 %
# (2500 steps a cell) is random init's alone: the top of the curve that the calibration and the
# label-efficiency factor read, within about 90 minutes on 2 cores.
arch: resnet18
tables: [2]
table2_methods: [random, rotation, moco, grmc]
methods: [random, rotation, moco, grmc]
seeds: [0, 1, 2, 3, 4]
pretrain_seeds: [0, 1]
label_fractions: [0.01, 0.1, 1.0]
whole_pool_methods: [random]
input_size: [48, 64]
pretrain:
  model:
    batch_size: 32
    lr_schedule: constant
    queue_size: 512
    key_momentum: 0.99
    bn_splits: 4
    proj_batch_norm: true
  trainer: {max_steps: 300, max_epochs: null, checkpoint_every_n_steps: 500}
  data: {num_workers: 0}
  probe: {every_n_steps: 50}
finetune:
  model: {lr: 1.0e-3, lr_schedule: cosine, fused_adam: true}
  trainer: {max_steps: null, max_epochs: 20, min_steps: 150, checkpoint_every_n_steps: 500}
  data: {batch_size: 8, num_workers: 0}
frozen_readout: true
synthetic_unlabeled: 2400
synthetic_train: 1000
synthetic_test: 100
jobs: 0
threads: 1
