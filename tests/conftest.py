import os

import numpy as np
import pytest
import torch

# Two cores are shared between the test process and DataLoader workers.
torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))


@pytest.fixture(scope="session")
def photos() -> list[np.ndarray]:
    """Real photographs (scikit-image's samples), cropped to keep the suite fast."""
    import skimage.data as sk

    images = [sk.astronaut(), sk.coffee(), sk.chelsea(), sk.rocket(), np.stack([sk.camera()] * 3, -1)]
    return [np.ascontiguousarray(img[:192, :256]) for img in images]


@pytest.fixture()
def image_folder(tmp_path, photos):
    """16 small JPEG/PNG photographs in nested folders."""
    from PIL import Image

    root = tmp_path / "images"
    for i in range(16):
        sub = root / f"scene_{i % 3}"
        sub.mkdir(parents=True, exist_ok=True)
        img = Image.fromarray(photos[i % len(photos)]).resize((80 + i, 64 + i))
        img.save(sub / (f"{i:02d}.jpg" if i % 2 else f"{i:02d}.png"))
    return root
