"""Which way imports go between the emulator, the dialect and the commander's link.

The rule is written in ``commander/dialect/__init__.py``: the emulator (``sitl``) may use
``commander.dialect`` (what both ends of the link speak) and ``commander.params`` (the
standard-library declaration helper) and nothing else of ``commander``; the link
(``commander.link``) never imports the emulator; the dialect imports nothing of
``commander`` outside itself. Each check imports the modules in a fresh interpreter, so
what the test process loaded before cannot hide an import.
"""

from __future__ import annotations

import ast
import json
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import pytest

import commander
import commander.dialect
import commander.link
import sitl

ROOT = Path(__file__).resolve().parent.parent


def modules_of(package) -> list[str]:
    """Every module of ``package`` (``__main__`` aside: importing it runs the program)."""
    found = [package.__name__]
    for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
        if not info.name.endswith(".__main__"):
            found.append(info.name)
    return found


def loaded_after_import(names: list[str]) -> set[str]:
    """The modules a fresh interpreter holds after importing ``names``."""
    code = ("import importlib, json, sys\n"
            f"for name in {names!r}:\n"
            "    importlib.import_module(name)\n"
            "print(json.dumps(sorted(sys.modules)))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, check=True, timeout=120)
    return set(json.loads(out.stdout))


def test_the_walk_finds_the_modules_that_matter():
    assert {"sitl.fleet", "sitl.autopilot", "sitl.cli", "sitl.physics"} <= set(modules_of(sitl))
    assert {"commander.link.protocol", "commander.link.transport"} \
        <= set(modules_of(commander.link))


def test_the_emulator_loads_only_the_dialect_and_params_of_the_commander():
    loaded = loaded_after_import(modules_of(sitl))
    ours = {m for m in loaded if m.split(".")[0] == "commander"}
    allowed = {m for m in ours if m in ("commander", "commander.params")
               or m == "commander.dialect" or m.startswith("commander.dialect.")}
    assert ours == allowed, f"the emulator imports {sorted(ours - allowed)}"
    assert "commander.dialect.codec" in ours  # the check sees what the emulator does load
    # The game's compiled kernels are the commander's (not loaded above); numba itself only
    # for the emulator's own compiled physics.
    if "numba" in {m.split(".")[0] for m in loaded}:
        assert "sitl.physics_kernel" in loaded


@pytest.mark.parametrize("package", [commander.link, commander.dialect],
                         ids=lambda p: p.__name__)
def test_the_link_and_the_dialect_load_nothing_of_the_emulator(package):
    loaded = loaded_after_import(modules_of(package))
    assert not {m for m in loaded if m.split(".")[0] == "sitl"}
    if package is commander.dialect:
        ours = {m for m in loaded if m.split(".")[0] == "commander"}
        assert ours <= {"commander", *modules_of(commander.dialect)}


def _layout_rows() -> dict[str, int]:
    """Row of each top-level module of ``commander`` in its package docstring's layout."""
    rows: dict[str, int] = {}
    for line in (commander.__doc__ or "").splitlines():
        if re.match(r"    \w+(\.py|/)", line):
            names = re.findall(r"(\w+)(?:\.py|/)", line.strip().split("  ")[0])
            rows.update({name: len(set(rows.values())) for name in names})
    return rows


def _imported_tops(path: Path, parts: tuple[str, ...]) -> list[tuple[int, str]]:
    """(line, top-level commander module) of every import in a file of the package."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = list(parts[:len(parts) - node.level]) + ([node.module] if node.module else [])
            tops = [base[0]] if base else [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("commander."):
            tops = [node.module.split(".")[1]]
        elif isinstance(node, ast.Import):
            tops = [a.name.split(".")[1] for a in node.names if a.name.startswith("commander.")]
        else:
            continue
        found.extend((node.lineno, t) for t in tops)
    return found


def test_every_module_sits_in_the_layout_and_imports_only_from_above():
    """``commander/__init__.py`` lists each module's room; a module imports only from the
    rows above its own (lazy imports inside functions included)."""
    rows = _layout_rows()
    package = ROOT / "commander"
    tops = {p.stem for p in package.glob("*.py") if p.stem != "__init__"} | {
        p.name for p in package.iterdir() if (p / "__init__.py").exists()}
    assert tops - rows.keys() == set(), "add the module to the layout in commander/__init__.py"
    upward = []
    for path in package.rglob("*.py"):
        parts = path.relative_to(package).parts
        me = parts[0].removesuffix(".py")
        if me == "__init__":
            continue
        upward += [f"{path.relative_to(ROOT)}:{line}: {me} imports {top}"
                   for line, top in _imported_tops(path, parts)
                   if top in rows and top != me and rows[top] > rows[me]]
    assert upward == []
