#!/usr/bin/env bash
# The pretraining ablations behind grmc demo's settings (issue 9, "why does the loss rise?").
#
# Each run is `grmc pretrain` of a ResNet-18 at 72x96, batch 32, key momentum 0.99, SGD lr 0.015,
# on a folder of the embedded synthetic scenes (rendered once, exactly the images the demo uses),
# with the online depth probe on the synthetic validation scenes. Compare
# OUT/NAME/logs/version_0/metrics.csv: train/loss, train/pos_sim, train/neg_sim, train/batch_sim
# and probe/d1. One seed each; about 2-4 minutes per run on 2 cores, sequentially.
# RUNS="name1 name2" runs only those (e.g. two shells with disjoint RUNS share the cores).
#
#   bash benchmarks/pretraining_diagnosis.sh [OUT] [STEPS]
set -euo pipefail
OUT=${1:-runs/pretraining_diagnosis}
STEPS=${2:-200}
GRMC=${GRMC:-grmc}
PY=${PYTHON:-python}
RUNS=${RUNS:-}

render() {  # render() N: the first N unlabeled synthetic scenes as PNGs (skipped when present)
  "$PY" -c "from grmc_plugin.experiments import materialize_unlabeled as m; m('$OUT/data$1', $1, (72, 96))"
}

run() {  # run NAME IMAGES QUEUE [extra grmc pretrain flags...]
  local name=$1 images=$2 queue=$3
  shift 3
  if [ -n "$RUNS" ] && [[ " $RUNS " != *" $name "* ]]; then return 0; fi
  render "$images"
  "$GRMC" pretrain --data "$OUT/data$images" --arch resnet18 --input-size 72 96 --batch-size 32 \
    --queue-size "$queue" --max-steps "$STEPS" --lr 0.015 --set model.key_momentum=0.99 --device cpu \
    --num-workers 0 --no-progress --run-dir "$OUT/$name" \
    --set probe.data=synthetic --set probe.every_n_steps=50 "$@"
}

# the old demo: 800 images (fewer than the 1024 queue slots), cosine lr to 0, one BN group
run old_demo 800 1024
# more distinct images than queue slots x 4
run images_4800 4800 1024
# a faster / slower key encoder, a fresher queue
run momentum_0.9 4800 1024 --set model.key_momentum=0.9
run queue_256 4800 256
# single-device shuffle-BN, with the cosine and with a constant lr
run bn_splits_4 4800 1024 --set model.bn_splits=4
run bn_splits_4_constant 4800 1024 --set model.bn_splits=4 --set model.lr_schedule=constant
# the demo's data and queue, without and with BatchNorm in the projection head (grmc demo uses the latter)
run demo_grmc 2400 512 --set model.bn_splits=4 --set model.lr_schedule=constant
run demo_moco 2400 512 --method moco --set model.bn_splits=4 --set model.lr_schedule=constant
run demo_grmc_head_bn 2400 512 --set model.bn_splits=4 --set model.lr_schedule=constant --set model.proj_batch_norm=true
run demo_moco_head_bn 2400 512 --method moco --set model.bn_splits=4 --set model.lr_schedule=constant \
  --set model.proj_batch_norm=true
# the pretraining lr with BatchNorm in the head (the demo's 0.015 is the paper's, at batch 64):
# does a larger step learn faster within the demo's 125 steps, for grmc and moco alike?
for lr in 0.03 0.06; do
  run "demo_grmc_head_bn_lr$lr" 2400 512 --set model.bn_splits=4 --set model.lr_schedule=constant \
    --set model.proj_batch_norm=true --lr "$lr"
  run "demo_moco_head_bn_lr$lr" 2400 512 --method moco --set model.bn_splits=4 --set model.lr_schedule=constant \
    --set model.proj_batch_norm=true --lr "$lr"
done
