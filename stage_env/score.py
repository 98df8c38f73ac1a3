"""The one score of a learning run: contour accuracy first, timing along the path second,
judged over a horizon of iterations.

Per trial (true errors, over the measurement window)::

    score_um = sqrt(contour_rms_um**2 + tracking_weight**2 * tracking_rms_um**2)

with ``tracking_rms_um`` the RMS over the window of the length of the true tracking-error vector
``r_d - r`` (``sqrt(rms_x**2 + rms_y**2)``: a stage offset from its reference by 30 nm in any
direction has a tracking RMS of 30 nm). The contour error alone ignores timing: a stage that runs
far behind its reference along the path can keep a small contour error (gain sets with zero
individual-axis gains trail a 200 Hz, 5 um circle by about 6 um); the weighted tracking term
makes such a stage score badly. This is the shape of the cross-coupled ILC costs of Barton and
Alleyne, which weight the contour error and the individual-axis errors together.

Default ``tracking_weight`` 0.1: 1 nm of contour error counts as much as 10 nm of tracking error.
Contour error is what a machined or scanned part shows; a timing error of a few tens of nm on a
path run at mm/s is a delay of microseconds, which matters to a scan's pixel placement and a
machining process at that scale only an order of magnitude later.

A run is judged over iterations ``iteration`` ... ``horizon`` (defaults 30 and 200: how fast it
learns, and whether it lasts, since an ILC runs for hundreds of trials on a real machine): the
**ranked figure** ``score_um`` is the worst per-trial score over that window, mean over seeds.
``holds`` is true when no run diverged and the mean score at the horizon is at most
``HOLD_RATIO`` (1.1) times the mean score at ``iteration``, or at most ``HOLD_FLOOR`` (2) times
the noise floor (where the caller gives it): an error that near the gauges' floor is noise, not
a climb.

A task spec sets the three in its ``[score]`` section::

    [score]
    iteration = 30          # learning iterations before the window opens
    horizon = 200           # the last iteration judged
    tracking_weight = 0.1   # w: nm of contour error per 10 nm of tracking error
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

#: the score at the horizon may exceed the score at ``iteration`` by at most 10 % for a run to
#: hold: noise moves a 5-seed mean by a few per cent, a climbing error by far more
HOLD_RATIO = 1.1
#: a score at the horizon within this many noise floors holds whatever the score at
#: ``iteration`` was: at the floor one seed's per-trial score moves by tens of per cent from
#: trial to trial (12 seeds of a task at 1.7x the floor: the score at 200 is 0.33-1.55x the
#: score at 30 with gains whose error does not climb), so the ratio alone would call noise a climb
HOLD_FLOOR = 2.0


@dataclass(frozen=True)
class ScoreSpec:
    """How runs are scored (a task's ``[score]`` section).

    Parameters
    ----------
    iteration : int
        Learning iterations after which the judged window opens (default 30).
    horizon : int
        The last learning iteration judged (default 200); ``horizon >= iteration``.
    tracking_weight : float
        Weight ``w`` of the tracking RMS in the per-trial score (default 0.1, see the module
        docstring); ``w >= 0``, and 0 is the contour error alone.
    """

    iteration: int = 30
    horizon: int = 200
    tracking_weight: float = 0.1

    def __post_init__(self) -> None:
        for name in ("iteration", "horizon"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"score.{name} must be a whole number >= 1, got {v!r}")
        if self.horizon < self.iteration:
            raise ValueError(f"score.horizon ({self.horizon}) must not be below score.iteration "
                             f"({self.iteration})")
        w = self.tracking_weight
        if isinstance(w, bool) or not isinstance(w, int | float) or not np.isfinite(w) or w < 0:
            raise ValueError(f"score.tracking_weight must be a finite number >= 0, got {w!r}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ScoreSpec:
        unknown = sorted(set(d) - {"iteration", "horizon", "tracking_weight"})
        if unknown:
            raise ValueError(f"unknown key(s) in [score]: {', '.join(unknown)}")
        vals = dict(d)
        for k in ("iteration", "horizon"):  # TOML floats such as 30.0 are whole numbers too
            v = vals.get(k)
            if isinstance(v, float) and v.is_integer():
                vals[k] = int(v)
        if isinstance(vals.get("tracking_weight"), int) and not isinstance(vals["tracking_weight"], bool):
            vals["tracking_weight"] = float(vals["tracking_weight"])
        return cls(**vals)


def tracking_rms(tracking_rms_axes_um: np.ndarray) -> np.ndarray:
    """RMS of the tracking-error vector's length from the per-axis RMS values,
    ``sqrt(rms_x^2 + rms_y^2)``, shape ``(..., 2) -> (...)`` [um]."""
    t = np.asarray(tracking_rms_axes_um, dtype=float)
    return np.sqrt(t[..., 0] ** 2 + t[..., 1] ** 2)


def trial_score(contour_rms_um: np.ndarray, tracking_rms_axes_um: np.ndarray,
                tracking_weight: float) -> np.ndarray:
    """Per-trial score ``sqrt(contour^2 + w^2 tracking^2)`` [um].

    Parameters
    ----------
    contour_rms_um : array, shape (...)
        True contour RMS over the measurement window.
    tracking_rms_axes_um : array, shape (..., 2)
        True tracking RMS of the x and y axes over the window.
    tracking_weight : float
        ``w`` (see ``ScoreSpec``).
    """
    c = np.asarray(contour_rms_um, dtype=float)
    return np.sqrt(c**2 + tracking_weight**2 * tracking_rms(tracking_rms_axes_um) ** 2)


def judge(metrics: dict[str, np.ndarray], spec: ScoreSpec, noise_floor_um: float = 0.0,
          hold_ratio: float = HOLD_RATIO) -> dict[str, Any]:
    """The score fields of a run history.

    Parameters
    ----------
    metrics : dict of arrays
        ``RunHistory.metrics``: ``contour_rms_um`` of shape ``(K + 1, R)``, ``tracking_rms_um``
        of shape ``(K + 1, R, 2)``, ``diverged`` of shape ``(K + 1, R)``; entry i is the trial
        after i learning updates.
    spec : ScoreSpec
    noise_floor_um : float
        The runs' noise floor [um] (``simulate.noise_floor``); 0 (the default) judges ``holds``
        by the ratio alone.
    hold_ratio : float
        The climb ``holds`` allows: ``HOLD_RATIO`` (the judge's), or less for a check with a
        margin (the design rule's refinement).

    Returns
    -------
    dict
        ``score_history_um`` (mean over seeds per iteration, always), and where the history
        reaches ``spec.horizon``: ``score_um`` (the ranked figure: worst score over iterations
        ``iteration ... horizon``, mean over seeds), ``score_at_iteration_um``,
        ``score_at_horizon_um``, ``contour_rms_at_iteration_um``,
        ``contour_rms_at_horizon_um``, ``tracking_rms_at_iteration_um`` and
        ``tracking_rms_at_horizon_um`` (per axis, mean over seeds), ``worst_iteration`` and
        ``holds``; otherwise ``score_note`` says how many iterations they need.
    """
    c = np.asarray(metrics["contour_rms_um"], dtype=float)
    t = np.asarray(metrics["tracking_rms_um"], dtype=float)
    per_run = trial_score(c, t, spec.tracking_weight)  # (K + 1, R)
    out: dict[str, Any] = {"score_history_um": per_run.mean(axis=1).tolist(), "score": {
        "iteration": spec.iteration, "horizon": spec.horizon,
        "tracking_weight": spec.tracking_weight}}
    k = per_run.shape[0] - 1
    if k < spec.horizon:
        out["score_note"] = (f"the score needs {spec.horizon} learning iterations (score.horizon); "
                             f"this run has {k}")
        return out
    lo, hi = spec.iteration, spec.horizon
    window = per_run[lo: hi + 1]  # (hi - lo + 1, R)
    worst = window.max(axis=0)
    diverged = bool(np.asarray(metrics["diverged"])[: hi + 1].any())
    at_it, at_h = float(per_run[lo].mean()), float(per_run[hi].mean())
    out.update(
        score_um=float(worst.mean()),
        score_at_iteration_um=at_it,
        score_at_horizon_um=at_h,
        contour_rms_at_iteration_um=float(c[lo].mean()),
        contour_rms_at_horizon_um=float(c[hi].mean()),
        tracking_rms_at_iteration_um=t[lo].mean(axis=0).tolist(),
        tracking_rms_at_horizon_um=t[hi].mean(axis=0).tolist(),
        worst_iteration=int(lo + np.argmax(window.mean(axis=1))),
        holds=bool(not diverged and at_h <= max(hold_ratio * at_it, HOLD_FLOOR * noise_floor_um)),
    )
    return out


def floor_ratio(doc: dict[str, Any], noise_floor_um: float) -> dict[str, Any]:
    """``ratio_to_noise_floor`` and ``ratio_of`` of an evaluation document (``evaluate --json``'s
    layout): the ranked figure's ratio to the noise floor where ``doc`` has one (``score_um``),
    else the final contour RMS's (``final.contour_rms_um``); None without noise."""
    ranked = "score_um" in doc
    figure = doc["score_um"] if ranked else doc["final"]["contour_rms_um"]
    return {"ratio_to_noise_floor": float(figure / noise_floor_um) if noise_floor_um > 0 else None,
            "ratio_of": "score_um" if ranked else "final.contour_rms_um"}
