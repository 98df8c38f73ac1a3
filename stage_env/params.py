"""The learning laws' parameter formats: the gain row with named columns, the weight row, the
action map of the environments, the tuners' search box and the cap on Q's cutoff. The
environments (``stage_env.envs``), the engine and the tuners read these formats here; nothing
copies them. Which of them a scheme takes (its family, its action's components) is its
``registry.Scheme``'s.

Gain row
--------
The compiled update (``schemes``, ``fused``) reads a PD-type gain set as one row of
``GAIN_ROW`` floats, in the order of ``GAIN_COLUMNS`` (``gain_row``, ``array_to_gains``; the
column of a name: ``COL[name]``, or the constants ``KP_X`` ... ``KI_Y``):

``kp_x, kp_y, kd_x, kd_y, q_cutoff_hz, kp_eps, kd_eps, alpha, delta_um, ki_x, ki_y``

(a row of the first 9 only has no integral term). The norm-optimal laws' weight row is
``NormOptimalWeights.row`` (``gains.WEIGHT_KEYS``).

Action mapping
--------------
The action is a vector in [-1, 1]^d; component j maps to a physical gain by one of two scales
(t = (a + 1) / 2 in [0, 1]):

- ``log1p`` (gains that may be zero): ``g = s ((1 + hi / s)^t - 1)``: a = -1 gives exactly 0,
  a = 1 gives ``hi``; logarithmic above the knee ``s``, linear below it.
- ``log``: ``g = lo (hi / lo)^t``.

=====  =============  ===========  =====  ======  ========  =========================
index  gain           unit         scale  knee s  range     schemes
=====  =============  ===========  =====  ======  ========  =========================
0      kp (x)         V/um         log1p  0.01    0 ... 50  all
1      kp (y)         V/um         log1p  0.01    0 ... 50  all
2      kd (x)         V/um         log1p  0.01    0 ... 50  all
3      kd (y)         V/um         log1p  0.01    0 ... 50  all
4      q_cutoff_hz    Hz           log            100 ...   all
                                                  5000
5      kp_eps         V/um         log1p  0.01    0 ... 50  ilc+ccilc, ilc+nlccilc
6      kd_eps         V/um         log1p  0.01    0 ... 50  ilc+ccilc, ilc+nlccilc
7      alpha          1            log1p  0.01    0 ... 10  ilc+nlccilc
8      delta_um       um           log            1e-4 ...  ilc+nlccilc
                                                  1
last   ki (x and y)   V/(um s)     log1p  0.005   0 ... 2   all (as a multiple of the
                                                            feedback's ki: ``KI_SCALE``)
=====  =============  ===========  =====  ======  ========  =========================

The learning gains kp, kd, kp_eps and kd_eps are multiples of the feedback's kp (the ranges
above are for kp = 1 V/um, every named task's; ``kp_feedback``), so that the box holds the
design rule's gains (kd up to 24 x the feedback's kp) on every task, as ``ki``'s scale does.

``d`` is 6 for ``ilc``, 8 for ``ilc+ccilc`` and 10 for ``ilc+nlccilc``: the gains of the
scheme's rows above, then the integral learning gain ``ki`` (an extension of the paper's law,
``GainSet.ki``, one value for both axes) as the last component. Only the Q filter's order
``q_order`` is fixed (the task's default gains' for the scheme), not an action.

The norm-optimal reference laws (``stage_env.noilc``) take their weights as the action
(``registry.Scheme.weight_actions``; error weights ``w_e = w_x = w_y = 1``, ``w_u = 0``, Q order 2):

=====  =============  =====  ======  ============  =================
index  weight         scale  knee s  range         schemes
=====  =============  =====  ======  ============  =================
0      w_du           log            1e-6 ... 1    noilc, ccnoilc
1      w_c            log1p  0.01    0 ... 10      ccnoilc
last   q_cutoff_hz    log            100 ... 5000  noilc, ccnoilc
=====  =============  =====  ======  ============  =================

Search box
----------
The tuners search the action box (``search_to_params``, ``params_to_search``: the action map
with a task's feedback gains and sample rate; ``tuning.base.search_to_gains`` and
``gains_to_search`` supply a task's values), so a tuner's point and an agent's action are the
same vector.
"""

from __future__ import annotations

import numpy as np

from .gains import WEIGHT_KEYS, GainSet, NormOptimalWeights
from .qfilter import Q_MAX_NYQUIST_FRACTION
from .registry import get_scheme, scheme_names

#: the columns of a gain row, in order (see the module docstring)
GAIN_COLUMNS = ("kp_x", "kp_y", "kd_x", "kd_y", "q_cutoff_hz", "kp_eps", "kd_eps", "alpha",
                "delta_um", "ki_x", "ki_y")
#: the column of each name of ``GAIN_COLUMNS``
COL = {name: j for j, name in enumerate(GAIN_COLUMNS)}
KP_X, KP_Y, KD_X, KD_Y, Q_CUTOFF_HZ, KP_EPS, KD_EPS, ALPHA, DELTA_UM, KI_X, KI_Y = range(11)
#: entries of a gain row
GAIN_ROW = len(GAIN_COLUMNS)

#: Names of the gain components of the action, in order (the first ``d - 1`` are used; the last
#: component is ``ki``: ``action_names``).
ACTION_NAMES = ("kp_x", "kp_y", "kd_x", "kd_y", "q_cutoff_hz", "kp_eps", "kd_eps", "alpha", "delta_um")
#: Scale, knee / low end, high end of each component (see the module docstring).
ACTION_SCALES = (
    ("log1p", 0.01, 50.0), ("log1p", 0.01, 50.0), ("log1p", 0.01, 50.0), ("log1p", 0.01, 50.0),
    ("log", 100.0, 5000.0), ("log1p", 0.01, 50.0), ("log1p", 0.01, 50.0), ("log1p", 0.01, 10.0),
    ("log", 1.0e-4, 1.0),
)

#: the action's last component, the integral learning gain (one for both axes): ``ki`` as a
#: multiple of the feedback's ki, on the action map's log1p scale (knee 0.005, top 2); the
#: coordinate -1 is ki = 0 (the paper's PD law), the design rule's candidates (0.05 ... 1/3) lie
#: inside, and the robust condition at DC (``L P -> ki / ki_feedback``, ``|1 - r| + 0.2 r <=
#: 0.98``) allows up to 1.65
KI_SCALE = ("log1p", 0.005, 2.0)


def gain_row(g: GainSet) -> np.ndarray:
    """The gain set as the compiled update's row (``GAIN_ROW`` entries, ``GAIN_COLUMNS``)."""
    return np.array([*g.kp, *g.kd, g.q_cutoff_hz, g.kp_eps, g.kd_eps, g.alpha, g.delta_um, *g.ki],
                    dtype=float)


def array_to_gains(row: np.ndarray, scheme: str, q_order: int) -> GainSet:
    """The GainSet of one gain row (unused terms of the scheme set to 0; a row of 9 entries has
    ``ki = 0``).

    Rows from ``actions_to_rows`` and ``gain_row`` are valid by construction
    (finite, >= 0, cutoff in range), so the value type's checks are skipped for them.
    """
    r = row.tolist()
    law = get_scheme(scheme)
    kp_eps, kd_eps, alpha = ((r[KP_EPS], r[KD_EPS], r[ALPHA]) if law.cross_coupled
                             else (0.0, 0.0, 0.0))
    if not law.nonlinear:
        alpha = 0.0
    g = object.__new__(GainSet)
    ki = (r[KI_X], r[KI_Y]) if len(r) > KI_X else (0.0, 0.0)
    for name, value in (("kp", (r[KP_X], r[KP_Y])), ("kd", (r[KD_X], r[KD_Y])), ("ki", ki),
                        ("kp_eps", kp_eps), ("kd_eps", kd_eps), ("alpha", alpha),
                        ("delta_um", r[DELTA_UM]), ("q_cutoff_hz", r[Q_CUTOFF_HZ]),
                        ("q_order", int(q_order)), ("tuning", None)):
        object.__setattr__(g, name, value)
    return g


def action_dim(scheme: str) -> int:
    """The length of ``scheme``'s action: a PD-type law's gain components and ``ki``, a
    norm-optimal law's weights; ``ValueError`` for a scheme that learns nothing."""
    law = get_scheme(scheme)
    if law.norm_optimal:
        return len(law.weight_actions)
    if not law.pd:
        raise ValueError(f"scheme {scheme!r} has no learning gains; choose one of "
                         f"{', '.join(scheme_names('pd', 'norm_optimal'))}")
    return law.gain_actions + 1


def scale_value(kind: str, lo: float, hi: float, a: np.ndarray) -> np.ndarray:
    """The value of actions ``a`` in [-1, 1] on one scale (module docstring)."""
    t = 0.5 * (np.minimum(np.maximum(a, -1.0), 1.0) + 1.0)
    return lo * np.expm1(t * np.log1p(hi / lo)) if kind == "log1p" else lo * (hi / lo) ** t


def scale_action(kind: str, lo: float, hi: float, v: float, name: str) -> float:
    """The action of value ``v`` on one scale; raises if ``v`` is outside its range."""
    low = 0.0 if kind == "log1p" else lo
    if not low <= v <= hi * (1 + 1e-12):
        raise ValueError(f"{name} = {v:g} is outside the action range [{low:g}, {hi:g}]")
    t = np.log1p(v / lo) / np.log1p(hi / lo) if kind == "log1p" else np.log(v / lo) / np.log(hi / lo)
    return float(np.clip(2.0 * t - 1.0, -1.0, 1.0))


def action_names(scheme: str) -> tuple[str, ...]:
    """The names of ``scheme``'s action components, in order (the table of the module
    docstring; the norm-optimal schemes': their weights')."""
    law = get_scheme(scheme)
    if law.norm_optimal:
        return tuple(name for name, *_ in law.weight_actions)
    return ACTION_NAMES[: action_dim(scheme) - 1] + ("ki",)


def actions_to_rows(actions: np.ndarray, scheme: str, ki_feedback: float = 0.0,
                    q_order: int = 2, kp_feedback: float = 1.0) -> np.ndarray:
    """The learning engine's parameter rows of actions ``(R, d)``: gain rows
    (``actions_to_rows``; ``ki_feedback``, ``kp_feedback``: the feedback's gains, which the
    action's ``ki`` and PD gains multiply) for the PD-type schemes, weight rows
    (``NormOptimalWeights.row``, with the law's fixed Q order ``q_order``) for the norm-optimal
    ones."""
    law = get_scheme(scheme)
    if not law.norm_optimal:
        return _gain_rows(actions, ki_feedback, kp_feedback)
    a = np.asarray(actions, dtype=float)
    vals = {name: scale_value(kind, lo, hi, a[:, j])
            for j, (name, kind, lo, hi) in enumerate(law.weight_actions)}
    base = NormOptimalWeights(w_e=1.0, w_c=0.0, w_x=1.0, w_y=1.0, q_order=q_order).row()
    rows = np.tile(base, (a.shape[0], 1))
    for name, v in vals.items():
        rows[:, WEIGHT_KEYS.index(name)] = v
    return rows


def cap_cutoffs(rows: np.ndarray, scheme: str, fs_hz: float) -> np.ndarray:
    """Hold the Q cutoff of parameter rows ``(R, width)`` (``actions_to_rows``) at most
    ``Q_MAX_NYQUIST_FRACTION * fs_hz``, in place: the action map's cutoffs reach 5 kHz, and at
    sample rates below 11.1 kHz the top of that range would pass Nyquist (at 20 kHz nothing
    changes). Returns ``rows``."""
    q = WEIGHT_KEYS.index("q_cutoff_hz") if get_scheme(scheme).norm_optimal else COL["q_cutoff_hz"]
    np.minimum(rows[:, q], Q_MAX_NYQUIST_FRACTION * fs_hz, out=rows[:, q])
    return rows


def row_to_params(row: np.ndarray, scheme: str, q_order: int) -> GainSet | NormOptimalWeights:
    """The gain set (``array_to_gains``) or the weights of one parameter row."""
    if not get_scheme(scheme).norm_optimal:
        return array_to_gains(row, scheme, q_order)
    return NormOptimalWeights(*row[:7].tolist(), q_order=int(row[7]))


def params_to_action(p: GainSet | NormOptimalWeights, scheme: str, ki_feedback: float = 0.0,
                     kp_feedback: float = 1.0) -> np.ndarray:
    """The action (float64, shape ``(action_dim(scheme),)``; the gain and weight components
    rounded to float32) that maps to a gain set (its ki as a multiple of ``ki_feedback``, its PD
    gains of ``kp_feedback``) or to norm-optimal weights; raises ``ValueError`` if a value is
    out of range, if the two axes' ki differ (the action's one ki holds both), or, for
    weights, if their error weights are not the action's 1 (``w_u`` 0). The inverse of
    ``actions_to_rows`` to rounding."""
    law = get_scheme(scheme)
    if law.norm_optimal:
        fixed = law.fixed_weights
        if not isinstance(p, NormOptimalWeights):
            raise ValueError(f"scheme {scheme!r} takes norm-optimal weights, got {type(p).__name__}")
        if any(getattr(p, k) != 1.0 for k in fixed) or p.w_u != 0.0:
            raise ValueError(f"weights {p} are off the action box (error weights "
                             f"{', '.join(fixed)} 1, w_u 0)")
        return np.array([scale_action(kind, lo, hi, getattr(p, name), f"weight {name}")
                         for name, kind, lo, hi in law.weight_actions],
                        dtype=np.float32).astype(float)
    if not isinstance(p, GainSet):
        raise ValueError(f"scheme {scheme!r} takes a GainSet, got {type(p).__name__}")
    ki_x, ki_y = p.ki
    if abs(ki_x - ki_y) > 1e-12 * max(abs(ki_x), abs(ki_y)):
        raise ValueError(f"ki = ({ki_x:g}, {ki_y:g}) differs between the axes; the action's one "
                         "ki holds both")
    r = ki_x / ki_feedback if ki_feedback else (0.0 if ki_x == 0 else np.inf)
    _, _, hi = KI_SCALE
    if not 0.0 <= r <= hi * (1 + 1e-12):
        raise ValueError(f"ki = {ki_x:g} is outside the action range [0, {hi * ki_feedback:g}]")
    return np.append(_gain_actions(p, scheme, kp_feedback),
                     scale_action(*KI_SCALE, r, "ki / feedback ki"))


def snap_to_actions(p: GainSet | NormOptimalWeights, scheme: str, ki_feedback: float,
                    fs_hz: float, kp_feedback: float = 1.0) -> GainSet | NormOptimalWeights:
    """``p`` as the action map gives it back from its float32 action
    (``search_to_params(params_to_action(p).astype(float32))``): within float32 rounding of
    ``p`` (each gain within 3e-7 of itself plus its scale's knee: relative 3e-7 above the knee,
    absolute near 0), and exactly what an agent that plays ``params_to_action(p)`` in a
    float32 action space applies. ``p`` itself where the action box cannot hold it."""
    try:
        a = params_to_action(p, scheme, ki_feedback, kp_feedback).astype(np.float32)
    except ValueError:
        return p
    return search_to_params(a.astype(float), scheme, ki_feedback, fs_hz, p.q_order, kp_feedback)


_LO = np.array([lo for _, lo, _ in ACTION_SCALES])
_IS_LOG1P = np.array([kind == "log1p" for kind, _, _ in ACTION_SCALES])
_RATE = np.array([np.log1p(hi / lo) if kind == "log1p" else np.log(hi / lo)
                  for kind, lo, hi in ACTION_SCALES])


#: the gain columns that are multiples of the feedback's kp (``kp_feedback``)
_PD = np.array([j in (KP_X, KP_Y, KD_X, KD_Y, KP_EPS, KD_EPS) for j in range(len(ACTION_SCALES))])


def _gain_rows(actions: np.ndarray, ki_feedback: float = 0.0,
                     kp_feedback: float = 1.0) -> np.ndarray:
    """Gain rows ``(R, GAIN_ROW)`` (``gain_row``: the columns ``GAIN_COLUMNS``) of actions
    ``(R, d)`` in [-1, 1]: the gain components first (kp, kd, kp_eps and kd_eps multiples of
    ``kp_feedback``), the last column ``ki`` (both axes) as a multiple ``KI_SCALE`` of
    ``ki_feedback``; the gains beyond the action's are 0 (delta_um: 0.01, unused)."""
    a = np.minimum(np.maximum(np.asarray(actions, dtype=float), -1.0), 1.0)
    d = a.shape[1] - 1
    out = np.zeros((a.shape[0], GAIN_ROW))
    out[:, COL["delta_um"]] = 0.01
    x = 0.5 * (a[:, :d] + 1.0) * _RATE[:d]
    out[:, :d] = _LO[:d] * np.where(_IS_LOG1P[:d], np.expm1(x), np.exp(x))
    if kp_feedback != 1.0:
        out[:, :d][:, _PD[:d]] *= kp_feedback
    out[:, KI_X] = ki_feedback * scale_value(*KI_SCALE, a[:, d])
    out[:, KI_Y] = out[:, KI_X]
    return out


def _gain_actions(g: GainSet, scheme: str, kp_feedback: float = 1.0) -> np.ndarray:
    """The gain components of ``g``'s action (all but its last, ``ki``; PD gains as multiples of
    ``kp_feedback``); raises if a gain is out of range."""
    vals = gain_row(g)
    if kp_feedback != 1.0:
        vals[: len(_PD)][_PD] /= kp_feedback
    per = " / feedback kp" if kp_feedback != 1.0 else ""
    out = np.array([scale_action(*ACTION_SCALES[j], vals[j],
                                 f"gain {ACTION_NAMES[j]}{per if _PD[j] else ''}")
                    for j in range(get_scheme(scheme).gain_actions)])
    return np.clip(out, -1.0, 1.0).astype(np.float32).astype(float)


def search_to_params(z: np.ndarray, scheme: str, ki_feedback: float, fs_hz: float,
                     q_order: int, kp_feedback: float = 1.0) -> GainSet | NormOptimalWeights:
    """The parameters of a point ``z`` (shape ``(action_dim(scheme),)``, in [-1, 1]) of the
    action box: the action map, ``ki`` as a multiple of ``ki_feedback`` and the PD gains of
    ``kp_feedback``, the Q order ``q_order``
    (the law's, not searched) and the cutoff capped at ``fs_hz`` (``cap_cutoffs``); for the
    norm-optimal schemes the weights of the action."""
    z = np.clip(np.asarray(z, dtype=float), -1.0, 1.0)
    row = cap_cutoffs(actions_to_rows(z[None], scheme, ki_feedback, q_order, kp_feedback), scheme,
                      fs_hz)[0]
    return row_to_params(row, scheme, q_order)


def params_to_search(p: GainSet | NormOptimalWeights, scheme: str, ki_feedback: float,
                     kp_feedback: float = 1.0) -> np.ndarray:
    """The search-box point of ``p``: its action (``params_to_action``), with the mean of the
    two axes' ki where they differ (a tuner's warm start from gains of per-axis ki; the
    environments' ``gains_to_action`` refuses those instead)."""
    if not get_scheme(scheme).norm_optimal and isinstance(p, GainSet) and p.ki[0] != p.ki[1]:
        p = p.replace(ki=(float(np.mean(p.ki)),) * 2)
    return params_to_action(p, scheme, ki_feedback, kp_feedback)
