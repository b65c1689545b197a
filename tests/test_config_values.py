"""Every config key of every method and command: a wrong type or an out-of-range value is one line, exit 2.

The values are derived from each key's default and its declaration (grmc_plugin.declared), so a key
added later is walked too: a wrong type, -5 (or an inverted pair), and a value above its declared upper
bound. A numeric key must declare a Bound or be one of the few checked in code (``HAND_CHECKED``), so a
new key cannot go unchecked silently. Then the flags of ``grmc evaluate``,
``grmc predict``, ``grmc benchmark`` and ``grmc demo``, and ``grmc benchmark --pretrain-batch-size``.
"""

import collections.abc
import dataclasses
import functools
import inspect
import typing

import pytest

from grmc_plugin.cli import main
from grmc_plugin.errors import ConfigError
from grmc_plugin.config import (
    FINETUNE_TRAINER_DEFAULTS,
    DataConfig,
    FinetuneDataConfig,
    ProbeConfig,
    TrainerConfig,
)
from grmc_plugin.declared import declarations
from grmc_plugin.methods.base import method_arguments
from grmc_plugin.registry import get_method, list_methods

BUILTIN_METHODS = ["densecl", "detcon", "exemplar", "grmc", "imagenet", "moco", "random", "rotation", "vicregl"]
SMALL = ["--arch", "resnet18", "--input-size", "32", "32", "--batch-size", "4", "--max-steps", "1", "--device", "cpu",
         "--no-progress", "--num-workers", "0"]
SYNTHETIC_IMAGES = 8  # data.synthetic_images of every walked run
# Keys whose "bad" value is not derivable from the default, or which take any value of their type.
NO_RANGE = {"arch", "backbone_weights", "channels_last", "shuffle_bn", "proj_batch_norm", "key_standardize",
            "on_bad_image", "path", "run_dir", "progress_bar", "deterministic", "encoder_source", "val_data", "data",
            "logger", "freeze_encoder", "split", "val_split", "input_standardize", "keep_aspect"}

# Keys whose bounds are rules between values, or ranges of a pair, checked in code rather than declared
# in the key's annotation (grmc_plugin.declared): a value just above each one's upper bound.
HAND_UPPER = {
    "bn_splits": "8",  # MoCoBase: must divide batch_size (4 in SMALL)
    "crop_scale": "[0.5, 2]",  # check_range(crop_scale, 0, 1): fractions of the image area
    "hsv_shift": "[0, 2]",  # ExemplarTransform: check_range(hsv_shift, -1, 1)
    "low": "201",  # GradMoCo: low <= high (default 200), Canny's hysteresis pair
    "min_depth": "11",  # DepthModel: min_depth < max_depth (default 10 m)
    "label_fraction": "2",  # FinetuneDataConfig: in (0, 1], with a hint for a percentage
    "num_labels": str(SYNTHETIC_IMAGES + 1),  # labeled_subset: at most the training set (8 synthetic scenes here)
}
# Numeric keys checked in code, not by a declared Bound (sizes and pairs: check_size / check_range).
HAND_CHECKED = {"num_matches", "mask_grid", "global_crop_scale", "local_crop_scale", "input_size", "synthetic_size", "sigmas", "hsv_power", "hsv_scale", "max_steps", *HAND_UPPER}
_SAMPLES = {str: "x", float: 0.5, int: 1, bool: True}


def _example(default, hint):
    """``default``, or for a ``None`` default a value of the annotation's type (so the key is walked too)."""
    if default is not None:
        return default
    for arg in typing.get_args(hint):
        if typing.get_origin(arg) in (list, tuple, collections.abc.Sequence):
            return [32, 32]
        if arg in _SAMPLES:
            return _SAMPLES[arg]
    return None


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


def _declared_upper(decl):
    """A value just above the declared upper bound, as the command line writes it (``None``: no upper bound)."""
    above = [b.above() for b in (decl.bounds if decl is not None else ()) if b.above() is not None]
    return None if not above else str(int(above[0]) if float(above[0]).is_integer() else above[0])


def _bad_values(key, default, decl):
    """``(kind, value)`` of every bad value of a key: a wrong type, below its range, above its upper bound."""
    upper = HAND_UPPER.get(key, _declared_upper(decl))
    for kind, value in (("type", _wrong_type(default)), ("range", _out_of_range(key, default)), ("upper", upper)):
        if value is not None:
            yield kind, value


def _dataclass_keys(cls, defaults=None):
    declared = declarations(cls)
    for name in cls.__dataclass_fields__:
        yield name, _example((defaults or {}).get(name, getattr(cls(), name)), declared[name].hint), declared[name]


def _keys():
    """``(command, method, section, key, example value, declaration)`` of every walked key."""
    for method in BUILTIN_METHODS:
        declared = declarations(get_method(method))
        for key, default in method_arguments(get_method(method)).items():
            if default is not inspect.Parameter.empty and default is not None:
                yield "pretrain", method, "model", key, default, declared.get(key)
    for section, cls in (("data", DataConfig), ("trainer", TrainerConfig), ("probe", ProbeConfig)):
        for key, value, decl in _dataclass_keys(cls):
            yield "pretrain", "grmc", section, key, value, decl
    from grmc_plugin.depth import DepthModel

    declared = declarations(DepthModel)
    for name, p in inspect.signature(DepthModel.__init__).parameters.items():
        if name not in ("self", "encoder", "arch"):
            yield "finetune", None, "model", name, _example(p.default, declared[name].hint), declared[name]
    for key, value, decl in _dataclass_keys(FinetuneDataConfig):
        yield "finetune", None, "data", key, value, decl
    for key, value, decl in _dataclass_keys(TrainerConfig, FINETUNE_TRAINER_DEFAULTS):
        yield "finetune", None, "trainer", key, value, decl


def _cases():
    for command, method, section, key, default, decl in _keys():
        for kind, value in _bad_values(key, default, decl):
            where = f"{method}-{section}" if method else section
            yield pytest.param(command, method, section, key, value, id=f"{command}-{where}-{key}-{kind}")


def _numeric(value):
    if isinstance(value, (list, tuple)):
        return bool(value) and all(_numeric(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@pytest.fixture(scope="module")
def resnet18_weights(tmp_path_factory):
    import timm
    from safetensors.torch import save_file

    path = tmp_path_factory.mktemp("weights") / "resnet18.safetensors"
    save_file({k: v.contiguous() for k, v in timm.create_model("resnet18").state_dict().items()}, str(path))
    return str(path)


def test_the_walk_covers_every_builtin_method():
    assert set(BUILTIN_METHODS) <= set(list_methods())


def test_every_numeric_key_declares_its_bounds_or_is_checked_in_code():
    walked = [(section, key, decl) for _, _, section, key, value, decl in _keys()
              if key not in NO_RANGE and _numeric(value)]
    undeclared = sorted({f"{section}.{key}" for section, key, decl in walked
                         if key not in HAND_CHECKED and not (decl is not None and decl.bounds)})
    assert not undeclared, "declare a Bound in these keys' annotations (grmc_plugin.declared)"
    assert set(HAND_CHECKED) <= {key for _, key, _ in walked}, "HAND_CHECKED names a key that is not walked"
    # the walk includes grmc finetune's trainer section, with the fine-tuning defaults
    assert any(k[:5] == ("finetune", None, "trainer", "max_epochs", FINETUNE_TRAINER_DEFAULTS["max_epochs"])
               for k in _keys())


def test_declared_upper_bounds_are_walked():
    cases = {(p.values[2], p.values[3], p.values[4]) for p in _cases()}
    assert ("trainer", "seed", str(2**32)) in cases  # Bound(le=MAX_SEED): one above numpy's range
    assert ("model", "momentum", "1") in cases  # Bound(lt=1)
    assert ("data", "hflip_p", "2") in cases  # Bound(le=1)


@pytest.mark.parametrize("command, method, section, key, value", list(_cases()))
@pytest.mark.slow
def test_bad_value_is_one_line_naming_the_key(command, method, section, key, value, tmp_path, capsys, resnet18_weights):
    if command == "pretrain":
        argv = ["pretrain", "--method", method, *SMALL, "--run-dir", str(tmp_path / "run"),
                "--set", f"data.synthetic_images={SYNTHETIC_IMAGES}", "--set", f"{section}.{key}={value}"]
        if method in ("grmc", "moco", "densecl") and key != "queue_size":
            argv += ["--queue-size", "8"]
        if method == "exemplar" and key != "num_exemplars":
            argv += ["--set", "model.num_exemplars=4"]
        if method == "imagenet" and key != "backbone_weights":
            argv += ["--set", f"model.backbone_weights={resnet18_weights}"]
    else:
        argv = ["finetune", "--arch", "resnet18", "--head", "fcrn", "--max-steps", "1", "--device", "cpu",
                "--no-progress", "--run-dir", str(tmp_path / "run"), "--set",
                f"data.synthetic_images={SYNTHETIC_IMAGES}", "--set", "data.num_workers=0",
                "--set", f"{section}.{key}={value}"]
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, f"{section}.{key}={value} was accepted (exit {rc})"
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert key in err, err
    assert not (tmp_path / "run" / "checkpoints").exists()  # nothing ran


# --------------------------------------------------------------------------------------
# the flags of grmc evaluate / predict / benchmark / demo
# --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cli_files(tmp_path_factory):
    """An untrained depth checkpoint (saved, not trained), an image, an rgb/ + depth/ folder and a plain file."""
    import cv2
    import numpy as np
    import pytorch_lightning as pl

    from grmc_plugin.depth import DepthModel

    root = tmp_path_factory.mktemp("cli")
    model = DepthModel(encoder="random", arch="resnet18", head="fcrn")
    trainer = pl.Trainer(max_steps=0, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False, accelerator="cpu")
    trainer.strategy.connect(model)
    trainer.save_checkpoint(root / "model.ckpt")
    (root / "rgbd" / "rgb").mkdir(parents=True)
    (root / "rgbd" / "depth").mkdir()
    cv2.imwrite(str(root / "image.png"), np.zeros((32, 32, 3), np.uint8))
    cv2.imwrite(str(root / "rgbd" / "rgb" / "a.png"), np.zeros((32, 32, 3), np.uint8))
    cv2.imwrite(str(root / "rgbd" / "depth" / "a.png"), np.full((32, 32), 1500, np.uint16))
    return {"model": str(root / "model.ckpt"), "image": str(root / "image.png"), "rgbd": str(root / "rgbd"),
            "file": str(root / "image.png"), "missing": str(root / "missing.zip")}


EVAL = ["evaluate", "--model", "{model}", "--device", "cpu", "--no-progress", "--limit", "1", "--out", "{tmp}/eval"]
PREDICT = ["predict", "--model", "{model}", "--device", "cpu", "--out", "{tmp}/pred"]
QUICK = ["benchmark", "--quick", "--no-progress", "--out", "{tmp}/bench"]
DEMO = ["demo", "--no-progress", "--out", "{tmp}/demo"]
# (id, argv, what the one line must name): the flag, or the name the flag's value has where it is checked
# (evaluate / predict check function arguments: max_depth; the demo checks DemoSettings fields: labels).
# Marked (*): these used to be tracebacks or to start a run (each was fixed before 0.1.0).
BAD_FLAGS = [
    ("evaluate-model-missing", [*EVAL, "--model", "{missing}"], "--model"),  # (*) cli.py
    ("evaluate-data-missing", [*EVAL, "--data", "{missing}"], "--data"),  # (*) cli.py
    ("evaluate-max-depth-0", [*EVAL, "--max-depth", "0"], "max_depth"),
    ("evaluate-max-depth-negative", [*EVAL, "--max-depth", "-1"], "max_depth"),
    ("evaluate-limit-0", [*EVAL, "--limit", "0"], "limit"),  # (*) finetuning.py
    ("evaluate-limit-negative", [*EVAL, "--limit", "-1"], "limit"),  # (*) finetuning.py
    ("evaluate-clip-min-negative", [*EVAL, "--clip-min", "-1"], "clip_min"),  # (*) finetuning.py: a traceback
    ("evaluate-clip-min-above-max-depth", [*EVAL, "--clip-min", "20"], "clip_min"),  # (*) the same
    ("evaluate-depth-scale-0", [*EVAL, "--data", "{rgbd}", "--depth-scale", "0"], "depth_scale"),
    ("evaluate-invalid-value-negative", [*EVAL, "--data", "{rgbd}", "--invalid-value", "-1"], "invalid_value"),
    ("evaluate-out-is-a-file", [*EVAL, "--out", "{file}"], "--out"),  # (*) cli.py: FileExistsError traceback
    ("predict-model-missing", [*PREDICT, "--model", "{missing}", "{image}"], "--model"),  # (*) cli.py
    ("predict-image-missing", [*PREDICT, "{missing}"], "{missing}"),
    ("predict-depth-scale-0", [*PREDICT, "--depth-scale", "0", "{image}"], "depth_scale"),
    ("predict-depth-scale-negative", [*PREDICT, "--depth-scale", "-5", "{image}"], "depth_scale"),
    ("predict-out-is-a-file", [*PREDICT, "--out", "{file}", "{image}"], "--out"),  # (*) cli.py: FileExistsError
    ("benchmark-seeds-negative", [*QUICK, "--seeds", "-1"], "--seeds"),
    ("benchmark-seeds-repeated", [*QUICK, "--seeds", "0", "0"], "--seeds"),
    ("benchmark-seeds-above-numpy", [*QUICK, "--seeds", str(2**32)], "--seeds"),  # (*) benchmark.py
    ("benchmark-pretrain-seeds-negative", [*QUICK, "--pretrain-seeds", "-2"], "--pretrain-seeds"),
    ("benchmark-methods-unknown", [*QUICK, "--methods", "nosuch"], "--methods"),
    ("benchmark-heads-unknown", [*QUICK, "--heads", "nosuch"], "--heads"),
    ("benchmark-arch-unknown", [*QUICK, "--arch", "nosuch"], "--arch"),
    ("benchmark-label-fractions-0", [*QUICK, "--label-fractions", "0"], "--label-fractions"),
    ("benchmark-label-fractions-above-1", [*QUICK, "--label-fractions", "1.5"], "--label-fractions"),
    ("benchmark-nyu-missing", ["benchmark", "--no-progress", "--out", "{tmp}/b", "--nyu", "{missing}"], "--nyu"),
    ("benchmark-nyu-test-missing", [*QUICK, "--nyu-test", "{missing}"], "--nyu-test"),
    ("benchmark-make3d-missing", [*QUICK, "--make3d", "{missing}"], "--make3d"),
    ("benchmark-imagenet-weights-missing", [*QUICK, "--imagenet-weights", "{missing}"], "--imagenet-weights"),
    ("benchmark-jobs-negative", [*QUICK, "--jobs", "-1"], "--jobs"),
    ("benchmark-threads-0", [*QUICK, "--threads", "0"], "--threads"),
    # (*) benchmark.py BenchmarkSettings.validate: these used to start the grid (or blame --queue-size)
    ("benchmark-pretrain-batch-size-0", [*QUICK, "--pretrain-batch-size", "0"], "--pretrain-batch-size"),
    ("benchmark-batch-size-alias-negative", [*QUICK, "--batch-size", "-3"], "--pretrain-batch-size"),
    ("benchmark-finetune-batch-size-0", [*QUICK, "--finetune-batch-size", "0"], "--finetune-batch-size"),
    ("benchmark-queue-size-0", [*QUICK, "--queue-size", "0"], "--queue-size"),
    ("benchmark-pretrain-steps-0", [*QUICK, "--pretrain-steps", "0"], "--pretrain-steps"),
    ("benchmark-pretrain-epochs-negative", [*QUICK, "--pretrain-epochs", "-1"], "--pretrain-epochs"),
    ("benchmark-finetune-steps-negative", [*QUICK, "--finetune-steps", "-1"], "--finetune-steps"),
    ("benchmark-finetune-epochs-0", [*QUICK, "--finetune-epochs", "0"], "--finetune-epochs"),
    ("benchmark-num-workers-negative", [*QUICK, "--num-workers", "-1"], "--num-workers"),
    ("benchmark-input-size-too-small", [*QUICK, "--input-size", "8", "8"], "--input-size"),
    ("demo-labels-0", [*DEMO, "--labels", "0"], "labels"),
    ("demo-labels-above-the-training-scenes", [*DEMO, "--labels", "5000"], "labels"),
    ("demo-tiny-labels-0", [*DEMO, "--tiny", "--labels", "0"], "labels"),
    ("demo-tiny-labels-above-its-scenes", [*DEMO, "--tiny", "--labels", "50"], "labels"),
    ("demo-seeds-repeated", [*DEMO, "--seeds", "0", "0"], "seeds"),
    ("demo-seeds-negative", [*DEMO, "--seeds", "-1"], "seeds"),
    ("demo-seeds-above-numpy", [*DEMO, "--seeds", str(2**32)], "seeds"),
    ("demo-pretrain-seeds-negative", [*DEMO, "--pretrain-seeds", "-1"], "pretrain_seeds"),
    ("demo-pretrain-steps-0", [*DEMO, "--pretrain-steps", "0"], "--pretrain-steps"),
    ("demo-tiny-pretrain-steps-0", [*DEMO, "--tiny", "--pretrain-steps", "0"], "--pretrain-steps"),
    ("demo-finetune-steps-negative", [*DEMO, "--finetune-steps", "-1"], "--finetune-steps"),
    ("demo-finetune-epochs-0", [*DEMO, "--finetune-epochs", "0"], "--finetune-epochs"),
    ("demo-finetune-min-steps-0", [*DEMO, "--finetune-min-steps", "0"], "--finetune-min-steps"),
    ("demo-val-images-0", [*DEMO, "--set", "finetune.data.val_images=0"], "finetune.data.val_images"),
    ("demo-train-images-0", [*DEMO, "--train-images", "0"], "train_images"),
    ("demo-train-images-below-the-labels", [*DEMO, "--train-images", "50"], "labels"),
    ("demo-methods-unknown", [*DEMO, "--methods", "random", "nosuch"], "methods"),
    # a method sized by the unlabeled set: one image cannot make Exemplar's two classes
    ("demo-methods-exemplar-too-few-images", [*DEMO, "--methods", "exemplar", "--set", "unlabeled_images=1",
                                              "--set", "pretrain.model.batch_size=1"], "num_exemplars"),
    ("demo-input-size-too-small", [*DEMO, "--input-size", "8", "8"], "input_size"),
    ("demo-num-workers-negative", [*DEMO, "--num-workers", "-1"], "--num-workers"),
    ("demo-arch-unknown", [*DEMO, "--arch", "nosuch"], "arch"),
    ("demo-jobs-negative", [*DEMO, "--jobs", "-1"], "jobs"),
    ("demo-threads-0", [*DEMO, "--threads", "0"], "threads"),
]


def _started(*args, **kwargs):
    raise AssertionError("the bad flag was accepted: the run started")


@pytest.mark.parametrize("argv, names", [pytest.param(a, n, id=i) for i, a, n in BAD_FLAGS])
@pytest.mark.slow
def test_bad_flag_is_one_line_naming_it(argv, names, cli_files, tmp_path, capsys, monkeypatch):
    import grmc_plugin.experiments.benchmark as benchmark
    import grmc_plugin.experiments.demo as demo

    # the first heavy step of each grid: a flag that gets past validation fails here, before any work
    monkeypatch.setattr(benchmark, "plan_cells", _started)
    monkeypatch.setattr(demo, "materialize_unlabeled", _started)
    values = {**cli_files, "tmp": str(tmp_path)}
    argv, names = [a.format(**values) for a in argv], names.format(**values)
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, f"{argv} exited {rc}"
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert names in err, err
    assert not [p for p in tmp_path.rglob("*") if p.is_file()]  # nothing written (evaluate's metrics, predict's PNGs)


# --------------------------------------------------------------------------------------
# grmc benchmark --pretrain-batch-size (alias --batch-size): the pretraining batch only
# --------------------------------------------------------------------------------------
def _benchmark_settings(*flags):
    from grmc_plugin.cli import benchmark_settings_from_args, build_parser

    return benchmark_settings_from_args(build_parser().parse_args(["benchmark", "--quick", *flags])).resolved()


@pytest.mark.parametrize("flag", ["--pretrain-batch-size", "--batch-size"])
def test_benchmark_pretrain_batch_size_sets_the_pretraining_batch_only(flag, tmp_path):
    from grmc_plugin.experiments.grid import benchmark_finetune_config, benchmark_pretrain_config

    default, s = _benchmark_settings(), _benchmark_settings(flag, "16")
    assert s.pretrain["model"]["batch_size"] == 16 != default.pretrain["model"]["batch_size"]
    assert s.finetune["data"]["batch_size"] == default.finetune["data"]["batch_size"] != 16
    for method in ("grmc", "moco", "rotation", "exemplar"):  # with and without a queue
        ours, theirs = (benchmark_pretrain_config(x, method, "resnet18", 0, tmp_path / "p", "data", 64) for x in (s, default))
        assert ours["model"]["batch_size"] == 16
        theirs["model"]["batch_size"] = 16
        assert ours == theirs  # nothing else of pretraining changes
    ours, theirs = (benchmark_finetune_config(x, "random", "resnet18", "densedepth", 0, tmp_path / "f", 0.5, 100)
                    for x in (s, default))
    assert ours == theirs and ours["data"]["batch_size"] == default.finetune["data"]["batch_size"]  # untouched


def test_benchmark_calibrated_protocol_flags_reach_each_fine_tuning_cell(tmp_path):
    from grmc_plugin.experiments.grid import benchmark_finetune_config

    s = _benchmark_settings("--finetune-epochs", "2", "--finetune-min-steps", "7", "--finetune-lr", "3e-4",
                            "--finetune-lr-schedule", "cosine", "--decoder-width", "0.25", "--frozen-readout",
                            "--whole-pool-methods", "random")
    assert (s.finetune["model"]["lr"], s.frozen_readout, s.whole_pool_methods) == (3e-4, True, ("random",))
    cfg = benchmark_finetune_config(s, "random", "resnet18", "densedepth", 0, tmp_path / "f", 0.5, 100, frozen=True)
    assert cfg["trainer"]["max_steps"] == 2 * 25  # 2 epochs of 100 labels at batch 4, above the 7-step floor
    assert {k: cfg["model"][k] for k in ("lr", "lr_schedule", "decoder_width", "freeze_encoder")} == {
        "lr": 3e-4, "lr_schedule": "cosine", "decoder_width": 0.25, "freeze_encoder": True}
    assert benchmark_finetune_config(s, "random", "resnet18", "densedepth", 0, tmp_path / "f", 0.01, 2)["trainer"][
        "max_steps"] == 7  # 2 epochs of 2 labels would be 2 steps
    for flags, flag in ((["--decoder-width", "0"], "--decoder-width"), (["--decoder-width", "9"], r"--decoder-width .*8\]"),
                        (["--finetune-min-steps", "0"],
                                                                        "--finetune-min-steps"),
                        (["--whole-pool-methods", "nope"], "whole_pool_methods"),
                        (["--finetune-min-steps", "5"], "give --finetune-epochs with it")):  # quick: 3 steps
        with pytest.raises(ConfigError, match=flag):
            _benchmark_settings(*flags)
    from grmc_plugin.cli import benchmark_settings_from_args, build_parser

    off = build_parser().parse_args(["benchmark", "--profile", "cpu", "--no-frozen-readout"])
    assert benchmark_settings_from_args(off).resolved().frozen_readout is False


def test_benchmark_finetune_model_keys_reach_every_fine_tuned_cell_and_layer_key_by_key(tmp_path):
    from grmc_plugin.experiments.grid import benchmark_finetune_config

    s = benchmark_settings("--profile", "cpu", "--set", "finetune.model.encoder_lr_scale=0.3", "--decoder-width",
                           "1").resolved()
    # the profile's keys stay beside the two given: the flag's and --set's
    assert s.finetune["model"] == {"lr": 1e-3, "lr_schedule": "cosine", "fused_adam": True, "encoder_lr_scale": 0.3,
                                   "decoder_width": 1}
    assert s.finetune["trainer"]["max_epochs"] == 20  # the other subsections are the profile's
    model = benchmark_finetune_config(s, "grmc", "resnet18", "densedepth", 0, tmp_path / "f", 0.1, 100)["model"]
    assert (model["encoder_lr_scale"], model["decoder_width"], model["fused_adam"]) == (0.3, 1, True)
    frozen = benchmark_finetune_config(s, "grmc", "resnet18", "densedepth", 0, tmp_path / "f", 0.01, 10, frozen=True)
    assert "encoder_lr_scale" not in frozen["model"] and frozen["model"]["decoder_width"] == 1  # a frozen encoder has no lr
    for sets, message in ((["finetune.model.head=fcrn"], "each cell's head comes from --heads"),
                          (["finetune.model.decoder_widht=1"], "DepthModel takes no 'decoder_widht'"),
                          (["finetune.model.lr_schedule=step"], "--finetune-lr-schedule must be one of"),
                          (["finetune.model.lr=0"], "--finetune-lr must be"),
                          # DepthModel.check_arguments: names, and rules between keys, before any cell runs
                          (["finetune.model.min_depth=20"], "finetune.model: need 0 < min_depth < max_depth"),
                          (["finetune.model.loss=nosuch"], "finetune.model: unknown depth loss 'nosuch'"),
                          # the other subsections: the keys the grid reads, each checked by its config class
                          (["finetune.trainer.max_epochs=0"], "--finetune-epochs must be"),
                          (["finetune.trainer.seed=3"], "the grid sets a cell's other trainer keys itself"),
                          (["finetune.optimizer={}"], "finetune.optimizer: not a subsection the grid reads"),
                          (["finetune.data.batch_size=two"], "--finetune-batch-size must be an integer"),
                          (["pretrain.probe.every_n_steps=0"], "pretrain.probe.every_n_steps must be"),
                          (["pretrain.trainer.checkpoint_every_n_steps=0"],
                           "pretrain.trainer.checkpoint_every_n_steps must be")):
        with pytest.raises(ConfigError, match=message) as info:
            benchmark_settings("--profile", "cpu", *(w for text in sets for w in ("--set", text))).resolved()
        assert "\n" not in str(info.value)


def test_a_length_in_steps_replaces_the_layers_below_in_epochs_and_back(tmp_path):
    from grmc_plugin.experiments.grid import benchmark_finetune_config, benchmark_pretrain_config

    # --profile cpu fine-tunes 20 epochs with a 150-step floor: steps given drop both
    s = benchmark_settings("--profile", "cpu", "--finetune-steps", "50").resolved()
    assert {k: s.finetune["trainer"][k] for k in ("max_steps", "max_epochs", "min_steps")} == {
        "max_steps": 50, "max_epochs": None, "min_steps": None}
    for fraction, labels in ((0.01, 10), (1.0, 1000)):
        cfg = benchmark_finetune_config(s, "random", "resnet18", "densedepth", 0, tmp_path, fraction, labels)
        assert cfg["trainer"]["max_steps"] == 50
    # --quick pretrains 3 steps: epochs given drop them (epochs of the 16-image pool at batch 8)
    q = benchmark_settings("--quick", "--pretrain-epochs", "2").resolved()
    assert (q.pretrain["trainer"]["max_steps"], q.pretrain["trainer"]["max_epochs"]) == (None, 2)
    assert benchmark_pretrain_config(q, "grmc", "resnet18", 0, tmp_path, "d", 16)["trainer"]["max_steps"] == 2 * 2
    with pytest.raises(ConfigError, match="give --pretrain-steps or --pretrain-epochs, not both"):
        benchmark_settings("--pretrain-steps", "3", "--pretrain-epochs", "2")
    # a section given whole (a copy, a --config file) keeps its own length
    assert dataclasses.replace(s).finetune == s.finetune


def test_trainer_min_steps_is_lightnings(tmp_path):
    from grmc_plugin.config import TrainerConfig
    from grmc_plugin.trainer import build_trainer

    trainer = build_trainer(TrainerConfig(device="cpu", run_dir=str(tmp_path), max_epochs=1, min_steps=7,
                                          logger="none", progress_bar=False), tmp_path)
    assert trainer.fit_loop.min_steps == 7 and trainer.fit_loop.max_epochs == 1
    with pytest.raises(ConfigError, match="trainer.min_steps must be"):
        TrainerConfig(min_steps=0).validate()


def test_benchmark_negative_pretrain_batch_size_blames_that_flag(tmp_path, capsys, monkeypatch):
    # The queue check used to blame --queue-size ("must be a multiple of the pretraining batch (-3)").
    import grmc_plugin.experiments.benchmark as benchmark

    monkeypatch.setattr(benchmark, "plan_cells", _started)
    assert main(["benchmark", "--quick", "--pretrain-batch-size", "-3", "--no-progress", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--pretrain-batch-size" in err and "--queue-size" not in err, err


# --------------------------------------------------------------------------------------
# grmc demo --tiny: explicit values win over the preset and are validated (resolve only, nothing runs)
# --------------------------------------------------------------------------------------
def _demo_settings(*flags):
    from grmc_plugin.cli import build_parser, demo_settings_from_args

    return demo_settings_from_args(build_parser().parse_args(["demo", *flags]))


def test_demo_tiny_keeps_explicit_values_and_fills_the_rest():
    from grmc_plugin.experiments.demo_settings import DemoSettings
    from grmc_plugin.experiments.presets import load_preset

    preset = {k: tuple(v) if isinstance(v, list) else v for k, v in load_preset("demo", "tiny").items()}
    tiny = _demo_settings("--tiny").resolved()
    for key, value in preset.items():  # nothing given: the whole preset (a section's keys over the default's)
        got = getattr(tiny, key)
        if isinstance(value, dict):
            got = {sub: {k: got[sub][k] for k in keys} for sub, keys in value.items()}
        assert got == value, key
    assert tiny.pretrain["model"]["key_momentum"] == DemoSettings().pretrain["model"]["key_momentum"]  # kept
    # a value equal to the default is the caller's too (it used to be replaced by the preset's (0, 1))
    assert _demo_settings("--tiny", "--seeds", "0", "1", "2").resolved().seeds == (0, 1, 2)
    assert DemoSettings(tiny=True, seeds=(0, 1, 2)).resolved().seeds == (0, 1, 2)
    s = _demo_settings("--tiny", "--labels", "3", "5", "--seeds", "7", "--pretrain-steps", "3",
                       "--pretrain-lr", "0.06").resolved()
    assert (s.labels, s.seeds, s.pretrain["trainer"]["max_steps"], s.pretrain["model"]["lr"]) == ((3, 5), (7,), 3, 0.06)
    # the rest from the preset
    assert (s.input_size, s.train_images, s.finetune["trainer"]["min_steps"]) == ((32, 32), 20, 2)
    assert DemoSettings(labels=(4, 2)).resolved().labels == (2, 4)  # sorted, as before
    assert DemoSettings(tiny=True).resolved().input_size == (32, 32)


@pytest.mark.parametrize("flags, key", [
    (["--tiny", "--labels", "0"], "labels"),
    (["--tiny", "--labels", "21"], "labels"),  # more than the preset's 20 training scenes
    (["--tiny", "--seeds", "1", "1"], "seeds"),
    (["--tiny", "--finetune-steps", "0"], "--finetune-steps"),
    (["--tiny", "--finetune-min-steps", "0"], "--finetune-min-steps"),
    (["--tiny", "--finetune-steps", "5", "--finetune-epochs", "2"], "give --finetune-steps or --finetune-epochs"),
    (["--tiny", "--finetune-steps", "5", "--finetune-min-steps", "2"], "--finetune-min-steps is the floor"),
    (["--tiny", "--input-size", "8", "8"], "input_size"),
    (["--tiny", "--pretrain-lr=-1"], "--pretrain-lr"),
    (["--tiny", "--pretrain-lr", "nan"], "--pretrain-lr"),
    (["--tiny", "--finetune-lr=-1e-3"], "--finetune-lr"),
    (["--tiny", "--encoder-lr-scale", "0"], "--encoder-lr-scale"),
])
def test_demo_tiny_validates_explicit_values(flags, key):
    from grmc_plugin.errors import ConfigError

    with pytest.raises(ConfigError, match=key) as info:
        _demo_settings(*flags).resolved()
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("field, value, named", [
    ("labels", "abc", "labels"), ("labels", [1.5], "labels"), ("seeds", 3, "seeds"),
    ("input_size", [32.0, 32], "input_size"), ("pretrain", {"model": {"batch_size": 0}}, "pretrain.model.batch_size"),
    ("pretrain", {"data": {"num_workers": -1}}, "--num-workers"), ("arch", "nosuch", "arch"),
    ("jobs", 1.5, "jobs"), ("threads", 0, "threads"), ("pretrain", {"model": {"lr": -0.1}}, "--pretrain-lr"),
    ("finetune", {"model": {"lr": "1e-3"}}, "--finetune-lr"), ("finetune", {"model": {"lr": True}}, "--finetune-lr"),
    ("finetune", {"model": [1]}, "finetune.model"), ("finetune", [1], "finetune"),
    ("finetune", {"data": {"val_images": 0}}, "finetune.data.val_images"),
    ("finetune", {"trainer": {"val_every_n_steps": 0}}, "finetune.trainer.val_every_n_steps"),
    ("pretrain", {"trainer": {"max_steps": None}}, "--pretrain-steps: the demo pretrains"),
    ("pretrain", {"trainer": {"max_epochs": 3}}, "pretrain.trainer.max_epochs: the grid sets"),
    ("unlabeled_images", 16, r"unlabeled_images \(16\) must be >= the pretraining batch \(32\)")])
def test_demo_settings_refuse_bad_values_in_one_line(field, value, named):
    from grmc_plugin.errors import ConfigError
    from grmc_plugin.experiments.demo import DemoSettings

    # programmatic callers get the same one-line errors (no ZeroDivisionError / TypeError from the checks)
    with pytest.raises(ConfigError, match=named) as info:
        DemoSettings(**{field: value}).resolved()
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("key, value, rule", [
    ("queue_size", 0, "a positive integer"), ("bn_splits", 0, "a positive integer"),
    ("key_momentum", 1.5, r"in \[0, 1\]"), ("proj_batch_norm", "yes", "true or false"),
    ("queue_sise", 8, "no registered pretraining method takes"),
    ("input_size", [8, 8], "every method gets the same input_size; set input_size")])
def test_demo_pretrain_model_refuses_bad_keys_in_one_line(key, value, rule):
    from grmc_plugin.errors import ConfigError
    from grmc_plugin.experiments.demo import DemoSettings

    with pytest.raises(ConfigError, match=rf"(pretrain\.model\.{key}|--queue-size)\b.*{rule}") as info:
        DemoSettings(pretrain={"model": {key: value}}).resolved()
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("key, value, rule", [  # DepthModel's own declarations
    ("fused_adam", "yes", "true or false"), ("decoder_width", 10.0, r"\(0, 8\]"), ("decoder_width", "wide", "number"),
    ("encoder_lr_scale", 0.0, "positive"), ("lr_schedule", "step", "one of"),
    ("decoder_widht", 0.25, "DepthModel takes no 'decoder_widht'"),
    ("head", "fcrn", "each cell's head comes from head"), ("freeze_encoder", True, "from frozen_readout")])
def test_demo_finetune_model_refuses_bad_keys_in_one_line(key, value, rule):
    from grmc_plugin.errors import ConfigError
    from grmc_plugin.experiments.demo import DemoSettings

    from grmc_plugin.experiments.demo_settings import SECTION_FLAGS

    # named by the flag that sets the key where there is one (--encoder-lr-scale), else by its path
    flag = next((d for d, paths in SECTION_FLAGS.items() if f"finetune.model.{key}" in paths), None)
    named = "--" + flag.replace("_", "-") if flag else rf"finetune\.model\.{key}\b"
    with pytest.raises(ConfigError, match=rf"{named}.*{rule}") as info:
        DemoSettings(finetune={"model": {key: value}}).resolved()
    assert "\n" not in str(info.value)


def test_demo_finetune_model_reaches_the_runs_and_the_report_key_by_key(tmp_path):
    import collections

    from grmc_plugin.experiments import tables
    from grmc_plugin.experiments.demo import DemoSettings, demo_finetune_config

    s = DemoSettings(finetune={"model": {"max_depth": 8.0, "decoder_width": 0.25}}).resolved()
    assert s.finetune["model"] == {"lr": 1e-3, "lr_schedule": "cosine", "fused_adam": True, "max_depth": 8.0,
                                   "decoder_width": 0.25}
    assert s.finetune["data"] == {"batch_size": 8, "val_images": 32}  # the other subsections are the default's
    model = demo_finetune_config(s, "finetune", "random", 10, 0, tmp_path)["model"]
    assert (model["max_depth"], model["decoder_width"], model["lr_schedule"]) == (8.0, 0.25, "cosine")
    notes = tables.demo_notes(s, collections.defaultdict(int, wall_s=1.0), {"text": "v"}, "test")
    assert "fused Adam lr 0.001 (cosine), decoder width 0.25, DepthModel max_depth 8.0;" in notes
    # a key set to DepthModel's default, or to null, is not written: the cells keep their recorded configs
    plain = DemoSettings(finetune={"model": {"decoder_width": 0.5, "lr_schedule": None}}).resolved()
    assert "decoder_width" not in demo_finetune_config(plain, "finetune", "random", 10, 0, tmp_path)["model"]
    assert "lr_schedule" not in demo_finetune_config(plain, "finetune", "random", 10, 0, tmp_path)["model"]


def test_pretrain_model_layers_key_by_key(tmp_path):
    import yaml

    config = tmp_path / "demo.yaml"
    config.write_text(yaml.safe_dump({"pretrain": {"model": {"queue_size": 64, "bn_splits": 2}}}))
    s = _demo_settings("--config", str(config), "--set", "pretrain.model.bn_splits=null").resolved()
    # default < --config < --set, each key alone; null leaves the key to the method's default
    assert s.pretrain["model"] == {"batch_size": 32, "lr": 0.015, "lr_schedule": "constant", "queue_size": 64,
                                   "key_momentum": 0.99, "bn_splits": None, "proj_batch_norm": True}
    assert s.pretrain["trainer"] == {"max_steps": 125}  # the other subsections are the default's
    assert "bn_splits" not in s.pretrain_arguments("grmc") and s.pretrain_arguments("grmc")["queue_size"] == 64
    assert dataclasses.replace(s).pretrain == s.pretrain  # a copy keeps the dropped key dropped
    b = benchmark_settings("--profile", "cpu", "--queue-size", "1024").resolved()
    assert b.pretrain["model"] == {"batch_size": 32, "lr_schedule": "constant", "queue_size": 1024,
                                   "key_momentum": 0.99, "bn_splits": 4, "proj_batch_norm": True}
    with pytest.raises(ConfigError, match="pretrain must be a mapping of names to values"):
        benchmark_settings("--set", "pretrain=3")
    with pytest.raises(ConfigError, match="pretrain.model must be a mapping of names to values"):
        benchmark_settings("--set", "pretrain.model=3").resolved()


def test_demo_lr_flags_reach_every_method_and_init(tmp_path):
    from grmc_plugin.config import FinetuneConfig, PretrainConfig
    from grmc_plugin.experiments.demo import demo_finetune_config, demo_pretrain_config

    s = _demo_settings("--pretrain-lr", "0.06", "--finetune-lr", "3e-4").resolved()
    for method in s.pretrain_methods:
        cfg = demo_pretrain_config(s, method, 0, tmp_path / method, tmp_path / "data")
        assert cfg["model"]["lr"] == 0.06
        assert PretrainConfig.from_dict(cfg).model["lr"] == 0.06  # a config the trainer accepts, lr intact
    for protocol in ("finetune", "frozen"):
        cfg = demo_finetune_config(s, protocol, "random", 10, 0, tmp_path / protocol)
        assert FinetuneConfig.from_dict(cfg).model["lr"] == 3e-4


def test_demo_encoder_lr_scale_reaches_every_fine_tuned_init_and_not_the_frozen_readout(tmp_path):
    from grmc_plugin.config import FinetuneConfig
    from grmc_plugin.depth import DepthModel
    from grmc_plugin.experiments.demo import demo_finetune_config

    s = _demo_settings("--encoder-lr-scale", "0.3").resolved()
    for encoder in ("random", str(tmp_path / "grmc.safetensors")):
        model = FinetuneConfig.from_dict(demo_finetune_config(s, "finetune", encoder, 10, 0, tmp_path / "f")).model
        assert model["encoder_lr_scale"] == 0.3
    frozen = demo_finetune_config(s, "frozen", "random", 10, 0, tmp_path / "z")["model"]
    assert "encoder_lr_scale" not in frozen and frozen["freeze_encoder"] is True
    DepthModel(**{**frozen, "arch": "resnet18"})  # the frozen readout's model is one DepthModel accepts
    # the default records nothing, so the cells of earlier runs keep their settings and are skipped
    assert "encoder_lr_scale" not in demo_finetune_config(_demo_settings().resolved(), "finetune", "random", 10, 0,
                                                          tmp_path / "d")["model"]
    # and the report's settings say which ran
    from grmc_plugin.experiments.tables import demo_notes

    timing = dict(wall_s=1.0, cpu_count=2, torch_threads=1, skipped_runs=0, compute_s_of_all_runs=0.0)
    notes = demo_notes(s, timing, {"text": "v"}, "synthetic test split")
    assert "Adam lr 0.001 (cosine), the encoder at 0.3 x that lr; seeds" in notes
    assert "the encoder at" not in demo_notes(_demo_settings().resolved(), timing, {"text": "v"}, "test")


def test_print_config_shows_the_resolved_benchmark_and_demo_settings_without_running(capsys, tmp_path):
    import yaml

    from grmc_plugin.cli import main

    def printed(*argv):
        assert main([*argv, "--out", str(tmp_path / "run"), "--print-config"]) == 0
        return yaml.safe_load(capsys.readouterr().out)

    # an explicit value equal to the common default survives the preset (one seed, three tables)
    cpu = printed("benchmark", "--profile", "cpu", "--seeds", "0", "--tables", "1", "2", "3")
    assert cpu["seeds"] == [0] and cpu["tables"] == [1, 2, 3] and cpu["finetune"]["trainer"]["max_epochs"] == 20
    assert printed("benchmark", "--profile", "cpu")["seeds"] == [0, 1, 2, 3, 4]
    demo = printed("demo", "--seeds", "4", "--precision", "32-true")
    assert demo["seeds"] == [4] and demo["precision"] == "32-true" and demo["labels"] == [10, 1000]
    assert not (tmp_path / "run").exists()  # nothing ran
    assert main(["demo", "--labels", "0", "--print-config"]) == 2  # validated first: one line, exit 2
    assert "labels must be counts" in capsys.readouterr().err


# --------------------------------------------------------------------------------------
# every flag of grmc benchmark / grmc demo, given at its default under every preset, survives
# --------------------------------------------------------------------------------------
def _flag_actions(command):
    import argparse

    from grmc_plugin.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return [a for a in sub.choices[command]._actions if a.option_strings and a.dest not in (
        "help", "config", "set", "print_config", "plugins")]


def _as_flags(action, value):
    """The command-line words that give ``value`` to ``action``'s setting, or None if no flag can say it."""
    import argparse

    flag = action.option_strings[0]
    if value is None:
        return None
    if isinstance(action, argparse._StoreConstAction) or action.nargs == 0:
        if isinstance(action, argparse.BooleanOptionalAction):
            return [flag if value else f"--no-{flag[2:]}"]
        return [flag] if value == action.const else None
    values = list(value) if isinstance(value, (list, tuple)) else [value]
    return [flag, *(str(v) for v in values)]


_PRESETS = {"benchmark": [[], ["--quick"], ["--profile", "cpu"]], "demo": [[], ["--tiny"]]}
_RENAMED = {"methods": None, "tiny": None, "quick": None, "profile": None, "nyu": None, "nyu_test": None,
            "make3d": None, "imagenet_weights": None}  # preset switches and paths: not a value to survive


@pytest.mark.parametrize("command", ["benchmark", "demo"])
@pytest.mark.slow
def test_every_flag_given_at_its_default_survives_every_preset(command):
    from grmc_plugin.experiments.benchmark import BenchmarkSettings
    from grmc_plugin.experiments.demo_settings import DemoSettings

    from grmc_plugin.experiments import benchmark, demo_settings
    from grmc_plugin.experiments.presets import flag_values

    cls = BenchmarkSettings if command == "benchmark" else DemoSettings
    # a field's value where no other preset applies: the dataclass default, or the synthetic preset's
    section_flags = (benchmark if command == "benchmark" else demo_settings).SECTION_FLAGS
    named = functools.partial(flag_values, section_flags=section_flags)  # by flag: --queue-size is a section key
    defaults = named(cls().resolved())
    checked = 0
    for action in _flag_actions(command):
        if action.dest in _RENAMED:
            continue
        default = defaults[action.dest]
        words = _as_flags(action, default)
        if words is None:  # a None default (the preset's or the head's) cannot be given on the command line
            continue
        for preset in _PRESETS[command]:
            # the preset layer alone: a value of one preset need not fit another's (the default labels
            # do not fit --tiny's 20 training scenes); test_print_config_... resolves whole runs
            s = benchmark_settings(*preset, *words) if command == "benchmark" else _demo_settings(*preset, *words)
            got = named(s)[action.dest]
            want = tuple(default) if isinstance(default, (list, tuple)) else default
            got = tuple(got) if isinstance(got, (list, tuple)) else got
            assert got == want, (command, preset, words)
            checked += 1
    assert checked >= 15 * len(_PRESETS[command])  # the walk reached the flags


def benchmark_settings(*flags):
    from grmc_plugin.cli import benchmark_settings_from_args, build_parser

    return benchmark_settings_from_args(build_parser().parse_args(["benchmark", *flags]))


def test_config_file_and_set_layer_under_and_over_the_flags(tmp_path):
    import yaml

    config = tmp_path / "demo.yaml"
    config.write_text(yaml.safe_dump({"seeds": [5, 6], "pretrain": {"trainer": {"max_steps": 7}}, "labels": [3, 5]}))
    s = _demo_settings("--tiny", "--config", str(config), "--seeds", "8", "--set",
                       "pretrain.trainer.max_steps=9").resolved()
    # preset < --config < flags < --set
    assert (s.labels, s.seeds, s.pretrain["trainer"]["max_steps"], s.input_size) == ((3, 5), (8,), 9, (32, 32))
    with pytest.raises(ConfigError, match=r"unknown demo setting\(s\) \['seed'\]"):
        _demo_settings("--set", "seed=1")
    config.write_text(yaml.safe_dump({"pretrain": {"trainer": {"max_steps": "many"}}}))
    with pytest.raises(ConfigError, match=r"demo.yaml: --pretrain-steps must be an integer"):
        _demo_settings("--config", str(config))  # a section key's error names the file it is in
