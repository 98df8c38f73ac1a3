"""``stage-ilc``: the command line (thin: parse, call the library, print).

The core's commands live here; ``tuning`` and ``benchmarks`` add theirs through the entry-point
group ``COMMAND_GROUP`` (``tuning.cli``, ``benchmarks.cli``).

Every error exits with status 2 and one line ``stage-ilc: error: ...`` on stderr, never a
traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Callable
from importlib.metadata import entry_points

import numpy as np

from .design import default_params, learns
from .gains import GainSet, NormOptimalWeights
from .registry import get_scheme


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        raise SystemExit(_fail(message))


def _fail(message: str) -> int:
    print(f"stage-ilc: error: {message}", file=sys.stderr)
    return 2


def load_noted(name: str):
    """The task ``name`` (``tasks.load_task``), with what was done to its path's data on the way
    in (``Trajectory.notes``: repeated points dropped or kept as dwells) printed on stderr, one
    ``stage-ilc: note: ...`` line each."""
    from .tasks import load_task

    task = load_task(name)
    for note in task.trajectory.notes:
        print(f"stage-ilc: note: {note}", file=sys.stderr)
    return task


def seeds_arg(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip() != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--seeds must be comma-separated whole numbers, got {text!r}"
        ) from None
    if not seeds or any(s < 0 for s in seeds):
        raise argparse.ArgumentTypeError(f"--seeds must be whole numbers >= 0, got {text!r}")
    return seeds


def nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {v}")
    return v


def _band(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO,HI in Hz, got {text!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise argparse.ArgumentTypeError(f"expected 0 < LO < HI, got {text!r}")
    return lo, hi


def pos_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return v


def _order(text: str) -> int | str:
    return "auto" if text == "auto" else pos_int(text)


def pos_int(text: str) -> int:
    v = nonneg_int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {v}")
    return v


#: the ``--scheme`` value that takes the scheme the design recommends for the task
AUTO = "auto"


def scheme_arg(text: str) -> str:
    """A registered scheme's name (``registry``) or ``auto`` (``resolve_scheme``), or
    argparse's one-line refusal."""
    if text == AUTO:
        return text
    try:
        return get_scheme(text).name
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{exc}, or {AUTO}") from None


def resolve_scheme(args, task) -> str:
    """``args.scheme``, or for ``auto`` the scheme the design recommends for ``task``
    (``design.recommended_scheme``: the paper's law unless the norm-optimal law ranks far
    below it on the nominal model), with a note on stderr saying why; ``auto`` with
    ``--gains`` is refused (a gain file is one law's)."""
    if args.scheme != AUTO:
        return args.scheme
    if getattr(args, "gains", None):
        raise ValueError("--scheme auto picks the law of the task's defaults; with --gains give "
                         "the scheme the gains are for")
    from .design import recommended_scheme

    rec = recommended_scheme(task)
    print(f"stage-ilc: note: --scheme auto: {rec.scheme} ({rec.reason})", file=sys.stderr)
    return rec.scheme


def core_parser() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    """The parser of the core commands, and its subparsers (for ``COMMAND_GROUP``'s commands)."""
    p = _Parser(prog="stage-ilc", description="ILC / CCILC on a two-axis flexure micro-motion stage")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    sub.add_parser("tasks", help="list the registered tasks")

    ev = sub.add_parser("evaluate", help="run learning iterations and report contour errors")
    ev.add_argument("task", help="registered task name or path to a TOML task spec")
    ev.add_argument("--scheme", type=scheme_arg, default="ilc+nlccilc",
                    help="default: ilc+nlccilc; auto: the law the design recommends for the task")
    ev.add_argument("--gains", help="gain set JSON (default: the task's defaults for the scheme)")
    ev.add_argument("--iterations", type=nonneg_int, default=30, help="default: 30")
    ev.add_argument("--seeds", type=seeds_arg, default=[0, 1, 2], help="default: 0,1,2")
    ev.add_argument("--json", action="store_true", help="print one JSON object")

    an = sub.add_parser("analyze", help="convergence numbers of the lifted system")
    an.add_argument("task")
    an.add_argument("--scheme", type=scheme_arg, default="ilc+nlccilc",
                    help="default: ilc+nlccilc; auto: the law the design recommends for the task")
    an.add_argument("--gains")
    an.add_argument("--route", choices=("auto", "dense", "matrix-free"), default="auto",
                    help="auto: dense up to 1000 samples per axis, matrix-free above")
    an.add_argument("--json", action="store_true")

    ex = sub.add_parser("excite", help="the identification experiment on the simulated stage: "
                                       "a multisine through the loop, recorded as identify reads it")
    ex.add_argument("task")
    ex.add_argument("--out", required=True, help="CSV file of the record")
    ex.add_argument("--seconds", type=pos_float, default=None,
                    help="record length in s (whole periods of about 0.2 s; default 10)")
    ex.add_argument("--band", type=_band, default=None,
                    help="LO,HI excited band in Hz (default: 2.5 Hz to a quarter of the sample "
                         "rate)")
    ex.add_argument("--rms-v", type=pos_float, default=None,
                    help="input RMS per axis in V (default 10)")
    ex.add_argument("--seed", type=nonneg_int, default=0, help="phases and noise (default 0)")

    idf = sub.add_parser("identify", help="fit each axis's model from a measured frequency "
                                          "response, swept-sine or periodic record (CSV)")
    idf.add_argument("data", help="CSV: freq_hz,x_re,x_im,y_re,y_im or freq_hz,x_mag,x_phase_deg,"
                                  "y_mag,y_phase_deg (um/V), t_s,u_x_v,u_y_v,x_um,y_um, or "
                                  "t_s,r_x_v,r_y_v,u_x_v,u_y_v,x_um,y_um (stage-ilc excite)")
    idf.add_argument("--out", required=True, help="TOML file to write the [nominal] section (and "
                                                  "from a periodic record [uncertainty]) to")
    idf.add_argument("--band", type=_band, default=None,
                     help="LO,HI fit band in Hz (default: a periodic record's excited lines; "
                          "else 1,100, where the paper's second-order model holds)")
    idf.add_argument("--order", type=_order, default=2,
                     help="model order (default 2: theta0, theta1, theta2; others as num, den), or "
                          "auto: the lowest of 2, 4, 6, 8 that fits a periodic record to within "
                          "1.5x its spread")
    idf.add_argument("--plot", default=None,
                     help="Bode PNG of data against fit (default: next to --out, .png)")

    le = sub.add_parser("learn", help="the ILC update for a real stage: one measured trial in, "
                                      "the next trial's feedforward out")
    le.add_argument("task")
    le.add_argument("--scheme", type=scheme_arg, default="ilc+nlccilc",
                    help="default: ilc+nlccilc; auto: the law the design recommends for the task")
    le.add_argument("--gains", default=None, help="gain-set JSON (default: the task's gains)")
    le.add_argument("--state", required=True, help="the learning state's folder")
    what = le.add_mutually_exclusive_group(required=True)
    what.add_argument("--init", action="store_true", help="start a state (the first input is zero)")
    what.add_argument("--trial", help="CSV of the measured trial: x_um,y_um, one row per sample")

    return p, sub


def _gains(args, task, scheme) -> GainSet | NormOptimalWeights:
    """``--gains`` (a gain set, or for the norm-optimal schemes their weights), else the task's
    defaults for the scheme."""
    if not args.gains:
        g = default_params(task, scheme)
        if get_scheme(scheme).pd and not learns(g):
            print(f"stage-ilc: note: the default {scheme} gains learn nothing: no candidate of the "
                  "design rule holds and ranks below the PI trial on the nominal model and the "
                  "class's edges (a path faster than learning within the robust condition "
                  "follows); give --gains or [gains] to learn", file=sys.stderr)
        return g
    return get_scheme(scheme).params_type.from_json(args.gains)


def cmd_tasks(args) -> int:
    from .tasks import registered_tasks

    for name, desc in registered_tasks().items():
        print(f"{name:14s} {desc}")
    return 0


def cmd_evaluate(args) -> int:
    from .runs import learning_run
    from .score import floor_ratio
    from .simulate import Simulator

    task = load_noted(args.task)
    args.scheme = resolve_scheme(args, task)
    gains = _gains(args, task, args.scheme)
    sim = Simulator(task)
    h = learning_run(task, args.scheme, gains, args.iterations, args.seeds, sim=sim,
                     progress=not args.json and sys.stderr.isatty())
    m = h.metrics
    fin = h.final()
    out = {
        "task": task.name,
        "scheme": args.scheme,
        "iterations": args.iterations,
        "seeds": args.seeds,
        "gains": gains.to_dict(),
        "history": [float(v) for v in m["contour_rms_um"].mean(axis=1)],
        "final": {
            "contour_rms_um": float(fin["contour_rms_um"].mean()),
            "contour_max_um": float(fin["contour_max_um"].mean()),
            "contour_rms_measured_um": float(fin["contour_rms_measured_um"].mean()),
            "contour_max_measured_um": float(fin["contour_max_measured_um"].mean()),
            "tracking_rms_um": [float(v) for v in fin["tracking_rms_um"].mean(axis=0)],
            "input_rms_v": [float(v) for v in fin["input_rms_v"].mean(axis=0)],
            "input_peak_v": [float(v) for v in fin["input_peak_v"].max(axis=0)],
        },
        "noise_floor_um": h.noise_floor_um,
        "diverged": bool(h.diverged.any()),
        "saturated": bool(m["saturated"].any()),
        **sim.period_fields(),
    }
    out.update(h.judge())
    out.update(floor_ratio(out, h.noise_floor_um))
    if args.json:
        print(json.dumps(out))
        return 0
    f = out["final"]
    print(f"{task.name}  {args.scheme}  {args.iterations} iterations  seeds {args.seeds}")
    if out["period_exact_samples"] != out["samples_per_period"]:
        print(f"  a period is {out['period_exact_samples']:.4g} samples: the trial ({sim.n} "
              f"samples) and the window use {sim.n_period} a period")
    print(f"  true contour error    RMS {f['contour_rms_um'] * 1e3:9.2f} nm   max "
          f"{f['contour_max_um'] * 1e3:9.2f} nm")
    print(f"  measured contour err  RMS {f['contour_rms_measured_um'] * 1e3:9.2f} nm   max "
          f"{f['contour_max_measured_um'] * 1e3:9.2f} nm")
    print(f"  tracking RMS x, y     {f['tracking_rms_um'][0] * 1e3:.2f}, "
          f"{f['tracking_rms_um'][1] * 1e3:.2f} nm")
    ratio = out["ratio_to_noise_floor"]
    print(f"  noise floor           {h.noise_floor_um * 1e3:9.3f} nm   (achieved / floor = "
          f"{ratio:.1f})" if ratio is not None else "  noise floor           0 (no noise)")
    print(f"  diverged {out['diverged']}   saturated {out['saturated']}")
    sc = out["score"]
    if "score_um" in out:
        print(f"  score (worst of iterations {sc['iteration']}-{sc['horizon']}, w = "
              f"{sc['tracking_weight']:g})  {out['score_um'] * 1e3:.2f} nm   at {sc['iteration']}: "
              f"{out['score_at_iteration_um'] * 1e3:.2f} nm   at {sc['horizon']}: "
              f"{out['score_at_horizon_um'] * 1e3:.2f} nm   holds {out['holds']}")
    else:
        print(f"  score: {out['score_note']} (--iterations {sc['horizon']})")
    return 0


def _analyze_norm_optimal(args, task, weights) -> int:
    """``analyze`` of a norm-optimal law (``lifted.analyze_norm_optimal``), printed."""
    from .design import MARGIN
    from .lifted import analyze_norm_optimal
    from .noilc import DENSE_MAX

    res = {"task": task.name, "scheme": args.scheme,
           **analyze_norm_optimal(task, args.scheme, weights)}
    n = res.pop("samples")
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"{task.name}  {args.scheme}")
    if res["norm2_lifted"] is None:
        print(f"  lifted input map: not formed above {DENSE_MAX} samples per axis ({n})")
    else:
        print(f"  lifted input map, nominal: norm2 {res['norm2_lifted']:.6f}, rho "
              f"{res['rho_lifted']:.6f}  (finite trial, exact)")
    print("  per frequency (long-trial approximation, from the window's fundamental up):")
    print(f"  contraction on the nominal model  {res['contraction']:.6f}")
    print(f"  robust peak (uncertainty class)   {res['robust_peak']:.6f}  (rule: <= {1 - MARGIN:g})")
    print(f"  robust peak, all frequencies      {res['robust_peak_all']:.6f}  (rule: <= 1)")
    print(f"  robust monotone                   {res['robust_monotone']}")
    return 0


def cmd_analyze(args) -> int:
    from .lifted import analyze

    task = load_noted(args.task)
    args.scheme = resolve_scheme(args, task)
    gains = _gains(args, task, args.scheme)
    if get_scheme(args.scheme).norm_optimal:
        return _analyze_norm_optimal(args, task, gains)
    res = analyze(task, args.scheme, gains, route=args.route)
    res = {"task": task.name, "scheme": args.scheme, **res}
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"{task.name}  {args.scheme}  M is {res['size']} x {res['size']}  (route: {res['route']})")
    for k in ("rho", "rho_upper_gain", "norm2", "norm2_robust"):
        if res[k] is None:
            b = res.get(k + "_bound")
            if b is not None:
                verdict = "< 1" if b < 1 else ">= 1"
                print(f"  {k:16s} <= {b:.6f}  ({verdict}; ARPACK did not resolve it: weighted-norm "
                      f"bound, gamma {res[k + '_bound_gamma']})")
            else:
                print(f"  {k:16s} not converged")
            continue
        verdict = "< 1" if res[k] < 1 else ">= 1"
        print(f"  {k:16s} {res[k]:.6f}  ({verdict})")
    for note in res.get("notes", []):
        print(f"  note: {note}")
    print(f"  freq_bound       x {res['freq_bound'][0]:.6f}  y {res['freq_bound'][1]:.6f}")
    return 0


def cmd_excite(args) -> int:
    from .atomic import atomic_write
    from .excite import RMS_V, SECONDS, excite

    rec = excite(args.task, SECONDS if args.seconds is None else args.seconds, args.band,
                 RMS_V if args.rms_v is None else args.rms_v, args.seed)
    atomic_write(args.out, rec.csv_text())
    n_p = rec.period
    fs = 1.0 / (rec.t_s[1] - rec.t_s[0])
    lines = np.concatenate(rec.lines) * fs / n_p
    print(f"wrote {args.out}: {rec.t_s.size / fs:.3g} s at {fs:g} Hz, {rec.t_s.size // n_p} periods "
          f"of {n_p} samples, {lines.size} lines {lines.min():.3g}-{lines.max():.4g} Hz "
          f"({rec.lines[0].size} x, {rec.lines[1].size} y), input RMS "
          f"{np.sqrt(np.mean(rec.u_v**2, axis=1)).round(2).tolist()} V, peak "
          f"{np.abs(rec.u_v).max():.3g} V; next: stage-ilc identify {args.out} --order 4 --out "
          "MODEL.toml")
    return 0


def cmd_identify(args) -> int:
    from pathlib import Path

    from .atomic import atomic_write
    from .identify import (
        auto_order,
        bode_png,
        fit_axis,
        identified_uncertainty,
        modes_hz,
        nominal_toml,
        read_response,
        spread_share,
        uncertainty_toml,
    )

    resp = read_response(args.data)
    periodic = resp.sigma is not None
    band = args.band or ((float(resp.f_hz.min()), float(resp.f_hz.max())) if periodic
                         else (1.0, 100.0))
    f, h = resp.f_hz, resp.h
    if args.order == "auto":
        fits = auto_order(resp, band)
        print(f"--order auto: order {len(fits[0].den) - 1}")
    else:
        fits = tuple(fit_axis(f, h[a], band, args.order, resp.fs_hz) for a in range(2))
    for a, (name, fit) in enumerate(zip(("x", "y"), fits, strict=True)):
        if len(fit.den) == 3:
            t0, t1, t2 = fit.theta()
            what = f"theta0 {t0:.6g}, theta1 {t1:.6g}, theta2 {t2:.6g}"
        else:
            what = f"num {fit.num.tolist()}, den {[float(f'{v:.6g}') for v in fit.den]}"
        noise = ""
        if periodic:
            noise = f" (the gauge noise's share {spread_share(resp, a, band, False):.2%})"
        modes = ", ".join(f"{fm:.5g} Hz (damping {z:.3g})" for fm, z in modes_hz(fit))
        print(f"{name}: {what}; fit error {fit.fit_error:.2%} RMS over {fit.points} frequencies "
              f"in {band[0]:g}-{band[1]:g} Hz{noise}; resonances: {modes or 'none'}")
    text = nominal_toml(fits)
    ic = None
    if periodic:
        ic = identified_uncertainty(resp, fits, band)
        u = ic.uncertainty
        print(f"uncertainty: relative error {u.relative_error:.3g} below {u.mode_min_hz:g} Hz, "
              f"pole scale 1 -+ {u.pole_range[1] - 1:.3g}, coupling {u.coupling:.3g}")
        text += uncertainty_toml(ic)
    out = Path(args.out)
    atomic_write(out, text)
    plot = Path(args.plot) if args.plot else out.with_suffix(".png")
    atomic_write(plot, bode_png(f, h, fits, band, resp.fs_hz, ic))
    print(f"wrote {out} and {plot}")
    return 0


def cmd_learn(args) -> int:
    from .learn import LearningState

    task = load_noted(args.task)
    args.scheme = resolve_scheme(args, task)
    st = LearningState(args.state, task, args.scheme, _gains(args, task, args.scheme))
    doc = st.init() if args.init else st.apply(args.trial)
    last = doc["history"][-1] if doc["history"] else None
    note = "" if last is None else (
        f"; trial {last['iteration']}: measured contour RMS {last['contour_rms_measured_um'] * 1e3:.2f} nm, "
        "tracking RMS " + ", ".join(f"{v * 1e3:.2f}" for v in last["tracking_rms_measured_um"]) + " nm")
    print(f"iteration {doc['iteration']}{note}; wrote {st.folder / 'next_input.csv'}")
    return 0


#: the entry-point group through which the packages above the core (``tuning``: ``tune`` and
#: ``evaluate --policy``; ``benchmarks``: ``leaderboard`` and ``paper``) add their commands, so
#: that the core never imports its clients; each entry point is a function ``register(sub,
#: handlers)`` that adds its subparsers to ``sub`` and its handlers to ``handlers``
COMMAND_GROUP = "stage_ilc.commands"

CORE_HANDLERS: dict[str, Callable[[argparse.Namespace], int]] = {
    "tasks": cmd_tasks, "evaluate": cmd_evaluate, "analyze": cmd_analyze,
    "identify": cmd_identify, "excite": cmd_excite, "learn": cmd_learn}


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, Callable[[argparse.Namespace], int]]]:
    """The parser of the core commands and of every installed ``COMMAND_GROUP`` entry point,
    and the handler of each command."""
    p, sub = core_parser()
    handlers = dict(CORE_HANDLERS)
    for ep in sorted(entry_points(group=COMMAND_GROUP), key=lambda e: e.name):
        ep.load()(sub, handlers)
    return p, handlers


def main(argv: list[str] | None = None) -> int:
    parser, handlers = build_parser()
    args = parser.parse_args(argv)
    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            return handlers[args.command](args)
    except (ValueError, RuntimeError, OSError) as exc:
        return _fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    except KeyboardInterrupt:
        return _fail("interrupted")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
