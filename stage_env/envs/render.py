"""``rgb_array`` frames of the environments, drawn with matplotlib's Agg backend (no display)."""

from __future__ import annotations

import numpy as np

from ..contour import contour_error


def render_frame(env, run: int = 0, width_px: int = 800, height_px: int = 360) -> np.ndarray:
    """An RGB image ``(height_px, width_px, 3)`` uint8 of run ``run`` of ``env.engine``.

    Left: reference contour (dashed) and the actual contour of the last trial over the
    measurement window, with the contour error magnified (the factor is in the title). Right:
    true contour RMS of the agent and of the ILC baseline against iteration in this run, with the
    noise floor.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    eng = env.engine
    sim = eng.sim
    m = sim.measure
    dpi = 100
    fig = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax0, ax1 = fig.subplots(1, 2)
    ref = sim.reference[:, m]
    pos = eng.last_position[run]  # over the measurement window m
    ce = contour_error(sim.path, pos)
    span = float(max(np.ptp(ref[0]), np.ptp(ref[1]), 1e-9))
    worst = float(np.max(np.abs(ce.eps))) if np.all(np.isfinite(ce.eps)) else 0.0
    scale = 0.1 * span / worst if worst > 0 else 1.0
    shown = ce.nearest - scale * ce.eps * ce.direction
    ax0.plot(ref[0], ref[1], "k--", lw=1, label="reference")
    ax0.plot(shown[0], shown[1], color="tab:green", lw=1.2, label="actual")
    ax0.set_aspect("equal", adjustable="datalim")
    ax0.set_title(f"contour, error x{scale:.3g}", fontsize=9)
    ax0.set_xlabel("x (um)", fontsize=8)
    ax0.set_ylabel("y (um)", fontsize=8)
    ax0.legend(fontsize=7, loc="upper right")
    hist = eng.history(run)
    if len(hist):
        it = np.arange(len(hist))
        ax1.semilogy(it, 1e3 * np.maximum(hist[:, 0], 1e-9), "o-", ms=3, color="tab:green",
                     label="agent")
        ax1.semilogy(it, 1e3 * np.maximum(hist[:, 1], 1e-9), "s-", ms=3, color="tab:blue",
                     label="ILC baseline")
    ax1.axhline(1e3 * eng.noise_floor_um, color="k", ls=":", lw=1, label="noise floor")
    ax1.set_xlabel("iteration", fontsize=8)
    ax1.set_ylabel("true contour RMS (nm)", fontsize=8)
    ax1.set_title(f"{eng.task.name}, {eng.scheme}", fontsize=9)
    ax1.legend(fontsize=7)
    for a in (ax0, ax1):
        a.tick_params(labelsize=7)
    fig.tight_layout()
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return img
