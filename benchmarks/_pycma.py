"""What the benchmarks read of pycma's search state, in one place."""

from __future__ import annotations

import numpy as np


def distribution_mean(es) -> np.ndarray:
    """The mean of pycma's search distribution as a candidate solution (``es.result.xfavorite``),
    not ``es.mean``: that lives in pycma's internal coordinates, which differ from the
    candidates' once it has rescaled them to alleviate a large condition number (long runs do)."""
    return np.asarray(es.result.xfavorite)
