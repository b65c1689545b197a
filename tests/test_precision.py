"""GradMoCo under mixed precision, channels-last memory format and the on-device key field."""

from __future__ import annotations

import numpy as np
import pytest
import pytorch_lightning as pl
import torch
import torch.nn.functional as F

from helpers import cpu_trainer, loader_for, small_images, tiny_model


class KeyEncoderInputs:
    """Keeps every batch the key encoder is fed and every key batch it returns."""

    def __init__(self, model):
        self.inputs, self.keys = [], []
        model.backbone_momentum.register_forward_pre_hook(lambda m, args: self.inputs.append(args[0].detach().clone()))
        original = model.encode_key

        def wrapped(key):
            out = original(key)
            self.keys.append(out.detach().clone())
            return out

        model.encode_key = wrapped


def _check_queue_after_one_step(model, recorder, atol):
    b = model.batch_size
    assert model.queue.dtype == torch.float32 and model.queue_ptr == b
    norms = model.queue.norm(dim=1)
    torch.testing.assert_close(norms, torch.ones_like(norms), rtol=0, atol=atol)
    # the front of the queue is this step's keys, normalized, the rest the untouched start
    torch.testing.assert_close(model.queue[:b], F.normalize(recorder.keys[0].float(), dim=1), rtol=0, atol=atol)


def test_bf16_mixed_one_step_on_cpu(photos):
    pl.seed_everything(0)
    model = tiny_model()
    recorder = KeyEncoderInputs(model)
    trainer = cpu_trainer(max_steps=1, precision="bf16-mixed")
    trainer.fit(model, loader_for(model, small_images(photos)))
    assert torch.isfinite(trainer.callback_metrics["train/loss"])
    # autocast really ran: the key encoder produced bf16 keys ...
    assert recorder.keys[0].dtype == torch.bfloat16
    # ... but the weights (and so the exported encoder) stay float32
    assert all(p.dtype == torch.float32 for p in model.parameters())
    # bf16 keeps ~3 significant digits, so unit norms hold to ~1e-2
    _check_queue_after_one_step(model, recorder, atol=1e-2)


def test_channels_last_one_step_matches_contiguous(photos):
    images = small_images(photos)
    results = {}
    for channels_last in (False, True):
        pl.seed_everything(0)
        model = tiny_model(channels_last=channels_last)
        recorder = KeyEncoderInputs(model)
        trainer = cpu_trainer(max_steps=1)
        trainer.fit(model, loader_for(model, images))
        results[channels_last] = (model, recorder, float(trainer.callback_metrics["train/loss"]))
    model, recorder, loss = results[True]
    assert np.isfinite(loss)
    for encoder in (model.backbone, model.backbone_momentum):
        conv = encoder.conv1.weight
        assert conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous()
    assert recorder.inputs[0].is_contiguous(memory_format=torch.channels_last)
    _check_queue_after_one_step(model, recorder, atol=1e-5)
    # a memory layout, not a different computation: same loss and keys as the NCHW run
    ref_model, ref_recorder, ref_loss = results[False]
    assert not ref_recorder.inputs[0].is_contiguous(memory_format=torch.channels_last)
    assert loss == pytest.approx(ref_loss, abs=1e-4)
    torch.testing.assert_close(model.queue, ref_model.queue, rtol=0, atol=1e-4)


@pytest.mark.parametrize("key_standardize", [False, True])
def test_device_key_field_equals_the_loader_field_of_the_same_crop(photos, key_standardize):
    loader_model = tiny_model(key_standardize=key_standardize)
    device_model = tiny_model(key_standardize=key_standardize, key_field="device")
    image = photos[0]
    torch.manual_seed(3)
    crop = device_model.pair_transform.crop(image)
    assert crop.dtype == np.uint8 and crop.shape == (32, 32, 3)
    crop_chw = torch.from_numpy(crop).permute(2, 0, 1).unsqueeze(0)
    on_device = device_model.prepare_key(crop_chw)
    from_loader = loader_model.pair_transform.key_from_crop(crop).unsqueeze(0)
    assert from_loader.shape == (1, 1, 32, 32)  # the loader ships one channel ...
    from_loader = loader_model.prepare_key(from_loader)  # ... and the step repeats it for the encoder
    assert on_device.shape == from_loader.shape == (1, 3, 32, 32) and on_device.dtype == torch.float32
    assert torch.equal(on_device, from_loader)  # bit for bit
    assert float(from_loader.abs().sum()) > 0  # a photograph crop has edges

    # Whole batches through both collates, same random crops: the device model
    # gets uint8 crops and turns them into exactly the loader's keys.
    images = small_images(photos)
    torch.manual_seed(5)
    q_loader, k_loader = loader_model.collate_fn()(images[:4])
    torch.manual_seed(5)
    q_device, k_device = device_model.collate_fn()(images[:4])
    assert k_device.dtype == torch.uint8 and k_device.shape == (4, 3, 32, 32)
    assert torch.equal(q_device, q_loader)
    assert k_loader.shape == (4, 1, 32, 32)
    assert torch.equal(device_model.prepare_key(k_device), loader_model.prepare_key(k_loader))


def test_device_key_field_one_step_feeds_the_field_to_the_key_encoder(photos):
    pl.seed_everything(0)
    model = tiny_model(key_field="device", shuffle_bn=False)
    recorder = KeyEncoderInputs(model)
    batches = []

    class Batches(pl.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            batches.append([t.clone() for t in batch])

    trainer = cpu_trainer(max_steps=1, callbacks=[Batches()])
    trainer.fit(model, loader_for(model, small_images(photos)))
    assert torch.isfinite(trainer.callback_metrics["train/loss"])
    _check_queue_after_one_step(model, recorder, atol=1e-5)
    # the step got uint8 crops and fed the key encoder the loader path's field of each crop
    crops = batches[0][1]
    assert crops.dtype == torch.uint8
    reference = tiny_model().pair_transform
    expected = torch.stack([reference.key_from_crop(c.permute(1, 2, 0).numpy()) for c in crops]).expand(-1, 3, -1, -1)
    assert torch.equal(recorder.inputs[0], expected)


cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="16-mixed / CUDA autocast needs a CUDA device")


@cuda
@pytest.mark.parametrize("precision", ["16-mixed", "bf16-mixed"])
@pytest.mark.parametrize("key_field", ["loader", "device"])
def test_mixed_precision_one_step_on_cuda(photos, precision, key_field):
    if precision == "bf16-mixed" and not torch.cuda.is_bf16_supported():
        pytest.skip("this GPU has no bf16")
    pl.seed_everything(0)
    model = tiny_model(key_field=key_field, channels_last=True)
    recorder = KeyEncoderInputs(model)
    trainer = cpu_trainer(max_steps=1, accelerator="gpu", devices=1, precision=precision)
    trainer.fit(model, loader_for(model, small_images(photos)))
    assert torch.isfinite(trainer.callback_metrics["train/loss"])
    assert recorder.keys[0].dtype == (torch.float16 if precision == "16-mixed" else torch.bfloat16)
    assert recorder.inputs[0].is_cuda and recorder.inputs[0].dtype == torch.float32
    assert all(p.dtype == torch.float32 for p in model.parameters())
    _check_queue_after_one_step(model, recorder, atol=1e-2)
