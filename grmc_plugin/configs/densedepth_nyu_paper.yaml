# grmc finetune with the paper's protocol (docs/protocol.md): a DenseDepth
# decoder fine-tuned with Adam lr 1e-4, batch 4, for 20 epochs, with the authors' training
# loss: DenseDepth's SSIM + 0.1 L1 without its gradient term. Keys map one-to-one onto
# DepthModel(...) (model), FinetuneDataConfig (data) and TrainerConfig (trainer). Run:
#   grmc finetune --config densedepth_nyu_paper --encoder runs/grmc_resnet50_nyu_paper/encoder.safetensors \
#       --data nyu_data.zip --label-fraction 0.01
model:
  head: densedepth
  loss: densedepth_no_grad
  lr: 0.0001
  input_standardize: null   # as the encoder was pretrained (its export says)
data:
  batch_size: 4
trainer:
  run_dir: runs/densedepth_nyu_paper
  max_epochs: 20
