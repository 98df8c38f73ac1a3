"""``stage-ilc tune`` and ``stage-ilc evaluate --policy``: the tuners' commands, added to the
core command line through the entry-point group ``stage_env.cli.COMMAND_GROUP``."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable

from stage_env.cli import cmd_evaluate, load_noted, nonneg_int, pos_int, resolve_scheme, scheme_arg


def _timesteps(text: str) -> int:
    try:
        v = int(float(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--timesteps must be a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"--timesteps must be >= 1, got {text!r}")
    return v


def register(sub: argparse._SubParsersAction,
             handlers: dict[str, Callable[[argparse.Namespace], int]]) -> None:
    """Add ``tune`` to ``sub``, and ``--policy`` / ``--report`` to its ``evaluate``."""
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
    tu.add_argument("--scheme", type=scheme_arg, default="ilc+nlccilc",
                    help="default: ilc+nlccilc; auto: the law the design recommends for the task")
    tu.add_argument("--budget", type=pos_int, default=None,
                    help="simulated trials the tuner may use (default: the method's; for rl: "
                         "training steps, as --timesteps)")
    tu.add_argument("--seed", type=nonneg_int, default=0, help="default: 0")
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
    rl.add_argument("--n-envs", type=pos_int, default=None, help="parallel runs (default: the YAML's)")
    rl.add_argument("--hyperparams", default=None, metavar="YAML",
                    help="hyperparameter file in the RL Zoo layout (default: tuning/rl/hyperparams/ALGO.yml)")
    rl.add_argument("--tensorboard", default=None, metavar="DIR",
                    help="TensorBoard log folder (needs the tensorboard package)")
    rl.add_argument("--checkpoint-every", type=pos_int, default=None, metavar="STEPS",
                    help="steps between checkpoints in OUT/checkpoints (default 20000)")
    rl.add_argument("--eval-every", type=pos_int, default=None, metavar="STEPS",
                    help="steps between the evaluation points that choose the saved policy "
                         "(default: a twentieth of the training)")
    rl.add_argument("--max-minutes", type=float, default=None, help="stop training after this long")

    ev = sub.choices["evaluate"]
    ev.add_argument("--policy", metavar="DIR",
                    help="an RL tuner's policy directory: run the policy in the loop beside the ILC "
                         "baseline (only load directories you trust: see `stage-ilc tune --help`)")
    ev.add_argument("--report", metavar="DIR", help="with --policy: write the table and PNG to DIR")
    handlers["tune"] = cmd_tune
    handlers["evaluate"] = evaluate


def evaluate(args: argparse.Namespace) -> int:
    """``evaluate``: with ``--policy`` an RL tuner's policy in the loop, else the core's."""
    if args.policy:
        return _evaluate_policy(args)
    if args.report:
        raise ValueError("--report needs --policy")
    return cmd_evaluate(args)


def _evaluate_policy(args) -> int:
    from .rl.evaluate import evaluate_policy, write_report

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


def cmd_tune(args) -> int:
    from stage_env.lifted import radius_text

    from . import get_tuner

    rl_opts = (args.algo != "ppo", args.timesteps is not None, args.resume, args.n_envs is not None,
               args.hyperparams is not None, args.tensorboard is not None, args.max_minutes is not None,
               args.checkpoint_every is not None, args.eval_every is not None)
    if args.method == "rl":
        if args.timesteps is not None and args.budget is not None and args.timesteps != args.budget:
            raise ValueError("--timesteps and --budget disagree; give one")
        if args.max_minutes is not None and not args.max_minutes > 0:
            raise ValueError(f"--max-minutes must be > 0, got {args.max_minutes}")
        tuner = get_tuner("rl", out=args.out, algo=args.algo, resume=args.resume, n_envs=args.n_envs,
                          tensorboard=args.tensorboard, progress=sys.stderr.isatty(),
                          hyperparams=args.hyperparams, max_minutes=args.max_minutes,
                          checkpoint_every=args.checkpoint_every, eval_every=args.eval_every)
        budget = args.timesteps if args.timesteps is not None else args.budget
    else:
        if any(rl_opts):
            raise ValueError("--algo, --timesteps, --resume, --n-envs, --hyperparams, --tensorboard, "
                             "--checkpoint-every, --eval-every and --max-minutes are options of "
                             "--method rl")
        tuner = get_tuner(args.method)
        budget = args.budget
    task = load_noted(args.task)
    args.scheme = resolve_scheme(args, task)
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
