"""The documentation stays honest: links resolve, commands and snippets parse, the README stays short.

Each check is a function that returns what is wrong, run once on the real files and once on a
small broken example, so that a check that cannot fail is noticed.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import re
import shlex
import tomllib
from pathlib import Path
from urllib.parse import unquote

import pytest
import yaml
from helpers import load_script
from PIL import Image

from grmc_plugin import __version__
from grmc_plugin.cli import build_parser
from grmc_plugin.registry import list_methods

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
CONTRIBUTING = ROOT / "CONTRIBUTING.md"
DOCS = ROOT / "docs"
#: every markdown file whose links must resolve
LINKED = [README, CONTRIBUTING, ROOT / "CHANGELOG.md", ROOT / "benchmarks" / "README.md", *sorted(DOCS.rglob("*.md"))]
#: the user documents whose commands and snippets must run as written (study records keep theirs as measured)
LIVE = [README, CONTRIBUTING, *sorted(DOCS.glob("*.md"))]
MAX_README_LINES = 250
MAX_FIGURE_BYTES = 200 * 1024
FIGURES_SCRIPT = ROOT / "benchmarks" / "readme_figures.py"

FENCE = re.compile(r"^(?P<fence>```|~~~)(?P<lang>[\w+-]*)[^\n]*\n(?P<body>.*?)^(?P=fence)[ \t]*$", re.M | re.S)
INLINE_CODE = re.compile(r"(`+)(?:(?!\1).)+?\1", re.S)
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?(?P<target>[^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE = re.compile(r"^ {0,3}\[[^\]]+\]:[ \t]*<?(?P<target>[^\s>]+)>?(?:[ \t]+\"[^\"]*\")?[ \t]*$", re.M)
HTML = re.compile(r"<(?:img|a|source)\b[^>]*?\b(?:src|href|srcset)=\"(?P<target>[^\"]+)\"", re.I)
SCHEME = re.compile(r"^[a-z][a-z0-9+.-]*:", re.I)
HEX = re.compile(r"\b[0-9a-f]{7,40}\b")
URL = re.compile(r"https?://\S+")


# --------------------------------------------------------------------------- helpers
def _blank(match: re.Match) -> str:
    return "\n" * match.group(0).count("\n")  # keep line numbers


def prose(text: str) -> str:
    """``text`` without fenced code blocks and inline code spans."""
    return INLINE_CODE.sub("", FENCE.sub(_blank, text))


def code_blocks(text: str, *langs: str) -> list[str]:
    return [m.group("body") for m in FENCE.finditer(text) if m.group("lang").lower() in langs]


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped (not ``-`` or ``_``), spaces to ``-``."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip())  # a link in a heading anchors its text
    return re.sub(r"[^\w\- ]", "", text.lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    found, seen = set(), {}
    for line in FENCE.sub(_blank, path.read_text(encoding="utf-8")).splitlines():
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            base = slug(m.group(1).replace("`", ""))
            n = seen.get(base, 0)
            seen[base] = n + 1
            found.add(base if n == 0 else f"{base}-{n}")
    return found


def link_targets(text: str) -> list[str]:
    body = prose(text)
    return [m.group("target") for pattern in (LINK, REFERENCE, HTML) for m in pattern.finditer(body)]


def broken_links(path: Path) -> list[str]:
    """Every relative link or image of ``path`` whose file (or markdown heading) does not exist."""
    bad = []
    for target in link_targets(path.read_text(encoding="utf-8")):
        if SCHEME.match(target) or target.startswith("//"):
            continue
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / unquote(file_part)).resolve() if file_part else path
        if not dest.exists():
            bad.append(f"{path.name}: {target} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            bad.append(f"{path.name}: {target} (no heading #{anchor} in {dest.name})")
    return bad


def command_lines(text: str) -> list[list[str]]:
    """The argv after ``grmc`` of every command in the shell blocks of ``text``."""
    commands = []
    for block in code_blocks(text, "bash", "sh", "shell", "console"):
        for line in block.replace("\\\n", " ").splitlines():
            tokens = shlex.split(line, comments=True)
            segment: list[str] = []
            for token in [*tokens, "&&"]:
                if token in ("&&", "||", ";", "|"):
                    at = next((i for i, t in enumerate(segment) if Path(t).name == "grmc"), None)
                    if at is not None:
                        commands.append(segment[at + 1:])
                    segment = []
                else:
                    segment.append(token)
    return commands


def _subparser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def bad_commands(text: str) -> list[str]:
    """Each ``grmc`` command line that the real parser rejects, or that spells a flag it lacks."""
    bad = []
    for argv in command_lines(text):
        line = "grmc " + " ".join(argv)
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit:
            bad.append(f"{line}: rejected by the parser")
            continue
        known = {s for a in parser._actions for s in a.option_strings}
        known |= {s for a in _subparser(parser, args.command)._actions for s in a.option_strings}
        # argparse accepts a prefix of a flag; the docs must spell the flag itself
        bad += [f"{line}: no flag {flag}" for flag in (t.split("=")[0] for t in argv if t.startswith("--"))
                if flag not in known]
    return bad


def bad_python(text: str) -> list[str]:
    """Each python block that does not parse, or imports a ``grmc_plugin`` name that does not exist."""
    bad = []
    for block in code_blocks(text, "python", "py"):
        try:
            tree = ast.parse(block)
        except SyntaxError as err:
            bad.append(f"does not parse: {err}\n{block}")
            continue
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "grmc_plugin":
                module = importlib.import_module(node.module)
                bad += [f"from {node.module} import {a.name}: no such name" for a in node.names
                        if not hasattr(module, a.name)]
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] == "grmc_plugin":
                        importlib.import_module(alias.name)
    return bad


def commit_hashes(text: str) -> list[str]:
    """Tokens that read as a commit: 7-40 hex digits with a digit and a letter, outside URLs."""
    return [t for t in HEX.findall(URL.sub(" ", text)) if re.search(r"\d", t) and re.search(r"[a-f]", t)]


# --------------------------------------------------------------------------- the checks can fail
def test_the_checks_find_what_is_broken(tmp_path):
    (tmp_path / "there.md").write_text("# A heading\n")
    page = tmp_path / "page.md"
    page.write_text(
        "# Page\n[ok](there.md#a-heading) [gone](missing.md) ![img](fig.png) [bad anchor](there.md#nope)\n"
        "[web](https://example.org/x.md) `[code](ignored.md)`\n\n```bash\n[not a link](x.md)\n"
        "grmc demo --tiny --no-such-flag\ngrmc pretrain --arc resnet18   # a prefix argparse would accept\n"
        "grmc demo --tiny\n```\n\n```python\nfrom grmc_plugin import NoSuchThing\n```\n"
        "```python\ndef broken(:\n```\n\nA paragraph\n[+0.02]: is prose, not a definition\n\n[ref]: gone.md\n")
    text = page.read_text()
    assert broken_links(page) == ["page.md: missing.md (no such file)", "page.md: fig.png (no such file)",
                                  "page.md: there.md#nope (no heading #nope in there.md)",
                                  "page.md: gone.md (no such file)"]
    assert command_lines(text) == [["demo", "--tiny", "--no-such-flag"], ["pretrain", "--arc", "resnet18"],
                                   ["demo", "--tiny"]]
    assert bad_commands(text) == ["grmc demo --tiny --no-such-flag: rejected by the parser",
                                  "grmc pretrain --arc resnet18: no flag --arc"]
    problems = bad_python(text)
    assert len(problems) == 2 and "NoSuchThing" in problems[0] and "does not parse" in problems[1]
    assert commit_hashes("on 1d85522, see https://github.com/x/y/commit/abc1234def, deadbeef") == ["1d85522"]
    assert slug("Fine-tune on your own camera's data") == "fine-tune-on-your-own-cameras-data"
    assert slug("`grmc benchmark`") == "grmc-benchmark"


# --------------------------------------------------------------------------- the real documents
@pytest.mark.parametrize("path", LINKED, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_and_image_resolves(path):
    assert not broken_links(path), "\n".join(broken_links(path))


@pytest.mark.parametrize("path", LIVE, ids=lambda p: str(p.relative_to(ROOT)))
def test_grmc_commands_parse_with_the_real_flags(path):
    text = path.read_text(encoding="utf-8")
    assert not bad_commands(text), "\n".join(bad_commands(text))


@pytest.mark.parametrize("path", LIVE, ids=lambda p: str(p.relative_to(ROOT)))
def test_python_yaml_and_toml_snippets_parse(path):
    text = path.read_text(encoding="utf-8")
    assert not bad_python(text), "\n".join(bad_python(text))
    for block in code_blocks(text, "yaml", "yml"):
        yaml.safe_load(block)
    for block in code_blocks(text, "toml"):
        tomllib.loads(block)


def test_the_readme_quickstart_has_commands_and_code():
    text = README.read_text(encoding="utf-8")
    commands = [argv[0] for argv in command_lines(text)]
    for needed in ("demo", "pretrain", "finetune", "evaluate", "predict"):
        assert needed in commands, f"the README shows no `grmc {needed}`"
    assert "pretrained_cfg_overlay=dict(file=" in text and "GradMoCo(" in text


def test_the_readme_is_short():
    lines = README.read_text(encoding="utf-8").count("\n")
    assert lines <= MAX_README_LINES, f"README.md has {lines} lines; the rest belongs in docs/"


def test_the_readme_names_no_commit_hash_tracker_issue_or_machine_story():
    text = README.read_text(encoding="utf-8")
    assert not commit_hashes(text), f"commit hashes in README.md: {commit_hashes(text)}"
    assert not re.search(r"\bissues?\s+#?\d+|(?<![\w/])#\d+\b", URL.sub(" ", text), re.I), "a tracker issue number"
    assert not re.search(r"\b(this|previous|current) VM\b", text, re.I), "a VM narrative: it belongs in docs/"


def test_the_readme_sections_come_in_order():
    headings = [line[3:].strip() for line in prose(README.read_text(encoding="utf-8")).splitlines()
                if line.startswith("## ")]
    order = ["Install", "Quickstart", "Use the encoder", "Results", "The CPU demo", "Data formats", "Methods",
             "Configs", "Multi-GPU", "Differences from the paper", "Extending", "Development", "Citation"]
    positions = [next((i for i, h in enumerate(headings) if h.startswith(name)), None) for name in order]
    assert None not in positions, dict(zip(order, positions))
    assert positions == sorted(positions), headings


def test_the_readme_keeps_the_two_command_set_up_and_the_ci_test_command():
    text = README.read_text(encoding="utf-8")
    assert ".venv/bin/grmc demo" in text
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    ci_pytest = next(line for line in ci.splitlines() if "-m pytest" in line and not line.startswith("#"))
    readme_pytest = next(line for line in text.splitlines() if "-m pytest" in line and '".[test]"' in line)

    def pytest_args(line: str) -> list[str]:
        tokens = shlex.split(line)
        return tokens[tokens.index("pytest") + 1:]

    assert pytest_args(readme_pytest) == pytest_args(ci_pytest), (readme_pytest, ci_pytest)


def test_the_readme_marks_what_a_fresh_run_replaces():
    text = README.read_text(encoding="utf-8")
    for name in ("results", "demo-time"):
        start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
        assert text.count(start) == text.count(end) == 1 and text.index(start) < text.index(end), name


def test_the_readme_lists_every_registered_method():
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## Methods"):]
    section = section[:section.index("\n## ", 1)]
    missing = [name for name in list_methods() if f"`{name}`" not in section]
    assert not missing, f"methods missing from the README's Methods table: {missing}"


def test_every_document_is_one_click_from_the_readme():
    linked = {(README.parent / unquote(t.partition("#")[0])).resolve()
              for t in link_targets(README.read_text(encoding="utf-8")) if not SCHEME.match(t)}
    expected = [*DOCS.glob("*.md"), DOCS / "studies" / "README.md", CONTRIBUTING, ROOT / "CHANGELOG.md",
                ROOT / "benchmarks" / "README.md"]
    missing = [str(p.relative_to(ROOT)) for p in expected if p.resolve() not in linked]
    assert not missing, f"not linked from README.md: {missing}"
    index = DOCS / "studies" / "README.md"
    listed = {(index.parent / unquote(t.partition("#")[0])).resolve()
              for t in link_targets(index.read_text(encoding="utf-8")) if not SCHEME.match(t)}
    unlisted = [p.name for p in (DOCS / "studies").glob("*.md") if p != index and p.resolve() not in listed]
    assert not unlisted, f"studies not listed in docs/studies/README.md: {unlisted}"


def test_the_readme_figures_are_committed_pngs_of_at_most_200_kb():
    images = [t for t in link_targets(README.read_text(encoding="utf-8")) if t.lower().endswith(".png")]
    assert {"docs/figures/readme-label-efficiency.png", "docs/figures/readme-predictions.png"} <= set(images)
    for target in images:
        size = (ROOT / target).stat().st_size
        assert size <= MAX_FIGURE_BYTES, f"{target}: {size / 1024:.0f} KB"


def test_the_changelog_has_an_empty_unreleased_and_this_version_dated():
    text = (ROOT / "CHANGELOG.md").read_text(encoding="utf-8")
    versions = re.findall(r"^## \[([^\]]+)\](?: - (\d{4}-\d{2}-\d{2}))?$", text, re.M)
    assert versions[0] == ("Unreleased", "")
    assert versions[1][0] == __version__ and versions[1][1], versions[:2]


# --------------------------------------------------------------------------- benchmarks/readme_figures.py
def _png(path: Path, size: tuple[int, int], seed: int) -> None:
    import numpy as np

    rng = np.random.default_rng(seed)
    pixels = rng.integers(0, 256, (size[1], size[0], 4), dtype=np.uint8)
    pixels[..., 3] = 255
    pixels[: size[1] // 2] = (255, 255, 255, 0)  # a transparent half, as matplotlib saves a figure's margins
    Image.fromarray(pixels, "RGBA").save(path)


def _fake_run(root: Path) -> Path:
    report = root / "run" / "report"
    report.mkdir(parents=True)
    _png(report / "label_efficiency_d1.png", (600, 400), 0)
    _png(report / "fig4_predictions.png", (700, 560), 1)
    return root / "run"


def test_readme_figures_copies_both_figures_under_the_size_limit(tmp_path, capsys):
    script = load_script(FIGURES_SCRIPT)
    run = _fake_run(tmp_path)
    out = tmp_path / "figures"
    assert script.main([str(run), "--out-dir", str(out), "--max-kb", "40"]) == 0
    printed = capsys.readouterr().out.splitlines()
    for name in ("readme-label-efficiency.png", "readme-predictions.png"):
        path = out / name
        assert path.stat().st_size <= 40 * 1024
        with Image.open(path) as image:
            assert image.format == "PNG" and image.mode == "P"
            assert image.size[0] < 700 and image.getpixel((0, 0)) == image.getpixel((1, 0))  # shrunk; white margin
        assert any(line.startswith(str(path)) for line in printed)
    assert not list(out.glob("*.tmp"))
    # the report folder itself works as well, and a figure under the limit keeps its size
    assert script.main([str(run / "report"), "--out-dir", str(out), "--max-kb", "4000"]) == 0
    with Image.open(out / "readme-predictions.png") as image:
        assert image.size == (700, 560)


def test_readme_figures_names_the_missing_figure_and_writes_nothing(tmp_path, capsys):
    script = load_script(FIGURES_SCRIPT)
    run = _fake_run(tmp_path)
    (run / "report" / "fig4_predictions.png").unlink()
    out = tmp_path / "figures"
    assert script.main([str(run), "--out-dir", str(out)]) == 2
    err = capsys.readouterr().err
    assert "fig4_predictions.png" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
