"""The depth network (``DepthNet``: encoder + head, output in metres) and its Lightning module.

Every head outputs one channel at half the input resolution; ``DepthNet`` turns
that into metres. ``DepthModel`` is the Lightning module used for fine-tuning;
``predict_depth`` is the one-image inference helper.

    >>> import torch
    >>> from grmc_plugin.depth import DepthNet, build_encoder
    >>> encoder, arch, info = build_encoder("random", "resnet18", features_only=True)
    >>> net = DepthNet(encoder, head="fcrn").eval()
    >>> net(torch.rand(1, 3, 64, 96)).shape
    torch.Size([1, 1, 32, 48])
"""

from __future__ import annotations

import inspect
import os
import warnings
from typing import Annotated, Any, Literal, Mapping, Sequence

import numpy as np
import pytorch_lightning as pl
import torch
import torch.nn.functional as F
from lightly.utils.scheduler import cosine_schedule
from torch import nn

from grmc_plugin.declared import Bound, Positive, check_values, declarations
from grmc_plugin.depth.encoders import IMAGENET_PREFIX, build_encoder, normalization
from grmc_plugin.depth.heads import OUTPUT_KINDS, create_head, default_arch_for, default_loss_for, get_head
from grmc_plugin.errors import CheckpointError, ConfigError
from grmc_plugin.losses import depth_to_inverse, get_loss, inverse_to_depth
from grmc_plugin.metrics import compute_depth_metrics

__all__ = ["DepthNet", "DepthModel", "predict_depth", "resize_like"]


def resize_like(pred: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    """Bilinear resize of ``(B, 1, h, w)`` depth to ``size = (H, W)`` (identity if equal).

        >>> resize_like(torch.ones(1, 1, 4, 4), (8, 6)).shape
        torch.Size([1, 1, 8, 6])
    """
    size = (int(size[0]), int(size[1]))
    if tuple(pred.shape[-2:]) == size:
        return pred
    return F.interpolate(pred, size=size, mode="bilinear", align_corners=False)


# --------------------------------------------------------------------------------------
# the network
# --------------------------------------------------------------------------------------
class DepthNet(nn.Module):
    """Encoder + head; ``forward(image01)`` -> depth in metres at half resolution.

    ``image01`` is RGB in [0, 1], ``(B, 3, H, W)``; it is normalised here with the
    encoder's ``pretrained_cfg`` mean/std. The output is ``(B, 1, H//2, W//2)``
    metres. ``forward_raw`` returns what the head predicts (DenseDepth's inverse
    target for ``densedepth``), ``to_metres`` converts it.

        >>> from grmc_plugin.depth import DepthNet, build_encoder
        >>> net = DepthNet(build_encoder("random", "resnet18", features_only=True).encoder, head="densedepth").eval()
        >>> net.predict(torch.rand(2, 3, 64, 64), flip_tta=True).shape
        torch.Size([2, 1, 32, 32])
    """

    def __init__(self, encoder: nn.Module, head: str | nn.Module = "densedepth", *, standardize: bool = True,
                 **head_kwargs: Any) -> None:
        super().__init__()
        feature_info = getattr(encoder, "feature_info", None)
        if feature_info is None:
            raise ConfigError("DepthNet needs a timm encoder created with features_only=True")
        self.encoder = encoder
        self.head = create_head(head, feature_info, **head_kwargs) if isinstance(head, str) else head
        self.head_name = head if isinstance(head, str) else type(head).__name__
        kind = getattr(self.head, "output_kind", "metric")
        if kind not in OUTPUT_KINDS:
            raise ConfigError(f"head {self.head_name!r} has output_kind {kind!r}; expected 'metric' or 'inverse'")
        self.output_kind = kind
        # timm feature extractors say their layout: Swin-style encoders return
        # (B, H, W, C) maps, which the heads (and any conv decoder) take as NCHW.
        fmt = getattr(encoder, "output_fmt", "NCHW")
        self.channels_last_features = str(getattr(fmt, "value", fmt)).upper() == "NHWC"
        # standardize=False: RGB in [0, 1] as it is (the paper's protocol, for an encoder pretrained so)
        mean, std = normalization(encoder) if standardize else ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
        # Not persistent: they follow from the architecture, and keeping them out of
        # the state dict keeps checkpoints equal to encoder + head weights.
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)

    @staticmethod
    def output_size(height: int, width: int) -> tuple[int, int]:
        return max(height // 2, 1), max(width // 2, 1)

    def forward_raw(self, image01: torch.Tensor) -> torch.Tensor:
        if image01.ndim != 4 or image01.shape[1] != 3:
            raise ValueError(f"DepthNet expects RGB images (B, 3, H, W) in [0, 1], got shape {tuple(image01.shape)}")
        x = (image01 - self.mean.to(image01.dtype)) / self.std.to(image01.dtype)
        features = self.encoder(x)
        if self.channels_last_features:
            features = [f.permute(0, 3, 1, 2) for f in features]
        size = self.output_size(*image01.shape[-2:])
        out = self.head(list(features), size)
        if out.ndim != 4 or out.shape[1] != 1 or tuple(out.shape[-2:]) != size:
            raise RuntimeError(f"head {self.head_name!r} returned shape {tuple(out.shape)}, expected (B, 1, {size[0]}, {size[1]})")
        return out

    def to_metres(self, raw: torch.Tensor) -> torch.Tensor:
        """Head output -> metres (the one place this conversion happens)."""
        return inverse_to_depth(raw) if self.output_kind == "inverse" else raw

    def raw_for_domain(self, raw: torch.Tensor, domain: str) -> torch.Tensor:
        """The head output expressed in a loss's domain (``metric`` or ``inverse``)."""
        if domain == self.output_kind:
            return raw
        metres = self.to_metres(raw)
        return depth_to_inverse(metres) if domain == "inverse" else metres

    def forward(self, image01: torch.Tensor) -> torch.Tensor:
        return self.to_metres(self.forward_raw(image01))

    @torch.no_grad()
    def predict(
        self, image01: torch.Tensor, flip_tta: bool = True, output_size: Sequence[int] | None = None
    ) -> torch.Tensor:
        """Depth in metres, ``(B, 1, H//2, W//2)`` or bilinearly resized to ``output_size``.

        With ``flip_tta`` the result is the mean (in metres) of the prediction
        and the un-flipped prediction of the horizontally flipped image.
        Runs in the module's current mode; call ``.eval()`` first.
        """
        depth = self(image01)
        if flip_tta:
            flipped = self(torch.flip(image01, dims=[-1]))
            depth = 0.5 * (depth + torch.flip(flipped, dims=[-1]))
        if output_size is not None:
            depth = resize_like(depth, output_size)
        return depth


#: DepthModel arguments that the optimizer and its schedule are built from
OPTIMIZER_SETTINGS = ("lr", "freeze_encoder", "encoder_lr_scale", "fused_adam", "lr_schedule")


def optimizer_settings_changed(saved: Mapping[str, Any], ours: Mapping[str, Any]) -> str | None:
    """Why a run with hyper-parameters ``ours`` cannot resume a checkpoint saved with ``saved`` (``None``: it can).

    Lightning restores a resumed run's optimizer and lr schedule from the
    checkpoint, each parameter group with the lr it saved: another split of the
    parameters would be a traceback from torch, another lr, scale, schedule or
    kernel silently ignored.
    """

    defaults = {n: p.default for n, p in inspect.signature(DepthModel.__init__).parameters.items()}
    for key in OPTIMIZER_SETTINGS:
        then, now = saved.get(key, defaults[key]), ours.get(key, defaults[key])
        if then != now:
            return (f"checkpoint was fine-tuned with model.{key}={then!r}, this run has {now!r}: the resumed "
                    "optimizer would keep the checkpoint's; resume with the same setting, or start a new run")
    return None


def _as_net(model: nn.Module) -> DepthNet:
    if isinstance(model, DepthNet):
        return model
    net = getattr(model, "net", None)
    if isinstance(net, DepthNet):
        return net
    raise TypeError(f"expected a DepthNet or DepthModel, got {type(model).__name__}")


@torch.no_grad()
def predict_depth(
    model: nn.Module, rgb: np.ndarray | torch.Tensor, *, flip_tta: bool = True, device: str | torch.device | None = None
) -> np.ndarray:
    """Depth map (metres, float32 ``H x W``) for one RGB image at its native resolution.

    ``rgb`` is ``H x W x 3`` uint8 (RGB order, as the datasets return it) or a
    float ``(3, H, W)`` tensor in [0, 1]. The network sees the image as it is
    and its half-resolution output is upsampled bilinearly to ``H x W``.
    """
    net = _as_net(model)
    if device is None:
        device = next(net.parameters()).device
    if isinstance(rgb, np.ndarray):
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"expected an H x W x 3 RGB image, got shape {rgb.shape}")
        scale = 255.0 if rgb.dtype == np.uint8 else 1.0
        # a copy: arrays from PIL are read-only, and torch warns about wrapping those
        image = torch.from_numpy(np.array(rgb, copy=True)).permute(2, 0, 1).float() / scale
    else:
        image = rgb.float()
    if image.ndim == 3:
        image = image[None]
    was_training = net.training
    net.eval()
    try:
        depth = net.predict(image.to(device), flip_tta=flip_tta, output_size=image.shape[-2:])
    finally:
        net.train(was_training)
    return depth[0, 0].float().cpu().numpy()


# --------------------------------------------------------------------------------------
# Lightning module
# --------------------------------------------------------------------------------------
def _resize_target(depth: torch.Tensor, mask: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    # Nearest neighbour for both: never invents a depth between foreground and
    # background at an edge, and keeps each depth value paired with its own
    # validity bit (a mix of valid/invalid pixels cannot leak into the target).
    if tuple(depth.shape[-2:]) == tuple(size):
        return depth, mask
    depth = F.interpolate(depth.float(), size=size, mode="nearest")
    mask = F.interpolate(mask.float(), size=size, mode="nearest") > 0.5
    return depth, mask


class DepthModel(pl.LightningModule):
    """Fine-tuning module: ``DepthNet`` + loss + Adam, the depth network every initialization is scored with.

    Every argument is a plain value, so a YAML config's ``model:`` section maps onto it:

    * ``encoder``: ``"random"``, ``"imagenet:<file>"``, an exported encoder or a pretraining
      ``.ckpt`` (see ``build_encoder``); ``arch``: the timm encoder (``None``: the export's own,
      else the head's ``default_arch``); ``encoder_taps``: which encoder maps the head sees
      (``"auto"``: DenseDepth's for DenseNets, timm's ``feature_info`` otherwise);
    * ``head``: a registered head; ``loss``: a registered depth loss, ``None`` for the head's
      ``default_loss``;
    * ``lr`` (Adam), ``min_depth`` / ``max_depth`` (metres: predictions are clipped to this range
      for validation, ground truth outside it is not scored), ``decoder_width``;
    * ``freeze_encoder``: train the head alone (the frozen-encoder protocol, which isolates what
      the encoder holds); its BatchNorm statistics still come from the labeled images;
    * ``encoder_lr_scale``: the encoder's lr is ``lr x encoder_lr_scale``, the head's ``lr``, so a
      pretrained encoder can adapt gently while a new head learns fast;
    * ``input_standardize``: RGB normalized with the encoder's mean / std (``True``) or in [0, 1]
      (``False``, the paper's); ``None`` follows the export's metadata;
    * ``fused_adam``: Adam as one fused kernel per step: the same update, much faster on the CPU
      (docs/performance.md), but rounded differently, so it is off by default and earlier runs
      reproduce; ``grmc demo`` turns it on;
    * ``lr_schedule``: ``"constant"`` (DenseDepth's) or ``"cosine"`` (to 0 at the last step, so a
      few-label run is scored where it settled, not wherever its last batches left it);
    * ``encoder_source``: provenance only, filled in when a checkpoint is saved.

    Batches are dicts ``{"image": (B,3,H,W) in [0,1], "depth": (B,1,H,W) m, "mask": (B,1,H,W) bool}``.
    A saved checkpoint records ``encoder="random"`` and the resolved ``arch`` (the weights are in
    the checkpoint), so ``DepthModel.load_from_checkpoint(path, weights_only=True)`` works without
    the original encoder file.

        >>> model = DepthModel(encoder="random", arch="resnet18", head="fcrn")
        >>> model.net(torch.rand(1, 3, 64, 64)).shape
        torch.Size([1, 1, 32, 32])
    """

    def __init__(
        self,
        encoder: str = "random",
        arch: str | None = None,
        head: str = "densedepth",
        lr: Positive = 1e-4,
        max_depth: Positive = 10.0,  # metres
        min_depth: Positive = 1e-3,  # below max_depth (checked below)
        loss: str | None = None,
        # decoder channels / deepest encoder channels
        decoder_width: Annotated[float, Bound(gt=0, le=8)] = 0.5,
        freeze_encoder: bool = False,
        encoder_source: str | None = None,
        input_standardize: bool | None = None,
        encoder_taps: str = "auto",
        fused_adam: bool = False,
        lr_schedule: Literal["constant", "cosine"] = "constant",
        encoder_lr_scale: Positive = 1.0,
    ) -> None:
        super().__init__()
        self.check_arguments({k: v for k, v in dict(locals()).items() if k not in ("self", "__class__")})
        encoder = os.fspath(encoder)
        if arch is None and (encoder == "random" or encoder.startswith(IMAGENET_PREFIX)):
            arch = default_arch_for(head)  # before save_hyperparameters: the checkpoint records it
        self.loss_fn, self.loss_domain = get_loss(loss if loss is not None else default_loss_for(head))
        self.save_hyperparameters()

        enc, resolved_arch, info = build_encoder(encoder, arch, features_only=True, taps=encoder_taps)
        self.arch = resolved_arch
        self.encoder_info = info
        # None: as the encoder was pretrained (its export says), standardized otherwise
        exported = (info.get("metadata") or {}).get("input_standardize")
        self.input_standardize = input_standardize if input_standardize is not None else exported is not False
        self.net = DepthNet(enc, head=head, decoder_width=decoder_width, standardize=self.input_standardize)
        if freeze_encoder:
            self.net.encoder.requires_grad_(False)

    @classmethod
    def check_arguments(cls, args: Mapping[str, Any]) -> None:
        """A one-line :class:`ConfigError` for the first bad constructor argument, before anything is built.

        Every declared type and range, the head and loss names, and the rules that tie two arguments
        together; ``grmc benchmark`` and ``grmc demo`` check their ``finetune.model`` section with it.
        """
        check_values(args, declarations(DepthModel))
        get_head(args["head"])  # fail on an unknown head before building a large encoder
        if args.get("loss") is not None:
            get_loss(args["loss"])
        if not args["min_depth"] < args["max_depth"]:
            raise ConfigError(f"need 0 < min_depth < max_depth, got min_depth={args['min_depth']}, "
                              f"max_depth={args['max_depth']}")
        if args["freeze_encoder"] and args["encoder_lr_scale"] != 1:
            raise ConfigError(f"encoder_lr_scale={args['encoder_lr_scale']!r} with freeze_encoder: true: a frozen "
                              "encoder has no lr; set one or the other")

    # -- checkpoint: rebuild from the checkpoint's weights, not the encoder file --
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        hp = checkpoint.get(self.CHECKPOINT_HYPER_PARAMS_KEY)
        if isinstance(hp, dict):
            if hp.get("encoder") != "random" and not hp.get("encoder_source"):
                hp["encoder_source"] = hp.get("encoder")
            hp["encoder"] = "random"
            hp["arch"] = self.arch
            hp["input_standardize"] = self.input_standardize

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # Lightning calls this before it restores the optimizer, except under FSDP (optimizer first);
        # grmc finetune checks the same before fitting (finetuning._check_resume_optimizer).
        problem = optimizer_settings_changed(checkpoint.get(self.CHECKPOINT_HYPER_PARAMS_KEY) or {}, self.hparams)
        if problem:
            raise CheckpointError(problem)

    def forward(self, image01: torch.Tensor) -> torch.Tensor:
        return self.net(image01)

    def predict(
        self, image01: torch.Tensor, flip_tta: bool = True, output_size: Sequence[int] | None = None
    ) -> torch.Tensor:
        """See ``DepthNet.predict`` (metres, half resolution unless ``output_size``)."""
        return self.net.predict(image01, flip_tta=flip_tta, output_size=output_size)

    def _loss(self, batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        image = batch["image"]
        raw = self.net.forward_raw(image)
        depth, mask = batch["depth"], batch.get("mask")
        if mask is None:
            mask = depth > 0
        if depth.ndim == 3:
            depth, mask = depth[:, None], mask[:, None]
        depth_s, mask_s = _resize_target(depth, mask.bool(), tuple(raw.shape[-2:]))
        loss = self.loss_fn(self.net.raw_for_domain(raw, self.loss_domain), depth_s.to(raw.dtype), mask_s)
        return loss, raw

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        loss, _ = self._loss(batch)
        self.log("train/loss", loss, prog_bar=True, batch_size=batch["image"].shape[0])
        return loss

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        loss, raw = self._loss(batch)
        bs = batch["image"].shape[0]
        self.log("val/loss", loss, prog_bar=True, batch_size=bs, sync_dist=True)
        depth = batch["depth"]
        mask = batch.get("mask")
        if depth.ndim == 3:
            depth = depth[:, None]
            mask = mask[:, None] if mask is not None else None
        pred = resize_like(self.net.to_metres(raw).detach().float(), depth.shape[-2:])
        try:
            metrics = compute_depth_metrics(
                pred, depth, mask, min_depth=self.hparams.min_depth, max_depth=self.hparams.max_depth
            )
        except ValueError:  # no valid ground truth in this batch: nothing to score, but say so
            self._val_unscored[0] += 1
            return
        finally:
            self._val_unscored[1] += 1
        for key in ("d1", "d2", "d3", "rel", "rms", "log10"):
            self.log(f"val/{key}", metrics[key], prog_bar=key in ("d1", "rel"), batch_size=bs, sync_dist=True)

    def on_validation_epoch_start(self) -> None:
        self._val_unscored = [0, 0]  # [batches without valid ground truth, batches]

    def on_validation_epoch_end(self) -> None:
        skipped, total = getattr(self, "_val_unscored", (0, 0))
        if skipped and not getattr(self, "_warned_unscored", False):
            self._warned_unscored = True  # once per run: the same batches are skipped every time
            warnings.warn(f"validation: {skipped} of {total} batches have no valid ground-truth depth in "
                          f"[{self.hparams.min_depth}, {self.hparams.max_depth}] m and are not scored; val/d1, "
                          "val/rel, ... average the other batches", stacklevel=1)

    def configure_optimizers(self) -> Any:
        optimizer = self._adam(self._param_groups())
        if self.hparams.get("lr_schedule", "constant") == "constant":
            return optimizer

        total = max(1, int(self.trainer.estimated_stepping_batches))
        # as in pretraining (MoCoBase): one extra step keeps the last real update at lr > 0
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: cosine_schedule(min(step, total), total + 1, 1.0, 0.0))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def _param_groups(self) -> list[dict[str, Any]]:
        """Trainable parameters as Adam groups: the encoder's at ``lr x encoder_lr_scale``, the rest at ``lr``."""
        encoder = {id(p) for p in self.net.encoder.parameters()}
        trainable = [p for p in self.parameters() if p.requires_grad]
        scale = float(self.hparams.get("encoder_lr_scale", 1.0))
        if scale == 1.0:  # one group, as before the option existed (the same optimizer state layout)
            return [{"params": trainable, "lr": self.hparams.lr}]
        return [{"params": [p for p in trainable if id(p) in encoder], "lr": self.hparams.lr * scale},
                {"params": [p for p in trainable if id(p) not in encoder], "lr": self.hparams.lr}]

    def _adam(self, params: list[dict[str, Any]]) -> torch.optim.Optimizer:
        if not self.hparams.get("fused_adam", False):
            return torch.optim.Adam(params, lr=self.hparams.lr)
        try:
            return torch.optim.Adam(params, lr=self.hparams.lr, fused=True)
        except RuntimeError as err:  # fused kernels: CUDA, and the CPU from torch 2.4
            raise ConfigError(f"model.fused_adam: {err} (torch {torch.__version__}); set fused_adam to false") \
                from None
