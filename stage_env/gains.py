"""The learning gain set: a small validated value type, JSON in and out.

JSON layout (keys exactly these; ``kp``, ``kd`` and ``ki`` are ``[x, y]`` lists; ``ki`` may be
left out, for ``[0, 0]``, the paper's PD law)::

    {"kp": [8.0, 8.0], "kd": [4.0, 4.0], "ki": [0.0, 0.0], "kp_eps": 4.0, "kd_eps": 2.0,
     "alpha": 1.0, "delta_um": 0.01, "q_cutoff_hz": 1500.0, "q_order": 2}

An optional ``"tuning"`` object (how the gains were obtained) is carried along unread, and an
optional ``"decay_iteration"`` (default 0) makes the law's step fall off with the iterations
(``learning_gain``); both gain sets and norm-optimal weights take it.

The iteration-varying law
-------------------------
With ``decay_iteration = k0 > 0`` the learned input of trial i is

    u_i = u_{i-1} + g_i (F(u_{i-1}, e_{i-1}) - u_{i-1}),   g_i = min(1, k0 / i),

where ``F`` is the constant law's update (``Q(u + L e)`` of the PD-type laws, ``Q(u + du)`` of
the norm-optimal ones) and i = 1, 2, ... counts the learning iterations: the full step while
the repeating error is learned, then a step ~ 1/i (stochastic-approximation ILC), which averages
the gauges' noise that each trial's update feeds back instead of passing it on. The fixed
point is the constant law's (``u = F(u, e)``): unlike a learning gain scaled down inside Q,
the relaxation does not let Q forget what was learned. Convergence: the trial-to-trial map is
``M_i = (1 - g_i) I + g_i M`` with ``M`` the constant law's, so ``||M_i|| <= 1 - g_i (1 -
||M||)`` in any norm: the constant law's certificate (``norm2 < 1``, or the robust monotone
condition in the long-trial norm) makes every ``M_i`` a contraction in the same norm, which is
what an iteration-varying law needs (``rho(M_i) < 1`` for each i alone would not be enough);
``lifted.analyze`` reports the constant law's numbers.
"""

from __future__ import annotations

import json
import math
from copy import deepcopy
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .plant import FS_HZ

_SCALARS = ("kp_eps", "kd_eps", "alpha", "delta_um", "q_cutoff_hz")
KEYS = ("kp", "kd", *_SCALARS, "q_order")
#: keys that a gain set's JSON may leave out, with the value they then take
OPTIONAL = {"ki": [0.0, 0.0], "decay_iteration": 0}


def _check_decay(what: str, k: Any) -> int:
    """``decay_iteration`` as an int; ``ValueError`` unless a whole number >= 0."""
    if isinstance(k, bool) or not isinstance(k, int | float) or k != int(k) or k < 0:
        raise ValueError(f"{what} decay_iteration must be a whole number >= 0, got {k!r}")
    return int(k)


def learning_gain(decay_iteration, iteration):
    """The step ``g_i`` the law takes at learning iteration ``iteration`` (i = 1, 2, ...: the
    update that forms trial i from trial i - 1; the module docstring): 1 while ``i <=
    decay_iteration``, ``decay_iteration / i`` after it; 1 at every iteration for a
    ``decay_iteration`` of 0 (the constant law). Numbers, or arrays of one shape (a float, or
    an array of the steps)."""
    k0 = np.asarray(decay_iteration, dtype=float)
    i = np.asarray(iteration, dtype=float)
    g = np.where((k0 > 0) & (i > k0), k0 / np.maximum(i, 1.0), 1.0)
    return float(g) if g.ndim == 0 else g


def relax(u: np.ndarray, u_next: np.ndarray, g: float) -> np.ndarray:
    """The iteration-varying law's input ``u + g (u_next - u)`` from the last input ``u`` and
    the constant law's next input ``u_next`` (the module docstring; ``g`` = 1: ``u_next``)."""
    return u_next if g == 1.0 else u + g * (u_next - u)


def _check_order(what: str, q: Any) -> int:
    """The Q filter's order ``q`` as an int; ``ValueError`` unless a whole number in 1 ... 8."""
    if isinstance(q, bool) or not isinstance(q, int | float) or q != int(q) or not 1 <= q <= 8:
        raise ValueError(f"{what} q_order must be a whole number in 1 ... 8, got {q!r}")
    return int(q)


def _check(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"gain {name} must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"gain {name} must be finite, got {v!r}")
    if v < 0:
        raise ValueError(f"gain {name} must be >= 0, got {v!r}")
    return v


@dataclass(frozen=True)
class GainSet:
    """Learning gains of the ILC / CCILC update (paper Eqs. 7, 8, 10).

    Parameters
    ----------
    kp, kd : tuple of float (x, y)
        PD learning function ``L_e`` per axis, ``(L e)(k) = kp e(k+1) + kd (e(k+1) - e(k))``
        [V/um].
    ki : tuple of float (x, y)
        Integral term of ``L_e`` [V/(um s)], an extension of the paper's law (default 0, the
        paper's PD law exactly): ``ki Ts sum_{j=1}^{k+1} e(j)`` is added to ``(L e)(k)``. With
        integral PI feedback the process sensitivity P vanishes at DC with a phase of +90
        degrees, so for every PD law ``|1 - L P| > 1`` at low frequencies and learning there only
        moves the error toward the trial's end; ``L P -> ki / ki_feedback`` at DC with the
        integral term, so learning contracts there too (README, "Default gains").
    kp_eps, kd_eps : float
        PD learning function ``L_eps`` of the contour error [V/um].
    alpha : float
        Nonlinear gain height, ``Phi = alpha (1 - delta/|eps|)`` for ``|eps| > delta``.
    delta_um : float
        Threshold of the nonlinear gain [um].
    q_cutoff_hz : float
        Cutoff of the zero-phase Butterworth Q filter, ``0 < f < fs/2``.
    q_order : int
        Order of the Butterworth filter (1 ... 8), applied forward and backward.
    decay_iteration : int
        The iteration after which the law's step falls off as ``decay_iteration / i``
        (``learning_gain``; the module docstring); 0 (default): the constant law, the paper's.
    """

    kp: tuple[float, float] = (8.0, 8.0)
    kd: tuple[float, float] = (4.0, 4.0)
    ki: tuple[float, float] = (0.0, 0.0)
    kp_eps: float = 4.0
    kd_eps: float = 2.0
    alpha: float = 1.0
    delta_um: float = 0.01
    q_cutoff_hz: float = 1500.0
    q_order: int = 2
    decay_iteration: int = 0
    tuning: dict | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "decay_iteration", _check_decay("gain", self.decay_iteration))
        for name in ("kp", "kd", "ki"):
            v = getattr(self, name)
            if isinstance(v, int | float) and not isinstance(v, bool):
                v = (v, v)
            if not isinstance(v, list | tuple) or len(v) != 2:
                raise ValueError(f"gain {name} must be a list [x, y], got {v!r}")
            object.__setattr__(self, name, (_check(f"{name}[0]", v[0]), _check(f"{name}[1]", v[1])))
        for name in _SCALARS:
            object.__setattr__(self, name, _check(name, getattr(self, name)))
        if not 0 < self.q_cutoff_hz < FS_HZ / 2:
            raise ValueError(
                f"gain q_cutoff_hz must lie in (0, {FS_HZ / 2:g}) Hz (below Nyquist), "
                f"got {self.q_cutoff_hz!r}"
            )
        object.__setattr__(self, "q_order", _check_order("gain", self.q_order))

    def replace(self, **changes: Any) -> GainSet:
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"kp": list(self.kp), "kd": list(self.kd), "ki": list(self.ki)}
        for name in (*_SCALARS, "q_order"):
            d[name] = getattr(self, name)
        if self.decay_iteration:  # left out at 0: the constant law's sets read as before
            d["decay_iteration"] = self.decay_iteration
        if self.tuning is not None:
            d["tuning"] = deepcopy(self.tuning)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GainSet:
        if not isinstance(d, dict):
            raise ValueError(f"a gain set must be a JSON object, got {type(d).__name__}")
        unknown = sorted(set(d) - set(KEYS) - set(OPTIONAL) - {"tuning"})
        if unknown:
            raise ValueError(f"unknown gain key(s) {unknown}; expected {list(KEYS)}")
        missing = [k for k in KEYS if k not in d]
        if missing:
            raise ValueError(f"gain set is missing key(s) {missing}")
        return cls(**{k: d[k] for k in KEYS}, **{k: d.get(k, v) for k, v in OPTIONAL.items()},
                   tuning=d.get("tuning"))

    def to_json(self, path: str | Path | None = None) -> str:
        return _write_json(self.to_dict(), path)

    @classmethod
    def from_json(cls, path_or_text: str | Path) -> GainSet:
        """Read a gain set from a JSON file path (or a JSON string starting with ``{``)."""
        return cls.from_dict(_read_json(path_or_text))


def _write_json(d: dict[str, Any], path: str | Path | None) -> str:
    text = json.dumps(d, indent=2) + "\n"
    if path is not None:
        from .atomic import atomic_write

        atomic_write(path, text)
    return text


def _read_json(path_or_text: str | Path) -> Any:
    """The JSON object of a file path (or of a JSON string starting with ``{``)."""
    s = str(path_or_text)
    if s.lstrip().startswith("{"):
        text = s
    else:
        p = Path(s)
        if not p.is_file():
            raise ValueError(f"gains file {s!r} does not exist")
        text = p.read_text()
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"gains file {s!r} is not valid JSON ({exc.msg})") from None


#: The norm-optimal weights' names, in the learning engine's row order.
WEIGHT_KEYS = ("w_e", "w_du", "w_u", "w_c", "w_x", "w_y", "q_cutoff_hz", "q_order")


@dataclass(frozen=True)
class NormOptimalWeights:
    """Scalar weights of the norm-optimal costs (``stage_env.noilc``'s module docstring), and
    the zero-phase Q filter the updated input passes through.

    ``w_e`` (``noilc``'s error weight), ``w_c``, ``w_x``, ``w_y`` (``ccnoilc``'s), ``w_du``
    (input change) and ``w_u`` (input size) [1/um^2, 1/V^2]; all finite and >= 0, with
    ``w_du + w_u > 0``. ``q_cutoff_hz``: the Q filter's cutoff (0: no Q, the textbook law,
    which is not robust to an unmodelled mode; ``stage_env.noilc``), ``q_order`` its order.
    ``decay_iteration``: as a gain set's (the module docstring; 0, default: the constant law).
    """

    w_e: float = 1.0
    w_du: float = 0.1
    w_u: float = 0.0
    w_c: float = 1.0
    w_x: float = 0.1
    w_y: float = 0.1
    q_cutoff_hz: float = 0.0
    q_order: int = 2
    decay_iteration: int = 0
    tuning: dict | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "decay_iteration", _check_decay("weight", self.decay_iteration))
        for name in WEIGHT_KEYS[:7]:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v < 0:
                raise ValueError(f"weight {name} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, name, float(v))
        object.__setattr__(self, "q_order", _check_order("weight", self.q_order))
        if self.w_du + self.w_u <= 0:
            raise ValueError("w_du + w_u must be > 0 (the normal equations are singular otherwise)")
        if self.w_e + self.w_c + self.w_x + self.w_y <= 0:
            raise ValueError("every error weight is 0: the law learns nothing")

    def replace(self, **changes: Any) -> NormOptimalWeights:
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {k: getattr(self, k) for k in WEIGHT_KEYS}
        if self.decay_iteration:
            d["decay_iteration"] = self.decay_iteration
        if self.tuning is not None:
            d["tuning"] = deepcopy(self.tuning)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NormOptimalWeights:
        if not isinstance(d, dict):
            raise ValueError(f"norm-optimal weights must be a JSON object, got {type(d).__name__}")
        unknown = sorted(set(d) - set(WEIGHT_KEYS) - {"tuning", "decay_iteration"})
        if unknown:
            raise ValueError(f"unknown weight key(s) {unknown}; expected some of {list(WEIGHT_KEYS)}")
        return cls(**{k: d[k] for k in WEIGHT_KEYS if k in d},
                   decay_iteration=d.get("decay_iteration", 0), tuning=d.get("tuning"))

    def to_json(self, path: str | Path | None = None) -> str:
        return _write_json(self.to_dict(), path)

    @classmethod
    def from_json(cls, path_or_text: str | Path) -> NormOptimalWeights:
        """Read weights from a JSON file path (or a JSON string starting with ``{``)."""
        return cls.from_dict(_read_json(path_or_text))

    def row(self) -> np.ndarray:
        """The weights as the learning engine's row (``WEIGHT_KEYS`` order)."""
        return np.array([getattr(self, k) for k in WEIGHT_KEYS])

