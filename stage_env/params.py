"""The learning laws' parameter formats: the schemes' names, the gain row with named
columns, the weight row, the action map of the environments, the tuners' search box and the
cap on Q's cutoff. The environments (``stage_env.envs``), the engine and the tuners read these
formats here; nothing copies them.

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
=====  =============  ===========  =====  ======  ========  =========================

``d`` is 5 for ``ilc``, 7 for ``ilc+ccilc`` and 9 for ``ilc+nlccilc``; ``q_order`` and the
integral learning gains ``ki`` (an extension of the paper's law, ``GainSet.ki``) are the task's
(its default gains for the scheme), not part of the action.

The norm-optimal reference laws (``stage_env.noilc``) take their weights as the action
(``NO_ACTION_SCALES``; error weights ``w_e = w_x = w_y = 1``, ``w_u = 0``, Q order 2):

=====  =============  =====  ======  ============  =================
index  weight         scale  knee s  range         schemes
=====  =============  =====  ======  ============  =================
0      w_du           log            1e-6 ... 1    noilc, ccnoilc
1      w_c            log1p  0.01    0 ... 10      ccnoilc
last   q_cutoff_hz    log            100 ... 5000  noilc, ccnoilc
=====  =============  =====  ======  ============  =================

Search box
----------
The tuners search the action box and, for the PD-type schemes, one more coordinate: the
integral gain ``ki`` (both axes) as a multiple of the feedback's ki on ``KI_SCALE``
(``search_to_params``, ``params_to_search``; ``tuning.base.search_to_gains`` and
``gains_to_search`` supply a task's values).
"""

from __future__ import annotations

import numpy as np

from .gains import WEIGHT_KEYS, GainSet, NormOptimalWeights
from .qfilter import Q_MAX_NYQUIST_FRACTION

SCHEMES = ("pi", "ilc", "ilc+ccilc", "ilc+nlccilc")
#: the reference laws beside the paper's: norm-optimal ILC and its cross-coupled form
#: (``stage_env.noilc``; their parameters are ``gains.NormOptimalWeights``)
NORM_OPTIMAL = ("noilc", "ccnoilc")
ALL_SCHEMES = SCHEMES + NORM_OPTIMAL
#: scheme codes of the compiled update (``_update_row``) and the fused engine step
SCHEME_CODES = {"ilc": 0, "ilc+ccilc": 1, "ilc+nlccilc": 2}

#: the columns of a gain row, in order (see the module docstring)
GAIN_COLUMNS = ("kp_x", "kp_y", "kd_x", "kd_y", "q_cutoff_hz", "kp_eps", "kd_eps", "alpha",
                "delta_um", "ki_x", "ki_y")
#: the column of each name of ``GAIN_COLUMNS``
COL = {name: j for j, name in enumerate(GAIN_COLUMNS)}
KP_X, KP_Y, KD_X, KD_Y, Q_CUTOFF_HZ, KP_EPS, KD_EPS, ALPHA, DELTA_UM, KI_X, KI_Y = range(11)
#: entries of a gain row
GAIN_ROW = len(GAIN_COLUMNS)

#: Names of the action components, in order (the first ``d`` are used).
ACTION_NAMES = ("kp_x", "kp_y", "kd_x", "kd_y", "q_cutoff_hz", "kp_eps", "kd_eps", "alpha", "delta_um")
#: Names of a gain row's columns: the actions', then the integral gains
GAIN_NAMES = GAIN_COLUMNS
#: Scale, knee / low end, high end of each component (see the module docstring).
ACTION_SCALES = (
    ("log1p", 0.01, 50.0), ("log1p", 0.01, 50.0), ("log1p", 0.01, 50.0), ("log1p", 0.01, 50.0),
    ("log", 100.0, 5000.0), ("log1p", 0.01, 50.0), ("log1p", 0.01, 50.0), ("log1p", 0.01, 10.0),
    ("log", 1.0e-4, 1.0),
)
ACTION_DIMS = {"ilc": 5, "ilc+ccilc": 7, "ilc+nlccilc": 9}

#: the norm-optimal schemes' actions: (weight, scale, knee / low end, high end)
NO_ACTION_SCALES = {
    "noilc": (("w_du", "log", 1e-6, 1.0), ("q_cutoff_hz", "log", 100.0, 5000.0)),
    "ccnoilc": (("w_du", "log", 1e-6, 1.0), ("w_c", "log1p", 0.01, 10.0),
                ("q_cutoff_hz", "log", 100.0, 5000.0)),
}

#: the tuners' search coordinate of the integral learning gain (one for both axes): ``ki`` as a
#: multiple of the feedback's ki, on the action map's log1p scale (knee 0.005, top 2); the
#: coordinate -1 is ki = 0 (the paper's PD law), the design rule's candidates (0.05 ... 1/3) lie
#: inside, and the robust condition at DC (``L P -> ki / ki_feedback``, ``|1 - r| + 0.2 r <=
#: 0.98``) allows up to 1.65
KI_SCALE = ("log1p", 0.005, 2.0)


def check_scheme(scheme: str) -> str:
    """``scheme`` if it is one of ``ALL_SCHEMES``, else ``ValueError`` naming them."""
    if scheme not in ALL_SCHEMES:
        raise ValueError(f"unknown scheme {scheme!r}; choose one of {', '.join(ALL_SCHEMES)}")
    return scheme


def params_type(scheme: str) -> type:
    """The parameter record of ``scheme``: ``NormOptimalWeights`` for the norm-optimal laws,
    else ``GainSet`` (read one with ``params_type(scheme).from_json`` / ``from_dict``)."""
    return NormOptimalWeights if scheme in NORM_OPTIMAL else GainSet


def gain_row(g: GainSet) -> np.ndarray:
    """The gain set as the compiled update's row (``GAIN_ROW`` entries, ``GAIN_COLUMNS``)."""
    return np.array([*g.kp, *g.kd, g.q_cutoff_hz, g.kp_eps, g.kd_eps, g.alpha, g.delta_um, *g.ki],
                    dtype=float)


def array_to_gains(row: np.ndarray, scheme: str, q_order: int) -> GainSet:
    """The GainSet of one gain row (unused terms of the scheme set to 0; a row of 9 entries has
    ``ki = 0``).

    Rows from ``actions_to_array`` and ``gain_row`` are valid by construction
    (finite, >= 0, cutoff in range), so the value type's checks are skipped for them.
    """
    r = row.tolist()
    kp_eps, kd_eps, alpha = ((r[KP_EPS], r[KD_EPS], r[ALPHA]) if scheme != "ilc"
                             else (0.0, 0.0, 0.0))
    if scheme == "ilc+ccilc":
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
    check_scheme(scheme)
    if scheme in NORM_OPTIMAL:
        return len(NO_ACTION_SCALES[scheme])
    if scheme not in ACTION_DIMS:
        raise ValueError(f"scheme {scheme!r} has no learning gains; choose one of "
                         f"{list(ACTION_DIMS) + list(NORM_OPTIMAL)}")
    return ACTION_DIMS[scheme]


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


def actions_to_rows(actions: np.ndarray, scheme: str, ki=(0.0, 0.0), q_order: int = 2) -> np.ndarray:
    """The learning engine's parameter rows of actions ``(R, d)``: gain rows
    (``actions_to_array``, with the law's fixed integral gains ``ki``) for the PD-type schemes,
    weight rows (``NormOptimalWeights.row``, with the law's fixed Q order ``q_order``) for the
    norm-optimal ones."""
    if scheme not in NORM_OPTIMAL:
        return actions_to_array(actions, ki)
    a = np.asarray(actions, dtype=float)
    vals = {name: scale_value(kind, lo, hi, a[:, j])
            for j, (name, kind, lo, hi) in enumerate(NO_ACTION_SCALES[scheme])}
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
    q = WEIGHT_KEYS.index("q_cutoff_hz") if scheme in NORM_OPTIMAL else COL["q_cutoff_hz"]
    np.minimum(rows[:, q], Q_MAX_NYQUIST_FRACTION * fs_hz, out=rows[:, q])
    return rows


def row_to_params(row: np.ndarray, scheme: str, q_order: int) -> GainSet | NormOptimalWeights:
    """The gain set (``array_to_gains``) or the weights of one parameter row."""
    if scheme not in NORM_OPTIMAL:
        return array_to_gains(row, scheme, q_order)
    return NormOptimalWeights(*row[:7].tolist(), q_order=int(row[7]))


def params_to_action(p: GainSet | NormOptimalWeights, scheme: str) -> np.ndarray:
    """The action (float32, shape (d,)) that maps to a gain set (``gains_to_action_vector``) or
    to norm-optimal weights; raises if a value is out of range."""
    if scheme not in NORM_OPTIMAL:
        return gains_to_action_vector(p, scheme)
    return np.array([scale_action(kind, lo, hi, getattr(p, name), f"weight {name}")
                     for name, kind, lo, hi in NO_ACTION_SCALES[scheme]], dtype=np.float32)


_LO = np.array([lo for _, lo, _ in ACTION_SCALES])
_IS_LOG1P = np.array([kind == "log1p" for kind, _, _ in ACTION_SCALES])
_RATE = np.array([np.log1p(hi / lo) if kind == "log1p" else np.log(hi / lo)
                  for kind, lo, hi in ACTION_SCALES])


def actions_to_array(actions: np.ndarray, ki: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Gain rows ``(R, GAIN_ROW)`` (``gain_row``: the columns ``GAIN_COLUMNS``) of actions
    ``(R, d)`` in [-1, 1]; the action components beyond d are 0 (delta_um: 0.01, unused);
    ``ki``: the integral learning gains of every row (not an action: the task's default for
    the scheme)."""
    a = np.asarray(actions, dtype=float)
    d = a.shape[1]
    out = np.zeros((a.shape[0], GAIN_ROW))
    out[:, COL["delta_um"]] = 0.01
    out[:, COL["ki_x"]], out[:, COL["ki_y"]] = ki
    x = 0.5 * (np.minimum(np.maximum(a, -1.0), 1.0) + 1.0) * _RATE[:d]
    out[:, :d] = _LO[:d] * np.where(_IS_LOG1P[:d], np.expm1(x), np.exp(x))
    return out


def gains_to_action_vector(g: GainSet, scheme: str) -> np.ndarray:
    """The action (float32, shape (d,)) that maps to ``g``; raises if a gain is out of range."""
    vals = gain_row(g)
    out = np.array([scale_action(*ACTION_SCALES[j], vals[j], f"gain {ACTION_NAMES[j]}")
                    for j in range(action_dim(scheme))])
    return np.clip(out, -1.0, 1.0).astype(np.float32)


def search_dim(scheme: str) -> int:
    """Coordinates of the tuners' search box: the environments' action, then (PD-type schemes)
    the integral gain."""
    return action_dim(scheme) + (0 if scheme in NORM_OPTIMAL else 1)


def search_to_params(z: np.ndarray, scheme: str, ki_feedback: float, fs_hz: float,
                     q_order: int) -> GainSet | NormOptimalWeights:
    """The parameters of a point ``z`` (shape ``(search_dim(scheme),)``, in [-1, 1]) of the
    search box: the action map, ``ki`` on ``KI_SCALE`` as a multiple of ``ki_feedback``, the Q
    order ``q_order`` (the law's, not searched) and the cutoff capped at ``fs_hz``
    (``cap_cutoffs``); for the norm-optimal schemes the weights of the action."""
    z = np.clip(np.asarray(z, dtype=float), -1.0, 1.0)
    if scheme in NORM_OPTIMAL:
        row = cap_cutoffs(actions_to_rows(z[None], scheme, q_order=q_order), scheme, fs_hz)[0]
        return row_to_params(row, scheme, q_order)
    ki = ki_feedback * float(scale_value(*KI_SCALE, z[-1]))
    row = cap_cutoffs(actions_to_array(z[None, :-1], (ki, ki)), scheme, fs_hz)[0]
    return array_to_gains(row, scheme, q_order)


def params_to_search(p: GainSet | NormOptimalWeights, scheme: str, ki_feedback: float
                     ) -> np.ndarray:
    """The search-box point of ``p`` (its mean ki of the two axes, as a multiple of
    ``ki_feedback``); raises if a gain is out of range (or, for norm-optimal weights, if their
    error weights are not the action's 1)."""
    if scheme in NORM_OPTIMAL:
        fixed = ("w_e",) if scheme == "noilc" else ("w_x", "w_y")
        if any(getattr(p, k) != 1.0 for k in fixed) or p.w_u != 0.0:
            raise ValueError(f"weights {p} are off the search box (error weights "
                             f"{', '.join(fixed)} 1, w_u 0)")
        return params_to_action(p, scheme).astype(float)
    r = float(np.mean(p.ki)) / ki_feedback if ki_feedback else 0.0
    _, _, hi = KI_SCALE
    if not 0.0 <= r <= hi * (1 + 1e-12):
        raise ValueError(f"ki = {np.mean(p.ki):g} is outside the search range [0, "
                         f"{hi * ki_feedback:g}]")
    return np.append(gains_to_action_vector(p, scheme).astype(float),
                     scale_action(*KI_SCALE, r, "ki / feedback ki"))
