"""Axis models of the flexure stage: nominal identified models and the simulated truth plant.

Each axis obeys (paper Eqs. 2-4)::

    x'' + theta2 x' + theta1 x = theta0 u        (u in V, x in um)

The nominal model is what controllers and tuners see. The truth plant is what the simulator
runs: the nominal model plus optional mismatch and the effects the paper blames for contour error.
All discretisation is zero-order hold (``scipy.signal.cont2discrete``) at ``FS_HZ``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy import signal

#: Sample rate of the controller and the simulator [Hz] ([assumed]: the
#: identification rate of the paper).
FS_HZ: float = 20_000.0

AXES = ("x", "y")


@dataclass(frozen=True)
class AxisModel:
    """Second-order axis model ``theta0 / (s^2 + theta2 s + theta1)``, um per V.

    Parameters
    ----------
    theta0 : float
        Input gain [um / (V s^2)].
    theta1 : float
        Stiffness term [1 / s^2].
    theta2 : float
        Damping term [1 / s].
    """

    theta0: float
    theta1: float
    theta2: float

    def __post_init__(self) -> None:
        for name in ("theta0", "theta1", "theta2"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"AxisModel.{name} must be finite and > 0, got {v!r}")

    @property
    def dc_gain_um_per_v(self) -> float:
        """Static gain theta0 / theta1 [um / V]."""
        return self.theta0 / self.theta1

    def tf(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous transfer function ``(num, den)`` in descending powers of s."""
        return np.array([self.theta0]), np.array([1.0, self.theta2, self.theta1])


@dataclass(frozen=True)
class LinearAxisModel:
    """Any strictly proper, stable linear axis model, um per V, as a continuous state space
    ``x' = A x + B u``, ``y = C x`` (``from_tf`` for a transfer function ``num / den`` in
    descending powers of s, through ``scipy.signal.tf2ss``).

    Parameters
    ----------
    A : tuple of tuples, (n, n)
    B, C : tuple, (n,)
    """

    A: tuple[tuple[float, ...], ...]
    B: tuple[float, ...]
    C: tuple[float, ...]

    def __post_init__(self) -> None:
        A, B, C = self.matrices()
        n = A.shape[0]
        if A.shape != (n, n) or B.shape != (n,) or C.shape != (n,) or n < 1:
            raise ValueError(f"A must be n x n and B, C of length n, got {A.shape}, {B.shape}, "
                             f"{C.shape}")
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B)) and np.all(np.isfinite(C))):
            raise ValueError("the model's coefficients must be finite")
        if np.any(np.linalg.eigvals(A).real >= 0):
            raise ValueError("the model must be stable (every pole in the left half-plane)")

    @classmethod
    def from_tf(cls, num, den) -> LinearAxisModel:
        """The model of ``num / den`` (descending powers of s; strictly proper)."""
        num = np.trim_zeros(np.atleast_1d(np.asarray(num, dtype=float)), "f")
        den = np.atleast_1d(np.asarray(den, dtype=float))
        if len(den) < 2 or den[0] == 0 or len(num) == 0 or len(num) >= len(den):
            raise ValueError("num / den must be strictly proper (fewer numerator coefficients "
                             "than denominator ones), with den[0] != 0")
        A, B, C, _ = signal.tf2ss(num, den)
        return cls.from_matrices(A, B.ravel(), C.ravel())

    @classmethod
    def from_matrices(cls, A, B, C) -> LinearAxisModel:
        A = np.atleast_2d(np.asarray(A, dtype=float))
        return cls(tuple(tuple(float(v) for v in row) for row in A),
                   tuple(float(v) for v in np.ravel(B)), tuple(float(v) for v in np.ravel(C)))

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array(self.A, dtype=float), np.array(self.B, dtype=float), np.array(self.C, dtype=float)

    @property
    def dc_gain_um_per_v(self) -> float:
        A, B, C = self.matrices()
        return float(-C @ np.linalg.solve(A, B))

    def tf(self) -> tuple[np.ndarray, np.ndarray]:
        A, B, C = self.matrices()
        num, den = signal.ss2tf(A, B[:, None], C[None, :], np.zeros((1, 1)))
        return np.trim_zeros(num.ravel(), "f"), den


#: Y axis, paper Eq. (4).
NOMINAL_Y = AxisModel(theta0=1.937e6, theta1=1.296e7, theta2=1.254e4)
#: X axis: theta0, theta2 from paper Eq. (3); theta1 = 1.034e7 [assumed]: the
#: same DC gain as Y (0.1495 um/V) to the table's four digits, the stage being symmetric.
NOMINAL_X = AxisModel(theta0=1.546e6, theta1=1.034e7, theta2=9.463e3)

NOMINAL_PRESETS: dict[str, tuple[AxisModel, AxisModel]] = {"paper": (NOMINAL_X, NOMINAL_Y)}


@dataclass(frozen=True)
class TruthPlant:
    """The plant the simulator runs. Defaults give truth = nominal.

    Parameters
    ----------
    gain_scale_x, gain_scale_y : float
        Multiplies the DC gain of each axis (1 = nominal).
    pole_scale_x, pole_scale_y : float
        Multiplies both continuous poles of each axis (natural frequency scales by this
        factor, damping ratio kept) at constant DC gain (1 = nominal).
    coupling : float
        Static cross-axis coupling of the positions: ``x_meas = x + c y``, ``y_meas = y + c x``
        (0 = none; about 0.01 for stages of this design).
    flexible_mode_hz : float or None
        Natural frequency of a lightly damped flexible mode in series with each axis, unit DC
        gain ``w^2 / (s^2 + 2 zeta w s + w^2)``. None: no mode.
    flexible_mode_damping : float
        Damping ratio zeta of that mode (default 0.02).
    hysteresis : bool
        Bouc-Wen hysteresis on the actuator voltage: ``v = u - h``,
        ``dh = a du - b |du| h - g du |h|`` per sample.
    hysteresis_a, hysteresis_b_per_v, hysteresis_g_per_v : float
        Bouc-Wen parameters (defaults 0.03, 0.015 1/V, 0.010 1/V: a loop about 1.2 V wide,
        a few per cent of the voltage a 5 um circle takes: "mild").
    voltage_limit_v : float or None
        Symmetric actuator saturation ``|u| <= limit`` in V. None: no limit. The PI has no
        anti-windup.
    base : str or None
        The axis models the truth plant is built on: a name of ``NOMINAL_PRESETS`` (``"paper"``),
        or None (default) for the task's nominal model. A task whose nominal model was
        identified from the stage (``stage-ilc identify``) keeps the stage it was identified
        on by naming that stage's models here: what the model knows changes, the truth does
        not.
    """

    gain_scale_x: float = 1.0
    gain_scale_y: float = 1.0
    pole_scale_x: float = 1.0
    pole_scale_y: float = 1.0
    coupling: float = 0.0
    flexible_mode_hz: float | None = None
    flexible_mode_damping: float = 0.02
    hysteresis: bool = False
    hysteresis_a: float = 0.03
    hysteresis_b_per_v: float = 0.015
    hysteresis_g_per_v: float = 0.010
    voltage_limit_v: float | None = None
    base: str | None = None

    def __post_init__(self) -> None:
        if self.base is not None and self.base not in NOMINAL_PRESETS:
            raise ValueError(f"truth.base must be one of {sorted(NOMINAL_PRESETS)}, got "
                             f"{self.base!r}")
        for name in ("gain_scale_x", "gain_scale_y", "pole_scale_x", "pole_scale_y"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"truth.{name} must be finite and > 0, got {v!r}")
        if not np.isfinite(self.coupling) or abs(self.coupling) >= 0.5:
            raise ValueError(f"truth.coupling must be finite with |c| < 0.5, got {self.coupling!r}")
        if self.flexible_mode_hz is not None and not (
            np.isfinite(self.flexible_mode_hz) and 0 < self.flexible_mode_hz < FS_HZ / 2
        ):
            raise ValueError(
                f"truth.flexible_mode_hz must be in (0, {FS_HZ / 2:g}) Hz, "
                f"got {self.flexible_mode_hz!r}"
            )
        if not (np.isfinite(self.flexible_mode_damping) and self.flexible_mode_damping > 0):
            raise ValueError(
                f"truth.flexible_mode_damping must be > 0, got {self.flexible_mode_damping!r}"
            )
        for name in ("hysteresis_a", "hysteresis_b_per_v", "hysteresis_g_per_v"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"truth.{name} must be finite and >= 0, got {v!r}")
        if self.voltage_limit_v is not None and not (
            np.isfinite(self.voltage_limit_v) and self.voltage_limit_v > 0
        ):
            raise ValueError(f"truth.voltage_limit_v must be > 0, got {self.voltage_limit_v!r}")

    @property
    def is_linear(self) -> bool:
        """True when the truth plant is LTI (no hysteresis, no saturation)."""
        return not self.hysteresis and self.voltage_limit_v is None

    def replace(self, **changes) -> TruthPlant:
        return replace(self, **changes)


#: Named truth plants. ``nominal``: truth = nominal model. ``paper-stage``: stands for the real
#: stage of the paper: the nominal model plus 1 % cross-coupling, a mild Bouc-Wen hysteresis
#: and a flexible mode at 2 kHz (damping 0.02) [assumed values].
TRUTH_PRESETS: dict[str, TruthPlant] = {
    "nominal": TruthPlant(),
    "paper-stage": TruthPlant(coupling=0.01, flexible_mode_hz=2000.0, hysteresis=True),
}


@dataclass(frozen=True)
class DiscreteAxis:
    """ZOH state-space model of one axis, ``x+ = A x + B u``, ``y = C x``."""

    A: np.ndarray
    B: np.ndarray = field(repr=False)
    C: np.ndarray = field(repr=False)

    @property
    def order(self) -> int:
        return self.A.shape[0]

    def tf(self) -> tuple[np.ndarray, np.ndarray]:
        """Discrete transfer function ``(num, den)`` in powers of z^-1 (num[0] == 0)."""
        num, den = signal.ss2tf(self.A, self.B[:, None], self.C[None, :], np.zeros((1, 1)))
        num = np.atleast_1d(num.ravel())
        # ss2tf gives powers of z; same length as den turns them into powers of z^-1.
        num = np.concatenate([np.zeros(len(den) - len(num)), num])
        num[0] = 0.0  # strictly proper: D = 0
        return num, den


def axis_state_space(
    model: AxisModel | LinearAxisModel,
    gain_scale: float = 1.0,
    pole_scale: float = 1.0,
    flexible_mode_hz: float | None = None,
    flexible_mode_damping: float = 0.02,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous state space (A, B, C) of one axis, optionally with a flexible mode.

    ``pole_scale`` p gives ``G(s / p)`` (every pole and zero times p, the DC gain kept) and
    ``gain_scale`` multiplies the DC gain. States are ``[position, velocity]`` of the paper's
    second-order model (``AxisModel``; the states of ``LinearAxisModel`` are its own), followed
    by the mode's ``[v, v']`` when a mode is present (the mode filters the input voltage).
    """
    if isinstance(model, AxisModel):  # theta0 p^2 g / (s^2 + theta2 p s + theta1 p^2)
        t1 = model.theta1 * pole_scale**2
        t2 = model.theta2 * pole_scale
        t0 = model.theta0 * pole_scale**2 * gain_scale
        A = np.array([[0.0, 1.0], [-t1, -t2]])
        B = np.array([0.0, t0])
        C = np.array([1.0, 0.0])
    else:  # G(s / p) = C (s / p - A)^-1 B = C (s - p A)^-1 (p B)
        A, B, C = model.matrices()
        A = A * pole_scale
        B = B * (pole_scale * gain_scale)
    if flexible_mode_hz is None:
        return A, B, C
    n = A.shape[0]
    w = 2 * np.pi * flexible_mode_hz
    Am = np.array([[0.0, 1.0], [-(w**2), -2 * flexible_mode_damping * w]])
    Bm = np.array([0.0, w**2])
    Cm = np.array([1.0, 0.0])
    As = np.zeros((n + 2, n + 2))
    As[:2, :2] = Am
    As[2:, 2:] = A
    As[2:, :2] = np.outer(B, Cm)
    Bs = np.concatenate([Bm, np.zeros(n)])
    Cs = np.concatenate([np.zeros(2), C])
    return As, Bs, Cs


def c2d(A: np.ndarray, B: np.ndarray, C: np.ndarray, fs_hz: float = FS_HZ) -> DiscreteAxis:
    """Zero-order-hold discretisation at ``fs_hz`` (``scipy.signal.cont2discrete``)."""
    Ad, Bd, Cd, _, _ = signal.cont2discrete(
        (A, B[:, None], C[None, :], np.zeros((1, 1))), 1.0 / fs_hz, method="zoh"
    )
    return DiscreteAxis(A=np.ascontiguousarray(Ad), B=Bd.ravel().copy(), C=Cd.ravel().copy())


def discretise_nominal(
    models: tuple[AxisModel | LinearAxisModel, AxisModel | LinearAxisModel] = (NOMINAL_X, NOMINAL_Y),
    fs_hz: float = FS_HZ
) -> tuple[DiscreteAxis, DiscreteAxis]:
    """ZOH models of the nominal X and Y axes."""
    return tuple(c2d(*axis_state_space(m), fs_hz=fs_hz) for m in models)  # type: ignore[return-value]


def discretise_truth(
    truth: TruthPlant,
    models: tuple[AxisModel | LinearAxisModel, AxisModel | LinearAxisModel] = (NOMINAL_X, NOMINAL_Y),
    fs_hz: float = FS_HZ,
) -> tuple[DiscreteAxis, DiscreteAxis]:
    """ZOH models of the truth plant's linear dynamics (mismatch and flexible mode) on
    ``models`` (the task's nominal model), or on ``truth.base``'s models where it names them."""
    if truth.base is not None:
        models = NOMINAL_PRESETS[truth.base]
    out = []
    for m, g, p in zip(
        models,
        (truth.gain_scale_x, truth.gain_scale_y),
        (truth.pole_scale_x, truth.pole_scale_y),
        strict=True,
    ):
        out.append(
            c2d(
                *axis_state_space(m, g, p, truth.flexible_mode_hz, truth.flexible_mode_damping),
                fs_hz=fs_hz,
            )
        )
    return tuple(out)  # type: ignore[return-value]


def coupling_matrix(truth: TruthPlant) -> np.ndarray:
    """The 2 x 2 static output coupling ``[[1, c], [c, 1]]``."""
    c = truth.coupling
    return np.array([[1.0, c], [c, 1.0]])


def padded(axis: DiscreteAxis, order: int) -> DiscreteAxis:
    """``axis`` with ``order - axis.order`` states added that start at 0, are driven by nothing
    and seen by nothing (``A`` block-diagonal with zeros, ``B`` and ``C`` zero there): the same
    input-output map at the order of the other axis, so two axes of different orders share one
    stacked state space."""
    k = order - axis.order
    if k < 0:
        raise ValueError(f"cannot pad an axis of order {axis.order} to {order}")
    if k == 0:
        return axis
    A = np.zeros((order, order))
    A[: axis.order, : axis.order] = axis.A
    return DiscreteAxis(A, np.concatenate([axis.B, np.zeros(k)]), np.concatenate([axis.C, np.zeros(k)]))


def equilibrium_state(axis: DiscreteAxis, voltage_v: float) -> np.ndarray:
    """Discrete state at rest under a constant input ``voltage_v``: ``x = (I - A)^-1 B u``."""
    return np.linalg.solve(np.eye(axis.order) - axis.A, axis.B * voltage_v)
