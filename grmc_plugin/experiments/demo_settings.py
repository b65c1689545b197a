"""The settings of ``grmc demo`` (:class:`DemoSettings`): one dataclass, validated before anything runs.

Every field is a constructor argument and a key of the demo's ``results.json``;
:func:`~grmc_plugin.experiments.demo.run_demo` takes one of these. The fields
are the demo's grid (inits, budgets, seeds, scenes) and two sections, ``pretrain``
and ``finetune``, that every run shares: partial ``grmc pretrain`` / ``grmc
finetune`` configs (:mod:`~grmc_plugin.experiments.stages`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Mapping, Sequence

import numpy as np

from grmc_plugin.checks import check_seeds, check_timm_arch
from grmc_plugin.declared import (
    Bound,
    PositiveInt,
    check_values,
    choices,
    declarations,
)
from grmc_plugin.errors import ConfigError
from grmc_plugin.experiments.cells import epoch_steps, paired_pretrain_seed
from grmc_plugin.experiments.method_view import method_view
from grmc_plugin.experiments.presets import get_path, load_preset, section_flag_label, with_preset
from grmc_plugin.experiments.stages import check_sections, stage_value
from grmc_plugin.methods.base import method_arguments
from grmc_plugin.registry import get_method, list_methods
from grmc_plugin.runtime import fast_precision

__all__ = ["PRECISIONS", "SECTION_FLAGS", "DemoSettings"]

#: the constructor arguments the demo gives every pretrained method itself, and the field that holds each
_PRETRAIN_BUDGET = {"arch": "arch", "input_size": "input_size"}
#: the DepthModel arguments that the demo sets per run, and the field that holds each
_FINETUNE_BUDGET = {"encoder": "curve_methods", "arch": "arch", "head": "head", "freeze_encoder": "frozen_readout"}
#: the keys of each section's subsections beside ``model`` that the demo reads (stages.check_stage)
_PRETRAIN_LAYOUT = {"trainer": ("max_steps",), "data": ("num_workers",), "probe": ("every_n_steps",)}
_FINETUNE_LAYOUT = {"trainer": ("max_steps", "max_epochs", "min_steps", "val_every_n_steps"),
                    "data": ("batch_size", "val_images")}
_LAYOUTS = {"pretrain": _PRETRAIN_LAYOUT, "finetune": _FINETUNE_LAYOUT}
_BUDGETS = {"pretrain": _PRETRAIN_BUDGET, "finetune": _FINETUNE_BUDGET}
#: the section keys that have a ``grmc demo`` flag of their own: the flag's dest -> the dotted paths it sets
SECTION_FLAGS = {"pretrain_steps": ("pretrain.trainer.max_steps",),
                 "pretrain_lr": ("pretrain.model.lr",),
                 "finetune_steps": ("finetune.trainer.max_steps",),
                 "finetune_epochs": ("finetune.trainer.max_epochs",),
                 "finetune_min_steps": ("finetune.trainer.min_steps",),
                 "finetune_lr": ("finetune.model.lr",),
                 "finetune_lr_schedule": ("finetune.model.lr_schedule",),
                 "encoder_lr_scale": ("finetune.model.encoder_lr_scale",),
                 "num_workers": ("pretrain.data.num_workers",)}
#: how an error names a section key: its flag (``--pretrain-steps``), or its dotted path
_label = section_flag_label(SECTION_FLAGS)


def _int_tuple(name: str, values: Any) -> tuple[int, ...]:
    """``values`` as a tuple of ints; a string, a float or a non-sequence is a one-line error, not a traceback."""
    if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or any(
            isinstance(v, bool) or not isinstance(v, (int, np.integer)) for v in values):
        raise ConfigError(f"{name} must be a list of integers, got {values!r}")
    return tuple(int(v) for v in values)


def _check_methods(s: "DemoSettings") -> None:
    """Every fine-tuned init is registered, and every one that trains is pretrained."""
    known = list_methods()
    bad = [m for m in (*s.methods, *s.pretrain_methods) if m not in known]
    if bad or not s.methods:
        raise ConfigError(f"methods must be registered methods, got {bad or []}; registered: {', '.join(known)}")
    if isinstance(s.whole_pool_methods, (str, bytes)) or (s.whole_pool_methods is not None and any(
            m not in known for m in s.whole_pool_methods)):
        raise ConfigError(f"whole_pool_methods must be a list of registered methods or null, got "
                          f"{s.whole_pool_methods!r}; registered: {', '.join(known)}")
    missing = [m for m in s.methods if get_method(m).requires_training and m not in s.pretrain_methods]
    if missing:
        raise ConfigError(f"methods {missing} are fine-tuned but not in pretrain_methods")


@with_preset
@dataclass
class DemoSettings:
    """``grmc demo``: GRMC vs MoCo vs random initialisation on the embedded synthetic scenes.

    Defaults are sized for about 15 minutes on 2 CPU cores (why each is what it
    is: docs/studies/2026-12-21-demo-settings.md). The same budgets apply to every method:
    grmc and moco pretrain with identical MoCo settings and steps, and every
    initialisation is fine-tuned with the same labels (per seed), steps, batch
    and learning rate. Fine-tuning seed ``seeds[i]`` starts from the encoder
    pretrained with ``pretrain_seeds[i % len(pretrain_seeds)]``, so the spread
    over seeds includes pretraining's. Every pretraining run logs the online
    depth probe; every fine-tuning run logs a validation curve; both use the
    synthetic validation scenes, never the test split.

    ``eval_split="validation"`` scores on held-out *training-distribution*
    scenes instead of the test split; the defaults were chosen there.
    ``frozen_readout`` also trains the head alone on every frozen encoder
    (the frozen-encoder protocol, which isolates representation quality).

    Example::

        >>> DemoSettings(tiny=True).resolved().input_size
        (32, 32)
    """

    out: str = "runs/demo"
    arch: str = "resnet18"
    head: str = "densedepth"
    # NYU's 3:4 aspect at 1/10 of its size: the size at which the two calibrated budgets fit the
    # 15-minute target; random init learns from labels as it does at 72x96
    # (docs/studies/2026-12-21-demo-settings.md)
    input_size: Sequence[int] = (48, 64)
    # rendered once; more distinct images than queue slots x 4, so the
    # queue rarely holds an older key of the query's own image (a false negative)
    unlabeled_images: PositiveInt = 2400
    # A partial grmc pretrain config that both pretrained methods share (docs/configs.md): ``model``
    # keys go to every method whose constructor takes them (None: the method's default).
    # - trainer.max_steps 125: two pretraining seeds of each method within the demo's budget;
    # - model.lr 0.015: the paper's SGD lr;
    # - model.lr_schedule constant: a cosine decay to 0 within ~150 steps lets the key encoder catch up
    #   with a query encoder whose embeddings have not spread out: positives' and negatives' similarities
    #   converge at the end (docs/studies/2026-12-21-demo-settings.md);
    # - model.queue_size 512: 16 batches of keys, recent enough to come from a similar key encoder;
    # - model.key_momentum 0.99: the paper's 0.999 suits 10^5 steps; after 125 steps it would leave the key
    #   encoder 88 % at its random init, 0.99 keeps ~28 %;
    # - model.bn_splits 4: single-device shuffle-BN, 4 groups of 8 with their own BN statistics;
    # - model.proj_batch_norm: without BatchNorm in the projection head the queries of a batch nearly
    #   collapse (a shared component dominates pooled ReLU features) and the loss rises; with it the
    #   queries stay apart and grmc's loss falls after the queue fills
    #   (docs/studies/2026-12-21-demo-settings.md);
    # - probe.every_n_steps: the online depth probe on the synthetic validation scenes.
    pretrain: Mapping[str, Any] = dataclasses.field(default_factory=lambda: {
        "model": dict(batch_size=32, lr=0.015, lr_schedule="constant", queue_size=512, key_momentum=0.99,
                      bn_splits=4, proj_batch_norm=True),
        "trainer": {"max_steps": 125}, "data": {"num_workers": 0}, "probe": {"every_n_steps": 50}})
    # One pretraining run per method: every fine-tuning seed starts from it, so the seeds' spread is the
    # fine-tuning's alone (``--pretrain-seeds 0 1`` adds the pretraining's; grmc benchmark --profile cpu
    # has two). A second seed did not fit beside the whole pool.
    pretrain_seeds: Sequence[int] = (0,)
    pretrain_methods: Sequence[str] = ("grmc", "moco")
    train_images: PositiveInt = 1000
    # The calibrated ladder's two ends (benchmarks/calibrate.py): 1 % of the pool, the paper's smallest
    # budget, where random init sits at the prior, and the whole pool, where it climbs well above it.
    # 10 % is not enough to show the instrument sees (docs/studies/2026-12-21-demo-settings.md).
    labels: Sequence[int] = (10, 1000)
    curve_methods: Sequence[str] = ("random", "grmc", "moco")  # fine-tuned at every budget
    smallest_only_methods: Sequence[str] = ()  # fine-tuned at the smallest budget only
    # At a budget of the whole pool (labels == train_images) only these inits (None: every one) and the
    # first ``whole_pool_seeds`` seeds (None: all) are fine-tuned. That budget is the top of random's
    # curve, which the calibration and the label-efficiency factor read; each of its cells trains 16
    # epochs of 1000 labels (2000 steps), so more of them would not fit the demo's 15 minutes.
    whole_pool_methods: Sequence[str] | None = ("random",)
    whole_pool_seeds: Annotated[int | None, Bound(ge=1)] = 2
    # A partial grmc finetune config that every fine-tuned init shares; ``model`` keys are DepthModel's
    # (None or absent: its default, which also checks each value; e.g. decoder_width, the head's channels
    # / the deepest encoder channels, or encoder_lr_scale, the encoder's share of model.lr, never given to
    # the frozen readout).
    # - trainer.max_epochs 16 with min_steps 150: each budget trains that many epochs of its labeled set,
    #   as the paper does (20 for DenseDepth), and never fewer than 150 steps, so a larger budget is not
    #   scored after fewer updates per label than a smaller one. 16 rather than the paper's and --profile
    #   cpu's 20: the whole pool then trains 2000 steps instead of 2500, which is what fits the demo's 15
    #   minutes, and random init still climbs well above the prior there. The 1 % budget trains its 150
    #   steps either way: at Adam 1e-3 every init's validation d1 with 10 labels levels off by steps
    #   100-125, and 150 keep a short plateau (docs/studies/2026-12-21-demo-settings.md). trainer.max_steps
    #   instead: that many steps at every budget.
    # - trainer.val_every_n_steps 25: validation d1 at least that often (a sixth of a longer run), on
    #   data.val_images validation scenes;
    # - model.lr_schedule cosine: decayed to ~0 at the last step, so a run is scored where it settled, not
    #   wherever its last batches left it ("constant" keeps the lr);
    # - model.fused_adam: one kernel per Adam step instead of torch's per-tensor loop on the CPU, the same
    #   update, faster (docs/performance.md).
    finetune: Mapping[str, Any] = dataclasses.field(default_factory=lambda: {
        "model": dict(lr=1e-3, lr_schedule="cosine", fused_adam=True),
        "trainer": {"max_epochs": 16, "min_steps": 150, "val_every_n_steps": 25},
        "data": {"batch_size": 8, "val_images": 32}})
    # Lightning's precision of every pretraining and fine-tuning run; scoring always runs in float32.
    # bfloat16 convolutions with float32 weights are faster per step on a CPU with AVX512-BF16 or AMX
    # and on GPUs since Ampere, and random init learns alike (docs/studies/2026-12-21-demo-settings.md);
    # without them torch emulates bfloat16 and a step is many times slower. "auto" picks the faster
    # for the device (runtime.fast_precision) and the run records which.
    # (the half-precision ones keep float32 weights; "-true" ones would not)
    precision: Literal["auto", "32-true", "bf16-mixed", "16-mixed"] = "auto"
    frozen_readout: bool = False
    seeds: Sequence[int] = (0, 1, 2)  # three keep every init at both budgets near the 15-minute target
    test_images: PositiveInt = 100
    eval_split: Literal["test", "validation"] = "test"
    device: str = "cpu"
    keep_checkpoints: Literal["all", "figures"] = "figures"
    # cells in worker processes (None / 0: one per usable core, at most 8; 1 on a GPU), each with
    # ``threads`` torch threads (None: 1 on the CPU, torch's default on a GPU). One-thread processes
    # side by side train these small models faster than one process with more threads, and one thread
    # per cell makes the numbers independent of the machine's core count (docs/reproducibility.md).
    jobs: Annotated[int | None, Bound(ge=0)] = None
    threads: Annotated[int | None, Bound(ge=1)] = None
    progress: bool = True
    tiny: bool = False

    #: the fields that every layer (--tiny, --config, flags, --set) updates key by key
    SECTIONS = ("pretrain", "finetune")
    #: how an error names a section key (presets.apply_length_rule)
    setting_label = staticmethod(_label)

    @staticmethod
    def check_layer(layer: Mapping[str, Any]) -> None:
        """Each section key of one layer of settings alone (presets.layered_values)."""
        check_sections(layer, _LAYOUTS, _BUDGETS, _label, tied=False)

    def preset_values(self, given: frozenset[str]) -> dict[str, Any]:
        """With ``tiny``: ``grmc_plugin/configs/presets/demo_tiny.yaml``, for every field the caller did not pass.

        A value the caller passed wins, even one equal to the default
        (``--tiny --seeds 0 1 2`` runs three seeds, ``--tiny --labels 0`` is refused).
        """
        return load_preset("demo", "tiny") if self.tiny else {}

    def resolved(self) -> "DemoSettings":
        """A copy with integer sequences checked (labels sorted), validated (the preset is already in)."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for key in ("input_size", "labels", "seeds", "pretrain_seeds"):
            values[key] = _int_tuple(key, values[key])
        values["labels"] = tuple(sorted(values["labels"]))
        if values["precision"] == "auto":
            values["precision"] = fast_precision(values["device"])
        out = DemoSettings(**values)
        out.validate()
        return out

    def validate(self) -> None:
        """A one-line :class:`ConfigError` for the first bad value, before anything is rendered or trained."""
        check_values({f.name: getattr(self, f.name) for f in dataclasses.fields(self)}, declarations(DemoSettings))
        if len(self.input_size) != 2 or min(self.input_size) < 16:
            raise ConfigError(f"input_size must be H W with H, W >= 16, got {list(self.input_size)}")
        check_timm_arch("arch", self.arch)
        if not self.labels or self.labels[0] < 1 or self.labels[-1] > self.train_images:
            raise ConfigError(f"labels must be counts in [1, train_images={self.train_images}], "
                              f"got {list(self.labels)}")
        for name in ("seeds", "pretrain_seeds"):
            check_seeds(name, getattr(self, name))
        _check_methods(self)
        check_sections(self, _LAYOUTS, _BUDGETS, _label)
        if get_path(self.pretrain, "trainer.max_steps") is None:
            raise ConfigError(f"{_label('pretrain.trainer.max_steps')}: the demo pretrains every method for a "
                              "number of steps; give one")
        for method in self.pretrain_methods:  # the rules live with the method (check_arguments)
            cls = get_method(method)
            arguments = {**method_arguments(cls), **self.pretrain_arguments(method)}
            try:
                cls.check_arguments(arguments)
            except ConfigError as err:
                raise ConfigError(f"pretraining {method}: {err}") from None
            if self.unlabeled_images < arguments["batch_size"]:
                raise ConfigError(f"unlabeled_images ({self.unlabeled_images}) must be >= the pretraining batch "
                                  f"({arguments['batch_size']})")

    def pretrain_arguments(self, method: str) -> dict[str, Any]:
        """The constructor arguments ``method`` is pretrained with.

        Every method gets the same architecture and input; each
        ``pretrain.model`` key (batch, lr and schedule; the MoCo family's
        queue, key momentum, shuffle-BN groups, projection BatchNorm) goes to
        each method whose constructor takes it, and a method that sizes itself
        by the unlabeled set (Exemplar's seed images) gets that size, as in
        ``grmc benchmark``.
        """
        budget = {"arch": self.arch, "input_size": list(self.input_size)}  # a config holds lists, as YAML does
        view = method_view(method)
        return {**budget, **view.section_arguments(get_path(self.pretrain, "model") or {}),
                **view.dataset_arguments(self.unlabeled_images)}

    @property
    def protocols(self) -> tuple[str, ...]:
        """``finetune`` (everything trains) and, with ``frozen_readout``, ``frozen`` (the head alone)."""
        return ("finetune", "frozen") if self.frozen_readout else ("finetune",)

    @property
    def methods(self) -> tuple[str, ...]:
        """Every initialisation the demo fine-tunes, in table order."""
        return tuple(dict.fromkeys((*self.curve_methods, *self.smallest_only_methods)))

    @property
    def figure_budget(self) -> int:
        """The budget whose first-seed fine-tuning curves the report shows: the largest, where the networks
        have learned most from the labels."""
        return self.labels[-1]

    def runs_at(self, labels: int) -> tuple[tuple[str, ...], tuple[int, ...]]:
        """The inits and the fine-tuning seeds fine-tuned with ``labels`` labels (see ``whole_pool_methods``)."""
        methods, seeds = (self.methods if labels == self.labels[0] else tuple(self.curve_methods)), tuple(self.seeds)
        if labels == self.train_images:
            if self.whole_pool_methods is not None:
                methods = tuple(m for m in methods if m in self.whole_pool_methods)
            seeds = seeds[:self.whole_pool_seeds]  # None: every seed
        return methods, seeds

    def largest_budget_of(self, method: str) -> int:
        """The largest budget ``method`` is fine-tuned at: Figs. 4-5 show its first seed's network there."""
        return max(n for n in self.labels if method in self.runs_at(n)[0])

    def finetune_value(self, path: str) -> Any:
        """What every fine-tuning run gets at ``path`` of ``finetune`` (``"data.batch_size"``), default included."""
        return stage_value(self.finetune, "finetune", path)

    def finetune_steps_for(self, labels: int) -> int:
        """Optimizer steps of a fine-tuning run with ``labels`` labeled scenes (see ``finetune``)."""
        steps = get_path(self.finetune, "trainer.max_steps")
        if steps:
            return int(steps)
        return epoch_steps(self.finetune_value("trainer.max_epochs"), labels, self.finetune_value("data.batch_size"),
                           get_path(self.finetune, "trainer.min_steps") or 1)

    def val_every_for(self, labels: int) -> int:
        """Validation interval of a run with ``labels`` labels: ``val_every_n_steps``, or a sixth of a longer run."""
        return max(get_path(self.finetune, "trainer.val_every_n_steps") or 1, self.finetune_steps_for(labels) // 6)

    def pretrain_seed_for(self, seed: int) -> int:
        """The pretraining seed whose encoders fine-tuning seed ``seed`` starts from."""
        return paired_pretrain_seed(self.seeds, self.pretrain_seeds, seed)


#: what every run may train in: ``DemoSettings.precision``'s choices (the CLI's too)
PRECISIONS = tuple(choices(DemoSettings, "precision"))
