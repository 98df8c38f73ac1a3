"""SPEC section 6: PI alone on the nominal plant, no noise, against the known answers."""

import numpy as np
import pytest
from conftest import make_task

from stage_env.simulate import Simulator

ROWS = [
    ("circle", "backward", 1.705507, 1.813100),
    ("circle", "forward", 1.625705, 1.739696),
    ("circle", "tustin", 1.667696, 1.778354),
    ("square", "backward", 0.055224, 0.147828),
    ("square", "forward", 0.061115, 0.168292),
    ("square", "tustin", 0.058047, 0.157762),
]


@pytest.mark.parametrize("kind,form,rms,peak", ROWS)
@pytest.mark.parametrize("fast", [True, False])
def test_pi_known_answers(kind, form, rms, peak, fast):
    sim = Simulator(make_task(kind, form=form), fast=fast)
    m = sim.metrics(sim.trial(np.zeros((1, 2, sim.n))))
    assert m["contour_rms_um"][0] == pytest.approx(rms, rel=1e-4)
    assert m["contour_max_um"][0] == pytest.approx(peak, rel=1e-4)


def test_starts_at_rest_at_start_point():
    sim = Simulator(make_task("circle", truth={"preset": "paper-stage"}))
    rec = sim.trial(np.zeros((1, 2, sim.n)))
    np.testing.assert_allclose(rec.position[0, :, 0], sim.reference[:, 0], atol=1e-12)
