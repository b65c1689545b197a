"""YAML run configs whose keys map one-to-one onto constructor arguments.

A pretraining config has these sections (all optional)::

    imports: [my_package.my_method]   # plug-in modules, imported before any name is looked up
    method: grmc            # a name from grmc_plugin.list_methods()
    model:                  # keyword arguments of that method's class
      arch: resnet50
      batch_size: 64
    data:                   # fields of DataConfig
      path: /data/nyu_data.zip
    trainer:                # fields of TrainerConfig
      max_epochs: 200
    probe:                  # fields of ProbeConfig (the online depth probe)

Unknown keys are errors that list the valid ones, so a typo never silently
falls back to a default.
"""

from __future__ import annotations

import dataclasses
import inspect
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Mapping, Sequence

import yaml

from grmc_plugin.checks import MAX_SEED, check_size, check_timm_arch
from grmc_plugin.declared import Bound, check_values, declarations
from grmc_plugin.depth import DepthModel
from grmc_plugin.errors import ConfigError
from grmc_plugin.methods.base import method_arguments
from grmc_plugin.registry import get_method, import_plugins, list_methods

__all__ = ["DataConfig", "TrainerConfig", "ProbeConfig", "PretrainConfig", "load_yaml", "parse_override",
           "bundled_configs", "resolve_config_path"]


@dataclass
class DataConfig:
    """Where the unlabeled images come from.

    path: an image folder (recursive), an NYU Depth v2 file, or ``None`` for
        the embedded synthetic scenes.
    """

    path: str | None = None
    on_bad_image: Literal["skip", "error"] = "skip"
    num_workers: Annotated[int, Bound(ge=0)] = 2
    synthetic_images: Annotated[int, Bound(ge=1)] = 2000

    def validate(self) -> None:
        check_declared(self, "data")


#: trainer.logger names -> (Lightning logger class, the package it needs beyond ours)
LOGGERS = {"csv": ("CSVLogger", None), "tensorboard": ("TensorBoardLogger", "tensorboard"),
           "wandb": ("WandbLogger", "wandb"), "mlflow": ("MLFlowLogger", "mlflow"), "none": (None, None)}


@dataclass
class TrainerConfig:
    """Arguments of the Lightning run (see :func:`grmc_plugin.training.pretrain`)."""

    run_dir: str = "runs/grmc"
    max_epochs: Annotated[int, Bound(ge=1)] = 200
    max_steps: int = -1  # -1: no limit (checked in validate)
    # Lightning's: train at least this many steps, even past max_epochs (a few labels make short epochs)
    min_steps: Annotated[int | None, Bound(ge=1)] = None
    device: Literal["auto", "cpu", "cuda", "gpu"] = "auto"
    devices: Annotated[int, Bound(ge=1)] = 1  # per node
    num_nodes: Annotated[int, Bound(ge=1)] = 1
    # auto: DDP when devices x num_nodes > 1; ddp; fsdp (fine-tuning only, see build_trainer)
    strategy: Literal["auto", "ddp", "fsdp"] = "auto"
    precision: Literal["32-true", "32", 32, "16-mixed", "bf16-mixed", "bf16-true", "16-true", "64-true"] = "32-true"
    # numpy's seed range, which Lightning's seed_everything enforces with a traceback
    seed: Annotated[int, Bound(ge=0, le=MAX_SEED)] = 0
    checkpoint_every_n_steps: Annotated[int, Bound(ge=1)] = 500
    log_every_n_steps: Annotated[int, Bound(ge=1)] = 10
    progress_bar: bool = True
    deterministic: bool = False
    # fine-tuning: validate every N steps (needs data.val_data)
    val_every_n_steps: Annotated[int | None, Bound(ge=1)] = None
    # Lightning loggers: csv (what the report reads), tensorboard, wandb, mlflow, or none; a name or a list
    logger: str | list[str] = "csv"

    @property
    def world_size(self) -> int:
        """Processes in all: ``devices`` on each of ``num_nodes`` machines."""
        return self.devices * self.num_nodes

    def validate(self) -> None:
        check_declared(self, "trainer")
        names = [self.logger] if isinstance(self.logger, str) else self.logger
        if not isinstance(names, list) or not names or any(n not in LOGGERS for n in names) or \
                ("none" in names and len(names) > 1):
            raise ConfigError(f"trainer.logger must be one of {', '.join(LOGGERS)} or a list of them, got {self.logger!r}")
        if self.max_steps < 1 and self.max_steps != -1:
            raise ConfigError(f"trainer.max_steps must be a positive integer or -1 (no limit), got {self.max_steps!r}")


@dataclass
class ProbeConfig:
    """The online depth probe (:class:`grmc_plugin.probe.DepthProbe`) of a pretraining run.

    data: ``None`` (no probe), ``"synthetic"`` (held-out synthetic validation
        scenes, never the demo's training or test scenes) or any labeled
        dataset the project reads (an NYU Depth v2 file, a Make3D folder).
    split: the split of ``data`` to read: ``train`` (default), so that a
        setting chosen on the probe is never chosen on the test images;
        ``test`` probes ``nyu_test.zip`` or a test split anyway.
    every_n_steps, num_train, num_val, input_size: see ``DepthProbe``
        (``input_size`` ``None``: the method's training crop).
    depth_scale, invalid_value: how an ``rgb/`` + ``depth/`` folder stores
        depth, as in ``grmc finetune``'s ``data`` section.
    """

    data: str | None = None
    split: Literal["train", "test"] = "train"
    every_n_steps: Annotated[int, Bound(ge=1)] = 50
    num_train: Annotated[int, Bound(ge=4)] = 64
    num_val: Annotated[int, Bound(ge=1)] = 32
    input_size: list[int] | None = None
    depth_scale: Annotated[float, Bound(gt=0)] = 1000.0
    invalid_value: Annotated[float, Bound(ge=0)] = 0.0

    def validate(self) -> None:
        check_declared(self, "probe")
        if self.input_size is not None:
            _size_hw("probe.input_size", self.input_size)

    def depth_options(self) -> dict[str, float]:
        """See :meth:`FinetuneDataConfig.depth_options`."""
        return _depth_options(self)


def check_declared(obj: Any, section: str) -> None:
    """Every field of a config dataclass against its declaration (:mod:`grmc_plugin.declared`)."""
    check_values({f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}, declarations(type(obj)), section)


def _size_hw(name: str, value: Any) -> None:
    check_size(value, name, minimum=16)


def _build_dataclass(cls: type, values: Mapping[str, Any] | None, section: str, source: str) -> Any:
    values = dict(values or {})
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {unknown} in '{section}'; valid keys: {', '.join(names)}")
    check_values(values, declarations(cls), section, source)
    obj = cls(**values)
    obj.validate()
    return obj


def bundled_configs() -> list[str]:
    """Names of the configs shipped inside the package (``--config NAME``).

        >>> "grmc_resnet50_nyu" in bundled_configs()
        True
    """
    return sorted(p.name[: -len(".yaml")] for p in _CONFIG_DIR.glob("*.yaml"))


_CONFIG_DIR = Path(__file__).resolve().parent / "configs"


def resolve_config_path(name_or_path: str | Path) -> Path:
    """A config file path, or the bundled config of that name (``grmc_resnet50_nyu``).

    A file that exists wins over a bundled name, so a user's own
    ``grmc_resnet50_nyu.yaml`` in the working directory is never shadowed.
    """
    path = Path(name_or_path)
    if path.is_file():
        return path
    bundled = _CONFIG_DIR / f"{path.name[:-5] if path.name.endswith('.yaml') else path.name}.yaml"
    if path.parent == Path(".") and bundled.is_file():
        return bundled
    raise ConfigError(f"{path}: config file not found (bundled configs: {', '.join(bundled_configs())})")


def load_yaml(path: str | Path) -> dict[str, Any]:
    """A YAML mapping from a file path or a bundled config name."""
    path = resolve_config_path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def parse_override(text: str) -> tuple[str, str, Any]:
    """``"model.lr=0.03"`` -> ``("model", "lr", 0.03)`` (the value is parsed as YAML)."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"override {text!r} must look like section.key=value (e.g. model.lr=0.03)")
    lhs, rhs = text.split("=", 1)
    section, key = lhs.split(".", 1)
    try:
        value = yaml.safe_load(rhs)
    except yaml.YAMLError:
        value = rhs
    return section.strip(), key.strip(), value


def read_imports(raw: Mapping[str, Any], source: str) -> list[str]:
    """Import a config's ``imports:`` modules; returns them (``grmc`` adds its ``--import`` ones first).

    They are imported before any method, head, loss or data-format name is
    looked up (their decorators register those names) and written back into
    ``config.yaml``, so a run directory names the code it needs.
    """

    value = raw.get("imports") or []
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) and v.strip() for v in value):
        raise ConfigError(f"{source}: imports must be a list of module names (e.g. [my_package.my_method]), "
                          f"got {value!r}")
    modules = list(dict.fromkeys(v.strip() for v in value))
    for name in modules:
        try:
            import_plugins([name])
        except ConfigError as err:
            raise ConfigError(f"{source}: imports: {name}: {str(err).split(': ', 1)[1]}") from None
    return modules


def _top_level(raw: Mapping[str, Any], sections: Sequence[str], source: str) -> list[str]:
    """Check the top-level keys, then import the config's ``imports:`` (before any name is looked up)."""
    unknown = sorted(set(raw) - set(sections))
    if unknown:
        raise ConfigError(f"{source}: unknown top-level key(s) {unknown}; valid keys: {', '.join(sections)}")
    return read_imports(raw, source)


@dataclass
class PretrainConfig:
    method: str = "grmc"
    model: dict[str, Any] = field(default_factory=dict)
    data: DataConfig = field(default_factory=DataConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    imports: list[str] = field(default_factory=list)

    SECTIONS = ("imports", "method", "model", "data", "trainer", "probe")

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any], source: str = "config") -> "PretrainConfig":
        imports = _top_level(raw, cls.SECTIONS, source)

        method = raw.get("method", "grmc")
        try:
            method_cls = get_method(method)
        except KeyError:
            raise ConfigError(f"{source}: unknown method {method!r}; registered: {', '.join(list_methods())}") from None
        model = dict(raw.get("model") or {})
        valid = method_arguments(method_cls)
        bad = sorted(set(model) - set(valid))
        if bad:
            raise ConfigError(
                f"{source}: unknown key(s) {bad} in 'model' for method {method!r}; valid keys: {', '.join(sorted(valid))}"
            )
        check_values(model, declarations(method_cls), "model", source)
        if model.get("arch") is not None:
            try:
                check_timm_arch("model.arch", model["arch"])
            except ConfigError as err:
                raise ConfigError(f"{source}: {err}") from None
        trainer = _build_dataclass(TrainerConfig, raw.get("trainer"), "trainer", source)
        if trainer.strategy == "fsdp":
            # The key encoder follows the query encoder parameter by parameter and the queue is
            # gathered from every rank: both are built and tested with whole weights on each rank.
            raise ConfigError(f"{source}: trainer.strategy fsdp applies to fine-tuning only; pretraining runs on ddp "
                              "(the encoders here fit one device, the momentum copy included)")
        return cls(
            method=method,
            model=model,
            data=_build_dataclass(DataConfig, raw.get("data"), "data", source),
            trainer=trainer,
            probe=_build_dataclass(ProbeConfig, raw.get("probe"), "probe", source),
            imports=imports,
        )

    @classmethod
    def from_yaml(cls, path: str | Path, overrides: list[str] | None = None) -> "PretrainConfig":
        raw = load_yaml(path)
        return cls.from_dict(apply_overrides(raw, overrides or []), source=str(path))

    def to_dict(self) -> dict[str, Any]:
        """The full config: every key, the method's own constructor defaults included.

        This is what ``config.yaml`` in a run directory and ``--print-config``
        hold, so a run directory describes its run completely and can be fed
        back with ``--config``.
        """

        return {
            "imports": list(self.imports),
            "method": self.method,
            "model": _with_defaults(method_arguments(get_method(self.method)), self.model),
            "data": dataclasses.asdict(self.data),
            "trainer": dataclasses.asdict(self.trainer),
            "probe": dataclasses.asdict(self.probe),
        }


def _with_defaults(defaults: Mapping[str, Any], given: Mapping[str, Any]) -> dict[str, Any]:
    """Constructor defaults overlaid with the given values, as plain YAML types (tuples become lists)."""
    out = {k: v for k, v in defaults.items() if v is not inspect.Parameter.empty}
    out.update(given)
    return {k: _plain(v) for k, v in out.items()}


def _plain(value: Any) -> Any:
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    return value


def apply_overrides(raw: Mapping[str, Any], overrides: list[str]) -> dict[str, Any]:
    out = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in raw.items()}
    for text in overrides:
        section, key, value = parse_override(text)
        if section == "method":
            raise ConfigError("set the method with method=NAME in the YAML or --method, not as an override")
        out.setdefault(section, {})
        if not isinstance(out[section], dict):
            raise ConfigError(f"override {text!r}: section {section!r} is not a mapping")
        out[section][key] = value
    return out


@dataclass
class FinetuneDataConfig:
    """Labeled data of a fine-tuning run.

    path: an NYU Depth v2 file (``nyu_data.zip``, ``nyu_depth_v2_labeled.mat``)
        or ``None`` for the embedded synthetic scenes (``synthetic_images`` of
        ``synthetic_size``).
    label_fraction / num_labels: a seeded, nested subset of the training set
        (at most one of them; ``None`` for all labels).
    input_size: resize every sample to [H, W]; ``None`` keeps the native size.
    val_data: a labeled set to validate on while training (``"synthetic"``:
        the synthetic validation scenes; or a depth file / folder, read at
        ``val_split``: ``train`` by default, so settings are not chosen on the
        test split), ``val_images`` samples spread over it, every
        ``trainer.val_every_n_steps`` steps; ``None``: no validation. On the
        training file's own train split the labeled subset is left out.
    depth_scale / invalid_value: how an ``rgb/`` + ``depth/`` folder stores
        depth (16-bit PNG value / ``depth_scale`` = metres; 1000 = mm, 256 KITTI,
        5000 TUM; pixels equal to ``invalid_value`` are missing). Other formats
        carry their own units, so non-default values are an error for them.
    """

    path: str | None = None
    label_fraction: float | None = None  # in (0, 1], checked in validate (with a hint for a percentage)
    num_labels: Annotated[int | None, Bound(ge=1)] = None
    subset_seed: Annotated[int, Bound(ge=0)] = 0
    input_size: list[int] | None = None
    batch_size: Annotated[int, Bound(ge=1)] = 4
    num_workers: Annotated[int, Bound(ge=0)] = 2
    hflip_p: Annotated[float, Bound(ge=0, le=1)] = 0.5
    channel_swap_p: Annotated[float, Bound(ge=0, le=1)] = 0.5
    synthetic_images: Annotated[int, Bound(ge=1)] = 1000
    synthetic_size: list[int] = field(default_factory=lambda: [96, 128])
    val_data: str | None = None
    val_split: Literal["train", "test"] = "train"
    val_images: Annotated[int, Bound(ge=1)] = 64
    depth_scale: Annotated[float, Bound(gt=0)] = 1000.0  # stored value / depth_scale = metres
    invalid_value: Annotated[float, Bound(ge=0)] = 0.0

    def validate(self) -> None:
        check_declared(self, "data")
        if self.label_fraction is not None and self.num_labels is not None:
            raise ConfigError("give either data.label_fraction or data.num_labels, not both")
        if self.label_fraction is not None:
            f = self.label_fraction
            if isinstance(f, bool) or not isinstance(f, (int, float)) or not 0 < f <= 1:
                hint = f" ({f} % is {f / 100:g})" if isinstance(f, (int, float)) and 1 < f <= 100 else ""
                raise ConfigError(f"data.label_fraction must be in (0, 1], got {f!r}{hint}")
        for name in ("input_size", "synthetic_size"):
            value = getattr(self, name)
            if value is None and name == "input_size":
                continue
            _size_hw(f"data.{name}", value)

    def depth_options(self) -> dict[str, float]:
        """The depth-encoding options that differ from the defaults (only an ``rgb/`` + ``depth/`` folder takes them)."""
        return _depth_options(self)


def _depth_options(cfg: Any) -> dict[str, float]:
    defaults = type(cfg)()
    return {k: float(getattr(cfg, k)) for k in ("depth_scale", "invalid_value") if getattr(cfg, k) != getattr(defaults, k)}


FINETUNE_TRAINER_DEFAULTS = {"run_dir": "runs/finetune", "max_epochs": 20}


@dataclass
class FinetuneConfig:
    """``grmc finetune`` config: ``model`` maps onto ``DepthModel(**model)``."""

    model: dict[str, Any] = field(default_factory=dict)
    data: FinetuneDataConfig = field(default_factory=FinetuneDataConfig)
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(**FINETUNE_TRAINER_DEFAULTS))
    imports: list[str] = field(default_factory=list)

    SECTIONS = ("imports", "model", "data", "trainer")

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any], source: str = "config") -> "FinetuneConfig":
        imports = _top_level(raw, cls.SECTIONS, source)

        model = dict(raw.get("model") or {})
        valid = [n for n in inspect.signature(DepthModel.__init__).parameters if n != "self"]
        bad = sorted(set(model) - set(valid))
        if bad:
            raise ConfigError(f"{source}: unknown key(s) {bad} in 'model'; valid keys: {', '.join(valid)}")
        check_values(model, declarations(DepthModel), "model", source)
        trainer = dict(FINETUNE_TRAINER_DEFAULTS)
        trainer.update(raw.get("trainer") or {})
        return cls(
            model=model,
            data=_build_dataclass(FinetuneDataConfig, raw.get("data"), "data", source),
            trainer=_build_dataclass(TrainerConfig, trainer, "trainer", source),
            imports=imports,
        )

    def to_dict(self) -> dict[str, Any]:
        """The full config, ``DepthModel``'s own defaults included (see :meth:`PretrainConfig.to_dict`)."""

        defaults = {n: p.default for n, p in inspect.signature(DepthModel.__init__).parameters.items() if n != "self"}
        return {"imports": list(self.imports), "model": _with_defaults(defaults, self.model),
                "data": dataclasses.asdict(self.data), "trainer": dataclasses.asdict(self.trainer)}
