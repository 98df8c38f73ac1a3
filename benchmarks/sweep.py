"""The class sweep: tasks drawn from the documented class and domain, every command run on each.

``python -m benchmarks.sweep [--tasks 300] [--out sweep-out] [--workers 2] [--tune-every 10]``
(``make sweep``) draws ``--tasks`` task specs with the Hypothesis strategy ``task_specs`` (a
fixed derandomised draw: the same tasks every run with the same Hypothesis, whatever else is
imported; ``_no_local_constants``), runs ``check_task`` on each over a pool of
worker processes, appends each result to ``OUT/results.jsonl`` as it ends (a rerun skips the
tasks already there: an interrupted sweep resumes) and writes ``OUT/sweep.md``: tasks drawn,
refused (by reason), failed (each with its task), and the designed defaults holding.
``tests/test_sweep.py`` runs the same strategy and checks as a fast, fixed-seed profile.

What is drawn (``task_specs``), the class the README documents:

- per axis, a model of order 2 to 4 in any of the three forms (the paper's ``theta`` form for
  order 2, a transfer function, a state space), the two axes independently: a second-order
  core (DC gain 0.08-0.3 um/V, natural frequency 300-1000 Hz, damping 0.4-2), an amplifier
  pole (order 3) and a resonance (order 4) above it;
- the sample rate 5-50 kHz; PI gains of 0.5-2x the paper stage's, per um/V of the axis's DC
  gain (a PI that does not stabilise the nominal loop is refused by the task);
- the truth plant anywhere in the class: gain 0.85-1.2, poles 0.9-1.1 per axis, coupling up to
  2 %, a mode at or above 1.5 kHz (below Nyquist) of damping 0.01-0.05, hysteresis, a voltage
  limit, gauge noise 0-10 nm;
- paths: circles at any frequency the trial length allows, squares, Lissajous figures of
  integer frequency ratios up to 5 with any phase (those whose axes turn together, so that
  the reference stops, included), sampled paths of 3-2000 points (repeated points, collinear
  runs, sharp corners), 1-10 periods; trials of at most ``MAX_SAMPLES`` samples.

What is checked on each task (``check_task``): the task builds, or is refused with one line;
then, for ``pi`` and every learning scheme, the designed defaults and a 200-iteration run on the
truth plant (``evaluate``, ``SEEDS`` seeds, judged on their mean): finite metrics, the runs
hold (``score.judge``), and every trial after the first scores below the PI trial; ``analyze``
of each scheme (finite radii); the environment (reset, steps, the native vector env of 2
runs; finite observations and rewards); one ``learn`` step from a simulated trial; on every
``--tune-every``-th task, ``tune --method random`` with a small budget (certified, finite). No
LAPACK or ARPACK message may reach the console (stdout and stderr are captured at the file
descriptors).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import sys
import tempfile
import time
import traceback
from concurrent.futures import as_completed
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from benchmarks.pool import process_pool
from benchmarks.report import spread
from stage_env.registry import get_scheme, scheme_names
from stage_env.tasks import MIN_TRIAL_SAMPLES

#: at most this many samples per trial (a drawn task's cost grows with its trial); at least
#: ``tasks.MIN_TRIAL_SAMPLES`` (shorter ones are refused, and drawn only where a sampled path's
#: points set the period)
MAX_SAMPLES = 600
#: the learning schemes whose designed defaults are checked (the fast profile: two of them)
LEARNING = scheme_names("pd", "norm_optimal")
FAST_SCHEMES = ("ilc", "ilc+nlccilc")
#: what a console line of a numerical library's complaint contains
CONSOLE_ALARMS = ("LAPACK", "ARPACK", "DLASCL", "illegal value", "** On entry", "BLAS")
#: runs per task (seeds ``noise.seed ... + SEEDS - 1``): ``holds`` and the PI comparison are
#: judged on their mean, as ``evaluate`` judges its seeds. One seed's trial-to-trial noise near
#: the gauges' floor moves its score by tens of per cent: with 3 seeds, and with 5, the mean of
#: a reference law that settles at 2.2x the floor by iteration 10 and stays there (8 and 16
#: seeds: 3.9 nm from 10 to 200) still scores above 1.1x its score at 30 at 200. Seeds share a
#: batched run, so 8 cost 10-20 % more than 3 on a task
SEEDS = 8
#: where the PI loop "follows the path": its tracking RMS below this fraction of the path's RMS
#: (per axis, about its mean), over at least ``MIN_PERIODS`` periods. Above it the PI stage
#: barely moves, and stands near the path's start point, on the path: its contour error is
#: small for no motion, and a learning law that moves the stage along (less tracking error) can
#: score worse (the score weighs contour 10x tracking). A trial of one period from rest is all
#: start transient
FOLLOWS = 0.5
MIN_PERIODS = 2
#: the paper stage's PI per um/V of DC gain (kp 1 V/um, ki 6000 V/(um s) at 0.1495 um/V)
PAPER_DC_UM_PER_V = 0.1495


# --- the strategy ---------------------------------------------------------------------------------
@st.composite
def axis_models(draw, fs_hz: float) -> dict:
    """One axis's ``[nominal.<a>]`` table: order 2-4, in the theta, transfer-function or
    state-space form."""
    dc = draw(st.floats(0.08, 0.3))
    fn = draw(st.floats(300.0, 1000.0))
    zeta = draw(st.floats(0.4, 2.0))
    wn = 2 * np.pi * fn
    den = np.array([1.0, 2 * zeta * wn, wn * wn])
    num = np.array([dc * wn * wn])
    order = draw(st.integers(2, 4))
    if order == 3:  # an amplifier pole above the core
        p = 2 * np.pi * min(draw(st.floats(2.0, 6.0)) * fn, 0.4 * fs_hz)
        den, num = np.convolve(den, [1.0, p]), num * p
    elif order == 4:  # a resonance above the core, of unit DC gain
        wm = 2 * np.pi * min(draw(st.floats(1.5, 4.0)) * fn, 0.4 * fs_hz)
        zm = draw(st.floats(0.05, 0.5))
        den, num = np.convolve(den, [1.0, 2 * zm * wm, wm * wm]), num * wm * wm
    form = "theta" if order == 2 and draw(st.booleans()) else draw(st.sampled_from(("tf", "ss")))
    if form == "theta":
        return {"theta0": float(num[0]), "theta1": float(den[2]), "theta2": float(den[1])}
    if form == "tf":
        return {"num": [float(v) for v in num], "den": [float(v) for v in den]}
    n = len(den) - 1  # controllable canonical form of num / den
    a = np.zeros((n, n))
    a[0, :] = -den[1:]
    a[1:, :-1] = np.eye(n - 1)
    c = np.zeros(n)
    c[-1] = num[0]
    return {"A": a.tolist(), "B": [1.0] + [0.0] * (n - 1), "C": c.tolist(), "D": [0.0]}


def _dc(tab: dict) -> float:
    if "theta0" in tab:
        return tab["theta0"] / tab["theta1"]
    if "num" in tab:
        return tab["num"][-1] / tab["den"][-1]
    a, b, c = np.array(tab["A"]), np.array(tab["B"]), np.array(tab["C"])
    return float(-c @ np.linalg.solve(a, b))


@st.composite
def sampled_points(draw) -> list[tuple[float, float]]:
    """3-2000 points of a closed path: a wobbly loop, a polygon with collinear runs and sharp
    corners, with points repeated."""
    kind = draw(st.sampled_from(("loop", "polygon", "star")))
    if kind == "loop":
        n = draw(st.integers(3, 2000))
        th = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        r = 4.0 + draw(st.floats(0.0, 1.5)) * np.cos(draw(st.integers(1, 5)) * th)
        pts = np.c_[r * np.cos(th), r * np.sin(th)]
    else:
        corners = draw(st.integers(3, 8))
        th = np.sort(draw(st.lists(st.floats(0.0, 2 * np.pi), min_size=corners, max_size=corners,
                                   unique=True)))
        r = 4.0 * (np.where(np.arange(corners) % 2, 0.4, 1.0) if kind == "star" else 1.0)
        verts = np.c_[r * np.cos(th), r * np.sin(th)]
        per_side = draw(st.integers(1, max(1, 2000 // corners)))  # collinear runs
        t = np.arange(per_side) / per_side
        pts = np.concatenate([v + t[:, None] * (w - v) for v, w in zip(verts, np.roll(verts, -1, 0),
                                                                         strict=True)])
    repeat = draw(st.lists(st.integers(0, len(pts) - 1), max_size=3))
    for i in sorted(set(repeat), reverse=True):  # a dwell: the point again
        pts = np.insert(pts, i, pts[i], axis=0)
    return [(float(x), float(y)) for x, y in pts[:2000]]


@st.composite
def task_specs(draw) -> tuple[dict, list | None]:
    """A task spec (a dict for ``tasks.task_from_dict``) and, for a sampled path, its points."""
    fs = float(draw(st.sampled_from((5000, 10000, 20000, 25000, 40000, 50000))))
    nominal = {"x": draw(axis_models(fs)), "y": draw(axis_models(fs))}
    scale = PAPER_DC_UM_PER_V / np.sqrt(_dc(nominal["x"]) * _dc(nominal["y"]))
    feedback = {"kp": float(draw(st.floats(0.5, 2.0)) * scale),
                "ki": float(draw(st.floats(0.5, 2.0)) * 6000.0 * scale), "fs_hz": fs}
    periods = draw(st.integers(1, 10))
    longest = MAX_SAMPLES // periods  # samples a period may have
    shortest = -(-MIN_TRIAL_SAMPLES // periods)  # and must have (shorter trials are refused)
    kind = draw(st.sampled_from(("circle", "square", "lissajous", "samples")))
    rows = None
    if kind in ("circle", "square"):
        n = draw(st.integers(max(shortest, 8 if kind == "square" else 4), longest))
        traj = {"kind": kind, "freq_hz": fs / n}
        traj["radius_um" if kind == "circle" else "side_um"] = draw(st.floats(1.0, 8.0))
    elif kind == "lissajous":
        base_n = draw(st.integers(max(shortest, 20), max(20, longest)))  # the common period
        a, b = draw(st.integers(1, 5)), draw(st.integers(1, 5))
        phase = draw(st.one_of(st.sampled_from((0.0, np.pi / 4, np.pi / 2)), st.floats(0.0, 2 * np.pi)))
        traj = {"kind": "lissajous", "freq_x_hz": a * fs / base_n, "freq_y_hz": b * fs / base_n,
                "phase_rad": float(phase), "amp_x_um": draw(st.floats(1.0, 6.0)),
                "amp_y_um": draw(st.floats(1.0, 6.0))}
    else:
        rows = draw(sampled_points())
        traj = {"kind": "samples", "file": "path.csv"}
        if len(rows) > longest or draw(st.booleans()):  # one period at another spacing
            samples = draw(st.integers(max(shortest, 8), max(8, longest)))
            traj.update(period_s=samples / fs, resample=draw(st.sampled_from(("time", "arc"))))
    traj["periods"] = periods
    truth = {"preset": "nominal"}
    for a in ("x", "y"):
        truth[f"gain_scale_{a}"] = draw(st.floats(0.85, 1.2))
        truth[f"pole_scale_{a}"] = draw(st.floats(0.9, 1.1))
    truth["coupling"] = draw(st.floats(0.0, 0.02))
    if fs / 2 > 1600.0 and draw(st.booleans()):
        truth["flexible_mode_hz"] = draw(st.floats(1500.0, min(8000.0, 0.45 * fs)))
        truth["flexible_mode_damping"] = draw(st.floats(0.01, 0.05))
    truth["hysteresis"] = draw(st.booleans())
    if draw(st.booleans()):
        truth["voltage_limit_v"] = draw(st.floats(60.0, 150.0))
    noise = {"measurement_std_um": draw(st.floats(0.0, 0.01)), "seed": draw(st.integers(0, 1000))}
    spec = {"name": "drawn", "trajectory": traj, "nominal": nominal, "feedback": feedback,
            "truth": truth, "noise": noise}
    return spec, rows


#: draws per task kept: Hypothesis varies one example a little into the next, so a sweep keeps
#: the first draw of each ``summary`` (path, periods, sample rate, axes' forms) among this many
DRAWS_PER_TASK = 4


@contextlib.contextmanager
def _no_local_constants():
    """Hypothesis (6.131+) mixes literals it reads from the imported modules of the project into
    what it draws, so the same derandomised draw gives other tasks once another module of the
    project is imported, or a constant in one is edited; the sweep's tasks must depend on its
    strategy and seed alone, so its draw sees none of them."""
    try:
        from hypothesis.internal.conjecture import providers

        real, cache = providers._get_local_constants, providers.CONSTANTS_CACHE.cache
        empty = providers.Constants()
    except (ImportError, AttributeError):  # another Hypothesis: nothing of this kind to hold
        yield
        return
    providers._get_local_constants = lambda: empty
    cache.clear()  # permitted constants cached with the project's literals in them
    try:
        yield
    finally:
        providers._get_local_constants = real
        cache.clear()


def draw_specs(count: int) -> list[tuple[dict, list | None]]:
    """``count`` task specs of ``task_specs``, the same ones on every call (a derandomised draw
    with no example database): of ``DRAWS_PER_TASK * count`` draws, the first of each distinct
    ``summary``, then (where too few are distinct) the others in the order drawn."""
    out: list = []

    @settings(max_examples=DRAWS_PER_TASK * count, derandomize=True, database=None,
              phases=[Phase.generate], deadline=None, suppress_health_check=list(HealthCheck))
    @given(task_specs())
    def collect(drawn):
        out.append(drawn)

    with _no_local_constants():
        collect()
    seen, first, rest = set(), [], []
    for spec, rows in out:
        key = summary(spec, rows)
        (rest if key in seen else first).append((spec, rows))
        seen.add(key)
    return (first + rest)[:count]


def spec_id(spec: dict, rows: list | None) -> str:
    """A short digest that names a drawn task."""
    return hashlib.sha256(json.dumps([spec, rows], sort_keys=True).encode()).hexdigest()[:12]


def summary(spec: dict, rows: list | None) -> str:
    """One line that says what a drawn task is."""
    tr = spec["trajectory"]
    what = {"circle": lambda: f"circle {tr['freq_hz']:.1f} Hz",
            "square": lambda: f"square {tr['freq_hz']:.1f} Hz",
            "lissajous": lambda: f"lissajous {tr['freq_x_hz']:.1f}/{tr['freq_y_hz']:.1f} Hz "
                                 f"phase {tr['phase_rad']:.2f}",
            "samples": lambda: f"samples ({len(rows)} points"
                               + (f", {tr['resample']})" if "resample" in tr else ")"),
            }[tr["kind"]]()
    forms = "/".join("theta2" if "theta0" in t else f"tf{len(t['den']) - 1}" if "num" in t
                     else f"ss{len(t['A'])}" for t in spec["nominal"].values())
    return f"{what} x{tr['periods']}, fs {spec['feedback']['fs_hz'] / 1e3:g} kHz, axes {forms}"


# --- the checks -----------------------------------------------------------------------------------
@contextlib.contextmanager
def console_capture():
    """Capture what reaches file descriptors 1 and 2 (Fortran and C libraries write there, past
    Python's ``sys.stdout``); yields a list that holds the text afterwards."""
    got: list[str] = []
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 1)
        os.dup2(tmp.fileno(), 2)
        try:
            yield got
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            tmp.seek(0)
            got.append(tmp.read().decode(errors="replace"))


def _finite(name: str, values, failures: list[str]) -> None:
    arr = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(arr)):
        failures.append(f"{name}: NaN or inf")


def check_task(spec: dict, rows: list | None, tune: bool = False, schemes=LEARNING,
               iterations: int = 200) -> dict:
    """Run the commands on one drawn task; returns its record: ``id``, ``summary``,
    ``refused`` (the one-line reason, or None), ``failures`` (what went wrong, each a line),
    ``holds``, ``beats_pi`` and ``learns`` (False: the defaults learn nothing,
    ``design.no_learning``) per scheme, the worst score ratio to the PI trial, the ranked
    score's (``score_um``, the worst trial from 30 to 200) ratio to it and to the noise floor
    (``simulate.noise_floor``; None on a noise-free task), ``design_s`` (the seconds each
    scheme's defaults took: the PD schemes share one design, which the first pays), ``seconds``."""
    t0 = time.perf_counter()
    rec = {"id": spec_id(spec, rows), "summary": summary(spec, rows), "refused": None,
           "failures": [], "holds": {}, "beats_pi": {}, "worst_to_pi": {}, "score_to_pi": {},
           "score_to_floor": {}, "learns": {}, "design_s": {},
           "notes": []}
    with tempfile.TemporaryDirectory() as d, console_capture() as console:
        try:
            _check(spec, rows, Path(d), rec, tune, schemes, iterations)
        except Exception as exc:  # anything the checks did not expect is a failure, with its place
            tb = traceback.extract_tb(exc.__traceback__)[-1]
            rec["failures"].append(f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''} "
                                   f"({Path(tb.filename).name}:{tb.lineno})")
    text = console[0] if console else ""
    alarms = [line for line in text.splitlines() if any(a in line for a in CONSOLE_ALARMS)]
    if alarms:
        rec["failures"].append(f"console: {alarms[0][:200]}")
    rec["seconds"] = round(time.perf_counter() - t0, 2)
    return rec


def _check(spec, rows, folder: Path, rec: dict, tune: bool, schemes, iterations: int) -> None:
    import gymnasium as gym

    import stage_env  # noqa: F401  (registers the environments)
    from stage_env.design import MARGIN, default_params, learns, norm_optimal_holds, norm_optimal_peaks
    from stage_env.gains import GainSet
    from stage_env.learn import LearningState
    from stage_env.lifted import analyze
    from stage_env.model import Model
    from stage_env.runs import learning_run
    from stage_env.score import ScoreSpec
    from stage_env.simulate import LearningRun, Simulator, noise_floor
    from stage_env.tasks import task_from_dict

    if rows is not None:
        (folder / "path.csv").write_text("x_um,y_um\n" + "".join(f"{x!r},{y!r}\n" for x, y in rows))
    try:
        task = task_from_dict(spec, base=folder)
        model = Model.of(task)
    except ValueError as exc:  # a documented refusal: one line
        rec["refused"] = str(exc).splitlines()[0]
        return
    rec["notes"] = list(task.trajectory.notes)
    failures = rec["failures"]
    seed = [int(spec["noise"]["seed"]) + k for k in range(SEEDS)]
    judge = ScoreSpec(iteration=min(30, iterations), horizon=iterations)
    pi_run = learning_run(task, "pi", iterations=0, seeds=seed)
    pi = pi_run.judge(ScoreSpec(1, 1))
    pi_score = pi["score_history_um"][0]
    path_rms = model.reference[:, model.measure].std(axis=1)  # per axis, about its mean
    pi_tracking = np.asarray(pi_run.metrics["tracking_rms_um"])[0].mean(axis=0)  # (2,), um
    rec["pi_tracking_ratio"] = float(np.mean(pi_tracking / np.maximum(path_rms, 1e-12)))
    rec["periods"] = int(spec["trajectory"]["periods"])
    _finite("evaluate pi", pi["score_history_um"], failures)
    floor = noise_floor(Simulator(task))
    for scheme in schemes:
        t0 = time.perf_counter()
        try:
            g = default_params(task, scheme)
        except ValueError as exc:  # the design rule's documented refusal: no candidate holds
            rec["refused"] = str(exc).splitlines()[0]
            return
        rec["design_s"][scheme] = round(time.perf_counter() - t0, 2)  # the PD schemes: one design
        res = learning_run(task, scheme, g, iterations=iterations, seeds=seed).judge(judge)
        hist = np.asarray(res["score_history_um"], dtype=float)
        _finite(f"evaluate {scheme}", hist, failures)
        rec["holds"][scheme] = bool(res["holds"])
        rec["learns"][scheme] = not isinstance(g, GainSet) or learns(g)
        rec["beats_pi"][scheme] = bool(np.all(hist[1:] < pi_score))
        rec["worst_to_pi"][scheme] = float(hist[1:].max() / pi_score) if pi_score > 0 else None
        rec["score_to_pi"][scheme] = float(res["score_um"] / pi_score) if pi_score > 0 else None
        rec["score_to_floor"][scheme] = float(res["score_um"] / floor) if floor > 0 else None
        if get_scheme(scheme).norm_optimal:
            peaks = norm_optimal_peaks(Model.of(task.with_nominal_truth()), scheme, g)
            _finite(f"analyze {scheme}", [peaks["robust_peak"], peaks["contraction"]], failures)
            if not norm_optimal_holds(peaks):
                failures.append(f"analyze {scheme}: the designed weights miss the rule "
                                f"(robust peak {peaks['robust_peak']:.4f} > {1 - MARGIN:g})")
        else:
            a = analyze(task, scheme, g)
            _finite(f"analyze {scheme}", [a["rho"], a["norm2"]], failures)
    # the environment: a few steps of the single env and of the native vector env
    env = gym.make("FlexureStage-v5", task=task, iterations_per_run=3)
    obs, _ = env.reset(seed=0)
    _finite("env reset", obs, failures)
    for _ in range(3):
        obs, reward, *_ = env.step(env.action_space.sample())
        _finite("env step", [*obs, reward], failures)
    env.close()
    vec = gym.make_vec("FlexureStage-v5", num_envs=2, vectorization_mode="vector_entry_point",
                       task=task, iterations_per_run=3)
    obs, _ = vec.reset(seed=0)
    for _ in range(2):
        obs, reward, *_ = vec.step(vec.action_space.sample())
        _finite("vector env step", [*obs.ravel(), *reward], failures)
    vec.close()
    _check_actions(task, failures)
    # one learn step from a simulated trial
    g = default_params(task, "ilc")
    state = LearningState(folder / "state", task, "ilc", g)
    state.init()
    run = LearningRun(Simulator(task), "ilc", seed)
    run.step(g)
    np.savetxt(folder / "trial.csv", run.record.measured[0].T, delimiter=",", header="x_um,y_um",
               comments="", fmt="%.17g")
    doc = state.apply(folder / "trial.csv")
    _finite("learn", doc["history"][-1]["contour_rms_measured_um"], failures)
    if tune:
        from stage_env.params import gain_row
        from tuning import get_tuner

        got = get_tuner("random").tune(task, "ilc", budget=400, seed=0)
        _finite("tune random", gain_row(got), failures)


# --- the long profile -----------------------------------------------------------------------------
def _check_actions(task, failures: list[str]) -> None:
    """The promises of the environment's action on a drawn task: the baseline's gains are an
    action, and playing it gives rewards of exactly 0 in every PD-type scheme; the RL tuner's
    robust map (``tuning.rl.shield.RobustActionMap``) applies only actions that meet the robust
    condition, and the defaults' action unchanged."""
    import gymnasium as gym
    import numpy as np

    from stage_env.design import default_params, learns

    for scheme in scheme_names("pd"):
        env = gym.make("FlexureStage-v5", task=task, scheme=scheme, iterations_per_run=3)
        u = env.unwrapped
        try:
            a = u.gains_to_action(u.baseline_gains)
        except ValueError as exc:
            failures.append(f"env {scheme}: the baseline's gains are not an action: {exc}")
            continue
        env.reset(seed=0)
        rewards = [env.step(a)[1] for _ in range(2)]
        if rewards != [0.0, 0.0]:
            failures.append(f"env {scheme}: the baseline's own gains get rewards {rewards}, not 0")
        env.close()
    if not learns(default_params(task, "ilc+nlccilc")):
        return  # no anchor for the map (the shield refuses such a task by name)
    from tuning.rl.shield import RobustActionMap, Shield

    shield = Shield(task, "ilc+nlccilc")
    robust = RobustActionMap(shield)
    rng = np.random.default_rng(0)
    drawn = np.vstack([rng.uniform(-1, 1, (16, shield.base.size)),
                       np.clip(shield.base + 0.3 * rng.standard_normal((16, shield.base.size)), -1, 1),
                       shield.base[None]])
    applied, _ = robust(drawn)
    peaks = shield.peaks(applied)
    if not (peaks <= shield.limit).all():
        failures.append(f"robust map: {int((peaks > shield.limit).sum())} of {len(drawn)} applied "
                        f"actions break the condition (peak up to {peaks.max():.4f})")
    if not np.allclose(applied[-1], shield.base):
        failures.append("robust map: the defaults' action is not applied unchanged")


def _worker(job):
    spec, rows, tune = job
    return check_task(spec, rows, tune=tune)


def table(records: list[dict]) -> str:
    """The Markdown report of a sweep's records."""
    refused = [r for r in records if r["refused"]]
    ran = [r for r in records if not r["refused"]]
    failed = [r for r in ran if r["failures"]]
    lines = [f"- tasks drawn: {len(records)}", f"- refused: {len(refused)}"]
    reasons: dict[str, int] = {}
    for r in refused:
        reasons[r["refused"]] = reasons.get(r["refused"], 0) + 1
    lines += [f"  - {n} x {why}" for why, n in sorted(reasons.items(), key=lambda kv: -kv[1])]
    lines.append(f"- failed: {len(failed)}")
    lines += [f"  - `{r['id']}` {r['summary']}: {'; '.join(r['failures'])}" for r in failed]
    lines.append("")
    followed = [r for r in ran if _followed(r)]
    lines.append(f"- tasks whose PI loop follows the path (PI tracking RMS below {FOLLOWS:g}x the "
                 f"path's RMS, {MIN_PERIODS}+ periods): {len(followed)} of {len(ran)}")
    idle = [r for r in ran if not all(r.get("learns", {}).values())]
    lines.append(f"- tasks whose designed PD defaults learn nothing (no candidate of the rule holds "
                 f"and ranks below the PI trial on the nominal model and the class's edges): "
                 f"{len(idle)}")
    lines += [f"  - `{r['id']}` {r['summary']}" for r in idle]
    lines += design_times(ran)
    lines.append("")
    lines.append("| scheme | ran | hold | every trial after the first below PI | the same, where "
                 "the PI loop follows the path | ranked score / PI trial's, median (10-90 %) | "
                 "ranked score / noise floor, median (10-90 %) |")
    lines.append("|---|---:|---:|---:|---:|---:|---:|")

    def share(n: int, of: int) -> str:
        return f"{n} of {of} ({100 * n / of:.1f} %)" if of else "-"

    for s in LEARNING:
        got = [r for r in ran if s in r["holds"]]
        if got:
            fol = [r for r in got if _followed(r)]
            lines.append(f"| {s} | {len(got)} | {share(sum(r['holds'][s] for r in got), len(got))} | "
                         f"{share(sum(r['beats_pi'][s] for r in got), len(got))} | "
                         f"{share(sum(r['beats_pi'][s] for r in fol), len(fol))} | "
                         f"{spread(r.get('score_to_pi', {}).get(s) for r in got)} | "
                         f"{spread(r.get('score_to_floor', {}).get(s) for r in got)} |")
    miss = [(r, [s for s in r["holds"] if not r["holds"][s]]) for r in ran]
    miss = [(r, s) for r, s in miss if s]
    if miss:
        lines.append("")
        lines.append("Defaults that do not hold:")
        lines += [f"- `{r['id']}` {r['summary']}: {', '.join(s)}" for r, s in miss]
    worse = [(r, [s for s in r["holds"] if not r["beats_pi"][s]]) for r in followed]
    worse = [(r, s) for r, s in worse if s]
    if worse:
        lines.append("")
        lines.append("Defaults with a trial above the PI trial's, where the PI loop follows the path:")
        lines += [f"- `{r['id']}` {r['summary']} (PI tracking {r['pi_tracking_ratio']:.2f}x the "
                  f"path's RMS): " + ", ".join(f"{s} {r['worst_to_pi'][s]:.2f}x" for s in s_)
                  for r, s_ in worse]
    return "\n".join(lines) + "\n"


def design_times(records: list[dict]) -> list[str]:
    """The report's lines on the designs' times: per rule (the PD rule, the norm-optimal
    rule of each scheme), the median and the largest, with its task (records without
    ``design_s``, from before it was recorded, are left out)."""
    pd = [(sum(t for s, t in r["design_s"].items() if get_scheme(s).pd), r) for r in records
          if any(get_scheme(s).pd for s in r.get("design_s", {}))]
    rules = [("the PD rule (ilc, split for the cross-coupled schemes)", pd)]
    for s in scheme_names("norm_optimal"):
        rules.append((f"the {s} rule", [(r["design_s"][s], r) for r in records
                                        if s in r.get("design_s", {})]))
    out = []
    for label, got in rules:
        if got:
            t, worst = max(got, key=lambda x: x[0])
            out.append(f"- design time of {label}: median {np.median([x[0] for x in got]):.1f} s, "
                       f"largest {t:.1f} s (`{worst['id']}`), over {len(got)} tasks")
    return out


def _followed(rec: dict) -> bool:
    return rec.get("pi_tracking_ratio", np.inf) < FOLLOWS and rec.get("periods", 0) >= MIN_PERIODS


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=300)
    ap.add_argument("--out", default="sweep-out")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tune-every", type=int, default=10, help="tune every N-th task (0: never)")
    a = ap.parse_args(argv)
    if a.tasks < 1 or a.workers < 1 or a.tune_every < 0:
        print("sweep: error: --tasks and --workers must be >= 1, --tune-every >= 0", file=sys.stderr)
        return 2
    from tqdm import tqdm

    from stage_env.atomic import atomic_write

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.jsonl"
    done = {}
    if results.exists():
        for line in results.read_text().splitlines():
            with contextlib.suppress(json.JSONDecodeError):  # a line cut by a kill
                r = json.loads(line)
                done[r["id"]] = r
    drawn = draw_specs(a.tasks)
    jobs = [(spec, rows, a.tune_every > 0 and i % a.tune_every == 0)
            for i, (spec, rows) in enumerate(drawn) if spec_id(spec, rows) not in done]
    with process_pool(a.workers) as pool, results.open("a") as fh:
        futures = [pool.submit(_worker, job) for job in jobs]
        for f in tqdm(as_completed(futures), total=len(futures), desc="sweep", file=sys.stderr,
                      initial=0, disable=not sys.stderr.isatty()):
            r = f.result()
            done[r["id"]] = r
            fh.write(json.dumps(r) + "\n")
            fh.flush()
    records = [done[spec_id(s, r)] for s, r in drawn if spec_id(s, r) in done]
    atomic_write(out / "sweep.md", "# Class sweep\n\n`python -m benchmarks.sweep --tasks "
                 f"{a.tasks}`\n\n" + table(records))
    print(table(records))
    return 0


if __name__ == "__main__":
    sys.exit(main())
