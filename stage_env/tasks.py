"""Tasks: a trajectory, a nominal model, a truth plant, noise and feedback, with default gains.

A task is written as TOML (see ``stage_env/task_specs/*.toml`` for the named tasks)::

    [trajectory]            # kind = circle | square | lissajous | samples (file = "path.csv";
                            # with period_s = 0.05 and resample = "time" | "arc" its rows are
                            # one period at any spacing, resampled to the sample rate)
    kind = "circle"
    radius_um = 5.0
    freq_hz = 200.0
    periods = 5             # periods per trial (the stage starts at rest at the start point)
    measure_periods = 1     # steady-state periods at the end of the trial used for metrics

    [nominal]
    preset = "paper"        # the paper's identified models (README), or one table per axis:
    # [nominal.x]           # x'' + theta2 x' + theta1 x = theta0 u (u in V, x in um)
    # theta0 = 1.5e6        # [um / (V s^2)]
    # theta1 = 1.0e7        # [1 / s^2]
    # theta2 = 9.5e3        # [1 / s]
    # [nominal.y]           # (as written by ``stage-ilc identify``), or per axis
    # num = [2.0e10]        # a transfer function, um/V, descending powers of s,
    # den = [1.0, 1.3e4, 1.3e7, 1.0e10]
    # A = [[...]]; B = [...]; C = [...]; D = [0.0]   # or a state space

    [truth]
    preset = "paper-stage"  # or "nominal"; any TruthPlant field overrides the preset
    # base = "paper"        # the models the truth is built on (default: the nominal model)

    [noise]
    measurement_std_um = 0.005
    disturbance_std_v = 0.0
    seed = 0

    [feedback]
    kp = 1.0
    ki = 6000.0
    form = "backward"
    fs_hz = 20000.0         # the controller's sample rate (simulation and learning too)

    [gains.ilc]             # default gains per scheme (GainSet keys)
    kp = [8.0, 8.0]
    ...

    [score]                 # how runs are scored (``stage_env.score``)
    iteration = 30
    horizon = 200
    tracking_weight = 0.1
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .feedback import PIController, loop_pole_radius
from .gains import GainSet, NormOptimalWeights
from .plant import NOMINAL_PRESETS, TRUTH_PRESETS, AxisModel, LinearAxisModel, TruthPlant, discretise_nominal
from .registry import get_scheme
from .score import ScoreSpec
from .trajectory import Circle, Lissajous, SampledPath, Square, Trajectory
from .uncertainty import Uncertainty

TRAJECTORY_KINDS = ("circle", "square", "lissajous", "samples")
_TRAJ_KEYS = {
    "kind", "radius_um", "side_um", "freq_hz", "amp_x_um", "amp_y_um", "freq_x_hz", "freq_y_hz",
    "phase_rad", "file", "periods", "measure_periods", "center_um", "period_s", "resample",
}
_TRUTH_KEYS = {"preset"} | {f.name for f in fields(TruthPlant)}
#: the shortest trial: the Q filter's start pads 3 (order + 1) samples, mirrored, and the
#: trial must be longer than that for every order a gain set may have (1 ... 8)
MIN_TRIAL_SAMPLES = 3 * (8 + 1) + 1
_SECTIONS = {"name", "description", "trajectory", "nominal", "truth", "noise", "feedback", "gains",
             "score", "uncertainty"}


@dataclass(frozen=True)
class NoiseSpec:
    """Measurement noise and non-repeating disturbance.

    Parameters
    ----------
    measurement_std_um : float
        White noise on each length gauge, standard deviation [um] (default 0.005 = 5 nm RMS).
    disturbance_std_v : float
        White, non-repeating input disturbance at each actuator [V] (default 0).
    seed : int
        Default seed of the noise streams (default 0).
    """

    measurement_std_um: float = 0.005
    disturbance_std_v: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("measurement_std_um", "disturbance_std_v"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v < 0:
                raise ValueError(f"noise.{name} must be a finite number >= 0, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"noise.seed must be a whole number >= 0, got {self.seed!r}")


@dataclass(frozen=True)
class Task:
    """Everything a learning run needs. Build with ``load_task`` or ``task_from_dict``."""

    name: str
    trajectory: Trajectory
    periods: int
    measure_periods: int
    nominal: tuple[AxisModel | LinearAxisModel, AxisModel | LinearAxisModel]
    truth: TruthPlant
    noise: NoiseSpec
    feedback: PIController
    default_gains: dict[str, GainSet | NormOptimalWeights] = field(default_factory=dict)
    score: ScoreSpec = field(default_factory=ScoreSpec)
    #: the class of truth plants the defaults and the tuners' condition must hold on
    #: (``[uncertainty]``; without it, ``Uncertainty()``)
    uncertainty: Uncertainty = field(default_factory=Uncertainty)
    description: str = ""
    spec: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def fs_hz(self) -> float:
        """The sample rate of the task [Hz] (``[feedback] fs_hz``)."""
        return self.feedback.fs_hz

    def with_nominal_truth(self) -> Task:
        """A copy whose truth plant is the nominal model itself: the ``[truth]`` section replaced
        by ``preset = "nominal"`` (its other keys dropped, unlike ``with_overrides``, which
        would keep them); what the design rule and the tuners simulate."""
        spec = self._spec_copy()
        spec["truth"] = {"preset": "nominal"}
        return task_from_dict(spec, name=self.name)

    def _spec_copy(self) -> dict:
        """The spec with each section copied, to change without touching this task's."""
        return {k: dict(v) if isinstance(v, dict) else v for k, v in self.spec.items()}

    def with_overrides(self, **sections: dict[str, Any]) -> Task:
        """A copy with TOML-style overrides, e.g. ``with_overrides(noise={"seed": 3})``."""
        spec = self._spec_copy()
        for sec, vals in sections.items():
            if sec not in _SECTIONS:
                raise ValueError(f"unknown task section {sec!r}")
            spec.setdefault(sec, {}).update(vals)
        return task_from_dict(spec, name=self.name)


def _section(spec: dict, name: str, allowed: set[str], numbers: tuple[str, ...] = (),
             strings: tuple[str, ...] = ()) -> dict:
    """Section ``name`` of ``spec``: a table of ``allowed`` keys, those of ``numbers`` numbers
    (not booleans) and those of ``strings`` strings; one ``ValueError`` line naming the key
    otherwise."""
    sec = spec.get(name, {})
    if not isinstance(sec, dict):
        raise ValueError(f"[{name}] must be a table")
    unknown = sorted(set(sec) - allowed)
    if unknown:
        raise ValueError(f"unknown key(s) in [{name}]: {', '.join(unknown)}")
    for k, v in sec.items():
        if k in numbers and (isinstance(v, bool) or not isinstance(v, int | float)):
            raise ValueError(f"{name}.{k} must be a number, got {v!r}")
        if k in strings and not isinstance(v, str):
            raise ValueError(f"{name}.{k} must be a string, got {v!r}")
    return sec


#: the keys of a per-axis nominal model table (the paper's second-order form)
_AXIS_KEYS = ("theta0", "theta1", "theta2")


def _nominal(nom: dict) -> tuple[AxisModel | LinearAxisModel, AxisModel | LinearAxisModel]:
    """The nominal axis models of a ``[nominal]`` section: a preset, or ``[nominal.x]`` and
    ``[nominal.y]`` tables, each in one of three forms: the paper's (theta0, theta1, theta2), a
    continuous transfer function (num, den: descending powers of s, strictly proper), or a
    continuous state space (A, B, C, and D = 0)."""
    axes = [a for a in ("x", "y") if a in nom]
    if not axes:
        preset = nom.get("preset", "paper")
        if preset not in NOMINAL_PRESETS:
            raise ValueError(f"nominal.preset must be one of {sorted(NOMINAL_PRESETS)}, got {preset!r}")
        return NOMINAL_PRESETS[preset]
    if "preset" in nom:
        raise ValueError("[nominal]: give either preset or the tables [nominal.x] and [nominal.y]")
    if len(axes) != 2:
        raise ValueError("[nominal]: give both [nominal.x] and [nominal.y]")
    return _axis_model(nom["x"], "x"), _axis_model(nom["y"], "y")


def _numbers(v: Any, what: str) -> np.ndarray:
    arr = np.asarray(v, dtype=object)
    flat = arr.ravel().tolist() if arr.ndim else [v]
    if not flat or any(isinstance(x, bool) or not isinstance(x, int | float) for x in flat):
        raise ValueError(f"{what} must be a number or an array of numbers, got {v!r}")
    out = np.asarray(v, dtype=float)
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{what} must be finite, got {v!r}")
    return out


def _axis_model(tab: Any, a: str) -> AxisModel | LinearAxisModel:
    """One axis's model from its ``[nominal.<a>]`` table: exactly one of the three forms."""
    if not isinstance(tab, dict):
        raise ValueError(f"[nominal.{a}] must be a table")
    forms = {"theta": set(_AXIS_KEYS), "tf": {"num", "den"}, "ss": {"A", "B", "C", "D"}}
    given = [f for f, keys in forms.items() if keys & set(tab)]
    if len(given) != 1:
        raise ValueError(f"[nominal.{a}] needs exactly one of: theta0, theta1, theta2 (the paper's "
                         "form); num, den (a transfer function); A, B, C, D (a state space)")
    form = given[0]
    keys = forms[form] - ({"D"} if form == "ss" else set())
    unknown = sorted(set(tab) - forms[form])
    missing = sorted(keys - set(tab))
    if unknown or missing:
        raise ValueError(f"[nominal.{a}]: " + "; ".join(
            ([f"missing {', '.join(missing)}"] if missing else [])
            + ([f"unknown {', '.join(unknown)}"] if unknown else [])))
    vals = {k: _numbers(tab[k], f"nominal.{a}.{k}") for k in tab}
    try:
        if form == "theta":
            return AxisModel(*(float(vals[k]) for k in _AXIS_KEYS))
        if form == "tf":
            return LinearAxisModel.from_tf(vals["num"], vals["den"])
        if "D" in vals and np.any(vals["D"] != 0):
            raise ValueError("D must be 0 (a strictly proper model)")
        return LinearAxisModel.from_matrices(vals["A"], vals["B"], vals["C"])
    except ValueError as exc:
        raise ValueError(f"nominal.{a}: {exc}") from None


def _int(sec: str, key: str, v: Any, minimum: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int | float) or v != int(v) or v < minimum:
        raise ValueError(f"{sec}.{key} must be a whole number >= {minimum}, got {v!r}")
    return int(v)


def _float(sec: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"{sec}.{key} must be a number, got {v!r}")
    return float(v)


def _trajectory(sec: dict, base: Path | None, fs_hz: float) -> Trajectory:
    kind = sec.get("kind", "circle")
    if kind not in TRAJECTORY_KINDS:
        raise ValueError(f"trajectory.kind must be one of {TRAJECTORY_KINDS}, got {kind!r}")
    f = {k: _float("trajectory", k, v) for k, v in sec.items()
         if k not in {"kind", "file", "periods", "measure_periods", "center_um", "resample"}}
    center = sec.get("center_um", (0.0, 0.0))
    if not isinstance(center, list | tuple) or len(center) != 2 or any(
            isinstance(c, bool) or not isinstance(c, int | float) or not np.isfinite(c) for c in center):
        raise ValueError(f"trajectory.center_um must be [x, y] in um, got {center!r}")
    center = (float(center[0]), float(center[1]))
    if kind == "circle":
        return Circle(f.get("radius_um", 5.0), f.get("freq_hz", 200.0), center, fs_hz)
    if kind == "square":
        return Square(f.get("side_um", 10.0), f.get("freq_hz", 20.0), center, fs_hz)
    if kind == "lissajous":
        return Lissajous(
            f.get("amp_x_um", 5.0), f.get("amp_y_um", 5.0), f.get("freq_x_hz", 100.0),
            f.get("freq_y_hz", 200.0), f.get("phase_rad", np.pi / 2), center, fs_hz=fs_hz,
        )
    if "file" not in sec:
        raise ValueError("trajectory.kind = 'samples' needs trajectory.file (a CSV of x_um,y_um)")
    p = Path(sec["file"])
    if not p.is_absolute() and base is not None:
        p = base / p
    if "resample" in sec and "period_s" not in sec:
        raise ValueError("trajectory.resample needs trajectory.period_s (how long one period takes)")
    return SampledPath.from_csv(p, f.get("period_s"), sec.get("resample", "time"), fs_hz)


def _default_gains(spec: dict) -> dict[str, GainSet | NormOptimalWeights]:
    """The ``[gains.<scheme>]`` tables of ``spec``: a gain set per PD-type scheme, the weights
    of a reference law; ``ValueError`` (one line) for a scheme that learns nothing or none."""
    gains_sec = spec.get("gains", {})
    if not isinstance(gains_sec, dict):
        raise ValueError("[gains] must be a table of per-scheme tables")
    defaults: dict[str, GainSet | NormOptimalWeights] = {}
    for scheme, g in gains_sec.items():
        try:
            law = get_scheme(scheme)
        except ValueError:
            law = None
        if law is None or not law.learns:
            raise ValueError(f"unknown scheme {scheme!r} in [gains]")
        defaults[scheme] = law.params_type.from_dict(g)  # a gain set, or a reference law's weights
    return defaults


def task_from_dict(spec: dict, name: str = "custom", base: Path | None = None) -> Task:
    """Build and validate a task from a parsed TOML document."""
    unknown = sorted(set(spec) - _SECTIONS)
    if unknown:
        raise ValueError(f"unknown section(s) in task spec: {', '.join(unknown)}")
    tr = _section(spec, "trajectory", _TRAJ_KEYS, strings=("kind", "file", "resample"))
    if base is not None and "file" in tr and not Path(tr["file"]).is_absolute():
        # the spec keeps the resolved path, so that copies (``with_overrides``) find the file
        tr = dict(tr, file=str(Path(base) / tr["file"]))
        spec = dict(spec, trajectory=tr)
    fb = PIController(**_section(spec, "feedback", {"kp", "ki", "form", "fs_hz"},
                                 numbers=("kp", "ki", "fs_hz"), strings=("form",)))
    traj = _trajectory(tr, base, fb.fs_hz)
    periods = _int("trajectory", "periods", tr.get("periods", 5), 1)
    measure = _int("trajectory", "measure_periods", tr.get("measure_periods", 1), 1)
    if measure > periods:
        raise ValueError(
            f"trajectory.measure_periods ({measure}) must not exceed periods ({periods})"
        )

    if periods * traj.period_samples < MIN_TRIAL_SAMPLES:
        raise ValueError(f"trajectory: a trial of {periods * traj.period_samples} samples ({periods} "
                         f"period(s) of {traj.period_samples}) is too short; the learning law needs at "
                         f"least {MIN_TRIAL_SAMPLES} (more periods, or a slower path)")

    nominal = _nominal(_section(spec, "nominal", {"preset", "x", "y"}))
    for a, axis in zip("xy", discretise_nominal(nominal, fb.fs_hz), strict=True):
        radius = loop_pole_radius(axis, fb)
        if radius >= 1.0:
            raise ValueError(f"feedback: the PI (kp {fb.kp:g}, ki {fb.ki:g}) does not stabilise the "
                             f"nominal {a} axis (a closed-loop pole at |z| = {radius:.4f}); lower "
                             "feedback.kp or feedback.ki")

    t = dict(_section(spec, "truth", _TRUTH_KEYS, strings=("preset", "base")))
    t_preset = t.pop("preset", "nominal")
    if t_preset not in TRUTH_PRESETS:
        raise ValueError(f"truth.preset must be one of {sorted(TRUTH_PRESETS)}, got {t_preset!r}")
    for k, v in t.items():
        if k == "base":
            continue
        if k == "hysteresis":
            if not isinstance(v, bool):
                raise ValueError(f"truth.hysteresis must be true or false, got {v!r}")
        elif v is not None and (isinstance(v, bool) or not isinstance(v, int | float)):
            raise ValueError(f"truth.{k} must be a number, got {v!r}")
    for k in ("flexible_mode_hz", "voltage_limit_v"):  # TOML has no null: 0 or "none" disables
        if k in t and t[k] in (0, 0.0, "none"):
            t[k] = None
    truth = TRUTH_PRESETS[t_preset].replace(**t)
    if truth.flexible_mode_hz is not None and not truth.flexible_mode_hz < fb.fs_hz / 2:
        raise ValueError(f"truth.flexible_mode_hz must be below Nyquist ({fb.fs_hz / 2:g} Hz), "
                         f"got {truth.flexible_mode_hz!r}")

    noise = NoiseSpec(**_section(spec, "noise", {"measurement_std_um", "disturbance_std_v", "seed"},
                                 numbers=("measurement_std_um", "disturbance_std_v")))
    score = ScoreSpec.from_dict(_section(spec, "score", {"iteration", "horizon", "tracking_weight"}))
    uncertainty = Uncertainty.from_dict(_section(spec, "uncertainty",
                                                 {f.name for f in fields(Uncertainty)}))

    defaults = _default_gains(spec)

    return Task(
        name=str(spec.get("name", name)),
        trajectory=traj,
        periods=periods,
        measure_periods=measure,
        nominal=nominal,
        truth=truth,
        noise=noise,
        feedback=fb,
        default_gains=defaults,
        score=score,
        uncertainty=uncertainty,
        description=str(spec.get("description", "")),
        spec=spec,
    )


def _spec_dir():
    return resources.files("stage_env") / "task_specs"


def registered_tasks() -> dict[str, str]:
    """Names of the registered tasks and their one-line descriptions."""
    out = {}
    for f in sorted(_spec_dir().iterdir(), key=lambda p: p.name):
        if f.name.endswith(".toml"):
            d = tomllib.loads(f.read_text())
            out[f.name[:-5]] = d.get("description", "")
    return out


def load_task(name_or_path: str | Path | Task) -> Task:
    """A registered task by name, or a TOML task spec by path."""
    if isinstance(name_or_path, Task):
        return name_or_path
    s = str(name_or_path)
    builtin = _spec_dir() / f"{s}.toml"
    if "/" not in s and not s.endswith(".toml"):
        if not builtin.is_file():
            raise ValueError(
                f"unknown task {s!r}; registered tasks: {', '.join(registered_tasks())} "
                "(or give a path to a .toml spec)"
            )
        return task_from_dict(tomllib.loads(builtin.read_text()), name=s)
    p = Path(s)
    if not p.is_file():
        raise ValueError(f"task spec {s!r} does not exist")
    try:
        spec = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{s}: invalid TOML ({exc})") from None
    return task_from_dict(spec, name=p.stem, base=p.parent)
