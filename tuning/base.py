"""The one interface of every tuner: task + scheme + budget + seed -> gain set + record.

A tuner sees only the task's **nominal** model: ``nominal_task`` replaces the truth plant by the
nominal one (the task's noise levels are kept: a tuner may simulate, on the model it has).

What every tuner optimises (``Objective``): the task's score (``stage_env.score``: the worst
per-trial ``sqrt(contour^2 + w^2 tracking^2)`` over iterations 30 ... 200, a candidate that does
not hold ranking after every one that does), over the search box of ``search_to_gains`` (the
environments' action box and the integral gain ``ki``), among the candidates that meet the
default-gain rule's robust monotone condition (``stage_env.design.robust_peak``): what a tuner
returns must hold on the same class of truth plants as the defaults, and it is judged on the
truth plant, which it never sees. The returned gain set carries a ``tuning`` record (method,
scheme, task, budget, seed, wall time, simulated trials used, certificate) and round-trips
through the core's gain-set JSON.

Certificate rule (every tuner, ``CertificateRule``): a gain set is *certified* when the exact
lifted analysis of the nominal model gives ``rho <= 1 - margin`` and ``rho_upper_gain <= 1 -
margin`` (``kind="spectral"``, the default; on long trials, where ARPACK cannot resolve a radius,
its exponentially weighted norm bound ``lifted.rho_bound`` instead), or ``norm2 <= 1 - margin``
(``kind="monotone"``: the error of the whole trial falls at every iteration). Default margin
1e-3: a radius within 1e-4 of 1 is below the numerical uncertainty of rho on long trials
(benchmarks/README.md), so "below 1" alone certifies nothing there. ``norm2``, ``norm2_robust``
and the frequency bound are reported beside them. A tuner that cannot certify its best
candidate returns the best certified one it found, and says so in
``record["certificate"]["note"]``; if none is certified, it raises ``UncertifiedError`` (never
returns an uncertified gain set silently).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from stage_env.design import (
    MARGIN,
    RobustCondition,
    default_params,
    norm_optimal_holds,
    norm_optimal_peaks,
    robust_peak,
)
from stage_env.gains import GainSet, NormOptimalWeights
from stage_env.lifted import analyze, below_one
from stage_env.model import Model
from stage_env.noilc import DENSE_MAX, nominal_factors
from stage_env.params import (
    gain_row,
    params_to_search,
    search_to_params,
)
from stage_env.registry import get_scheme
from stage_env.simulate import LearningRun, Simulator
from stage_env.tasks import Task, load_task


class UncertifiedError(RuntimeError):
    """No candidate of a tuner passed the certificate."""


#: the default certificate margin below 1 (see the module docstring)
CERT_MARGIN = 1e-3
CERT_KINDS = ("spectral", "monotone")


@dataclass(frozen=True)
class CertificateRule:
    """What ``certify`` requires: ``kind`` "spectral" (rho and rho_upper_gain at most ``1 -
    margin``) or "monotone" (norm2 at most ``1 - margin``)."""

    kind: str = "spectral"
    margin: float = CERT_MARGIN

    def __post_init__(self) -> None:
        if self.kind not in CERT_KINDS:
            raise ValueError(f"unknown certificate {self.kind!r}; choose {' or '.join(CERT_KINDS)}")
        m = self.margin
        if isinstance(m, bool) or not isinstance(m, int | float) or not np.isfinite(m) or not 0 <= m < 1:
            raise ValueError(f"the certificate margin must be a number in [0, 1), got {m!r}")


def nominal_task(task: Task | str) -> Task:
    """The task as a tuner sees it: truth plant = nominal model (noise kept)."""
    t = load_task(task)
    return t.with_nominal_truth()


def certify(task: Model | Task | str, scheme: str, gains: GainSet,
            rule: CertificateRule | None = None) -> dict[str, Any]:
    """Exact lifted analysis on the nominal model (of a ``Model``, or of a task's
    ``nominal_task``) and the certificate verdict under ``rule`` (default ``CertificateRule()``:
    spectral, margin 1e-3)."""
    rule = rule or CertificateRule()
    model = task if isinstance(task, Model) else Model.of(nominal_task(task))
    if get_scheme(scheme).norm_optimal:  # no lifted M of the PD form: the norm-optimal law's own map
        peaks = norm_optimal_peaks(model, scheme, gains)
        exact = nominal_factors(model, scheme, gains)  # its lifted input map (short trials)
        rho = exact["rho_lifted"]
        ok = norm_optimal_holds(peaks) and (rho is None or rho <= 1.0 - rule.margin)
        return {"certified": ok, "rule": "design.norm_optimal_holds",
                "rho": rho, "rho_upper_gain": None, "norm2": exact["norm2_lifted"],
                "norm2_robust": None, "route": "frequency", **peaks,
                "notes": ["norm-optimal law: the robust condition on its input map's factor per "
                          "frequency (long-trial approximation, design.norm_optimal_peaks); rho "
                          "and norm2: its lifted input map on the nominal model (noilc."
                          f"lifted_factors, up to {DENSE_MAX} samples per axis)"]}
    try:
        # the norms are reported for certified gain sets only (on long trials they cost more
        # than the verdict)
        a = analyze(model, scheme, gains, norms="if_stable")
    except RuntimeError as exc:  # the eigenvalue solver could not resolve rho: not certified
        return {"certified": False, "rule": asdict(rule), "rho": None, "rho_upper_gain": None,
                "norm2": None, "norm2_robust": None, "route": "matrix-free", "notes": [str(exc)]}
    # rho <= 1 - margin at both ends of the nonlinear gain: the eigenvalue, or where ARPACK could
    # not resolve it (long trials) the weighted-norm upper bound (``lifted.rho_bound``)
    limit = 1.0 - rule.margin
    ok = below_one(a, "rho", limit) and below_one(a, "rho_upper_gain", limit)
    if rule.kind == "monotone":
        ok = ok and a["norm2"] is not None and a["norm2"] <= limit
    out = {
        "notes": a.get("notes", []),
        "certified": ok,
        "rule": asdict(rule),
        "freq_bound": a.get("freq_bound"),
        "rho": a["rho"],
        "rho_upper_gain": a["rho_upper_gain"],
        "norm2": a["norm2"],
        "norm2_robust": a["norm2_robust"],
        "route": a["route"],
        # the default-gain rule's robust monotone condition (design.robust_peak), reported
        "robust_peak": robust_peak(model, scheme, gains),
    }
    for k in ("rho_bound", "rho_upper_gain_bound"):
        if k in a:
            out[k] = a[k]
    return out


@dataclass
class Budget:
    """Simulated trials a tuner may spend (each learning run of K iterations costs K + 1)."""

    trials: int
    used: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or self.trials < 1:
            raise ValueError(f"budget must be a whole number of simulated trials >= 1, got {self.trials!r}")

    @property
    def left(self) -> int:
        return self.trials - self.used

    def can_afford(self, iterations: int, runs: int = 1) -> bool:
        return self.used + (iterations + 1) * runs <= self.trials

    def charge(self, iterations: int, runs: int = 1) -> None:
        self.used += (iterations + 1) * runs


#: added to the score of a candidate that does not hold on the nominal model (1 mm), so that
#: every candidate that holds ranks before it
NOT_HOLDING_PENALTY_UM = 1.0e3


def search_to_gains(z: np.ndarray, scheme: str, model: Model) -> GainSet | NormOptimalWeights:
    """The gain set (norm-optimal schemes: the weights) of a point ``z`` (shape
    ``(action_dim(scheme),)``, in [-1, 1]) of the search box (``params.search_to_params``), with
    ``model``'s feedback gains and sample rate and the Q order of the scheme's defaults."""
    return search_to_params(z, scheme, model.feedback.ki, model.fs_hz,
                            default_params(model.task, scheme).q_order, model.feedback.kp)


def gains_to_search(g: GainSet | NormOptimalWeights, scheme: str, model: Model) -> np.ndarray:
    """The search-box point of ``g`` (``params.params_to_search``, with ``model``'s feedback
    gains); raises if a value is out of range."""
    return params_to_search(g, scheme, model.feedback.ki, model.feedback.kp)


@dataclass
class Objective:
    """The score of a gain set on the nominal model, charged to ``budget``.

    The score is the task's (``stage_env.score``): the worst per-trial score
    ``sqrt(contour^2 + w^2 tracking^2)`` over iterations ``score.iteration ... score.horizon``
    of a learning run of ``score.horizon`` iterations, mean over ``seeds`` (the tuner's own).
    A candidate that does not hold on the nominal model (``holds`` false, a divergence
    included) scores ``NOT_HOLDING_PENALTY_UM`` more. A candidate that breaks the robust
    monotone condition of the default-gain rule (``design.robust_peak > 1 - design.MARGIN``:
    it would not hold on every truth plant of the class the defaults are made for) is not
    simulated, costs nothing, is not kept, and scores ``inf``.
    """

    sim: Simulator
    scheme: str
    budget: Budget
    seeds: list[int]
    evaluations: list[tuple[GainSet, float]] = field(default_factory=list)
    rejected: int = 0

    @property
    def iterations(self) -> int:
        return self.sim.model.task.score.horizon

    def __post_init__(self) -> None:
        # the condition's frequency responses of the nominal model, once per objective
        self._condition = (None if get_scheme(self.scheme).norm_optimal
                           else RobustCondition(self.sim.model))

    def feasible(self, gains: GainSet | NormOptimalWeights) -> bool:
        """Whether ``gains`` meet the robust monotone condition (``design.robust_peak``; for
        norm-optimal weights ``design.norm_optimal_holds``)."""
        if self._condition is None:
            return norm_optimal_holds(norm_optimal_peaks(self.sim.model, self.scheme, gains))
        peak = self._condition.peaks(gain_row(gains), self.scheme, gains.q_order)[0]
        return bool(peak <= 1.0 - MARGIN)

    def __call__(self, gains: GainSet | NormOptimalWeights) -> float:
        if not self.feasible(gains):
            self.rejected += 1
            return float("inf")
        if not self.budget.can_afford(self.iterations, len(self.seeds)):
            raise BudgetExhausted
        self.budget.charge(self.iterations, len(self.seeds))
        h = LearningRun(self.sim, self.scheme, self.seeds).history(gains, self.iterations)
        j = h.judge()
        score = float(j["score_um"]) + (0.0 if j["holds"] else NOT_HOLDING_PENALTY_UM)
        self.evaluations.append((gains, score))
        return score

    def ranked(self) -> list[tuple[GainSet, float]]:
        """The evaluations so far; raises ``ValueError`` if the budget allowed none."""
        if not self.evaluations:
            need = (self.iterations + 1) * len(self.seeds)
            what = (f"{self.rejected} candidate(s) broke the robust condition and none met it"
                    if self.rejected and self.budget.can_afford(self.iterations, len(self.seeds))
                    else f"budget of {self.budget.trials} trials is too small for one "
                         f"evaluation ({need} trials)")
            raise ValueError(what)
        return self.evaluations


#: the registered methods whose tuners tune the norm-optimal weights too (``Tuner.tunes_weights``;
#: the convex and the nonlinear tuner are built on the PD-type law's form)
WEIGHT_METHODS = ("default", "random", "optuna", "rl")


class BudgetExhausted(Exception):
    """Raised by ``Objective`` when the next evaluation would exceed the budget."""


class Tuner:
    """Base class: subclasses implement ``_tune`` and set ``name``.

    ``tune`` validates the request, times it, certifies the result and attaches the record.
    """

    name = "base"
    #: default budget in simulated trials
    default_budget = 2000
    #: whether the tuner also tunes the norm-optimal schemes' weights (``registry.Scheme.norm_optimal``)
    tunes_weights = False
    #: whether the tuner scores candidates by ``Objective`` (a budget below one scored run,
    #: ``score.horizon + 1`` trials, is refused before the search starts, not after it)
    scores_runs = True
    #: the certificate of the current ``tune`` call (what ``best_certified`` and ``certify``
    #: inside ``_tune`` are given)
    rule = CertificateRule()

    def tune(self, task: Task | str, scheme: str = "ilc+nlccilc", budget: int | None = None,
             seed: int = 0, certificate: str = "spectral", margin: float = CERT_MARGIN) -> GainSet:
        """Tune ``scheme``'s gains on ``task``'s nominal model; the result passes the
        certificate ``certificate`` ("spectral" or "monotone") with ``margin``."""
        self.rule = CertificateRule(certificate, margin)
        law = get_scheme(scheme)
        if not law.learns:
            raise ValueError(f"scheme {scheme!r} has no learning gains to tune")
        if law.norm_optimal and not self.tunes_weights:
            raise ValueError(f"method {self.name!r} tunes the PD-type schemes' gains only; the "
                             f"norm-optimal weights of {scheme!r} are tuned by "
                             f"{', '.join(WEIGHT_METHODS)}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a whole number >= 0, got {seed!r}")
        b = Budget(self.default_budget if budget is None else budget)
        t0 = time.perf_counter()
        full = load_task(task)
        need = full.score.horizon + 1
        if self.scores_runs and b.trials < need:
            raise ValueError(f"budget of {b.trials} trials is too small for one evaluation "
                             f"({need} trials)")
        sim = Simulator(nominal_task(full))
        gains, extra = self._tune(sim, scheme, b, seed)
        # a tuner that certified its result already passes the certificate on (one analysis)
        cert = extra.pop("certificate", None) or certify(sim.model, scheme, gains, self.rule)
        if not cert["certified"]:
            raise UncertifiedError(
                f"{self.name}: the gain set it found is not certified ({self.rule.kind}, margin "
                f"{self.rule.margin:g}: rho = {cert['rho']}, norm2 = {cert['norm2']}, "
                f"rho_upper_gain = {cert['rho_upper_gain']}; {'; '.join(cert.get('notes', []))})"
            )
        record = {
            "method": self.name,
            "task": full.name,
            "scheme": scheme,
            "budget_trials": b.trials,
            "trials_used": b.used,
            "seed": seed,
            "wall_time_s": time.perf_counter() - t0,
            "certificate": cert,
            **extra,
        }
        return gains.replace(tuning=record)

    def _tune(self, sim: Simulator, scheme: str, budget: Budget, seed: int) -> tuple[GainSet, dict]:
        raise NotImplementedError


def best_certified(model: Model, scheme: str, ranked: list[tuple[GainSet, float]],
                   limit: int = 10, rule: CertificateRule | None = None) -> tuple[GainSet, dict]:
    """The best-scoring candidate that passes the certificate ``rule`` (trying at most
    ``limit``)."""
    for i, (g, score) in enumerate(sorted(ranked, key=lambda gs: gs[1])[:limit]):
        cert = certify(model, scheme, g, rule)
        if cert["certified"]:
            note = "" if i == 0 else f"the {i} better-scoring candidate(s) were not certified"
            return g, {"objective_um": score, "note": note, "certificate": cert}
    raise UncertifiedError(f"none of the {min(limit, len(ranked))} best candidates is certified")
