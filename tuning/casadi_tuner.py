"""``casadi``: all learning gains, Q cutoff included, by a nonlinear program (IPOPT) on a
differentiable surrogate of the learning run.

The surrogate (nominal model, no noise) is the lifted recursion of the scheme,

    E_i = E_0 - P U_i,   eps_i = K_x E_x,i + K_y E_y,i          (C = K: the linear estimate)
    U_{i+1} = Q(f_Q) (U_i + L_e E_i + C (1 + Phi_s(eps_i)) L_eps eps_i),

run for ``iterations`` iterations (30) on a trial of at most ``surrogate_periods`` periods (2,
the last one measured) and at most ``MAX_SURROGATE_SAMPLES`` (1000) samples per axis, with

- ``Phi_s(eps) = alpha (1 - delta / sqrt(eps^2 + delta^2))``, a smooth stand-in for the
  nonlinear gain (0 at eps = 0, ``alpha (1 - delta/|eps|)`` for ``|eps| >> delta``);
- ``Q(f_Q)`` the exact lifted zero-phase Butterworth filters precomputed on a grid of cutoffs and
  blended with smooth (Gaussian, normalised) weights in log f_Q, so that the cutoff is a
  continuous decision variable.

**Long trials** (a period of more than 1000 samples per axis, e.g. ``circle-5hz``: 4000): the
surrogate runs on the trial's first 1000 samples, all of them measured. P is causal, so its
leading 1000 x 1000 block is exactly the long trial's, and the impulse responses of the closed
loop and of Q are short against 1000 samples (50 ms), so the truncated recursion is the long
trial's own learning dynamics on that stretch, up to Q's end effects at the cut; the stretch
holds the start-up transient, which is what ILC must learn on a slow path. The constraints are
per frequency and do not depend on the trial length; the certificate (``best_certified``) is
the exact analysis of the whole trial (matrix-free at this size), and the scoring runs are whole
trials.

For a linear scheme (alpha = 0) on a cutoff of the grid the surrogate is the simulator's own
iteration on the nominal model (the lifted map is exact), which the tests check together with its
gradient. Decision variables are the tuners' search coordinates (``tuning.base.search_to_gains``:
the environments' log-scaled action box and the integral gain, as ``random`` and ``optuna``), so
every gain stays in its range. The objective is the score of ``stage_env.score`` of the trial
after the last iteration, ``sqrt(contour^2 + w^2 tracking^2)`` with the linear contour error, over
the measured period. Constraints: the default-gain rule's robust monotone condition
(``stage_env.design``, the same as the ``cvxpy`` tuner's), smooth in all gains and in f_Q (the
Butterworth magnitude is analytic in the cutoff). Starts: a given gain set (e.g. the ``cvxpy``
result), else the task's default gains and the convex program of the ``cvxpy`` tuner at each of
its Q cutoffs and CC ratios 0.2, 1 and 5 with the defaults' alpha (one SOCP each, no
simulation); IPOPT (L-BFGS, at most ``max_iter`` iterations, 300, or ``max_iter_large``, 10, on
surrogates of more than 400 samples per axis such as square's and the long trials': an iteration
cap, so that the result does not depend on the machine's speed; ``max_cpu_s``, 600 s, is only a
safety net) starts from the one the surrogate scores best. An iterate that breaks the condition
(IPOPT stopped at its cap) is pulled back along the segment from the start to the nearest point
that meets it. The IPOPT result and then the starts, in the surrogate's order, are each scored by
the tuners' objective (``tuning.base.Objective``, charged to the budget, which ends the list);
the best certified one is returned.
"""

from __future__ import annotations

import numpy as np
from scipy import linalg

from stage_env.design import MARGIN, default_params, process_response
from stage_env.feedback import markov_parameters
from stage_env.gains import GainSet
from stage_env.lifted import LiftedSystem
from stage_env.model import Model
from stage_env.params import ACTION_SCALES, KI_SCALE, action_dim
from stage_env.qfilter import Q_MAX_NYQUIST_FRACTION, ZeroPhaseLowpass
from stage_env.registry import get_scheme
from stage_env.simulate import Simulator

from .base import Budget, BudgetExhausted, Objective, Tuner, best_certified, gains_to_search
from .cvxpy_tuner import CvxpyTuner
from .random_search import TUNING_SEED_BASE

Q_GRID_HZ = tuple(np.geomspace(100.0, 5000.0, 15))
#: the constraint's frequencies: every CONSTRAINT_STEP-th of the rule's grid, all near the mode
CONSTRAINT_STEP = 12
#: the dense lifted surrogate is limited to this many samples per axis (longer periods: the
#: long-trial route, the trial's first MAX_SURROGATE_SAMPLES samples)
MAX_SURROGATE_SAMPLES = 1000
#: surrogates longer than this (samples per axis) get ``max_iter_large`` IPOPT iterations
LARGE_SURROGATE = 400
#: CC ratios (CCILC gains / L_e's PD gains) of the convex starts of the cross-coupled schemes
START_CC_RATIOS = (0.2, 1.0, 5.0)
#: the sampled constraint is imposed this far inside the rule's margin
CONSTRAINT_SLACK = 2e-3
#: bisection steps of the feasibility restoration of an IPOPT iterate (see ``_tune``)
RESTORE_STEPS = 12


def _gain_of(z, j, np_like):
    """Gain j of action coordinate z (the action map of ``stage_env.params``), written with
    the operations of ``np_like`` (numpy or casadi)."""
    kind, lo, hi = ACTION_SCALES[j]
    t = 0.5 * (z + 1.0)
    if kind == "log1p":
        return lo * (np_like.exp(t * np.log1p(hi / lo)) - 1.0)
    return lo * np_like.exp(t * np.log(hi / lo))


class Surrogate:
    """The lifted surrogate of a scheme's learning run on a (shortened) nominal trial."""

    def __init__(self, model: Model, scheme: str, iterations: int = 30, surrogate_periods: int = 2,
                 order: int = 2, q_grid_hz=Q_GRID_HZ, tracking_weight: float | None = None) -> None:
        #: ``w`` of the score (default: the task's ``score.tracking_weight``)
        self.tracking_weight = (model.task.score.tracking_weight if tracking_weight is None
                                else float(tracking_weight))
        self.long_trial = model.n_period > MAX_SURROGATE_SAMPLES
        quiet = {"measurement_std_um": 0.0, "disturbance_std_v": 0.0}
        if self.long_trial:
            # the long-trial route: the first MAX_SURROGATE_SAMPLES samples of the trial, all
            # measured (see the module docstring)
            task = model.task.with_overrides(noise=quiet)
        else:
            periods = max(1, min(model.task.periods, surrogate_periods,
                                 MAX_SURROGATE_SAMPLES // model.n_period))
            task = model.task.with_overrides(trajectory={"periods": periods, "measure_periods": 1},
                                           noise=quiet)
        #: the (shortened, noise-free) nominal trial the surrogate is formed on, and its model
        self.sim = Simulator(task)
        self.model = sm = self.sim.model
        self.scheme = scheme
        self.iterations = iterations
        self.order = order
        g0 = default_params(task, scheme)
        ls = LiftedSystem(sm, scheme, g0)
        n = MAX_SURROGATE_SAMPLES if self.long_trial else sm.n
        self.n = n
        # P is lower-triangular Toeplitz: its leading n x n block is P of a trial of n samples
        h = [markov_parameters(*cl, n + 1) for cl in ls.cl]
        self.P = [linalg.toeplitz(hh[1:], np.zeros(n)) for hh in h]
        self.K = ls.k[:, :n]  # (2, N), lifted index i <-> sample i + 1
        rec = self.sim.trial(np.zeros((1, 2, sm.n)))
        self.E0 = (sm.reference - rec.position[0])[:, 1 : n + 1]  # e(1) ... e(n)
        q_grid = np.asarray(q_grid_hz, dtype=float)
        self.q_grid = q_grid[q_grid < Q_MAX_NYQUIST_FRACTION * sm.fs_hz]  # below Nyquist
        # Q as the law runs it: the end extended by the path's period (qfilter); the long-trial
        # route's first samples hold less than a period, so its end is mirrored
        period = 0 if self.long_trial else sm.q_period
        self.Qs = [ZeroPhaseLowpass(fc, order, sm.fs_hz, period=period).apply(np.eye(n)).T
                   for fc in self.q_grid]
        if self.long_trial:
            self.window = slice(0, n)
            self.n_measure = n + 1  # samples 0 ... n (e(0) = 0)
        else:
            m = sm.measure
            # lifted index i is sample i + 1 (sample 0 is the initial condition, not in the
            # lifted vector), so samples max(start, 1) ... stop - 1 are lifted (start - 1) ...
            # (stop - 2); a one-period surrogate (square: 1000 samples per period) measures
            # from sample 1
            self.window = slice(max(m.start - 1, 0), m.stop - 1)
            self.n_measure = m.stop - m.start  # the RMS is over the measured window (e(0) = 0)
        # Gaussian blend of width 0.3 grid steps: on a grid cutoff the neighbours weigh < 2e-5
        self.width = 0.3 * float(np.mean(np.diff(np.log(self.q_grid))))

    def weights(self, log_fc, np_like):
        u = np.log(self.q_grid)
        w = [np_like.exp(-(((log_fc - uj) / self.width) ** 2)) for uj in u]
        total = w[0]
        for wj in w[1:]:
            total = total + wj
        return [wj / total for wj in w]

    def objective(self, gains: dict, np_like=np):
        """The score of the trial after the iterations, ``sqrt(contour^2 + w^2 tracking^2)``
        (``stage_env.score``) with the linear contour error, over the measured period.

        ``gains``: kp (2,), kd (2,), ki (2,), kp_eps, kd_eps, alpha, delta_um, q_cutoff_hz, as
        numbers (``np_like=numpy``) or casadi expressions (``np_like=casadi``).
        """
        law = get_scheme(self.scheme)
        cc, nl = law.cross_coupled, law.nonlinear
        if np_like is np:
            const, mm, sumsqr = (lambda x: x), (lambda A, v: A @ v), (lambda v: float(v @ v))
            cumsum = np.cumsum

            def shift(v):
                return np.concatenate([[0.0], v[:-1]])
        else:
            import casadi as ca

            # one MX constant node per matrix, shared by every product: a DM operand would be
            # copied into the graph at each of the 2 x 15 x 30 products (1000 x 1000 on a long
            # trial: 8 MB each, 15 GB in all)
            mm, sumsqr, cumsum = ca.mtimes, ca.sumsqr, ca.cumsum

            def const(x):
                return ca.MX(ca.DM(x))

            def shift(v):
                return ca.vertcat(0.0, v[:-1])

        wts = self.weights(np_like.log(gains["q_cutoff_hz"]), np_like)
        Qs = [const(Qj) for Qj in self.Qs]

        def q_apply(v):
            # sum_j w_j (Q_j v): products with the constant matrices only, so the reverse pass
            # never forms an N x N matrix
            out = wts[0] * mm(Qs[0], v)
            for wj, Qj in zip(wts[1:], Qs[1:], strict=True):
                out = out + wj * mm(Qj, v)
            return out

        P = [const(p) for p in self.P]
        K = [const(k) for k in self.K]
        E0 = [const(e) for e in self.E0]

        def pd(v, kp, kd):
            return (kp + kd) * v - kd * shift(v)

        ki_ts = [k * self.model.ts_s for k in gains.get("ki", (0.0, 0.0))]

        def pid(v, a):
            out = pd(v, gains["kp"][a], gains["kd"][a])
            if isinstance(ki_ts[a], int | float) and ki_ts[a] == 0.0:
                return out
            return out + ki_ts[a] * cumsum(v)

        U = [const(np.zeros(self.n)), const(np.zeros(self.n))]
        eps = E = None
        for it in range(self.iterations + 1):
            E = [E0[a] - mm(P[a], U[a]) for a in range(2)]
            eps = K[0] * E[0] + K[1] * E[1]
            if it == self.iterations:
                break
            s = 0.0
            if cc:
                s = pd(eps, gains["kp_eps"], gains["kd_eps"])
                if nl:
                    dl = gains["delta_um"]
                    # the law scales the lead sample's gain: Phi(eps(k + 1)), smooth stand-in
                    s = s * (1.0 + gains["alpha"] * (1.0 - dl / np_like.sqrt(eps * eps + dl * dl)))
            U = [q_apply(U[a] + pid(E[a], a) + K[a] * s)
                 for a in range(2)]
        win = slice(self.window.start, self.window.stop)
        total = sumsqr(eps[win])
        if self.tracking_weight:
            total = total + self.tracking_weight**2 * (sumsqr(E[0][win]) + sumsqr(E[1][win]))
        return np_like.sqrt(total / self.n_measure)


class CasadiTuner(Tuner):
    """IPOPT on the lifted surrogate (see the module docstring)."""

    name = "casadi"
    #: 20 scored candidates of 201 trials (a 200-iteration run)
    default_budget = 4020

    def __init__(self, warm_start: GainSet | None = None, max_iter: int = 300,
                 max_iter_large: int = 10, max_cpu_s: float = 600.0) -> None:
        self.warm_start = warm_start
        self.max_iter = max_iter
        self.max_iter_large = max_iter_large
        self.max_cpu_s = max_cpu_s

    def _constraints(self, model: Model, gains: dict, levels, ca):
        """The default-gain rule's robust monotone condition (``stage_env.design``) on a subset
        of its grid (``Uncertainty.condition_grid``), smooth in every gain and f_Q."""
        fs = model.fs_hz
        w = model.task.uncertainty.condition_grid(fs, CONSTRAINT_STEP)
        r = model.task.uncertainty.weight(w * fs / (2 * np.pi))
        order = default_params(model.task, self._scheme).q_order
        tw = np.tan(w / 2)
        tc = ca.tan(np.pi * gains["q_cutoff_hz"] / fs)
        qmag = 1.0 / (1.0 + (tw / tc) ** (2 * order))  # |H|^2 of the digital Butterworth
        z = np.exp(1j * w)
        out = []
        for ax, p in enumerate(process_response(model, w)):
            zp, z1p = z * p, (z - 1) * p
            zip_ = model.ts_s * z / (1.0 - 1.0 / z) * p  # the integral term's L P per unit ki
            for s in levels:
                along = isinstance(s, float) and s == 0.0
                kp = gains["kp"][ax] + (0.0 if along else s * gains["kp_eps"])
                kd = gains["kd"][ax] + (0.0 if along else s * gains["kd_eps"])
                ki = gains["ki"][ax]
                re = kp * zp.real + kd * z1p.real + ki * zip_.real
                im = kp * zp.imag + kd * z1p.imag + ki * zip_.imag
                one = ca.sqrt((1.0 - re) ** 2 + im**2 + 1e-12)
                lp = ca.sqrt(re**2 + im**2 + 1e-12)
                out.append(qmag * (one + r * lp))
        return ca.vertcat(*out)

    def _tune(self, sim: Simulator, scheme: str, budget: Budget, seed: int) -> tuple[GainSet, dict]:
        self._scheme = scheme
        model = sim.model
        defaults = default_params(model.task, scheme)
        order = defaults.q_order
        sur = Surrogate(model, scheme, order=order)
        starts, start_nm, names = self._ranked_starts(sim, scheme, defaults, sur)
        start = starts[0]
        gains_of = _gains_map(action_dim(scheme), model.feedback.ki, model.feedback.kp,
                              start.delta_um)
        sol, stats, z0 = self._solve(model, scheme, sur, gains_of, start)
        zopt = np.clip(np.asarray(sol["x"]).ravel(), -1.0, 1.0)

        def gainset(zz):
            gv = gains_of(zz, np)
            return GainSet(kp=(float(gv["kp"][0]), float(gv["kp"][1])),
                           kd=(float(gv["kd"][0]), float(gv["kd"][1])),
                           ki=(float(gv["ki"][0]), float(gv["ki"][1])),
                           kp_eps=float(gv["kp_eps"]), kd_eps=float(gv["kd_eps"]),
                           alpha=float(gv["alpha"]), delta_um=float(gv["delta_um"]),
                           q_cutoff_hz=float(gv["q_cutoff_hz"]), q_order=order)

        obj = Objective(sim, scheme, budget, seeds=[TUNING_SEED_BASE + seed])
        # IPOPT may stop at its iteration cap on an iterate that breaks the condition: the point
        # nearest to it on the segment from the start that meets it (bisection; the start does)
        step = 1.0
        if not obj.feasible(gainset(zopt)) and obj.feasible(gainset(z0)):
            lo, hi = 0.0, 1.0
            for _ in range(RESTORE_STEPS):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if obj.feasible(gainset(z0 + mid * (zopt - z0))) else (lo, mid)
            step = lo
        tuned = gainset(z0 + step * (zopt - z0))
        try:
            for g in (tuned, *starts):
                obj(g)
        except BudgetExhausted:
            pass
        gains, extra = best_certified(model, scheme, obj.ranked(), rule=self.rule)
        extra.update(
            ipopt={"status": stats["return_status"], "iterations": int(stats["iter_count"]),
                   "restored_step": step,
                   "surrogate_nm_start": float(sur.objective(gains_of(z0, np)) * 1e3),
                   "surrogate_nm_opt": float(sol["f"])},
            starts={n: v for n, v in zip(names, start_nm, strict=True)},
            start=names[starts.index(start)],
            candidates=len(obj.evaluations), rejected=obj.rejected,
            returned="ipopt" if gains == tuned else
            f"start ({names[next(i for i, g in enumerate(starts) if g == gains)]})",
        )
        return gains, extra

    def _ranked_starts(self, sim: Simulator, scheme: str, defaults: GainSet, sur: Surrogate
                       ) -> tuple[list[GainSet], list[float], list[str]]:
        """The starts, their surrogate scores [nm] and names, best first (stable): the given
        one, else the defaults and the convex solutions of the cvxpy tuner at its Q cutoffs (CC
        ratios 0.2, 1 and 5 for the cross-coupled schemes). IPOPT starts from the first; the
        starts are scored by simulation in this order."""
        named = [("given", self.warm_start)] if self.warm_start is not None else [("defaults", defaults)]
        if self.warm_start is None:
            ratios = START_CC_RATIOS if get_scheme(scheme).cross_coupled else (0.0,)
            named += convex_starts(sim, scheme, defaults, ratios)
        starts = [g for _, g in named]
        start_nm = [float(sur.objective(_as_dict(g)) * 1e3) for g in starts]
        rank = np.argsort(start_nm, kind="stable")
        return ([starts[i] for i in rank], [start_nm[i] for i in rank],
                [named[i][0] for i in rank])

    def _solve(self, model: Model, scheme: str, sur: Surrogate, gains_of, start: GainSet):
        """IPOPT on the surrogate from ``start``, within the sampled robust condition at the
        scheme's contour levels: ``(solution, stats, z0)`` (``z0``: the start's search point)."""
        import casadi as ca

        d = action_dim(scheme)
        z = ca.MX.sym("z", d)
        gz = gains_of(z, ca)
        f = sur.objective(gz, ca) * 1e3  # nm: a well-scaled objective
        law = get_scheme(scheme)
        levels = [0.0, 1.0] if law.cross_coupled else [0.0]
        if law.nonlinear:
            levels.append(None)  # 1 + alpha, symbolic
        cons = []
        for s in levels:
            if s is None:
                s = 1.0 + gz["alpha"]
            cons.append(self._constraints(model, gz, [s], ca))
        gcon = ca.vertcat(*cons)
        nlp = {"x": z, "f": f, "g": gcon}
        # an iteration cap, not a time cap, ends IPOPT, so that the result does not depend on
        # the machine or its load; surrogates of more than LARGE_SURROGATE samples per axis
        # (square, long trials: seconds per evaluation) get fewer iterations
        max_iter = self.max_iter if sur.n <= LARGE_SURROGATE else self.max_iter_large
        solver = ca.nlpsol("s", "ipopt", nlp, {
            "ipopt.print_level": 0, "print_time": False, "ipopt.max_iter": max_iter,
            "ipopt.tol": 1e-6, "ipopt.sb": "yes",
            # second derivatives through 30 iterations cost more than they bring: L-BFGS
            "ipopt.hessian_approximation": "limited-memory",
            "ipopt.max_cpu_time": self.max_cpu_s,
        })
        z0 = gains_to_search(start, scheme, model)
        # the sampled condition a little inside the rule's margin, so that the rule's own check
        # on its full grid (Objective.feasible) passes
        ubx = np.ones(d)
        _, q_lo, q_hi = ACTION_SCALES[4]  # the cutoff's coordinate: at most the surrogate's top
        ubx[4] = min(1.0, 2.0 * np.log(sur.q_grid[-1] / q_lo) / np.log(q_hi / q_lo) - 1.0)
        z0 = np.minimum(z0, ubx)
        sol = solver(x0=z0, lbx=-np.ones(d), ubx=ubx, lbg=-np.inf,
                     ubg=1.0 - MARGIN - CONSTRAINT_SLACK)
        return sol, solver.stats(), z0


def _gains_map(d: int, fb_ki: float, fb_kp: float, delta_um: float):
    """The map ``gains_of(z, lib)`` from a search point ``z`` (``d`` coordinates, numbers with
    ``lib=numpy`` or casadi symbols with ``lib=casadi``) to the gains as a dict (the PD gains
    multiples of the feedback's ``fb_kp``, ``ki`` of ``fb_ki``: ``params``' action map), with
    ``delta_um`` where the scheme has no nonlinear gain."""
    def gains_of(zz, lib):
        g = [_gain_of(zz[j], j, lib) for j in range(d - 1)]
        if fb_kp != 1.0:  # the PD gains are multiples of the feedback's kp (params)
            g = [v * fb_kp if j in (0, 1, 2, 3, 5, 6) else v for j, v in enumerate(g)]
        _, lo, hi = KI_SCALE
        ki = fb_ki * lo * (lib.exp(0.5 * (zz[d - 1] + 1.0) * np.log1p(hi / lo)) - 1.0)
        out = {"kp": [g[0], g[1]], "kd": [g[2], g[3]], "q_cutoff_hz": g[4],
               "kp_eps": 0.0, "kd_eps": 0.0, "alpha": 0.0, "delta_um": delta_um,
               "ki": [ki, ki]}
        if d >= 8:
            out["kp_eps"], out["kd_eps"] = g[5], g[6]
        if d >= 10:
            out["alpha"], out["delta_um"] = g[7], g[8]
        return out

    return gains_of


def _as_dict(g: GainSet) -> dict:
    """A gain set in the surrogate's dict form."""
    return {"kp": list(g.kp), "kd": list(g.kd), "q_cutoff_hz": g.q_cutoff_hz, "kp_eps": g.kp_eps,
            "kd_eps": g.kd_eps, "alpha": g.alpha, "delta_um": g.delta_um, "ki": list(g.ki)}


def convex_starts(nominal: Simulator, scheme: str, defaults: GainSet,
                  ratios=(0.0,)) -> list[tuple[str, GainSet]]:
    """The ``cvxpy`` tuner's convex program at each of its Q cutoffs and CC ratios, with the
    defaults' alpha and delta: one SOCP each, no simulation; infeasible programs are left out.
    Returns (name, gain set) pairs; ``nominal`` simulates the PI-only trial on the nominal
    model."""
    from .cvxpy_tuner import Q_CUTOFFS_HZ, harmonic_weights

    w_h, e0 = harmonic_weights(nominal)
    alpha = defaults.alpha if get_scheme(scheme).nonlinear else 0.0
    out = []
    for ratio in ratios:
        for fc in Q_CUTOFFS_HZ:
            if fc >= nominal.model.fs_hz / 2:
                continue
            x, _, _ = CvxpyTuner()._solve(nominal.model, scheme, fc, alpha, defaults.q_order, w_h, e0, ratio)
            if x is None:
                continue
            name = f"convex CC ratio {ratio:g}, Q {fc:.0f} Hz"
            out.append((name, defaults.replace(kp=(float(x[0]), float(x[1])),
                                               kd=(float(x[2]), float(x[3])), kp_eps=float(x[4]),
                                               kd_eps=float(x[5]), ki=(float(x[6]), float(x[7])),
                                               q_cutoff_hz=fc)))
    return out
