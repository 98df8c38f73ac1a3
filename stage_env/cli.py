"""``stage-ilc``: the command line (thin: parse, call the library, print).

Every error exits with status 2 and one line ``stage-ilc: error: ...`` on stderr, never a
traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings

import numpy as np

from .gains import GainSet, NormOptimalWeights
from .schemes import ALL_SCHEMES, NORM_OPTIMAL, params_type


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        raise SystemExit(_fail(message))


def _fail(message: str) -> int:
    print(f"stage-ilc: error: {message}", file=sys.stderr)
    return 2


def _seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip() != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--seeds must be comma-separated whole numbers, got {text!r}"
        ) from None
    if not seeds or any(s < 0 for s in seeds):
        raise argparse.ArgumentTypeError(f"--seeds must be whole numbers >= 0, got {text!r}")
    return seeds


def _nonneg_int(text: str) -> int:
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


def _budgets(text: str) -> dict[str, int]:
    out = {}
    for part in text.split(","):
        name, sep, value = part.partition("=")
        if not sep or not name.strip():
            raise argparse.ArgumentTypeError(f"expected METHOD=N,..., got {text!r}")
        out[name.strip()] = _pos_int(value.strip())
    return out


def _pos_int(text: str) -> int:
    v = _nonneg_int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {v}")
    return v


def _timesteps(text: str) -> int:
    try:
        v = int(float(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--timesteps must be a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"--timesteps must be >= 1, got {text!r}")
    return v


def _scheme(text: str) -> str:
    if text not in ALL_SCHEMES:
        raise argparse.ArgumentTypeError(f"unknown scheme {text!r}; choose one of {', '.join(ALL_SCHEMES)}")
    return text


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="stage-ilc", description="ILC / CCILC on a two-axis flexure micro-motion stage")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    sub.add_parser("tasks", help="list the registered tasks")

    ev = sub.add_parser("evaluate", help="run learning iterations and report contour errors")
    ev.add_argument("task", help="registered task name or path to a TOML task spec")
    ev.add_argument("--scheme", type=_scheme, default="ilc+nlccilc", help="default: ilc+nlccilc")
    ev.add_argument("--gains", help="gain set JSON (default: the task's defaults for the scheme)")
    ev.add_argument("--policy", metavar="DIR",
                    help="an RL tuner's policy directory: run the policy in the loop beside the ILC "
                         "baseline (only load directories you trust: see `stage-ilc tune --help`)")
    ev.add_argument("--report", metavar="DIR", help="with --policy: write the table and PNG to DIR")
    ev.add_argument("--iterations", type=_nonneg_int, default=30, help="default: 30")
    ev.add_argument("--seeds", type=_seeds, default=[0, 1, 2], help="default: 0,1,2")
    ev.add_argument("--json", action="store_true", help="print one JSON object")

    an = sub.add_parser("analyze", help="convergence numbers of the lifted system")
    an.add_argument("task")
    an.add_argument("--scheme", type=_scheme, default="ilc+nlccilc", help="default: ilc+nlccilc")
    an.add_argument("--gains")
    an.add_argument("--route", choices=("auto", "dense", "matrix-free"), default="auto",
                    help="auto: dense up to 1000 samples per axis, matrix-free above")
    an.add_argument("--json", action="store_true")

    tu = sub.add_parser(
        "tune", help="tune the learning gains on the task's nominal model",
        description="Tune the learning gains on the task's nominal model (for --scheme noilc or "
                    "ccnoilc the norm-optimal weights, by default, random, optuna or rl). --method "
                    "rl trains a stable-baselines3 agent and writes a policy directory. SAFETY: its "
                    "model.zip and vecnormalize.pkl contain pickles, and loading a pickle from an untrusted "
                    "source runs its code; stage-ilc loads them only from the directory you name "
                    "(--resume), and `evaluate --policy` reads only the weights (policy.pth, "
                    "weights_only) after checking the manifest's schema and SHA-256 sums.")
    tu.add_argument("task")
    tu.add_argument("--method", required=True,
                    help="default, random, cvxpy, casadi, optuna or rl (see `tuning.METHODS`)")
    tu.add_argument("--scheme", type=_scheme, default="ilc+nlccilc", help="default: ilc+nlccilc")
    tu.add_argument("--budget", type=_pos_int, default=None,
                    help="simulated trials the tuner may use (default: the method's; for rl: "
                         "training steps, as --timesteps)")
    tu.add_argument("--seed", type=_nonneg_int, default=0, help="default: 0")
    tu.add_argument("--certificate", choices=("spectral", "monotone"), default="spectral",
                    help="what the result must pass: spectral (rho and rho_upper_gain <= 1 - "
                         "margin, default) or monotone (norm2 <= 1 - margin)")
    tu.add_argument("--margin", type=float, default=1e-3,
                    help="the certificate's margin below 1 (default 1e-3: below the numerical "
                         "uncertainty of rho on long trials)")
    tu.add_argument("--out", required=True,
                    help="gain set JSON to write (with a 'tuning' record); for rl: the policy "
                         "directory (gains.json is written in it)")
    rl = tu.add_argument_group("rl method")
    rl.add_argument("--algo", default="ppo", help="ppo (default) or sac")
    rl.add_argument("--timesteps", type=_timesteps, default=None,
                    help="training steps (default: n_timesteps of the algorithm's YAML)")
    rl.add_argument("--resume", action="store_true",
                    help="continue from the last checkpoint in --out (loads its pickles)")
    rl.add_argument("--n-envs", type=_pos_int, default=None, help="parallel runs (default: the YAML's)")
    rl.add_argument("--hyperparams", default=None, metavar="YAML",
                    help="hyperparameter file in the RL Zoo layout (default: tuning/rl/hyperparams/ALGO.yml)")
    rl.add_argument("--tensorboard", default=None, metavar="DIR",
                    help="TensorBoard log folder (needs the tensorboard package)")
    rl.add_argument("--checkpoint-every", type=_pos_int, default=None, metavar="STEPS",
                    help="steps between checkpoints in OUT/checkpoints (default 20000)")
    rl.add_argument("--max-minutes", type=float, default=None, help="stop training after this long")

    lb = sub.add_parser("leaderboard", help="rank tuners: tasks x methods x seeds, resumable")
    lb.add_argument("--tasks", default=None,
                    help="comma-separated (default: circle-200hz,square)")
    lb.add_argument("--methods", default=None,
                    help="comma-separated (default: pi,ilc,ilc+ccilc,ilc+nlccilc,noilc,ccnoilc,"
                         "random,cvxpy,casadi,optuna,rl,noilc-random,noilc-optuna,"
                         "ccnoilc-random,ccnoilc-optuna: SCHEME-TUNER is TUNER's weights of a "
                         "norm-optimal law)")
    lb.add_argument("--seeds", type=_pos_int, default=3, help="evaluation seeds 0 ... N-1 (default 3)")
    lb.add_argument("--quick", action="store_true", help="small tuner budgets (about 15 min)")
    lb.add_argument("--budgets", type=_budgets, default=None,
                    help="METHOD=N,... budgets of some tuners (simulated trials; rl: steps), over "
                         "the tuners' defaults or --quick's")
    lb.add_argument("--out", default="leaderboard-out", help="output folder (resumes if it exists)")
    lb.add_argument("--executor", choices=("local", "dask"), default="local")
    lb.add_argument("--address", default=None, help="Dask scheduler address (default: a LocalCluster)")

    idf = sub.add_parser("identify", help="fit each axis's model from a measured frequency "
                                          "response or swept-sine record (CSV)")
    idf.add_argument("data", help="CSV: freq_hz,x_re,x_im,y_re,y_im or freq_hz,x_mag,x_phase_deg,"
                                  "y_mag,y_phase_deg (um/V), or t_s,u_x_v,u_y_v,x_um,y_um")
    idf.add_argument("--out", required=True, help="TOML file to write the [nominal] section to")
    idf.add_argument("--band", type=_band, default=(1.0, 100.0),
                     help="LO,HI fit band in Hz (default 1,100: where the paper's second-order "
                          "model holds)")
    idf.add_argument("--order", type=_pos_int, default=2,
                     help="model order (default 2: theta0, theta1, theta2; others as num, den)")
    idf.add_argument("--plot", default=None,
                     help="Bode PNG of data against fit (default: next to --out, .png)")

    le = sub.add_parser("learn", help="the ILC update for a real stage: one measured trial in, "
                                      "the next trial's feedforward out")
    le.add_argument("task")
    le.add_argument("--scheme", default="ilc+nlccilc")
    le.add_argument("--gains", default=None, help="gain-set JSON (default: the task's gains)")
    le.add_argument("--state", required=True, help="the learning state's folder")
    what = le.add_mutually_exclusive_group(required=True)
    what.add_argument("--init", action="store_true", help="start a state (the first input is zero)")
    what.add_argument("--trial", help="CSV of the measured trial: x_um,y_um, one row per sample")

    pa = sub.add_parser("paper", help="reproduce the paper's experiments (tables and figures)")
    pa.add_argument("--out", default="paper-out", help="output folder (default: paper-out)")
    pa.add_argument("--iterations", type=_nonneg_int, default=30,
                    help="the contour table's iteration (default: 30); runs go on to the score horizon")
    pa.add_argument("--seeds", type=_seeds, default=[0, 1, 2], help="default: 0,1,2")
    pa.add_argument("--tuner", choices=("cvxpy", "casadi", "random", "optuna", "none"),
                    default="cvxpy",
                    help="the tuner of the tuned-alike table: every scheme tuned by it with the same "
                         "budget (default: cvxpy, deterministic and about 10 s a task and scheme; "
                         "none: no such table)")
    pa.add_argument("--tuner-budget", type=_pos_int, default=None,
                    help="its budget in simulated trials (default: the tuner's)")
    return p


def _gains(args, task, scheme) -> GainSet | NormOptimalWeights:
    """``--gains`` (a gain set, or for the norm-optimal schemes their weights), else the task's
    defaults for the scheme."""
    if not args.gains:
        return task.gains_for(scheme)
    return params_type(scheme).from_json(args.gains)


def cmd_tasks(args) -> int:
    from .tasks import registered_tasks

    for name, desc in registered_tasks().items():
        print(f"{name:14s} {desc}")
    return 0


def cmd_evaluate(args) -> int:
    from .score import floor_ratio
    from .simulate import Simulator, learning_run
    from .tasks import load_task

    if args.policy:
        return _evaluate_policy(args)
    if args.report:
        raise ValueError("--report needs --policy")
    task = load_task(args.task)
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


def _evaluate_policy(args) -> int:
    from tuning.rl.evaluate import evaluate_policy, write_report

    if args.gains:
        raise ValueError("give either --gains or --policy, not both")
    if args.iterations < 1:
        raise ValueError("--iterations must be >= 1 with --policy")
    doc = evaluate_policy(args.policy, args.task, args.seeds, args.iterations)
    if args.report:
        write_report(doc, args.report)
    if args.json:
        print(json.dumps(doc))
        return 0
    K = doc["iterations"]
    print(f"{doc['task']}  RL policy {args.policy} ({doc['scheme']})  {K} iterations  seeds {doc['seeds']}")
    print(f"  true contour RMS      policy {doc['policy_rms_um'][-1] * 1e3:9.2f} nm   ILC baseline "
          f"{doc['baseline_rms_um'][-1] * 1e3:9.2f} nm   ratio {doc['final_ratio_to_baseline']:.3f}")
    if "static_rms_um" in doc:
        print(f"  static gain set       {doc['static_rms_um'][-1] * 1e3:9.2f} nm (gains.json as fixed gains)")
    print(f"  noise floor           {doc['noise_floor_um'] * 1e3:9.3f} nm")
    print(f"  mean reward {doc['mean_reward']:.3f}   diverged runs {doc['diverged_runs']}")
    if args.report:
        print(f"  wrote {args.report}/rl_eval.md, .csv, .json, .png")
    return 0


def _analyze_norm_optimal(args, task, weights) -> int:
    """``analyze`` of a norm-optimal law: its input map's contraction per frequency on the
    nominal model and under the default-gain rule's uncertainty class (``design``)."""
    from .design import MARGIN, norm_optimal_holds, norm_optimal_peaks
    from .noilc import DENSE_MAX, nominal_factors
    from .simulate import Simulator

    sim = Simulator(task.with_nominal_truth())
    peaks = norm_optimal_peaks(sim, args.scheme, weights)
    exact = nominal_factors(sim, args.scheme, weights)
    res = {"task": task.name, "scheme": args.scheme, "weights": weights.to_dict(), **peaks,
           "robust_monotone": norm_optimal_holds(peaks), **exact}
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"{task.name}  {args.scheme}")
    if exact["norm2_lifted"] is None:
        print(f"  lifted input map: not formed above {DENSE_MAX} samples per axis ({sim.n})")
    else:
        print(f"  lifted input map, nominal: norm2 {exact['norm2_lifted']:.6f}, rho "
              f"{exact['rho_lifted']:.6f}  (finite trial, exact)")
    print("  per frequency (long-trial approximation, from the window's fundamental up):")
    print(f"  contraction on the nominal model  {peaks['contraction']:.6f}")
    print(f"  robust peak (uncertainty class)   {peaks['robust_peak']:.6f}  (rule: <= {1 - MARGIN:g})")
    print(f"  robust peak, all frequencies      {peaks['robust_peak_all']:.6f}  (rule: <= 1)")
    print(f"  robust monotone                   {res['robust_monotone']}")
    return 0


def cmd_analyze(args) -> int:
    from .lifted import analyze
    from .tasks import load_task

    task = load_task(args.task)
    gains = _gains(args, task, args.scheme)
    if args.scheme in NORM_OPTIMAL:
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


def cmd_tune(args) -> int:
    from tuning import get_tuner

    from .lifted import radius_text
    from .tasks import load_task

    rl_opts = (args.algo != "ppo", args.timesteps is not None, args.resume, args.n_envs is not None,
               args.hyperparams is not None, args.tensorboard is not None, args.max_minutes is not None,
               args.checkpoint_every is not None)
    if args.method == "rl":
        if args.timesteps is not None and args.budget is not None and args.timesteps != args.budget:
            raise ValueError("--timesteps and --budget disagree; give one")
        if args.max_minutes is not None and not args.max_minutes > 0:
            raise ValueError(f"--max-minutes must be > 0, got {args.max_minutes}")
        tuner = get_tuner("rl", out=args.out, algo=args.algo, resume=args.resume, n_envs=args.n_envs,
                          tensorboard=args.tensorboard, progress=sys.stderr.isatty(),
                          hyperparams=args.hyperparams, max_minutes=args.max_minutes,
                          checkpoint_every=args.checkpoint_every)
        budget = args.timesteps if args.timesteps is not None else args.budget
    else:
        if any(rl_opts):
            raise ValueError("--algo, --timesteps, --resume, --n-envs, --hyperparams, --tensorboard, "
                             "--checkpoint-every and --max-minutes are options of --method rl")
        tuner = get_tuner(args.method)
        budget = args.budget
    task = load_task(args.task)
    gains = tuner.tune(task, args.scheme, budget=budget, seed=args.seed,
                       certificate=args.certificate, margin=args.margin)
    if args.method != "rl":
        gains.to_json(args.out)
    rec = gains.tuning
    cert = rec["certificate"]
    def f(v):
        return "n/a" if v is None else f"{v:.4f}"

    if "robust_peak_all" in cert:  # the norm-optimal laws: their factors per frequency
        verdict = (f"contraction {f(cert['contraction'])}, robust_peak {f(cert['robust_peak'])}, "
                   f"robust_peak_all {f(cert['robust_peak_all'])}")
    else:
        verdict = (f"rho {radius_text(cert, 'rho')}, rho_upper_gain "
                   f"{radius_text(cert, 'rho_upper_gain')}, norm2 {f(cert['norm2'])}, norm2_robust "
                   f"{f(cert['norm2_robust'])}")
    print(f"{task.name}  {args.scheme}  method {args.method}: {rec['trials_used']} trials, "
          f"{rec['wall_time_s']:.1f} s; {verdict}; wrote {args.out}")
    if args.method == "rl":
        print(f"  policy (model, normalisation, schedule) in {args.out}; run it in the loop with "
              f"`stage-ilc evaluate {task.name} --policy {args.out}`")
    return 0


def cmd_leaderboard(args) -> int:
    from benchmarks.leaderboard import ALL_METHODS, QUICK, TUNED_METHODS, run_leaderboard

    tasks = args.tasks.split(",") if args.tasks else list(QUICK["tasks"])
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
        print(f"{r['place']:2d}. {r['method']:12s} mean rank {r['mean_rank']:.2f}")
    print(f"wrote {args.out}/leaderboard.md, .csv, .json and figures")
    return 0


def cmd_identify(args) -> int:
    from pathlib import Path

    from .atomic import atomic_write
    from .identify import bode_png, fit_axis, nominal_toml, read_data

    f, h = read_data(args.data)
    fits = tuple(fit_axis(f, h[a], args.band, args.order) for a in range(2))
    for name, fit in zip(("x", "y"), fits, strict=True):
        if len(fit.den) == 3:
            t0, t1, t2 = fit.theta()
            what = f"theta0 {t0:.6g}, theta1 {t1:.6g}, theta2 {t2:.6g}"
        else:
            what = f"num {fit.num.tolist()}, den {[float(f'{v:.6g}') for v in fit.den]}"
        print(f"{name}: {what}; fit error {fit.fit_error:.2%} RMS over {fit.points} frequencies "
              f"in {args.band[0]:g}-{args.band[1]:g} Hz")
    out = Path(args.out)
    atomic_write(out, nominal_toml(fits))
    plot = Path(args.plot) if args.plot else out.with_suffix(".png")
    atomic_write(plot, bode_png(f, h, fits, args.band))
    print(f"wrote {out} and {plot}")
    return 0


def cmd_learn(args) -> int:
    from .learn import LearningState
    from .tasks import load_task

    task = load_task(args.task)
    st = LearningState(args.state, task, args.scheme, _gains(args, task, args.scheme))
    doc = st.init() if args.init else st.apply(args.trial)
    last = doc["history"][-1] if doc["history"] else None
    note = "" if last is None else (
        f"; trial {last['iteration']}: measured contour RMS {last['contour_rms_measured_um'] * 1e3:.2f} nm, "
        "tracking RMS " + ", ".join(f"{v * 1e3:.2f}" for v in last["tracking_rms_measured_um"]) + " nm")
    print(f"iteration {doc['iteration']}{note}; wrote {st.folder / 'next_input.csv'}")
    return 0


def cmd_paper(args) -> int:
    from benchmarks.paper import run_paper

    run_paper(args.out, iterations=args.iterations, seeds=args.seeds, progress=True,
              tuner=None if args.tuner == "none" else args.tuner, tuner_budget=args.tuner_budget)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handlers = {"tasks": cmd_tasks, "evaluate": cmd_evaluate, "analyze": cmd_analyze,
                "tune": cmd_tune, "leaderboard": cmd_leaderboard, "paper": cmd_paper,
                "identify": cmd_identify, "learn": cmd_learn}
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
