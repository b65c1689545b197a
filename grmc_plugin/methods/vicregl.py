"""``vicregl``: VICRegL (Bardes et al. 2022), VICReg on pooled features plus VICReg between matched map locations.

Composed from lightly's parts: ``VICRegLLoss`` (global VICReg and the local
terms, matching locations by feature distance and by their position in the
image), ``VICRegProjectionHead`` (the global expander), lightly's VICRegL
local head ``VicRegLLocalProjectionHead`` (``lightly.models.modules.heads``;
not exported by ``lightly.models.modules``) and ``VICRegLTransform`` (views
with the grid of image positions their feature-map locations come from).

Example::

    >>> import numpy as np, torch
    >>> from grmc_plugin.methods.vicregl import VICRegL
    >>> model = VICRegL(arch="resnet18", input_size=(48, 64), batch_size=2, proj_hidden_dim=16, proj_out_dim=16,
    ...                 local_proj_dim=8)
    >>> views, grids, local_views, local_grids = model.collate_fn()([np.zeros((60, 80, 3), np.uint8)] * 2)
    >>> tuple(views.shape), tuple(grids.shape)  # 2 global views; a grid point per location of the 2 x 2 map
    ((2, 2, 3, 48, 64), (2, 2, 2, 2, 2))
    >>> bool(torch.isfinite(model.training_step((views, grids, local_views, local_grids), 0)))
    True
"""

from __future__ import annotations

import warnings
from typing import Annotated, Any, Mapping, Sequence

import torch
from lightly.loss import VICRegLLoss
from lightly.models.modules.heads import VICRegProjectionHead, VicRegLLocalProjectionHead
from lightly.transforms import VICRegLTransform
from lightly.transforms.random_crop_and_flip_with_grid import (
    Location,
    RandomResizedCropAndFlip,
    RandomResizedCropWithLocation,
)

from grmc_plugin.checks import check_range
from grmc_plugin.declared import Bound, NonNegative, NonNegativeInt, PositiveInt, Probability
from grmc_plugin.errors import ConfigError
from grmc_plugin.methods.base import PretrainMethod
from grmc_plugin.methods.dense import feature_grid, features_and_pooled
from grmc_plugin.methods.views import Fraction, JitterStrength, numpy_seeded_by_torch
from grmc_plugin.registry import register_method
from grmc_plugin.transforms import first_image, target_ratio, to_pil_rgb

__all__ = ["VICRegL", "GridCropAndFlip", "VICRegLViews", "VICRegLCollate", "LOCAL_CROP_FRACTION"]

#: The paper's local crop side over its global one (96 / 224); local crops scale with ``input_size``.
LOCAL_CROP_FRACTION = 96 / 224
#: The expander's width over the encoder's pooled width (the paper's 8192 over ResNet-50's 2048).
EXPANDER_RATIO = 4
#: The number of global views (the paper's 2).
GLOBAL_VIEWS = 2


class GridCropAndFlip(RandomResizedCropAndFlip):
    """lightly's crop-and-flip with an (H, W) crop and an (h, w) grid: one image position per map location.

    lightly's grid is ``grid_size x grid_size`` with square crops, which fits
    a square feature map only; a 48x64 or 480x640 view gives a 2x2 or 15x20
    map. The crop's aspect range is centred on W/H (as ``moco``'s
    ``keep_aspect``). Each grid point is the centre, in source-image pixels,
    of the crop cell that a map location covers; flips flip the grid with the
    image, as in lightly.

        >>> from PIL import Image
        >>> crop = GridCropAndFlip((32, 48), (2, 3), scale=(0.5, 1.0), hf_prob=0.0)
        >>> view, grid = crop(Image.new("RGB", (96, 64)))
        >>> view.size, tuple(grid.shape), bool((grid[:, 1:, 0] > grid[:, :-1, 0]).all())  # x grows along a row
        ((48, 32), (2, 3, 2), True)
    """

    def __init__(self, crop_size: Sequence[int], grid: Sequence[int], scale: Sequence[float] = (0.2, 1.0),
                 hf_prob: float = 0.5, vf_prob: float = 0.0) -> None:
        crop = (int(crop_size[0]), int(crop_size[1]))
        super().__init__(grid_size=int(grid[0]), crop_size=crop, crop_min_scale=float(scale[0]),  # type: ignore[arg-type]
                         crop_max_scale=float(scale[1]), hf_prob=hf_prob, vf_prob=vf_prob)
        self.grid = (int(grid[0]), int(grid[1]))
        self.resized_crop = RandomResizedCropWithLocation(size=crop, scale=(float(scale[0]), float(scale[1])),
                                                          ratio=target_ratio(crop), antialias=True)

    def location_to_NxN_grid(self, location: Location) -> torch.Tensor:
        rows, cols = self.grid
        x = location.left + (torch.arange(cols, dtype=torch.float32) + 0.5) * (location.width / cols)
        y = location.top + (torch.arange(rows, dtype=torch.float32) + 0.5) * (location.height / rows)
        if location.horizontal_flip:
            x = torch.flip(x, dims=[0])
        if location.vertical_flip:
            y = torch.flip(y, dims=[0])
        grid_x, grid_y = torch.meshgrid(x, y, indexing="xy")
        return torch.stack([grid_x, grid_y], dim=-1)


class VICRegLViews:
    """Image -> ``[views..., grids...]``: lightly's ``VICRegLTransform`` with :class:`GridCropAndFlip` crops.

    The photometric view transforms are lightly's as built; only the
    crop-and-flip of each view is swapped, for one sized to the view's feature
    map. Both view kinds get ``vf_prob`` (lightly 1.6 leaves the local views at
    ``RandomResizedCropAndFlip``'s default vertical flip of 0.5).
    """

    def __init__(self, global_size: Sequence[int], global_grid: Sequence[int], local_size: Sequence[int],
                 local_grid: Sequence[int], n_local_views: int, global_crop_scale: Sequence[float],
                 local_crop_scale: Sequence[float], hflip_prob: float, mean: Sequence[float], std: Sequence[float],
                 **lightly_args: Any) -> None:
        self.transform = VICRegLTransform(
            n_global_views=GLOBAL_VIEWS, n_local_views=n_local_views, global_crop_scale=tuple(global_crop_scale),
            local_crop_scale=tuple(local_crop_scale), hf_prob=hflip_prob, vf_prob=0.0,
            normalize={"mean": list(mean), "std": list(std)}, **lightly_args)
        pairs = list(self.transform.transforms)
        if len(pairs) != GLOBAL_VIEWS + n_local_views or not all(
                isinstance(crop, RandomResizedCropAndFlip) for crop, _ in pairs):
            raise RuntimeError("lightly's VICRegLTransform no longer holds (RandomResizedCropAndFlip, view) pairs; "
                               "pin lightly==1.6")
        crops = [GridCropAndFlip(global_size, global_grid, global_crop_scale, hflip_prob),
                 GridCropAndFlip(local_size, local_grid, local_crop_scale, hflip_prob)]
        self.transform.transforms = [(crops[i >= GLOBAL_VIEWS], view) for i, (_, view) in enumerate(pairs)]

    def __call__(self, image: Any) -> list[torch.Tensor]:
        with numpy_seeded_by_torch(), warnings.catch_warnings():  # lightly's blur and solarization draw from numpy
            # lightly's crop-with-location calls a torchvision function deprecated in favour of get_size
            warnings.filterwarnings("ignore", message=".*get_image_size", category=UserWarning)
            return list(self.transform(to_pil_rgb(image)))


class VICRegLCollate:
    """Items -> ``(global views (2, B, 3, H, W), their grids (2, B, h, w, 2), local views, local grids)``.

    Items are images, arrays or dataset items (``first_image``); ``None``
    items are dropped. Without local views those two are empty tensors.
    """

    def __init__(self, views: VICRegLViews, n_local_views: int) -> None:
        self.views = views
        self.n_views = GLOBAL_VIEWS + int(n_local_views)

    def __call__(self, batch: Sequence[Any]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        outs = [self.views(first_image(item)) for item in batch if item is not None]
        if not outs:
            raise ValueError("VICRegLCollate: every item of this batch was unreadable (None)")
        n = self.n_views
        views = [torch.stack([o[i] for o in outs]) for i in range(n)]
        grids = [torch.stack([o[n + i] for o in outs]) for i in range(n)]

        def stacked(items: list[torch.Tensor]) -> torch.Tensor:
            return torch.stack(items) if items else torch.empty(0)

        g = GLOBAL_VIEWS
        return stacked(views[:g]), stacked(grids[:g]), stacked(views[g:]), stacked(grids[g:])


def _local_size(size: Sequence[int]) -> tuple[int, int]:
    return max(1, round(size[0] * LOCAL_CROP_FRACTION)), max(1, round(size[1] * LOCAL_CROP_FRACTION))


@register_method("vicregl")
class VICRegL(PretrainMethod):
    """VICRegL (Bardes et al. 2022): VICReg of the pooled embeddings and of matched feature-map locations.

    The global expander (``VICRegProjectionHead``) takes the backbone's pooled
    features (what it exports); the local projector
    (``VicRegLLocalProjectionHead``) every location of its last feature map.
    ``VICRegLLoss`` weighs global and local terms ``alpha : 1 - alpha``;
    locations are matched by feature distance and by image position (the
    grids). Logs ``train/loss``.

    Defaults are the paper's ResNet-50 settings where they fit: expander
    8192-8192-8192, local projector 512-512, alpha 0.75, lambda / mu / nu
    25 / 25 / 1, matches (20, 4), two global views and no local ones (as the
    paper and lightly advise for ResNets), lightly's ``VICRegLTransform``
    augmentations. Deviations:

    * optimizer: the base's SGD and lr schedule for every method (fair
      budget); the paper trains with LARS;
    * crop sizes scale with ``input_size``: global views are ``input_size``,
      local ones 96/224 of it; the crop's aspect range follows W/H and the
      grid is the backbone's (h, w) map at that size, not lightly's square
      7x7 (:class:`GridCropAndFlip`);
    * no vertical flips in any view (see :class:`VICRegLViews`).

    * the expander's width follows the encoder: ``None`` (the default) is
      4x the pooled feature width, the paper's ratio (8192 for its
      ResNet-50's 2048 features; 2048 for a ResNet-18). lightly's covariance
      term picks the off-diagonal of each D x D covariance with a boolean
      mask, so an 8192-wide expander on a ResNet-18 costs ~20x a MoCo step
      on a CPU (``benchmarks/step_cost.py``) for a 4x smaller encoder.

    Args (besides :class:`PretrainMethod`'s):
        proj_hidden_dim, proj_out_dim: global expander widths (``None``: 4x the feature width).
        local_proj_dim: local projector width, hidden and output (512).
        alpha: weight of the global loss (0.75), in [0, 1].
        lambda_param, mu_param, nu_param: invariance, variance, covariance weights (25, 25, 1).
        num_matches: location pairs kept by the feature and by the position matching (20, 4).
        n_local_views: local views besides the two global ones (0).
        global_crop_scale, local_crop_scale: crop area ranges ((0.2, 1.0), (0.05, 0.2)).
        cj_prob, cj_strength, random_gray_scale: colour jitter (1.0, 0.5) and grayscale (0.2), lightly's.
        gaussian_blur: blur probability of the global views (0.5; local views: lightly's 0.1).
        solarize_prob: solarization probability of the local views (0.2; global views: 0).
        hflip_prob: horizontal flip probability (0.5).
    """

    @classmethod
    def check_arguments(cls, args: Mapping[str, Any]) -> None:
        """Every declared rule (the base's), then the pairs': the matches and the crop scales."""
        super().check_arguments(args)
        matches = args["num_matches"]
        if len(matches) != 2 or not all(m >= 1 for m in matches):
            raise ConfigError(f"num_matches must be [by_feature, by_position] positive integers, got {matches!r}")
        check_range("global_crop_scale", args["global_crop_scale"], 0.0, 1.0, positive=True)
        check_range("local_crop_scale", args["local_crop_scale"], 0.0, 1.0, positive=True)

    def __init__(
        self,
        proj_hidden_dim: Annotated[int | None, Bound(ge=1)] = None,
        proj_out_dim: Annotated[int | None, Bound(ge=1)] = None,
        local_proj_dim: PositiveInt = 512,
        alpha: Fraction = 0.75,
        lambda_param: NonNegative = 25.0,
        mu_param: NonNegative = 25.0,
        nu_param: NonNegative = 1.0,
        num_matches: Sequence[int] = (20, 4),
        n_local_views: NonNegativeInt = 0,
        global_crop_scale: Sequence[float] = (0.2, 1.0),
        local_crop_scale: Sequence[float] = (0.05, 0.2),
        cj_prob: Probability = 1.0,
        cj_strength: JitterStrength = 0.5,
        random_gray_scale: Probability = 0.2,
        gaussian_blur: Probability = 0.5,
        solarize_prob: Probability = 0.2,
        hflip_prob: Probability = 0.5,
        **base: Any,
    ) -> None:
        super().__init__(**base)  # checks every argument first (check_arguments)
        channels, h, w = feature_grid(self.backbone, self.input_size)
        local_size = _local_size(self.input_size)
        local_grid = feature_grid(self.backbone, local_size)[1:] if n_local_views else (1, 1)
        self.feature_hw, self.local_size = (h, w), local_size
        width = EXPANDER_RATIO * self.feature_dim
        self.projection_head = VICRegProjectionHead(self.feature_dim, proj_hidden_dim or width, proj_out_dim or width,
                                                    num_layers=3)
        self.local_projection_head = VicRegLLocalProjectionHead(channels, local_proj_dim, local_proj_dim)
        # gather_distributed: the variance and covariance terms see the whole global batch under DDP
        self.criterion = VICRegLLoss(lambda_param=lambda_param, mu_param=mu_param, nu_param=nu_param, alpha=alpha,
                                     num_matches=(int(num_matches[0]), int(num_matches[1])), gather_distributed=True)
        self.views = VICRegLViews(
            self.input_size, (h, w), local_size, local_grid, n_local_views, global_crop_scale, local_crop_scale,
            hflip_prob, self.input_mean, self.input_std, cj_prob=cj_prob, cj_strength=cj_strength,
            random_gray_scale=random_gray_scale, global_gaussian_blur_prob=gaussian_blur,
            local_solarize_prob=solarize_prob, global_crop_size=self.input_size[0], local_crop_size=local_size[0])

    def collate_fn(self) -> VICRegLCollate:
        return VICRegLCollate(self.views, self.hparams.n_local_views)

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(global embedding (B, D), local embeddings (B, h, w, D_local))`` of images ``x``."""
        if self.hparams.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        dense, pooled = features_and_pooled(self.backbone, x)
        return self.projection_head(pooled), self.local_projection_head(dense.permute(0, 2, 3, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The global embedding of images ``x``."""
        return self.encode(x)[0]

    def training_step(self, batch: Sequence[torch.Tensor], batch_idx: int) -> torch.Tensor:
        """One VICRegL step on ``(global views, global grids, local views, local grids)`` (:class:`VICRegLCollate`)."""
        global_views, global_grids, local_views, local_grids = batch[:4]
        # each view through the backbone on its own, so BatchNorm statistics are per view (as VICReg's code)
        global_out = [self.encode(view) for view in global_views]
        local_out = [self.encode(view) for view in local_views] if local_views.numel() else []
        # the variance and covariance terms of 8192-wide embeddings lose too much in bf16
        with torch.autocast(device_type=global_views.device.type, enabled=False):
            loss = self.criterion(
                global_view_features=[(z.float(), zl.float()) for z, zl in global_out],
                global_view_grids=list(global_grids.float()),
                local_view_features=[(z.float(), zl.float()) for z, zl in local_out] or None,
                local_view_grids=list(local_grids.float()) if local_out else None,
            ).reshape(())
        if self._trainer is not None:
            self.log("train/loss", loss, prog_bar=True)
            self.log_lr()
        return loss
