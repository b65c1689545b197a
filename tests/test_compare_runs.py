"""``benchmarks/compare_runs.py``: cells of two demo runs paired by fine-tuning seed, refused when not comparable."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import load_script

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "compare_runs.py"


def _module():
    return load_script(SCRIPT)


def _run(root: Path, name: str, d1: dict[tuple[str, str], list[float]], **settings) -> Path:
    """A results.json as grmc demo writes it (its 'results' rows and 'settings'), under NAME/report/."""
    from dataclasses import asdict

    from grmc_plugin.experiments.demo import DemoSettings

    # two pretraining seeds unless told otherwise, so that a run with one is another set-up
    s = {**json.loads(json.dumps(asdict(DemoSettings(labels=(100,), pretrain_seeds=(0, 1)).resolved()))), **settings}
    rows = [dict(method=m, protocol=p, labels=100, seed=k, d1=v, rel=0.4 - v / 10, pretrain_seed=None)
            for (m, p), values in d1.items() for k, v in enumerate(values)]
    out = root / name / "report"
    out.mkdir(parents=True)
    (out / "results.json").write_text(json.dumps({"results": rows, "settings": s, "timing": {}, "verdict": {}}))
    return root / name


def test_pairs_by_seed_across_runs_and_says_no_significant_difference(tmp_path, capsys):
    cr = _module()
    a = _run(tmp_path, "a", {("grmc", "finetune"): [0.50, 0.52, 0.49, 0.51, 0.50], ("grmc", "frozen"): [0.4] * 5})
    b = _run(tmp_path, "b", {("random", "finetune"): [0.47, 0.48, 0.46, 0.49, 0.47]})
    lines = cr.compare(f"{a}:grmc", f"{b}:random", metrics=["d1"])
    # diffs 0.03 0.04 0.03 0.02 0.03: mean +0.030, t interval [+0.021, +0.039] (sd 0.0071, t 2.776), 5 of 5
    assert lines == [f"100 labels, seeds 0, 1, 2, 3, 4: grmc ({a}, finetune) is significantly better than random "
                     f"({b}, finetune) in d1 (grmc ({a}, finetune) - random ({b}, finetune) d1 = +0.030 [95 % CI "
                     f"+0.021, +0.039], 5 of 5 seeds higher for grmc ({a}, finetune))"]
    frozen = cr.compare(f"{a}/report/results.json:grmc:frozen", f"{b}:random", labels=100, metrics=["d1"])[0]
    assert f"grmc ({a}/report/results.json, frozen) is significantly worse" in frozen
    # other pretraining seeds are allowed (one long pretraining against two short ones), and said
    single = _run(tmp_path, "single", {("random", "finetune"): [0.47, 0.48, 0.46, 0.49, 0.47]}, pretrain_seeds=[0])
    note, verdict = cr.compare(f"{a}:grmc", f"{single}:random", metrics=["d1"])
    assert note.startswith("note: the runs pretrained with seeds [0, 1] and [0]") and "+0.030" in verdict
    # an init against the demo's image-blind prior (rows with protocol "prior"), in the same run
    with_prior = _run(tmp_path, "p", {("grmc", "finetune"): [0.50, 0.52, 0.49, 0.51, 0.50],
                                      ("prior", "prior"): [0.47, 0.48, 0.46, 0.49, 0.47]})
    assert "d1 = +0.030 [95 % CI +0.021, +0.039]" in cr.compare(f"{with_prior}:grmc", f"{with_prior}:prior",
                                                                metrics=["d1"])[0]
    noisy = _run(tmp_path, "c", {("random", "finetune"): [0.40, 0.60, 0.45, 0.55, 0.50]})
    assert cr.compare(f"{a}:grmc", f"{noisy}:random", metrics=["d1"])[0].startswith(
        "100 labels, seeds 0, 1, 2, 3, 4: no significant difference")
    assert cr.main([f"{a}:grmc", f"{b}:random"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 2 and " d1 = " in out[0] and " rel = " in out[1]


def test_parse_cell_splits_from_the_right():
    cr = _module()
    assert cr.parse_cell("runs/x:grmc") == ("runs/x", "grmc", "finetune")
    assert cr.parse_cell("runs/x:grmc:frozen") == ("runs/x", "grmc", "frozen")
    assert cr.parse_cell("C:/runs/x:moco") == ("C:/runs/x", "moco", "finetune")
    assert cr.parse_cell("runs/x:prior") == ("runs/x", "prior", "prior")  # its rows have no protocol
    for bad in ("runs/x", ":grmc", "runs/x:"):
        with pytest.raises(cr.CompareError, match="RUN:METHOD"):
            cr.parse_cell(bad)


def test_refuses_runs_that_are_not_comparable_naming_the_file(tmp_path, capsys):
    cr = _module()
    a = _run(tmp_path, "a", {("grmc", "finetune"): [0.5] * 5})
    other = _run(tmp_path, "test", {("random", "finetune"): [0.5] * 5}, eval_split="validation")
    with pytest.raises(cr.CompareError, match="eval_split is 'test' and 'validation'"):
        cr.compare(f"{a}:grmc", f"{other}:random")
    # the validation scenes live in the finetune section now; a run written with the flat key compares alike
    flat = {k: v for k, v in json.loads((a / "report" / "results.json").read_text())["settings"].items()}
    old = _run(tmp_path, "old", {("random", "finetune"): [0.4] * 5}, val_images=32,
               finetune={k: v for k, v in flat["finetune"].items() if k != "data"})
    assert cr.compare(f"{a}:grmc", f"{old}:random")
    fewer = _run(tmp_path, "fewer", {("random", "finetune"): [0.4] * 5},
                 finetune={**flat["finetune"], "data": {**flat["finetune"]["data"], "val_images": 8}})
    with pytest.raises(cr.CompareError, match="finetune.data.val_images is 32 and 8"):
        cr.compare(f"{a}:grmc", f"{fewer}:random")
    with pytest.raises(cr.CompareError, match=r"no moco / finetune cells with 100 labels; it has grmc / finetune"):
        cr.compare(f"{a}:moco", f"{a}:grmc")
    with pytest.raises(cr.CompareError, match="no such file"):
        cr.compare(f"{tmp_path / 'nothing'}:grmc", f"{a}:grmc")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(cr.CompareError, match="bad.json: cannot read it as JSON"):
        cr.compare(f"{tmp_path / 'bad.json'}:grmc", f"{a}:grmc")
    assert cr.main([f"{a}:grmc", f"{other}:random"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("compare_runs: error: ") and "Traceback" not in err
