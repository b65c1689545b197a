import pytest
import torch

from grmc_plugin import GradMoCo, get_method, list_methods, register_method
from grmc_plugin.config import PretrainConfig
from grmc_plugin.methods.base import PretrainMethod
from grmc_plugin.transforms import GradientFieldCollate


def test_grmc_is_registered():
    assert "grmc" in list_methods()
    assert get_method("grmc") is GradMoCo


def test_unknown_method_lists_the_known_ones():
    with pytest.raises(KeyError, match="grmc"):
        get_method("nope")


@pytest.mark.slow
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


def test_list_methods_filters_with_a_shell_pattern():
    assert list_methods("moco*") == ["moco"]
    assert "grmc" in list_methods() and list_methods("nothing*") == []


_PLUGIN_SOURCE = '''
import torch
from grmc_plugin.methods.base import PretrainMethod
from grmc_plugin.registry import register_method
from grmc_plugin.transforms import GradientFieldCollate


@register_method("{name}")
class PluginMethod(PretrainMethod):
    """A third-party method loaded from outside the library."""

    def collate_fn(self):
        return GradientFieldCollate(input_size=self.input_size)

    def training_step(self, batch, batch_idx):
        query, _ = batch
        return self.backbone(query).pow(2).mean()
'''


def test_entry_point_plugins_are_loaded_on_first_lookup(tmp_path, monkeypatch):
    # A real installed distribution as pip leaves it: a dist-info with entry_points.txt on sys.path.
    (tmp_path / "ep_registry_home.py").write_text(
        "from grmc_plugin.registry import Registry\n"
        "THINGS = Registry('thing', entry_point_group='grmc_plugin.test_things')\n")
    (tmp_path / "ep_plugin_mod.py").write_text(
        "from ep_registry_home import THINGS\n"
        "@THINGS.register('ep_thing')\n"
        "class PluginThing:\n    pass\n")
    dist = tmp_path / "ep_plugin-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: ep-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[grmc_plugin.test_things]\nep_thing = ep_plugin_mod\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    from ep_registry_home import THINGS

    assert THINGS.list() == ["ep_thing"]  # the first lookup imported the plugin through its entry point
    assert THINGS.get("ep_thing").__name__ == "PluginThing"


def test_broken_entry_point_is_one_line(tmp_path, monkeypatch):
    from grmc_plugin.errors import ConfigError
    from grmc_plugin.registry import Registry

    dist = tmp_path / "broken_plugin-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[grmc_plugin.test_broken]\nbad = no_such_module_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ConfigError, match="bad.*no_such_module_xyz"):
        Registry("thing", entry_point_group="grmc_plugin.test_broken").list()


def test_cli_import_makes_a_third_party_method_usable(tmp_path, monkeypatch, capsys):
    from grmc_plugin.cli import main

    (tmp_path / "my_cli_plugin.py").write_text(_PLUGIN_SOURCE.format(name="my_cli_method"))
    monkeypatch.chdir(tmp_path)
    assert main(["--import", "my_cli_plugin", "methods", "my_cli*"]) == 0
    assert capsys.readouterr().out.split()[0] == "my_cli_method"
    # Accepted after the subcommand too, and the method trains from the CLI.
    rc = main(["pretrain", "--import", "my_cli_plugin", "--method", "my_cli_method", "--arch", "resnet18",
               "--input-size", "32", "32", "--batch-size", "4", "--max-steps", "2", "--run-dir", str(tmp_path / "run"),
               "--device", "cpu", "--no-progress", "--num-workers", "0", "--set", "data.synthetic_images=8"])
    assert rc == 0, capsys.readouterr().err
    assert (tmp_path / "run" / "checkpoints" / "last.ckpt").exists()


def test_cli_import_of_a_missing_module_is_one_line(capsys):
    from grmc_plugin.cli import main

    assert main(["--import", "no_such_plugin_xyz", "methods"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no_such_plugin_xyz" in err
