"""The package's layout rules, read from the source with `ast` (every import, also those inside
functions): no import cycles, no cross-module import of a ``_private`` name, private modules
imported only from their own package, and no lower layer importing a higher one."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("epcjax", "envs", "training")

# Layers, lowest first: a module may import its own layer and lower ones only.
LAYERS = [
    ("epcjax.validation", "epcjax.compile_cache"),
    ("epcjax.switches", "epcjax.smoothing", "epcjax.characteristic", "epcjax.params"),
    ("epcjax.physics",),
    ("epcjax.models", "epcjax.inputs"),
    ("epcjax.scenarios", "epcjax.io", "epcjax.plots", "epcjax.gym_registration"),
    ("epcjax.solvers",),
    ("epcjax.analysis", "epcjax.control"),
    ("epcjax.cli", "epcjax"),  # the command line and the package's facade (its __init__)
    ("envs",),
    ("training",),
]


def _layer(module: str) -> int:
    best, rank = -1, None
    for r, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, rank = len(p), r
    assert rank is not None, f"{module} is in no layer of tests/test_layout.py"
    return rank


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(module: str, is_pkg: bool, level: int, target: str | None) -> str:
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    if level:
        base = base[: len(base) - (level - 1)]
        return ".".join(base + ([target] if target else []))
    return target or ""


def _imports(module: str):
    """(imported module, imported name or None, line) for every import in ``module``."""
    path = MODULES[module]
    is_pkg = path.name == "__init__.py"
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None, node.lineno
        elif isinstance(node, ast.ImportFrom):
            src = _resolve(module, is_pkg, node.level, node.module)
            for alias in node.names:
                sub = f"{src}.{alias.name}"
                if sub in MODULES:  # `from pkg import module`
                    yield sub, None, node.lineno
                else:
                    yield src, alias.name, node.lineno


def _ours(name: str) -> str | None:
    """The module of ours that an import resolves to (the longest known prefix), or None."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        cand = ".".join(parts[:k])
        if cand in MODULES:
            return cand
    return None


def _graph() -> dict[str, set[str]]:
    g: dict[str, set[str]] = {m: set() for m in MODULES}
    for m in MODULES:
        for target, _, _ in _imports(m):
            t = _ours(target)
            if t is not None and t != m and not m.startswith(t + "."):  # a package's own __init__ is not a dependency
                g[m].add(t)
    return g


def test_no_import_cycles():
    g = _graph()
    state: dict[str, int] = {}
    cycles = []

    def visit(m, stack):
        state[m] = 1
        stack.append(m)
        for n in sorted(g[m]):
            if state.get(n) == 1:
                cycles.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n, stack)
        stack.pop()
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m, [])
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_no_private_names_across_modules():
    bad = []
    for m in MODULES:
        for target, name, line in _imports(m):
            t = _ours(target)
            if t is None:
                continue
            if name is not None and name.startswith("_") and not name.startswith("__") and t != m:
                bad.append(f"{m}:{line} imports the private name {name} from {t}")
            # a private module may be imported from its own package only
            parts = t.split(".")
            for k, part in enumerate(parts):
                if part.startswith("_") and not part.startswith("__"):
                    owner = ".".join(parts[:k])
                    if not (m == owner or m.startswith(owner + ".")):
                        bad.append(f"{m}:{line} imports the private module {t} of another package")
                    break
    assert not bad, "\n".join(bad)


def test_no_lower_layer_imports_a_higher_one():
    bad = []
    for m in MODULES:
        lm = _layer(m)
        for target, _, line in _imports(m):
            t = _ours(target)
            if t is not None and not m.startswith(t + ".") and t != m and _layer(t) > lm:
                bad.append(f"{m}:{line} (layer {lm}) imports {t} (layer {_layer(t)})")
    assert not bad, "\n".join(bad)


def test_the_solver_layer_names_no_plant():
    """epcjax.solvers sees models only through their abstract bases (models/base.py)."""
    bad = []
    for m in MODULES:
        if m.startswith("epcjax.solvers"):
            for target, _, line in _imports(m):
                t = _ours(target)
                if t is not None and t.startswith("epcjax.models") and t != "epcjax.models.base":
                    bad.append(f"{m}:{line} imports {t}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("limit", [500])
def test_no_module_is_a_god_file(limit):
    big = {m: n for m, p in MODULES.items() if (n := len(p.read_text().splitlines())) > limit}
    assert not big, f"modules over {limit} lines: {big}"


def test_the_rules_can_fail():
    """The checks see what they must: a known import, a relative import resolved, a layer order."""
    g = _graph()
    assert "epcjax.solvers._rosenbrock" in g["epcjax.solvers._fused"]
    assert "epcjax.models.base" in g["epcjax.solvers._rosenbrock"]
    assert _layer("epcjax.solvers._fused") > _layer("epcjax.models.m0") > _layer("epcjax.physics.valve")
    assert _layer("training.apg") > _layer("envs.core") > _layer("epcjax.control.loop")
