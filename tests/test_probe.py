"""The online depth probe: a ridge readout on frozen features that measures what they hold about depth."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch
from torch import nn

from grmc_plugin.errors import ConfigError
from grmc_plugin.probe import DepthProbe

from helpers import cpu_trainer, loader_for, params, small_images, tiny_model


def _scenes(n=12, size=(32, 32), seed=0):
    """Samples whose red channel encodes log-depth exactly, and whose green channel is noise."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        yy, xx = np.mgrid[0:size[0], 0:size[1]]
        # smooth at the probe's stride-4 grid, so a perfect feature gives a near-perfect readout
        log_depth = 0.2 + 1.8 * ((np.sin(xx / (10 + i % 4)) + np.cos(yy / (8 + i % 3))) / 4 + 0.5)
        rgb = np.zeros((*size, 3), np.uint8)
        rgb[..., 0] = np.round((log_depth - 0.2) / 1.8 * 255)
        rgb[..., 1] = rng.integers(0, 256, size)
        depth = np.exp(0.2 + 1.8 * rgb[..., 0] / 255.0).astype(np.float32)
        out.append({"rgb": rgb, "depth": depth, "name": f"s{i}"})
    return out


class _Channels(nn.Module):
    """A fake encoder: its one feature map is one input channel (the red one holds log-depth)."""

    def __init__(self, channel):
        super().__init__()
        self.channel = channel
        self.w = nn.Parameter(torch.ones(1))

    def forward_intermediates(self, x, intermediates_only=True):
        return [x[:, self.channel:self.channel + 1] * self.w]


def test_ridge_readout_recovers_depth_from_an_informative_feature_and_not_from_noise():
    probe = DepthProbe(_scenes(), num_train=8, num_val=4, mean=(0, 0, 0), std=(1, 1, 1))
    informative = probe.score(_Channels(0))
    noise = probe.score(_Channels(1))
    assert informative["d1"] > 0.99 and informative["rel"] < 0.05
    assert noise["d1"] < 0.8 and noise["rel"] > 3 * informative["rel"]


def test_probe_leaves_the_encoder_as_it_found_it():
    encoder = tiny_model().backbone
    encoder.train()
    before = {k: v.clone() for k, v in encoder.state_dict().items()}
    DepthProbe(_scenes(), num_train=8, num_val=4).score(encoder)
    assert encoder.training
    after = encoder.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # BN running stats included


@pytest.mark.slow
def test_probe_runs_as_a_callback_and_logs_at_step_0_every_n_and_the_end(tmp_path, photos):
    from pytorch_lightning.loggers import CSVLogger

    model = tiny_model()
    probe = DepthProbe(_scenes(), num_train=8, num_val=4, every_n_steps=2)
    trainer = cpu_trainer(3, callbacks=[probe], logger=CSVLogger(tmp_path, name="logs"), log_every_n_steps=1)
    start = params(model.backbone)
    trainer.fit(model, loader_for(model, small_images(photos, n=12)))
    assert [h["step"] for h in probe.history] == [0, 2, 3]
    assert any(not torch.equal(a, b) for a, b in zip(start, params(model.backbone)))
    rows = list(csv.DictReader(open(next(tmp_path.glob("logs/*/metrics.csv")))))
    logged = [(int(r["step"]), float(r["probe/d1"])) for r in rows if r.get("probe/d1")]
    assert [s for s, _ in logged] == [0, 2, 3]
    assert all(0 <= d1 <= 1 for _, d1 in logged)


def test_probe_works_on_features_only_encoders_and_the_synthetic_scenes():
    import timm

    from grmc_plugin.data.synthetic import SyntheticRGBD

    data = SyntheticRGBD(num_images=6, size=(32, 48), split="train", seed=5)
    enc = timm.create_model("resnet18", features_only=True, pretrained=False)
    scores = DepthProbe(data, num_train=4, num_val=2).score(enc)
    assert 0 <= scores["d1"] <= 1 and scores["rel"] > 0


def test_probe_rejects_too_small_datasets_and_mixed_sizes():
    with pytest.raises(ConfigError, match="fewer than"):
        DepthProbe(_scenes(n=5), num_train=4, num_val=2)
    with pytest.raises(ConfigError, match="every_n_steps"):
        DepthProbe(_scenes(), every_n_steps=0)
    mixed = _scenes(n=6) + _scenes(n=1, size=(24, 24))
    with pytest.raises(Exception, match="pass input_size"):
        DepthProbe(mixed, num_train=5, num_val=2)
    assert len(DepthProbe(mixed, num_train=5, num_val=2, input_size=(32, 32)).val_images) == 2
