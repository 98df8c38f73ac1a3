"""``cvxpy``: learning gains from a convex program over the PD gains, Q cutoff, alpha and delta
searched in an outer loop scored by simulation on the nominal model.

What is convex
--------------
For a fixed Q filter and a fixed nonlinear-gain level N = (1 + s) I, the per-frequency
error-contraction factor of each axis,

    T_{a,s}(w) = Q(w) (1 - (L_e,a(w) + s L_eps(w)) P_a(w)),
    L(w) = kp e^{jw} + kd (e^{jw} - 1)        (the PD law with one-sample lead),

is *affine* in the PD gains ``x = (kp_x, kp_y, kd_x, kd_y, kp_eps, kd_eps)``. Hence

- the objective, ``sum_a sum_h |E0_a(w_h)|^2 |T_{a,s}(w_h)|^2`` over the harmonics w_h of the
  trajectory (weighted by the PI-only error spectrum E0 of the nominal model) and over the
  contour levels s (0: along the path, 1 and 1 + alpha: across it, where CCILC and the nonlinear
  gain act), is a convex quadratic: the error left after one learning iteration;
- the robust monotonic-convergence condition
  ``|Q(w)| (|1 - L P_a(w)| + r(f) |L P_a(w)|) <= 1``, which holds for every multiplicative plant
  error of relative size up to ``r(f)``, is a set of second-order-cone constraints on a frequency
  grid. The uncertainty weight is ``r(f) = r0 + |P_mode(f) / P(f) - 1|`` with ``r0 = 0.2`` (a
  15 % gain mismatch and 1 % coupling, with room) and the multiplicative error of the worst
  lightly damped mode (damping 0.02, resonant peak about 25) at or above ``mode_hz = 2000`` Hz
  (the model fits only up to about 100 Hz; a stage of this design has its first resonance near
  2 kHz). This is the tuner's margin: it is what keeps gains tuned on the nominal model from
  diverging on a truth plant with 15 % gain mismatch, a 2 kHz mode and 1 % coupling. It is
  imposed from 300 Hz (or the trajectory's fundamental, if higher) to Nyquist: below that no PD
  law can meet it with integral PI feedback (P(DC) = 0 puts the phase of L P near +90 degrees at
  low frequency, so |1 - L P| > 1 there for any gains), and the finite-trial lifted certificate
  (below) is what covers those frequencies. Zero gains satisfy every constraint (|Q| <= 1), so
  the program is always feasible, and so is any scaled-down solution.

The program (Clarabel, else SCS) is solved for every outer candidate (Q cutoff x alpha x the
ratio of the CCILC gains to L_e, an equality constraint, or L_e = 0 for contour-only learning);
each solution, scaled by each of ``SCALES`` (delta: the task's), is scored by a learning run of
``EVAL_ITERATIONS`` iterations on the nominal model (charged to the budget), the families
(ratio x scale) in turn so that a small budget scores each, and the best certified one is
returned.

What the certificate means
--------------------------
The frequency conditions are an infinite-trial approximation. The returned gains are certified
afterwards by the exact lifted analysis of the finite trial on the nominal model (``rho < 1`` and
``rho_upper_gain < 1``, with ``norm2`` and ``norm2_robust`` reported): see ``tuning.base``.
"""

from __future__ import annotations

import warnings
from itertools import product

import numpy as np
from scipy import signal

from stage_env.feedback import closed_loop
from stage_env.gains import GainSet
from stage_env.simulate import Simulator

from .base import Budget, BudgetExhausted, Objective, Tuner, best_certified
from .random_search import TUNING_SEED_BASE

#: upper bounds of the PD gains (the environments' action ranges) [V/um]
GAIN_MAX = (20.0, 20.0, 20.0, 20.0, 50.0, 50.0)
Q_CUTOFFS_HZ = (800.0, 1200.0, 1800.0, 2500.0)
ALPHAS = (0.5, 1.0)
#: ratio of the CCILC gains to the mean L_e gains, fixed per outer candidate: the per-axis
#: frequency model sees only the sum L_e + L_eps across the path, not how to split it, while the
#: split matters on paths with corners (CCILC acts on the contour error directly). ``inf``:
#: contour-only learning (L_e = 0, all learning through the contour error), the family the RL
#: tuner's policy settles in after its first iterations (benchmarks/README.md#rl-tuner)
CC_RATIOS = (0.0, 1.0, 5.0, float("inf"))
#: scalings of each convex solution tried by simulation: a scaled-down solution stays feasible
#: (the constraint set is convex and contains zero gains), and less gain often learns better
#: over a fixed number of iterations than the one-iteration optimum
SCALES = (1.0, 0.3, 0.1)
ROBUST_FRACTION = 0.2
#: the robust condition is imposed from this frequency (or the trajectory's fundamental, if
#: higher) to Nyquist [Hz]
HARD_FROM_HZ = 300.0
GRID_POINTS = 600


def _harmonic_weights(sim: Simulator) -> tuple[np.ndarray, np.ndarray]:
    """Harmonic frequencies [rad/sample] and |E0|^2 per axis of the noise-free PI-only trial on
    the nominal model (the repeating error learning has to remove)."""
    rec = sim.trial(np.zeros((1, 2, sim.n)))
    m = sim.measure
    e = sim.reference[:, m] - rec.position[0][:, m]
    n = e.shape[-1]
    spec = np.fft.rfft(e, axis=-1) / n
    w = 2 * np.pi * np.arange(spec.shape[-1]) / n
    keep = (w > 0) & (w < np.pi)
    return w[keep], np.abs(spec[:, keep]) ** 2


class CvxpyTuner(Tuner):
    """Convex PD gains (SOCP per outer candidate) + an outer search over Q cutoff, alpha, delta.

    Parameters
    ----------
    robust_fraction : float
        r0, the relative plant error tolerated at every frequency (default 0.2).
    mode_hz, mode_peak : float
        The lowest flexible mode frequency and resonant peak the margin covers (2000 Hz, 25).
    """

    name = "cvxpy"
    default_budget = 2500

    def __init__(self, robust_fraction: float = ROBUST_FRACTION, mode_hz: float = 2000.0,
                 mode_peak: float = 25.0) -> None:
        self.robust_fraction = robust_fraction
        self.mode_hz = mode_hz
        self.mode_peak = mode_peak

    def uncertainty(self, f_hz: np.ndarray) -> np.ndarray:
        """The relative plant error r(f) the convergence condition tolerates: ``r0`` plus the
        multiplicative error ``|P_mode / P - 1|`` of the worst unit-DC-gain mode of damping
        ``1 / (2 mode_peak)`` at or above ``mode_hz`` (the mode at ``mode_hz`` below it, a mode
        right at f, so the full peak, from it on)."""
        x = np.minimum(np.asarray(f_hz, dtype=float) / self.mode_hz, 1.0)
        zeta = 1.0 / (2.0 * self.mode_peak)
        mode_err = np.abs((x**2 - 2j * zeta * x) / (1.0 - x**2 + 2j * zeta * x))
        return self.robust_fraction + mode_err

    def _solve(self, sim: Simulator, scheme: str, cutoff_hz: float, alpha: float,
               order: int, w_h: np.ndarray, e0: np.ndarray, cc_ratio: float = 0.0
               ) -> tuple[np.ndarray, float, str]:
        import cvxpy as cp

        cc = scheme != "ilc"
        levels = [0.0] if not cc else ([0.0, 1.0] if scheme == "ilc+ccilc" else [0.0, 1.0, 1.0 + alpha])
        fs = sim.path.fs_hz
        w_min = 2 * np.pi * max(HARD_FROM_HZ, 1.0 / (sim.n_period / fs)) / fs
        grid = np.geomspace(w_min, np.pi * 0.999, GRID_POINTS)
        b, a = signal.butter(order, cutoff_hz, fs=fs)
        x = cp.Variable(6, nonneg=True)
        obj_terms = []
        cons = [x <= np.array(GAIN_MAX)]
        if not cc:
            cons.append(x[4:] == 0)
        elif np.isinf(cc_ratio):
            cons.append(x[:4] == 0)
        else:
            cons += [x[4] == cc_ratio * (x[0] + x[1]) / 2, x[5] == cc_ratio * (x[2] + x[3]) / 2]
        for ax, model in enumerate(sim.nominal_axes):
            pb, pa = closed_loop(model, sim.task.feedback)["process"]
            for w, weight, is_obj in ((w_h, e0[ax], True), (grid, None, False)):
                _, h = signal.freqz(b, a, worN=w)
                qm = np.abs(h) ** 2
                _, p = signal.freqz(pb, pa, worN=w)
                z = np.exp(1j * w)
                base = np.stack([z * p, (z - 1) * p], axis=1)  # (G, 2) multiplies (kp, kd)
                for s in levels:
                    # L P as an affine map of x (complex, G x 6)
                    lp = np.zeros((len(w), 6), dtype=complex)
                    lp[:, ax] = base[:, 0]
                    lp[:, 2 + ax] = base[:, 1]
                    if s:
                        lp[:, 4] = s * base[:, 0]
                        lp[:, 5] = s * base[:, 1]
                    re_t = qm[:, None] * -lp.real
                    im_t = qm[:, None] * -lp.imag
                    if is_obj:
                        t_re = qm + re_t @ x
                        t_im = im_t @ x
                        # across the path (s = 1) is what the contour error sees
                        wt = 1.0 if (s == 1.0 or not cc) else 0.1
                        obj_terms.append(wt * weight @ (cp.square(t_re) + cp.square(t_im)))
                    else:
                        one_minus = cp.vstack([1.0 - lp.real @ x, -(lp.imag @ x)])
                        lpv = cp.vstack([lp.real @ x, lp.imag @ x])
                        r = self.uncertainty(w * fs / (2 * np.pi))
                        cons.append(
                            cp.multiply(qm, cp.norm(one_minus, axis=0)
                                        + cp.multiply(r, cp.norm(lpv, axis=0))) <= 1.0
                        )
        scale = 1.0 / max(float(np.sum(e0)), 1e-30)
        objective = scale * cp.sum(cp.hstack(obj_terms))
        prob = cp.Problem(cp.Minimize(objective), cons)
        for solver in ("CLARABEL", "SCS"):
            try:
                with warnings.catch_warnings():  # "optimal_inaccurate" is recorded instead
                    warnings.simplefilter("ignore", UserWarning)
                    prob.solve(solver=solver)
            except cp.error.SolverError:
                continue
            if prob.status in ("optimal", "optimal_inaccurate") and x.value is not None:
                return np.clip(np.asarray(x.value), 0.0, None), float(prob.value), prob.status
        raise RuntimeError(f"cvxpy could not solve the gain program (status {prob.status})")

    def _tune(self, sim: Simulator, scheme: str, budget: Budget, seed: int) -> tuple[GainSet, dict]:
        w_h, e0 = _harmonic_weights(sim)
        budget.charge(0)  # the PI-only trial above
        order = sim.task.gains_for(scheme).q_order
        ki = sim.task.gains_for(scheme).ki
        nyq = sim.path.fs_hz / 2
        cutoffs = [c for c in Q_CUTOFFS_HZ if c < nyq]
        alphas = ALPHAS if scheme == "ilc+nlccilc" else (0.0,)
        deltas = (sim.task.gains_for(scheme).delta_um,)
        ratios = CC_RATIOS if scheme != "ilc" else (0.0,)
        obj = Objective(sim, scheme, budget, seeds=[TUNING_SEED_BASE + seed])
        # every convex program first (cheap), then the simulations, visiting the families
        # (CC ratio x scale) in turn and, within each, the solutions by convex objective, so that
        # a small budget still scores every family
        groups: dict[tuple[float, float], list] = {}
        for ratio in ratios:
            sols = []
            for fc, alpha in product(cutoffs, alphas):
                x0, value, status = self._solve(sim, scheme, fc, alpha, order, w_h, e0, ratio)
                sols.append((value, fc, alpha, x0, status))
            sols.sort(key=lambda t: t[0])
            for scale in SCALES:
                groups[(ratio, scale)] = sols
        order_ = [(key, sol) for j in range(len(cutoffs) * len(alphas))
                  for key, sols in groups.items() for sol in sols[j:j + 1]]
        solved = []
        try:
            for (ratio, scale), (value, fc, alpha, x0, status) in order_:
                for delta in deltas:
                    xv = scale * x0
                    # ki is not searched: the task's integral gains
                    g = GainSet(kp=(xv[0], xv[1]), kd=(xv[2], xv[3]), ki=ki, kp_eps=xv[4],
                                kd_eps=xv[5], alpha=alpha, delta_um=delta, q_cutoff_hz=fc,
                                q_order=order)
                    solved.append({"q_cutoff_hz": fc, "alpha": alpha, "delta_um": delta,
                                   "cc_ratio": ratio, "scale": scale, "objective": value,
                                   "status": status})
                    obj(g)
        except BudgetExhausted:
            pass
        gains, extra = best_certified(sim, scheme, obj.ranked(), rule=self.rule)
        i = [g for g, _ in obj.evaluations].index(gains)
        extra.update(candidates=len(obj.evaluations), convex=solved[i],
                     margin={"robust_fraction": self.robust_fraction, "mode_hz": self.mode_hz,
                             "mode_peak": self.mode_peak})
        return gains, extra
