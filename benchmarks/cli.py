"""``stage-ilc leaderboard``, ``stage-ilc paper`` and ``stage-ilc reachable``: the benchmarks'
commands, added to the core command line through the entry-point group ``stage_env.cli.COMMAND_GROUP``."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from stage_env.cli import nonneg_int, pos_int, seeds_arg


def _budgets(text: str) -> dict[str, int]:
    out = {}
    for part in text.split(","):
        name, sep, value = part.partition("=")
        if not sep or not name.strip():
            raise argparse.ArgumentTypeError(f"expected METHOD=N,..., got {text!r}")
        out[name.strip()] = pos_int(value.strip())
    return out


def register(sub: argparse._SubParsersAction,
             handlers: dict[str, Callable[[argparse.Namespace], int]]) -> None:
    """Add ``leaderboard``, ``paper`` and ``reachable`` to ``sub``."""
    lb = sub.add_parser("leaderboard", help="rank tuners: tasks x methods x seeds, resumable")
    lb.add_argument("--tasks", default=None,
                    help="comma-separated (default: circle-200hz,square)")
    lb.add_argument("--methods", default=None,
                    help="comma-separated (default: pi,ilc,ilc+ccilc,ilc+nlccilc,noilc,ccnoilc,"
                         "random,cvxpy,casadi,optuna,rl,noilc-random,noilc-optuna,"
                         "ccnoilc-random,ccnoilc-optuna: SCHEME-TUNER is TUNER's weights of a "
                         "norm-optimal law)")
    lb.add_argument("--seeds", type=pos_int, default=3, help="evaluation seeds 0 ... N-1 (default 3)")
    lb.add_argument("--quick", action="store_true", help="small tuner budgets (about 15 min)")
    lb.add_argument("--budgets", type=_budgets, default=None,
                    help="METHOD=N,... budgets of some tuners (simulated trials; rl: steps), over "
                         "the tuners' defaults or --quick's")
    lb.add_argument("--drawn", type=nonneg_int, default=0,
                    help="also the first N stages of the class sweep's draw that have a reachable "
                         "reference (docs/reachable), written to OUT/stages (default 0)")
    lb.add_argument("--out", default="leaderboard-out", help="output folder (resumes if it exists)")
    lb.add_argument("--executor", choices=("local", "dask"), default="local")
    lb.add_argument("--address", default=None, help="Dask scheduler address (default: a LocalCluster)")

    pa = sub.add_parser("paper", help="reproduce the paper's experiments (tables and figures)")
    pa.add_argument("--out", default="paper-out", help="output folder (default: paper-out)")
    pa.add_argument("--iterations", type=nonneg_int, default=30,
                    help="the contour table's iteration (default: 30); runs go on to the score horizon")
    pa.add_argument("--seeds", type=seeds_arg, default=[0, 1, 2], help="default: 0,1,2")
    pa.add_argument("--tuner", choices=("cvxpy", "casadi", "random", "optuna", "none"),
                    default="cvxpy",
                    help="the tuner of the tuned-alike table: every scheme tuned by it with the same "
                         "budget (default: cvxpy, deterministic and about 10 s a task and scheme; "
                         "none: no such table)")
    pa.add_argument("--tuner-budget", type=pos_int, default=None,
                    help="its budget in simulated trials (default: the tuner's)")
    pa.add_argument("--retune", action="store_true",
                    help="tune the tuned-alike sets afresh (default: reuse those of OUT/tuned or "
                         "docs/paper/tuned made for the same task, scheme, tuner, budget, seed "
                         "and code)")
    from .reachable import add_arguments

    add_arguments(sub.add_parser(
        "reachable", help="the best the project reaches on a task: the reference of its defaults"))
    handlers["leaderboard"] = cmd_leaderboard
    handlers["paper"] = cmd_paper
    handlers["reachable"] = cmd_reachable


def cmd_reachable(args) -> int:
    from .reachable import cmd_reachable

    return cmd_reachable(args)


def cmd_leaderboard(args) -> int:
    from .leaderboard import ALL_METHODS, QUICK, TUNED_METHODS, run_leaderboard

    tasks = args.tasks.split(",") if args.tasks else list(QUICK["tasks"])
    if args.drawn:
        from pathlib import Path

        from .reachable import board_stages

        tasks += [str(p) for p in board_stages(args.drawn, Path(args.out) / "stages")]
    methods = args.methods.split(",") if args.methods else list(ALL_METHODS)
    budgets = dict(QUICK["budgets"]) if args.quick else {}
    budgets.update(args.budgets or {})
    unknown = sorted(set(budgets) - set(TUNED_METHODS))
    if unknown:
        raise ValueError(f"--budgets: {', '.join(unknown)} is not a tuner; choose from "
                         f"{', '.join(TUNED_METHODS)}")
    doc = run_leaderboard(tasks, methods, args.seeds, args.out, args.executor, args.address,
                          budgets=budgets or None, progress=True)
    for r in doc["ranking"]:
        z = r.get("mean_normalised")
        print(f"{r['place']:2d}. {r['method']:14s} mean rank {r['mean_rank']:.2f}"
              + ("" if z is None else f", mean normalised score {z:.4f}"))
    print(f"wrote {args.out}/leaderboard.md, .csv, .json and figures")
    return 0


def cmd_paper(args) -> int:
    from .paper import run_paper

    run_paper(args.out, iterations=args.iterations, seeds=args.seeds, progress=True,
              tuner=None if args.tuner == "none" else args.tuner, tuner_budget=args.tuner_budget,
              retune=args.retune)
    return 0
