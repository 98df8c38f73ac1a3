"""The learning update for a real stage, between two trials (``stage-ilc learn``).

ILC runs on the machine: a trial is run with the feedforward input of the learning state, the
gauges are read, and the next input is computed from that measurement. ``LearningState`` keeps
what the next update needs in a folder:

- ``state.json``: the task's name and a digest of its spec, the scheme, the gains, the iteration
  count (trials measured so far), the name of the input file, the digest of the last trial
  applied, and the history of measured contour and tracking RMS over the measurement window;
- ``u_<i>.npy``: the learned input of trial i, ``(2, N)`` [V];
- ``next_input.csv``: the feedforward of the next trial, columns ``u_x_v, u_y_v``, one row per
  sample (N rows), for the stage's controller.

Every file is written atomically (write, then rename), and ``state.json`` is written after the
input it names, so a kill between any two writes leaves either the old state or the new one;
``next_input.csv`` is written last and always from ``state.json``. Applying the same trial file
twice in a row (a rerun after a kill) changes nothing and writes ``next_input.csv`` again.

The update is the simulator's (``stage_env.schemes.learning_update`` on the measured tracking
and exact contour errors of the trial), so driven by the simulator's trials it gives the
simulator's inputs (a test checks, to 1e-12 over 30 iterations).
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .atomic import atomic_write, atomic_write_json
from .contour import contour_error
from .gains import GainSet, learning_gain, relax
from .model import Model
from .registry import get_scheme
from .schemes import learning_update
from .tasks import Task
from .trajectory import read_xy_csv

FORMAT = "stage-ilc-learning-state"
VERSION = 1


def _digest(data: bytes | str) -> str:
    return hashlib.sha256(data.encode() if isinstance(data, str) else data).hexdigest()


def task_digest(task: Task) -> str:
    """A digest of the task's spec (what the trial length, the path and the window follow)."""
    return _digest(json.dumps(task.spec, sort_keys=True, default=str))


@dataclass
class LearningState:
    """The learning state in ``folder`` for ``task``, ``scheme`` and ``gains``."""

    folder: Path
    task: Task
    scheme: str
    gains: GainSet

    def __post_init__(self) -> None:
        self.folder = Path(self.folder)
        if not get_scheme(self.scheme).learns:
            raise ValueError(f"scheme {self.scheme!r} does not learn")
        #: what the update reads of the task (its model; a real stage is not simulated)
        self.model = Model.of(self.task)

    # --- files --------------------------------------------------------------------------------
    @property
    def state_path(self) -> Path:
        return self.folder / "state.json"

    def read(self) -> dict:
        """The state document; raises when there is none or it is for another task, scheme or
        gains."""
        if not self.state_path.is_file():
            raise ValueError(f"no learning state in {str(self.folder)!r}; start one with --init")
        try:
            doc = json.loads(self.state_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{self.state_path}: not valid JSON ({exc})") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise ValueError(f"{self.state_path}: not a learning state")
        for key, mine, what in (("task_digest", task_digest(self.task), f"task {self.task.name!r}"),
                                ("scheme", self.scheme, f"scheme {self.scheme!r}"),
                                ("gains", self.gains.to_dict(), "these gains")):
            if doc.get(key) != mine:
                raise ValueError(f"the learning state in {str(self.folder)!r} was made for another "
                                 f"{key.split('_')[0]} than {what}")
        return doc

    def input(self, doc: dict) -> np.ndarray:
        """The learned input the state names (a ``.npy`` file of the folder, read without
        pickles), of the task's shape."""
        name = doc.get("input")
        if not isinstance(name, str) or Path(name).name != name or not name.endswith(".npy"):
            raise ValueError(f"{self.state_path}: 'input' must name a .npy file of the folder, got {name!r}")
        try:
            u = np.load(self.folder / name, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise ValueError(f"{str(self.folder / name)!r}: cannot read the learned input ({exc})") from None
        if u.shape != (2, self.model.n) or u.dtype != np.float64 or not np.all(np.isfinite(u)):
            raise ValueError(f"{str(self.folder / name)!r}: not a finite learned input of shape "
                             f"(2, {self.model.n})")
        return u

    def _commit(self, doc: dict, u: np.ndarray) -> None:
        name = f"u_{doc['iteration']}.npy"
        buf = io.BytesIO()
        np.save(buf, u)
        atomic_write(self.folder / name, buf.getvalue())
        doc["input"] = name
        atomic_write_json(self.state_path, doc)
        self.write_next_input(doc)

    def write_next_input(self, doc: dict) -> None:
        u = self.input(doc)
        body = "u_x_v,u_y_v\n" + "".join(f"{float(a)!r},{float(b)!r}\n"
                                          for a, b in zip(u[0], u[1], strict=True))
        atomic_write(self.folder / "next_input.csv", body)

    # --- the two commands ---------------------------------------------------------------------
    def init(self) -> dict:
        """Start a state: the first trial's input is zero (the PI-only trial)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        doc = {"format": FORMAT, "version": VERSION, "task": self.task.name,
               "task_digest": task_digest(self.task), "scheme": self.scheme,
               "gains": self.gains.to_dict(), "iteration": 0, "samples": self.model.n,
               "last_trial": None, "history": []}
        self._commit(doc, np.zeros((2, self.model.n)))
        return doc

    def apply(self, trial_csv: str | Path) -> dict:
        """Read one measured trial (CSV ``x_um, y_um``, N + 1 rows: samples 0 ... N), update the
        state and write ``next_input.csv``."""
        doc = self.read()
        raw = Path(trial_csv).read_bytes() if Path(trial_csv).is_file() else None
        if raw is None:
            raise ValueError(f"trial file {str(trial_csv)!r} does not exist")
        digest = _digest(raw)
        if digest == doc["last_trial"]:  # the same trial again (a rerun after a kill)
            self.write_next_input(doc)
            return doc
        measured = read_trial(trial_csv, self.model.n + 1)
        u = self.input(doc)
        e = self.model.reference - measured
        ce = contour_error(self.model.path, measured[None])
        u_next = learning_update(self.scheme, self.gains, u[None], e[None], ce.eps,
                                 ce.direction, fast=True, fs_hz=self.model.fs_hz,
                                 period=self.model.q_period)[0]
        # the iteration-varying law's step (gains.learning_gain; 1 for the constant law)
        u_next = relax(u, u_next, learning_gain(self.gains.decay_iteration, doc["iteration"] + 1))
        if not np.all(np.isfinite(u_next)):
            raise ValueError("the update gave non-finite inputs; the state is left as it was")
        m = self.model.measure
        doc["history"].append({
            "iteration": doc["iteration"],
            "contour_rms_measured_um": float(np.sqrt(np.mean(ce.eps[0, m] ** 2))),
            "tracking_rms_measured_um": np.sqrt(np.mean(e[:, m] ** 2, axis=1)).tolist(),
        })
        doc["iteration"] += 1
        doc["last_trial"] = digest
        self._commit(doc, u_next)
        return doc


def read_trial(path: str | Path, samples: int) -> np.ndarray:
    """The gauge readings ``(2, samples)`` [um] of a trial CSV with header ``x_um,y_um``."""
    data = read_xy_csv(path)
    if data.shape != (samples, 2):
        raise ValueError(f"{path}: the task's trial has {samples} samples of x_um, y_um; got "
                         f"{data.shape[0]} rows")
    return np.ascontiguousarray(data.T)
