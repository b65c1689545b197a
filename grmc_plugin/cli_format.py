"""How every ``grmc`` subcommand shows its help: defaults read off the settings they set, and examples.

The flags of ``grmc pretrain`` / ``finetune`` / ``benchmark`` / ``demo`` have
no argparse defaults (``None`` or suppressed), because a flag given must be
told apart from one left out: the config file and the presets sit between the
defaults and the flags. So argparse's own ``ArgumentDefaultsHelpFormatter``
would show nothing. :func:`show_defaults` instead copies each flag's default
from the dataclass or constructor that owns the setting onto the parsed
action, and :class:`HelpFormatter` prints it: the help cannot drift from the
code's defaults.

    >>> import argparse
    >>> p = argparse.ArgumentParser(prog="demo", formatter_class=HelpFormatter, epilog="example:\\n  demo --seed 3")
    >>> _ = p.add_argument("--seed", type=int, help="random seed")
    >>> show_defaults(p, {"seed": 0})
    >>> "random seed (default: 0)" in p.format_help(), "  demo --seed 3" in p.format_help()
    (True, True)
"""

from __future__ import annotations

import argparse
import textwrap
from typing import Any, Mapping

__all__ = ["HelpFormatter", "show_defaults", "shown_default", "examples"]


def shown_default(value: Any) -> str | None:
    """A default as the help prints it; ``None`` (nothing to show) for an unset or empty one."""
    if value is None or value == () or value == [] or value is argparse.SUPPRESS:
        return None
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, (list, tuple)):
        return " ".join(str(v) for v in value)
    return str(value)


def show_defaults(parser: argparse.ArgumentParser, defaults: Mapping[str, Any],
                  presets: Mapping[str, Mapping[str, Any]] | None = None) -> None:
    """Attach ``defaults[action.dest]`` to each of ``parser``'s flags for :class:`HelpFormatter`.

    ``presets`` maps a preset's flag (``"--profile cpu"``) to its settings:
    where one differs from the default, the help shows it beside the default.
    """
    for action in parser._actions:  # argparse's only public view of a parser's arguments
        if action.dest not in defaults or action.nargs == 0:  # a switch's off/on says nothing
            continue
        default = shown_default(defaults[action.dest])
        parts = [f"default: {default}"] if default is not None else []
        for flag, values in (presets or {}).items():
            own = flag.split()[0].lstrip("-").replace("-", "_") == action.dest  # the preset's own switch
            if not own and action.dest in values and values[action.dest] != defaults[action.dest]:
                parts.append(f"{flag}: {shown_default(values[action.dest]) or 'unset'}")
        action.shown_default = "; ".join(parts) or None  # type: ignore[attr-defined]


def examples(*lines: str) -> str:
    """An epilog of example command lines (each one real: a test parses every one)."""
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the epilog's example lines as written and appends ``(default: X)`` from :func:`show_defaults`."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        # descriptions wrap as usual; indented lines (the example commands) stay as written
        lines = []
        for line in text.splitlines():
            lines.append(indent + line if line.startswith(" ") or not line else
                         textwrap.fill(line, width, initial_indent=indent, subsequent_indent=indent))
        return "\n".join(lines)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if hasattr(action, "shown_default"):
            shown = action.shown_default
        else:  # a real argparse default; a switch's False says nothing
            value = None if action.nargs == 0 else shown_default(action.default)
            shown = None if value is None else f"default: {value}"
        if shown and "(default" not in text:
            # argparse %-formats help strings: a literal % in a default must not start a conversion
            text += f" ({shown.replace('%', '%%')})"
        return text
