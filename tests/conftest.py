import numpy as np
import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    # Two intra-op threads on a busy 2-core box spin-wait on each other
    # (measured: up to 35x slower training steps); one thread is predictable.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def module_tmp_path(tmp_path_factory, request):
    """A directory shared by one module's tests, deleted when the module is done.

    pytest keeps ``tmp_path_factory`` directories to the end of the session;
    a module that trains models leaves 300-400 MB of checkpoints there.
    """
    import shutil

    path = tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1])
    yield path
    shutil.rmtree(path, ignore_errors=True)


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


@pytest.fixture(scope="session")
def resnet18_file(tmp_path_factory):
    """A timm resnet18 state dict with its 1000-way classifier, as timm's own files are."""
    import timm
    from safetensors.torch import save_file

    torch.manual_seed(3)
    full = timm.create_model("resnet18")
    path = tmp_path_factory.mktemp("weights") / "resnet18.safetensors"
    save_file({k: v.contiguous() for k, v in full.state_dict().items()}, str(path))
    return path, full.state_dict()
