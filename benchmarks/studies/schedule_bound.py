"""What a gain schedule can do that static gains cannot: a two-phase schedule within the condition.

``python -m benchmarks.studies.schedule_bound [--tasks circle-200hz,square] [--scheme ilc]
[--trials 2000] [--plant nominal|truth] [--workers 2] [--out schedule-bound-out]``

A schedule here is two gain sets of the PD law, ``A`` for learning iterations 1 ... k and ``B``
from k + 1 on, with ``k`` one of ``SWITCHES``; both sets keep to the robust monotone condition
(``design.robust_peak <= 1 - MARGIN``), so the schedule holds over any number of iterations
under the condition's long-trial approximation, as a shielded RL policy's does
(``tuning.rl.shield``). It is the simplest thing a policy that sees the iteration could learn:
large gains while the error is large, small ones near the floor, or the other way round.

Optuna's TPE (seed 0) searches both sets in the tuners' box (``params.search_to_params``, the
task's default Q order for both) and the switch, for ``--trials`` trials; each candidate is
run ``score.horizon`` iterations on ``--plant`` (the nominal model, as an RL tuner sees it, or
the truth plant, an oracle), seeds 0-2, and scored by the task's ranked score (a run that does
not hold scores ``tuning.base.NOT_HOLDING_PENALTY_UM`` more). The task's static defaults are
the first trial (``A = B``). The best schedule is judged on the truth plant, unseen seeds
101-103. Each study ends in ``OUT/<task>__<scheme>__<plant>.json`` (atomic; a rerun skips the
studies there) and ``OUT/schedule_bound_<plant>.md`` holds the table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import as_completed
from pathlib import Path

import numpy as np

from benchmarks.pool import process_pool
from benchmarks.studies.static_bound import JUDGE_SEEDS, SEARCH_SEEDS, gains_cell
from stage_env.atomic import atomic_write, atomic_write_json

#: the learning iterations after which the schedule switches from A to B
SWITCHES = (3, 5, 10, 20, 30)


def scheduled_run(sim, scheme: str, a, b, switch: int, seeds) -> dict:
    """``score.judge`` of runs on ``sim`` (one per seed) with gains ``a`` for learning
    iterations 1 ... ``switch`` and ``b`` after, ``score.horizon`` iterations."""
    from stage_env.score import judge
    from stage_env.simulate import LearningRun, noise_floor

    metrics = LearningRun(sim, scheme, list(seeds)).iterate(lambda i: a if i <= switch else b,
                                                            sim.task.score.horizon)
    return judge(metrics, sim.task.score, noise_floor(sim))


def study(task_name: str, scheme: str, trials: int, plant: str, late: dict | None = None) -> dict:
    """One study on ``task_name``'s ``plant``; ``late``: a gain set (dict) that holds ``B`` fixed,
    so that only ``A`` and the switch are searched."""
    import optuna

    from stage_env.design import MARGIN, RobustCondition, default_params
    from stage_env.params import action_dim, gain_row, params_to_search, search_to_params
    from stage_env.simulate import Simulator
    from stage_env.tasks import load_task
    from tuning.base import NOT_HOLDING_PENALTY_UM

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    task = load_task(task_name)
    sim = Simulator(task if plant == "truth" else task.with_nominal_truth())
    condition = RobustCondition(sim.model)
    defaults = default_params(task, scheme)
    order, ki_fb, kp_fb, fs = defaults.q_order, task.feedback.ki, task.feedback.kp, task.fs_hz
    from stage_env.gains import GainSet

    d = action_dim(scheme)
    fixed_b = None if late is None else GainSet.from_dict(late)
    s = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=0))
    for g in (defaults, fixed_b):  # the static defaults (A = B), and A = the fixed B
        if g is not None:
            z0 = params_to_search(g, scheme, ki_fb, kp_fb)
            s.enqueue_trial({**{f"a{j}": float(v) for j, v in enumerate(z0)},
                             **({} if fixed_b is not None else
                                {f"b{j}": float(v) for j, v in enumerate(z0)}),
                             "switch": SWITCHES[0]})
    evaluated: list[tuple[float, dict]] = []

    def feasible(g) -> bool:
        return bool(condition.peaks(gain_row(g)[None], scheme, order)[0] <= 1.0 - MARGIN)

    def objective(trial) -> float:
        za = np.array([trial.suggest_float(f"a{j}", -1.0, 1.0) for j in range(d)])
        k = trial.suggest_categorical("switch", SWITCHES)
        a = search_to_params(za, scheme, ki_fb, fs, order, kp_fb)
        if fixed_b is not None:
            b = fixed_b
        else:
            zb = np.array([trial.suggest_float(f"b{j}", -1.0, 1.0) for j in range(d)])
            b = search_to_params(zb, scheme, ki_fb, fs, order, kp_fb)
        if not (feasible(a) and feasible(b)):
            return 1e9
        j = scheduled_run(sim, scheme, a, b, k, SEARCH_SEEDS)
        score = float(j["score_um"]) + (0.0 if j["holds"] else NOT_HOLDING_PENALTY_UM)
        evaluated.append((score, {"a": a.to_dict(), "b": b.to_dict(), "switch": k}))
        return score

    t0 = time.perf_counter()
    s.optimize(objective, n_trials=trials)
    best_score, best = min(evaluated, key=lambda e: e[0])
    a, b = GainSet.from_dict(best["a"]), GainSet.from_dict(best["b"])
    truth = Simulator(task)
    j = scheduled_run(truth, scheme, a, b, best["switch"], JUDGE_SEEDS)
    static = scheduled_run(truth, scheme, defaults, defaults, 0, JUDGE_SEEDS)
    return {"task": task_name, "scheme": scheme, "plant": plant, "trials": trials,
            "late": "fixed" if fixed_b is not None else "searched",
            "simulated": len(evaluated), "best": best, "search_score_um": best_score,
            "judged": {"score_um": float(j["score_um"]), "holds": bool(j["holds"]),
                       "at_iteration_um": float(j["score_at_iteration_um"]),
                       "at_horizon_um": float(j["score_at_horizon_um"])},
            "defaults_score_um": float(static["score_um"]),
            "seconds": time.perf_counter() - t0}


def _job(args):
    return study(*args)


def table(docs: list[dict], floors: dict[str, float]) -> str:
    lines = ["| task | search on | B | simulated / trials | A: kp, kd, ki (x), Q cutoff | switch after | "
             "B: kp, kd, ki (x), Q cutoff | ranked score (nm) | defaults' (nm) | / defaults' | "
             "/ noise floor | holds |", "|---|---|---|---:|---|---:|---|---:|---:|---:|---:|---|"]
    for doc in docs:
        b, j = doc["best"], doc["judged"]
        lines.append(f"| {doc['task']} | {doc['plant']} | {doc.get('late', 'searched')} | "
                     f"{doc['simulated']} / {doc['trials']} | "
                     f"{gains_cell(b['a'])} | {b['switch']} | {gains_cell(b['b'])} | "
                     f"{j['score_um'] * 1e3:.3f} | {doc['defaults_score_um'] * 1e3:.3f} | "
                     f"{j['score_um'] / doc['defaults_score_um']:.2f} | "
                     f"{j['score_um'] / floors[doc['task']]:.2f} | {j['holds']} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.studies.schedule_bound",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default="circle-200hz,square")
    ap.add_argument("--scheme", default="ilc")
    ap.add_argument("--trials", type=int, default=2000, help="Optuna trials per task")
    ap.add_argument("--plant", choices=("nominal", "truth"), default="nominal")
    ap.add_argument("--late", default=None, metavar="STATIC_OUT",
                    help="hold B at the best static gains of the same plant and the defaults' Q "
                         "order from a benchmarks.studies.static_bound folder; search A and the switch")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="schedule-bound-out")
    args = ap.parse_args(argv)
    if args.trials < 1:
        print("schedule_bound: --trials must be >= 1", file=sys.stderr)
        return 2
    from stage_env.simulate import Simulator, noise_floor
    from stage_env.tasks import load_task

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = args.tasks.split(",")
    docs, jobs = [], []
    from stage_env.design import default_params

    tag = args.plant + ("__late" if args.late else "")
    for t in tasks:
        f = out / f"{t}__{args.scheme}__{tag}.json"
        late = None
        if args.late:
            order = default_params(load_task(t), args.scheme).q_order
            src = Path(args.late) / f"{t}__{args.scheme}__{args.plant}__q{order}.json"
            if not src.exists():
                print(f"schedule_bound: no static study {src}", file=sys.stderr)
                return 2
            late = json.loads(src.read_text())["best"]
        if f.exists():
            docs.append(json.loads(f.read_text()))
        else:
            jobs.append((t, args.scheme, args.trials, args.plant, late))
    with process_pool(args.workers) as pool:
        futures = [pool.submit(_job, j) for j in jobs]
        for n, fut in enumerate(as_completed(futures), 1):
            doc = fut.result()
            atomic_write_json(out / f"{doc['task']}__{doc['scheme']}__{tag}.json", doc, indent=2)
            docs.append(doc)
            print(f"[{n}/{len(jobs)}] {doc['task']}: {doc['seconds']:.0f} s", file=sys.stderr,
                  flush=True)
    floors = {t: noise_floor(Simulator(load_task(t))) for t in tasks}
    docs.sort(key=lambda d: tasks.index(d["task"]))
    text = table(docs, floors)
    atomic_write(out / f"schedule_bound_{tag}.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
