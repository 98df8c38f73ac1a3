"""PI feedback per axis and the closed-loop maps it makes with a discrete plant.

The PI controller, in every discretisation this module offers, has the form::

    C(z) = (c0 + c1 z^-1) / (1 - z^-1)

- ``"backward"`` (default): ``kp + ki Ts / (1 - z^-1)``
- ``"forward"``: ``kp + ki Ts z^-1 / (1 - z^-1)``
- ``"tustin"``: ``kp + ki Ts / 2 (1 + z^-1) / (1 - z^-1)``

Polynomials are arrays of coefficients in ascending powers of z^-1 (the ``b``, ``a`` convention of
``scipy.signal.lfilter``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

from .plant import FS_HZ, DiscreteAxis

PI_FORMS = ("backward", "forward", "tustin")


@dataclass(frozen=True)
class PIController:
    """PI feedback ``u = C(z) e`` per axis, e in um, u in V.

    Parameters
    ----------
    kp : float
        Proportional gain [V/um] (default 1.0, the paper's stage).
    ki : float
        Integral gain [V/(um s)] (default 6000, the paper's stage).
    form : str
        Discretisation of the integrator: ``"backward"`` (default), ``"forward"`` or
        ``"tustin"``.
    fs_hz : float
        Sample rate of the controller, the simulation and the learning [Hz] (default 20000, the
        paper's identification rate).
    """

    kp: float = 1.0
    ki: float = 6000.0
    form: str = "backward"
    fs_hz: float = FS_HZ

    def __post_init__(self) -> None:
        if not np.isfinite(self.kp) or self.kp < 0:
            raise ValueError(f"feedback.kp must be finite and >= 0, got {self.kp!r}")
        if not np.isfinite(self.ki) or self.ki < 0:
            raise ValueError(f"feedback.ki must be finite and >= 0, got {self.ki!r}")
        if self.form not in PI_FORMS:
            raise ValueError(f"feedback.form must be one of {PI_FORMS}, got {self.form!r}")
        f = self.fs_hz
        if isinstance(f, bool) or not isinstance(f, int | float) or not np.isfinite(f) or f <= 0:
            raise ValueError(f"feedback.fs_hz must be a finite number > 0, got {f!r}")

    @property
    def ts_s(self) -> float:
        """The sample time ``1 / fs_hz`` [s]."""
        return 1.0 / self.fs_hz

    def coefficients(self, fs_hz: float | None = None) -> tuple[float, float]:
        """``(c0, c1)`` of ``u(k) = u(k-1) + c0 e(k) + c1 e(k-1)`` (at ``fs_hz``, default the
        controller's)."""
        ts = 1.0 / (self.fs_hz if fs_hz is None else fs_hz)
        if self.form == "backward":
            return self.kp + self.ki * ts, -self.kp
        if self.form == "forward":
            return self.kp, self.ki * ts - self.kp
        return self.kp + self.ki * ts / 2, self.ki * ts / 2 - self.kp

    def tf(self, fs_hz: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` of C in powers of z^-1."""
        c0, c1 = self.coefficients(fs_hz)
        return np.array([c0, c1]), np.array([1.0, -1.0])


def _padd(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    n = max(len(p), len(q))
    return np.pad(p, (0, n - len(p))) + np.pad(q, (0, n - len(q)))


def closed_loop(axis: DiscreteAxis, pi: PIController, fs_hz: float | None = None) -> dict:
    """Closed-loop maps of one axis with PI feedback (at ``fs_hz``, default the controller's).

    Returns
    -------
    dict
        ``"process"``: ``(b, a)`` of the process sensitivity G / (1 + C G) (feedforward voltage
        to position, relative degree 1); ``"complementary"``: ``(b, a)`` of C G / (1 + C G)
        (reference to position; measurement noise enters with a minus sign).
    """
    bg, ag = axis.tf()
    bc, ac = pi.tf(fs_hz)
    den = _padd(np.convolve(ag, ac), np.convolve(bg, bc))
    ps = (np.convolve(bg, ac), den)
    t = (np.convolve(bg, bc), den)
    return {"process": _normalise(*ps), "complementary": _normalise(*t)}


def _normalise(b: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return b / a[0], a / a[0]


def markov_parameters(b: np.ndarray, a: np.ndarray, n: int) -> np.ndarray:
    """The first ``n`` samples of the impulse response of ``b / a`` (h[0], ..., h[n-1])."""
    imp = np.zeros(n)
    imp[0] = 1.0
    return signal.lfilter(b, a, imp)


def is_stable(a: np.ndarray) -> bool:
    """True when every root of the denominator (in z) lies inside the unit circle."""
    return bool(np.all(np.abs(np.roots(a)) < 1.0))


def loop_pole_radius(axis: DiscreteAxis, pi: PIController) -> float:
    """The largest ``|z|`` of the closed-loop poles of ``axis`` under ``pi`` (the roots of the
    process sensitivity's denominator, ``closed_loop``): the loop is stable where it is below 1."""
    return float(np.max(np.abs(np.roots(closed_loop(axis, pi)["process"][1]))))
