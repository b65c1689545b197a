"""Paired differences between cells of two ``grmc demo`` runs (e.g. one init at two settings).

Usage::

    python benchmarks/compare_runs.py RUN_A:METHOD[:PROTOCOL] RUN_B:METHOD[:PROTOCOL]
        [--labels N] [--metrics d1 rel]

``RUN`` is a demo's ``--out`` directory (or its ``report/results.json``);
``PROTOCOL`` is ``finetune`` (the default) or ``frozen``; ``RUN:prior`` is the
image-blind label-mean prior, which has no protocol. Prints, per metric,
``A - B`` paired by fine-tuning seed with its 95 % t interval and the verdict
sentence the demo itself prints (``grmc_plugin.experiments.stats``).

Why pairing across runs is sound: a demo's fine-tuning seed fixes the labeled
subset, the data order and the head's initialization, and those depend only
on the scenes' settings, so the same seed in two runs with the same scenes
is the same experiment but for what differs between the runs. The script
refuses runs whose scenes differ (split, counts, size), naming the setting.

Example: each init at its own best encoder lr, which one demo run cannot
give (``--encoder-lr-scale`` applies to every init)::

    python benchmarks/compare_runs.py runs/els0.1:grmc runs/demo100:random --labels 100
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

from grmc_plugin.experiments.presets import get_path
from grmc_plugin.experiments.stats import paired_difference

# the settings that fix the scored scenes and the labeled subsets; the rest may differ between runs
# (a dotted path reads a section; a run written before the sections were nested holds its last key flat)
SCENE_SETTINGS = ("eval_split", "train_images", "test_images", "finetune.data.val_images", "input_size")


class CompareError(Exception):
    """A run or a cell that cannot be compared; the message names the file and the problem."""


def load_run(path: str | Path) -> tuple[Path, dict[str, Any]]:
    """The ``results.json`` of a demo run directory (or the file itself) and its contents."""
    path = Path(path)
    file = path if path.is_file() else path / "report" / "results.json"
    try:
        data = json.loads(file.read_text())
    except FileNotFoundError:
        raise CompareError(f"{file}: no such file (is {path} a finished grmc demo --out directory?)") from None
    except (OSError, json.JSONDecodeError) as err:
        raise CompareError(f"{file}: cannot read it as JSON ({err})") from None
    if not isinstance(data, dict) or not isinstance(data.get("results"), list) or \
            not isinstance(data.get("settings"), dict):
        raise CompareError(f"{file}: not a grmc demo results.json (needs 'results' and 'settings')")
    return file, data


def parse_cell(spec: str) -> tuple[str, str, str]:
    """``RUN:METHOD[:PROTOCOL]`` -> (run, method, protocol); split from the right, so RUN may hold a ':'."""
    head, _, last = spec.rpartition(":")
    protocol = "finetune"
    if last in ("finetune", "frozen") and ":" in head:
        protocol, (head, _, last) = last, head.rpartition(":")
    if not head or not last:
        raise CompareError(f"{spec!r}: expected RUN:METHOD or RUN:METHOD:PROTOCOL (protocol finetune or frozen)")
    if last == "prior" and protocol == "finetune":  # the label-mean prior trains nothing: its rows have no protocol
        protocol = "prior"
    return head, last, protocol


def seed_values(file: Path, data: dict[str, Any], method: str, protocol: str, labels: int,
                metric: str) -> dict[int, float]:
    """``{fine-tuning seed: metric}`` of one method / protocol / budget of a run."""
    rows = [r for r in data["results"] if r.get("method") == method and r.get("protocol", "finetune") == protocol
            and r.get("labels") == labels]
    if not rows:
        have = sorted({(r.get("method"), r.get("protocol", "finetune"), r.get("labels")) for r in data["results"]},
                      key=str)
        raise CompareError(f"{file}: no {method} / {protocol} cells with {labels} labels; it has "
                           + ", ".join(f"{m} / {p} / {n}" for m, p, n in have))
    if any(metric not in r for r in rows):
        raise CompareError(f"{file}: metric {metric!r} is missing from its {method} / {protocol} rows")
    return {int(r["seed"]): float(r[metric]) for r in rows}


def check_same_scenes(a: tuple[Path, dict[str, Any]], b: tuple[Path, dict[str, Any]]) -> None:
    """Refuse two runs whose seeds did not label and score the same scenes (``SCENE_SETTINGS``)."""
    sa, sb = a[1]["settings"], b[1]["settings"]
    for key in SCENE_SETTINGS:
        va, vb = _setting(sa, key), _setting(sb, key)
        if va != vb:
            raise CompareError(f"{a[0]} and {b[0]} score different scenes: {key} is {va!r} and "
                               f"{vb!r}, so their seeds are not the same experiments")


def _setting(settings: dict[str, Any], path: str) -> Any:
    value = get_path(settings, path)
    return settings.get(path.rsplit(".", 1)[-1]) if value is None else value


def compare(spec_a: str, spec_b: str, labels: int | None = None,
            metrics: Sequence[str] = ("d1", "rel")) -> list[str]:
    """One verdict line per metric for ``A - B`` (see the module docstring)."""
    (run_a, method_a, proto_a), (run_b, method_b, proto_b) = parse_cell(spec_a), parse_cell(spec_b)
    a, b = load_run(run_a), load_run(run_b)
    check_same_scenes(a, b)
    if labels is None:
        common = set(a[1]["settings"].get("labels") or ()) & set(b[1]["settings"].get("labels") or ())
        if not common:
            raise CompareError(f"{a[0]} and {b[0]} share no label budget; pass --labels")
        labels = min(common)
    name_a, name_b = f"{method_a} ({run_a}, {proto_a})", f"{method_b} ({run_b}, {proto_b})"
    lines = []
    pre_a, pre_b = (run[1]["settings"].get("pretrain_seeds") for run in (a, b))
    if pre_a != pre_b:  # allowed (e.g. one long pretraining against two short ones), but say so
        lines.append(f"note: the runs pretrained with seeds {pre_a} and {pre_b}, so a fine-tuning seed may start "
                     "from another pretraining seed in each")
    for metric in metrics:
        va = seed_values(a[0], a[1], method_a, proto_a, labels, metric)
        vb = seed_values(b[0], b[1], method_b, proto_b, labels, metric)
        if not set(va) & set(vb):
            raise CompareError(f"{a[0]} and {b[0]}: no common fine-tuning seeds ({sorted(va)} vs {sorted(vb)})")
        diff = paired_difference(va, vb, metric=metric)
        lines.append(f"{labels} labels, seeds {', '.join(map(str, diff.seeds))}: {diff.verdict(name_a, name_b)}")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("a", metavar="RUN_A:METHOD[:PROTOCOL]")
    parser.add_argument("b", metavar="RUN_B:METHOD[:PROTOCOL]")
    parser.add_argument("--labels", type=int, default=None, help="label budget (default: the smallest both ran)")
    parser.add_argument("--metrics", nargs="+", default=["d1", "rel"])
    args = parser.parse_args(argv)
    try:
        lines = compare(args.a, args.b, args.labels, args.metrics)
    except CompareError as err:
        print(f"compare_runs: error: {err}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
