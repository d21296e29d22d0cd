"""The layering of docs/architecture.md, kept: which package may import which, read from the import graph.

Every ``import`` and ``from ... import`` in hil/ and plant_emulator/ (inside functions and ``TYPE_CHECKING``
blocks too: a late import is still a dependency) is checked against the layers below, lowest first.  A module
may import its own layer and the layers beneath it, never one above; the packages of the "parts" layer do
not import one another; the lowest layers and the control laws import neither python-can nor cantools.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: (layer, its packages or modules), lowest first: the table of docs/architecture.md
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("base", ("hil", "hil.lazy_mf4", "hil.units", "hil.schema", "hil.resources", "hil.jit", "hil.metrics", "hil.errors",
              "hil.jsonout")),
    ("config", ("hil.config",)),
    ("parts", ("hil.codec", "hil.transport", "hil.control", "hil.realtime")),
    ("process config", ("hil.process_config",)),
    ("daemon and traces", ("hil.daemon", "hil.trace")),
    ("plant emulator", ("plant_emulator",)),
    ("tools", ("hil.tools",)),
    ("command line", ("hil.cli", "plant_emulator.cli")),
]
#: packages of one layer that stay independent of each other (the steps of the data path)
INDEPENDENT = ("hil.codec", "hil.transport", "hil.control", "hil.realtime")
#: what may not import python-can or cantools (the laws are plain arithmetic; config loads without a bus)
NO_CAN = ("hil.units", "hil.schema", "hil.resources", "hil.jit", "hil.metrics", "hil.errors", "hil.jsonout",
          "hil.config",
          "hil.control", "plant_emulator.physics")
CAN_PACKAGES = ("can", "cantools")


def _within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def _owner(module: str, prefixes: tuple[str, ...]) -> str | None:
    """The longest prefix that ``module`` lies within (``hil`` alone is the package's __init__ only)."""
    hits = [p for p in prefixes if _within(module, p) and (p != "hil" or module == "hil")]
    return max(hits, key=len) if hits else None


def layer_of(module: str) -> int:
    prefixes = tuple(p for _, ps in LAYERS for p in ps)
    owner = _owner(module, prefixes)
    if owner is None:
        raise AssertionError(f"{module}: in no layer of tests/test_layering.py LAYERS (docs/architecture.md)")
    return next(i for i, (_, ps) in enumerate(LAYERS) if owner in ps)


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path, root: Path) -> list[tuple[int, str]]:
    """(line, imported module) of every import statement; ``from pkg import name`` names pkg.name when
    that is a module of ours (a subpackage or module), else pkg."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                where = root.joinpath(*sub.split("."))
                is_module = where.with_suffix(".py").exists() or (where / "__init__.py").exists()
                out.append((node.lineno, sub if is_module else node.module))
    return out


def violations(root: Path = ROOT) -> list[str]:
    found = []
    for path in sorted([*root.glob("hil/**/*.py"), *root.glob("plant_emulator/**/*.py")]):
        mod = module_name(path, root)
        here = layer_of(mod)
        for line, target in imports_of(path, root):
            where = f"{path.relative_to(root)}:{line}: {mod} imports {target}"
            top = target.split(".")[0]
            if top in CAN_PACKAGES and _owner(mod, NO_CAN):
                found.append(f"{where}: {_owner(mod, NO_CAN)} may not import python-can or cantools")
            if top not in ("hil", "plant_emulator"):
                continue
            there = layer_of(target)
            if there > here:
                found.append(f"{where}: layer '{LAYERS[there][0]}' is above '{LAYERS[here][0]}'")
            a, b = _owner(mod, INDEPENDENT), _owner(target, INDEPENDENT)
            if a and b and a != b:
                found.append(f"{where}: {a} and {b} are independent steps of the data path")
    return found


def test_every_import_points_down_the_layers():
    assert violations() == []


def test_every_module_is_in_a_layer():
    for path in [*ROOT.glob("hil/**/*.py"), *ROOT.glob("plant_emulator/**/*.py")]:
        layer_of(module_name(path))


@pytest.mark.parametrize("module, line, reason", [
    ("hil/codec/codec.py", "from hil.cli.output import print_json", "'command line' is above 'parts'"),
    ("hil/config.py", "from hil.codec import Codec", "'parts' is above 'config'"),
    ("hil/control/pid.py", "import can", "may not import python-can or cantools"),
    ("hil/control/pid.py", "from hil.codec.e2e import AliveCounter", "are independent steps of the data path"),
    ("hil/daemon/core.py", "from plant_emulator.physics.plant import Plant", "'plant emulator' is above 'daemon"),
    ("plant_emulator/physics/valve.py", "import cantools", "may not import python-can or cantools"),
])
def test_a_wrong_import_is_found(tmp_path, module, line, reason):
    """The check sees a deliberately wrong import, in a function body too (a copy of the tree, one line added)."""
    for package in ("hil", "plant_emulator"):
        for path in (ROOT / package).rglob("*.py"):
            dest = tmp_path / path.relative_to(ROOT)
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_text(path.read_text())
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n\ndef _wrong():\n    {line}\n")
    found = violations(tmp_path)
    assert len(found) == 1 and module in found[0] and reason in found[0], found


#: issue 15's bound: a module a newcomer reads in one sitting (python-can's and cantools' central modules run
#: longer; ours split by concept before they get there)
MODULE_LINES_MAX = 450


def modules_over(limit: int, root: Path = ROOT) -> list[str]:
    paths = sorted([*root.glob("hil/**/*.py"), *root.glob("plant_emulator/**/*.py")])
    lengths = {p: len(p.read_text().splitlines()) for p in paths}
    return [f"{p.relative_to(root)}: {n} lines" for p, n in lengths.items() if n > limit]


def test_no_module_is_over_the_line_limit():
    assert modules_over(MODULE_LINES_MAX) == []


def test_the_line_limit_check_sees_a_long_module(tmp_path):
    (tmp_path / "hil").mkdir()
    (tmp_path / "hil" / "long.py").write_text("x = 1\n" * (MODULE_LINES_MAX + 1))
    (tmp_path / "hil" / "short.py").write_text("x = 1\n" * MODULE_LINES_MAX)
    assert modules_over(MODULE_LINES_MAX, tmp_path) == [f"hil/long.py: {MODULE_LINES_MAX + 1} lines"]
