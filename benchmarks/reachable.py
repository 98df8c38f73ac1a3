"""What is reachable on a stage: the reference every default, tuner and policy is judged against.

``python -m benchmarks.reachable [TASK ...] [--drawn N] [--schemes all] [--search SCHEMES]
[--orders 2,4] [--trials 200] [--plant truth|nominal] [--workers 2] [--out reachable-out]``
(``stage-ilc reachable`` is the same command.)

A default that ranks 8 nm is good on a stage where nothing does better than 7 nm and poor on one
where 0.5 nm can be had; the PI trial and the noise floor do not tell them apart. The
**reachable reference** of a task is the lowest ranked score (``score.judge``: the worst trial
from the score's iteration to its horizon, 30 ... 200 by default) that the project finds there
for a law that **holds**, judged on the task's truth plant on seeds ``JUDGE_SEEDS`` (101-103, as
``stage-ilc evaluate --seeds 101,102,103``), among:

- every learning scheme's designed defaults (``design.default_params``): the reference is never
  above the defaults;
- for every searched scheme (``--search``, default every one) and every Q order of
  ``--orders``, the best of a search of ``--trials`` trials over the tuners' search box
  (``params.search_to_params``: the PD and integral gains, or the norm-optimal weights, and the
  Q cutoff; the order fixed per search): half of them an Optuna TPE study (seed 0) whose first
  trial is the scheme's defaults with that order (the global phase), then Nelder-Mead from its
  best point (the local phase: on ``circle-200hz``, ``ilc+nlccilc`` at Q order 4, 400 TPE
  trials alone find nothing below the defaults; 100 of each find 0.84x their score). A
  candidate that breaks the robust monotone condition the defaults keep
  (``tuning.base.Objective``) is rejected before it is simulated, so the reference stays
  within what the design may use. Each trial is scored
  on ``--plant``'s runs of seeds ``SEARCH_SEEDS`` (0-2); the study's best is then judged on
  the truth plant's unseen ``JUDGE_SEEDS``. ``--plant truth`` (the default) hands the search
  what no tuner sees, the truth plant (an oracle: the reference is what the laws can reach
  there, not what a tuner would find from the nominal model); ``nominal`` searches the nominal
  model, as a tuner does.

A task's record (``reachable.json``) holds the reference (its score, the law and source that
reach it), the noise floor (``simulate.noise_floor``), and, per scheme, its defaults' score as a
multiple of the reference and of the floor, and its best searched score; plus the recommended
scheme (``design.recommend`` of the candidates' nominal scores that ``recommended.json``
keeps, as ``design.recommended_scheme`` decides) and its defaults' multiple. Tasks: named tasks or task
files, and ``--drawn N``, the first N stages of the class sweep's fixed draw
(``benchmarks.sweep.draw_specs``; those the task loader refuses are listed, not used).

Every study ends in ``OUT/<task>__<key>/<scheme>__q<order>.json``, a scheme's defaults'
judgement in ``.../<scheme>__defaults.json``, the recommendation's scores in
``.../recommended.json``, the record in ``.../reachable.json`` (written atomically; ``key``: a
digest of the task's spec and reference path, so a changed task is never matched with an old
result); a rerun skips what is there, so an interrupted run resumes. ``OUT/reachable.md`` is
the table. Cost, on one core of the 2-core VM of benchmarks/README: a study of 200 trials takes
6 s (``ilc+nlccilc`` on ``circle-200hz``, 500 samples a trial), 14 s (``ilc`` on ``square``)
and 31 s (``noilc`` on ``circle-200hz``: its Riccati sweeps).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from concurrent.futures import as_completed
from pathlib import Path

import numpy as np

from benchmarks.report import spread
from stage_env.atomic import atomic_write, atomic_write_json

#: the search's own noise seeds (the tuners' seeds 0-2), never the judge's
SEARCH_SEEDS = (0, 1, 2)
#: the judge's seeds: unseen by every search, as ``evaluate --seeds 101,102,103``
JUDGE_SEEDS = (101, 102, 103)
#: trials per study: the best judged score improves by 3.9 % from 100 to 200 trials and 0.2 %
#: from 200 to 400 on ``circle-200hz`` (``ilc+nlccilc``, Q order 4), by 0.3 % and 0.1 % on
#: ``square`` (``ilc``, order 4)
TRIALS = 200
#: the local phase's first step from the global phase's best point, in search-box units (the box
#: is [-1, 1] per parameter: 2.5 % of its width)
LOCAL_STEP = 0.05
#: the value a search sees for a point that breaks the robust condition [um] (no simulation)
REJECTED_UM = 1e9
#: the Q orders searched (the design rule's orders: 2 and 4)
ORDERS = (2, 4)
#: floors below this [um] (1 pm: gauges of that noise) give no multiple of the floor (a drawn
#: stage with 1e-13 um of noise would rank 1e11x its floor)
FLOOR_MIN_UM = 1e-6


def stage_key(task) -> str:
    """A 12-digit digest of ``task``'s spec and its reference path (a sampled path's points are
    in a file that the spec only names: the digest holds the file's name, not its folder, so
    that a checkout elsewhere finds the same records)."""
    from stage_env.model import Model

    spec = dict(task.spec)
    if "file" in spec.get("trajectory", {}):
        spec["trajectory"] = {**spec["trajectory"], "file": Path(spec["trajectory"]["file"]).name}
    h = hashlib.sha256(json.dumps(spec, sort_keys=True, default=repr).encode())
    h.update(np.ascontiguousarray(Model.of(task).reference).tobytes())
    return h.hexdigest()[:12]


#: where the references of the named and drawn stages are kept (``docs/reachable``)
REFERENCES = Path(__file__).resolve().parents[1] / "docs" / "reachable"


def reference_um(task, folder: str | Path = REFERENCES) -> float | None:
    """The reachable reference's score [um] of ``task`` in ``folder`` (the record of a run of
    this module whose stage key is ``task``'s: a changed task finds none), or None."""
    key = stage_key(task)
    for path in sorted(Path(folder).glob(f"*__{key}/reachable.json")):
        rec = json.loads(path.read_text())
        if rec.get("key") == key and rec.get("reference"):
            return float(rec["reference"]["score_um"])
    return None


def normalised(score_um: float, reference_um: float, pi_um: float) -> float:
    """The ranked score placed between the stage's reachable reference (0) and its PI trial
    (1) on a log scale: ``log(score / reference) / log(pi / reference)``, the share of the
    decades between the feedback alone and the best the project finds on that stage that is
    still left. Below 0: better than the reference; above 1: worse than the feedback alone.
    (A linear placement ``(score - reference) / (pi - reference)`` puts every learning method
    at 0.000-0.017 on ``circle-200hz`` and ``square``, whose PI trial is 880x and 23x the
    reference (docs/leaderboard): the feedback alone would set the scale.) ``ValueError`` for a
    number that is not finite and > 0, or a PI trial at or below the reference (nothing to
    learn: no scale to place a score on)."""
    vals = (score_um, reference_um, pi_um)
    if not all(isinstance(v, int | float) and np.isfinite(v) and v > 0 for v in vals):
        raise ValueError(f"normalised: the score, reference and PI trial must be finite numbers "
                         f"> 0, got {vals!r}")
    if pi_um <= reference_um:
        raise ValueError(f"normalised: the PI trial ({pi_um:.4g} um) must lie above the reference "
                         f"({reference_um:.4g} um)")
    return float(np.log(score_um / reference_um) / np.log(pi_um / reference_um))


def judged(task, scheme: str, params) -> dict:
    """The truth-plant run of ``params`` on ``JUDGE_SEEDS`` to the score's horizon: its ranked
    score [um], whether it holds, and its score at the score's iteration and horizon [um]."""
    from stage_env.runs import learning_run

    j = learning_run(task, scheme, params, iterations=task.score.horizon,
                     seeds=list(JUDGE_SEEDS)).judge()
    return {"score_um": float(j["score_um"]), "holds": bool(j["holds"]),
            "at_iteration_um": float(j["score_at_iteration_um"]),
            "at_horizon_um": float(j["score_at_horizon_um"])}


def search(task, scheme: str, order: int, trials: int = TRIALS, plant: str = "truth",
           local: bool = True) -> dict:
    """A search of ``trials`` trials of ``scheme``'s parameters with Q of ``order`` on
    ``task``'s ``plant`` ("truth" or "nominal"), seeds ``SEARCH_SEEDS``, within the robust
    condition (``tuning.base.Objective``): an Optuna TPE study (seed 0) from the defaults, then,
    with ``local``, Nelder-Mead from its best for the second half of the trials (without: TPE
    for all of them). Its best is judged on the truth plant (``judged``). Returns the record:
    ``best`` (the parameters' dict, None where no trial met the condition),
    ``search_score_um``, ``judged``, ``simulated``, ``rejected``, ``seconds``."""
    import optuna
    from scipy.optimize import minimize

    from stage_env.design import default_params
    from stage_env.params import action_dim, params_to_search
    from stage_env.simulate import Simulator
    from tuning.base import Budget, Objective

    if plant not in ("truth", "nominal"):
        raise ValueError(f"plant must be 'truth' or 'nominal', got {plant!r}")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sim = Simulator(task if plant == "truth" else task.with_nominal_truth())
    obj = Objective(sim, scheme, Budget(10**12), seeds=list(SEARCH_SEEDS))
    names = [f"z{j}" for j in range(action_dim(scheme))]
    study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=0))
    try:
        z0 = params_to_search(default_params(task, scheme), scheme, task.feedback.ki,
                              task.feedback.kp)
        study.enqueue_trial({n: float(v) for n, v in zip(names, z0, strict=True)})
    except ValueError:  # the rule refuses the task: the search starts from TPE's own draws
        pass

    def objective(trial) -> float:
        return _boxed(obj, np.array([trial.suggest_float(n, -1.0, 1.0) for n in names]), scheme,
                      task, order)

    t0 = time.perf_counter()
    local = trials // 2 if local else 0
    study.optimize(objective, n_trials=trials - local)
    if local > 0 and obj.evaluations:  # the local phase, from the best point so far
        start = np.array([study.best_trial.params[n] for n in names])
        simplex = np.vstack([start, start + LOCAL_STEP * np.eye(len(names))])
        minimize(lambda z: _boxed(obj, z, scheme, task, order), start, method="Nelder-Mead",
                 options={"maxfev": local, "initial_simplex": np.clip(simplex, -1.0, 1.0),
                          "xatol": 1e-4, "fatol": 0.0})
    doc = {"scheme": scheme, "q_order": order, "trials": trials, "plant": plant,
           "simulated": len(obj.evaluations), "rejected": obj.rejected, "best": None}
    if obj.evaluations:
        best, score = min(obj.evaluations, key=lambda e: e[1])
        doc.update(best=best.to_dict(), search_score_um=score, judged=judged(task, scheme, best))
    doc["seconds"] = round(time.perf_counter() - t0, 2)
    return doc


def _boxed(obj, z: np.ndarray, scheme: str, task, order: int) -> float:
    """``obj``'s score [um] of the search-box point ``z`` (clipped to the box), ``REJECTED_UM``
    where it breaks the robust condition."""
    from stage_env.params import search_to_params

    value = obj(search_to_params(np.clip(z, -1.0, 1.0), scheme, task.feedback.ki, task.fs_hz,
                                 order, task.feedback.kp))
    return REJECTED_UM if np.isinf(value) else value


def defaults_judged(task, schemes) -> dict:
    """Every scheme's designed defaults judged on the truth plant (``judged``), with the
    parameters' dict; a scheme whose rule refuses the task has ``refused``, the reason."""
    from stage_env.design import default_params

    out = {}
    for scheme in schemes:
        try:
            g = default_params(task, scheme)
        except ValueError as exc:
            out[scheme] = {"refused": str(exc).splitlines()[0]}
            continue
        out[scheme] = {**judged(task, scheme, g), "params": g.to_dict()}
    return out


def reference(defaults: dict, studies: list[dict]) -> dict | None:
    """The reachable reference of a task from its ``defaults`` (``defaults_judged``) and its
    ``studies`` (``search``'s records): the candidate of least judged ranked score among those
    that hold (``scheme``, ``source``: "defaults" or "search q<order>", ``score_um``,
    ``params``); None where none holds."""
    found = [(d["score_um"], s, "defaults", d["params"]) for s, d in defaults.items()
             if "refused" not in d and d["holds"]]
    found += [(d["judged"]["score_um"], d["scheme"], f"search q{d['q_order']}", d["best"])
              for d in studies if d["best"] is not None and d["judged"]["holds"]]
    if not found:
        return None
    score, scheme, source, params = min(found, key=lambda f: f[0])  # stable: defaults first
    return {"score_um": score, "scheme": scheme, "source": source, "params": params}


def summarise(label: str, key: str, floor_um: float, defaults: dict, studies: list[dict],
              recommended: str | None) -> dict:
    """A task's record: the reference, the floor, and per scheme the defaults' ranked score and
    its multiples of the reference and the floor, and the best searched score."""
    ref = reference(defaults, studies)

    def ratio(a, b, least=0.0):
        return a / b if b and b > least and np.isfinite(a) else None

    per = {}
    for scheme, d in defaults.items():
        best = [x["judged"]["score_um"] for x in studies
                if x["scheme"] == scheme and x["best"] is not None and x["judged"]["holds"]]
        row = {"searched_um": min(best) if best else None}
        if "refused" in d:
            row["refused"] = d["refused"]
        else:
            row.update(score_um=d["score_um"], holds=d["holds"],
                       to_reference=ratio(d["score_um"], ref["score_um"]) if ref else None,
                       to_floor=ratio(d["score_um"], floor_um, FLOOR_MIN_UM))
        per[scheme] = row
    return {"task": label, "key": key, "floor_um": floor_um, "reference": ref,
            "recommended": recommended, "schemes": per}


def _done(path: Path, trials: int | None = None, plant: str | None = None,
          key: str | None = None) -> bool:
    """Whether ``path`` holds a record (a study: of ``trials`` trials on ``plant``; with
    ``key``: one that has it); a damaged file does not."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return (isinstance(doc, dict) and (key is None or key in doc)
            and (trials is None or (doc.get("trials") == trials and doc.get("plant") == plant)))


def _scheme_job(args) -> str:
    """One scheme on one task, in a pool worker: its defaults judged (``<scheme>__defaults.json``)
    and a study per Q order (``<scheme>__q<order>.json``), each written as it ends, those
    already there skipped (one design of the defaults serves them all)."""
    folder, task, scheme, orders, trials, plant = args
    if not _done(folder / f"{scheme}__defaults.json"):
        atomic_write_json(folder / f"{scheme}__defaults.json", defaults_judged(task, [scheme])[scheme])
    for order in orders:
        if not _done(folder / f"{scheme}__q{order}.json", trials, plant):
            atomic_write_json(folder / f"{scheme}__q{order}.json",
                              search(task, scheme, order, trials, plant))
    return scheme


def _recommend_job(args) -> str:
    """The candidates' nominal scores of a task's recommendation (``design.recommended_scheme``)
    into ``recommended.json`` (``scores_um`` None where the rule refuses the task), from which
    ``design.recommend`` decides."""
    from stage_env.design import recommended_scheme

    folder, task = args
    try:
        doc = {"scores_um": recommended_scheme(task).scores_um}
    except ValueError as exc:
        doc = {"scores_um": None, "refused": str(exc).splitlines()[0]}
    atomic_write_json(folder / "recommended.json", doc)
    return "recommended"


def run_reachable(stages: list[tuple[str, object]], schemes, orders=ORDERS, trials: int = TRIALS,
                  plant: str = "truth", out: str | Path = "reachable-out", workers: int = 2,
                  progress: bool = False, searched=None) -> list[dict]:
    """The reachable reference of each ``(label, task)`` of ``stages`` (``summarise``'s
    records, in order): one job per task and scheme (``_scheme_job``) and one for the
    recommendation over a pool of ``workers`` processes, every result written to ``out`` as it
    ends and reused by a rerun (the module docstring). ``searched``: the schemes whose
    parameters are searched (default: every one of ``schemes``); the others count with their
    defaults alone."""
    searched = list(schemes) if searched is None else list(searched)
    from tqdm import tqdm

    from stage_env.design import recommend
    from stage_env.simulate import Simulator, noise_floor

    from .pool import process_pool

    out = Path(out)
    folders, jobs = {}, []
    for label, task in stages:
        key = stage_key(task)
        folder = out / f"{label}__{key}"
        folder.mkdir(parents=True, exist_ok=True)
        folders[label] = (folder, key, task)
        for scheme in schemes:
            mine = tuple(orders) if scheme in searched else ()
            if not (_done(folder / f"{scheme}__defaults.json") and all(
                    _done(folder / f"{scheme}__q{o}.json", trials, plant) for o in mine)):
                jobs.append((_scheme_job, label, (folder, task, scheme, mine, trials, plant)))
        if not _done(folder / "recommended.json", key="scores_um"):
            jobs.append((_recommend_job, label, (folder, task)))
    bar = tqdm(total=len(jobs), desc="reachable", disable=not progress, file=sys.stderr)
    failed: dict[str, str] = {}
    with process_pool(workers) as pool:
        futures = {pool.submit(fn, a): label for fn, label, a in jobs}
        for fut in as_completed(futures):
            label = futures[fut]
            try:
                bar.set_postfix_str(f"{label} {fut.result()}")
            except Exception as exc:  # one task's failure ends neither the run nor the others
                failed[label] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                print(f"reachable: {label}: {failed[label]}", file=sys.stderr)
            bar.update()
    bar.close()
    records = []
    for label, (folder, key, task) in folders.items():
        if label in failed:
            records.append({"task": label, "key": key, "failed": failed[label]})
            continue
        defaults = {s: json.loads((folder / f"{s}__defaults.json").read_text()) for s in schemes}
        studies = [json.loads((folder / f"{s}__q{o}.json").read_text())
                   for s in schemes if s in searched for o in orders]
        scores = json.loads((folder / "recommended.json").read_text())["scores_um"]
        rec_scheme = None if scores is None else recommend(scores).scheme
        rec = summarise(label, key, noise_floor(Simulator(task)), defaults, studies, rec_scheme)
        atomic_write_json(folder / "reachable.json", rec, indent=1)
        records.append(rec)
    return records


def _cell(v, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def table(records: list[dict], schemes) -> str:
    """The Markdown table of ``records``: per task the floor and the reference (nm, with the law
    and source that reach it), then per scheme its defaults' ranked score as multiples of the
    reference / of the floor (a default that does not hold: its multiples, marked ``!``); the
    recommended scheme's multiple of the reference last."""
    head = ("| task | floor (nm) | reference (nm) | reached by | "
            + " | ".join(f"{s} / ref, / floor" for s in schemes) + " | recommended / ref |")
    lines = [head, "|" + "---|" * 4 + "---:|" * (len(schemes) + 1)]
    for r in records:
        if "failed" in r:
            lines.append(f"| {r['task']} | failed: {r['failed']} |")
            continue
        ref = r["reference"]
        cells = []
        for s in schemes:
            row = r["schemes"].get(s, {})
            if "refused" in row or not row:
                cells.append("refused")
                continue
            mark = "" if row["holds"] else " !"
            cells.append(f"{_cell(row['to_reference'])}, {_cell(row['to_floor'], '.1f')}{mark}")
        rec = r["schemes"].get(r["recommended"] or "", {})
        lines.append(f"| {r['task']} | {r['floor_um'] * 1e3:.3f} | "
                     f"{'-' if ref is None else format(ref['score_um'] * 1e3, '.3f')} | "
                     f"{'-' if ref is None else ref['scheme'] + ', ' + ref['source']} | "
                     + " | ".join(cells)
                     + f" | {r['recommended'] or '-'} {_cell(rec.get('to_reference'))} |")
    return "\n".join(lines) + "\n"


#: a default "within reach" when its ranked score is at most this multiple of the reference
WITHIN = 2.0
#: how many of the tasks furthest from the reference the class table lists
WORST = 10


def class_table(records: list[dict], schemes) -> str:
    """Over several tasks, per scheme and for the recommended scheme: how many tasks its
    defaults ran on and held on, their multiple of the reference and of the floor (median, 10-90
    %), and the share within ``WITHIN`` x of the reference; then the ``WORST`` tasks whose
    recommended defaults are furthest from their reference."""
    records = [r for r in records if "failed" not in r]
    lines = ["| scheme | tasks | hold | defaults / reference, median (10-90 %) | defaults / floor, "
             f"median (10-90 %) | within {WITHIN:g}x of the reference |", "|---|---:|---:|---:|---:|---:|"]
    rows = {s: [r["schemes"][s] for r in records if "holds" in r["schemes"].get(s, {})] for s in schemes}
    rows["recommended"] = [r["schemes"][r["recommended"]] for r in records
                           if "holds" in r["schemes"].get(r["recommended"] or "", {})]
    for s, got in rows.items():
        to_ref = [g["to_reference"] for g in got if g["to_reference"] is not None]
        near = sum(v <= WITHIN for v in to_ref)
        lines.append(f"| {s} | {len(got)} | {sum(g['holds'] for g in got)} | "
                     f"{spread(g['to_reference'] for g in got)} | {spread(g['to_floor'] for g in got)} | "
                     f"{near} of {len(to_ref)} |")
    far = sorted((r for r in records if r["schemes"].get(r["recommended"] or "", {}).get(
        "to_reference") is not None), key=lambda r: -r["schemes"][r["recommended"]]["to_reference"])
    lines += ["", "Furthest from the reference (the recommended scheme's defaults):"]
    lines += [f"- {r['task']}: {r['recommended']} {r['schemes'][r['recommended']]['to_reference']:.2f}x "
              f"(reached by {r['reference']['scheme']}, {r['reference']['source']})" for r in far[:WORST]]
    return "\n".join(lines) + "\n"


def _sweep_draw():
    """The class sweep's ``draw_specs``, ``spec_id`` and ``summary``; ``ValueError`` (one line)
    where its draw's library (Hypothesis, a dev dependency) is not installed."""
    try:
        from .sweep import draw_specs, spec_id, summary
    except ImportError as exc:  # the sweep's draw is Hypothesis's
        raise ValueError(f"--drawn needs the class sweep's draw ({exc.name} is not installed: pip "
                         "install -e '.[dev]')") from None
    return draw_specs, spec_id, summary


def _write_path(base: Path, rows: list) -> None:
    """A drawn sampled path's points as ``base/path.csv`` (``x_um,y_um``, every digit)."""
    base.mkdir(parents=True, exist_ok=True)
    atomic_write(base / "path.csv", "x_um,y_um\n" + "".join(f"{x!r},{y!r}\n" for x, y in rows))


def drawn_stages(count: int, folder: Path) -> tuple[list[tuple[str, object]], list[str]]:
    """The first ``count`` stages of the class sweep's fixed draw (``sweep.draw_specs``) as
    ``(label, task)``, label ``drawn-<sweep id>`` (a sampled path's points written to
    ``folder/<id>/path.csv``), and one line for each the task loader refuses."""
    from stage_env.tasks import task_from_dict

    draw_specs, spec_id, summary = _sweep_draw()
    folder = Path(folder).resolve()  # the loader reads ``path.csv`` from ``base``, relative to it
    stages, refused = [], []
    for spec, rows in draw_specs(count):
        sid = spec_id(spec, rows)
        base = folder / "paths" / sid
        if rows is not None:
            _write_path(base, rows)
        try:
            label = f"drawn-{sid}"
            stages.append((label, task_from_dict({**spec, "name": label}, name=label, base=base)))
        except ValueError as exc:
            refused.append(f"drawn-{sid} ({summary(spec, rows)}): {str(exc).splitlines()[0]}")
    return stages, refused


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)  # a float keeps its point and its digits, an int stays an int
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ValueError(f"no TOML value for {v!r}")


def spec_toml(spec: dict) -> str:
    """The TOML text of a task spec (``tasks.task_from_dict``'s dict: top-level scalars, tables
    of scalars and lists, tables of such tables), which ``load_task`` reads back as the same
    dict."""
    top = [f"{k} = {_toml_value(v)}" for k, v in spec.items() if not isinstance(v, dict)]
    out = top + [""] if top else []

    def table(name: str, d: dict) -> None:
        out.append(f"[{name}]")
        out.extend(f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, dict))
        out.append("")
        for k, v in d.items():
            if isinstance(v, dict):
                table(f"{name}.{k}", v)

    for k, v in spec.items():
        if isinstance(v, dict):
            table(k, v)
    return "\n".join(out)


#: the class sweep's draw that the board's stages and docs/reachable's references come from
#: (``sweep.draw_specs(BOARD_DRAW)``: a draw of another size is another set of stages)
BOARD_DRAW = 30


def stage_line(task) -> str:
    """One line that says what a stage is: its path, sample rate, axis models, truth plant and
    gauges."""
    from stage_env.plant import AxisModel

    tr, t = task.trajectory, task.truth
    path = {"sampledpath": "samples"}.get(type(tr).__name__.lower(), type(tr).__name__.lower())
    f = getattr(tr, "freq_hz", None)
    if f is None and hasattr(tr, "freq_x_hz"):
        path += f" {tr.freq_x_hz:.4g}/{tr.freq_y_hz:.4g} Hz"
    elif f is not None:
        path += f" {f:.4g} Hz"
    forms = "/".join("theta" if isinstance(m, AxisModel) else f"order {len(m.tf()[1]) - 1}"
                     for m in task.nominal)
    truth = [f"gain x{t.gain_scale_x:.3g}/{t.gain_scale_y:.3g}",
             f"poles x{t.pole_scale_x:.3g}/{t.pole_scale_y:.3g}"]
    if t.coupling:
        truth.append(f"coupling {t.coupling:.3g}")
    if t.flexible_mode_hz:
        truth.append(f"mode {t.flexible_mode_hz:.4g} Hz")
    if t.hysteresis:
        truth.append("hysteresis")
    if t.voltage_limit_v:
        truth.append(f"limit {t.voltage_limit_v:.3g} V")
    return (f"{path} x{task.periods}, fs {task.fs_hz / 1e3:g} kHz, axes {forms}; truth "
            f"{', '.join(truth)}; gauges {1e3 * task.noise.measurement_std_um:.3g} nm")


def board_stages(count: int, folder: str | Path, references: str | Path = REFERENCES
                 ) -> list[Path]:
    """The task files of the first ``count`` stages of the class sweep's draw of ``BOARD_DRAW``
    that the task loader takes and that have a reachable reference in ``references``, written
    to ``folder/<label>.toml`` (a sampled path's points to ``folder/paths/<id>/path.csv``), the
    same files on every call; ``ValueError`` where fewer than ``count`` qualify."""
    from stage_env.tasks import load_task

    draw_specs, spec_id, _ = _sweep_draw()
    folder = Path(folder).resolve()
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for spec, rows in draw_specs(BOARD_DRAW):
        if len(out) == count:
            break
        sid = spec_id(spec, rows)
        label = f"drawn-{sid}"
        spec = {**spec, "name": label}
        if rows is not None:
            _write_path(folder / "paths" / sid, rows)
            spec["trajectory"] = {**spec["trajectory"], "file": f"paths/{sid}/path.csv"}
        path = folder / f"{label}.toml"
        atomic_write(path, spec_toml(spec))
        try:
            task = load_task(str(path))
        except ValueError:
            continue
        if reference_um(task, references) is not None:
            out.append(path)
    if len(out) < count:
        raise ValueError(f"--drawn {count}: only {len(out)} of the class sweep's {BOARD_DRAW} "
                         "drawn stages load and have a reachable reference (docs/reachable)")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.reachable",
                                 description=__doc__.split("\n")[0])
    add_arguments(ap)
    args = ap.parse_args(argv)
    try:
        return cmd_reachable(args)
    except ValueError as exc:
        print(f"reachable: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """The command's arguments (``main`` and ``stage-ilc reachable``)."""
    from stage_env.cli import pos_int

    ap.add_argument("tasks", nargs="*", help="named tasks or task files")
    ap.add_argument("--drawn", type=pos_int, default=None,
                    help="also the first N stages of the class sweep's fixed draw")
    ap.add_argument("--schemes", default="all",
                    help="comma-separated learning schemes (default: all)")
    ap.add_argument("--search", default=None,
                    help="comma-separated schemes whose parameters are searched (default: those "
                         "of --schemes; the others count with their designed defaults alone)")
    ap.add_argument("--orders", default=",".join(map(str, ORDERS)),
                    help="the Q orders searched, one study each (default: "
                         f"{','.join(map(str, ORDERS))})")
    ap.add_argument("--trials", type=pos_int, default=TRIALS,
                    help=f"trials per study (default: {TRIALS})")
    ap.add_argument("--plant", choices=("truth", "nominal"), default="truth",
                    help="what the search simulates (default: truth, the oracle); every best is "
                         "judged on the truth plant")
    ap.add_argument("--workers", type=pos_int, default=2)
    ap.add_argument("--out", default="reachable-out", help="output folder (resumes if it exists)")


def cmd_reachable(args) -> int:
    """Run the command of ``args`` (``add_arguments``); a bad argument is a ``ValueError``."""
    from stage_env.registry import get_scheme, scheme_names
    from stage_env.tasks import load_task

    learning = scheme_names("pd", "norm_optimal")
    schemes = list(learning) if args.schemes == "all" else args.schemes.split(",")
    searched = schemes if args.search is None else args.search.split(",")
    if not set(searched) <= set(schemes):
        raise ValueError(f"--search: {', '.join(sorted(set(searched) - set(schemes)))} is not "
                         "among --schemes")
    for s in schemes:
        try:
            ok = get_scheme(s).learns
        except ValueError:
            ok = False
        if not ok:
            raise ValueError(f"--schemes: {s!r} is not a learning scheme; choose from "
                             f"{', '.join(learning)} or all")
    try:
        orders = [int(v) for v in args.orders.split(",")]
    except ValueError:
        orders = []
    if not orders or any(not 1 <= o <= 8 for o in orders):
        raise ValueError(f"--orders: whole numbers in 1 ... 8, got {args.orders!r}")
    if not args.tasks and not args.drawn:
        raise ValueError("give a task (a name or a task file) or --drawn N")
    try:
        import optuna  # noqa: F401 (the searches' sampler)
    except ImportError:
        raise ValueError("reachable needs optuna: pip install -e '.[tune]'") from None
    out = Path(args.out)
    stages = [(load_task(t).name, load_task(t)) for t in args.tasks]
    refused = []
    if args.drawn:
        drawn, refused = drawn_stages(args.drawn, out)
        stages += drawn
    records = run_reachable(stages, schemes, orders, args.trials, args.plant, out, args.workers,
                            progress=True, searched=searched)
    text = table(records, schemes)
    if len(records) > 1:
        text += "\n" + class_table(records, schemes)
    failed = [r for r in records if "failed" in r]
    if failed:
        print(f"reachable: {len(failed)} task(s) failed (their rows say why)", file=sys.stderr)
    if refused:
        text += "\nRefused by the task loader:\n" + "".join(f"- {r}\n" for r in refused)
    atomic_write(out / "reachable.md", text)
    print(text, end="")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
