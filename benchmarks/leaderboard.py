"""Leaderboard of tuners: tasks x methods x seeds, on the truth plant and on a fixed set of
mismatched plants, locally or on a Dask cluster; every cell written as soon as it finishes.

``stage-ilc leaderboard [--tasks ...] [--methods ...] [--seeds N] [--quick] [--out DIR]
[--executor local|dask] [--address ADDR]``

Each tuner tunes once per task (tuning seed 0, nominal model; written to ``DIR/tuned/``; ``rl``
also writes its policy to ``DIR/tuned/TASK__rl_policy/`` and its cells run that policy in the
loop, choosing the gains every iteration, on every plant), the paper's schemes ``pi`` ...
``ilc+nlccilc`` use the task's default gains. A cell is (task, method, seed): those gains run
the task's ``score.horizon`` learning iterations (200) on the task's truth plant with evaluation
seed ``seed`` (the
tuners' own seeds start at 10000, so it is unseen) and on every plant of ``PLANTS`` with the same
noise (common random numbers: every method sees the same noise). The cell is written to
``DIR/cells/`` atomically (write, then rename); a run started again with the same ``--out`` skips
the cells already there, and a cell that fails is recorded with its error.

Ranking rule (stated in the output too): within each task, methods are ordered by the ranked
score of ``stage_env.score`` (the worst per-trial score ``sqrt(contour^2 + w^2 tracking^2)``
over iterations 30 ... 200 on the truth plant, mean over seeds); a method that diverges (truth
plant or mismatched plants, any seed), fails a cell or does not hold (its score at iteration
200 above 1.1x its score at 30 on the truth plant, any seed) is placed after every method that
holds. The overall order is by mean rank over the tasks, ties broken by the mean worst score
over the plants.
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
import sys
import time
import traceback
from collections import deque
from pathlib import Path

import numpy as np

from stage_env.atomic import atomic_write
from stage_env.design import default_params
from stage_env.registry import get_scheme, scheme_names
from tuning import METHODS

#: the feedback alone and the PD-type laws (the paper's), at their tasks' defaults
PAPER_SCHEMES = scheme_names("pi", "pd")
#: the reference laws beside the paper's (``stage_env.noilc``), with their designed weights
REFERENCE_LAWS = scheme_names("norm_optimal")
#: the methods that are a scheme at its task's defaults (no tuning job)
SCHEME_METHODS = PAPER_SCHEMES + REFERENCE_LAWS
#: every tuner of ``tuning``'s registry but ``default`` (the defaults are the scheme methods)
TUNERS = tuple(m for m in METHODS if m != "default")
TUNED_SCHEME = "ilc+nlccilc"
#: the tuners of the reference laws' weights (``tuning.base.WEIGHT_METHODS`` that search)
WEIGHT_TUNERS = ("random", "optuna")
#: the tuned reference laws: method ``SCHEME-TUNER`` (``noilc-random``, ...) is ``TUNER``'s
#: weights for ``SCHEME``, tuned as every tuner tunes (nominal model, tuning seed 0)
_TUNED_REFERENCES = {f"{s}-{t}": (t, s) for s in REFERENCE_LAWS for t in WEIGHT_TUNERS}
TUNED_REFERENCES = tuple(_TUNED_REFERENCES)
#: every method that has a tuning job: method -> (tuner, scheme)
TUNED_METHODS = {m: (m, TUNED_SCHEME) for m in TUNERS} | _TUNED_REFERENCES
#: every method, in the leaderboard's default order
ALL_METHODS = SCHEME_METHODS + TUNERS + TUNED_REFERENCES
#: what a method's budget counts (the ``trials`` column counts simulated trials for every method)
BUDGET_COUNTS = {m: "simulated trials" for m in ("random", "cvxpy", "casadi", "optuna",
                                                 *TUNED_REFERENCES)} | {
    "rl": "environment steps (each simulates an agent trial and a baseline trial, and each run "
          "its PI-only first trial)"}
#: fixed mismatched plants (TOML [truth] overrides on the nominal model)
PLANTS = {
    "gain+15%": {"preset": "nominal", "gain_scale_x": 1.15, "gain_scale_y": 1.15},
    "poles-10%": {"preset": "nominal", "pole_scale_x": 0.9, "pole_scale_y": 0.9},
    "mode-2khz+cpl": {"preset": "nominal", "flexible_mode_hz": 2000.0, "coupling": 0.01},
    "hyst+vlimit": {"preset": "nominal", "hysteresis": True, "voltage_limit_v": 150.0},
}
QUICK = {"tasks": ("circle-200hz", "square"), "seeds": 3,
         # simulated trials; a scored candidate costs 201 (a 200-iteration run): 20 candidates of
         # random and optuna, 10 of cvxpy (+ its PI-only trial), 4 of casadi; rl: steps
         "budgets": {"random": 4020, "optuna": 4020, "cvxpy": 2011, "casadi": 804, "rl": 50_000}}
RULE = (
    "Within each task, methods are ordered by the ranked score (the worst per-trial score "
    "sqrt(contour RMS^2 + w^2 tracking RMS^2), w = the task's tracking_weight (0.1), over "
    "iterations score.iteration ... score.horizon (30 ... 200) on the truth plant, mean over "
    "seeds); a method that diverges (truth or mismatched plants, any seed), fails a cell or "
    "does not hold (score at the horizon above 1.1x the score at iteration 30, truth plant, any "
    "seed) comes after every method that holds. Overall order: where every task has a "
    "reachable reference (docs/reachable) and the PI trial is on the board, the mean over the "
    "tasks of the normalised score log(score / reference) / log(PI trial / reference), 0 at the "
    "reference, 1 at the feedback alone (a method that comes after every holding one on a task "
    "counts there as the larger of 1 and that task's worst normalised score); else the mean "
    "rank over the tasks; ties broken by the mean worst score over the plants."
)


def label(task: str) -> str:
    """A task's name on the board: a registered name as it is, a task file by its stem."""
    return Path(task).stem if str(task).endswith(".toml") else str(task)


def cell_name(task: str, method: str, seed: int) -> str:
    safe = method.replace("+", "_")
    return f"{Path(task).stem}__{safe}__{seed}.json"


def tune_job(task: str, method: str, budget: int | None = None,
             policy_dir: str | None = None, options: dict | None = None) -> dict:
    """Tune ``method`` once on ``task`` (tuning seed 0, nominal model; ``TUNED_METHODS``: its
    tuner and scheme); never raises. ``rl``
    writes its policy to ``policy_dir`` (a path every worker can read), and its cells run the
    policy in the loop; ``options`` go to the tuner's constructor.

    A killed job leaves no result and runs again on resume: the other tuners from the start
    (the same seed gives the same gains), ``rl`` from its last checkpoint, which gives the
    uninterrupted training's policy bit for bit (``tuning.rl.train``)."""
    from tuning import get_tuner

    out: dict = {"task": task, "method": method}
    try:
        name, scheme = TUNED_METHODS[method]
        if method == "rl":  # an interrupted training resumes from its last checkpoint
            resume = policy_dir is not None and (Path(policy_dir) / "checkpoints" / "latest.json").is_file()
            tuner = get_tuner(method, out=policy_dir, resume=resume, **(options or {}))
        else:
            tuner = get_tuner(name, **(options or {}))
        g = tuner.tune(task, scheme, budget=budget, seed=0)
        out["scheme"] = scheme
        out["gains"] = g.to_dict()
        if method == "rl":
            out["policy_dir"] = str(policy_dir)
    except Exception as exc:  # noqa: BLE001 - recorded; its cells report it
        out["error"] = f"{type(exc).__name__}: {exc}"
    return out


def run_cell(task: str, method: str, seed: int, tuned: dict | None = None,
             iterations: int | None = None, plants: dict | None = None) -> dict:
    """Evaluate one cell (the paper's schemes: the task's default gains; a tuner: the gains of
    its tuning job ``tuned``); never raises (errors are recorded).

    ``iterations``: learning iterations of each run (default: the task's ``score.horizon``);
    the cell is judged by ``stage_env.score.judge`` over iterations ``min(score.iteration, K)``
    ... ``K``, on the truth plant and on every plant of ``plants``."""
    from stage_env.runs import learning_run
    from stage_env.score import ScoreSpec, judge
    from stage_env.tasks import load_task
    from tuning import certify

    plants = PLANTS if plants is None else plants
    out: dict = {"task": task, "method": method, "seed": seed}
    t0 = time.perf_counter()
    try:
        t = load_task(task)
        k = t.score.horizon if iterations is None else iterations
        spec = ScoreSpec(min(t.score.iteration, k), k, t.score.tracking_weight)
        out["iterations"] = k
        if method in SCHEME_METHODS:
            scheme = method
            gains = default_params(t, scheme)
            cert = (certify(t, scheme, gains) if get_scheme(scheme).learns
                    else {"rho": 0.0, "norm2": 0.0})
            tune_s, trials = 0.0, 0
        else:
            if tuned is None or "error" in tuned:
                raise RuntimeError((tuned or {}).get("error", "no tuning result"))
            scheme = tuned.get("scheme", TUNED_SCHEME)
            gains = get_scheme(scheme).params_type.from_dict(tuned["gains"])
            cert, tune_s, trials = (gains.tuning["certificate"], gains.tuning["wall_time_s"],
                                    gains.tuning["trials_used"])
            out["budget"] = gains.tuning["budget_trials"]
        policy = None
        if tuned is not None and tuned.get("policy_dir"):  # rl: the policy in the loop
            from tuning.rl.policy import load_policy, rollout

            policy = load_policy(tuned["policy_dir"])

        def run(truth):
            """(metrics of one run, its final contour max, noise floor) on one plant."""
            if policy is not None:
                ro = rollout(policy, t, [seed], k, truth=truth)
                return ro.metrics(), ro.max_um[-1, 0], ro.noise_floor_um
            tt = t if truth is None else t.with_overrides(truth=truth)
            h = learning_run(tt, scheme, gains, k, [seed])
            return h.metrics, h.final()["contour_max_um"][0], h.noise_floor_um

        met, mx, floor = run(None)
        res = judge(met, spec, floor)
        out.update(
            scheme=scheme,
            gains={key: v for key, v in gains.to_dict().items() if key != "tuning"},
            history_um=[float(v) for v in met["contour_rms_um"][:, 0]],
            score_history_um=res["score_history_um"],
            score_um=res["score_um"],
            score_at_iteration_um=res["score_at_iteration_um"],
            score_at_horizon_um=res["score_at_horizon_um"],
            contour_rms_at_iteration_um=res["contour_rms_at_iteration_um"],
            contour_rms_um=res["contour_rms_at_horizon_um"],
            tracking_rms_at_iteration_um=res["tracking_rms_at_iteration_um"],
            tracking_rms_at_horizon_um=res["tracking_rms_at_horizon_um"],
            holds=res["holds"],
            score=res["score"],
            contour_max_um=float(mx),
            noise_floor_um=floor,
            diverged=bool(met["diverged"][-1, 0]),
            rho=cert.get("rho"), norm2=cert.get("norm2"),
            tuning_time_s=tune_s, trials_used=trials,
            plants={},
        )
        if policy is not None:
            out["note"] = ("rl: the policy chooses the gains each iteration; rho/norm2 are its "
                           "static gain set's")
        for name, truth in plants.items():
            mp, _, floor_p = run(truth)
            rp = judge(mp, spec, floor_p)
            out["plants"][name] = {"score_um": rp["score_um"], "holds": rp["holds"],
                                   "contour_rms_um": float(mp["contour_rms_um"][-1, 0]),
                                   "diverged": bool(mp["diverged"][-1, 0])}
    except Exception as exc:  # noqa: BLE001 - a failing cell is recorded, the run goes on
        out["error"] = f"{type(exc).__name__}: {exc}"
        out["traceback"] = traceback.format_exc(limit=3)
    out["wall_time_s"] = time.perf_counter() - t0
    return out


def read_record(path: Path) -> dict | None:
    """A cell's or a tuning job's record, or None where there is none to resume from: no file,
    or one that is not a JSON object with a ``task`` and a ``method`` (damaged or edited since
    it was written; it is computed again, with a note on stderr)."""
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        doc = None
    if not isinstance(doc, dict) or not {"task", "method"} <= set(doc):
        print(f"leaderboard: {str(path)!r} is not a record; computing it again", file=sys.stderr)
        return None
    return doc


def _cells(tasks, methods, seeds) -> list[tuple[str, str, int]]:
    return [(t, m, s) for t in tasks for m in methods for s in range(seeds)]


def run_leaderboard(tasks=QUICK["tasks"], methods=ALL_METHODS, seeds: int = 3,
                    out_dir: str | Path = "leaderboard-out", executor: str = "local",
                    address: str | None = None, budgets: dict | None = None,
                    iterations: int | None = None, plants: dict | None = None,
                    workers: int | None = None, progress: bool = False,
                    tuner_options: dict | None = None) -> dict:
    """Run (or resume) every cell, then aggregate; returns the leaderboard document.

    ``budgets``: method (or tuner: ``random`` also budgets ``noilc-random``) -> simulated
    trials. ``tuner_options``: method -> keyword arguments of its tuner (for example ``{"rl":
    {"n_envs": 8}}``). A killed run resumed with the same arguments gives the same table,
    the timing fields aside (see ``tune_job``)."""
    from tqdm import tqdm

    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"--seeds must be a whole number >= 1, got {seeds!r}")
    known = set(ALL_METHODS)
    for m in methods:
        if m not in known:
            raise ValueError(f"unknown method {m!r}; choose from {', '.join(sorted(known))}")
    if executor not in ("local", "dask"):
        raise ValueError(f"unknown executor {executor!r}; choose local or dask")
    from stage_env.tasks import load_task

    for t in tasks:
        load_task(t)  # fail fast on an unknown task
    out = Path(out_dir)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    (out / "tuned").mkdir(parents=True, exist_ok=True)
    budgets = budgets or {}
    tuners = [(t, m) for t in tasks for m in methods if m not in SCHEME_METHODS]

    def tuned_path(t, m):
        return out / "tuned" / cell_name(t, m, "tuned")

    jobs = [(t, m, budgets.get(m, budgets.get(TUNED_METHODS[m][0])),
             str((out / "tuned" / f"{Path(t).stem}__rl_policy").resolve()) if m == "rl" else None,
             (tuner_options or {}).get(m))
            for t, m in tuners if read_record(tuned_path(t, m)) is None]
    todo = [c for c in _cells(tasks, methods, seeds) if read_record(out / "cells" / cell_name(*c)) is None]
    bar = tqdm(total=len(jobs) + len(todo), desc="leaderboard", disable=not progress, file=sys.stderr)

    def cell_args(t, m, sd):
        tuned = json.loads(tuned_path(t, m).read_text()) if m not in SCHEME_METHODS else None
        return (t, m, sd, tuned, iterations, plants)

    waiting = {(t, m) for t, m, *_ in jobs}  # methods whose cells wait for their tuning job
    with _Executor(executor, address, workers, len(jobs) + len(todo)) as ex:
        # tuning jobs first; every cell is queued as soon as its gains exist, so a worker that
        # finds no tuning job left evaluates finished methods while the others still tune
        # (queueing both rl jobs first was slower in a trial run: 17 of 64 jobs done after 19
        # min against 9 after 11; two trainings at once shared the two cores)
        for job in jobs:
            ex.add(("tune", job[0], job[1]), tune_job, job)
        for c in todo:
            if (c[0], c[1]) not in waiting:
                ex.add(("cell", *c), run_cell, cell_args(*c))
        for tag, res in ex.results():
            if tag[0] == "tune":
                _, t, m = tag
                atomic_write(tuned_path(t, m), json.dumps(res, indent=1))
                for c in todo:
                    if (c[0], c[1]) == (t, m):
                        ex.add(("cell", *c), run_cell, cell_args(*c))
            else:
                atomic_write(out / "cells" / cell_name(*tag[1:]), json.dumps(res, indent=1))
            bar.update(1)
    bar.close()
    cells = [json.loads((out / "cells" / cell_name(*c)).read_text())
             for c in _cells(tasks, methods, seeds)]
    from .reachable import reference_um

    doc = aggregate(cells, list(tasks), list(methods),
                    {t: reference_um(load_task(t)) for t in tasks})
    doc["plants"] = list((PLANTS if plants is None else plants).keys())
    doc["seeds"] = seeds
    doc["iterations"] = iterations
    write_outputs(doc, cells, out)
    return doc


class _Executor:
    """Runs jobs in a local process pool (or in this process for one worker) or on Dask, and
    yields results as they complete; jobs may be added while results come in."""

    def __init__(self, kind: str, address: str | None, workers: int | None, jobs: int) -> None:
        self.kind, self.address, self.jobs = kind, address, jobs
        self.workers = workers or min(max(jobs, 1), os.cpu_count() or 1)
        self.pool = self.client = self.cluster = None
        self._tags: dict = {}
        self._queue: deque = deque()
        self._stream = None

    def __enter__(self):
        if self.jobs == 0:
            return self
        if self.kind == "local" and self.workers > 1:
            from benchmarks.pool import process_pool

            self.pool = process_pool(self.workers)  # spawned; they end with this process
        elif self.kind == "dask":
            from distributed import Client, LocalCluster

            if self.address is None:
                self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1,
                                            processes=True, dashboard_address=None)
            self.client = Client(self.address or self.cluster)
            from distributed import as_completed

            self._stream = as_completed()
        return self

    def add(self, tag, fn, args) -> None:
        """Queue ``fn(*args)``; its result comes out of ``results`` with ``tag``."""
        if self.client is not None:
            fut = self.client.submit(_one_thread, fn, *args, pure=False)
            self._tags[fut.key] = tag
            self._stream.add(fut)
        elif self.pool is not None:
            self._tags[self.pool.submit(_one_thread, fn, *args)] = tag
        else:
            self._queue.append((tag, fn, args))

    def results(self):
        """Yield ``(tag, result)`` as jobs complete, including jobs added while iterating."""
        if self.client is not None:
            for fut in self._stream:
                yield self._tags.pop(fut.key), fut.result()
        elif self.pool is not None:
            from concurrent.futures import FIRST_COMPLETED, wait

            while self._tags:
                done, _ = wait(list(self._tags), return_when=FIRST_COMPLETED)
                for fut in done:
                    yield self._tags.pop(fut), fut.result()
        else:
            while self._queue:
                tag, fn, args = self._queue.popleft()
                yield tag, fn(*args)

    def __exit__(self, exc_type, *exc):
        if self.pool is not None:
            if exc_type is None:
                self.pool.shutdown()
            else:  # interrupted: the running jobs are not waited for (their cells are not kept)
                workers = list((self.pool._processes or {}).values())
                self.pool.shutdown(wait=False, cancel_futures=True)
                for w in workers:
                    w.terminate()
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        return False


def _one_thread(fn, *args):
    """Run a job in a worker process with one Numba thread: the workers already share the
    cores, and threaded kernels in every worker would oversubscribe them."""
    import numba

    numba.set_num_threads(1)
    return fn(*args)


def _budget(row: dict) -> str:
    """The budget cell: the number and what it counts (steps for ``rl``, trials otherwise)."""
    b = row.get("budget")
    if b is None:
        return ""
    return f"{b:,} steps" if row["method"] == "rl" else f"{b:,} trials"


def _iterations_to_10pct(hist: list[float]) -> int:
    final = hist[-1]
    for i in range(len(hist)):
        if all(abs(w - final) <= 0.1 * final for w in hist[i:]):
            return i
    return len(hist) - 1


def aggregate(cells: list[dict], tasks: list[str], methods: list[str],
              references: dict[str, float | None] | None = None) -> dict:
    """Per (task, method) statistics over seeds, and the ranking (see ``RULE``);
    ``references``: task -> its reachable reference's score [um] (``reachable.reference_um``),
    which places each row's score between it and the task's PI trial (``normalised``)."""
    rows = []
    for t in tasks:
        for m in methods:
            cs = [c for c in cells if c["task"] == t and c["method"] == m]
            ok = [c for c in cs if "error" not in c]
            row: dict = {"task": t, "method": m, "cells": len(cs), "failed": len(cs) - len(ok)}
            if ok:
                score = np.array([c["score_um"] for c in ok])
                worst = [max([c["score_um"]] + [p["score_um"] for p in c["plants"].values()])
                         for c in ok]
                div = sum(int(c["diverged"]) + sum(int(p["diverged"]) for p in c["plants"].values())
                          for c in ok)
                rhos = [c["rho"] for c in ok if c.get("rho") is not None]
                norms = [c["norm2"] for c in ok if c.get("norm2") is not None]

                def mean(key, ok=ok):
                    return float(np.mean([c[key] for c in ok]))

                def mean_axes(key, ok=ok):
                    return [float(v) for v in np.mean([c[key] for c in ok], axis=0)]

                row.update(
                    score_um=float(score.mean()), score_std_um=float(score.std()),
                    score_at_iteration_um=mean("score_at_iteration_um"),
                    score_at_horizon_um=mean("score_at_horizon_um"),
                    contour_rms_at_iteration_um=mean("contour_rms_at_iteration_um"),
                    contour_rms_um=mean("contour_rms_um"),
                    tracking_rms_at_iteration_um=mean_axes("tracking_rms_at_iteration_um"),
                    tracking_rms_at_horizon_um=mean_axes("tracking_rms_at_horizon_um"),
                    contour_max_um=mean("contour_max_um"),
                    ratio_to_floor=float(score.mean() / max(ok[0]["noise_floor_um"], 1e-12)),
                    holds=all(c["holds"] for c in ok),
                    plants_hold=all(p["holds"] for c in ok for p in c["plants"].values()),
                    iterations_to_10pct=float(np.mean([_iterations_to_10pct(c["history_um"]) for c in ok])),
                    worst_plant_score_um=float(np.mean(worst)), divergences=div,
                    rho=float(np.mean(rhos)) if rhos else None,
                    norm2=float(np.mean(norms)) if norms else None,
                    tuning_time_s=mean("tuning_time_s"),
                    trials_used=mean("trials_used"),
                    budget=ok[0].get("budget"), budget_counts=BUDGET_COUNTS.get(m, ""),
                    history_um=list(np.mean([c["history_um"] for c in ok], axis=0)),
                    score_history_um=list(np.mean([c["score_history_um"] for c in ok], axis=0)),
                )
            rows.append(row)
    _place(rows, tasks, references or {})
    return {"rule": RULE, "tasks": tasks, "methods": methods, "rows": rows,
            "references_um": {t: (references or {}).get(t) for t in tasks},
            "ranking": rank(rows, tasks, methods)}


def _bad(r: dict) -> bool:
    """A row that comes after every holding one on its task (``RULE``)."""
    return (r["failed"] > 0 or r.get("divergences", 1) > 0 or "score_um" not in r
            or not r.get("holds", False))


def _place(rows: list[dict], tasks: list[str], references: dict[str, float | None]) -> None:
    """Each row's ``normalised`` score (``reachable.normalised``) on a task with a reference and
    a PI row, and its score as a multiple of the reference (``to_reference``); None
    elsewhere."""
    from .reachable import normalised

    for t in tasks:
        rs = [r for r in rows if r["task"] == t]
        pi = next((r.get("score_um") for r in rs if r["method"] == "pi"), None)
        ref = references.get(t)
        for r in rs:
            ok = ref is not None and pi is not None and "score_um" in r and pi > ref
            r["normalised"] = normalised(r["score_um"], ref, pi) if ok else None
            r["to_reference"] = r["score_um"] / ref if ref and "score_um" in r else None


def rank(rows: list[dict], tasks: list[str], methods: list[str]) -> list[dict]:
    """The ranking of ``RULE`` from aggregated rows."""
    ranks: dict[str, list[int]] = {m: [] for m in methods}
    worst: dict[str, list[float]] = {m: [] for m in methods}
    placed: dict[str, list[float]] = {m: [] for m in methods}
    by_placed = True
    for t in tasks:
        rs = [r for r in rows if r["task"] == t]
        for i, r in enumerate(sorted(rs, key=lambda r: (_bad(r), r.get("score_um", np.inf)))):
            ranks[r["method"]].append(i + 1)
            worst[r["method"]].append(r.get("worst_plant_score_um", np.inf))
        good = [r["normalised"] for r in rs if not _bad(r) and r.get("normalised") is not None]
        if not good or any(r.get("normalised") is None and not _bad(r) for r in rs):
            by_placed = False
            continue
        last = max(1.0, max(good))
        for r in rs:
            placed[r["method"]].append(last if _bad(r) else r["normalised"])

    def mean_placed(m):
        return float(np.mean(placed[m])) if by_placed and placed[m] else None

    first = mean_placed if by_placed else (lambda m: float(np.mean(ranks[m])))
    order = sorted(methods, key=lambda m: (first(m), np.mean(worst[m])))
    out = []
    for i, m in enumerate(order):
        w = float(np.mean(worst[m]))
        out.append({"place": i + 1, "method": m, "mean_rank": float(np.mean(ranks[m])),
                    "mean_normalised": mean_placed(m),
                    "mean_worst_plant_score_um": w if np.isfinite(w) else None})
    return out


def write_outputs(doc: dict, cells: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy
    import scipy

    lines = ["# Leaderboard of tuners", "",
             f"Ranking rule: {doc['rule']}", "",
             f"Machine: {platform.machine()}, {os.cpu_count()} cores, Python "
             f"{platform.python_version()}, NumPy {numpy.__version__}, SciPy {scipy.__version__}. "
             f"Mismatched plants: {', '.join(doc['plants'])}.", "", "## Ranking", "",
             "| place | method | mean normalised score | mean rank | mean worst-plant score (nm) |",
             "|---:|---|---:|---:|---:|"]
    for r in doc["ranking"]:
        w, z = r["mean_worst_plant_score_um"], r.get("mean_normalised")
        lines.append(f"| {r['place']} | {r['method']} | {'n/a' if z is None else format(z, '.4f')} "
                     f"| {r['mean_rank']:.2f} | {'n/a' if w is None else format(1e3 * w, '.1f')} |")
    stages = [t for t in doc["tasks"] if str(t).endswith(".toml")]
    if stages:
        from stage_env.tasks import load_task

        from .reachable import stage_line

        lines += ["", "## Stages", "", "| stage | what it is |", "|---|---|"]
        lines += [f"| {label(t)} | {stage_line(load_task(t))} |" for t in stages]
    refs = doc.get("references_um") or {}
    lines += ["", "Reachable references (docs/reachable, `stage-ilc reachable`): " + "; ".join(
        f"{label(t)}: {'none' if v is None else format(1e3 * v, '.2f') + ' nm'}"
        for t, v in refs.items())]
    lines += ["", "## Per task", "",
              "Score: the ranked figure (worst over the judged iterations). Contour and tracking "
              "RMS (true, nm; tracking per axis x / y) at iteration 30 and at the horizon.", "",
              "| task | method | score (nm) | x reference | normalised | std | contour @30 "
              "| contour @200 "
              "| tracking @30 | tracking @200 | score / floor | holds | worst plant score (nm) "
              "| divergences | failed | rho | norm2 | tuning (s) | budget | trials |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|"
              "---:|---:|---:|"]

    def f(v, fmt):
        return "n/a" if v is None else format(v, fmt)

    def nm(v):
        return f"{1e3 * v:.2f}"

    def nm2(v):
        return f"{1e3 * v[0]:.1f} / {1e3 * v[1]:.1f}"

    for r in doc["rows"]:
        if "score_um" not in r:
            lines.append(f"| {label(r['task'])} | {r['method']} | failed |" + " |" * 11
                         + f" {r['failed']} |" + " |" * 5)
            continue
        holds = "yes" if r["holds"] else "no"
        if r["holds"] and not r["plants_hold"]:
            holds = "yes (not on every plant)"
        lines.append(
            f"| {label(r['task'])} | {r['method']} | {nm(r['score_um'])} | "
            f"{f(r.get('to_reference'), '.3f')} | {f(r.get('normalised'), '.4f')} | "
            f"{nm(r['score_std_um'])} | "
            f"{nm(r['contour_rms_at_iteration_um'])} | {nm(r['contour_rms_um'])} | "
            f"{nm2(r['tracking_rms_at_iteration_um'])} | {nm2(r['tracking_rms_at_horizon_um'])} | "
            f"{r['ratio_to_floor']:.1f} | {holds} | {1e3 * r['worst_plant_score_um']:.1f} | "
            f"{r['divergences']} | {r['failed']} | {f(r['rho'], '.4f')} | {f(r['norm2'], '.4f')} | "
            f"{r['tuning_time_s']:.1f} | {_budget(r)} | {r['trials_used']:.0f} |")
    lines += ["", "Budget: " + "; ".join(f"{m}: {what}" for m, what in BUDGET_COUNTS.items()
                                        if m in doc["methods"])
              + ". Trials: the simulated trials each tuner used while tuning."]
    errors = [c for c in cells if "error" in c]
    if errors:
        lines += ["", "## Failed cells", ""]
        lines += [f"- {label(c['task'])} / {c['method']} / seed {c['seed']}: {c['error']}" for c in errors]
    atomic_write(out / "leaderboard.md", "\n".join(lines) + "\n")
    atomic_write(out / "leaderboard.json", json.dumps(doc, indent=1))
    buf = io.StringIO()
    keys = ["task", "method", "cells", "failed", "score_um", "score_std_um", "score_at_iteration_um",
            "score_at_horizon_um", "to_reference", "normalised", "holds", "plants_hold",
            "contour_rms_at_iteration_um", "contour_rms_um",
            "contour_max_um", "ratio_to_floor", "iterations_to_10pct", "worst_plant_score_um",
            "divergences", "rho", "norm2", "tuning_time_s", "trials_used"]
    w = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore")
    w.writeheader()
    w.writerows(doc["rows"])
    atomic_write(out / "leaderboard.csv", buf.getvalue())
    tasks = doc["tasks"]
    fig, axes = plt.subplots(1, len(tasks), figsize=(5.5 * len(tasks), 4), squeeze=False)
    for ax, t in zip(axes[0], tasks, strict=True):
        for r in doc["rows"]:
            if r["task"] == t and "score_history_um" in r:
                ax.semilogy(1e3 * np.maximum(np.array(r["score_history_um"]), 1e-9), label=r["method"])
        ax.set_title(label(t))
        ax.set_xlabel("iteration")
        ax.set_ylabel("score (nm): sqrt(contour^2 + w^2 tracking^2)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    b = io.BytesIO()
    fig.savefig(b, format="png", dpi=100)
    plt.close(fig)
    atomic_write(out / "leaderboard_iterations.png", b.getvalue())
    fig, ax = plt.subplots(figsize=(7, 3.5))
    rk = doc["ranking"]
    ax.bar([r["method"] for r in rk], [r["mean_rank"] for r in rk], color="tab:blue")
    ax.set_ylabel("mean rank over tasks (lower is better)")
    ax.tick_params(axis="x", labelrotation=30, labelsize=8)
    fig.tight_layout()
    b = io.BytesIO()
    fig.savefig(b, format="png", dpi=100)
    plt.close(fig)
    atomic_write(out / "leaderboard_score.png", b.getvalue())
