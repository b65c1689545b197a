"""Small shared helpers for tests (not fixtures)."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np
import pytorch_lightning as pl
from torch.utils.data import DataLoader, Dataset


class ListDataset(Dataset):
    def __init__(self, images):
        self.images = list(images)

    def __len__(self):
        return len(self.images)

    def __getitem__(self, i):
        return self.images[i]


def loader_for(model, images, batch_size=None, shuffle=False):
    return DataLoader(
        ListDataset(images),
        batch_size=batch_size or model.batch_size,
        shuffle=shuffle,
        drop_last=True,
        num_workers=0,
        collate_fn=model.collate_fn(),
    )


def cpu_trainer(max_steps, **kwargs):
    defaults = dict(
        accelerator="cpu",
        devices=1,
        max_steps=max_steps,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    defaults.update(kwargs)
    return pl.Trainer(**defaults)


def params(module):
    return [p.detach().clone() for p in module.parameters()]


def small_images(photos, n=8, size=48):
    from PIL import Image

    return [np.asarray(Image.fromarray(photos[i % len(photos)]).resize((size + i, size))) for i in range(n)]


def tiny_model(**kw):
    """A GradMoCo small enough for a CPU test step."""
    from grmc_plugin import GradMoCo

    args = dict(arch="resnet18", input_size=(32, 32), batch_size=4, queue_size=16, proj_hidden_dim=64, proj_out_dim=16)
    args.update(kw)
    return GradMoCo(**args)


def load_script(path: Path) -> ModuleType:
    """A stand-alone script (``benchmarks/*.py``, not a package) imported as a module."""
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
