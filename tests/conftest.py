import numpy as np
import pytest

from stage_env.tasks import task_from_dict


def make_task(kind="circle", truth=None, noise_std=0.0, form="backward", **traj):
    base = (
        {"kind": "circle", "radius_um": 5.0, "freq_hz": 200.0, "periods": 5}
        if kind == "circle"
        else {"kind": "square", "side_um": 10.0, "freq_hz": 20.0, "periods": 3}
    )
    base.update(traj)
    return task_from_dict(
        {
            "trajectory": base,
            "truth": truth or {"preset": "nominal"},
            "noise": {"measurement_std_um": noise_std},
            "feedback": {"form": form},
        }
    )


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
