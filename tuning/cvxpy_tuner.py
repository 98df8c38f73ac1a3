"""``cvxpy``: learning gains from a convex program over the PD gains and the integral gain, with
the Q cutoff, alpha and a scaling searched in an outer loop scored by simulation on the nominal
model.

What is convex
--------------
For a fixed Q filter and a fixed nonlinear-gain level N = (1 + s) I, the per-frequency
error-contraction factor of each axis,

    T_{a,s}(w) = Q(w) (1 - (L_e,a(w) + s L_eps(w)) P_a(w)),
    L_e,a(w) = kp_a e^{jw} + kd_a (e^{jw} - 1) + ki_a Ts e^{jw} / (1 - e^{-jw}),
    L_eps(w) = kp_eps e^{jw} + kd_eps (e^{jw} - 1),

is *affine* in the gains ``x = (kp_x, kp_y, kd_x, kd_y, kp_eps, kd_eps, ki_x, ki_y)``. Hence

- the objective, ``sum_a sum_h |E0_a(w_h)|^2 |T_{a,s}(w_h)|^2`` over the harmonics w_h of the
  trajectory (weighted by the PI-only error spectrum E0 of the nominal model) and over the
  contour levels s (0: along the path, 1 and 1 + alpha: across it, where CCILC and the nonlinear
  gain act), is a convex quadratic: the error left after one learning iteration;
- the default-gain rule's robust monotone condition (``stage_env.design``),
  ``|Q(w)| (|1 - L P_a(w)| + W(f) |L P_a(w)|) <= 1 - MARGIN`` at every contour level on the
  rule's frequency grid, which holds for every plant of the task's uncertainty class ``W(f)``
  (``Task.uncertainty``; by default gain -15 % ... +20 %, poles +-10 %, coupling up to 2 %, one
  unmodelled mode of damping 0.01 at or above 1.5 kHz), is a set of second-order-cone
  constraints. The integral term makes it feasible at low frequencies (with integral PI
  feedback P(DC) = 0, and no PD law meets it there). Whatever the tuner returns therefore
  holds on the same class of truth plants as the defaults.

The program (Clarabel) is solved for every outer candidate (Q cutoff x alpha x the ratio of the
CCILC gains to L_e's PD gains, an equality constraint); an infeasible candidate, or one the
solver fails on, is skipped. The task's default gains and then each solution, scaled by each of
``SCALES`` (less gain feeds back less gauge noise; a scaled solution is kept only where it still
meets the condition), are scored by the tuners' objective (``tuning.base.Objective``: the task's
score over 200 iterations on the nominal model, charged to the budget), the families (ratio x
scale) in turn so that a small budget scores each, and the best certified one is returned.

What the certificate means
--------------------------
The frequency conditions are an infinite-trial approximation. The returned gains are certified
afterwards by the exact lifted analysis of the finite trial on the nominal model (``rho`` and
``rho_upper_gain`` at most 1 - margin, with ``norm2`` and ``norm2_robust`` reported): see
``tuning.base``.
"""

from __future__ import annotations

import warnings
from itertools import product

import numpy as np
from scipy import signal

from stage_env.design import (
    MARGIN,
    contour_levels,
    default_params,
    pi_harmonics,
    process_response,
)
from stage_env.gains import GainSet
from stage_env.model import Model
from stage_env.params import KI_SCALE
from stage_env.registry import get_scheme
from stage_env.simulate import Simulator

from .base import Budget, BudgetExhausted, Objective, Tuner, best_certified
from .random_search import TUNING_SEED_BASE

#: upper bounds of the gains: the environments' action ranges for the PD gains [V/um], and the
#: tuners' search range of ki (``params.KI_SCALE``: 2 x the feedback's ki) [V/(um s)]
GAIN_MAX = (20.0, 20.0, 20.0, 20.0, 50.0, 50.0)
Q_CUTOFFS_HZ = (800.0, 1200.0, 1800.0, 2500.0)
ALPHAS = (0.5, 1.0)
#: ratio of the CCILC gains to the mean PD gains of L_e, fixed per outer candidate: the per-axis
#: frequency model sees only the sum L_e + s L_eps across the path, not how to split it, while
#: the split matters on paths with corners (CCILC acts on the contour error directly).
#: Contour-only learning (L_e = 0) cannot meet the condition: along the path it learns nothing
CC_RATIOS = (0.0, 0.2, 1.0, 5.0)
#: scalings of each convex solution tried by simulation: less gain often learns better over a
#: noisy horizon than the one-iteration optimum
SCALES = (1.0, 0.6, 0.3)
#: the condition is imposed on every GRID_STEP-th frequency of the rule's grid, and on all of
#: them near the mode (``Uncertainty.condition_grid``)
GRID_STEP = 8


def harmonic_weights(nominal: Simulator) -> tuple[np.ndarray, np.ndarray]:
    """Harmonic frequencies [rad/sample] and |E0|^2 per axis of the noise-free PI-only trial on
    the nominal model (the repeating error learning has to remove; ``design.pi_harmonics``)."""
    w, e0 = pi_harmonics(nominal.model, nominal)
    return w, np.abs(e0) ** 2


class CvxpyTuner(Tuner):
    """Convex gains (an SOCP per outer candidate) + an outer search over Q cutoff, alpha and a
    scaling (see the module docstring)."""

    name = "cvxpy"
    #: 50 scored candidates of 201 trials (a 200-iteration run), with room for the PI-only trial
    default_budget = 10_100

    def _solve(self, model: Model, scheme: str, cutoff_hz: float, alpha: float,
               order: int, w_h: np.ndarray, e0: np.ndarray, cc_ratio: float = 0.0
               ) -> tuple[np.ndarray | None, float, str]:
        """The program for one outer candidate: gains ``x`` (8, the order of the module
        docstring; None when infeasible), the objective's value and the solver's status."""
        import cvxpy as cp

        cc = get_scheme(scheme).cross_coupled
        levels = contour_levels(scheme, alpha)
        fs = model.fs_hz
        ki_max = model.feedback.ki * KI_SCALE[2]
        x = cp.Variable(8, nonneg=True)
        obj_terms = []
        cons = [x[:6] <= np.array(GAIN_MAX), x[6:] <= ki_max]
        if not cc:
            cons.append(x[4:6] == 0)
        elif np.isinf(cc_ratio):  # contour-only learning (L_e = 0): infeasible, see CC_RATIOS
            cons.append(x[:4] == 0)
            cons.append(x[6:] == 0)
        else:
            cons += [x[4] == cc_ratio * (x[0] + x[1]) / 2, x[5] == cc_ratio * (x[2] + x[3]) / 2]
        b, a = signal.butter(order, cutoff_hz, fs=fs)
        limit = 1.0 - MARGIN - 1e-3  # so that the full grid's check (design.robust_peak) passes
        unc = model.task.uncertainty
        grid = unc.condition_grid(fs, GRID_STEP)
        for w, is_obj in ((w_h, True), (grid, False)):
            qm = np.abs(signal.freqz(b, a, worN=w)[1]) ** 2
            z = np.exp(1j * w)
            r = unc.weight(w * fs / (2 * np.pi))
            for ax, p in enumerate(process_response(model, w)):
                for s_lvl in levels:
                    # L P as an affine map of x (complex, G x 8)
                    lp = np.zeros((len(w), 8), dtype=complex)
                    lp[:, ax] = z * p
                    lp[:, 2 + ax] = (z - 1) * p
                    lp[:, 6 + ax] = model.ts_s * z / (1.0 - 1.0 / z) * p
                    if s_lvl:
                        lp[:, 4] = s_lvl * z * p
                        lp[:, 5] = s_lvl * (z - 1) * p
                    if is_obj:
                        t_re = qm - (qm[:, None] * lp.real) @ x
                        t_im = -(qm[:, None] * lp.imag) @ x
                        # across the path (s = 1) is what the contour error sees
                        wt = 1.0 if (s_lvl == 1.0 or not cc) else 0.1
                        obj_terms.append(wt * e0[ax] @ (cp.square(t_re) + cp.square(t_im)))
                    else:
                        one_minus = cp.vstack([1.0 - lp.real @ x, -(lp.imag @ x)])
                        lpv = cp.vstack([lp.real @ x, lp.imag @ x])
                        cons.append(cp.multiply(qm, cp.norm(one_minus, axis=0)
                                                + cp.multiply(r, cp.norm(lpv, axis=0))) <= limit)
        scale = 1.0 / max(float(np.sum(e0)), 1e-30)
        prob = cp.Problem(cp.Minimize(scale * cp.sum(cp.hstack(obj_terms))), cons)
        try:
            with warnings.catch_warnings():  # "optimal_inaccurate" is recorded instead
                warnings.simplefilter("ignore", UserWarning)
                prob.solve(solver="CLARABEL")
        except cp.error.SolverError as exc:  # numerical trouble: the candidate is skipped
            return None, float("inf"), f"solver error ({str(exc).splitlines()[0]})"
        if prob.status in ("optimal", "optimal_inaccurate") and x.value is not None:
            return np.clip(np.asarray(x.value), 0.0, None), float(prob.value), prob.status
        return None, float("inf"), str(prob.status)

    def _tune(self, sim: Simulator, scheme: str, budget: Budget, seed: int) -> tuple[GainSet, dict]:
        w_h, e0 = harmonic_weights(sim)
        budget.charge(0)  # the PI-only trial above
        defaults = default_params(sim.model.task, scheme)
        order = defaults.q_order
        nyq = sim.model.fs_hz / 2
        cutoffs = [c for c in Q_CUTOFFS_HZ if c < nyq]
        law = get_scheme(scheme)
        alphas = ALPHAS if law.nonlinear else (0.0,)
        ratios = CC_RATIOS if law.cross_coupled else (0.0,)
        obj = Objective(sim, scheme, budget, seeds=[TUNING_SEED_BASE + seed])
        # every convex program first (cheap), then the simulations, visiting the families
        # (CC ratio x scale) in turn and, within each, the solutions by convex objective, so that
        # a small budget still scores every family
        groups: dict[tuple[float, float], list] = {}
        infeasible = 0
        for ratio in ratios:
            sols = []
            for fc, alpha in product(cutoffs, alphas):
                x0, value, status = self._solve(sim.model, scheme, fc, alpha, order, w_h, e0, ratio)
                if x0 is None:
                    infeasible += 1
                    continue
                sols.append((value, fc, alpha, x0, status))
            sols.sort(key=lambda t: t[0])
            for scale in SCALES:
                groups[(ratio, scale)] = sols
        longest = max((len(v) for v in groups.values()), default=0)
        visits = [(key, sol) for j in range(longest)
                  for key, sols in groups.items() for sol in sols[j:j + 1]]
        scored = {}
        try:
            # the task's default gains first, as every tuner: what it returns is never worse on
            # the nominal model than what it was given
            obj(defaults)
            scored[0] = {"q_cutoff_hz": defaults.q_cutoff_hz, "alpha": defaults.alpha,
                         "cc_ratio": None, "scale": None, "objective": None,
                         "status": "the task's default gains"}
            for (ratio, scale), (value, fc, alpha, x0, status) in visits:
                xv = scale * x0
                g = GainSet(kp=(xv[0], xv[1]), kd=(xv[2], xv[3]), ki=(xv[6], xv[7]),
                            kp_eps=xv[4], kd_eps=xv[5], alpha=alpha, delta_um=defaults.delta_um,
                            q_cutoff_hz=fc, q_order=order)
                if np.isfinite(obj(g)):
                    scored[len(obj.evaluations) - 1] = {
                        "q_cutoff_hz": fc, "alpha": alpha, "cc_ratio": ratio, "scale": scale,
                        "objective": value, "status": status}
        except BudgetExhausted:
            pass
        gains, extra = best_certified(sim.model, scheme, obj.ranked(), rule=self.rule)
        i = [g for g, _ in obj.evaluations].index(gains)
        extra.update(candidates=len(obj.evaluations), rejected=obj.rejected,
                     infeasible_programs=infeasible, convex=scored[i])
        return gains, extra
