"""The paper's experiments: PI, ILC, ILC & CCILC, ILC & nonlinear CCILC on
``circle-5hz``, ``circle-200hz`` and ``square``; tables, figures and a finding-by-finding check.

Run with ``stage-ilc paper --out DIR`` (or ``python -m benchmarks.paper DIR``). Every run goes
on to the tasks' score horizon (200 iterations): the first table is the contour error at the
paper's iteration count (30 by default), the second the score of ``stage_env.score`` over the
whole horizon (whether the learning lasts and keeps its tracking).

The paper compares its schemes with gains chosen by hand. So that a verdict says something about
the schemes rather than about their gains, every learning scheme is also **tuned alike**: the same
tuner (``cvxpy`` by default: deterministic, and about 10 s a task and scheme), the same budget and
the same objective (the score of ``stage_env.score`` on the nominal model), and the findings are
checked both for the default and for the tuned-alike gains. The reference laws' weights are
tuned by the same tuner where it tunes them (``random``, ``optuna``), else by ``random``. Each
tuned gain set is written to ``DIR/tuned/TASK__SCHEME.json`` as soon as it is found, with the key
it was made for (``reuse_key``: task, scheme, tuner, budget, seed and a digest of the code), and
read back on the next run, or from the generated copy's ``docs/paper/tuned/``, when the key is the
same: an interrupted run loses no tuning, and a fresh clone shows the tables without tuning
again. ``retune`` tunes afresh.

Writes ``paper.md``, ``paper.csv``, ``paper.json`` and PNG figures into DIR, each atomically.
"""

from __future__ import annotations

import ast
import csv
import hashlib
import io
import json
import sys
from pathlib import Path

import numpy as np

from stage_env.atomic import atomic_write
from stage_env.contour import contour_error
from stage_env.registry import get_scheme, scheme_names
from stage_env.runs import learning_run
from stage_env.simulate import Simulator

TASKS = ("circle-5hz", "circle-200hz", "square")
#: the paper's four schemes (its findings compare them), and the reference laws beside them
SCHEMES = ("pi", "ilc", "ilc+ccilc", "ilc+nlccilc")
NORM_OPTIMAL = scheme_names("norm_optimal")
LABELS = {s: get_scheme(s).label for s in SCHEMES + NORM_OPTIMAL}


def _savefig(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write(path, buf.getvalue())


def run_experiments(iterations: int = 200, seeds=(0, 1, 2), progress: bool = False,
                    gains: dict | None = None, schemes=SCHEMES + NORM_OPTIMAL) -> dict:
    """All runs of ``schemes`` (default: the paper's four and the two reference laws),
    ``iterations`` learning iterations each; returns ``{task: {scheme: RunHistory}}``.
    ``gains``: ``{(task, scheme): GainSet}`` in place of the defaults."""
    from tqdm import tqdm

    combos = [(t, s) for t in TASKS for s in schemes]
    out: dict = {}
    sims = {t: Simulator(t) for t in TASKS}
    bar = tqdm(combos, desc="paper", disable=not progress, file=sys.stderr)
    for task, scheme in bar:
        bar.set_postfix_str(f"{task} {scheme}")
        out.setdefault(task, {})[scheme] = learning_run(
            task, scheme, (gains or {}).get((task, scheme)), iterations=iterations,
            seeds=list(seeds), sim=sims[task]
        )
    return out


def weight_tuner(method: str) -> str:
    """The tuner of the reference laws' weights beside ``method``: ``method`` itself where it
    tunes them (``tuning.base.WEIGHT_METHODS``), else ``random`` (the convex and the nonlinear
    tuner are built on the PD-type law's form)."""
    from tuning.base import WEIGHT_METHODS

    return method if method in WEIGHT_METHODS else "random"


#: where a generated copy of the paper keeps its tuned sets (reused by ``tune_alike``)
DOCS_TUNED = Path(__file__).resolve().parents[1] / "docs" / "paper" / "tuned"
#: the modules a tuned set of the paper's tuners is made by, with all they import (``code_files``)
CODE_ROOTS = ("tuning", "tuning.base", "tuning.default", "tuning.random_search",
              "tuning.cvxpy_tuner", "tuning.casadi_tuner", "tuning.blackbox", "stage_env.runs")


def _module_file(root: Path, name: str) -> Path | None:
    """The source file of project module ``name`` (None if it is not one)."""
    base = root.joinpath(*name.split("."))
    for f in (base.with_suffix(".py"), base / "__init__.py"):
        if f.is_file():
            return f
    return None


def code_files() -> list[Path]:
    """The project's source files that ``CODE_ROOTS`` import, directly or not, a function's
    own imports included (read from their syntax trees)."""
    root = Path(__file__).resolve().parents[1]
    todo, seen = [n for n in CODE_ROOTS], {}
    while todo:
        name = todo.pop()
        f = _module_file(root, name)
        if f is None or f in seen.values():
            continue
        seen[name] = f
        package = name if f.name == "__init__.py" else name.rpartition(".")[0]
        todo += [name.rsplit(".", k)[0] for k in range(1, name.count(".") + 1)]  # its packages
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                todo += [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                stem = node.module or ""
                if node.level:
                    parts = package.split(".")
                    stem = ".".join(parts[: len(parts) - node.level + 1] + ([stem] if stem else []))
                todo += [stem] + [f"{stem}.{a.name}" for a in node.names]
            # a module named by string (tuning.METHODS' "module:Class")
            elif isinstance(node, ast.Constant) and isinstance(node.value, str) \
                    and ":" in node.value and node.value.split(":")[0] in CODE_ROOTS:
                todo.append(node.value.split(":")[0])
    return sorted(seen.values())


def _code_text(f: Path) -> str:
    """``f``'s syntax tree without its docstrings (comments are not in it): what runs."""
    tree = ast.parse(f.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef) \
                and node.body and isinstance(node.body[0], ast.Expr) \
                and isinstance(node.body[0].value, ast.Constant) \
                and isinstance(node.body[0].value.value, str):
            node.body = node.body[1:] or [ast.Pass()]
    return ast.dump(tree)


def code_digest() -> str:
    """SHA-256 (first 16 hex digits) of the code of ``code_files``, by relative path and
    syntax tree without docstrings or comments: a tuned set made by other code is not reused,
    and an edit of a docstring or of a module off the tuners' path changes nothing."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for f in code_files():
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + _code_text(f).encode() + b"\0")
    return h.hexdigest()[:16]


def reuse_key(task: str, scheme: str, method: str, budget: int, digest: str) -> dict:
    """What a tuned set must have been made for to be reused: the task (its spec's content),
    the scheme, the tuner, its budget, the seed (0) and the code (``code_digest``)."""
    from stage_env.tasks import load_task

    spec = json.dumps(load_task(task).spec, sort_keys=True, default=repr)
    return {"task": task, "task_spec": hashlib.sha256(spec.encode()).hexdigest()[:16],
            "scheme": scheme, "method": method, "budget_trials": int(budget), "seed": 0,
            "code": digest}


def tune_alike(out: Path, method: str = "cvxpy", budget: int | None = None,
               progress: bool = False, retune: bool = False) -> dict:
    """Every learning scheme of every task tuned by ``method`` (the reference laws' weights by
    ``weight_tuner(method)``) with the same ``budget`` (the tuner's default) and seed 0; returns
    ``{(task, scheme): GainSet | NormOptimalWeights}``.

    Each result is written to ``out/tuned/TASK__SCHEME.json`` (atomically) with its
    ``reuse_key`` in its ``tuning`` record, and reused (unless ``retune``) where
    ``out/tuned/`` or ``DOCS_TUNED`` holds one of the same key: the same task, scheme, tuner,
    budget, seed and code, so the same numbers.
    """
    from tqdm import tqdm

    from tuning import get_tuner

    try:
        __import__({"cvxpy": "cvxpy", "casadi": "casadi", "optuna": "optuna"}.get(method, "numpy"))
    except ImportError:
        raise ValueError(f"the tuned-alike table needs the {method!r} tuner: pip install -e "
                         "'.[tune]' (or --tuner none)") from None

    folder = out / "tuned"
    folder.mkdir(parents=True, exist_ok=True)
    digest = code_digest()
    found = {}
    combos = [(t, s) for t in TASKS for s in SCHEMES + NORM_OPTIMAL if get_scheme(s).learns]
    bar = tqdm(combos, desc=f"tuning ({method})", disable=not progress, file=sys.stderr)
    for task, scheme in bar:
        bar.set_postfix_str(f"{task} {scheme}")
        name = f"{task}__{scheme}.json"
        by = weight_tuner(method) if get_scheme(scheme).norm_optimal else method
        tuner = get_tuner(by)
        key = reuse_key(task, scheme, by, tuner.default_budget if budget is None else budget,
                        digest)
        g, source = (None, None) if retune else _reusable(
            scheme, key, (folder / name, DOCS_TUNED / name))
        if g is None:
            g = tuner.tune(task, scheme, budget=budget, seed=0)
            g = g.replace(tuning={**g.tuning, "reuse_key": key})
        if source != folder / name:
            g.to_json(folder / name)
        found[(task, scheme)] = g
    return found


def _reusable(scheme: str, key: dict, paths) -> tuple[object | None, Path | None]:
    """The first tuned set among ``paths`` made for ``key`` and its path, else ``(None, None)``."""
    for path in paths:
        if path.is_file():
            g = get_scheme(scheme).params_type.from_json(path)
            if (g.tuning or {}).get("reuse_key") == key:
                return g, path
    return None, None


def rows(results: dict, at: int | None = None) -> list[dict]:
    """The contour error table after ``at`` learning iterations (default: the last)."""
    table = []
    for task, per in results.items():
        for scheme, h in per.items():
            f = h.final() if at is None else {k: v[at] for k, v in h.metrics.items()}
            table.append({
                "task": task,
                "scheme": scheme,
                "contour_rms_nm": 1e3 * float(f["contour_rms_um"].mean()),
                "contour_max_nm": 1e3 * float(f["contour_max_um"].mean()),
                "contour_rms_measured_nm": 1e3 * float(f["contour_rms_measured_um"].mean()),
                "contour_max_measured_nm": 1e3 * float(f["contour_max_measured_um"].mean()),
                "noise_floor_nm": 1e3 * h.noise_floor_um,
                "ratio_to_floor": float(f["contour_rms_um"].mean()) / h.noise_floor_um,
                "diverged": bool(h.diverged.any()),
            })
    return table


def score_rows(results: dict) -> list[dict]:
    """The score of every run over its task's ``[score]`` window (``RunHistory.judge``)."""
    table = []
    for task, per in results.items():
        for scheme, h in per.items():
            j = h.judge()
            if "score_um" not in j:
                raise ValueError(f"{task}: {j['score_note']}")
            table.append({
                "task": task, "scheme": scheme,
                "score_nm": 1e3 * j["score_um"],
                "score_at_iteration_nm": 1e3 * j["score_at_iteration_um"],
                "score_at_horizon_nm": 1e3 * j["score_at_horizon_um"],
                "contour_rms_at_horizon_nm": 1e3 * j["contour_rms_at_horizon_um"],
                "tracking_rms_at_horizon_nm": [1e3 * v for v in j["tracking_rms_at_horizon_um"]],
                "ratio_to_floor": j["score_um"] / h.noise_floor_um,
                "holds": j["holds"],
                "iteration": j["score"]["iteration"], "horizon": j["score"]["horizon"],
            })
    return table


def _ordered_iterations(results: dict, task: str, order: tuple[str, ...]) -> list[int]:
    """Iterations (>= 1) at which the mean true contour RMS is strictly ordered as ``order``
    (best first)."""
    curves = [results[task][s].metrics["contour_rms_um"].mean(axis=1) for s in order]
    n = len(curves[0])
    return [i for i in range(1, n) if all(a[i] < b[i] for a, b in zip(curves, curves[1:], strict=False))]


def _spans(its: list[int]) -> str:
    if not its:
        return "none"
    spans, lo = [], its[0]
    for a, b in zip(its, [*its[1:], None], strict=True):
        if b != a + 1:
            spans.append(f"{lo}" if lo == a else f"{lo}-{a}")
            lo = b
    return ", ".join(spans)


def findings(table: list[dict], results: dict | None = None) -> list[tuple[str, bool, str]]:
    """The paper's stated findings, each checked against this simulation.

    ``results`` (the learning histories) lets the text say at which iterations an ordering
    holds; the verdict itself is taken at the final iteration of the table.
    """
    r = {(row["task"], row["scheme"]): row["contour_rms_nm"] for row in table}
    out = []
    hi = [r[("circle-200hz", s)] for s in SCHEMES]
    ok = all(v * 10 <= hi[0] for v in hi[1:])
    out.append((
        "At 200 Hz every learning scheme beats PI by far (>= 10x in true contour RMS)",
        ok,
        "PI lags the 200 Hz circle by a large phase (the closed-loop bandwidth is far below "
        "it); a learned feedforward removes the repeating error, so this is what physics "
        "guarantees." if ok else "A learning scheme did not reach 10x: see the iteration plot.",
    ))
    order = ("ilc+nlccilc", "ilc+ccilc", "ilc")
    for task, label in (("circle-200hz", "At 200 Hz"), ("square", "On the square")):
        held = hi[3] < hi[2] < hi[1] if task == "circle-200hz" else (
            r[(task, order[0])] < r[(task, order[1])] < r[(task, order[2])])
        when = _spans(_ordered_iterations(results, task, order)) if results else "not computed"
        when = "at no iteration" if when == "none" else f"at iterations {when}"
        if task == "circle-200hz":
            why = (
                f"The ordering holds {when}. The cross-coupled term adds "
                "learning along the path normal, and the nonlinear gain more where the contour "
                "error is large; with the default gains (stage_env/design.py) every scheme gives "
                "the designed learning across the path and the cross-coupled ones a fraction of "
                "it along the path, so they converge to about the same error, limited by the Q "
                "filter that the robustness margin asks for: which one is ahead depends on the "
                "iteration you stop at."
                if not held else
                f"The ordering holds {when}: the cross-coupled term adds learning "
                "gain along the path normal, and the nonlinear gain more where the error is "
                "large, so the contour error falls faster."
            )
        else:
            why = (
                f"The ordering holds {when}. At the corners the tracking errors "
                "of the two axes are large and of opposite effect on the contour; CCILC learns "
                "along the path normal directly, and the nonlinear gain raises that learning "
                "where the contour error is large (the corners)."
                + ("" if held else " At the final iteration it does not: the schemes converge "
                   "to about the same error (see the iteration plot).")
            )
        out.append((f"{label} ILC & nonlinear CCILC < ILC & CCILC < ILC", held, why))
    lo = [r[("circle-5hz", s)] for s in SCHEMES]
    little = all(v >= lo[0] / 2 for v in lo[1:])
    out.append((
        "At 5 Hz the learning schemes bring little over PI",
        little,
        "PI already tracks a 5 Hz circle to within a few nm, and what remains is at low "
        "frequency, where with integral PI the process sensitivity P vanishes at DC: for the "
        "paper's PD learning function |1 - L P| >= 1 there, so PD learning cannot remove it."
        if little
        else "Not with the default gains: they have an integral term (an extension of the "
        "paper's PD law, GainSet.ki), which makes L P -> ki / ki_feedback at DC, so learning "
        "contracts at low frequencies too and takes the error close to the noise floor. The "
        "paper's finding is what its PD law gives: with integral PI feedback, |1 - L P| >= 1 "
        "at low frequencies for every PD gain.",
    ))
    return out


def _score_table(scores: list[dict]) -> list[str]:
    it, hz = scores[0]["iteration"], scores[0]["horizon"]
    lines = [
        f"| task | scheme | score (nm) | score @{it} (nm) | score @{hz} (nm) | contour @{hz} (nm) "
        f"| tracking @{hz} (nm) | score / floor | holds |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in scores:
        tx, ty = r["tracking_rms_at_horizon_nm"]
        lines.append(
            f"| {r['task']} | {LABELS[r['scheme']]} | {r['score_nm']:.2f} | "
            f"{r['score_at_iteration_nm']:.2f} | {r['score_at_horizon_nm']:.2f} | "
            f"{r['contour_rms_at_horizon_nm']:.2f} | {tx:.1f} / {ty:.1f} | "
            f"{r['ratio_to_floor']:.1f} | {'yes' if r['holds'] else 'no'} |")
    return lines


def _contour_table(table: list[dict]) -> list[str]:
    lines = [
        "| task | scheme | RMS true (nm) | max true (nm) | RMS measured (nm) | max measured (nm) "
        "| noise floor (nm) | RMS / floor |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in table:
        lines.append(
            f"| {row['task']} | {LABELS[row['scheme']]} | {row['contour_rms_nm']:.2f} | "
            f"{row['contour_max_nm']:.2f} | {row['contour_rms_measured_nm']:.2f} | "
            f"{row['contour_max_measured_nm']:.2f} | {row['noise_floor_nm']:.3f} | "
            f"{row['ratio_to_floor']:.1f} |"
        )
    return lines


def markdown(table: list[dict], found, iterations: int, seeds, scores: list[dict] | None = None,
             tuned: dict | None = None) -> str:
    lines = [
        "# The paper's experiments, simulated",
        "",
        f"True and measured contour error after {iterations} learning iterations, mean over "
        f"seeds {list(seeds)}, over the last period of each trial, on the `paper-stage` truth "
        "plant (1 % coupling, Bouc-Wen hysteresis, 2 kHz mode, 5 nm gauge noise). Produced by "
        "`stage-ilc paper`.",
        "",
    ]
    lines += _contour_table(table)
    if scores:
        it, hz = scores[0]["iteration"], scores[0]["horizon"]
        lines += [
            "", f"## Over {hz} iterations: the score", "",
            f"The ranked score of `stage_env.score` (the worst per-trial sqrt(contour RMS^2 + "
            f"0.1^2 tracking RMS^2) over iterations {it} ... {hz}, true errors, mean over seeds), "
            f"the score at {it} and at {hz}, the contour and tracking RMS at {hz} (tracking x / y), "
            f"and whether the learning holds (score at {hz} at most 1.1x the score at {it}, no "
            "divergence).", "",
        ]
        lines += _score_table(scores)
    lines += ["", "## The paper's findings, one by one", ""]
    if tuned:
        lines += ["With the default gains:", ""]
    for text, ok, why in found:
        lines.append(f"- **{text}**: {'reproduced' if ok else 'not reproduced'}. {why}")
    if tuned:
        lines += ["", "With the tuned-alike gains (below):", ""]
        lines += [f"- **{text}**: {'reproduced' if ok else 'not reproduced'}."
                  for text, ok, _ in tuned["found"]]
        lines += [
            "", f"## Tuned alike: every scheme tuned by `{tuned['method']}`", "",
            f"Each learning scheme's gains tuned by the `{tuned['method']}` tuner with the same "
            f"budget ({tuned['budget']}) and seed, on the nominal model, for the score of "
            "`stage_env.score`, within the default-gain rule's robust condition (the reference "
            f"laws' weights by `{tuned['weights_method']}`, within theirs: "
            "`design.norm_optimal_holds`); then run on the "
            f"truth plant as above. Contour error after {iterations} iterations:", "",
        ]
        lines += _contour_table(tuned["table"])
        lines += ["", "The score:", ""]
        lines += _score_table(tuned["scores"])
    return "\n".join(lines) + "\n"


def figures(results: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    colors = {"pi": "tab:gray", "ilc": "tab:blue", "ilc+ccilc": "tab:orange",
              "ilc+nlccilc": "tab:green", "noilc": "tab:purple", "ccnoilc": "tab:brown"}
    for task, per in results.items():
        sim = Simulator(task)
        m = sim.measure
        fig, ax = plt.subplots(1, 3, figsize=(15, 4.6))
        ref = sim.reference[:, m]
        ax[0].plot(ref[0], ref[1], "k--", lw=1, label="reference")
        t_ms = 1e3 * np.arange(m.stop - m.start) / sim.path.fs_hz
        for scheme, h in per.items():
            pos = h.last.position[0][:, m]
            ce = contour_error(sim.path, pos)
            scale = 0.5 * float(np.ptp(ref[0])) / max(float(np.abs(ce.eps).max()), 1e-9) / 10
            shown = ce.nearest - scale * ce.eps * ce.direction
            ax[0].plot(shown[0], shown[1], color=colors[scheme], lw=1, label=LABELS[scheme])
            ax[1].plot(t_ms, 1e3 * ce.eps, color=colors[scheme], lw=1, label=LABELS[scheme])
            trk = 1e3 * (ref - pos)
            ax[2].plot(t_ms, trk[0], color=colors[scheme], lw=1)
            ax[2].plot(t_ms, trk[1], color=colors[scheme], lw=1, ls=":")
        ax[0].set_title(f"{task}: contours (error magnified per scheme)")
        ax[0].set_aspect("equal")
        ax[0].set_xlabel("x (um)")
        ax[0].set_ylabel("y (um)")
        ax[0].legend(fontsize=7)
        ax[1].set_title("contour error, last period (seed 0)")
        ax[1].set_xlabel("t (ms)")
        ax[1].set_ylabel("eps (nm)")
        ax[1].set_yscale("symlog", linthresh=1.0)
        ax[2].set_title("tracking errors x (solid), y (dotted)")
        ax[2].set_xlabel("t (ms)")
        ax[2].set_ylabel("e (nm)")
        ax[2].set_yscale("symlog", linthresh=1.0)
        fig.tight_layout()
        p = out / f"paper_{task}.png"
        _savefig(fig, p)
        plt.close(fig)
        paths.append(p)
    fig, ax = plt.subplots(1, len(results), figsize=(5 * len(results), 4))
    for a, (task, per) in zip(np.atleast_1d(ax), results.items(), strict=True):
        for scheme, h in per.items():
            rms = 1e3 * h.metrics["contour_rms_um"].mean(axis=1)
            a.semilogy(rms, color=colors[scheme], label=LABELS[scheme])
            a.semilogy(1e3 * np.array(h.judge()["score_history_um"]), color=colors[scheme],
                       ls="--", lw=0.8)
        a.axhline(1e3 * h.noise_floor_um, color="k", ls=":", label="noise floor")
        a.set_title(f"{task} (dashed: score)")
        a.set_xlabel("iteration")
        a.set_ylabel("true contour RMS (nm)")
    np.atleast_1d(ax)[0].legend(fontsize=7)
    fig.tight_layout()
    p = out / "paper_iterations.png"
    _savefig(fig, p)
    plt.close(fig)
    paths.append(p)
    return paths


def _truncated(h, iterations: int):
    """A view of a run history's first ``iterations`` learning iterations (for the findings,
    which speak of the paper's iteration count)."""
    import dataclasses

    return dataclasses.replace(h, metrics={k: v[: iterations + 1] for k, v in h.metrics.items()})


def run_paper(out_dir: str | Path = "paper-out", iterations: int = 30, seeds=(0, 1, 2),
              progress: bool = False, tuner: str | None = "cvxpy",
              tuner_budget: int | None = None, retune: bool = False) -> dict:
    """Run everything and write the outputs; returns the tables and findings. ``iterations``:
    the contour table's iteration count (the paper's view); every run goes on to its task's
    score horizon. ``tuner``: the method that tunes every scheme alike (None: no tuned-alike
    runs); ``tuner_budget``: its budget (default: the tuner's); ``retune``: tune even where a
    tuned set of the same key is there (``tune_alike``)."""
    from stage_env.tasks import load_task

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    horizon = max([iterations] + [load_task(t).score.horizon for t in TASKS])

    def evaluate(gains=None, schemes=SCHEMES + NORM_OPTIMAL):
        results = run_experiments(horizon, seeds, progress, gains, schemes)
        table = rows(results, at=iterations)
        found = findings(table, {t: {s: _truncated(h, iterations) for s, h in per.items()}
                                 for t, per in results.items()})
        return results, table, score_rows(results), found

    results, table, scores, found = evaluate()
    tuned = None
    if tuner is not None:
        gains = tune_alike(out, tuner, tuner_budget, progress, retune)
        _, t_table, t_scores, t_found = evaluate(gains)
        budgets = sorted({g.tuning["budget_trials"] for g in gains.values()})
        tuned = {"method": tuner, "weights_method": weight_tuner(tuner),
                 "budget": f"{budgets[0]} simulated trials" if len(budgets) == 1
                 else f"{budgets} simulated trials", "table": t_table, "scores": t_scores,
                 "found": t_found,
                 "gains": {f"{t}__{s}": g.to_dict() for (t, s), g in gains.items()}}
    atomic_write(out / "paper.md", markdown(table, found, iterations, seeds, scores, tuned))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(table[0]))
    w.writeheader()
    w.writerows(table)
    atomic_write(out / "paper.csv", buf.getvalue())
    doc = {"iterations": iterations, "seeds": list(seeds), "table": table, "score_table": scores,
           "findings": [{"finding": t, "reproduced": ok, "why": why} for t, ok, why in found]}
    if tuned is not None:
        doc["tuned_alike"] = {
            "method": tuned["method"], "weights_method": tuned["weights_method"],
            "budget": tuned["budget"], "table": tuned["table"],
            "score_table": tuned["scores"], "gains": tuned["gains"],
            "findings": [{"finding": t, "reproduced": ok} for t, ok, _ in tuned["found"]]}
    atomic_write(out / "paper.json", json.dumps(doc, indent=2))
    figs = figures(results, out)
    if progress:
        print(f"wrote {out / 'paper.md'}, paper.csv, paper.json and {len(figs)} figures",
              file=sys.stderr)
    return doc


if __name__ == "__main__":  # pragma: no cover
    run_paper(sys.argv[1] if len(sys.argv) > 1 else "paper-out", progress=True)
