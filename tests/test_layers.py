"""The packages' layers, read from their imports (every import, a function's own included).

Bottom up, each layer imports only those at or below it, and no modules import each other in a
loop: values -> kernels -> tasks and their model -> the norm-optimal laws -> engine -> analysis
and design -> environments -> the core command line -> tuners -> benchmarks. The core package
``stage_env`` imports neither ``tuning`` nor ``benchmarks``: their commands reach the command
line through an entry-point group (``stage_env.cli.COMMAND_GROUP``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("stage_env", "tuning", "benchmarks")

#: the layer of every module of ``stage_env`` (a new module must be given one here)
STAGE_ENV_LAYERS = {
    "values": ("__init__", "plant", "trajectory", "gains", "score", "records", "atomic", "lanes",
               "seeding", "feedback", "identify", "threads", "registry", "uncertainty"),
    "kernels": ("qfilter", "params", "trial", "contour", "metrics", "schemes"),
    "tasks": ("tasks", "model"),
    "laws": ("noilc",),
    "engine": ("fused", "engine", "simulate"),
    "analysis": ("pattern", "design", "runs", "lifted", "learn", "excite"),
    "environments": ("envs",),
    "commands": ("cli",),
}
ORDER = (*STAGE_ENV_LAYERS, "tuners", "benchmarks")


def _module(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """The modules of the three packages that ``path`` imports (absolute names)."""
    mod = _module(path)
    package = mod.rsplit(".", 1)[0] if path.name != "__init__.py" else mod
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module or ""
            # ``from . import x`` may import a module x
            names = [stem] + [f"{stem}.{a.name}" for a in node.names]
        else:
            continue
        out.update(n for n in names if n.split(".")[0] in PACKAGES)
    return out


def _graph() -> dict[str, set[str]]:
    files = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")]
    mods = {_module(p): p for p in files}
    known = set(mods) | {m.removesuffix(".__init__") for m in mods}

    def resolve(name: str) -> str | None:
        while name and name not in known:
            name = name.rpartition(".")[0]
        if not name:
            return None
        return name if name in mods else f"{name}.__init__"

    graph = {}
    for m, p in mods.items():
        targets = {resolve(n) for n in _imports(p)} - {None, m}
        graph[m] = {t for t in targets if t in mods}
    return graph


def _layer(mod: str) -> str:
    top, _, rest = mod.partition(".")
    if top == "tuning":
        return "tuners"
    if top == "benchmarks":
        return "benchmarks"
    first = rest.split(".")[0]
    for layer, names in STAGE_ENV_LAYERS.items():
        if first in names:
            return layer
    raise AssertionError(f"stage_env module {mod} has no layer in STAGE_ENV_LAYERS")


GRAPH = _graph()


def test_the_graph_is_read():
    # the reader finds the arrows it must (a broken reader would pass every test below)
    assert "stage_env.simulate" in GRAPH["stage_env.design"]
    assert "stage_env.engine" in GRAPH["stage_env.envs.batch"]
    assert "stage_env.cli" in GRAPH["tuning.cli"]
    assert len(GRAPH) > 40


def test_the_core_imports_none_of_its_clients():
    bad = sorted(f"{m} -> {t}" for m, ts in GRAPH.items() for t in ts
                 if m.startswith("stage_env.") and t.split(".")[0] in ("tuning", "benchmarks")
                 or m.startswith("tuning.") and t.startswith("benchmarks."))
    assert not bad, bad


@pytest.mark.parametrize("mod", sorted(GRAPH))
def test_every_import_runs_down_or_across_a_layer(mod):
    here = ORDER.index(_layer(mod))
    up = sorted(t for t in GRAPH[mod] if ORDER.index(_layer(t)) > here)
    assert not up, f"{mod} ({_layer(mod)}) imports a higher layer: {up}"


def test_no_modules_import_each_other_in_a_loop():
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for t in sorted(GRAPH[m]):
            if state.get(t) == 1:
                return stack[stack.index(t):] + [t]
            if t not in state and (loop := visit(t)):
                return loop
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(GRAPH):
        if m not in state and (loop := visit(m)):
            pytest.fail("import loop: " + " -> ".join(loop))


#: the modules that analyse a task's model (design, lifted analysis, norm-optimal laws, tuners)
ANALYSES = ("stage_env.design", "stage_env.lifted", "stage_env.noilc", "stage_env.model",
            "stage_env.learn")


def _model_fields() -> set[str]:
    tree = ast.parse((ROOT / "stage_env" / "model.py").read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Model")
    return {n.target.id for n in cls.body if isinstance(n, ast.AnnAssign)}


def _simulator_reads(path: Path, fields: set[str]) -> list[str]:
    """``name.field`` reads of a model field from a parameter annotated ``Simulator`` (or named
    ``sim``), or from ``self.sim``, in ``path``'s functions."""
    bad = []
    for fn in ast.walk(ast.parse(path.read_text())):
        if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        args = fn.args.posonlyargs + fn.args.args + fn.args.kwonlyargs
        sims = {a.arg for a in args
                if a.arg == "sim" or (a.annotation is not None
                                      and "Simulator" in ast.unparse(a.annotation))}
        for node in ast.walk(fn):
            if not isinstance(node, ast.Attribute) or node.attr not in fields:
                continue
            v = node.value
            if (isinstance(v, ast.Name) and v.id in sims) or (
                    isinstance(v, ast.Attribute) and v.attr == "sim"
                    and isinstance(v.value, ast.Name) and v.value.id == "self"):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno} {fn.name}: "
                           f"{ast.unparse(node)}")
    return bad


def test_analyses_read_a_model_record_not_a_simulator():
    # a function that needs a trial simulated takes a Simulator; what it reads of the task's
    # model (nominal axes, sample rate, path, window) it reads from a ``Model``
    fields = _model_fields()
    assert {"nominal_axes", "fs_hz", "measure", "task"} <= fields
    files = [ROOT / (m.replace(".", "/") + ".py") for m in ANALYSES]
    files += sorted((ROOT / "tuning").rglob("*.py"))
    bad = [b for f in files for b in _simulator_reads(f, fields)]
    assert not bad, bad
