"""The Markdown of the reports: ``results.md`` of ``grmc benchmark`` (the paper's Tables I-III) and ``grmc demo``'s.

Each table cell is the mean ± sample std over seeds; the paper's own numbers
are shown next to them only when the data is NYU Depth v2 (and the encoder is
the paper's). Every table is followed by the line saying how it was scored
(crop and prediction clip), so a table copied out of the file keeps it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Mapping, Sequence

from grmc_plugin.data.make3d import MAKE3D_MAX_DEPTH
from grmc_plugin.depth import DEFAULT_ARCH
from grmc_plugin.experiments.cells import scoring_text
from grmc_plugin.experiments.claim import claim_check
from grmc_plugin.experiments.efficiency import (
    EfficiencyInterval,
    efficiency_per_budget,
    format_mean_std,
    format_percent,
    fraction_key,
)
from grmc_plugin.experiments.finetune_view import finetune_arguments, finetune_value
from grmc_plugin.experiments.grid import table2_fractions
from grmc_plugin.experiments.paper import (
    HEAD_TITLES,
    PAPER_TABLE1,
    PAPER_TABLE2,
    PAPER_TABLE3,
    ROW_METRICS,
    TABLE2_METHODS,
    TABLE3_METHODS,
    ZERO_SHOT_METRICS,
    arch_for,
)
from grmc_plugin.experiments.presets import get_path
from grmc_plugin.experiments.stages import stage_value
from grmc_plugin.experiments.stats import PairedDifference, paired_difference
from grmc_plugin.metrics import crop_description
from grmc_plugin.runtime import environment_text

if TYPE_CHECKING:
    # imported here: calibration imports tables (a cycle at the top)
    from grmc_plugin.experiments.benchmark import BenchmarkSettings
    from grmc_plugin.experiments.demo_settings import DemoSettings

__all__ = ["benchmark_markdown", "demo_markdown", "demo_table"]

Rows = Sequence[Mapping[str, Any]]

#: what the ``prior`` row of the demo's table and of Table 2 is, under the table
PRIOR_NOTE = ("`prior`: the per-pixel geometric mean of the seed's labeled depth maps, the same for every image "
              "(`grmc_plugin.experiments.prior`). It never sees the image, so a network uses the image only where "
              "it beats this row.")


def benchmark_markdown(rows: Rows, s: BenchmarkSettings, eval_desc: Mapping[str, str], zero_shot: str,
                       environment: Mapping[str, Any] | None = None) -> str:
    """``results.md``: the paper's three tables filled with this run's numbers.

    ``environment`` (:func:`grmc_plugin.runtime.numerics_environment`) is
    named under the settings: another CPU or library build moves the last digits.
    """
    lines = _header_lines(s, eval_desc)
    if environment:
        lines[-1:-1] = [f"Software and CPU of this invocation: {environment_text(environment)}."]
    if 1 in s.tables:
        lines += _table1_lines(rows, s)
    if 2 in s.tables and "densedepth" in s.heads:
        lines += _table2_lines(rows, s)
    if 3 in s.tables and "densedepth" in s.heads:
        lines += _table3_lines(rows, s, eval_desc, zero_shot)
    if any(r["status"].startswith("failed") for r in rows):
        lines += ["## Failed cells", ""]
        lines += [f"- {r['head']} / {r['method']} / {r.get('protocol') or 'finetune'} / "
                  f"{fraction_key(r['label_fraction'])} / seed {r['seed']}: "
                  f"{r['status']}" for r in rows if r["status"].startswith("failed")]
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _header_lines(s: BenchmarkSettings, eval_desc: Mapping[str, str]) -> list[str]:
    seeds, model = list(s.seeds), get_path(s.pretrain, "model") or {}
    ft_model = get_path(s.finetune, "model") or {}
    ft = finetune_arguments(ft_model, frozen=False)  # the keys that differ from DepthModel's defaults
    steps, schedule, probe = (get_path(s.pretrain, "trainer.max_steps"), model.get("lr_schedule"),
                              get_path(s.pretrain, "probe.every_n_steps"))
    lines = ["# GRMC benchmark: the paper's Tables I-III", ""]
    if s.smoke:
        lines += ["**Smoke run** (`--quick`): every cell runs a few steps on tiny images to check the pipeline; "
                  "the numbers mean nothing and nothing is decided from them.", ""]
    if s.on_nyu:
        lines += [f"Data: NYU Depth v2 ({s.nyu}); the paper's own numbers are shown in the rows marked *paper*."]
    else:
        lines += ["Data: the embedded **synthetic** indoor scenes (`grmc_plugin.data.synthetic`). These numbers are "
                  "**not comparable** with the paper's NYU Depth v2 results, which are therefore not shown."]
    if s.pretrain_seeds:
        pre = (f"seeds {' '.join(map(str, s.pretrain_seeds))} (fine-tuning seed i starts from pretraining seed "
               f"i mod {len(s.pretrain_seeds)})")
    else:
        pre = "shared across seeds (seed %d)" % seeds[0] if s.share_pretraining else "one run per seed"
    lines += [
        "",
        f"Preset `{s.preset}`; seeds {' '.join(map(str, seeds))} (mean ± sample std over seeds where there are "
        f"several); pretraining {pre}.",
        f"Pretraining: input {_size_text(s.input_size)}, batch {model.get('batch_size')}, queue "
        f"{model.get('queue_size')}, key momentum {model.get('key_momentum')}, "
        + (f"{steps} steps" if steps else f"{stage_value(s.pretrain, 'pretrain', 'trainer.max_epochs')} epochs")
        + (f", lr schedule {schedule}" if schedule else "")
        + (f", shuffle-BN as {model['bn_splits']} groups" if model.get("bn_splits") else "")
        + (", no BatchNorm in the projection head" if model.get("proj_batch_norm") is False else
           ", BatchNorm in the projection head")  # None: the methods' default, which has it
        + (f", online depth probe every {probe} steps" if probe else "") + ".",
        f"Fine-tuning: {'fused ' if finetune_value(ft, 'fused_adam') else ''}Adam lr "
        f"{finetune_value(ft_model, 'lr'):g}"
        + (f" ({ft['lr_schedule']} decay)" if "lr_schedule" in ft else "")
        + f", batch {stage_value(s.finetune, 'finetune', 'data.batch_size')}, " + _finetune_length(s.finetune)
        + _model_text(ft)
        + (f"; on the whole pool only {', '.join(s.whole_pool_methods)}" if s.whole_pool_methods and 1.0 in
           table2_fractions(s) else "")
        + ("; the frozen readout trains the head alone, at the smallest budget" if s.frozen_readout else "") + ".",
        "Protocol: " + ("the paper's (RGB query in [0, 1], lr x0.1 every 30 epochs, DenseDepth loss without its "
                        "gradient term, predictions clipped at 0.1 m), for every method alike."
                        if s.protocol == "paper" else "ours (docs/protocol.md lists where it differs)."),
        f"Test set: {eval_desc.get('test', '-')}.",
        "",
    ]
    return lines


def _model_text(ft: Mapping[str, Any]) -> str:
    """The given ``finetune.model`` keys after the lr in a settings line: the decoder width, the encoder's
    lr scale, then every other key by name (``loss``, ``max_depth``, ...)."""
    named = ("lr", "fused_adam", "lr_schedule", "decoder_width", "encoder_lr_scale")
    other = [f"{k} {v}" for k, v in ft.items() if k not in named]
    return ((f", decoder width {ft['decoder_width']:g}" if "decoder_width" in ft else "")
            + (f", the encoder at {ft['encoder_lr_scale']:g} x that lr" if "encoder_lr_scale" in ft else "")
            + (f", DepthModel {', '.join(other)}" if other else ""))


def _finetune_length(ft: Mapping[str, Any]) -> str:
    if get_path(ft, "trainer.max_steps"):
        return f"{get_path(ft, 'trainer.max_steps')} steps"
    floor = get_path(ft, "trainer.min_steps")
    least = f" (at least {floor} steps)" if floor else ""
    return f"{stage_value(ft, 'finetune', 'trainer.max_epochs')} epochs of each budget's labels{least}"


def _scored_line(zero_shot: str | None = None, clip_min: float = 1e-3) -> str:
    """How the table above was scored: the NYU-protocol crop and clip, or Make3D's C1 protocol for its column."""
    if zero_shot == "make3d":
        # what file_evaluator -> evaluate_checkpoint does on a Make3D folder with its defaults
        text = (f"{crop_description({'protocol': 'make3d'})} (gt < {MAKE3D_MAX_DEPTH:g} m), predictions clipped to "
                f"[{clip_min:g}, {MAKE3D_MAX_DEPTH:g}] m, flip TTA, per-image mean")
    else:
        text = scoring_text(clip_min)
    return f"Scored: {text}."


def _table1_lines(rows: Rows, s: BenchmarkSettings) -> list[str]:
    lines = ["## Table 1: depth estimation by encoder initialisation", "",
             "| model | init | | d1 ↑ | d2 ↑ | d3 ↑ | rel ↓ | rms ↓ | log10 ↓ |",
             "|---|---|---|---|---|---|---|---|---|"]
    for head in s.heads:
        arch = arch_for(head, s.arch)
        first = True
        for method in s.methods:
            group = _group(rows, table=1, head=head, method=method)
            if not group:
                continue
            model = f"{HEAD_TITLES.get(head, head)} / {arch}" if first else ""
            first = False
            n = sum(r["status"] == "ok" for r in group)
            status = _status_text(group)
            if n == 0:
                lines.append(f"| {model} | {method} | | {status} | | | | | |")
            else:
                cells = " | ".join(_cell_text(group, m) for m in ROW_METRICS)
                tag = f"{n} seed{'s' if n > 1 else ''}" + (f"; {status}" if status else "")
                lines.append(f"| {model} | {method} | {tag} | {cells} |")
            paper = PAPER_TABLE1.get((head, method))
            if s.on_nyu and paper and arch == DEFAULT_ARCH.get(head):
                lines.append("| | | *paper* | " + " | ".join(f"*{paper[m]:.3f}*" for m in ROW_METRICS) + " |")
    lines += ["", _scored_line(clip_min=s.clip_min), ""]
    return lines


def _table2_lines(rows: Rows, s: BenchmarkSettings) -> list[str]:
    fractions = table2_fractions(s)
    arch = arch_for("densedepth", s.arch)
    t2 = [r for r in rows if r["table"] == 2 and r.get("protocol", "finetune") == "finetune"]
    frozen = [r for r in rows if r["table"] == 2 and r.get("protocol") == "frozen"]
    # the image-blind label-mean prior (experiments.prior), on the embedded scenes: a row, and every init against it
    prior = ["prior"] if any(r["method"] == "prior" for r in t2) else []
    methods = [m for m in (s.table2_methods or TABLE2_METHODS) if m in s.methods] + prior
    lines = [f"## Table 2: label efficiency (DenseDepth / {arch})", ""]
    counts = {f: next((r["num_labeled"] for r in t2 if r["label_fraction"] == f), None) for f in fractions}
    header = "| " + " | ".join(f"{format_percent(f)} ({counts[f]} labels)" for f in fractions) + " |"
    lines += ["| init | metric " + header, "|---|---|" + "---|" * len(fractions)]
    for metric in ("d1", "d2", "d3"):
        for method in methods:
            cells = [_cell_text(_group(t2, method=method, label_fraction=f), metric) for f in fractions]
            lines.append(f"| {method} | {metric} | " + " | ".join(cells) + " |")
            paper = PAPER_TABLE2.get(method)
            if s.on_nyu and paper and arch == DEFAULT_ARCH["densedepth"]:
                lines.append(f"| *paper* {method} | {metric} | " + " | ".join(
                    f"*{paper[f][metric]:.3f}*" if f in paper else "" for f in fractions) + " |")
    lines += ["", _scored_line(clip_min=s.clip_min)] + (["", PRIOR_NOTE] if prior else [])
    if s.smoke:
        return lines + ["", "Smoke run (`--quick`): a few steps on tiny images; the numbers mean nothing, so no "
                        "comparison, verdict or label-efficiency factor is given.", ""]
    intervals = _table2_intervals(t2, fractions)
    diffs = _table2_differences(t2, methods, fractions, intervals.get(min(fractions)) if fractions else None)
    lines += ["", "Paired differences in d1 (same fine-tuning seed, labels and steps), mean and 95 % t interval "
              "over seeds:", "", "| comparison " + header, "|---|" + "---|" * len(fractions), *diffs["lines"], "",
              _scored_line(clip_min=s.clip_min), ""]
    lines += _calibration_lines(t2)  # the prior's rows (no protocol) are in t2
    lines += [f"Verdict at the smallest budget: {diffs['verdict']}", "", diffs["claim"]["text"], ""]
    lines += _efficiency_lines(intervals, len(fractions))
    if s.on_nyu:
        lines += ["The paper reports about x3 at 1 % and x2 at 5 % (random needs 3 % / 10 % of the labels "
                  "to match grmc at 1 % / 5 %).", ""]
    if frozen:
        lines += _frozen_lines(frozen, [m for m in methods if m != "prior"], min(fractions), s.clip_min)
    return lines


def _calibration_lines(rows: Rows) -> list[str]:
    """Whether this run's instrument could see: random init and the prior only (:mod:`.calibration`)."""
    # imported here: calibration imports tables (a cycle at the top)
    from grmc_plugin.experiments.calibration import run_calibration

    good = [r for r in rows if r["status"] == "ok" and r.get("d1") is not None]
    ok = [dict(method=r["method"], labels=r["num_labeled"], seed=r["seed"], d1=r["d1"]) for r in good]
    pool = [o for o, r in zip(ok, good) if r["label_fraction"] == 1.0]  # the whole pool: its own criterion (b)
    if (check := run_calibration(ok, pool)) is None:
        return []
    return ["Calibration of this run (random init and the prior only; the protocol itself was chosen on the "
            "validation scenes, `benchmarks/calibrate.py`):", "", check.markdown(), "", check.summary(), ""]


def _table2_intervals(t2: Rows, fractions: Sequence[float]) -> dict[float, EfficiencyInterval]:
    """grmc's label-efficiency factor over random at every budget below the largest, with its bootstrap interval."""
    def by_seed(method: str, f: float) -> dict[int, float]:
        return {r["seed"]: r["d1"] for r in _group(t2, method=method, label_fraction=f)
                if r["status"] == "ok" and r.get("d1") is not None}

    return efficiency_per_budget(by_seed, fractions)


def _efficiency_lines(intervals: Mapping[float, EfficiencyInterval], budgets: int) -> list[str]:
    if not intervals:
        why = "it needs two or more budgets" if budgets < 2 else "it needs random and grmc at every budget"
        return [f"Label efficiency: not computed ({why}).", ""]
    return ["Label efficiency (the labels random init needs to match grmc's d1, interpolated on random's curve):",
            "", *(f"- grmc at {format_percent(f)}: {e.text()}" for f, e in intervals.items()), ""]


def comparison_pairs(methods: Sequence[str]) -> list[tuple[str, str]]:
    """The ``(method, baseline)`` pairs every table compares, in order: each init against random, grmc
    against each other init, and each one against the prior where the prior is among ``methods``.

    >>> comparison_pairs(["random", "moco", "grmc", "prior"])[:3]
    [('moco', 'random'), ('grmc', 'random'), ('grmc', 'moco')]
    """
    pairs = [(m, "random") for m in methods if m not in ("random", "prior")]
    pairs += [("grmc", m) for m in methods if m not in ("grmc", "random", "prior") and "grmc" in methods]
    return pairs + [(m, "prior") for m in methods if m != "prior" and "prior" in methods]


def _frozen_lines(frozen: Rows, methods: Sequence[str], fraction: float, clip_min: float) -> list[str]:
    """The frozen-encoder readout at the smallest budget: the head alone trains, so it reads the representation."""
    n = next((r["num_labeled"] for r in frozen), None)
    lines = [f"### Frozen encoder, {format_percent(fraction)} ({n} labels): the head alone trains", "",
             "| init | d1 | d2 | d3 | rel | rms |", "|---|---|---|---|---|---|"]
    for method in methods:
        group = _group(frozen, method=method)
        if group:
            lines.append(f"| {method} | " + " | ".join(_cell_text(group, m) for m in ("d1", "d2", "d3", "rel", "rms"))
                         + " |")
    lines += ["", "Paired differences in d1, frozen encoder (95 % t interval over seeds):", ""]
    for method, baseline in comparison_pairs(methods):  # the caller leaves the prior out
        ours = {r["seed"]: r["d1"] for r in _group(frozen, method=method) if r.get("d1") is not None}
        base = {r["seed"]: r["d1"] for r in _group(frozen, method=baseline) if r.get("d1") is not None}
        if len(set(ours) & set(base)) >= 2:
            lines.append(f"- {paired_difference(ours, base, metric='d1').verdict(method, baseline)}")
    return lines + ["", _scored_line(clip_min=clip_min), ""]


def _table2_differences(t2: Rows, methods: Sequence[str], fractions: Sequence[float],
                        efficiency: EfficiencyInterval | None = None) -> dict[str, Any]:
    """Rows of paired d1 differences (every method vs random, grmc vs every other) and the smallest-budget verdict."""
    lines, verdicts, grmc_better = [], [], False
    smallest: dict[tuple[str, str], PairedDifference] = {}
    for method, baseline in comparison_pairs(methods):
        cells = []
        for f in fractions:
            ours = {r["seed"]: r["d1"] for r in _group(t2, method=method, label_fraction=f) if r.get("d1") is not None}
            base = {r["seed"]: r["d1"] for r in _group(t2, method=baseline, label_fraction=f)
                    if r.get("d1") is not None}
            if not set(ours) & set(base):
                cells.append("-")
                continue
            d = paired_difference(ours, base, metric="d1")
            cells.append(d.interval_text() + (" ✓" if d.favours_method else (" ✗" if d.significant else "")))
            if f == min(fractions):
                verdicts.append(d.verdict(method, baseline))
                smallest[method, baseline] = d
                grmc_better |= (method, baseline) == ("grmc", "random") and d.favours_method
        lines.append(f"| {method} - {baseline} | " + " | ".join(cells) + " |")
    verdict = "; ".join(verdicts) if verdicts else "no paired results"
    budget = f"{format_percent(min(fractions))} of the labels" if fractions else "the smallest budget"
    claim = claim_check(smallest.get(("grmc", "random")), smallest.get(("grmc", "moco")), budget, efficiency)
    if len(fractions) > 1 and efficiency is None and claim["reproduced"] is not None:
        # a ladder without a factor (random or grmc missing at a budget) must not pass on the gap alone
        claim = {"reproduced": None, "text": f"The paper's claim cannot be decided at {budget}: the label-efficiency "
                 "factor needs random init at every budget and grmc at the smallest, on shared seeds."}
    return {"lines": lines, "verdict": verdict, "grmc_better": grmc_better, "claim": claim}


def _table3_lines(rows: Rows, s: BenchmarkSettings, eval_desc: Mapping[str, str], zero_shot: str) -> list[str]:
    arch = arch_for("densedepth", s.arch)
    title = "Make3D, zero-shot" if zero_shot == "make3d" else "shifted synthetic split, zero-shot (NOT Make3D)"
    lines = [f"## Table 3: {title} (DenseDepth / {arch}, fine-tuned on the training data only)", "",
             f"Evaluation set: {eval_desc[zero_shot]}.", ""]
    if zero_shot != "make3d":
        lines += ["No `--make3d` folder was given, so the Make3D column is replaced by this synthetic split; "
                  "the paper's Make3D numbers are not comparable and not shown.", ""]
    lines += ["| init | | rel ↓ | rms ↓ | log10 ↓ |", "|---|---|---|---|---|"]
    for method in TABLE3_METHODS:
        group = _group(rows, table=3, method=method)
        if not group:
            continue
        n = sum(r["status"] == "ok" for r in group)
        status = _status_text(group)
        if n == 0:
            lines.append(f"| {method} | {status} | | | |")
        else:
            lines.append(f"| {method} | {n} seed{'s' if n > 1 else ''} | " +
                         " | ".join(_cell_text(group, m) for m in ZERO_SHOT_METRICS) + " |")
        paper = PAPER_TABLE3.get(method)
        if s.on_nyu and zero_shot == "make3d" and paper and arch == DEFAULT_ARCH["densedepth"]:
            lines.append("| | *paper* | " + " | ".join(
                f"*{paper[m]:.3f}*" if m != "rms" else f"*{paper[m]:.2f}*" for m in ZERO_SHOT_METRICS) + " |")
    lines += ["", _scored_line(zero_shot, s.clip_min), ""]
    return lines


def _group(rows: Rows, **match: Any) -> list[Mapping[str, Any]]:
    return [r for r in rows if all(r.get(k) == v for k, v in match.items())]


def _cell_text(rows: Rows, metric: str) -> str:
    ok = [r for r in rows if r["status"] == "ok" and r.get(metric) is not None]
    return format_mean_std([r[metric] for r in ok])


def _status_text(rows: Rows) -> str | None:
    bad = sorted({r["status"] for r in rows if r["status"] != "ok"})
    return "; ".join(bad) if bad else None


def _size_text(size: Sequence[int] | None) -> str:
    return "480x640 (native)" if size is None else f"{size[0]}x{size[1]}"


# ======================================================================================
# grmc demo
# ======================================================================================
def demo_table(results: Rows, s: DemoSettings) -> str:
    """The demo's Markdown table: one row per (protocol, init, label budget), mean ± std over seeds."""
    lines = ["| protocol | init | labels | seeds | d1 ↑ | d2 ↑ | d3 ↑ | rel ↓ | rms ↓ | log10 ↓ |",
             "|---|---|---|---|---|---|---|---|---|---|"]

    def row(protocol: str, init: str, labels: int, group: Rows) -> str:
        return (f"| {protocol} | {init} | {labels} ({format_percent(labels / s.train_images)}) | {len(group)} | "
                + " | ".join(format_mean_std([r[m] for r in group]) for m in ROW_METRICS) + " |")

    for protocol in s.protocols:
        for labels in s.labels:
            for method in dict.fromkeys((*s.curve_methods, *s.smallest_only_methods)):
                group = [r for r in results if r["method"] == method and r["labels"] == labels
                         and r.get("protocol", "finetune") == protocol]
                if group:
                    lines.append(row(protocol, method, labels, group))
    for labels in s.labels:
        group = [r for r in results if r["method"] == "prior" and r["labels"] == labels]
        if group:
            lines.append(row("no training", "prior (image-blind)", labels, group))
    return "\n".join(lines)


def demo_markdown(results: Rows, s: DemoSettings) -> str:
    """The results section of the demo's report: the table and, under it, how it was scored (crop and clip)."""
    # the demo scores every split with the synthetic evaluator, i.e. with scoring_text()'s crop and clip
    note = f"\n\n{PRIOR_NOTE}" if any(r["method"] == "prior" for r in results) else ""
    return ("## Results (mean ± sample std over fine-tuning seeds)\n\n" + demo_table(results, s)
            + f"\n\n{_scored_line()}{note}\n")


def demo_notes(s: DemoSettings, timing: Mapping[str, Any], verdict: Mapping[str, Any], eval_name: str) -> str:
    """The text above the demo's table: data, verdict, settings and timing."""
    model, ft_model = get_path(s.pretrain, "model") or {}, get_path(s.finetune, "model") or {}
    ft = finetune_arguments(ft_model, frozen=False)  # the keys that differ from DepthModel's defaults
    lines = [
        "Synthetic indoor scenes (`grmc_plugin.data.synthetic`), not NYU Depth v2: the numbers are not comparable "
        "with the paper's.",
        "",
        "## Verdict",
        "",
        verdict["text"],
        "",
        "## Settings",
        "",
        f"- encoder `{s.arch}`, head `{s.head}`, input {s.input_size[0]}x{s.input_size[1]}",
        f"- pretraining ({', '.join(s.pretrain_methods)}; identical MoCo settings): {s.unlabeled_images} unlabeled "
        f"images, {get_path(s.pretrain, 'trainer.max_steps')} steps, batch {model.get('batch_size')}, queue "
        f"{model.get('queue_size')}, key momentum {model.get('key_momentum')}, SGD lr {model.get('lr')} "
        f"({model.get('lr_schedule')}), shuffle-BN as "
        f"{model.get('bn_splits')} groups, projection head {'with' if model.get('proj_batch_norm') else 'without'} "
        "BatchNorm; "
        f"pretraining seeds {', '.join(map(str, s.pretrain_seeds))}; online depth probe every "
        f"{stage_value(s.pretrain, 'pretrain', 'probe.every_n_steps')} steps "
        "on the synthetic validation scenes",
        f"- fine-tuning (every init alike): labels {', '.join(map(str, s.labels))} of {s.train_images} training "
        f"scenes (the same labeled subset for every init of a seed), {_length_text(s)}, batch "
        f"{s.finetune_value('data.batch_size')}, {'fused ' if finetune_value(ft, 'fused_adam') else ''}Adam lr "
        f"{finetune_value(ft_model, 'lr'):g} "
        f"({finetune_value(ft, 'lr_schedule')})"
        + _model_text(ft) + "; "
        f"seeds {', '.join(map(str, s.seeds))}; "
        f"validation d1 every {get_path(s.finetune, 'trainer.val_every_n_steps')} steps on "
        f"{s.finetune_value('data.val_images')} validation scenes"
        + ("; the frozen readout trains the head alone with the same settings" if s.frozen_readout else ""),
        f"- evaluation: {eval_name}, {s.test_images} images (how they were scored: under the table)",
        "",
        *_timing_lines(timing),
        "",
        "The defaults were chosen on the synthetic validation scenes (`grmc demo --validation`, the probe and "
        "the fine-tuning validation curves), never on the test split.",
    ]
    return "\n".join(lines)


def _length_text(s: DemoSettings) -> str:
    """How long each budget fine-tunes, e.g. ``20 epochs of its labels, at least 150 steps (150, 260 steps)``."""
    if get_path(s.finetune, "trainer.max_steps"):
        return f"{get_path(s.finetune, 'trainer.max_steps')} steps"
    steps = ", ".join(str(s.finetune_steps_for(n)) for n in s.labels)
    floor = get_path(s.finetune, "trainer.min_steps")
    return (f"{s.finetune_value('trainer.max_epochs')} epochs of its labels"
            + (f", at least {floor} steps" if floor else "") + f" ({steps} steps)")


def _timing_lines(timing: Mapping[str, Any]) -> list[str]:
    load = timing.get("load_avg_start"), timing.get("load_avg_end")
    resumed = timing["skipped_runs"] > 0
    lines = [
        "## Timing",
        "",
        f"- wall time of this invocation: {timing['wall_s']:.0f} s ({timing['wall_s'] / 60:.1f} min)"
        + (" -- resumed: finished runs were skipped" if resumed else ""),
        f"- load average (1, 5, 15 min) at start {load[0]}, at end {load[1]}; {timing['cpu_count']} CPUs, "
        f"{timing.get('jobs', 1)} worker process(es), {timing['torch_threads']} torch thread(s) per cell",
        f"- pretraining and fine-tuning runs, summed: {timing['compute_s_of_all_runs']:.0f} s (evaluation, "
        "rendering and figures excluded)",
    ]
    full = timing.get("full_run")
    if resumed and full:
        lines.append(f"- the invocation that ran every cell took {full['wall_s']:.0f} s "
                     f"({full['wall_s'] / 60:.1f} min), load average {full['load_avg_start']} -> "
                     f"{full['load_avg_end']}")
    env = timing.get("environment")
    if env:
        # the last digits depend on these, so a rerun elsewhere can be compared with this one
        lines.append(f"- software and CPU: {environment_text(env)}")
        trained_on = (full or {}).get("environment")
        if resumed and trained_on and trained_on != env:
            lines.append(f"- the cells were trained on another set-up: {environment_text(trained_on)}")
    return lines
