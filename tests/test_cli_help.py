"""``grmc ... --help``: every flag explained, defaults read off the code, real examples, no run times."""

from __future__ import annotations

import argparse
import dataclasses
import re
import shlex

import pytest

from grmc_plugin import __version__
from grmc_plugin.cli import FINETUNE_FLAGS, PRETRAIN_FLAGS, build_parser, flag_defaults, main
from grmc_plugin.cli_format import shown_default
from grmc_plugin.config import FinetuneConfig, PretrainConfig
from grmc_plugin.experiments.benchmark import BenchmarkSettings
from grmc_plugin.experiments.demo_settings import DemoSettings


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


SUBCOMMANDS = sorted(_subcommands())


@pytest.mark.parametrize("name", SUBCOMMANDS)
def test_every_flag_has_a_help_text(name):
    parser = _subcommands()[name]
    missing = [a.option_strings or a.dest for a in parser._actions if not (a.help or "").strip()]
    assert not missing, f"grmc {name}: flags without help: {missing}"


@pytest.mark.parametrize("name", SUBCOMMANDS)
def test_every_subcommand_has_examples_that_parse(name):
    parser = _subcommands()[name]
    lines = [line.strip() for line in (parser.epilog or "").splitlines() if line.startswith("  grmc ")]
    assert len(lines) >= 2, f"grmc {name}: the epilog needs two or three examples"
    for line in lines:
        argv = shlex.split(line)[1:]
        args = build_parser().parse_args(argv)  # an unknown flag or a missing value exits here
        assert args.command == name, line


@pytest.mark.parametrize("name", SUBCOMMANDS)
def test_help_states_no_run_times(name):
    text = _subcommands()[name].format_help()
    assert not re.search(r"\b\d+(\.\d+)?\s*(s|min|minutes|seconds|hours?)\b(?!\w)", text.replace("--", "")), text


@pytest.mark.parametrize("cls, table, name", [(PretrainConfig, PRETRAIN_FLAGS, "pretrain"),
                                              (FinetuneConfig, FINETUNE_FLAGS, "finetune")])
def test_run_commands_show_the_configs_own_defaults(cls, table, name):
    parser = _subcommands()[name]
    defaults = flag_defaults(cls().to_dict(), table)
    by_dest = {a.dest: a for a in parser._actions}
    checked = 0
    for flag, value in defaults.items():
        shown = shown_default(value)
        if shown is None:
            continue
        formatted = parser._get_formatter()._get_help_string(by_dest[flag])
        assert f"default: {shown}" in formatted, (flag, formatted)
        checked += 1
    assert checked >= 10
    # a flag in the table that the parser lacks would apply nothing: the table and the parser agree
    assert set(table) <= set(by_dest)


@pytest.mark.parametrize("cls, name", [(BenchmarkSettings, "benchmark"), (DemoSettings, "demo")])
def test_experiment_commands_show_the_settings_defaults(cls, name):
    from grmc_plugin.experiments import benchmark, demo_settings
    from grmc_plugin.experiments.commands import _section_default
    from grmc_plugin.experiments.presets import flag_values

    parser = _subcommands()[name]
    # by flag: --queue-size and --finetune-lr-schedule show keys of their sections; a finetune_model key
    # not given shows DepthModel's default, which every cell runs with
    sections = (benchmark if cls is BenchmarkSettings else demo_settings).SECTION_FLAGS
    defaults = flag_values(cls(), sections, _section_default)
    assert defaults["finetune_lr_schedule"] == ("constant" if cls is BenchmarkSettings else "cosine")
    assert defaults.get("decoder_width", 0.5) == 0.5 and defaults.get("encoder_lr_scale", 1.0) == 1.0
    checked = 0
    for action in parser._actions:
        if action.dest in defaults and action.nargs != 0 and shown_default(defaults[action.dest]) is not None:
            text = parser._get_formatter()._get_help_string(action)
            assert f"default: {shown_default(defaults[action.dest])}" in text, (action.dest, text)
            checked += 1
    assert checked >= 15


def test_benchmark_help_shows_the_cpu_profile_beside_the_default():
    parser = _subcommands()["benchmark"]
    seeds = next(a for a in parser._actions if a.dest == "seeds")
    cpu = BenchmarkSettings(profile="cpu").seeds
    assert f"--profile cpu: {shown_default(cpu)}" in parser._get_formatter()._get_help_string(seeds)


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"grmc_plugin {__version__}"


def test_benchmark_errors_name_a_flag_only_where_one_exists():
    from grmc_plugin.experiments.benchmark import WITHOUT_FLAG

    dests = {a.dest for a in _subcommands()["benchmark"]._actions}
    fields = {f.name for f in dataclasses.fields(BenchmarkSettings)}
    assert set(WITHOUT_FLAG) == fields - dests
