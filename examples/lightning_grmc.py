"""GRMC with plain PyTorch Lightning: lightly's dataset, a timm backbone and ``GradMoCo``.

The shape of lightly's ``examples/pytorch_lightning/moco.py``: build the
module, a DataLoader with the module's collate (RGB query, gradient-field key),
and fit. ``grmc pretrain`` adds resume, DDP flags, the depth probe and a full
config around exactly this.

    python examples/lightning_grmc.py --data /path/to/images --steps 500 --size 224 224
"""

from __future__ import annotations

import argparse

import pytorch_lightning as pl
import torch
from lightly.data import LightlyDataset

from grmc_plugin import GradMoCo


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a folder of images (read by lightly's LightlyDataset)")
    parser.add_argument("--arch", default="resnet18", help="any timm model name")
    parser.add_argument("--size", type=int, nargs=2, default=(96, 128), metavar=("H", "W"))
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--queue-size", type=int, default=512)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--num-workers", type=int, default=2)
    parser.add_argument("--out", default="runs/lightning_grmc/encoder.safetensors")
    args = parser.parse_args(argv)
    pl.seed_everything(0, workers=True)

    model = GradMoCo(arch=args.arch, input_size=tuple(args.size), batch_size=args.batch_size,
                     queue_size=args.queue_size, proj_batch_norm=True)
    dataset = LightlyDataset(input_dir=args.data)  # items: (PIL image, target, filename)
    loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch_size, shuffle=True, drop_last=True,
                                         collate_fn=model.collate_fn(), num_workers=args.num_workers)
    trainer = pl.Trainer(max_steps=args.steps, accelerator="auto", devices=1, logger=False,
                         enable_checkpointing=False, log_every_n_steps=10)
    trainer.fit(model, loader)
    # the query encoder, as a file that timm.create_model(..., pretrained_cfg_overlay=dict(file=...)) loads
    return str(model.export(args.out))


if __name__ == "__main__":
    print(f"query encoder -> {main()}")
