"""The ``grmc benchmark`` and ``grmc demo`` command lines: their arguments, the settings they map to, and what they print.

:mod:`grmc_plugin.cli` adds both subcommands to ``grmc`` and runs them as standalone entry points
(``examples/reproduce_paper.py``, ``examples/demo.py``); the work itself is
:func:`~grmc_plugin.experiments.run_benchmark` / :func:`~grmc_plugin.experiments.run_demo`.

Example::

    >>> import argparse
    >>> from grmc_plugin.experiments.commands import add_demo_parser, demo_settings_from_args
    >>> sub = argparse.ArgumentParser(prog="grmc").add_subparsers(dest="command")
    >>> args = add_demo_parser(sub).parse_args(["--labels", "100", "--validation"])
    >>> demo_settings_from_args(args).eval_split
    'validation'
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
from pathlib import Path
from typing import Any, Sequence

import yaml

from grmc_plugin.cli_format import HelpFormatter, examples, show_defaults
from grmc_plugin.declared import choices
from grmc_plugin.depth import DepthModel
from grmc_plugin.experiments import benchmark, demo_settings
from grmc_plugin.experiments.benchmark import BenchmarkSettings, run_benchmark
from grmc_plugin.experiments.demo import run_demo
from grmc_plugin.experiments.demo_settings import PRECISIONS, DemoSettings
from grmc_plugin.experiments.finetune_view import finetune_value
from grmc_plugin.experiments.presets import flag_values, flags_into_sections, layered_values
from grmc_plugin.registry import get_method, list_methods

__all__ = ["add_benchmark_parser", "add_demo_parser", "benchmark_settings_from_args", "demo_settings_from_args"]


def _imagenet_arg(values: Sequence[str] | None) -> dict[str, str] | None:
    if not values:
        return None
    out: dict[str, str] = {}
    for value in values:
        arch, sep, file = value.partition("=")
        if sep and arch and not Path(value).exists():
            out[arch] = file
        else:
            out["*"] = value
    return out


def _benchmark_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", help="results and run directories")
    p.add_argument("--nyu", help="NYU Depth v2 training data (nyu_data.zip / nyu_depth_v2_labeled.mat): pretraining "
                   "+ fine-tuning with the paper's settings; unset: the embedded synthetic scenes")
    p.add_argument("--nyu-test", help="NYU test file (nyu_test.zip); unset: the test split of --nyu")
    p.add_argument("--make3d", help="Make3D folder (Test134 + Gridlaserdata) for Table 3; unset: a shifted "
                   "synthetic split, labelled as such")
    p.add_argument("--imagenet-weights", nargs="+", metavar="[ARCH=]FILE",
                   help="local timm ImageNet weights for the imagenet row (one file, or ARCH=FILE per architecture)")
    p.add_argument("--quick", action="store_true",
                   help="smoke run: tiny settings on synthetic data, no verdict (its numbers mean nothing)")
    p.add_argument("--profile", choices=["cpu"],
                   help="cpu: Table 2 on the embedded scenes with the protocol calibrated on random init and the "
                        "prior (grmc_plugin/configs/presets/benchmark_cpu.yaml), resumable")
    p.add_argument("--protocol", choices=choices(BenchmarkSettings, "protocol"), help="paper: the paper's and its "
                   "authors' choices where ours differ, for every method (docs/protocol.md)")
    p.add_argument("--tables", nargs="+", type=int, choices=[1, 2, 3], help="the paper's tables to run")
    p.add_argument("--methods", nargs="+", help="Table 1's initialisations (registered method names)")
    p.add_argument("--table2-methods", nargs="+", help="Table 2's initialisations (unset: --methods)")
    p.add_argument("--heads", nargs="+", help="depth heads")
    p.add_argument("--arch", help="one timm encoder for every head (unset: the paper's, densenet161 for densedepth "
                   "and resnet50 for fcrn)")
    p.add_argument("--seeds", nargs="+", type=int, help="fine-tuning seeds")
    p.add_argument("--pretrain-seeds", nargs="+", type=int,
                   help="pretraining seeds; fine-tuning seed i starts from pretraining seed i mod their number "
                        "(unset: one per fine-tuning seed)")
    p.add_argument("--label-fractions", nargs="+", type=float, help="Table 2's label fractions")
    p.add_argument("--whole-pool-methods", nargs="+",
                   help="the inits Table 2 fine-tunes on the whole pool, fraction 1 (unset: all)")
    p.add_argument("--share-pretraining", action="store_true",
                   help="pretrain once (first seed) and fine-tune every seed from it")
    p.add_argument("--input-size", nargs=2, type=int, metavar=("H", "W"),
                   help="pretraining and fine-tuning size (unset: the data's native size)")
    p.add_argument("--pretrain-batch-size", "--batch-size", type=int, dest="pretrain_batch_size",
                   help="pretraining batch (fine-tuning: --finetune-batch-size)")
    p.add_argument("--queue-size", type=int, help="MoCo queue length of the MoCo-family methods")
    p.add_argument("--pretrain-steps", type=int, help="pretraining steps of every method")
    p.add_argument("--pretrain-epochs", type=int, help="pretraining epochs of every method (instead of steps)")
    p.add_argument("--finetune-batch-size", type=int, help="fine-tuning batch")
    p.add_argument("--finetune-steps", type=int, help="fine-tuning steps of every cell")
    p.add_argument("--finetune-epochs", type=int, help="fine-tuning epochs of each cell's labels (instead of steps)")
    p.add_argument("--finetune-min-steps", type=int, help="with --finetune-epochs: the fewest steps of any budget")
    p.add_argument("--finetune-lr", type=float, help="fine-tuning Adam lr")
    p.add_argument("--finetune-lr-schedule", choices=choices(DepthModel, "lr_schedule"),
                   help="constant, or cosine decay over each cell's steps")
    p.add_argument("--decoder-width", type=float,
                   help="depth head channels / deepest encoder channels")
    p.add_argument("--frozen-readout", action=argparse.BooleanOptionalAction,
                   help="also train the head alone on every frozen encoder at the smallest budget")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], help="where every run trains")
    p.add_argument("--num-workers", type=int, help="DataLoader worker processes of every run")
    _add_jobs_flags(p, "1", "torch's default, or the cores shared out over --jobs")
    _add_layer_flags(p, "benchmark")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="disable the progress bars")


def _section_default(path: str) -> Any:
    """What a section key that is not given runs with, where one value holds for every cell: DepthModel's
    defaults (each pretraining method has its own, so a ``pretrain.model`` key shows none)."""
    prefix = "finetune.model."
    return finetune_value({}, path[len(prefix):]) if path.startswith(prefix) else None


def _name_section_keys(p: argparse.ArgumentParser, section_flags: dict[str, tuple[str, ...]]) -> None:
    """Each flag that sets section keys says which in its help (``--pretrain-steps``: ``pretrain.trainer.max_steps``)."""
    for action in p._actions:
        if action.dest in section_flags and action.help:
            action.help += f" ({', '.join(section_flags[action.dest])})"


def _add_jobs_flags(p: argparse.ArgumentParser, jobs_unset: str, threads_unset: str) -> None:
    p.add_argument("--jobs", type=int, help=f"cells run in N processes at once (0: one per usable core, at most 8; "
                   f"unset: {jobs_unset})")
    p.add_argument("--threads", type=int, help=f"torch threads per cell (unset: {threads_unset}); a fixed count "
                   "keeps the numbers independent of the machine's core count")


def _add_layer_flags(p: argparse.ArgumentParser, command: str) -> None:
    """``--config``, ``--set`` and ``--print-config``: the settings layers every command shares."""
    p.add_argument("--config", metavar="FILE", help=f"YAML file of {command} settings (the keys --print-config "
                   "shows); flags given with it win over it")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="set any setting, over the flags and --config (repeatable; VALUE is YAML: seeds=[0,1])")
    p.add_argument("--print-config", action="store_true", default=False,
                   help="print the resolved settings (preset and defaults filled in) as YAML and exit")


#: parsed arguments that choose what the command does, not settings
_COMMAND_ONLY = ("func", "command", "config", "set", "print_config", "plugins")


def _settings_from_args(cls: type, args: argparse.Namespace, flags: dict[str, Any], command: str) -> Any:
    """``cls`` from the layers: ``--config`` < the flags given < ``--set`` (the preset comes below, in ``resolved``)."""
    return cls(**layered_values(cls, getattr(args, "config", None), flags, getattr(args, "set", []), command))


def _given_flags(args: argparse.Namespace) -> dict[str, Any]:
    """The flags the user gave (the parsers leave the others out of ``args``)."""
    return {k: v for k, v in vars(args).items() if k not in _COMMAND_ONLY}


def _print_settings(settings: BenchmarkSettings | DemoSettings) -> None:
    """The settings a run would use, as ``--print-config`` shows them: resolved and validated first."""

    plain = json.loads(json.dumps(dataclasses.asdict(settings.resolved()), default=str))  # tuples -> lists
    print(yaml.safe_dump(plain, sort_keys=False), end="")


def benchmark_settings_from_args(args: argparse.Namespace) -> BenchmarkSettings:
    flags = _given_flags(args)
    if "imagenet_weights" in flags:
        flags["imagenet_weights"] = _imagenet_arg(flags["imagenet_weights"])
    return _settings_from_args(BenchmarkSettings, args, flags_into_sections(flags, benchmark.SECTION_FLAGS),
                               "benchmark")


def cmd_benchmark(args: argparse.Namespace) -> int:
    if args.print_config:
        _print_settings(benchmark_settings_from_args(args))
        return 0
    result = run_benchmark(benchmark_settings_from_args(args))
    print(result["markdown"])
    print(f"wrote {result['paths']['markdown']} and {result['paths']['csv']} "
          f"({result['trained']} runs trained, {result['skipped']} finished cells skipped)")
    for failure in result["failed"]:
        print(f"failed: {failure}", file=sys.stderr)
    return 1 if result["failed"] else 0


def add_benchmark_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``grmc benchmark`` (the paper's Tables 1-3 as a resumable grid)."""
    p = subparsers.add_parser(
        "benchmark", help="run the paper's Tables 1-3 (pretrain x fine-tune x evaluate), resumable",
        argument_default=argparse.SUPPRESS, formatter_class=HelpFormatter,
        description="Pretrain every method, fine-tune every head, evaluate, and write results.md / results.csv. "
                    "A rerun skips finished cells. Default data: the embedded synthetic scenes. Precedence: "
                    "defaults < preset (--profile, --quick, --nyu) < --config < flags < --set.",
        epilog=examples("grmc benchmark --quick --out runs/smoke",
                        "grmc benchmark --profile cpu --out runs/cpu_study",
                        "grmc benchmark --nyu nyu_data.zip --nyu-test nyu_test.zip --make3d make3d/ --device cuda"))
    _benchmark_arguments(p)
    by_flag = functools.partial(flag_values, section_flags=benchmark.SECTION_FLAGS, unset=_section_default)
    _name_section_keys(p, benchmark.SECTION_FLAGS)
    show_defaults(p, by_flag(BenchmarkSettings()), {"--profile cpu": by_flag(BenchmarkSettings(profile="cpu")),
                                                   "--nyu": by_flag(BenchmarkSettings(nyu="nyu_data.zip"))})
    p.set_defaults(func=cmd_benchmark)
    return p


def _demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", help="run directory; the report goes to OUT/report")
    p.add_argument("--seeds", nargs="+", type=int, help="fine-tuning seeds")
    p.add_argument("--pretrain-seeds", nargs="+", type=int,
                   help="pretraining seeds (fine-tuning seed i starts from pretraining seed i mod their number)")
    p.add_argument("--arch", help="timm encoder of every initialisation")
    p.add_argument("--input-size", nargs=2, type=int, metavar=("H", "W"), help="pretraining and fine-tuning size")
    p.add_argument("--pretrain-steps", type=int, help="pretraining steps of every pretrained method")
    p.add_argument("--pretrain-lr", type=float, help="SGD lr of every pretraining method")
    p.add_argument("--finetune-steps", type=int,
                   help="fine-tuning steps of every budget, instead of --finetune-epochs")
    p.add_argument("--finetune-lr", type=float, help="Adam lr of every init's fine-tuning")
    p.add_argument("--finetune-lr-schedule", choices=choices(DepthModel, "lr_schedule"),
                   help="fine-tuning lr schedule")
    p.add_argument("--encoder-lr-scale", type=float,
                   help="fine-tuning: the encoder's lr is --finetune-lr x this, the head's --finetune-lr; "
                        "every init but the frozen readout")
    p.add_argument("--finetune-epochs", type=int,
                   help="train each budget this many epochs of its labels, at least --finetune-min-steps steps")
    p.add_argument("--finetune-min-steps", type=int,
                   help="with --finetune-epochs: the fewest steps of any budget")
    p.add_argument("--labels", nargs="+", type=int, help="label budgets (counts)")
    p.add_argument("--precision", choices=PRECISIONS,
                   help="Lightning precision of every pretraining and fine-tuning run (scoring stays float32; "
                        "32-true is faster on a CPU without bfloat16 instructions)")
    p.add_argument("--whole-pool-methods", nargs="+", metavar="METHOD",
                   help="at a budget of the whole pool (--labels N with N = --train-images) fine-tune only these "
                        "inits ('all': every one)")
    p.add_argument("--whole-pool-seeds", type=int, help="at that budget fine-tune only the first N --seeds")
    p.add_argument("--train-images", type=int, help="the pool of labeled training scenes the budgets are drawn from")
    p.add_argument("--methods", nargs="+", metavar="METHOD",
                   help="initialisations to fine-tune at every budget (registered method names); the ones that "
                        "train are pretrained with the same steps, batch and lr")
    p.add_argument("--validation", dest="eval_split", action="store_const", const="validation",
                   help="score on a validation split of training-distribution scenes instead of the test split")
    p.add_argument("--frozen-readout", action="store_true",
                   help="also train the head alone on every frozen encoder (the frozen-encoder protocol)")
    p.add_argument("--num-workers", type=int, help="pretraining DataLoader workers")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], help="where every run trains")
    p.add_argument("--tiny", action="store_true", help="seconds-long smoke run (tests); the numbers mean nothing")
    _add_jobs_flags(p, "0 on the CPU, 1 on a GPU", "1 on the CPU, torch's default on a GPU")
    _add_layer_flags(p, "demo")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="disable the progress bars")


def demo_settings_from_args(args: argparse.Namespace) -> DemoSettings:
    flags = _given_flags(args)
    chosen = flags.pop("methods", None)
    if chosen:
        import grmc_plugin.methods  # noqa: F401 - the built-in methods register on import

        chosen = tuple(dict.fromkeys(chosen))
        known = [m for m in chosen if m in list_methods()]  # an unknown one is named when the settings are checked
        flags.update(curve_methods=chosen, smallest_only_methods=(),
                     pretrain_methods=tuple(m for m in known if get_method(m).requires_training))
    if flags.get("whole_pool_methods") == ["all"]:
        flags["whole_pool_methods"] = None
    return _settings_from_args(DemoSettings, args, flags_into_sections(flags, demo_settings.SECTION_FLAGS), "demo")


def cmd_demo(args: argparse.Namespace) -> int:
    if args.print_config:
        _print_settings(demo_settings_from_args(args))
        return 0
    result = run_demo(demo_settings_from_args(args))
    print(result["markdown"])  # the table with its scoring line (crop and clip) under it
    print()
    print(result["verdict"]["text"])
    t = result["timing"]
    print(f"\nwall time {t['wall_s']:.0f} s, load average {t['load_avg_start']} -> {t['load_avg_end']}; "
          f"report: {result['index']} (+ index.html)")
    return 0


def add_demo_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``grmc demo`` (the main job on the embedded synthetic scenes, CPU-sized, with a report)."""
    p = subparsers.add_parser(
        "demo", argument_default=argparse.SUPPRESS, formatter_class=HelpFormatter,
        help="pretrain grmc and moco, fine-tune with few labels, evaluate and write a report (CPU-sized)",
        description="The main job on the embedded synthetic scenes, sized for 2 CPU cores: "
                    "grmc vs moco vs random initialisation at two label budgets, over several seeds, next to "
                    "the image-blind prior, with the instrument's calibration and the claim check. Precedence: "
                    "defaults < --tiny < --config < flags < --set.",
        epilog=examples("grmc demo --out runs/demo",
                        "grmc demo --methods random grmc moco densecl --out runs/demo_dense",
                        "grmc demo --tiny --out /tmp/demo_smoke"))
    _demo_arguments(p)
    defaults = flag_values(DemoSettings(), demo_settings.SECTION_FLAGS, _section_default)
    _name_section_keys(p, demo_settings.SECTION_FLAGS)
    show_defaults(p, {**defaults, "methods": defaults["curve_methods"]})
    p.set_defaults(func=cmd_demo)
    return p
