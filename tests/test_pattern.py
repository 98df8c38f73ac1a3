"""The compass search the design rule refines its grid's choice with, on functions whose
minimum is known."""

import numpy as np
import pytest

from stage_env.pattern import compass_search


def _quadratic(centre, scales):
    def score(zs):
        return [float(np.sum(scales * (z - centre) ** 2)) for z in zs]
    return score


def test_it_finds_the_minimum_of_a_quadratic_to_its_last_step():
    centre = np.array([0.3, -0.45, 0.05])
    calls = []

    def score(zs):
        calls.append(len(zs))
        return _quadratic(centre, np.array([1.0, 4.0, 0.5]))(zs)

    path = compass_search(score, np.zeros(3), step=0.2, min_step=0.01, rounds=200)
    z, key = path[-1]
    assert np.abs(z - centre).max() <= 0.0125  # within the last step (0.0125) of the minimum
    keys = [k for _, k in path]
    assert all(b < a for a, b in zip(keys, keys[1:], strict=False))  # each move improves
    assert calls[0] == 1 and all(c == 6 for c in calls[1:])  # the start, then 2 d a round


def test_it_keeps_to_the_box_and_stops_after_its_rounds():
    path = compass_search(_quadratic(np.array([3.0, -3.0]), np.ones(2)), np.zeros(2), step=0.5,
                          min_step=1e-3, rounds=5)
    assert len(path) <= 6
    assert all(np.all(np.abs(z) <= 1.0) for z, _ in path)
    far = compass_search(_quadratic(np.array([3.0, -3.0]), np.ones(2)), np.zeros(2), step=0.5,
                         min_step=1e-3, rounds=50)
    np.testing.assert_allclose(far[-1][0], [1.0, -1.0])  # the box's corner nearest the minimum


def test_accept_keeps_it_out_of_a_region_and_projection_lets_it_follow_a_slanted_boundary():
    centre = np.array([0.8, 0.8])
    score = _quadratic(centre, np.ones(2))
    tried = []

    def accept(z, key):
        tried.append(z)
        return z[0] + z[1] <= 0.5  # the constraint, too costly (say) to check every poll point

    path = compass_search(score, np.zeros(2), step=0.2, min_step=0.01, rounds=100, accept=accept)
    assert all(z[0] + z[1] <= 0.5 + 1e-12 for z, _ in path)
    assert tried  # it was asked
    # the best on the line x + y = 0.5 is (0.25, 0.25); an axis step leaves the line, so the
    # search stops where both axis steps break the constraint ...
    stuck = path[-1][0]
    # ... and a projection onto the line lets it slide along it to the optimum
    def project(zs):
        excess = np.maximum(zs.sum(axis=1) - 0.5, 0.0)
        return zs - excess[:, None] / 2.0

    slid = compass_search(score, np.array([0.5, 0.0]), step=0.2, min_step=0.005, rounds=200,
                          project=project, accept=accept)[-1][0]
    np.testing.assert_allclose(slid, [0.25, 0.25], atol=0.01)
    assert score(slid[None])[0] <= score(stuck[None])[0] + 1e-12


@pytest.mark.parametrize("tries", [1, 3])
def test_a_refused_move_falls_back_to_the_next_best_poll_point(tries):
    """With more tries a round, a refusal of the best poll point moves to the next one."""
    score = _quadratic(np.array([0.6, 0.2]), np.array([1.0, 1.0]))
    refuse_first = {"done": False}

    def accept(z, key):
        if not refuse_first["done"]:
            refuse_first["done"] = True
            return False
        return True

    path = compass_search(score, np.zeros(2), step=0.2, min_step=0.2, rounds=1, accept=accept,
                          tries=tries)
    assert len(path) == (2 if tries > 1 else 1)
    if tries > 1:
        np.testing.assert_allclose(path[1][0], [0.0, 0.2])  # the second-best poll point
