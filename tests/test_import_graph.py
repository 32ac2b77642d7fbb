"""The structure as drawn in docs/ARCHITECTURE.md ("The arrows") against the code's own
imports, arrow for arrow, and the rules the layout keeps (import-linter's contracts in
pyproject.toml; no module reads another module's private names).

The imports are read from the source (``ast``: every ``import`` and ``from ... import``,
at module level or inside a function), grouped by the names the arrows use: a package
(``controller``), or a room of ``drivers`` (``drivers.master``, ``drivers.bus``, ...)."""
from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("drivers", "controller", "sim_target", "hil", "realtime", "logformat", "scenario")
DRIVERS_ROOMS = ("drivers.master", "drivers.slave", "drivers.protocol", "drivers.bus", "drivers.budget",
                 "drivers.errors")


def group_of(module: str) -> str | None:
    """The arrows' name for a module (None: not the project's)."""
    top = module.split(".")[0]
    if top not in PACKAGES:
        return None
    if top != "drivers":
        return top
    for room in DRIVERS_ROOMS:
        if module == room or module.startswith(room + "."):
            return room
    return "drivers"  # drivers/__init__.py


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def imports_of(name: str, path: Path) -> set[str]:
    """Every project module ``name`` imports (absolute, relative resolved)."""
    tree = ast.parse(path.read_text(), str(path))
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[:len(pkg.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            found.add(base)
            found |= {f"{base}.{a.name}" for a in node.names}  # "from drivers import bus"
    return {m for m in found if group_of(m) is not None}


def actual_arrows() -> dict[str, set[str]]:
    mods = modules()
    arrows: dict[str, set[str]] = {}
    for name, path in mods.items():
        src = group_of(name)
        for target in imports_of(name, path):
            if target not in mods and target.rpartition(".")[0] in mods:
                target = target.rpartition(".")[0]  # "from x import name": x itself
            dst = group_of(target)
            if dst != src and dst != "drivers":
                arrows.setdefault(src, set()).add(dst)
    return arrows


def drawn_arrows() -> tuple[dict[str, set[str]], set[str]]:
    """(arrows drawn, groups drawn as importing nothing) from ARCHITECTURE.md's block."""
    text = (ROOT / "docs" / "ARCHITECTURE.md").read_text()
    block = text.split("## The arrows", 1)[1].split("\n\n", 2)[1]
    arrows, leaves = {}, set()
    for line in block.splitlines():
        line = line.strip()
        if "nothing of the project" in line:
            leaves |= {x.strip() for x in line.split(":")[0].split(",")}
            continue
        src, _, dst = re.split(r"\s*─+▶\s*", line, maxsplit=1)[0], None, re.split(r"\s*─+▶\s*", line, maxsplit=1)[1]
        arrows[src.strip()] = {d.strip() for d in dst.split(",")}
    return arrows, leaves


def test_the_arrows_in_architecture_are_the_imports_arrow_for_arrow():
    drawn, leaves = drawn_arrows()
    actual = actual_arrows()
    everything_below = {g for g in actual if g != "hil"} | {g for v in actual.values() for g in v}
    if drawn.get("hil") == {"everything below"}:
        drawn["hil"] = actual.get("hil", set())  # hil may import anything: checked below that nothing imports hil
        assert actual["hil"] <= everything_below
    for leaf in leaves:
        assert not actual.get(leaf), f"{leaf} is drawn as importing nothing of the project, imports {actual[leaf]}"
    for src in sorted(set(drawn) | set(actual)):
        if src in leaves:
            continue
        assert actual.get(src, set()) == drawn.get(src, set()), (
            f"{src}: ARCHITECTURE draws {sorted(drawn.get(src, set()))}, the code imports "
            f"{sorted(actual.get(src, set()))}")
    assert not any("hil" in v for s, v in actual.items() if s != "hil"), "nothing imports hil"


def test_import_linter_contracts_hold():
    """The contracts (pyproject.toml, [tool.importlinter]): the layers, hil imported by
    nothing, controller and sim_target independent, the master and the slave independent,
    the leaves importing nothing of the project."""
    r = subprocess.run([str(Path(sys.executable).with_name("lint-imports")), "--no-cache"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "0 broken" in r.stdout, r.stdout[-3000:]


def test_no_module_reads_another_modules_private_names():
    """``from x import _name`` or ``x._name`` across modules (a module's own, its package's
    ``__init__`` re-export aside, and dunders, are fine)."""
    mods = modules()
    bad = []
    for name, path in mods.items():
        tree = ast.parse(path.read_text(), str(path))
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and group_of(node.module) and not node.level:
                for a in node.names:
                    if a.name.startswith("_") and not a.name.startswith("__") and node.module != name:
                        bad.append(f"{name}: from {node.module} import {a.name}")
                    aliases[a.asname or a.name] = f"{node.module}.{a.name}"
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if group_of(a.name):
                        aliases[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__") \
                    and isinstance(node.value, ast.Name) and node.value.id in aliases:
                target = aliases[node.value.id]
                if target in mods and target != name:
                    bad.append(f"{name}: {node.value.id}.{node.attr} ({target})")
    assert not bad, "\n".join(sorted(set(bad)))
