"""Every config key of every method and command: a wrong type or an out-of-range value is one line, exit 2.

The values are derived from each key's default (and annotation), so a key added later is walked too.
"""

import inspect

import pytest

from grmc_plugin.cli import main
from grmc_plugin.config import DataConfig, FinetuneDataConfig, ProbeConfig, TrainerConfig
from grmc_plugin.methods.base import method_arguments
from grmc_plugin.registry import get_method, list_methods

BUILTIN_METHODS = ["exemplar", "grmc", "imagenet", "moco", "random", "rotation"]
SMALL = ["--arch", "resnet18", "--input-size", "32", "32", "--batch-size", "4", "--max-steps", "1", "--device", "cpu",
         "--no-progress", "--num-workers", "0"]
# Keys whose "bad" value is not derivable from the default, or which take any value of their type.
NO_RANGE = {"arch", "backbone_weights", "channels_last", "shuffle_bn", "proj_batch_norm", "key_standardize",
            "on_bad_image", "path", "run_dir", "progress_bar", "deterministic", "encoder_source", "val_data", "data",
            "logger", "freeze_encoder", "split", "val_split"}


def _wrong_type(default):
    if isinstance(default, bool):
        return "maybe"
    if isinstance(default, (int, float)):
        return "abc"
    if isinstance(default, str):
        return "[1, 2]"
    if isinstance(default, (tuple, list)):
        return "abc"
    return None


def _out_of_range(key, default):
    if key in NO_RANGE or isinstance(default, bool):
        return None
    if isinstance(default, str):
        return "no-such-choice"
    if isinstance(default, (int, float)):
        return "-5"
    if isinstance(default, (tuple, list)):
        return "[5, -5]"  # out of every range: negative, and min > max
    return None


def _cases():
    for method in BUILTIN_METHODS:
        for key, default in method_arguments(get_method(method)).items():
            if default is inspect.Parameter.empty:
                continue
            for kind, value in (("type", _wrong_type(default)), ("range", _out_of_range(key, default))):
                if value is not None:
                    yield pytest.param("pretrain", method, "model", key, value, id=f"{method}-{key}-{kind}")
    for section, cls in (("data", DataConfig), ("trainer", TrainerConfig), ("probe", ProbeConfig)):
        for key, default in ((f, getattr(cls(), f)) for f in cls.__dataclass_fields__):
            for kind, value in (("type", _wrong_type(default)), ("range", _out_of_range(key, default))):
                if value is not None:
                    yield pytest.param("pretrain", "grmc", section, key, value, id=f"pretrain-{section}-{key}-{kind}")
    from grmc_plugin.depth import DepthModel

    depth_defaults = {n: p.default for n, p in inspect.signature(DepthModel.__init__).parameters.items()
                      if n not in ("self", "encoder", "arch")}
    depth_defaults.update(loss="berhu", encoder_source="x")  # None defaults: the type to test comes from these
    for key, default in depth_defaults.items():
        for kind, value in (("type", _wrong_type(default)), ("range", _out_of_range(key, default))):
            if value is not None:
                yield pytest.param("finetune", None, "model", key, value, id=f"finetune-model-{key}-{kind}")
    for key, default in ((f, getattr(FinetuneDataConfig(), f)) for f in FinetuneDataConfig.__dataclass_fields__):
        for kind, value in (("type", _wrong_type(default)), ("range", _out_of_range(key, default))):
            if value is not None:
                yield pytest.param("finetune", None, "data", key, value, id=f"finetune-data-{key}-{kind}")


@pytest.fixture(scope="module")
def resnet18_weights(tmp_path_factory):
    import timm
    from safetensors.torch import save_file

    path = tmp_path_factory.mktemp("weights") / "resnet18.safetensors"
    save_file({k: v.contiguous() for k, v in timm.create_model("resnet18").state_dict().items()}, str(path))
    return str(path)


def test_the_walk_covers_every_builtin_method():
    assert set(BUILTIN_METHODS) <= set(list_methods())


@pytest.mark.parametrize("command, method, section, key, value", list(_cases()))
def test_bad_value_is_one_line_naming_the_key(command, method, section, key, value, tmp_path, capsys, resnet18_weights):
    if command == "pretrain":
        argv = ["pretrain", "--method", method, *SMALL, "--run-dir", str(tmp_path / "run"),
                "--set", "data.synthetic_images=8", "--set", f"{section}.{key}={value}"]
        if method in ("grmc", "moco") and key != "queue_size":
            argv += ["--queue-size", "8"]
        if method == "exemplar" and key != "num_exemplars":
            argv += ["--set", "model.num_exemplars=4"]
        if method == "imagenet" and key != "backbone_weights":
            argv += ["--set", f"model.backbone_weights={resnet18_weights}"]
    else:
        argv = ["finetune", "--arch", "resnet18", "--head", "fcrn", "--max-steps", "1", "--device", "cpu",
                "--no-progress", "--run-dir", str(tmp_path / "run"), "--set", "data.synthetic_images=8",
                "--set", "data.num_workers=0", "--set", f"{section}.{key}={value}"]
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, f"{section}.{key}={value} was accepted (exit {rc})"
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert key in err, err
    assert not (tmp_path / "run" / "checkpoints").exists()  # nothing ran
