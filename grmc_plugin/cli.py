"""The ``grmc`` command line.

    grmc pretrain --data DIR --arch resnet50 --max-steps 1000
    grmc pretrain --config grmc_resnet50_nyu --resume auto   # a bundled config (or any YAML path)
    grmc export --checkpoint runs/grmc/checkpoints/last.ckpt --out encoder.safetensors
    grmc finetune --encoder runs/grmc/encoder.safetensors --head densedepth --data nyu_data.zip --label-fraction 0.01
    grmc evaluate --model runs/finetune/checkpoints/last.ckpt --data nyu_test.zip
    grmc predict --model runs/finetune/checkpoints/last.ckpt photo.jpg
    grmc demo                  # the main job: pretrain, fine-tune, evaluate, report (synthetic data, CPU)
    grmc benchmark --quick     # the paper's three tables (NYU / Make3D when given)
    grmc methods 'moco*'
    grmc --import my_package.my_method pretrain --method my_method   # third-party methods and heads
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import yaml

from grmc_plugin._version import __version__
from grmc_plugin.cli_format import HelpFormatter, examples, show_defaults
from grmc_plugin.config import (
    DataConfig,
    FinetuneConfig,
    FinetuneDataConfig,
    PretrainConfig,
    TrainerConfig,
    apply_overrides,
    load_yaml,
)
from grmc_plugin.declared import choices
from grmc_plugin.errors import ConfigError, GrmcError
from grmc_plugin.experiments.commands import (
    add_benchmark_parser,
    add_demo_parser,
    benchmark_settings_from_args,
    demo_settings_from_args,
)
from grmc_plugin.export import export_checkpoint, read_export_metadata
from grmc_plugin.finetuning import check_flag_paths, evaluate_checkpoint, finetune, write_metrics
from grmc_plugin.inference import predict_images
from grmc_plugin.metrics import MAKE3D_TABLE_ROW, PAPER_TABLE_ROW, format_table_row, scoring_note
from grmc_plugin.registry import get_method, import_plugins, list_methods
from grmc_plugin.training import pretrain

__all__ = ["main", "build_parser", "add_benchmark_parser", "add_demo_parser", "benchmark_settings_from_args",
           "demo_settings_from_args", "benchmark_main", "demo_main"]


def _add_pretrain(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "pretrain", formatter_class=HelpFormatter,
        help="pretrain an encoder (grmc by default) on unlabeled images",
        description="Pretrain a timm encoder with a registered method and export its query encoder (the defaults "
        "shown are grmc's). Precedence: defaults < --config YAML < explicit flags < --set overrides.",
        epilog=examples("grmc pretrain --data ~/images --arch resnet18 --max-steps 2000",
                        "grmc pretrain --config grmc_resnet50_nyu --data nyu_data.zip --devices 4",
                        "grmc pretrain --method moco --data ~/images --set model.queue_size=4096 --print-config"),
    )
    p.add_argument("--config", help="YAML config file, or the name of a bundled one (grmc_resnet50_nyu, "
                   "grmc_densenet161_nyu, ...); sections: imports, method, model, data, trainer, probe")
    p.add_argument("--method", help="registered method name (see `grmc methods`)")
    p.add_argument("--data", help="image folder (recursive), NYU Depth v2 file, or an rgb/ + depth/ folder (its RGB "
                   "images); default: embedded synthetic scenes")
    p.add_argument("--arch", help="timm model name, e.g. resnet50, densenet161")
    p.add_argument("--input-size", nargs=2, type=int, metavar=("H", "W"), help="training crop size")
    p.add_argument("--batch-size", type=int, help="images per device and step (global batch = this x --devices x --num-nodes)")
    p.add_argument("--queue-size", type=int, help="MoCo queue length K (MoCo-family methods)")
    p.add_argument("--lr", type=float, help="SGD learning rate (keep it in proportion to the global batch)")
    p.add_argument("--on-bad-image", choices=choices(DataConfig, "on_bad_image"),
                   help="an unreadable image: skip it (listed in RUN_DIR/skipped_images.tsv) or stop with its name")
    _add_trainer_flags(p, pretraining=True)
    show_defaults(p, flag_defaults(PretrainConfig().to_dict(), PRETRAIN_FLAGS))
    p.set_defaults(func=cmd_pretrain)


def _config_sections(args: argparse.Namespace) -> dict[str, Any]:
    """The --config YAML (or nothing) with mutable model / data / trainer sections for the flags to fill."""

    raw: dict[str, Any] = load_yaml(args.config) if args.config else {}
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
    for section in ("model", "data", "trainer"):
        raw[section] = dict(raw.get(section) or {})
    if _CLI_IMPORTS:  # recorded in config.yaml with the config's own imports: the run needs them
        own = raw.get("imports") or []
        raw["imports"] = list(dict.fromkeys([*(own if isinstance(own, list) else [own]), *_CLI_IMPORTS]))
    return raw


#: the trainer flags both commands share -> trainer.KEY
_TRAINER_FLAGS = {flag: ("trainer", flag) for flag in ("max_epochs", "max_steps", "device", "devices", "num_nodes",
                                                         "strategy", "precision", "seed", "run_dir")}

#: ``grmc pretrain``'s flags -> (section, key) of the config they set: applies them and shows their defaults
PRETRAIN_FLAGS: dict[str, tuple[str | None, str]] = {
    "method": (None, "method"), "arch": ("model", "arch"), "input_size": ("model", "input_size"),
    "batch_size": ("model", "batch_size"), "queue_size": ("model", "queue_size"), "lr": ("model", "lr"),
    "data": ("data", "path"), "num_workers": ("data", "num_workers"), "on_bad_image": ("data", "on_bad_image"),
    **_TRAINER_FLAGS,
}

#: ``grmc finetune``'s flags -> (section, key), as :data:`PRETRAIN_FLAGS`
FINETUNE_FLAGS: dict[str, tuple[str | None, str]] = {
    **{flag: ("model", flag) for flag in ("encoder", "arch", "head", "lr")},
    **{flag: ("data", flag) for flag in ("label_fraction", "num_labels", "subset_seed", "batch_size", "num_workers",
                                         "depth_scale", "invalid_value", "input_size")},
    "data": ("data", "path"), **_TRAINER_FLAGS,
}


def _apply_flags(args: argparse.Namespace, raw: dict[str, Any], table: Mapping[str, tuple[str | None, str]]) -> None:
    """Write every flag the user gave into its section of ``raw`` (flags left out are ``None``)."""
    for flag, (section, key) in table.items():
        value = getattr(args, flag, None)
        if value is not None:
            target = raw if section is None else raw[section]
            target[key] = list(value) if isinstance(value, tuple) else value
    if getattr(args, "no_progress", False):
        raw["trainer"]["progress_bar"] = False


def flag_defaults(config: Mapping[str, Any], table: Mapping[str, tuple[str | None, str]]) -> dict[str, Any]:
    """Each flag's default, read off a full config (``to_dict()`` of the default config)."""
    out = {}
    for flag, (section, key) in table.items():
        where = config if section is None else config.get(section, {})
        if key in where:
            out[flag] = where[key]
    return out


def resolve_pretrain_config(args: argparse.Namespace):
    raw = _config_sections(args)
    _apply_flags(args, raw, PRETRAIN_FLAGS)
    raw = apply_overrides(raw, args.set)
    if args.global_batch_size is not None:
        raw["model"]["batch_size"] = _per_device_batch(args, raw)
    return PretrainConfig.from_dict(raw, source=args.config or "command line")


def _per_device_batch(args: argparse.Namespace, raw: dict[str, Any]) -> int:
    """``--global-batch-size`` over the processes (DDP runs one process and one batch per device of each node)."""
    total, trainer = args.global_batch_size, raw.get("trainer", {})
    if args.batch_size is not None:
        raise ConfigError("give --batch-size (per device) or --global-batch-size (all devices), not both")
    counts = {key: trainer.get(key, 1) for key in ("devices", "num_nodes")}
    for key, n in counts.items():
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"trainer.{key} must be a positive integer, got {n!r}")
    world = counts["devices"] * counts["num_nodes"]
    if total < 1 or total % world:
        raise ConfigError(f"--global-batch-size {total} must be a positive multiple of --devices x --num-nodes ({world})")
    return total // world


def _printed(cfg: Any, args: argparse.Namespace) -> bool:
    """``--print-config``: the resolved config, every default included, instead of a run."""
    if args.print_config:
        print(yaml.safe_dump(cfg.to_dict(), sort_keys=False), end="")
    return bool(args.print_config)


def cmd_pretrain(args: argparse.Namespace) -> int:
    cfg = resolve_pretrain_config(args)
    if _printed(cfg, args):
        return 0

    result = pretrain(cfg, resume=args.resume)
    if "encoder" in result:
        print(f"exported encoder: {result['encoder']} (timm local-dir: {result['encoder_dir']})")
        if "last_checkpoint" in result:
            print(f"last checkpoint:  {result['last_checkpoint']}")
        if result.get("skipped_images"):
            print(f"skipped {len(result['skipped_images'])} unreadable image(s), listed with the reason in "
                  f"{result['run_dir']}/skipped_images.tsv")
    return 0


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export the query encoder of a pretraining checkpoint", formatter_class=HelpFormatter,
                       description="Write the query encoder of a pretraining checkpoint as a file timm loads "
                       "(timm.create_model(arch, pretrained=True, pretrained_cfg_overlay=dict(file=OUT))).",
                       epilog=examples("grmc export --checkpoint runs/grmc/checkpoints/last.ckpt --out encoder.safetensors",
                                       "grmc export --checkpoint runs/grmc/checkpoints/last.ckpt --out encoder_dir/"))
    p.add_argument("--checkpoint", required=True, help="Lightning checkpoint (e.g. RUN/checkpoints/last.ckpt)")
    p.add_argument("--out", required=True, help="NAME.safetensors (file + .json) or a directory (timm local-dir)")
    p.set_defaults(func=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    out = export_checkpoint(args.checkpoint, args.out)
    meta = read_export_metadata(out)
    print(f"exported {meta.get('method', '?')} / {meta.get('architecture', '?')} encoder to {out}")
    return 0


def _add_finetune(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "finetune", formatter_class=HelpFormatter,
        help="fine-tune a depth network (DenseDepth or FCRN head) from an encoder initialization",
        description="Fine-tune a depth network whose encoder starts from an export, a pretraining checkpoint, "
        "random init or local ImageNet weights, on a labeled subset. "
        "Precedence: defaults < --config YAML < explicit flags < --set overrides.",
        epilog=examples("grmc finetune --encoder runs/grmc/encoder.safetensors --data nyu_data.zip --label-fraction 0.01",
                        "grmc finetune --encoder random --arch resnet18 --data my_rgbd/ --num-labels 200 --depth-scale 5000",
                        "grmc finetune --config densedepth_nyu_paper --encoder runs/grmc/encoder.safetensors --data nyu_data.zip"),
    )
    p.add_argument("--config", help="YAML config file, or the name of a bundled one; sections: imports, model, data, trainer")
    p.add_argument("--encoder", help="random | imagenet:FILE | exported encoder file or directory | "
                   "pretraining checkpoint (RUN/checkpoints/last.ckpt)")
    p.add_argument("--arch", help="timm encoder for random / imagenet: (an export carries its own)")
    p.add_argument("--head", help="depth head: densedepth | fcrn (or a registered head)")
    p.add_argument("--data", help="NYU Depth v2 file (nyu_data.zip, nyu_depth_v2_labeled.mat), a Make3D folder, or "
                   "your own rgb/ + depth/ folder (files paired by stem); default: synthetic")
    _add_depth_encoding_flags(p)
    fraction = p.add_mutually_exclusive_group()
    fraction.add_argument("--label-fraction", type=float, help="use this fraction (0, 1] of the labeled training set")
    fraction.add_argument("--num-labels", type=int, help="use this many labeled training samples")
    p.add_argument("--subset-seed", type=int, help="seed of the (nested) labeled subset")
    p.add_argument("--input-size", nargs=2, type=int, metavar=("H", "W"), help="resize samples (default: native)")
    p.add_argument("--batch-size", type=int, help="labeled samples per device and step")
    p.add_argument("--lr", type=float, help="Adam learning rate of the whole network")
    _add_trainer_flags(p)
    show_defaults(p, flag_defaults(FinetuneConfig().to_dict(), FINETUNE_FLAGS))
    p.set_defaults(func=cmd_finetune)


def _add_depth_encoding_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--depth-scale", type=float, metavar="S",
                   help="rgb/ + depth/ folder: 16-bit PNG value / S = metres (1000 = millimetres; "
                        "256 KITTI; 5000 TUM)")
    p.add_argument("--invalid-value", type=float, metavar="V",
                   help="rgb/ + depth/ folder: the stored depth value of missing pixels")


def _add_trainer_flags(p: argparse.ArgumentParser, pretraining: bool = False) -> None:
    p.add_argument("--epochs", type=int, dest="max_epochs", help="maximum epochs")
    p.add_argument("--max-steps", type=int, help="stop after this many optimizer steps (-1: no limit)")
    p.add_argument("--device", choices=choices(TrainerConfig, "device"), help="where to train")
    p.add_argument("--devices", type=int, help="devices (processes) per node; >1 uses Lightning DDP")
    p.add_argument("--num-nodes", type=int, help="machines; launch with torchrun or srun (see docs/scale.md)")
    p.add_argument("--strategy", choices=choices(TrainerConfig, "strategy"), help="Lightning strategy (auto: ddp when "
                   "devices x num-nodes > 1); " + ("fsdp is for fine-tuning" if pretraining else
                                                   "fsdp shards weights and optimizer state over the processes"))
    p.add_argument("--global-batch-size", type=int, metavar="N",
                   help="images per step over all devices of all nodes; sets --batch-size to N / (--devices x "
                        "--num-nodes) (keep the lr in proportion" + (": the paper's 0.015 is for 64)" if pretraining
                                                                     else ")"))
    p.add_argument("--precision", help="Lightning precision: 32-true, 16-mixed, bf16-mixed")
    p.add_argument("--num-workers", type=int, help="DataLoader worker processes")
    p.add_argument("--seed", type=int, help="seed of every random draw (weights, augmentations, order)")
    p.add_argument("--run-dir", help="where checkpoints, logs" + (" and the exported encoder go" if pretraining else
                                                                   " and results go"))
    p.add_argument("--resume", nargs="?", const="auto", help="resume from PATH, or from RUN_DIR/checkpoints/last.ckpt")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override any config key")
    p.add_argument("--no-progress", action="store_true", help="disable the progress bar")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")


def resolve_finetune_config(args: argparse.Namespace):
    raw = _config_sections(args)
    _apply_flags(args, raw, FINETUNE_FLAGS)
    raw = apply_overrides(raw, args.set)
    if args.global_batch_size is not None:
        raw["data"]["batch_size"] = _per_device_batch(args, raw)
    return FinetuneConfig.from_dict(raw, source=args.config or "command line")


def cmd_finetune(args: argparse.Namespace) -> int:
    cfg = resolve_finetune_config(args)
    if _printed(cfg, args):
        return 0

    result = finetune(cfg, resume=args.resume)
    print(f"fine-tuned {result['arch']} on {result['num_labeled']} of {result['num_train_available']} labeled samples")
    print(f"checkpoint: {result['checkpoint']}")
    return 0


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="evaluate a fine-tuned depth checkpoint (prints the paper's table row)",
                       formatter_class=HelpFormatter,
                       description="Score a fine-tuned depth checkpoint with the standard metrics (delta < 1.25^k, "
                       "rel, rms, log10) on a test set and write metrics.json, metrics.csv and per_image.csv.",
                       epilog=examples("grmc evaluate --model runs/finetune/checkpoints/last.ckpt --data nyu_test.zip",
                                       "grmc evaluate --model runs/finetune/checkpoints/last.ckpt --data make3d/",
                                       "grmc evaluate --model runs/finetune/checkpoints/last.ckpt --data my_rgbd/ "
                                       "--crop center --depth-scale 5000"))
    p.add_argument("--model", required=True, help="checkpoint written by grmc finetune (RUN/checkpoints/last.ckpt)")
    p.add_argument("--data", help="nyu_test.zip, nyu_data.zip, nyu_depth_v2_labeled.mat, a Make3D folder or an rgb/ + "
                   "depth/ folder (its test split); default: synthetic")
    _add_depth_encoding_flags(p)
    p.add_argument("--protocol", choices=["auto", "nyu", "make3d"], default="auto",
                   help="scoring protocol (depth range, crop, table row); auto: make3d for a Make3D folder, else nyu")
    p.add_argument("--max-depth", type=float, metavar="M",
                   help="score ground truth below M metres and clip predictions to M (default: the protocol's, "
                        "10 m NYU-style, 70 m Make3D)")
    p.add_argument("--no-flip", action="store_true", help="disable flip test-time augmentation")
    p.add_argument("--crop", choices=["densedepth", "eigen", "file", "center", "none"], default="densedepth",
                   help="NYU evaluation crop: densedepth [20:460, 24:616] (DenseDepth, the authors' code), "
                        "eigen [45:471, 41:601] (BTS / AdaBins), file (the crop stored in nyu_test.zip), center (the "
                        "central 90 %% of rows and columns, for your own data), none")
    p.add_argument("--no-eigen-crop", action="store_true", help="score the whole NYU image (same as --crop none)")
    p.add_argument("--clip-min", type=float, metavar="M",
                   help="clip predictions to [M, max depth] before scoring (default: the min depth, 1e-3 m; "
                        "the authors' code: 0.1)")
    p.add_argument("--pooled", action="store_true", help="pool pixels over all images (DenseDepth's convention)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto", help="where to run the network")
    p.add_argument("--limit", type=int, help="evaluate only the first N test images")
    p.add_argument("--out", help="directory for metrics.json / metrics.csv / per_image.csv (default: next to the model)")
    p.add_argument("--no-progress", action="store_true", help="disable the progress bar")
    show_defaults(p, {k: v for k, v in dataclasses.asdict(FinetuneDataConfig()).items()
                      if k in ("depth_scale", "invalid_value")})
    p.set_defaults(func=cmd_evaluate)


def cmd_evaluate(args: argparse.Namespace) -> int:
    check_flag_paths(args.model, args.out, args.data)
    result = evaluate_checkpoint(
        args.model, args.data, protocol=args.protocol, flip_tta=not args.no_flip, eigen_crop=not args.no_eigen_crop,
        crop=args.crop, clip_min=args.clip_min, mode="pooled" if args.pooled else "per_image", device=args.device,
        progress=not args.no_progress, limit=args.limit, max_depth=args.max_depth, depth_scale=args.depth_scale,
        invalid_value=args.invalid_value,
    )
    columns = MAKE3D_TABLE_ROW if result["protocol"] == "make3d" else PAPER_TABLE_ROW
    print(" | ".join(f"{c:>5s}" for c in columns))
    print(format_table_row(result, columns))
    print(scoring_note(result))
    out = Path(args.out) if args.out else Path(args.model).resolve().parent.parent / f"eval_{result['protocol']}"
    paths = write_metrics(result, out)
    print(f"{result['num_scored']} of {result['num_images']} images scored; metrics written to {paths['json']} and {paths['csv']}")
    return 0


def _add_predict(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("predict", help="predict depth maps for images (16-bit PNG, mm by default, + colourized PNG)",
                       formatter_class=HelpFormatter,
                       description="Predict a depth map for each image with a fine-tuned checkpoint: a 16-bit PNG "
                       "(value = metres x --depth-scale) and a colourized PNG beside it.",
                       epilog=examples("grmc predict --model runs/finetune/checkpoints/last.ckpt photo.jpg",
                                       "grmc predict --model runs/finetune/checkpoints/last.ckpt --out depth/ "
                                       "--depth-scale 5000 frames/0001.png frames/0002.png"))
    p.add_argument("--model", required=True, help="checkpoint written by grmc finetune")
    p.add_argument("images", nargs="+", help="image files")
    p.add_argument("--out", default="predictions", help="output directory")
    p.add_argument("--no-flip", action="store_true", help="disable flip test-time augmentation")
    p.add_argument("--depth-scale", type=float, default=1000.0, metavar="S",
                   help="write PNG value = metres x S (1000 = millimetres; use your data's scale, e.g. "
                        "256 KITTI, 5000 TUM, so predictions read back like your depth/ folder)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto", help="where to run the network")
    p.set_defaults(func=cmd_predict)


def cmd_predict(args: argparse.Namespace) -> int:
    check_flag_paths(args.model, args.out)
    for row in predict_images(args.model, args.images, args.out, flip_tta=not args.no_flip, device=args.device,
                              depth_scale=args.depth_scale):
        clipped = row["clipped_fraction"]
        note = f"; {100 * clipped:.1f} % of pixels clipped to the model's {row['range_m'][0]:g}-{row['range_m'][1]:g} m" \
            if clipped else ""
        print(f"{row['image']}: {row['depth_png_mm']} ({row['min_m']:.2f}-{row['max_m']:.2f} m{note}), {row['color_png']}")
    return 0


def _add_methods(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("methods", help="list registered pretraining methods", formatter_class=HelpFormatter,
                       description="List the registered pretraining methods with the first line of their docstring.",
                       epilog=examples("grmc methods", "grmc methods 'moco*' --json",
                                       "grmc methods --import my_package.my_method"))
    p.add_argument("pattern", nargs="?", default="*", help="shell pattern, e.g. 'moco*' (default: all)")
    p.add_argument("--json", action="store_true", help="print the names as one JSON list")
    p.set_defaults(func=cmd_methods)


def cmd_methods(args: argparse.Namespace) -> int:
    names = list_methods(args.pattern)
    if args.json:
        print(json.dumps(names))
    else:
        for name in names:
            doc = (get_method(name).__doc__ or "").strip().splitlines()
            print(f"{name:12s} {doc[0] if doc else ''}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="grmc", formatter_class=HelpFormatter,
        description="Gradient-field momentum contrast (GRMC) for timm encoders: pretrain without depth labels, "
        "fine-tune a depth network with few labels, evaluate. `grmc COMMAND --help` shows each command's flags.",
        epilog=examples("grmc demo", "grmc pretrain --data ~/images --arch resnet18 --max-steps 2000",
                        "grmc finetune --encoder runs/grmc/encoder.safetensors --data nyu_data.zip --label-fraction 0.01"))
    parser.add_argument("--version", action="version", version=f"grmc_plugin {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_pretrain(sub)
    _add_export(sub)
    _add_finetune(sub)
    _add_evaluate(sub)
    _add_predict(sub)
    add_benchmark_parser(sub)
    add_demo_parser(sub)
    _add_methods(sub)
    for command in sub.choices.values():
        _add_import_option(command)
    return parser


_IMPORT_HELP = ("import MODULE first (repeatable), so that its @register_method / @register_head decorators run; "
                "the current directory is searched too")


def _add_import_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--import", dest="plugins", action="append", default=[], metavar="MODULE", help=_IMPORT_HELP)


_CLI_IMPORTS: list[str] = []  # this command's --import modules


def _import_plugins(argv: Sequence[str]) -> None:
    """Import every ``--import MODULE`` before parsing: the parsers and configs look names up."""

    modules: list[str] = _CLI_IMPORTS
    modules.clear()  # main() may run several commands in one process
    it = iter(argv)
    for arg in it:
        if arg == "--import":
            modules.append(next(it, ""))
        elif arg.startswith("--import="):
            modules.append(arg.split("=", 1)[1])
    if modules:
        if any(not m for m in modules):
            raise ConfigError("--import needs a module name")
        import_plugins(modules)


def run_command(args: argparse.Namespace, name: str, resume_hint: str = "resume with --resume") -> int:
    """Run a parsed subcommand: user errors become one line on stderr (exit 2), Ctrl-C exits 130."""
    try:
        return int(args.func(args) or 0)
    except GrmcError as exc:
        print(f"grmc {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"grmc {name}: interrupted; {resume_hint}", file=sys.stderr)
        return 130


def _plugins_imported(argv: Sequence[str], prog: str) -> bool:
    """Run ``--import`` before parsing; a module that fails is one line on stderr (then exit 2)."""
    try:
        _import_plugins(argv)
    except GrmcError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return False
    return True


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not _plugins_imported(argv, "grmc"):
        return 2
    parser = build_parser()
    _add_import_option(parser)
    args = parser.parse_args(argv)
    return run_command(args, args.command)


def _standalone(add: Callable[[argparse._SubParsersAction], argparse.ArgumentParser], name: str,
                argv: Sequence[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not _plugins_imported(argv, f"grmc {name}"):
        return 2
    # parse with the subcommand's own parser, so usage and errors read "grmc NAME", as under grmc
    command = add(argparse.ArgumentParser(prog="grmc").add_subparsers(dest="command"))
    _add_import_option(command)
    args = command.parse_args(argv)
    return run_command(args, name, resume_hint="run the same command again to resume")


def benchmark_main(argv: Sequence[str] | None = None) -> int:
    """``grmc benchmark`` as a standalone entry point (``examples/reproduce_paper.py``)."""
    return _standalone(add_benchmark_parser, "benchmark", argv)


def demo_main(argv: Sequence[str] | None = None) -> int:
    """``grmc demo`` as a standalone entry point (``examples/demo.py``)."""
    return _standalone(add_demo_parser, "demo", argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
