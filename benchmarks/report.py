"""What the benchmarks' tables share: a spread of ratios across tasks."""

from __future__ import annotations

import numpy as np


def spread(values) -> str:
    """``median (10 %-90 %)`` of the values that are not None, or ``-``."""
    v = [x for x in values if x is not None]
    return (f"{np.median(v):.2f} ({np.quantile(v, 0.1):.2f}-{np.quantile(v, 0.9):.2f})" if v
            else "-")
