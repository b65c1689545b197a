"""The package's module boundaries: no module reaches into another's private names."""

import ast
from pathlib import Path

import grmc_plugin

PACKAGE = Path(grmc_plugin.__file__).parent


def _private_imports(source: str, module: str) -> list[str]:
    """``module.name`` for every ``from grmc_plugin... import _name`` in ``source``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "grmc_plugin":
            found += [f"{node.module}.{a.name}" for a in node.names
                      if a.name.startswith("_") and not a.name.startswith("__") and node.module != module]
    return found


def test_the_scan_finds_a_private_import():
    bad = "from grmc_plugin.experiments.cells import _hidden\nfrom grmc_plugin.io import write_csv\n"
    assert _private_imports(bad, "grmc_plugin.experiments.grid") == ["grmc_plugin.experiments.cells._hidden"]


def test_no_module_imports_another_modules_private_names():
    offenders = []
    for path in sorted(PACKAGE.rglob("*.py")):
        module = ".".join(("grmc_plugin", *path.relative_to(PACKAGE).with_suffix("").parts)).removesuffix(".__init__")
        offenders += [f"{path.relative_to(PACKAGE.parent)}: {name}" for name in
                      _private_imports(path.read_text(encoding="utf-8"), module)]
    assert not offenders, "a shared helper belongs public in the module that owns it:\n" + "\n".join(offenders)
