"""A batched compass (coordinate pattern) search: minimise over a box by trying every axis step
of the current point at once.

The design rule refines its grid's choice with it (``design._PDRule.refine``): each round asks
for the scores of the ``2 d`` points ``z +- step e_j`` together, which the learning engine
simulates side by side as one batch, so a round costs about one simulation of ``2 d`` gain
sets, not ``2 d`` simulations. The search moves to the best of them where it improves on the
current point and halves the step where none does (Torczon's compass search, with the poll
ordered by score rather than by axis); it stops when the step falls below ``min_step`` or after
``rounds`` rounds.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np


def compass_search(score: Callable[[np.ndarray], Sequence[Any]], z0: np.ndarray, step: float,
                   min_step: float, rounds: int, lo: float = -1.0, hi: float = 1.0,
                   project: Callable[[np.ndarray], np.ndarray] | None = None,
                   accept: Callable[[np.ndarray, Any], bool] | None = None, tries: int = 2
                   ) -> list[tuple[np.ndarray, Any]]:
    """Minimise ``score`` from ``z0`` (shape ``(d,)``) over the box ``[lo, hi]^d``.

    Parameters
    ----------
    score : callable
        Points ``(k, d)`` -> ``k`` keys that compare with ``<`` (floats or tuples; smaller is
        better), one call per round.
    z0 : ndarray
        The start, inside the box.
    step, min_step : float
        The first step along each axis and the step below which the search stops.
    rounds : int
        The most calls of ``score`` after the start's.
    project : callable, optional
        Points ``(k, d)`` -> points ``(k, d)``: each round's poll points are moved by it before
        they are scored (onto a constraint's boundary, say, where a step crosses it), so that
        the search can follow a boundary that lies across the axes.
    accept : callable, optional
        ``(point (d,), its key)`` -> whether the search may move there: a check too costly to make of every
        poll point, made of the improving ones, best first, at most ``tries`` a round (the step
        halves where none is accepted). ``score`` may change between rounds with what it learns
        (a constraint found by ``accept``, say), as long as the accepted points keep their keys.

    Returns
    -------
    list of (point, key)
        The points the search moved to, the start first, each better than the one before (the
        last is the best found).
    """
    z = np.clip(np.asarray(z0, dtype=float), lo, hi)
    path = [(z, score(z[None])[0])]
    d = z.shape[0]
    for _ in range(rounds):
        if step < min_step:
            break
        moves = np.vstack([np.eye(d), -np.eye(d)]) * step
        cands = np.clip(z[None, :] + moves, lo, hi)
        if project is not None:
            cands = np.clip(project(cands), lo, hi)
        cands = cands[np.any(cands != z[None, :], axis=1)]  # drop steps that do not move
        if len(cands) == 0:
            step /= 2.0
            continue
        keys = score(cands)
        better = sorted((i for i in range(len(cands)) if keys[i] < path[-1][1]),
                        key=lambda i: (keys[i], i))
        moved = False
        for i in better[:tries] if accept is not None else better[:1]:
            if accept is None or accept(cands[i], keys[i]):
                z = cands[i]
                path.append((z, keys[i]))
                moved = True
                break
        if not moved:
            step /= 2.0
    return path
