"""Online depth probe: how much depth a *frozen* encoder's features already hold.

Contrastive losses say little about the downstream task (a loss can fall while
the features become useless for depth, or rise while they improve), so every
``every_n_steps`` optimizer steps :class:`DepthProbe` fits a closed-form ridge
readout of log-depth on the encoder's frozen multi-level features and logs its
d1 / rel on held-out labeled images (``probe/d1``, ``probe/rel``, ...). It plays
the role of solo-learn's online linear evaluation and lightly's kNN callback,
for dense depth instead of classes.

The readout is per pixel: every feature level of the encoder is bilinearly
resized to stride 4 and concatenated (resnet18: 1,024 channels), standardized
with the statistics of the probe's training pixels, and mapped to log-depth
by ridge regression. The ridge strength is picked on a quarter of the probe's
*training* images, so the held-out images are scored once. The readout is
deterministic (no SGD, no seed) and costs a few seconds at demo scale.

Example::

    >>> import torch, timm
    >>> from grmc_plugin.probe import DepthProbe
    >>> from grmc_plugin.data.synthetic import SyntheticRGBD
    >>> data = SyntheticRGBD(num_images=8, size=(48, 64), split="train", seed=3)
    >>> probe = DepthProbe(data, num_train=6, num_val=2, every_n_steps=10)
    >>> scores = probe.score(timm.create_model("resnet18", num_classes=0))
    >>> sorted(k for k in scores if k in ("d1", "rel"))
    ['d1', 'rel']
"""

from __future__ import annotations

from typing import Any, Sequence

import pytorch_lightning as pl
import torch
import torch.nn.functional as F
from torch import nn

from grmc_plugin.data.transforms_depth import sample_to_tensors
from grmc_plugin.errors import ConfigError, DataFormatError
from grmc_plugin.metrics import compute_depth_metrics
from grmc_plugin.transforms import IMAGENET_MEAN, IMAGENET_STD

__all__ = ["DepthProbe", "encoder_feature_maps"]

#: ridge strengths tried (relative to the number of training pixels, on standardized features)
RIDGE_GRID = (1e-3, 1e-2, 1e-1, 1.0, 10.0)


def encoder_feature_maps(encoder: nn.Module, x: torch.Tensor) -> list[torch.Tensor]:
    """Every feature level of a timm encoder: ``features_only`` models or any model with ``forward_intermediates``."""
    if getattr(encoder, "feature_info", None) is not None and not hasattr(encoder, "forward_head"):
        return list(encoder(x))  # a features_only model (the depth network's encoder)
    forward_intermediates = getattr(encoder, "forward_intermediates", None)
    if forward_intermediates is None:
        raise ConfigError(f"the depth probe needs a timm encoder with forward_intermediates(); "
                          f"{type(encoder).__name__} has none (disable the probe for this architecture)")
    maps = forward_intermediates(x, intermediates_only=True)
    # ViT-like models return NHWC or token grids for some settings; the heads'
    # contract (and this probe's) is NCHW feature maps.
    return [m for m in maps if m.ndim == 4]


class DepthProbe(pl.Callback):
    """Every ``every_n_steps`` steps, score a ridge depth readout of the frozen query encoder.

    Args:
        dataset: any labeled dataset the project reads (synthetic scenes, an
            NYU / Make3D dataset): samples with ``rgb`` (H, W, 3) and ``depth``
            (metres). The first ``num_train`` samples fit the readout, the next
            ``num_val`` score it; they must not be pretraining images you report on.
        every_n_steps: probe period in optimizer steps; the probe also runs
            before the first step (step 0) and after the last one.
        input_size: (H, W) every probe image is resized to (default: the
            dataset's own size, which must then be one size).
        mean, std: the query normalization the method trains with.
        max_depth: metres; ground truth beyond it is not scored.
        batch_size: images per feature-extraction batch.
    """

    def __init__(self, dataset: Any, *, every_n_steps: int = 50, num_train: int = 64, num_val: int = 32,
                 input_size: Sequence[int] | None = None, mean: Sequence[float] = IMAGENET_MEAN,
                 std: Sequence[float] = IMAGENET_STD, max_depth: float = 10.0, batch_size: int = 16) -> None:
        if every_n_steps < 1:
            raise ConfigError(f"probe every_n_steps must be >= 1, got {every_n_steps}")
        if num_train < 4 or num_val < 1:
            raise ConfigError(f"the probe needs num_train >= 4 and num_val >= 1, got {num_train} / {num_val}")
        if len(dataset) < num_train + num_val:
            raise ConfigError(f"the probe's dataset has {len(dataset)} samples, fewer than "
                              f"num_train + num_val = {num_train + num_val}")
        self.every_n_steps = int(every_n_steps)
        self.max_depth = float(max_depth)
        self.batch_size = int(batch_size)
        self.mean = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
        self.std = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
        images, depths = self._load(dataset, num_train + num_val, input_size)
        self.train_images, self.val_images = images[:num_train], images[num_train:]
        self.train_depths, self.val_depths = depths[:num_train], depths[num_train:]
        self.history: list[dict[str, float]] = []
        self._last_step: int | None = None

    @staticmethod
    def _load(dataset: Any, n: int, size: Sequence[int] | None) -> tuple[torch.Tensor, torch.Tensor]:
        images, depths = [], []
        for i in range(n):
            t = sample_to_tensors(dataset[i], evaluation=True, index=i)
            name = str(t["name"])
            depth = torch.where(t["mask"], t["depth"], 0.0)[None]
            image = t["image"][None]
            if size is not None and tuple(image.shape[-2:]) != tuple(size):
                image = F.interpolate(image, size=tuple(size), mode="bilinear", align_corners=False)
                depth = F.interpolate(depth, size=tuple(size), mode="nearest")
            if images and image.shape != images[0].shape:
                raise DataFormatError(f"probe sample {name!r} is {tuple(image.shape[-2:])}, the first was "
                                      f"{tuple(images[0].shape[-2:])}: pass input_size to resize them")
            images.append(image)
            depths.append(depth)
        return torch.cat(images), torch.cat(depths)

    # ---------------------------------------------------------------- features
    @torch.no_grad()
    def features(self, encoder: nn.Module, images: torch.Tensor) -> torch.Tensor:
        """(N, C, H/4, W/4) concatenated multi-level features of ``images`` in [0, 1]."""
        device = next(encoder.parameters()).device
        grid = (max(images.shape[-2] // 4, 1), max(images.shape[-1] // 4, 1))
        out = []
        for start in range(0, len(images), self.batch_size):
            x = images[start:start + self.batch_size].to(device)
            x = (x - self.mean.to(device)) / self.std.to(device)
            maps = encoder_feature_maps(encoder, x)
            out.append(torch.cat([F.interpolate(m.float(), size=grid, mode="bilinear", align_corners=False)
                                  for m in maps], dim=1).cpu())
        return torch.cat(out)

    @staticmethod
    def _rows(feats: torch.Tensor, depths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        target = F.interpolate(depths, size=feats.shape[-2:], mode="nearest")[:, 0]
        x = feats.permute(0, 2, 3, 1).reshape(-1, feats.shape[1]).double()
        y = target.reshape(-1).double()
        keep = y > 0
        return x[keep], torch.log(y[keep])

    # ---------------------------------------------------------------- readout
    @staticmethod
    def _design(x: torch.Tensor, stats: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """Standardized features with a bias column (the last)."""
        mu, sd = stats
        return torch.cat([(x - mu) / sd, torch.ones(*x.shape[:-1], 1, dtype=x.dtype)], dim=-1)

    @staticmethod
    def _solve(gram: torch.Tensor, zty: torch.Tensor, n: int, ridge: float) -> torch.Tensor:
        reg = ridge * n * torch.eye(gram.shape[0], dtype=gram.dtype)
        reg[-1, -1] = 0  # the bias is not shrunk
        return torch.linalg.solve(gram + reg, zty)

    def score(self, encoder: nn.Module) -> dict[str, float]:
        """Fit the readout on the probe's training images and score it on its held-out images."""

        was_training = encoder.training
        encoder.eval()  # frozen: running BN statistics, no dropout
        try:
            train_f = self.features(encoder, self.train_images)
            val_f = self.features(encoder, self.val_images)
        finally:
            encoder.train(was_training)
        # choose the ridge on a quarter of the training images, then refit on all;
        # the rows of the two parts are disjoint, so the full Gram matrix is their sum
        cut = max(1, len(train_f) * 3 // 4)
        xa, ya = self._rows(train_f[:cut], self.train_depths[:cut])
        xb, yb = self._rows(train_f[cut:], self.train_depths[cut:])
        x = torch.cat([xa, xb])
        stats = (x.mean(0), x.std(0).clamp_min(1e-6))
        za, zb = self._design(xa, stats), self._design(xb, stats)
        gram_a, gram_b = za.T @ za, zb.T @ zb
        errors = {r: float(((zb @ self._solve(gram_a, za.T @ ya, len(za), r) - yb) ** 2).mean())
                  for r in RIDGE_GRID}
        ridge = min(errors, key=errors.get)
        w = self._solve(gram_a + gram_b, za.T @ ya + zb.T @ yb, len(x), ridge)
        log_depth = (self._design(val_f.permute(0, 2, 3, 1).double(), stats) @ w)[:, None].float()
        pred = F.interpolate(log_depth, size=self.val_depths.shape[-2:], mode="bilinear", align_corners=False)
        pred = torch.exp(pred).clamp(1e-3, self.max_depth)
        m = compute_depth_metrics(pred, self.val_depths, self.val_depths > 0, max_depth=self.max_depth)
        return {"d1": m["d1"], "rel": m["rel"], "rms": m["rms"], "ridge": ridge}

    # ---------------------------------------------------------------- callback
    def _run(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        step = int(trainer.global_step)
        if step == self._last_step:
            return
        self._last_step = step
        encoder = getattr(pl_module, "query_encoder", None)
        if encoder is None:
            encoder = pl_module.backbone
        scores = self.score(encoder)  # every rank computes it (cheap) so DDP logging stays in step
        self.history.append({"step": step, **scores})
        metrics = {f"probe/{k}": v for k, v in scores.items() if k != "ridge"}
        for logger in trainer.loggers:
            logger.log_metrics(metrics, step=step)

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._run(trainer, pl_module)

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, *args: Any) -> None:
        if trainer.global_step % self.every_n_steps == 0:
            self._run(trainer, pl_module)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._run(trainer, pl_module)
