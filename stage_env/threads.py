"""How a batched engine step uses the machine's cores: all of Numba's threads, or the calling
thread alone where that is faster.

A step spread over threads ends when its slowest thread ends. Beside another busy process (a
user's RL code sharing the machine with other work) one of the threads waits for a core at
every step, and the step on two threads takes longer than on one (the native vector env of
64 runs on ``circle-200hz``, 2 cores, beside a process multiplying matrices on two OpenBLAS
threads: 26,000-29,000 learning iterations/s on two threads, at times 3,900, and 36,000-40,000
on the calling thread alone; alone 101,000-104,000 against 54,000-57,000;
``benchmarks.studies.vec_load``).

``ThreadChoice`` decides step by step: it times each step (per run) on the setting it holds
and, now and then, probes the other one for a few steps; it holds whichever has the smaller
mean time (the constants below), and probes at once when the held setting slows past what
the other's last probe measured (another process took a core). A step's numbers do not
depend on the threads (each group of runs reads and writes only its own rows), so the choice
changes only its time.

The environment variable ``STAGE_ENV_THREADS`` sets the mode of every engine: ``auto`` (the
default), ``all`` (always Numba's threads: ``NUMBA_NUM_THREADS``, or what
``numba.set_num_threads`` set) or ``one`` (always the calling thread).
"""

from __future__ import annotations

import os
from collections import deque
from statistics import fmean

#: The first probe comes after 32 steps on the setting held; each probe that finds the held
#: setting faster doubles the wait, up to ``MAX_PROBE_EVERY`` (on an idle machine a probe of
#: one thread costs 3 steps at half speed: 0.15 % of 1,024 steps).
PROBE_EVERY = 32
MAX_PROBE_EVERY = 1024
#: A probe is 3 consecutive steps on the other setting, judged by their mean time (a mean, not
#: a median: beside a busy process two threads take either about what they take alone or 10x
#: more, and what a step costs on average is the mean).
PROBE_STEPS = 3
#: The held setting's last 5 steps give its mean.
WINDOW = 5
#: A probe wins only when its mean is below 0.8 of the held setting's (and the held setting
#: is probed early only when its mean passes 1.25 times what the other measured): under load
#: single steps vary by 2x, and each needless switch costs a probe's slower steps.
MARGIN = 0.8
#: A probe step slower than 3 times the held setting's mean ends its probe as a loss (two
#: threads beside a busy process can take 13x a step on one), and a held step slower than 3
#: times the other's last mean calls a probe at once.
ABORT = 3.0
MODES = ("auto", "all", "one")
#: the environment variable that sets the mode
ENV_VAR = "STAGE_ENV_THREADS"


def mode_from_environment() -> str:
    """``STAGE_ENV_THREADS`` (default ``auto``); raises ``ValueError`` naming it for any other
    value than ``MODES``."""
    mode = os.environ.get(ENV_VAR, "auto").strip().lower() or "auto"
    if mode not in MODES:
        raise ValueError(f"{ENV_VAR}={os.environ[ENV_VAR]!r}: choose one of {', '.join(MODES)}")
    return mode


class ThreadChoice:
    """Whether the next step goes over all threads (``parallel()``), from the times of the
    last steps (``record``).

    Parameters
    ----------
    mode : {"auto", "all", "one"}, optional
        ``auto``: measure and choose; ``all`` / ``one``: always all threads / the calling
        thread. Default: ``STAGE_ENV_THREADS`` (``mode_from_environment``).
    probe_every, max_probe_every : int
        Steps on the held setting before the first probe, and the most between two probes.
    probe_steps : int
        Consecutive steps of a probe on the setting not held.
    window : int
        The held setting's steps whose mean a probe's mean is compared with.
    """

    def __init__(self, mode: str | None = None, probe_every: int = PROBE_EVERY,
                 max_probe_every: int = MAX_PROBE_EVERY, probe_steps: int = PROBE_STEPS,
                 window: int = WINDOW) -> None:
        mode = mode_from_environment() if mode is None else mode
        if mode not in MODES:
            raise ValueError(f"thread mode must be one of {', '.join(MODES)}, got {mode!r}")
        if not 1 <= probe_every <= max_probe_every or probe_steps < 1 or window < 1:
            raise ValueError("need 1 <= probe_every <= max_probe_every, probe_steps >= 1 and "
                             f"window >= 1; got {probe_every}, {max_probe_every}, {probe_steps}, "
                             f"{window}")
        self.mode = mode
        self.probe_every, self.max_probe_every = probe_every, max_probe_every
        self.probe_steps = probe_steps
        #: the setting held (``auto``): all threads until one thread is measured faster
        self.held = mode != "one"
        #: seconds per run of the held setting's last ``window`` steps, and of the probe so far
        self.held_times: deque[float] = deque(maxlen=window)
        self.probe_times: list[float] = []
        #: the other setting's mean at the last probe (None before one): the held setting is
        #: probed at once when its mean passes it
        self.other_mean: float | None = None
        self.interval = probe_every
        self._until_probe = probe_every
        self._probe_asked = 0  # steps asked of the running probe (0: none runs)

    def parallel(self) -> bool:
        """Whether the next step runs over all threads."""
        if self.mode != "auto":
            return self.mode == "all"
        if not self._probe_asked:
            self._until_probe -= 1
            if self._until_probe > 0:
                return self.held
        self._probe_asked += 1
        if self._probe_asked > 2 * self.probe_steps:  # its steps were not timed (a batch too
            self._end_probe(False)                     # small to go over threads): let it go
            return self.held
        return not self.held

    def record(self, parallel: bool, seconds: float, runs: int) -> None:
        """The time of a step of ``runs`` runs on ``parallel``; at a probe's end, holds the
        setting with the smaller mean time per run."""
        if self.mode != "auto":
            return  # nothing to choose
        t = seconds / max(runs, 1)
        if parallel == self.held:
            self.held_times.append(t)
            other = self.other_mean
            if not self._probe_asked and other is not None and (t > ABORT * other or (
                    len(self.held_times) >= self.probe_steps
                    and MARGIN * fmean(self.held_times) > other)):
                self._until_probe = 0  # the held setting slowed past the other: probe now
            return
        if not self._probe_asked:
            return
        self.probe_times.append(t)
        hopeless = bool(self.held_times) and t > ABORT * fmean(self.held_times)
        if len(self.probe_times) < self.probe_steps and not hopeless:
            return
        probe = fmean(self.probe_times)
        held = fmean(self.held_times) if self.held_times else probe
        self._end_probe(probe < MARGIN * held)

    def _end_probe(self, won: bool) -> None:
        """End the running probe: hold the other setting if it ``won``; set the next probe."""
        if won:
            held = fmean(self.held_times) if self.held_times else None
            self.held = not self.held
            self.held_times = deque(self.probe_times, maxlen=self.held_times.maxlen)
            self.interval = self.probe_every
            self.other_mean = held
        else:
            self.interval = min(2 * self.interval, self.max_probe_every)
            if self.probe_times:
                self.other_mean = fmean(self.probe_times)
        self.probe_times = []
        self._probe_asked = 0
        self._until_probe = self.interval
