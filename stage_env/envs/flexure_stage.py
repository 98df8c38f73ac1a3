"""``stage_env/FlexureStage-v5``: one episode is one learning iteration."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..gains import GainSet
from ..params import action_dim
from .batch import OBS_CLIP, EnvBatch, StepResult, check_actions, make_task
from .render import render_frame


class FlexureStageEnv(gym.Env):
    """
    ## Description

    A two-axis piezo-driven flexure micro-motion stage (Jia et al., AIP Advances 7, 015026,
    2017) tracks a repetitive trajectory under PI feedback, and a learned feedforward is improved
    from trial to trial by iterative learning control. **One episode is one learning
    iteration** (one trial): the action is the set of learning gains used to form this trial's
    input from the previous trial's data under the ``ilc+nlccilc`` law (or ``ilc`` /
    ``ilc+ccilc``, see ``scheme``), the trial is simulated on the task's truth plant, and the
    single step returns the new trial's observation, the reward and ``terminated=True``.

    The learning state (the stored input and the previous trial's signals) carries over to the
    next episode, so a sequence of episodes is one learning run. A new run (PI-only first trial,
    zero learned input) starts at ``reset`` when:

    - ``reset`` is given a ``seed`` (and at the very first reset),
    - ``reset(options={"new_run": True})``,
    - the previous step diverged, or
    - ``iterations_per_run`` episodes of the run have been played.

    Otherwise ``reset`` simulates nothing and returns the observation of the last trial.

    ## Action Space

    ``Box(-1, 1, (d,), float32)``, ``d`` = 6 (``ilc``), 8 (``ilc+ccilc``) or 10
    (``ilc+nlccilc``): the scheme's gains, then the integral learning gain ``ki`` (an extension
    of the paper's PD law, both axes) as the last component. Component j maps to a physical gain
    (``t = (a + 1) / 2``; ``log1p``: ``g = s ((1 + hi/s)^t - 1)``, 0 at a = -1; ``log``:
    ``g = lo (hi/lo)^t``):

    | Num   | Gain          | Unit     | Scale            | Range                        |
    |-------|---------------|----------|------------------|------------------------------|
    | 0     | kp (x)        | V/um     | log1p (s = 0.01) | 0 ... 50                     |
    | 1     | kp (y)        | V/um     | log1p (s = 0.01) | 0 ... 50                     |
    | 2     | kd (x)        | V/um     | log1p (s = 0.01) | 0 ... 50                     |
    | 3     | kd (y)        | V/um     | log1p (s = 0.01) | 0 ... 50                     |
    | 4     | q_cutoff_hz   | Hz       | log              | 100 ... 5000                 |
    | 5     | kp_eps        | V/um     | log1p (s = 0.01) | 0 ... 50                     |
    | 6     | kd_eps        | V/um     | log1p (s = 0.01) | 0 ... 50                     |
    | 7     | alpha         | 1        | log1p (s = 0.01) | 0 ... 10                     |
    | 8     | delta_um      | um       | log              | 1e-4 ... 1                   |
    | d - 1 | ki (x and y)  | V/(um s) | log1p (s = 0.005) | 0 ... 2 x the feedback's ki |

    Every gain the law uses is an action except the Q filter's order ``q_order``, which is fixed
    at the task's default gains' for the scheme (``env.unwrapped.engine.q_order``). The action
    box is the tuners' search box (``stage_env.params``). The mapping is exposed as
    ``env.unwrapped.action_to_gains(a)`` and ``env.unwrapped.gains_to_action(g)`` (which raises
    ``ValueError`` for gains the box cannot hold); the baseline's gain set is
    ``env.unwrapped.baseline_gains``, the task's default ``ilc`` gains as the action map gives
    them back from their float32 action (within 3e-7 relative of them), so that playing
    ``gains_to_action(baseline_gains)`` gives a reward of exactly 0 in every PD-type scheme.
    Actions outside [-1, 1] are clipped (``info["action_clipped"]``); NaN or inf raise
    ``ValueError``.

    ## Observation Space

    ``Box(-10, 10, (13 + d,), float32)``: features of the last trial from the gauge readings
    (what a real stage measures), over the task's measurement window; logs are base 10 of um,
    floored at 1e-8 um; finite always, even after divergence.

    | Num     | Observation                                                    |
    |---------|----------------------------------------------------------------|
    | 0       | log10 measured contour RMS                                     |
    | 1       | log10 measured contour max                                     |
    | 2, 3    | log10 measured tracking RMS, x and y                           |
    | 4       | log10 (measured contour RMS / noise floor)                     |
    | 5 ... 8 | log10 RMS of the measured contour error in 0-500, 500-1500, 1500-4000, 4000-10000 Hz |
    | 9       | iteration / iterations_per_run (0 at the PI-only first trial)  |
    | 10      | log10 (measured contour RMS / the previous trial's): < 0 converging, > 0 rising |
    | 11      | log10 (measured contour RMS / the run's least so far)          |
    | 12      | log10 (RMS of the last update's change / RMS of the learned input): 0 new, < 0 settled |
    | 13 ...  | the previous action (zeros at the first trial of a run)        |

    ## Rewards

    ``reward="baseline"`` (default): a baseline learning run (``baseline``: plain ``ilc`` with
    the task's default ``ilc`` gains by default, or a norm-optimal law with its designed
    weights) advances in lockstep with the agent's run and sees the same gauge
    noise and disturbance (common random numbers); the reward is
    ``log(baseline score / agent score)`` at the same iteration, with the per-trial score of
    ``stage_env.score``: ``sqrt(contour RMS^2 + w^2 tracking RMS^2)`` of the true errors over
    the measurement window, w the task's ``score.tracking_weight`` (0.1), so that gains which
    make the contour error small by giving up the timing along the path are not rewarded. 0 is
    "as good as the baseline", positive is better. ``reward="contour"``: ``-log(agent true contour RMS /
    1 um)``. Every figure is capped at 1e6 um, so rewards are finite.

    ## Starting State

    A new run starts with the stage at rest at the path's start point, no learned input, and
    simulates the PI-only first trial (iteration 0), whose observation ``reset`` returns. The
    noise seed of each run is drawn from ``self.np_random``.

    ## Episode End

    Every episode ends after its one step with ``terminated=True`` (``truncated=False``).
    Divergence (tracking error above 100 um or voltage above 1e4 V) is reported as
    ``info["diverged"]=True`` and the next ``reset`` starts a new run.

    ## Arguments

    ```python
    gymnasium.make("stage_env/FlexureStage-v5", task="circle-200hz", scheme="ilc+nlccilc",
                   iterations_per_run=30, reward="baseline", render_mode=None,
                   measurement_std_um=None, disturbance_std_v=None, truth=None,
                   baseline="ilc")
    ```

    - ``task``: a registered task name or a TOML spec path (default ``"circle-200hz"``).
    - ``scheme``: ``"ilc"``, ``"ilc+ccilc"`` or ``"ilc+nlccilc"`` (default), or a reference
      law, ``"noilc"`` or ``"ccnoilc"`` (the action is then its weights, on log scales:
      ``registry.Scheme.weight_actions``; ``gains`` in ``info`` are the weights).
    - ``iterations_per_run``: learning iterations per run (default 30).
    - ``reward``: ``"baseline"`` (default) or ``"contour"``.
    - ``render_mode``: ``None`` or ``"rgb_array"``.
    - ``measurement_std_um``, ``disturbance_std_v``: noise overrides (default: the task's).
    - ``truth``: a dict of truth-plant overrides (TOML ``[truth]`` keys, e.g.
      ``{"gain_scale_x": 1.15}`` or ``{"preset": "nominal"}``).
    - ``baseline``: the reward's baseline law, ``"ilc"`` (default: the paper's ILC with the
      task's default gains), ``"noilc"`` or ``"ccnoilc"`` (norm-optimal ILC with the task's
      designed weights, ``design.default_params``: the model-based reference to beat).

    ## Info

    ``gains`` (the physical gain set used, as a dict), ``contour_rms_um``, ``contour_max_um``
    (true), ``contour_rms_measured_um``, ``tracking_rms_um`` [x, y] (true), ``score_um``,
    ``baseline_contour_rms_um``, ``baseline_score_um``, ``noise_floor_um``, ``iteration``,
    ``run_seed``, ``saturated``, ``diverged``, ``action_clipped``, ``new_run`` (reset only).

    ## Version History

    * v5: the observation adds the size of the last learning update (index 12: its change of
      the learned input against that input, the RMS of each over the trial; the previous
      action moves to 13 ...), so that a policy tells a run whose learning has settled from
      one whose updates still remake the input; the dynamics, the action and the reward are
      unchanged.
    * v4: the integral learning gain ``ki`` is the action's last component (was fixed at the
      scheme's default, so the baseline's gains could not be played in ``ilc+ccilc`` and
      ``ilc+nlccilc``); the baseline's gains are the defaults snapped to the float32 action
      grid; the observation adds the measured contour RMS against the previous trial's and
      against the run's least (indices 10 and 11; the previous action moves to 12 ...).
    * v3: the design rule's derivative gains reach 24 times the feedback's kp (kd 12-16 on the
      named tasks), so the baseline's default gains change (``circle-200hz``: kp 4, kd 16,
      ki 1000; ``square``: kp 1, kd 16), and the kp and kd actions span 0 ... 50 (were
      0 ... 20) so that they hold the defaults; the spaces' shapes and the reward's form are
      unchanged.
    * v2: the learning laws' Q filter extends the trial's end by the path's period instead of
      mirroring it (``stage_env.qfilter``: the dynamics of every scheme and of the baseline
      change), and the task's default gains, the baseline's, come from the design rule that
      also chooses Q's order (4 on ``circle-200hz``); the spaces and the reward's form are
      unchanged.
    * v1 also takes the reference laws ``scheme="noilc"`` and ``"ccnoilc"`` (their weights as
      the action) and ``baseline="noilc"`` or ``"ccnoilc"`` (the reward against a
      norm-optimal run); with the defaults (``baseline="ilc"``) the spaces, reward and
      dynamics are unchanged.
    * v1: the default reward is the ratio of the baseline's score to the agent's
      (``stage_env.score``: contour and tracking error) instead of their contour RMS; ``info``
      adds ``score_um`` and ``baseline_score_um``; the integral learning gains ``ki`` of the
      task's default gains act in the agent's and the baseline's updates.
    * v0: Initial version.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        task: str = "circle-200hz",
        scheme: str = "ilc+nlccilc",
        iterations_per_run: int = 30,
        reward: str = "baseline",
        render_mode: str | None = None,
        measurement_std_um: float | None = None,
        disturbance_std_v: float | None = None,
        truth: dict | None = None,
        baseline: str = "ilc",
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; choose None or 'rgb_array'")
        self.render_mode = render_mode
        d = action_dim(scheme)
        self.engine = EnvBatch(
            make_task(task, measurement_std_um, disturbance_std_v, truth), scheme, 1,
            iterations_per_run, reward, baseline=baseline,
        )
        self.scheme = scheme
        self.iterations_per_run = iterations_per_run
        self.action_space = spaces.Box(-1.0, 1.0, (d,), dtype=np.float32)
        self.observation_space = spaces.Box(-OBS_CLIP, OBS_CLIP, (self.engine.obs_dim,), dtype=np.float32)
        self.baseline_gains: GainSet = self.engine.baseline_gains
        self._need_new_run = True
        self._last_gains: GainSet | None = None
        self._fig = None
        self._idx = np.array([0])

    # --- the documented mapping ----------------------------------------------------------------
    def action_to_gains(self, action) -> GainSet:
        """The physical gain set of an action (clipped to [-1, 1]), as ``step`` applies it."""
        a, _ = check_actions(action, 1, self.action_space.shape[0])
        return self.engine.action_to_gains(a[0])

    def gains_to_action(self, gains: GainSet) -> np.ndarray:
        """The float32 action that maps to ``gains`` (raises ``ValueError`` if a gain is out of
        range, the axes' ki differ or the Q order is not the law's)."""
        return self.engine.gains_to_action(gains)

    # --- Gymnasium API ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"new_run"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; the only one is 'new_run'")
        new = seed is not None or bool(options.get("new_run")) or self._need_new_run
        if new:
            run_seed = int(self.np_random.integers(2**31 - 1))
            res = self.engine.start(np.array([0]), np.array([run_seed]))
            self._need_new_run = False
            self._last_gains = None
        else:
            res = self.engine.last
        info = self._info(res, action_clipped=False)
        info["new_run"] = new
        return res.obs[0].copy(), info

    def step(self, action):
        res, clipped = self._advance(action)
        diverged = bool(res.diverged[0])
        if diverged or res.iteration[0] >= self.iterations_per_run:
            self._need_new_run = True
        info = self._info(res, action_clipped=clipped)
        return res.obs[0].copy(), float(res.reward[0]), True, False, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return render_frame(self, 0)

    def close(self):
        self._fig = None

    # --- helpers -------------------------------------------------------------------------------
    def _advance(self, action) -> tuple[StepResult, bool]:
        """Validate the action and run one learning iteration; returns (result, clipped)."""
        if self.engine.last is None:
            raise RuntimeError("call reset() before step()")
        a, clipped = check_actions(action, 1, self.action_space.shape[0])
        g = self.engine.rows(a)
        self._last_gains = self.engine.row_to_params(g[0])
        res = self.engine.step(self._idx, a, g)
        return res, bool(clipped[0])

    def _info(self, res: StepResult, action_clipped: bool) -> dict[str, Any]:
        eng = self.engine
        return {
            "gains": self._last_gains.to_dict() if self._last_gains is not None else None,
            "contour_rms_um": float(res.contour_rms_um[0]),
            "contour_max_um": float(res.contour_max_um[0]),
            "contour_rms_measured_um": float(res.contour_rms_measured_um[0]),
            "tracking_rms_um": res.tracking_rms_um[0].tolist(),
            "score_um": float(res.score_um[0]),
            "baseline_contour_rms_um": float(res.baseline_contour_rms_um[0]),
            "baseline_score_um": float(res.baseline_score_um[0]),
            "noise_floor_um": eng.noise_floor_um,
            "iteration": int(res.iteration[0]),
            "run_seed": int(eng.seeds[0]),
            "saturated": bool(res.saturated[0]),
            "diverged": bool(res.diverged[0]),
            "action_clipped": action_clipped,
        }
