"""The uncertainty class of a task: the truth plants its default gains and every tuner's robust
condition must tolerate.

A task file's ``[uncertainty]`` table sets it; without one, a task gets ``Uncertainty()``, the
class the named tasks were designed for [assumed]: a relative plant error of 0.2 at every
frequency (gain within -15 % ... +20 % and poles within +-10 % per axis, cross-axis coupling up
to 2 %), plus the multiplicative error of one unmodelled unit-DC-gain mode of damping 0.01 at or
above 1.5 kHz (the paper's model fits to about 100 Hz; a stage of this design has its first
resonance near 2 kHz). A user who has measured the stage can say so:

.. code-block:: toml

    [uncertainty]
    relative_error = 0.05      # |P_truth / P_nominal - 1| away from the mode, at every frequency
    mode_min_hz = 3000.0       # the lowest frequency the unmodelled mode may have [Hz]
    mode_damping = 0.02        # its damping
    gain_range = [0.95, 1.05]  # the class's edges that the design rule simulates: gain scale
    pole_range = [0.97, 1.03]  # and pole scale of both axes,
    coupling = 0.005           # with this cross-axis coupling

``W(f) = relative_error + |(x^2 - 2 j z x) / (1 - x^2 + 2 j z x)|``, ``x = min(f / mode_min_hz, 1)``,
``z = mode_damping``: the multiplicative error of the mode ``1 / (1 - x^2 + 2 j z x)`` below its
frequency, and its peak above it (the mode may sit anywhere there). The robust monotone
condition is ``max_f |Q| (|1 - L P| + W |L P|) < 1``; the edges are the corners and the middles
of the edges of the ``gain_range x pole_range`` box.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

#: the frequency grid of the robust condition [rad/sample] (``Uncertainty.grid`` adds the mode)
GRID_RAD = np.geomspace(1e-5, np.pi * 0.999, 1500)


@dataclass(frozen=True)
class Uncertainty:
    """The class of truth plants a task's defaults and tuners must hold on (the module
    docstring): ``relative_error`` (at every frequency), the unmodelled mode's lowest frequency
    ``mode_min_hz`` [Hz] and its ``mode_damping``, and the class's edges (``gain_range``,
    ``pole_range``: scales of both axes; ``coupling``: the edges' cross-axis coupling)."""

    relative_error: float = 0.2
    mode_min_hz: float = 1500.0
    mode_damping: float = 0.01
    gain_range: tuple[float, float] = (0.85, 1.2)
    pole_range: tuple[float, float] = (0.9, 1.1)
    coupling: float = 0.02

    def __post_init__(self) -> None:
        for k in ("relative_error", "mode_min_hz", "mode_damping", "coupling"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
                raise ValueError(f"uncertainty.{k} must be a finite number, got {v!r}")
            object.__setattr__(self, k, float(v))
        if self.relative_error < 0:
            raise ValueError(f"uncertainty.relative_error must be >= 0, got {self.relative_error!r}")
        if self.mode_min_hz <= 0:
            raise ValueError(f"uncertainty.mode_min_hz must be > 0, got {self.mode_min_hz!r}")
        if not 0 < self.mode_damping < 1:
            raise ValueError(f"uncertainty.mode_damping must lie in (0, 1), got {self.mode_damping!r}")
        if not 0 <= self.coupling < 0.5:
            raise ValueError(f"uncertainty.coupling must lie in [0, 0.5), got {self.coupling!r}")
        for k in ("gain_range", "pole_range"):
            v = getattr(self, k)
            ok = (isinstance(v, list | tuple) and len(v) == 2
                  and all(not isinstance(x, bool) and isinstance(x, int | float) and np.isfinite(x)
                          for x in v))
            if not ok or not 0 < v[0] <= 1.0 <= v[1]:
                raise ValueError(f"uncertainty.{k} must be [low, high] with 0 < low <= 1 <= high, "
                                 f"got {v!r}")
            object.__setattr__(self, k, (float(v[0]), float(v[1])))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Uncertainty:
        """The class of a task file's ``[uncertainty]`` table (missing keys: the defaults);
        ``ValueError`` naming an unknown key or a bad value."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown key(s) in [uncertainty]: {', '.join(unknown)} (known: "
                             f"{', '.join(sorted(names))})")
        return cls(**d)

    def weight(self, f_hz: np.ndarray) -> np.ndarray:
        """``W(f)`` at the frequencies ``f_hz`` [Hz] (the module docstring)."""
        x = np.minimum(np.asarray(f_hz, dtype=float) / self.mode_min_hz, 1.0)
        z = self.mode_damping
        return self.relative_error + np.abs((x**2 - 2j * z * x) / (1.0 - x**2 + 2j * z * x))

    def grid(self, fs_hz: float) -> np.ndarray:
        """The frequencies the robust condition is checked at [rad/sample]: ``GRID_RAD`` and
        ``mode_min_hz`` itself, where ``W`` reaches its peak and ``|Q L P|`` is largest beyond
        it (the condition's maximum there is a spike that a grid without that point misses)."""
        w_mode = 2 * np.pi * self.mode_min_hz / fs_hz
        return np.sort(np.append(GRID_RAD, w_mode)) if w_mode < np.pi else GRID_RAD

    def condition_grid(self, fs_hz: float, step: int) -> np.ndarray:
        """A subset of ``grid`` for optimisers that impose the robust condition: every
        ``step``-th point, and every point from 0.6 to 1.1 x ``mode_min_hz``, where ``W`` rises
        steeply to its peak (a subset that skips those misses the condition's maximum there)."""
        grid = self.grid(fs_hz)
        f = grid * fs_hz / (2 * np.pi)
        keep = (np.arange(len(grid)) % step == 0) | ((f >= 0.6 * self.mode_min_hz)
                                                    & (f <= 1.1 * self.mode_min_hz))
        keep[-1] = True
        return grid[keep]

    @property
    def edges(self) -> tuple[tuple[float, float], ...]:
        """The class's edges ``(gain scale, pole scale)`` of both axes: the corners and the
        middles of the edges of ``gain_range x pole_range`` (the nominal point left out)."""
        (g0, g1), (p0, p1) = self.gain_range, self.pole_range
        return tuple((g, p) for g in dict.fromkeys((g0, 1.0, g1)) for p in dict.fromkeys((p0, 1.0, p1))
                     if (g, p) != (1.0, 1.0))
