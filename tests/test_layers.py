"""One-way layers: every import between fleetwatch's packages goes down the table below, never up.

The imports of every module are read from its syntax tree — top-level, inside functions (lazy), under
``if TYPE_CHECKING`` — and so are module paths written as strings (``importlib`` tables such as the
backend table and the command table, ``find_spec``), since those are imports too.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# package → the packages it may import (besides itself). Bottom to top:
ALLOWED: dict[str, set[str]] = {
    "fleet": set(),  # the contract: keys, messages + codecs, reports, features, config, geometry, bus, sources
    "detector": {"fleet"},
    "store": {"fleet", "detector"},  # …but of the detector only what it caches the output of: STORE_USES
    "agents": {"fleet"},
    "monitor": {"fleet"},
    "fleetwatch": {"fleet", "detector", "store", "agents", "monitor"},  # the composition root
}
# the store extracts reference features and calibrates Δ exactly as the detector does, and caches both
STORE_USES = {"detector.features", "detector.calibrate", "detector.factory"}

MODULE_PATH = re.compile(rf"^(?:{'|'.join(ALLOWED)})(?:\.\w+)+(?::\w+)?$")


def is_module(dotted: str) -> bool:
    """A string that names one of our modules ("store.mcap_source"), not a config key ("detector.delta")."""
    path = ROOT.joinpath(*dotted.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, imported module) for every import in ``source``, relative ones resolved against ``module``."""
    out: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.append((node.lineno, name))
            # ``from fleet import bus`` imports the module fleet.bus
            out += [(node.lineno, f"{name}.{a.name}") for a in node.names if a.name != "*"]
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and MODULE_PATH.match(node.value) \
                and is_module(node.value.split(":")[0]):
            out.append((node.lineno, node.value.split(":")[0]))
    return out


def backward(module: str, imported: str) -> str | None:
    """Why ``module`` may not import ``imported``, or None when the table allows it."""
    mine, theirs = module.split(".")[0], imported.split(".")[0]
    if theirs not in ALLOWED or theirs == mine:
        return None  # the standard library, a third-party package, or the package itself
    if mine in ALLOWED and theirs not in ALLOWED[mine]:
        return f"{mine}/ may import only {sorted(ALLOWED[mine]) or 'nothing of fleetwatch'}"
    # (``from detector import x`` also names the package itself: x is what is checked)
    if mine == "store" and theirs == "detector" and imported != "detector" \
            and not any(imported == m or imported.startswith(m + ".") for m in STORE_USES):
        return f"store/ may use of detector/ only {sorted(STORE_USES)}"
    return None


def modules() -> list[Path]:
    return sorted(p for pkg in ALLOWED for p in (ROOT / pkg).rglob("*.py"))


def test_no_module_imports_a_layer_above_it():
    found = []
    for path in modules():
        name = module_name(path)
        for line, imported in imports_of(path.read_text(), name, path.name == "__init__.py"):
            why = backward(name, imported)
            if why:
                found.append(f"{path.relative_to(ROOT)}:{line} imports {imported} — {why}")
    assert not found, "backward imports:\n" + "\n".join(found)


def test_every_package_is_in_the_table_and_every_module_is_read():
    packages = {p.parent.name for p in ROOT.glob("*/__init__.py")} - {"tests", "benchmarks"}
    assert packages == set(ALLOWED), f"packages without a row in ALLOWED: {packages ^ set(ALLOWED)}"
    names = {module_name(p) for p in modules()}
    # the table is checked against real code: the modules that carry the layering are all there
    assert {"fleet.messages", "fleet.bus", "detector.service", "store.serve", "agents.agent", "monitor.server",
            "fleetwatch.cli", "fleetwatch.up"} <= names


@pytest.mark.parametrize("module, source, is_package, bad", [
    ("fleet.messages", "from detector.features import Features", False, True),
    ("fleet.messages", "def f():\n    import store.index\n", False, True),  # lazy
    ("fleet.messages", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from monitor import db\n",
     False, True),
    ("detector.service", "from store.serve import build_pipeline", False, True),
    ("store.record", "from agents.agent import make_frame", False, True),
    ("store.serve", "from detector.pipeline import Pipeline", False, True),  # not in STORE_USES
    ("store.serve", "from detector import pipeline", False, True),
    ("store.serve", "from detector.calibrate import calibrate", False, False),
    ("monitor.incidents", "from ..detector import report", False, True),  # relative, resolved
    ("agents.sources", "TABLE = {'mcap': 'store.mcap_source:McapSource'}", False, True),  # a string table
    ("agents.sources", "import numpy\nfrom fleet.source import Source\nfrom . import sim", False, False),
    ("fleetwatch.up", "from store import serve\nfrom monitor import server", False, False),
])
def test_the_checker_finds_backward_imports(module, source, is_package, bad):
    """The checker itself: each kind of import it must see, and what the table allows."""
    why = [backward(module, name) for _, name in imports_of(source, module, is_package)]
    assert any(why) is bad, why
