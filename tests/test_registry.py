import pytest
import torch

from grmc_plugin import GradMoCo, GradientFieldMoCo, get_method, list_methods, register_method
from grmc_plugin.config import PretrainConfig
from grmc_plugin.methods.base import PretrainMethod
from grmc_plugin.transforms import GradientFieldCollate


def test_grmc_is_registered():
    assert "grmc" in list_methods()
    assert get_method("grmc") is GradMoCo is GradientFieldMoCo


def test_unknown_method_lists_the_known_ones():
    with pytest.raises(KeyError, match="grmc"):
        get_method("nope")


def test_third_party_method_plugs_into_config_and_base():
    @register_method("test_linear_probe")
    class TinyMethod(PretrainMethod):
        """A third-party method: predicts the mean colour of the image from pooled features."""

        def __init__(self, scale: float = 1.0, **base):
            super().__init__(**base)
            self.head = torch.nn.Linear(self.feature_dim, 3)

        def collate_fn(self):
            return GradientFieldCollate(input_size=self.input_size)

        def training_step(self, batch, batch_idx):
            query, _ = batch
            return torch.nn.functional.mse_loss(self.head(self.backbone(query)), query.mean(dim=(2, 3)))

    assert get_method("test_linear_probe") is TinyMethod and "test_linear_probe" in list_methods()
    cfg = PretrainConfig.from_dict({"method": "test_linear_probe", "model": {"arch": "resnet18", "scale": 2.0}})
    model = get_method(cfg.method)(**cfg.model)
    assert model.hparams.scale == 2.0 and model.method_name == "test_linear_probe"
    loss = model.training_step(model.collate_fn()([torch.rand(40, 40, 3).numpy()] * 2), 0)
    assert torch.isfinite(loss)


def test_name_clash_is_an_error():
    with pytest.raises(ValueError, match="already registered"):

        @register_method("grmc")
        class Other(PretrainMethod):
            pass


@pytest.mark.parametrize("name", ["", " grmc", None])
def test_bad_names(name):
    with pytest.raises(ValueError):
        register_method(name)
