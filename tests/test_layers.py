"""The architecture, written down once: which layer may import which.

Every module of ``lab/``, ``controllers/`` and ``studies/`` belongs to one layer of
:data:`LAYERS`, lowest first.  A module may import its own layer and the layers below
it, never one above; nothing inside the project imports the package face ``lab``
itself (``import lab`` is for users and tests).  The test walks every import with
``ast`` (function-level imports too) and names the file and line of each breach, and
of each import cycle between modules.

One rule narrows a layer further: the reports render what the store holds and never
simulate, so a ``lab.reports`` module may import only :data:`REPORTS_MAY_IMPORT`
(the core, the analysis' statistics, the engine's study, store and table, and from
``lab.engine.cases`` only :data:`REPORTS_MAY_USE`), never ``lab.sim``, a controller,
a Python study or the engine's runner.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Lowest first.  A prefix names a package and everything in it.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("lab.core",),  # parameters, the paper's data, model builders, disturbances, failure
    ("lab.sim",),  # simulate over its engines, rollouts, sampling, imperfections, metrics
    ("lab.trajopt",),  # the spline transcription and the recovery planner
    ("controllers",),  # one file per controller, the registry
    ("lab.analysis",),  # the bound, analytic references, robustness, the human fit
    ("studies",),  # Python studies (model tracking)
    ("lab.engine",),  # study schema, cases, executors, search, store, table
    ("lab.reports",),  # export, plots, animations
    ("lab.run",),  # run studies, then write their reports (lab.run_study)
    ("lab.cli",),  # the balance-lab command
    ("lab",),  # the package face: lab/__init__.py, lab/__main__.py
)
PACKAGES = ("lab", "controllers", "studies")
REPORTS_MAY_IMPORT = (
    "lab.core",
    "lab.analysis",
    "lab.engine.study",
    "lab.engine.store",
    "lab.engine.table",
    "lab.reports",
)
# names a report may take from a module outside REPORTS_MAY_IMPORT (none simulates)
REPORTS_MAY_USE = {"lab.engine.cases": {"package_versions"}}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer_of(module: str) -> int:
    best, index = -1, None
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, index = len(p), i
    if index is None:
        raise AssertionError(f"{module} is in no layer of LAYERS: add it there")
    return index


def project_modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            out[module_name(path)] = path
    return out


def imports(path: Path, known: dict[str, Path]):
    """(line, imported project module) for every import in ``path``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    me = module_name(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1])
                base = f"{base}.{node.module}" if node.module else base
            # ``from pkg import mod`` imports the module pkg.mod where there is one
            names = [
                f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names
            ]
        else:
            continue
        for name in names:
            if name.split(".")[0] in PACKAGES:
                yield node.lineno, name


def edges():
    known = project_modules()
    for mod, path in known.items():
        for line, target in imports(path, known):
            yield mod, path, line, target


def test_every_import_runs_downward():
    breaches = []
    for mod, path, line, target in edges():
        where = f"{path.relative_to(ROOT)}:{line}"
        if target == "lab" and mod not in ("lab", "lab.__main__"):
            breaches.append(f"{where}: {mod} imports the package face 'lab'; import the layer")
            continue
        if target == "lab" or target in PACKAGES and target != "controllers":
            continue
        lo, hi = layer_of(mod), layer_of(target)
        if hi > lo:
            breaches.append(
                f"{where}: {mod} (layer {LAYERS[lo][0]}) imports {target} "
                f"(layer {LAYERS[hi][0]}, above it)"
            )
    assert not breaches, "imports against the declared direction:\n" + "\n".join(breaches)


def _from_names(path: Path) -> dict[int, set[str]]:
    """line -> the names a ``from ... import`` on that line takes."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out: dict[int, set[str]] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            out.setdefault(node.lineno, set()).update(a.name for a in node.names)
    return out


def reports_breaches(path: Path, known: dict[str, Path]) -> list[str]:
    """Each import of a reports module outside :data:`REPORTS_MAY_IMPORT`."""
    names = _from_names(path)
    out = []
    for line, target in imports(path, known):
        if any(target == p or target.startswith(p + ".") for p in REPORTS_MAY_IMPORT):
            continue
        if target in REPORTS_MAY_USE and names.get(line, {"*"}) <= REPORTS_MAY_USE[target]:
            continue
        out.append(
            f"{path.relative_to(ROOT)}:{line}: {module_name(path)} imports {target}: the "
            "reports render the store and never simulate (allowed: "
            f"{', '.join(REPORTS_MAY_IMPORT)})"
        )
    return out


def test_reports_render_the_store_and_never_simulate():
    known = project_modules()
    breaches = [
        b
        for mod, path in known.items()
        if layer_of(mod) == layer_of("lab.reports")
        for b in reports_breaches(path, known)
    ]
    assert not breaches, "reports importing what simulates:\n" + "\n".join(breaches)


def test_the_reports_rule_sees_a_simulating_import():
    """The rule can fail: a scratch report importing the simulator, a controller, a
    Python study or the engine's worker side is refused; the store is not."""
    bad = ROOT / "lab" / "reports" / "_reports_probe.py"
    try:
        bad.write_text(
            "from lab.sim.simulate import simulate\n"
            "import controllers\n"
            "from studies import model_tracking\n"
            "from lab.engine.cases import run_case\n"
            "from lab.engine.store import Store\n"
        )
        found = reports_breaches(bad, project_modules())
        assert [b.split(":")[1] for b in found] == ["1", "2", "3", "4"], found
    finally:
        bad.unlink()


def test_no_import_cycles():
    graph: dict[str, dict[str, str]] = {}
    for mod, path, line, target in edges():
        if target != mod and target not in PACKAGES:
            graph.setdefault(mod, {}).setdefault(target, f"{path.relative_to(ROOT)}:{line}")
    # Tarjan's strongly connected components
    index, low, stack, on, sccs, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                sccs.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    lines = []
    for comp in sccs:
        inside = set(comp)
        lines.append(f"cycle through {len(comp)} modules: {', '.join(comp)}")
        for a in comp:
            for b, where in graph.get(a, {}).items():
                if b in inside:
                    lines.append(f"  {where}: {a} -> {b}")
    assert not sccs, "import cycles:\n" + "\n".join(lines)


def test_the_map_covers_every_module():
    for mod in project_modules():
        layer_of(mod)  # raises, naming the module, if a module is in no layer


def test_the_walk_sees_a_breach(tmp_path):
    """The checker itself can fail: an upward import in a scratch module is found."""
    bad = ROOT / "lab" / "core" / "_layer_probe.py"
    try:
        bad.write_text("from lab.engine import runner\n")
        known = project_modules()
        found = [(line, t) for line, t in imports(bad, known)]
        assert found == [(1, "lab.engine.runner")]
        assert layer_of("lab.engine.runner") > layer_of(module_name(bad))
    finally:
        bad.unlink()
