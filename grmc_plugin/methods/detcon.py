"""``detcon``: DetCon-S (Hénaff et al. 2021), SimCLR between the features of image regions instead of whole images.

Composed from lightly's parts: ``DetConSTransform`` (two SimCLR views that
crop the image and its segmentation together), ``DetConSLoss`` (a region's
positive is the same region in the other view of its image; every other
region of the batch is a negative) and ``SimCLRProjectionHead``.

Masks need no labels and no download. The default (``mask_method="kmeans"``)
is an unsupervised colour-and-position segmentation with OpenCV's core
``cv2.kmeans``: every pixel of the image (downsampled to at most 64 px a side)
is a vector (L*, a*, b* in [0, 1], and its row and column in [0, 1] times
``mask_spatial_weight``), clustered into ``rows x cols`` segments that start
from the ``mask_grid`` cells (``KMEANS_USE_INITIAL_LABELS``: no random
initialization, so a mask is a function of the image alone), then a 3x3
median filter removes speckles. Why this over the fixed grid: DetCon found
image-computed segmentations (its Felzenszwalb-Huttenlocher masks) better than
its spatial heuristic (a grid), because a region then tends to be one surface
or object; colour + position k-means is the SLIC idea, which gives compact,
edge-following superpixels from ``cv2`` core alone (no opencv-contrib, no
scikit-image), and costs a few milliseconds per image in the loader. The
paper's spatial heuristic is ``mask_method="grid"`` (lightly's
``AddGridTransform``, the ``mask_grid`` cells of the whole image).

Example::

    >>> import numpy as np, torch
    >>> from grmc_plugin.methods.detcon import DetConS
    >>> model = DetConS(arch="resnet18", input_size=(48, 64), batch_size=2, proj_hidden_dim=16, proj_out_dim=8)
    >>> batch = model.collate_fn()([np.random.randint(0, 255, (60, 80, 3), np.uint8)] * 2)
    >>> [tuple(t.shape) for t in batch]  # 2 views, 16 sampled region ids each, their weights on the 2 x 2 map
    [(2, 3, 48, 64), (2, 3, 48, 64), (2, 16), (2, 16), (2, 16, 2, 2), (2, 16, 2, 2)]
    >>> bool(torch.isfinite(model.training_step(batch, 0)))
    True
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Mapping, Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from lightly.loss import DetConSLoss
from lightly.models.modules import SimCLRProjectionHead
from lightly.transforms import DetConSTransform
from torchvision.tv_tensors import Mask

from grmc_plugin.checks import check_size
from grmc_plugin.declared import Bound, Positive, PositiveInt, Probability
from grmc_plugin.errors import ConfigError
from grmc_plugin.methods.base import PretrainMethod
from grmc_plugin.methods.dense import feature_grid, spatial_features
from grmc_plugin.methods.views import JitterStrength, follow_aspect
from grmc_plugin.registry import register_method
from grmc_plugin.transforms import first_image, to_pil_rgb

__all__ = ["DetConS", "KMeansMasks", "DetConViews", "DetConCollate", "sample_region_ids", "region_weights"]

#: The longest side the k-means segmentation runs at (the image is downsampled to it; labels are upsampled back).
MASK_SIDE = 64
#: The most segments a mask may have (labels are uint8 while they are resized).
MAX_SEGMENTS = 255


class KMeansMasks:
    """Image -> ``(H, W)`` int64 segment labels: ``cv2.kmeans`` over colour and position (see the module docstring).

        >>> import numpy as np
        >>> image = np.zeros((40, 60, 3), np.uint8)
        >>> image[:, 30:] = 255  # two flat halves
        >>> labels = KMeansMasks(grid=(1, 2))(image)
        >>> tuple(labels.shape), labels[:, :30].unique().tolist(), labels[:, 30:].unique().tolist()
        ((40, 60), [0], [1])
    """

    def __init__(self, grid: Sequence[int] = (4, 4), spatial_weight: float = 0.5, iterations: int = 10) -> None:
        self.grid = (int(grid[0]), int(grid[1]))
        self.spatial_weight = float(spatial_weight)
        self.iterations = int(iterations)

    def __call__(self, image: Any) -> torch.Tensor:
        rgb = np.asarray(to_pil_rgb(image))
        height, width = rgb.shape[:2]
        scale = min(1.0, MASK_SIDE / max(height, width))
        h, w = max(1, round(height * scale)), max(1, round(width * scale))
        small = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA) if scale < 1 else rgb
        rows, cols = self.grid
        yy, xx = np.mgrid[0:h, 0:w]
        labels = ((yy * rows // h) * cols + (xx * cols // w)).astype(np.int32)  # the grid cells: the seeds
        if h * w >= rows * cols:
            lab = cv2.cvtColor(np.ascontiguousarray(small), cv2.COLOR_RGB2LAB).astype(np.float32) / 255.0
            position = np.stack([(yy + 0.5) / h, (xx + 0.5) / w], axis=-1).astype(np.float32) * self.spatial_weight
            data = np.ascontiguousarray(np.concatenate([lab, position], axis=-1).reshape(-1, 5))
            criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, self.iterations, 1e-3)
            _, found, _ = cv2.kmeans(data, rows * cols, labels.reshape(-1, 1).copy(), criteria, 1,
                                     cv2.KMEANS_USE_INITIAL_LABELS)
            labels = found.reshape(h, w)
        labels = cv2.medianBlur(labels.astype(np.uint8), 3)
        if scale < 1:
            labels = cv2.resize(labels, (width, height), interpolation=cv2.INTER_NEAREST)
        return torch.from_numpy(labels.astype(np.int64))


class DetConViews:
    """Image -> ``[(view0, mask0), (view1, mask1)]``: lightly's ``DetConSTransform`` with our masks.

    ``mask_method="kmeans"`` computes the mask with :class:`KMeansMasks`
    (lightly's ``mask_fn``), ``"grid"`` lets lightly's ``AddGridTransform``
    lay the ``mask_grid`` over the whole image; either way the mask is made
    once per image and cropped with each view. With ``keep_aspect`` both
    views' crops follow W/H (:func:`~grmc_plugin.methods.views.follow_aspect`).
    """

    def __init__(self, input_size: Sequence[int], mask_method: str = "kmeans", mask_grid: Sequence[int] = (4, 4),
                 mask_spatial_weight: float = 0.5, gaussian_blur: Sequence[float] = (1.0, 0.0),
                 hflip_prob: float = 0.5, keep_aspect: bool = True, mean: Sequence[float] = (0.485, 0.456, 0.406),
                 std: Sequence[float] = (0.229, 0.224, 0.225), **lightly_args: Any) -> None:
        self.mask_method = mask_method
        grid = (int(mask_grid[0]), int(mask_grid[1]))
        self.transform = DetConSTransform(
            grid_size=grid if mask_method == "grid" else None,
            mask_fn=KMeansMasks(grid, mask_spatial_weight) if mask_method == "kmeans" else None,
            input_size=(int(input_size[0]), int(input_size[1])), gaussian_blur_t1=float(gaussian_blur[0]),
            gaussian_blur_t2=float(gaussian_blur[1]), hf_prob=hflip_prob,
            normalize={"mean": list(mean), "std": list(std)}, **lightly_args)
        if keep_aspect and follow_aspect(self.transform, input_size) != 2:
            raise RuntimeError("lightly's DetConSTransform no longer holds one RandomResizedCrop per view, so "
                               "keep_aspect cannot be applied; set keep_aspect=False or pin lightly==1.6")

    def __call__(self, image: Any) -> list[Any]:
        pil = to_pil_rgb(image)
        if self.mask_method == "grid":  # AddGridTransform overwrites a placeholder mask of the image's size
            return self.transform(pil, Mask(torch.zeros((1, pil.height, pil.width), dtype=torch.int64)))
        return self.transform(pil)


def sample_region_ids(mask0: torch.Tensor, mask1: torch.Tensor, num: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``num`` region ids per view, drawn uniformly with replacement (torch's RNG) from those both views show.

    Two crops that share no region (possible with small crops) draw each from
    its own regions: ids that differ give them no positive pair, only
    negatives, which ``DetConSLoss`` handles (no positives, weight 0).

        >>> a, b = torch.tensor([[0, 1], [1, 2]]), torch.tensor([[1, 1], [2, 3]])
        >>> ids0, ids1 = sample_region_ids(a, b, 8)
        >>> bool((ids0 == ids1).all()), sorted(set(ids0.tolist())) <= [1, 2]
        (True, True)
    """
    present0, present1 = torch.unique(mask0), torch.unique(mask1)
    common = present0[torch.isin(present0, present1)]
    if len(common):
        ids = common[torch.randint(len(common), (num,))]
        return ids, ids.clone()
    return present0[torch.randint(len(present0), (num,))], present1[torch.randint(len(present1), (num,))]


def region_weights(mask: torch.Tensor, ids: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    """``(M, h, w)``: the fraction of each map cell that region ``ids[m]`` covers (area-downsampled binary masks).

    Soft weights keep every sampled region on a coarse map (a 48x64 view gives
    ResNet's 2 x 2 map), where nearest-neighbour downsampling would drop most.

        >>> w = region_weights(torch.tensor([[0, 0, 1, 1]]), torch.tensor([1, 0]), (1, 2))
        >>> w.tolist()
        [[[0.0, 1.0]], [[1.0, 0.0]]]
    """
    labels = mask.reshape(mask.shape[-2:])
    binary = (labels[None] == ids[:, None, None]).float()
    return F.adaptive_avg_pool2d(binary, (int(size[0]), int(size[1])))


class DetConCollate:
    """Items -> ``(view0, view1, ids0 (B, M), ids1, weights0 (B, M, h, w), weights1)``.

    The region ids are sampled here, under the loader's per-item seeds, and
    the masks leave the loader as weights on the feature map: (M, h, w) per
    view instead of a full-resolution mask.
    """

    def __init__(self, views: DetConViews, num_masks: int, feature_hw: Sequence[int]) -> None:
        self.views = views
        self.num_masks = int(num_masks)
        self.feature_hw = (int(feature_hw[0]), int(feature_hw[1]))

    def __call__(self, batch: Sequence[Any]) -> tuple[torch.Tensor, ...]:
        out: list[list[torch.Tensor]] = [[] for _ in range(6)]
        for item in batch:
            if item is None:
                continue
            (view0, mask0), (view1, mask1) = self.views(first_image(item))
            ids0, ids1 = sample_region_ids(mask0, mask1, self.num_masks)
            parts = (view0, view1, ids0, ids1, region_weights(mask0, ids0, self.feature_hw),
                     region_weights(mask1, ids1, self.feature_hw))
            for bucket, part in zip(out, parts):
                bucket.append(torch.as_tensor(part))
        if not out[0]:
            raise ValueError("DetConCollate: every item of this batch was unreadable (None)")
        return tuple(torch.stack(bucket) for bucket in out)


@register_method("detcon")
class DetConS(PretrainMethod):
    """DetCon-S (Hénaff et al. 2021): contrast region features across two views (SimCLR's loss per region).

    Each view's last feature map is pooled over ``num_masks`` regions
    sampled per image (area-weighted means, :func:`region_weights`),
    projected by a ``SimCLRProjectionHead`` and contrasted by ``DetConSLoss``.
    Logs ``train/loss``. The exported encoder is the backbone.

    Defaults are the paper's where they fit: 16 masks per image, temperature
    0.1, projection 4096 -> 256 with BatchNorm, lightly's ``DetConSTransform``
    (SimCLR augmentations: crop scale (0.08, 1), colour jitter 0.8 x (0.8, 0.8,
    0.8, 0.2), grayscale 0.2, blur 1.0 / 0.0 on the two views). Deviations:

    * masks: colour + position k-means (or the grid), not the paper's
      Felzenszwalb-Huttenlocher / MCG masks (see the module docstring);
    * optimizer: the base's SGD and lr schedule for every method (fair
      budget); the paper trains with LARS;
    * crops are ``input_size`` with an aspect range centred on W/H
      (``keep_aspect``), not 224 squares; regions pool the backbone's map at
      that size (7x7 in the paper, 2x2 for ResNet-18 at 48x64), with soft
      weights so that small regions survive a coarse map.

    Args (besides :class:`PretrainMethod`'s):
        proj_hidden_dim, proj_out_dim, proj_batch_norm: the projection head (4096, 256, BatchNorm).
        temperature: tau of ``DetConSLoss`` (0.1).
        num_masks: regions sampled per image and view (16).
        mask_method: ``"kmeans"`` (default) or ``"grid"`` (the paper's spatial heuristic).
        mask_grid: [rows, cols]: the grid, and k-means' seeds (rows x cols segments) (4 x 4).
        mask_spatial_weight: weight of position against colour in the k-means (0.5).
        min_scale, cj_prob, cj_strength, random_gray_scale: lightly's SimCLR views (0.08, 0.8, 1.0, 0.2).
        gaussian_blur_t1, gaussian_blur_t2: blur probabilities of the two views (1.0, 0.0).
        hflip_prob: horizontal flip probability (0.5).
        keep_aspect: crop aspect range centred on W/H (True) or lightly's (False).
    """

    @classmethod
    def check_arguments(cls, args: Mapping[str, Any]) -> None:
        """Every declared rule (the base's), then the mask grid's and the projection head's."""
        super().check_arguments(args)
        rows, cols = check_size(args["mask_grid"], "mask_grid")
        if not 2 <= rows * cols <= MAX_SEGMENTS:
            raise ConfigError(f"mask_grid must give 2 to {MAX_SEGMENTS} segments (rows x cols), got {[rows, cols]}")
        if args["proj_batch_norm"] and args["batch_size"] * args["num_masks"] < 2:
            raise ConfigError("proj_batch_norm needs at least 2 regions per batch: raise batch_size or num_masks")

    def __init__(
        self,
        proj_hidden_dim: PositiveInt = 4096,
        proj_out_dim: PositiveInt = 256,
        proj_batch_norm: bool = True,
        temperature: Positive = 0.1,
        num_masks: PositiveInt = 16,
        mask_method: Literal["kmeans", "grid"] = "kmeans",
        mask_grid: Sequence[int] = (4, 4),
        mask_spatial_weight: Positive = 0.5,
        min_scale: Annotated[float, Bound(gt=0, le=1)] = 0.08,  # a fraction of the image area
        cj_prob: Probability = 0.8,
        cj_strength: JitterStrength = 1.0,
        random_gray_scale: Probability = 0.2,
        gaussian_blur_t1: Probability = 1.0,
        gaussian_blur_t2: Probability = 0.0,
        hflip_prob: Probability = 0.5,
        keep_aspect: bool = True,
        **base: Any,
    ) -> None:
        super().__init__(**base)  # checks every argument first (check_arguments)
        channels, h, w = feature_grid(self.backbone, self.input_size)
        self.feature_hw = (h, w)
        self.projection_head = SimCLRProjectionHead(channels, proj_hidden_dim, proj_out_dim,
                                                    batch_norm=proj_batch_norm)
        # gather_distributed: every rank's regions are negatives of every other rank's
        self.criterion = DetConSLoss(temperature=temperature, gather_distributed=True)
        self.views = DetConViews(
            self.input_size, mask_method=mask_method, mask_grid=mask_grid, mask_spatial_weight=mask_spatial_weight,
            gaussian_blur=(gaussian_blur_t1, gaussian_blur_t2), hflip_prob=hflip_prob, keep_aspect=keep_aspect,
            mean=self.input_mean,
            std=self.input_std, min_scale=min_scale, cj_prob=cj_prob, cj_strength=cj_strength,
            random_gray_scale=random_gray_scale)

    def collate_fn(self) -> DetConCollate:
        return DetConCollate(self.views, self.hparams.num_masks, self.feature_hw)

    def forward(self, x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """``(B, M, D)`` embeddings of the regions ``weights`` ``(B, M, h, w)`` of images ``x``."""
        if self.hparams.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        dense = spatial_features(self.backbone, x)
        if tuple(dense.shape[-2:]) != tuple(weights.shape[-2:]):
            raise ValueError(f"region weights are {tuple(weights.shape[-2:])}, the feature map "
                             f"{tuple(dense.shape[-2:])}: build batches with this model's collate_fn()")
        weights = weights.to(dense.dtype)
        area = weights.sum(dim=(-2, -1)).clamp_min(1e-6)
        pooled = torch.einsum("bmhw,bchw->bmc", weights, dense) / area[..., None]
        b, m, c = pooled.shape
        return self.projection_head(pooled.reshape(b * m, c)).reshape(b, m, -1)

    def training_step(self, batch: Sequence[torch.Tensor], batch_idx: int) -> torch.Tensor:
        """One DetCon-S step on ``(view0, view1, ids0, ids1, weights0, weights1)`` (:class:`DetConCollate`)."""
        view0, view1, ids0, ids1, weights0, weights1 = batch[:6]
        z0, z1 = self(view0, weights0), self(view1, weights1)
        # a softmax over B x M x 2 regions at tau 0.1: float32 even under autocast
        with torch.autocast(device_type=z0.device.type, enabled=False):
            loss = self.criterion(z0.float(), z1.float(), ids0, ids1)
        if self._trainer is not None:
            self.log("train/loss", loss, prog_bar=True)
            self.log_lr()
        return loss
