"""How far static gains can go: the best gain set within the robust condition, per Q order.

``python -m benchmarks.studies.static_bound [--tasks circle-200hz,square] [--scheme ilc] [--trials 1500]
[--orders 2,4,6,8] [--plant truth|nominal] [--workers 2] [--out static-bound-out]``

The tuners see the nominal model only. With ``--plant truth`` (the default) this benchmark
gives an optimiser what no tuner has, the task's **truth plant** (an oracle), and asks how low
a static gain set of the PD law can rank there while it keeps to the same robust monotone
condition (``design.robust_peak <= 1 - MARGIN``) as the defaults and the tuners: the bound
against which the tuners' criterion ("at most 0.8x the defaults' ranked score, or 1.5x the
noise floor") is measured, since a tuner that sees only the nominal model cannot, except by
chance, rank below it. With ``--plant nominal`` the same search sees what a tuner sees, and it
measures what a tuner that also searched Q's order could find.

For each task and Q order, Optuna's TPE (seed 0) searches the tuners' box (``tuning.base``'s
``search_to_params``: PD gains, the integral gain, the Q cutoff; the order fixed per study,
the task's default gains, with the study's order, its first trial) for ``--trials`` trials,
scoring each candidate by ``tuning.base.Objective`` on the plant, seeds 0-2 (a candidate that
breaks the condition is rejected before it is simulated). The best of each study, and the
task's defaults, are then judged on the truth plant, unseen seeds 101-103 (``stage-ilc
evaluate --seeds 101,102,103``'s score). One study per (task, order) runs in a worker of its
own; each ends in ``OUT/<task>__<scheme>__<plant>__q<order>.json`` (written atomically; a rerun
skips the studies already there), and ``OUT/static_bound_<plant>.md`` holds the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import as_completed
from pathlib import Path

from benchmarks.pool import process_pool
from benchmarks.reachable import JUDGE_SEEDS, SEARCH_SEEDS, judged, search  # noqa: F401 (the judge)
from stage_env.atomic import atomic_write, atomic_write_json


def study(task_name: str, scheme: str, order: int, trials: int, plant: str = "truth") -> dict:
    """One Optuna TPE study of ``trials`` trials on ``task_name``'s ``plant`` ("truth": the
    oracle; "nominal": the model a tuner sees), Q of ``order``, its first trial the defaults
    (``reachable.search`` without its local phase); its best is judged on the truth plant."""
    from stage_env.tasks import load_task

    return {"task": task_name, **search(load_task(task_name), scheme, order, trials, plant,
                                        local=False)}


def _job(args):
    return study(*args)


def gains_cell(g: dict) -> str:
    """A table cell of a gain set's dict (``GainSet.to_dict``): kp, kd, ki of x, Q cutoff."""
    return f"{g['kp'][0]:.3g}, {g['kd'][0]:.3g}, {g['ki'][0]:.4g}, {g['q_cutoff_hz']:.0f} Hz"


def table(docs: list[dict], defaults: dict[str, dict], floors: dict[str, float]) -> str:
    lines = ["| task | Q order | simulated / trials | best: kp, kd, ki (x), Q cutoff | ranked score "
             "(nm) | / defaults' | / noise floor | holds |", "|---|---:|---:|---|---:|---:|---:|---|"]
    for task, d in defaults.items():
        lines.append(f"| {task} | defaults ({d['q_order']}) | - | {d['gains']} | "
                     f"{d['score_um'] * 1e3:.3f} | 1.00 | {d['score_um'] / floors[task]:.2f} | "
                     f"{d['holds']} |")
        for doc in sorted((x for x in docs if x["task"] == task), key=lambda x: x["q_order"]):
            if doc["best"] is None:
                lines.append(f"| {task} | {doc['q_order']} | 0 / {doc['trials']} | none meets "
                             "the condition | - | - | - | - |")
                continue
            b, j = doc["best"], doc["judged"]
            lines.append(f"| {task} | {doc['q_order']} | {doc['simulated']} / {doc['trials']} | "
                         f"{gains_cell(b)} | {j['score_um'] * 1e3:.3f} | "
                         f"{j['score_um'] / d['score_um']:.2f} | {j['score_um'] / floors[task]:.2f} | "
                         f"{j['holds']} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.studies.static_bound",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default="circle-200hz,square")
    ap.add_argument("--scheme", default="ilc")
    ap.add_argument("--trials", type=int, default=1500, help="Optuna trials per (task, order) study")
    ap.add_argument("--orders", default="2,4,6,8", help="the Q orders, one study each")
    ap.add_argument("--plant", choices=("truth", "nominal"), default="truth",
                    help="what the search simulates: the truth plant (the oracle) or the nominal "
                         "model (what a tuner sees); the best is judged on the truth plant")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="static-bound-out")
    args = ap.parse_args(argv)
    try:
        orders = [int(v) for v in args.orders.split(",")]
        if args.trials < 1 or any(not 1 <= o <= 8 for o in orders):
            raise ValueError
    except ValueError:
        print("static_bound: --trials must be >= 1 and --orders whole numbers in 1 ... 8",
              file=sys.stderr)
        return 2
    from stage_env.design import default_params
    from stage_env.simulate import Simulator, noise_floor
    from stage_env.tasks import load_task

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = args.tasks.split(",")
    jobs, docs = [], []
    for t in tasks:
        for o in orders:
            f = out / f"{t}__{args.scheme}__{args.plant}__q{o}.json"
            if f.exists():
                docs.append(json.loads(f.read_text()))
            else:
                jobs.append((t, args.scheme, o, args.trials, args.plant))
    with process_pool(args.workers) as pool:
        futures = {pool.submit(_job, j): j for j in jobs}
        for n, fut in enumerate(as_completed(futures), 1):
            doc = fut.result()
            atomic_write_json(out / f"{doc['task']}__{doc['scheme']}__{doc['plant']}__q{doc['q_order']}.json",
                              doc, indent=2)
            docs.append(doc)
            print(f"[{n}/{len(jobs)}] {doc['task']} q{doc['q_order']}: {doc['seconds']:.0f} s",
                  file=sys.stderr, flush=True)
    defaults, floors = {}, {}
    for t in tasks:
        task = load_task(t)
        g = default_params(task, args.scheme)
        defaults[t] = {**judged(task, args.scheme, g), "q_order": g.q_order,
                       "gains": gains_cell(g.to_dict())}
        floors[t] = noise_floor(Simulator(task))
    text = table(docs, defaults, floors)
    atomic_write(out / f"static_bound_{args.plant}.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
