"""The demo's report: its figures (Figs. 3-5 of the paper, the label-efficiency and training curves) and index.

Split from :mod:`~grmc_plugin.experiments.demo`, which runs the cells and
calls :func:`demo_figures` once they are all finished.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from grmc_plugin.depth import predict_depth
from grmc_plugin.encoders import build_encoder
from grmc_plugin.experiments.cells import cached_synthetic
from grmc_plugin.finetuning import load_depth_model
from grmc_plugin.report import (
    plot_first_layer_kernels,
    plot_gradient_field,
    plot_label_efficiency,
    plot_predictions,
    plot_training_curves,
    write_report_index,
)
from grmc_plugin.report.curves import latest_metrics_csv

if TYPE_CHECKING:  # pragma: no cover
    from grmc_plugin.experiments.demo_settings import DemoSettings


def write_demo_index(report: Path, markdown: str, figures: Mapping[str, Path], notes: str) -> Path:
    return write_report_index(report, title="grmc demo: gradient-field MoCo vs MoCo vs random initialisation",
                              tables_markdown=markdown, figures=figures, notes=notes)


def demo_figures(s: DemoSettings, report: Path, encoders: Mapping[tuple[str, int], str],
                 pretrain_dirs: Mapping[tuple[str, int], Path], results: Sequence[Mapping[str, Any]], eval_set: Any,
                 out: Path) -> dict[str, Path]:

    figures: dict[str, Path] = {}
    # Fig. 3 on a larger render of the first pretraining scene, so the edges are visible.
    scene = cached_synthetic(1, (240, 320), split="unlabeled", load_depth=False)[0]["rgb"]
    figures["Fig. 3: image, Sobel magnitude, Canny mask and gradient field (the GRMC key)"] = plot_gradient_field(
        scene, report / "fig3_gradient_field.png")

    # each init at the largest budget it was fine-tuned at, where it learned most from the labels
    seed0, pseed0 = s.seeds[0], s.pretrain_seed_for(s.seeds[0])
    budgets = {m: s.largest_budget_of(m) for m in s.methods}
    ckpts = {m: out / "finetune" / m / f"labels{n}" / f"seed{seed0}" / "checkpoints" / "last.ckpt"
             for m, n in budgets.items()}
    models = {m: load_depth_model(p) for m, p in ckpts.items() if p.is_file()}

    kernels: dict[str, Any] = {}
    for method in s.pretrain_methods:
        kernels[f"{method}: after pretraining"] = build_encoder(encoders[method, pseed0]).encoder
        if method in models:
            kernels[f"{method}: after fine-tuning ({budgets[method]} labels)"] = models[method].net
    if "random" in models:
        kernels[f"random: after fine-tuning ({budgets['random']} labels)"] = models["random"].net
    figures["Fig. 5: first-layer kernels after pretraining and after fine-tuning"] = plot_first_layer_kernels(
        kernels, report / "fig5_kernels.png")

    picks = list(range(min(4, len(eval_set))))
    samples = [eval_set[i] for i in picks]
    preds = {f"{m} ({budgets[m]} labels)": [predict_depth(model, smp["rgb"]) for smp in samples]
             for m, model in models.items()}
    figures[f"Fig. 4: RGB, ground truth and predictions (each init at its largest budget, seed {seed0})"] = plot_predictions(
        [smp["rgb"] for smp in samples], [np.where(smp["mask"], smp["depth"], 0.0) for smp in samples], preds,
        report / "fig4_predictions.png", names=[smp["name"].rsplit("/", 1)[-1] for smp in samples])
    figures.update(_demo_curves(s, report, pretrain_dirs, results, out))
    return figures


def _demo_curves(s: DemoSettings, report: Path, pretrain_dirs: Mapping[tuple[str, int], Path],
                 results: Sequence[Mapping[str, Any]], out: Path) -> dict[str, Path]:
    """Label efficiency, pretraining (loss, similarities, probe) and fine-tuning validation curves."""

    figures: dict[str, Path] = {}
    curves: dict[str, dict[float, list[float]]] = {}
    for r in results:  # and the image-blind prior, the floor every init must leave to use the image
        if r.get("protocol", "finetune") in ("finetune", "prior"):
            curves.setdefault(r["method"], {}).setdefault(r["fraction"], []).append(r["d1"])
    figures["Label efficiency: d1 against the fraction of labelled training scenes"] = plot_label_efficiency(
        curves, report / "label_efficiency_d1.png", metric="d1")

    pseed0 = s.pretrain_seeds[0]
    logs = {m: p for m in s.pretrain_methods if (p := latest_metrics_csv(pretrain_dirs[m, pseed0])) is not None}
    title = (f"Pretraining (seed {pseed0}): contrastive loss, online depth probe d1 (frozen encoder, validation "
             "scenes) and positive / negative similarity")
    with contextlib.suppress(ValueError):  # too few logged steps (tiny runs): no curve to draw
        if logs:
            figures[title] = plot_training_curves(logs, report / "pretraining_curves.png",
                                                  keys=("train/loss", "probe/d1"))
    for protocol in s.protocols:
        n = s.figure_budget if protocol == "finetune" else s.labels[0]  # the frozen readout runs the smallest only
        runs = {m: out / protocol / m / f"labels{n}" / f"seed{s.seeds[0]}"
                for m in dict.fromkeys((*s.curve_methods, *s.smallest_only_methods))}
        logs = {m: p for m, d in runs.items() if (p := latest_metrics_csv(d)) is not None}
        with contextlib.suppress(ValueError):
            if logs:
                figures[f"Fine-tuning ({protocol}, {n} labels, seed {s.seeds[0]}): validation d1 and "
                        "training loss"] = plot_training_curves(logs, report / f"{protocol}_curves.png",
                                                                keys=("val/d1", "train/loss"), similarity=False)
    return figures
