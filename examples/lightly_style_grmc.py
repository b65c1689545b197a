"""GRMC in a plain PyTorch loop, the way lightly's own examples write MoCo.

No Lightning, no grmc_plugin method class: a timm backbone, lightly's
``MoCoProjectionHead``, ``NTXentLoss`` with a memory bank (the queue), and
``update_momentum`` for the key encoder. The only GRMC-specific piece is
``GradientFieldCollate``: it turns each image into an (RGB query,
gradient-field key) pair, so it is the place where GRMC differs from MoCo.

    python examples/lightly_style_grmc.py                       # embedded synthetic scenes
    python examples/lightly_style_grmc.py --data /path/to/images --steps 500 --size 224 224

The encoder it saves loads with ``timm.create_model(arch, pretrained=True,
pretrained_cfg_overlay=dict(file=..., num_classes=0))``. For real runs use
``grmc pretrain``: it adds checkpoints, resume, DDP, mixed precision, shuffle-BN
and the depth probe around the same parts.
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import timm
import torch
from lightly.data import LightlyDataset
from lightly.loss import NTXentLoss
from lightly.models.modules import MoCoProjectionHead
from lightly.models.utils import deactivate_requires_grad, update_momentum
from safetensors.torch import save_file

from grmc_plugin.data.synthetic import SyntheticRGBD
from grmc_plugin.transforms import GradientFieldCollate


class GRMC(torch.nn.Module):
    """Query encoder + head, and their momentum copies for the gradient-field key."""

    def __init__(self, arch: str, proj_dim: int = 128) -> None:
        super().__init__()
        self.backbone = timm.create_model(arch, pretrained=False, num_classes=0)
        self.projection_head = MoCoProjectionHead(self.backbone.num_features, 512, proj_dim, batch_norm=True)
        self.backbone_momentum = copy.deepcopy(self.backbone)
        self.projection_head_momentum = copy.deepcopy(self.projection_head)
        deactivate_requires_grad(self.backbone_momentum)
        deactivate_requires_grad(self.projection_head_momentum)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.projection_head(self.backbone(rgb))

    def forward_momentum(self, field: torch.Tensor) -> torch.Tensor:
        return self.projection_head_momentum(self.backbone_momentum(field)).detach()


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", help="image folder (default: embedded synthetic scenes)")
    parser.add_argument("--arch", default="resnet18")
    parser.add_argument("--size", type=int, nargs=2, default=(96, 128), metavar=("H", "W"))
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--queue-size", type=int, default=512)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--out", default="runs/lightly_style_grmc/encoder.safetensors")
    args = parser.parse_args(argv)
    torch.manual_seed(0)

    if args.data:
        dataset = LightlyDataset(input_dir=args.data)  # items: (PIL image, target, filename)
    else:
        dataset = SyntheticRGBD(num_images=20 * args.batch_size, size=tuple(args.size), split="unlabeled",
                                load_depth=False)
    collate = GradientFieldCollate(input_size=tuple(args.size))
    loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch_size, shuffle=True, drop_last=True,
                                         collate_fn=collate)
    model = GRMC(args.arch)
    criterion = NTXentLoss(temperature=0.07, memory_bank_size=(args.queue_size, 128))
    optimizer = torch.optim.SGD(model.parameters(), lr=0.015, momentum=0.9, weight_decay=1e-4)

    step = 0
    while step < args.steps:
        for rgb, field in loader:
            update_momentum(model.backbone, model.backbone_momentum, m=0.99)
            update_momentum(model.projection_head, model.projection_head_momentum, m=0.99)
            loss = criterion(model(rgb), model.forward_momentum(field))
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            if step % 10 == 0:
                print(f"step {step:4d}  loss {loss.item():.3f}")
            step += 1
            if step == args.steps:
                break

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.backbone.state_dict().items()}, str(out))
    print(f"query encoder -> {out}")
    return out


if __name__ == "__main__":
    main()
